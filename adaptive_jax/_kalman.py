"""Array-level Kalman kernels: predict, update (Joseph form), square-root (QR) variants, eq. (5).

No model objects here. All kernels act on one filter; the bank broadcasts them. Matrices are laid
out matrix-axes-first, batch-axes-last (see `mm`), so the bank's thousands of small filters
step as a few fused elementwise loops (docs/fast_paths.md); the square-root kernels are for single
filters. A NaN measurement component means
"missing": it gets no update and no likelihood term.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Float

_UNROLL = 512  # products with at most this many multiply terms are unrolled
LOG_2PI = math.log(2 * math.pi)

# Layout: matrix axes first, batch axes last — a matrix is (n, k, *batch), a vector (n, *batch).
# With the batch innermost, every unrolled product is a handful of elementwise operations on
# contiguous batch vectors, which XLA:CPU fuses and vectorises (10x faster than batch-leading
# broadcasting for 2x2 problems, and faster than a batched dot up to ~10^4 filters). For a
# single filter (no batch axes) this is the ordinary matrix convention.


def mm(a: Array, b: Array) -> Array:
    """Matrix product over the leading two axes, broadcasting the trailing batch axes."""
    n, k = a.shape[:2]
    m = b.shape[1]
    batch = jnp.broadcast_shapes(a.shape[2:], b.shape[2:])
    if k == 0 or n == 0 or m == 0:
        return jnp.zeros((n, m) + batch, jnp.result_type(a, b))
    if n * k * m > _UNROLL:
        return jnp.einsum("ik...,kj...->ij...", a, b)
    rows = []
    for i in range(n):
        row = []
        for j in range(m):
            acc = a[i, 0] * b[0, j]
            for l in range(1, k):
                acc = acc + a[i, l] * b[l, j]
            row.append(jnp.broadcast_to(acc, batch))
        rows.append(jnp.stack(row))
    return jnp.stack(rows)


def mv(a: Array, v: Array) -> Array:
    """Matrix-vector product: a (n, k, *batch), v (k, *batch) -> (n, *batch)."""
    n, k = a.shape[:2]
    batch = jnp.broadcast_shapes(a.shape[2:], v.shape[1:])
    if k == 0 or n == 0:
        return jnp.zeros((n,) + batch, jnp.result_type(a, v))
    if n * k > _UNROLL:
        return jnp.einsum("ik...,k...->i...", a, v)
    acc = a[:, 0] * v[0]
    for l in range(1, k):
        acc = acc + a[:, l] * v[l]
    return jnp.broadcast_to(acc, (n,) + batch)


def sum0(a: Array) -> Array:
    """Sum over the (small) leading axis, unrolled (XLA:CPU reduces leading axes slowly)."""
    if a.shape[0] == 0:
        return jnp.zeros(a.shape[1:], a.dtype)
    acc = a[0]
    for i in range(1, a.shape[0]):
        acc = acc + a[i]
    return acc


def mT(a: Array) -> Array:
    """Transpose of the matrix axes."""
    return jnp.swapaxes(a, 0, 1)


def eye_like(n: int, a: Array) -> Array:
    """The n×n identity shaped to broadcast against a's batch axes (a is (·, ·, *batch))."""
    return jnp.eye(n, dtype=a.dtype).reshape((n, n) + (1,) * (a.ndim - 2))


def symmetrize(P: Array) -> Array:
    return 0.5 * (P + mT(P))


def predict(
    m: Float[Array, " n *batch"],
    P: Float[Array, " n n *batch"],
    Phi: Float[Array, " n n *batch"],
    Gamma: Float[Array, " n q *batch"],
):
    """x̂_{i|i−1} = Φ x̂, P_{i|i−1} = Φ P Φᵀ + Γ Γᵀ (symmetrised)."""
    return mv(Phi, m), predict_cov(P, Phi, Gamma)


def predict_cov(P, Phi, Gamma):
    return symmetrize(mm(mm(Phi, P), mT(Phi)) + mm(Gamma, mT(Gamma)))


def _mask(y, H, R, chi):
    """Missing components (NaN in y): zero row of H, unit independent noise, zero innovation."""
    return mask_observed(~jnp.isnan(y), y, H, R, chi)


def mask_observed(obs, y, H, R, chi):
    """`_mask` with the observed components `obs` (m,) given: H, R and the count depend on obs
    only, so an obs shared by a batch of records keeps them unbatched under vmap."""
    f = obs.astype(H.dtype)
    y0 = jnp.where(obs, y, 0.0)
    fb = f.reshape(f.shape + (1,) * (H.ndim - 2))  # (m, 1...) against (m, ·, *batch)
    H = H * fb[:, None]
    R = R * fb[:, None] * fb[None, :] + eye_like(y.shape[0], R) * (1 - fb)[:, None]
    return y0, H, R, chi * f, f


def kahan_add(total, comp, x):
    """One compensated (Kahan) addition: the running sum is total − comp, rounding error of
    each addition carried in comp, so T additions lose O(ε) of the sum instead of O(T ε).

    The bank's sums over time (log det Λ, quadratic forms) grow like T while their float32
    digits hold ~1e-7 of that: plain accumulation drifts by nats after 1e4 steps."""
    y = x - comp
    t = total + y
    return t, (t - total) - y


def spd_solve(S, B):
    """Solve S X = B for symmetric positive definite S (m, m, *batch); returns X, log det S."""
    m = S.shape[0]
    if m == 1:
        s = S[0, 0]
        return B / s, jnp.log(s)
    Sl = jnp.moveaxis(S, (0, 1), (-2, -1))
    Bl = jnp.moveaxis(jnp.broadcast_to(B, B.shape[:2] + S.shape[2:]), (0, 1), (-2, -1))
    c = jnp.linalg.cholesky(Sl)
    X = jnp.moveaxis(jsl.cho_solve((c, True), Bl), (-2, -1), (0, 1))
    return X, 2 * jnp.sum(jnp.log(jnp.diagonal(c, axis1=-2, axis2=-1)), -1)


def gain(P, H, R):
    """Innovation covariance Λ = H P Hᵀ + R, gain K = P Hᵀ Λ⁻¹, and log det Λ."""
    PHt = mm(P, mT(H))
    S = symmetrize(mm(H, PHt) + R)
    KT, logdet = spd_solve(S, mT(PHt))
    return S, mT(KT), logdet


def joseph_cov(P, K, H, R):
    """P_i = (I − K H) P (I − K H)ᵀ + K R Kᵀ, symmetrised."""
    A = eye_like(P.shape[0], P) - mm(K, H)
    return symmetrize(mm(mm(A, P), mT(A)) + mm(mm(K, R), mT(K)))


def gaussian_loglik(e, S_inv_e, logdet, n_obs):
    """log N(e; 0, Λ) given Λ⁻¹e and log det Λ, for n_obs observed components (eq. (5))."""
    return -0.5 * (sum0(e * S_inv_e) + logdet + n_obs * LOG_2PI)


def update(
    m: Float[Array, " n"],
    P: Float[Array, "n n"],
    y: Float[Array, " m"],
    H: Float[Array, "m n"],
    R: Float[Array, "m m"],
    chi: Float[Array, " m"],
):
    """Measurement update in Joseph form; returns (x̂_i, P_i, log-likelihood term, e, Λ).

    The log-likelihood term is eq. (5): log N(y_i; H x̂_{i|i−1} + χ, H P_{i|i−1} Hᵀ + R), over
    the observed (non-NaN) components only; e and Λ are the innovation and its covariance (zero
    and identity in missing components).
    """
    y0, H, R, chi, f = _mask(y, H, R, chi)
    e = y0 - mv(H, m) - chi
    S, K, logdet = gain(P, H, R)
    Sie, _ = spd_solve(S, e[:, None])
    ll = gaussian_loglik(e, Sie[:, 0], logdet, jnp.sum(f, 0))
    return m + mv(K, e), joseph_cov(P, K, H, R), ll, e, S


# --------------------------------------------------------------------------------------------
# Square-root (QR) variants: the state covariance is carried as a factor L with P = L Lᵀ.
# Factors come from QR of stacked arrays, never from a Cholesky of a possibly singular matrix.


def tria(A: Float[Array, "n k"]) -> Float[Array, "n n"]:
    """A lower-triangular square factor B with B Bᵀ = A Aᵀ (QR of Aᵀ; k may be < n)."""
    n, k = A.shape
    if k < n:
        A = jnp.concatenate([A, jnp.zeros((n, n - k), A.dtype)], 1)
    r = jnp.linalg.qr(A.T, mode="r")
    return r[:n, :].T


def sqrt_predict(m, L, Phi, Gamma):
    """Predict with factors: L_{i|i−1} = tria([Φ L, Γ])."""
    return mv(Phi, m), tria(jnp.concatenate([mm(Phi, L), Gamma], 1))


def sqrt_update(m, L, y, H, Psi, chi):
    """Square-root measurement update (QR of the joint pre-array); same returns as `update`.

    Pre-array [[H L, Ψ], [L, 0]] → lower-triangular [[Λ½, 0], [K̄, L_i]], K = K̄ Λ^{−½}.

    The H L block comes first on purpose: each Householder reflection pivots on its row's
    first entry, and with a diffuse prior (L ≫ Ψ) a small pivot Ψ is absorbed into the norm
    ‖[Ψ, H L]‖ in floating point, so the reflection maps [0, L] to [−L, 0] and L_i collapses
    to 0 (σ₀ ≥ 1e7 in float32). Pivoting on the large H L keeps Ψ in the reflector's tail,
    and L_i ≈ Ψ-sized comes out of products, not of a cancelling difference.
    """
    mdim, n = H.shape
    obs = ~jnp.isnan(y)
    f = obs.astype(H.dtype)
    y0 = jnp.where(obs, y, 0.0)
    H = H * f[:, None]
    Psi = jnp.concatenate([Psi * f[:, None], jnp.diag(1 - f)], 1)
    chi = chi * f
    r = Psi.shape[1]
    top = jnp.concatenate([mm(H, L), Psi], 1)
    bottom = jnp.concatenate([L, jnp.zeros((n, r), L.dtype)], 1)
    B = tria(jnp.concatenate([top, bottom], 0))
    S_half = B[:mdim, :mdim]
    Kbar = B[mdim:, :mdim]
    L_new = B[mdim:, mdim:]
    e = y0 - mv(H, m) - chi
    z = jsl.solve_triangular(S_half, e, lower=True)
    d = jnp.abs(jnp.diagonal(S_half))
    ll = -0.5 * (jnp.sum(z * z) + 2 * jnp.sum(jnp.log(d)) + jnp.sum(f) * LOG_2PI)
    return m + Kbar @ z, L_new, ll, e, S_half @ S_half.T
