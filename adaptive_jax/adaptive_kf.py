"""Adaptive Kalman filter baselines: noise statistics estimated on line (the paper's §2 review).

All three run the Kalman filter of a nominal model (eqs (2)-(3) at θ: Φ, Γ, H, χ, x0, P0) and
replace its noise covariances by running estimates from the innovations
e_i = y_i − H x̂_{i|i−1} − χ:

* `sage_husa`: recursive noise statistics with a forgetting factor b (Sage & Husa 1969), weight
  d_i = (1 − b)/(1 − bⁱ) (b = 1: d_i = 1/i, the running mean):
      R̂_i = (1 − d_i) R̂_{i−1} + d_i (e_i e_iᵀ − H P_{i|i−1} Hᵀ),
      Q̂ˣ_i = (1 − d_i) Q̂ˣ_{i−1} + d_i (K_i e_i e_iᵀ K_iᵀ + P_i − Φ P_{i−1} Φᵀ);
* `covariance_matching`: innovation-based covariance matching over a sliding window of N
  steps (Mehra 1972; the Myers–Tapley 1976 window estimator with the window mean removed):
      R̂_i = 1/(N−1) Σ_j (e_j − ē)(e_j − ē)ᵀ − 1/N Σ_j H P_{j|j−1} Hᵀ,
      Q̂ˣ_i = 1/(N−1) Σ_j (q_j − q̄)(q_j − q̄)ᵀ − 1/N Σ_j (Φ P_{j−1} Φᵀ − P_j),  q_j = K_j e_j;
* `vb_akf`: the variational-Bayes adaptive filter for an unknown diagonal measurement noise
  (Särkkä & Nummenmaa 2009): R = diag(σ²_k), σ²_k ~ Inv-Gamma(α_k, β_k), spread by
  α⁻ = ρ α, β⁻ = ρ β between steps, and the update iterated to a fixed point:
      x̂, P ← Kalman update with R = diag(β/α);
      α = α⁻ + ½,  β = β⁻ + ½ (y − H x̂ − χ)² + ½ diag(H P Hᵀ).

Process noise: the state covariance Q̂ˣ is kept in the model's noise space, Q̂ˣ = Γ diag(q̂) Γᵀ
with q̂ (q,) the variance scale of each noise input relative to the nominal Γ (q̂ = 1: the
nominal model); each step's estimate is projected onto it, q̂ ← diag(Γ⁺ Q̂ˣ Γ⁺ᵀ), Γ⁺ the
pseudo-inverse. The recursive estimates can leave the positive cone (their noise is large
early on): an R̂ that is not positive definite is replaced by the previous one (Sage–Husa:
by the positive update (1 − d) R̂ + d e eᵀ), a negative q̂ by 0, and each replacement is
counted in `n_fixed` — never a silent NaN.

Each function is pure JAX (jit, vmap over records, usable as a `monte_carlo` run function) and
does not enable x64. A measurement with any NaN component is skipped (no update, statistics
unchanged).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from . import _kalman as kf
from ._filter import as_records, time_steps
from ._models import AbstractModel, Theta
from ._result import Result, first_failure

__all__ = ["AdaptiveKFResult", "covariance_matching", "sage_husa", "vb_akf"]


class AdaptiveKFResult(eqx.Module):
    """Output of an adaptive Kalman filter over T measurements (state n, m outputs, q noises)."""

    means: Float[Array, "T n"]  # x̂_i
    covariances: Float[Array, "T n n"]  # P_i, as the filter computes it
    R: Float[Array, "T m m"]  # measurement-noise covariance estimate after step i
    q: Float[Array, "T q"] | None  # process-noise variance scales q̂ (None: not estimated)
    R_sd: Float[Array, "T m"] | None  # posterior SD of diag R (VB only)
    n_fixed: Int[Array, ""]  # estimates replaced to keep them positive (module docstring)
    # `Result.nonfinite` if any x̂_i or P_i is not finite, else `Result.corrected` if
    # n_fixed > 0, else `Result.successful`
    result: Result


def _finish(xs, Ps, Rs, qs, R_sd, n_fixed) -> AdaptiveKFResult:
    bad = ~(jnp.all(jnp.isfinite(xs)) & jnp.all(jnp.isfinite(Ps)))
    code = first_failure((bad, Result.nonfinite), (n_fixed > 0, Result.corrected))
    return AdaptiveKFResult(xs, Ps, Rs, qs, R_sd, n_fixed, code)


def _setup(model, theta, ys, ts):
    dims = model.check(theta)
    ys, ts = as_records(ys, ts, dims["m"])
    x0, P0 = model.initial(theta)
    dtype = ys.dtype  # the record's precision decides (float32 records run in float32)
    return dims, ys.astype(dtype), ts.astype(dtype), x0.astype(dtype), P0.astype(dtype)


def _mats(model, theta, t, dt, dtype):
    Phi, Gamma = model.transition(theta, t, dt)
    H, Psi = model.observation(theta, t)
    chi = model.chi(theta, t)
    return tuple(jnp.asarray(a).astype(dtype) for a in (Phi, Gamma, H, Psi, chi))


def _is_pd(R):
    return jnp.all(jnp.linalg.eigvalsh(kf.symmetrize(R)) > 0)


def _project_q(Qx, Gamma):
    """diag(Γ⁺ Qˣ Γ⁺ᵀ): the per-noise variance scales closest to Qˣ."""
    Gp = jnp.linalg.pinv(Gamma)
    return jnp.diagonal(Gp @ Qx @ Gp.T)


def _initial_R(R0, Psi0, m, dtype):
    if R0 is None:
        return (Psi0 @ Psi0.T).astype(dtype)
    R0 = jnp.asarray(R0, dtype)
    R0 = jnp.reshape(R0, (1, 1)) if R0.ndim == 0 else R0
    if R0.shape != (m, m):
        raise ValueError(f"R0 must have shape ({m}, {m}), got {R0.shape}")
    return R0


def _kalman_step(x, P, y, Phi, Gamma, H, R, chi, qscale):
    xp = Phi @ x
    Pp = kf.symmetrize(Phi @ P @ Phi.T + (Gamma * qscale) @ Gamma.T)
    e = y - H @ xp - chi
    S, K, _ = kf.gain(Pp, H, R)
    return xp, Pp, e, S, K


def _scan_noise_estimates(step, init, ys, ts, estimate_q: bool) -> AdaptiveKFResult:
    """Run a Sage–Husa / covariance-matching step over the record; the carry is
    (x, P, R, q, ..., n_fixed) and the step outputs (x, P, R, q)."""
    (*_, nfix), (xs, Ps, Rs, qs) = jax.lax.scan(step, init, (ys, ts, time_steps(ts)))
    return _finish(xs, Ps, Rs, qs if estimate_q else None, None, nfix)


def _positive_q(q_est, q_old, ready=True):
    """q̂ held on q ≥ 0 (each negative entry set to 0 and counted); q_old while not ready."""
    fixed = jnp.sum(ready & (q_est < 0)).astype(jnp.int32)
    return jnp.where(ready, jnp.maximum(q_est, 0), q_old), fixed


def _skip_missing(y, new, old):
    """The carry after a step: `new`, or `old` (prediction only, statistics unchanged) when
    the measurement has a NaN component."""
    obs = jnp.all(~jnp.isnan(y))
    return jax.tree.map(lambda a, o: jnp.where(obs, a, o), new, old)


def _check_options(name, value, ok, want):
    if not ok:
        raise ValueError(f"{name} must be {want}, got {value!r}")


@eqx.filter_jit
def sage_husa(
    model: AbstractModel,
    theta: Theta,
    ys: Float[Array, "T m"],
    ts: Float[Array, " T"],
    *,
    forgetting: float = 0.99,
    estimate_q: bool = True,
    R0=None,
) -> AdaptiveKFResult:
    """Sage–Husa adaptive Kalman filter (module docstring), forgetting factor b in (0, 1].

    R̂ starts at `R0` (default the nominal ΨΨᵀ), q̂ at 1; `estimate_q=False` keeps the nominal
    process noise. Returns `AdaptiveKFResult` (R_sd None). ValueError on b outside (0, 1].
    """
    _check_options("forgetting", forgetting, 0 < forgetting <= 1, "in (0, 1]")
    dims, ys, ts, x0, P0 = _setup(model, theta, ys, ts)
    dtype = ys.dtype
    b = jnp.asarray(forgetting, dtype)
    _, _, _, Psi0, _ = _mats(model, theta, ts[0], ts[0], dtype)
    R = _initial_R(R0, Psi0, dims["m"], dtype)
    q = jnp.ones(dims["q"], dtype)

    def step(carry, inp):
        x, P, R, q, i, nfix = carry
        y, t, dt = inp
        Phi, Gamma, H, _, chi = _mats(model, theta, t, dt, dtype)
        d = jnp.where(b < 1, (1 - b) / (1 - b ** (i + 1)), 1 / (i + 1))
        xp, Pp, e, _, _ = _kalman_step(x, P, y, Phi, Gamma, H, R, chi, q)
        ee = jnp.outer(e, e)
        R_new = (1 - d) * R + d * (ee - H @ Pp @ H.T)
        pd = _is_pd(R_new)
        R_new = jnp.where(pd, R_new, (1 - d) * R + d * ee)
        _, K, _ = kf.gain(Pp, H, R_new)
        xn = xp + K @ e
        Pn = kf.joseph_cov(Pp, K, H, R_new)
        fixed = (~pd).astype(jnp.int32)
        if estimate_q:
            Qx = K @ ee @ K.T + Pn - Phi @ P @ Phi.T
            q_new, fixed_q = _positive_q((1 - d) * q + d * _project_q(Qx, Gamma), q)
            fixed = fixed + fixed_q
        else:
            q_new = q
        carry = _skip_missing(
            y, (xn, Pn, R_new, q_new, i + 1, nfix + fixed), (xp, Pp, R, q, i, nfix)
        )
        return carry, carry[:4]

    init = (x0, P0, R, q, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    return _scan_noise_estimates(step, init, ys, ts, estimate_q)


@eqx.filter_jit
def covariance_matching(
    model: AbstractModel,
    theta: Theta,
    ys: Float[Array, "T m"],
    ts: Float[Array, " T"],
    *,
    window: int = 100,
    estimate_q: bool = True,
    R0=None,
) -> AdaptiveKFResult:
    """Innovation-based covariance matching over a sliding window of `window` steps (Mehra;
    Myers–Tapley window estimator, module docstring).

    Until the window is full the filter runs on R̂0 and q̂ = 1 (a window's estimate from a few
    steps is noise, and fed back it can drive the filter off). Returns `AdaptiveKFResult`
    (R_sd None). ValueError on window < 2.
    """
    _check_options("window", window, isinstance(window, int) and window >= 2, "an int >= 2")
    dims, ys, ts, x0, P0 = _setup(model, theta, ys, ts)
    dtype = ys.dtype
    m, n, nq = dims["m"], dims["n"], dims["q"]
    _, _, _, Psi0, _ = _mats(model, theta, ts[0], ts[0], dtype)
    R = _initial_R(R0, Psi0, m, dtype)
    q = jnp.ones(nq, dtype)
    N = window

    def windowed(buf_v, buf_c, count):
        """Myers–Tapley: sample covariance of v (mean removed) minus the mean of c."""
        c = jnp.maximum(count, 1).astype(dtype)
        vbar = jnp.sum(buf_v, 0) / c
        S = (jnp.einsum("ji,jk->ik", buf_v, buf_v) - c * jnp.outer(vbar, vbar)) / jnp.maximum(
            c - 1, 1
        )
        return S - jnp.sum(buf_c, 0) / c

    def step(carry, inp):
        x, P, R, q, bufs, i, nfix = carry
        y, t, dt = inp
        be, bhph, bq, bdp = bufs
        Phi, Gamma, H, _, chi = _mats(model, theta, t, dt, dtype)
        xp, Pp, e, _, K = _kalman_step(x, P, y, Phi, Gamma, H, R, chi, q)
        xn = xp + K @ e
        Pn = kf.joseph_cov(Pp, K, H, R)
        slot = i % N
        be, bhph = be.at[slot].set(e), bhph.at[slot].set(H @ Pp @ H.T)
        bq, bdp = bq.at[slot].set(K @ e), bdp.at[slot].set(Phi @ P @ Phi.T - Pn)
        count = jnp.minimum(i + 1, N)
        ready = count >= N
        R_new = kf.symmetrize(windowed(be, bhph, count))
        ok = ready & _is_pd(R_new)
        R_new = jnp.where(ok, R_new, R)
        fixed = (ready & ~ok).astype(jnp.int32)
        if estimate_q:
            q_new, fixed_q = _positive_q(_project_q(windowed(bq, bdp, count), Gamma), q, ready)
            fixed = fixed + fixed_q
        else:
            q_new = q
        new = (xn, Pn, R_new, q_new, (be, bhph, bq, bdp), i + 1, nfix + fixed)
        carry = _skip_missing(y, new, (xp, Pp, R, q, bufs, i, nfix))
        return carry, carry[:4]

    bufs = (
        jnp.zeros((N, m), dtype),
        jnp.zeros((N, m, m), dtype),
        jnp.zeros((N, n), dtype),
        jnp.zeros((N, n, n), dtype),
    )
    init = (x0, P0, R, q, bufs, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
    return _scan_noise_estimates(step, init, ys, ts, estimate_q)


@eqx.filter_jit
def vb_akf(
    model: AbstractModel,
    theta: Theta,
    ys: Float[Array, "T m"],
    ts: Float[Array, " T"],
    *,
    rho: float = 1.0,
    iterations: int = 5,
    alpha0: float = 1.0,
    R0=None,
) -> AdaptiveKFResult:
    """Variational-Bayes adaptive Kalman filter, unknown diagonal R (Särkkä–Nummenmaa 2009).

    Prior σ²_k ~ Inv-Gamma(α0, β0) with β0 = α0 · diag(R0) (default R0: the nominal ΨΨᵀ);
    ρ in (0, 1] spreads the noise posterior between steps (1: a constant R); `iterations`
    fixed-point iterations per step. The process noise is the nominal model's. Returns
    `AdaptiveKFResult` with R = diag(β/α) and R_sd the Inv-Gamma posterior SD
    β/((α − 1)√(α − 2)) (inf while α ≤ 2). ValueError on ρ outside (0, 1] or iterations < 1.
    """
    _check_options("rho", rho, 0 < rho <= 1, "in (0, 1]")
    _check_options(
        "iterations", iterations, isinstance(iterations, int) and iterations >= 1, "an int >= 1"
    )
    _check_options("alpha0", alpha0, alpha0 > 0, "> 0")
    dims, ys, ts, x0, P0 = _setup(model, theta, ys, ts)
    dtype = ys.dtype
    _, _, _, Psi0, _ = _mats(model, theta, ts[0], ts[0], dtype)
    R = _initial_R(R0, Psi0, dims["m"], dtype)
    alpha = jnp.full(dims["m"], alpha0, dtype)
    beta = alpha * jnp.diagonal(R)
    ones_q = jnp.ones(dims["q"], dtype)

    def step(carry, inp):
        x, P, alpha, beta = carry
        y, t, dt = inp
        Phi, Gamma, H, _, chi = _mats(model, theta, t, dt, dtype)
        am, bm = rho * alpha, rho * beta
        xp = Phi @ x
        Pp = kf.symmetrize(Phi @ P @ Phi.T + (Gamma * ones_q) @ Gamma.T)
        a_new = am + 0.5

        def iterate(_, xb):
            _, _, b = xb
            Rk = jnp.diag(b / a_new)
            _, K, _ = kf.gain(Pp, H, Rk)
            xn = xp + K @ (y - H @ xp - chi)
            Pn = kf.joseph_cov(Pp, K, H, Rk)
            r = y - H @ xn - chi
            return xn, Pn, bm + 0.5 * r**2 + 0.5 * jnp.diagonal(H @ Pn @ H.T)

        xn, Pn, b_new = jax.lax.fori_loop(0, iterations, iterate, (xp, Pp, bm))
        carry = _skip_missing(y, (xn, Pn, a_new, b_new), (xp, Pp, am, bm))
        return carry, carry

    init = (x0, P0, alpha, beta)
    _, (xs, Ps, alphas, betas) = jax.lax.scan(step, init, (ys, ts, time_steps(ts)))
    Rdiag = betas / alphas
    sd = jnp.where(
        alphas > 2, betas / ((alphas - 1) * jnp.sqrt(jnp.where(alphas > 2, alphas - 2, 1))), jnp.inf
    )
    Rs = jax.vmap(jnp.diag)(Rdiag)
    return _finish(xs, Ps, Rs, None, sd, jnp.zeros((), jnp.int32))
