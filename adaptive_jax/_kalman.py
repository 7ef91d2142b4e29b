"""Array-level Kalman kernels: predict, update (Joseph form), square-root (QR) variants, eq. (5).

No model objects here. All kernels act on one filter; the bank broadcasts them. Small matrix
products are written as broadcast-multiply-sum so XLA:CPU fuses them into a few elementwise
loops instead of one tiny dot call each (DESIGN.md §4e). A NaN measurement component means
"missing": it gets no update and no likelihood term.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Float

_SMALL = 8  # up to this size, products are unrolled into elementwise arithmetic
LOG_2PI = math.log(2 * math.pi)


def mm(a: Array, b: Array) -> Array:
    """Matrix product over the last two axes, with broadcasting of leading axes."""
    if a.shape[-1] <= _SMALL and a.shape[-2] <= _SMALL and b.shape[-1] <= _SMALL:
        return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)
    return jnp.matmul(a, b)


def mv(a: Array, v: Array) -> Array:
    """Matrix-vector product over the last axes, with broadcasting of leading axes."""
    if a.shape[-1] <= _SMALL and a.shape[-2] <= _SMALL:
        return jnp.sum(a * v[..., None, :], axis=-1)
    return jnp.einsum("...ij,...j->...i", a, v)


def mT(a: Array) -> Array:
    return jnp.swapaxes(a, -1, -2)


def symmetrize(P: Array) -> Array:
    return 0.5 * (P + mT(P))


def predict(
    m: Float[Array, "... n"],
    P: Float[Array, "... n n"],
    Phi: Float[Array, "... n n"],
    Gamma: Float[Array, "... n q"],
):
    """x̂_{i|i−1} = Φ x̂, P_{i|i−1} = Φ P Φᵀ + Γ Γᵀ (symmetrised)."""
    return mv(Phi, m), predict_cov(P, Phi, Gamma)


def predict_cov(P, Phi, Gamma):
    return symmetrize(mm(mm(Phi, P), mT(Phi)) + mm(Gamma, mT(Gamma)))


def _mask(y, H, R, chi):
    """Missing components (NaN in y): zero row of H, unit independent noise, zero innovation."""
    obs = ~jnp.isnan(y)
    f = obs.astype(H.dtype)
    y0 = jnp.where(obs, y, 0.0)
    H = H * f[..., :, None]
    R = (
        R * f[..., :, None] * f[..., None, :]
        + jnp.eye(y.shape[-1], dtype=H.dtype) * (1 - f)[..., :, None]
    )
    return y0, H, R, chi * f, f


def spd_solve(S, B):
    """Solve S X = B for symmetric positive definite S (..., m, m); returns X and log det S."""
    m = S.shape[-1]
    if m == 1:
        s = S[..., 0, 0]
        return B / s[..., None, None], jnp.log(s)
    c = jnp.linalg.cholesky(S)
    X = jsl.cho_solve((c, True), B)
    return X, 2 * jnp.sum(jnp.log(jnp.diagonal(c, axis1=-2, axis2=-1)), -1)


def gain(P, H, R):
    """Innovation covariance Λ = H P Hᵀ + R, gain K = P Hᵀ Λ⁻¹, and log det Λ."""
    PHt = mm(P, mT(H))
    S = symmetrize(mm(H, PHt) + R)
    KT, logdet = spd_solve(S, mT(PHt))
    return S, mT(KT), logdet


def joseph_cov(P, K, H, R):
    """P_i = (I − K H) P (I − K H)ᵀ + K R Kᵀ, symmetrised."""
    n = P.shape[-1]
    A = jnp.eye(n, dtype=P.dtype) - mm(K, H)
    return symmetrize(mm(mm(A, P), mT(A)) + mm(mm(K, R), mT(K)))


def gaussian_loglik(e, S_inv_e, logdet, n_obs):
    """log N(e; 0, Λ) given Λ⁻¹e and log det Λ, for n_obs observed components (eq. (5))."""
    return -0.5 * (jnp.sum(e * S_inv_e, -1) + logdet + n_obs * LOG_2PI)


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
    Sie, _ = spd_solve(S, e[..., None])
    ll = gaussian_loglik(e, Sie[..., 0], logdet, jnp.sum(f, -1))
    return m + mv(K, e), joseph_cov(P, K, H, R), ll, e, S


# --------------------------------------------------------------------------------------------
# Square-root (QR) variants: the state covariance is carried as a factor L with P = L Lᵀ.
# Factors come from QR of stacked arrays, never from a Cholesky of a possibly singular matrix.


def tria(A: Float[Array, "... n k"]) -> Float[Array, "... n n"]:
    """A lower-triangular square factor B with B Bᵀ = A Aᵀ (QR of Aᵀ; k may be < n)."""
    n, k = A.shape[-2:]
    if k < n:
        A = jnp.concatenate([A, jnp.zeros(A.shape[:-1] + (n - k,), A.dtype)], -1)
    r = jnp.linalg.qr(mT(A), mode="r")
    return mT(r[..., :n, :])


def sqrt_predict(m, L, Phi, Gamma):
    """Predict with factors: L_{i|i−1} = tria([Φ L, Γ])."""
    return mv(Phi, m), tria(jnp.concatenate([mm(Phi, L), Gamma], -1))


def sqrt_update(m, L, y, H, Psi, chi):
    """Square-root measurement update (QR of the joint pre-array); same returns as `update`.

    Pre-array [[Ψ, H L], [0, L]] → lower-triangular [[Λ½, 0], [K̄, L_i]], K = K̄ Λ^{−½}.
    """
    mdim, n = H.shape
    obs = ~jnp.isnan(y)
    f = obs.astype(H.dtype)
    y0 = jnp.where(obs, y, 0.0)
    H = H * f[:, None]
    Psi = jnp.concatenate([Psi * f[:, None], jnp.diag(1 - f)], 1)
    chi = chi * f
    r = Psi.shape[1]
    top = jnp.concatenate([Psi, mm(H, L)], 1)
    bottom = jnp.concatenate([jnp.zeros((n, r), L.dtype), L], 1)
    B = tria(jnp.concatenate([top, bottom], 0))
    S_half = B[:mdim, :mdim]
    Kbar = B[mdim:, :mdim]
    L_new = B[mdim:, mdim:]
    e = y0 - mv(H, m) - chi
    z = jsl.solve_triangular(S_half, e, lower=True)
    d = jnp.abs(jnp.diagonal(S_half))
    ll = -0.5 * (jnp.sum(z * z) + 2 * jnp.sum(jnp.log(d)) + jnp.sum(f) * LOG_2PI)
    return m + Kbar @ z, L_new, ll, e, S_half @ S_half.T
