"""Baselines for north finding (docs/north_finding.md): running least squares and accuracy bounds.

The gyro output is modelled as

    y_i = A cos(ω t_i + K) + d + ξ_i + v_i,

A the amplitude (Earth rate times cos latitude), K the heading, d a constant bias, ξ a Wiener
drift (ξ_i = ξ_{i−1} + σ_w w_i, per-sample increment SD σ_w, ξ_0 = 0 one step before the first
measurement, as in `RandomWalk`), v white noise of SD σ_v.

* `running_lsq`: least squares on [cos ωt, sin ωt, 1] (optionally with a trend column t) over the
  first i measurements, for every i, with the heading K̂ = atan2(−b, a) and its formal SD.
* `heading_bound`: the Cramér–Rao bound on K from measurements 1..i, for every i, from the exact
  Fisher information (Kalman innovations of the derivative signal).
* `heading_bound_asymptotic`: the long-record closed form of that bound.
* `signal_parameter_bound`: the same bound for any model and any parameter that enters only
  the known signal χ (and the initial mean), from the model's own Kalman innovations (the
  north-finding example's bound for every truth it simulates; `heading_bound` is its closed
  form for the Wiener drift, and the two are tested equal).

All functions are pure JAX (jit, vmap, float32/float64) and unit-agnostic: angles in radians,
rates in any consistent unit (ω in radians per time unit of `ts`). None of them enables x64.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._filter import kalman_filter
from ._grid import dependent_params
from ._models import AbstractModel, Theta
from ._result import Result, first_failure

__all__ = [
    "LSQResult",
    "heading_bound",
    "heading_bound_asymptotic",
    "running_lsq",
    "signal_parameter_bound",
]


def _float_dtype(*xs):
    return jnp.result_type(*xs, float)


def _wrap_atan2(angle):
    """Map an atan2 result from [−π, π] to (−π, π]."""
    return jnp.where(angle <= -jnp.pi, angle + 2 * jnp.pi, angle)


# --------------------------------------------------------------------------------------------
# Running least squares


class LSQResult(eqx.Module):
    """Output of `running_lsq`; entry i uses the measurements 1..i (NaN where undetermined).

    `result`: `Result.nonfinite` if an observed measurement is ±inf, else
    `Result.undetermined` if the entry with the most measurements is NaN (too few of them, or
    a rank-deficient design), else `Result.successful`. Earlier entries are NaN while the fit
    is undetermined whatever the code says (the first p steps at least)."""

    heading: Float[Array, " T"]  # K̂ = atan2(−b, a), wrapped to (−π, π]
    heading_sd: Float[Array, " T"]  # formal SD of K̂: sqrt(s² gᵀ (XᵀX)⁻¹ g)
    amplitude: Float[Array, " T"]  # Â = hypot(a, b)
    coefficients: Float[Array, "T p"]  # [a, b, d] or [a, b, d, c] (d at t = 0, c per time unit)
    residual_sd: Float[Array, " T"]  # s = sqrt(RSS / (N − p))
    result: Result


def _sums_at(terms, obs, at):
    """Σ_{i ≤ at_s} terms[:, i] and the observed counts, for step indices `at` (S,).

    Segment sums between consecutive requested steps, then a prefix over the S segments (a
    triangular product): O(T) work, and compiled far faster than a length-T cumulative sum.
    """
    order = jnp.argsort(at)
    a = at[order]
    seg = jnp.searchsorted(a, jnp.arange(terms.shape[1]), side="left")  # S past the last
    S = at.shape[0]
    parts = jax.ops.segment_sum(terms.T, seg, num_segments=S + 1)[:S]  # (S, k)
    nseg = jax.ops.segment_sum(obs.astype(jnp.int32), seg, num_segments=S + 1)[:S]
    tri = jnp.tril(jnp.ones((S, S), terms.dtype))
    sums = jnp.matmul(tri, parts, precision=jax.lax.Precision.HIGHEST)
    counts = jnp.cumsum(nseg)
    inv = jnp.argsort(order)
    return sums[inv].T, counts[inv]


def _gram_factor(G, b, yy):
    """The upper-triangular factor R (p+1, p+1, *steps) of [X | y] from its Gram sums.

    G (p, p, *steps) = XᵀX, b (p, *steps) = Xᵀy, yy = yᵀy: R[:p, :p] = Lᵀ with L Lᵀ = XᵀX
    (Cholesky, unrolled: p ≤ 4), R[:p, p] = z = L⁻¹ Xᵀy, R[p, p] = sqrt(yᵀy − ‖z‖²) = sqrt(RSS).
    This is the R of the QR factorisation of [X | y] (up to row signs). A pivot that vanishes
    (a rank-deficient prefix) gets a zero row, which the rank test of `_lsq_outputs` rejects.
    """
    p = G.shape[0]
    zero = jnp.zeros_like(yy)
    L = [[zero] * p for _ in range(p)]
    for j in range(p):
        d = G[j, j] - sum((L[j][k] * L[j][k] for k in range(j)), zero)
        # relative to the column's own norm: rounding may leave a tiny negative pivot
        pos = d > G[j, j] * jnp.finfo(yy.dtype).eps
        ljj = jnp.sqrt(jnp.where(pos, d, 1))
        L[j][j] = jnp.where(pos, ljj, 0)
        for i in range(j + 1, p):
            acc = G[i, j] - sum((L[i][k] * L[j][k] for k in range(j)), zero)
            L[i][j] = jnp.where(pos, acc / ljj, 0)
    z = []
    for i in range(p):
        acc = b[i] - sum((L[i][k] * z[k] for k in range(i)), zero)
        z.append(jnp.where(L[i][i] > 0, acc / jnp.where(L[i][i] > 0, L[i][i], 1), 0))
    rss = jnp.maximum(yy - sum((zi * zi for zi in z), zero), 0)
    rows = [[L[j][i] if j >= i else zero for j in range(p)] + [z[i]] for i in range(p)]
    rows.append([zero] * p + [jnp.sqrt(rss)])
    return jnp.stack([jnp.stack(r) for r in rows])


def _lsq_outputs(R, n, rcond):
    """Coefficients, heading, its formal SD, amplitude and s from the factor of [X | y]."""
    p = R.shape[0] - 1
    diag = jnp.abs(jnp.diagonal(R)[:p])
    colnorm = jnp.sqrt(jnp.sum(R[:, :p] ** 2, axis=0))
    # |R_kk| / ‖X_k‖: sine of the angle between column k and the span of columns 0..k−1
    ratio = diag / jnp.where(colnorm > 0, colnorm, 1)
    ok = (n > p) & jnp.all(ratio > rcond)
    Rs = jnp.where(ok, R, jnp.eye(p + 1, dtype=R.dtype))  # keep the arithmetic finite
    # back substitution: R[:p, :p] β = R[:p, p]
    beta = [None] * p
    for i in reversed(range(p)):
        acc = Rs[i, p]
        for j in range(i + 1, p):
            acc = acc - Rs[i, j] * beta[j]
        beta[i] = acc / Rs[i, i]
    a, b = beta[0], beta[1]
    a2b2 = a * a + b * b
    a2b2 = jnp.where(a2b2 > 0, a2b2, 1)
    g = [b / a2b2, -a / a2b2] + [jnp.zeros_like(a)] * (p - 2)  # ∂K/∂a, ∂K/∂b
    # forward substitution: R[:p, :p]ᵀ u = g, so gᵀ (XᵀX)⁻¹ g = ‖u‖²
    u = [None] * p
    for i in range(p):
        acc = g[i]
        for j in range(i):
            acc = acc - Rs[j, i] * u[j]
        u[i] = acc / Rs[i, i]
    quad = sum(ui * ui for ui in u)
    dof = jnp.maximum(n - p, 1).astype(R.dtype)
    s2 = Rs[p, p] ** 2 / dof
    nan = jnp.asarray(jnp.nan, R.dtype)
    heading = jnp.where(ok, _wrap_atan2(jnp.arctan2(-b, a)), nan)
    sd = jnp.where(ok, jnp.sqrt(s2 * quad), nan)
    amp = jnp.where(ok, jnp.hypot(a, b), nan)
    coef = jnp.where(ok, jnp.stack(beta), nan)
    res = jnp.where(ok, jnp.sqrt(s2), nan)
    return heading, sd, amp, coef, res


def running_lsq(
    ys: Float[Array, " T"],
    ts: Float[Array, " T"],
    omega,
    *,
    trend: bool = False,
    rcond: float = 1e-3,
    observed=None,
    at=None,
) -> LSQResult:
    """Running least-squares heading estimate for y(t) = A cos(ωt + K) + d [+ c t] + noise.

    At every step i the model y = a cos ωt + b sin ωt + d [+ c t] is fitted by least squares to
    the measurements 1..i (NaN measurements are missing and excluded). Since
    A cos(ωt + K) = A cos K cos ωt − A sin K sin ωt, a = A cos K, b = −A sin K and

        K̂ = atan2(−b, a),   Â = hypot(a, b).

    Formal SD: with s² = RSS / (N − p) (N the number of measurements so far, p = 3 or 4) and
    g = ∇K = [b, −a, 0(, 0)] / (a² + b²),  SD(K̂) = sqrt(s² gᵀ (XᵀX)⁻¹ g).

    Computation: running Gram sums XᵀX, Xᵀy, yᵀy (cumulative sums, which XLA evaluates as a
    tree: O(ε log T) rounding, not O(ε T); with `at`, sums over the segments between the
    requested steps and a prefix over the segments) and the Cholesky factor of XᵀX, which
    is the R of the QR factorisation of [X | y]; R_{pp}² = RSS. The data are re-centred on the
    first observed measurement (an exact shift of d, undone in `coefficients`), so yᵀy is of
    the order of RSS and float32 keeps its digits. The trend column uses (t − t_1)/(t_T − t_1)
    internally (an exact reparametrisation; `coefficients` are returned in the original units).
    XᵀX depends on ts and on which measurements are observed, not on their values: with
    `observed` given and shared by a vmapped batch of records it is computed once per batch.
    A step is NaN while N ≤ p or while the design is numerically rank deficient: some
    |R_kk| / ‖X_k‖ ≤ `rcond`, the sine of the angle between column k and the span of the
    earlier ones. The default 1e-3 (for float32 and float64 alike) blanks roughly the first
    0.16 rad of the first turn (about 0.4 rad with the trend column), where the fit is
    meaningless anyway; lower it to see earlier (very uncertain) estimates in float64.

    Args:
        ys: measurements (T,); NaN = missing.
        ts: times (T,).
        omega: rotation rate ω (radians per time unit of `ts`).
        trend: add the linear trend column.
        rcond: rank threshold on |R_kk| / ‖X_k‖ (see above).
        observed: None (NaN = missing), True (every measurement observed) or a boolean (T,)
            mask; a NaN where it says observed raises an error (also under jit).
        at: optional 0-based step indices (S,): the outputs only at those steps.

    Returns:
        `LSQResult` of (T,) arrays (coefficients (T, p)), or (S,) with `at`. vmap it over
        records.
    """
    ys = jnp.asarray(ys)
    ts = jnp.asarray(ts)
    if ys.ndim != 1 or ts.shape != ys.shape:
        raise ValueError(f"ys and ts must both have shape (T,), got {ys.shape} and {ts.shape}")
    if observed is not None and observed is not True:
        if isinstance(observed, bool | int | float | str):
            raise ValueError(f"observed must be None, True or a boolean mask, got {observed!r}")
        observed = jnp.asarray(observed)
        if observed.dtype != jnp.bool_ or observed.shape != ys.shape:
            raise ValueError(
                f"observed must be a boolean mask of shape {ys.shape}, got "
                f"{observed.dtype} {observed.shape}"
            )
    if at is not None:
        at = jnp.asarray(at)
        if at.ndim != 1 or not jnp.issubdtype(at.dtype, jnp.integer):
            raise ValueError(f"at must be a 1-D array of step indices, got {at.dtype} {at.shape}")
    complete = observed is True
    return _running_lsq(ys, ts, omega, None if complete else observed, at, trend, rcond, complete)


@eqx.filter_jit  # (not jax.jit: eqx.error_if reports its message only under filter_jit)
def _running_lsq(ys, ts, omega, observed, at, trend, rcond, complete):
    dtype = _float_dtype(ys, ts)
    ys = ys.astype(dtype)
    ts = ts.astype(dtype)
    omega = jnp.asarray(omega, dtype)
    p = 4 if trend else 3
    if complete:
        obs = jnp.ones(ys.shape, bool)
        ys = eqx.error_if(ys, jnp.any(jnp.isnan(ys)), "ys holds NaN but observed=True")
    elif observed is None:
        obs = ~jnp.isnan(ys)
    else:
        obs = observed
        ys = eqx.error_if(ys, jnp.any(jnp.isnan(ys) & obs), "ys holds NaN where observed")
    # ts and the mask are often compile-time constants (a simulated study): without the
    # barrier XLA constant-folds the cumulative sums, which its folder evaluates in O(T²)
    # (tens of seconds of compile time at T = 3e4)
    ts, obs = jax.lax.optimization_barrier((ts, obs))
    w = obs.astype(dtype)
    cols = [jnp.cos(omega * ts), jnp.sin(omega * ts), jnp.ones_like(ts)]
    t0 = ts[0]
    span = ts[-1] - ts[0]
    span = jnp.where(span != 0, span, 1)
    if trend:
        cols.append((ts - t0) / span)
    X = jnp.stack(cols) * w  # (p, T), zero rows where missing
    first = jnp.argmax(obs)
    y_ref = jnp.where(obs[first], ys[first], 0)  # absorbed by the constant column
    yc = jnp.where(obs, ys - y_ref, 0)
    iu = [(i, j) for i in range(p) for j in range(i, p)]
    terms = jnp.concatenate([jnp.stack([X[i] * X[j] for i, j in iu]), X * yc, (yc * yc)[None]])
    if at is None:
        sums = jnp.cumsum(terms, axis=1)  # one tree-ordered cumulative sum for all of them
        counts = jnp.cumsum(obs.astype(jnp.int32))
        # a missing step repeats the last observed step's sums exactly (the tree-ordered
        # cumsum would round the same sum differently at different positions)
        idx = jax.lax.cummax(jnp.where(obs, jnp.arange(ys.shape[0]), 0))
        sums, counts = sums[:, idx], counts[idx]
    else:
        sums, counts = _sums_at(terms, obs, at)
    nG = len(iu)
    gram, b, yy = sums[:nG], sums[nG : nG + p], sums[-1]
    G = [[None] * p for _ in range(p)]
    for k, (i, j) in enumerate(iu):
        G[i][j] = G[j][i] = gram[k]
    R = _gram_factor(jnp.stack([jnp.stack(r) for r in G]), b, yy)
    outs = jax.vmap(_lsq_outputs, in_axes=(-1, 0, None))(R, counts, rcond)
    heading, sd, amp, coef, res = outs
    coef = coef.reshape(-1, p)
    coef = coef.at[:, 2].add(jnp.where(jnp.isnan(coef[:, 2]), 0, y_ref))
    if trend:  # β_t' multiplies (t − t0)/span: c = β_t'/span, d(t=0) = β_1 − c t0
        c = coef[:, 3] / span
        coef = jnp.stack([coef[:, 0], coef[:, 1], coef[:, 2] - c * t0, c], axis=-1)
    code = first_failure(
        (jnp.any(obs & ~jnp.isfinite(ys)), Result.nonfinite),
        (jnp.isnan(heading[jnp.argmax(counts)]), Result.undetermined),
    )
    return LSQResult(heading, sd, amp, coef, res, code)


# --------------------------------------------------------------------------------------------
# Cramér–Rao bounds


def _wiener_innovations(signals, sigma_v, sigma_w):
    """Innovations E (T, k) and variances Λ (T,) of the scalar Kalman filter for ξ + v.

    Noise model z_i = ξ_i + v_i, ξ_i = ξ_{i−1} + σ_w w_i, ξ_0 = 0: P⁻_i = P_{i−1} + σ_w²,
    Λ_i = P⁻_i + σ_v², gain k_i = P⁻_i/Λ_i, P_i = P⁻_i σ_v²/Λ_i; each column of `signals` (T, k)
    is filtered as a measurement sequence with zero prior mean. Then for any two columns a, b,
    aᵀ Σ₀⁻¹ b = Σ_i E_a,i E_b,i / Λ_i over any prefix (innovation form of Σ₀ = L D Lᵀ).
    """
    dtype = signals.dtype
    q = jnp.asarray(sigma_w, dtype) ** 2
    r = jnp.asarray(sigma_v, dtype) ** 2

    def step(carry, z):
        m, P = carry
        Pp = P + q
        lam = Pp + r
        e = z - m
        k = Pp / lam
        return (m + k * e, Pp * r / lam), (e, lam)

    init = (jnp.zeros(signals.shape[1:], dtype), jnp.zeros((), dtype))
    _, (E, lam) = jax.lax.scan(step, init, signals)
    return E, lam


def heading_bound(
    ts: Float[Array, " T"],
    amplitude,
    omega,
    sigma_v,
    sigma_w=0.0,
    bias_sd=float("inf"),
    *,
    heading=None,
    n_headings: int = 8,
) -> Float[Array, " T"]:
    """Cramér–Rao bound (SD, radians) on the heading K from the measurements 1..i, every i.

    Model y_i = A cos(ω t_i + K) + d + ξ_i + v_i with known A, ω, σ_v, σ_w, σ_d: d ~ N(0, σ_d²)
    a random constant (`bias_sd`; inf = a diffuse, completely unknown bias, as LSQ assumes),
    ξ a Wiener drift with per-sample increment SD σ_w starting at ξ_0 = 0 one step before t_1,
    v white with SD σ_v > 0. Then y ~ N(μ(K), Σ) with Σ = Σ₀ + σ_d² 11ᵀ independent of K,
    Σ₀ = cov(ξ + v), and the exact Fisher information is

        J_i(K) = sᵀ Σ⁻¹ s over the first i samples,   s_j = ∂μ_j/∂K = −A sin(ω t_j + K).

    It is computed with the Woodbury identity for the bias,

        J = S_ss − σ_d² S_s1² / (1 + σ_d² S_11)      (σ_d = ∞: J = S_ss − S_s1²/S_11),

    where S_ab = aᵀ Σ₀⁻¹ b = Σ_j E_a,j E_b,j / Λ_j are running sums over the Kalman innovations
    E of the drift filter run on the signals s and 1 (the filter is linear, so its innovations
    of a deterministic signal whiten it). This equals the 2-state [d, ξ] filter run on s.

    J depends (weakly, through the finite record) on K, with period π. With `heading` given
    (scalar or array of K values) the bound is averaged over those; by default over
    `n_headings` values equally spaced in [0, π). The average is taken over the variance:
    returns sqrt(mean_K 1/J_i(K)) with shape (T,). Entries where J = 0 (e.g. the first step
    with a diffuse bias) are inf.
    """
    ts = jnp.asarray(ts)
    if ts.ndim != 1:
        raise ValueError(f"ts must have shape (T,), got {ts.shape}")
    dtype = _float_dtype(ts, amplitude, omega, sigma_v, sigma_w)
    ts = ts.astype(dtype)
    A = jnp.asarray(amplitude, dtype)
    omega = jnp.asarray(omega, dtype)
    if heading is None:
        Ks = jnp.arange(n_headings, dtype=dtype) * (jnp.pi / n_headings)
    else:
        Ks = jnp.atleast_1d(jnp.asarray(heading, dtype))
        if Ks.ndim != 1:
            raise ValueError(f"heading must be a scalar or 1-D, got shape {Ks.shape}")
    sv, sw, sd = (jnp.asarray(x, dtype) for x in (sigma_v, sigma_w, bias_sd))
    return _heading_bound(ts, A, omega, sv, sw, sd, Ks)


@jax.jit
def _heading_bound(ts, A, omega, sigma_v, sigma_w, bias_sd, Ks):
    dtype = ts.dtype
    s = -A * jnp.sin(omega * ts[:, None] + Ks[None, :])  # (T, k)
    signals = jnp.concatenate([s, jnp.ones_like(ts)[:, None]], axis=1)
    E, lam = _wiener_innovations(signals, sigma_v, sigma_w)
    Es, E1 = E[:, :-1], E[:, -1:]
    S_ss = jnp.cumsum(Es * Es / lam[:, None], axis=0)
    S_s1 = jnp.cumsum(Es * E1 / lam[:, None], axis=0)
    S_11 = jnp.cumsum(E1 * E1 / lam[:, None], axis=0)
    sd2 = jnp.asarray(bias_sd, dtype) ** 2
    finite = jnp.isfinite(sd2)
    sd2_safe = jnp.where(finite, sd2, 0)
    corr = jnp.where(
        finite,
        sd2_safe * S_s1**2 / (1 + sd2_safe * S_11),
        S_s1**2 / jnp.where(S_11 > 0, S_11, 1),
    )
    J = jnp.maximum(S_ss - corr, 0)
    inv = jnp.where(J > 0, 1 / jnp.where(J > 0, J, 1), jnp.inf)
    return jnp.sqrt(jnp.mean(inv, axis=1))


def heading_bound_asymptotic(duration, dt, amplitude, omega, sigma_v, sigma_w=0.0):
    """Long-record approximation of `heading_bound` (SD, radians), for uniform sampling.

    With N = duration/dt samples,

        var(K̂) ≈ 2 (σ_v² + σ_w² / (4 sin²(ω Δt / 2))) / (N A²):

    the noise spectral density of ξ + v at the rotation frequency (per sample; the Wiener
    part's is σ_w²/|1 − e^{−iωΔt}|²) divided by the signal power N A²/2. With σ_w = 0 this is
    the white-noise bound 2σ_v²/(N A²). The bias costs nothing asymptotically (it is at zero
    frequency). Broadcasts over array arguments (e.g. several durations).
    """
    dtype = _float_dtype(duration, dt, amplitude, omega, sigma_v, sigma_w)
    duration, dt, A, omega, sv, sw = (
        jnp.asarray(x, dtype) for x in (duration, dt, amplitude, omega, sigma_v, sigma_w)
    )
    n = duration / dt
    den = 4 * jnp.sin(omega * dt / 2) ** 2
    drift = jnp.where(sw == 0, 0, sw**2 / jnp.where(den > 0, den, 1))
    return jnp.sqrt(2 * (sv**2 + drift) / (n * A**2))


def signal_parameter_bound(
    model: AbstractModel,
    theta: Theta,
    name: str,
    ts: Float[Array, " T"],
    values: Float[Array, " k"],
) -> Float[Array, " T"]:
    """Cramér–Rao bound (SD) on θ[name] from the measurements 1..i, every i, averaged over
    `values` of it in the variance: sqrt(mean_v 1/J_i(v)), shape (T,).

    For a parameter that enters only χ (and the mean of x0), y ~ N(μ(θ), Σ) with Σ
    independent of it, and the Kalman innovations e_j of the model whiten the data exactly:

        J_i = Σ_{j ≤ i} (∂e_j/∂θ)ᵀ Λ_j⁻¹ (∂e_j/∂θ),

    with Λ_j the innovation covariance (the same for every value) and ∂e/∂θ independent of the
    data (forward-mode derivative of the filter run on zeros). A parameter that enters Φ, Γ,
    H, Ψ or P0 is refused (its Fisher information has a covariance term this omits). Entries
    where J = 0 are inf. `theta` holds the model's other parameters.
    """
    ts = jnp.asarray(ts)
    if ts.ndim != 1:
        raise ValueError(f"ts must have shape (T,), got {ts.shape}")
    values = jnp.atleast_1d(jnp.asarray(values, ts.dtype))
    if values.ndim != 1:
        raise ValueError(f"values must be a scalar or 1-D, got shape {values.shape}")
    theta = {k: jnp.asarray(v, ts.dtype) for k, v in dict(theta).items()}
    m = model.check({**theta, name: values[0]})["m"]
    zeros = jnp.zeros((ts.shape[0], m), ts.dtype)

    t = ts[0]
    covariance_side = dependent_params(
        lambda th: (model.transition(th, t, t), model.observation(th, t), model.initial(th)[1]),
        {**theta, name: values[0]},
    )
    if name in covariance_side:
        raise ValueError(
            f"name {name!r} enters the model's Φ, Γ, H, Ψ or P0; the bound here is for a "
            "parameter of the known signal χ (and the initial mean) only"
        )

    def filt(v):
        return kalman_filter(model, {**theta, name: v}, zeros, ts)

    lam_inv = jnp.linalg.inv(filt(values[0]).innovation_covariances)  # the same for every v

    def info(v):
        de = jax.jacfwd(lambda k: filt(k).innovations)(v)  # (T, m)
        return jnp.cumsum(jnp.einsum("ti,tij,tj->t", de, lam_inv, de))

    J = jax.vmap(info)(values)
    inv = jnp.where(J > 0, 1 / jnp.where(J > 0, J, 1), jnp.inf)
    return jnp.sqrt(jnp.mean(inv, axis=0))
