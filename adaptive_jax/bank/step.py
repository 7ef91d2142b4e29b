"""One time step of one hypothesis' sub-bank, per kernel, and the node log-likelihoods.

Carries lay matrix/vector axes first and node axes last (see `_kalman`). Both kernels share
one covariance half (`_covariance_step`: Φ, Γ, H, R at the step, the observed components,
P_{i|i−1}, Λ⁻¹, the gain, log det Λ and the Joseph update), which reads no data when the
observed components are given: under vmap over records sharing them it is computed once per
batch.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _kalman as kf
from .plans import NodeArrays, Plan, over_cov, over_nodes, theta_any


class SharedCarry(eqx.Module):
    """The shared path's carry of one hypothesis."""

    x: Array  # (n, Mc, Mm) filtered state mean per node
    P: Array  # (n, n, Mc) filtered covariance per covariance node
    ll: Array  # (Mc, Mm) cumulative log-likelihood minus `scale`
    scale: Array  # () running max subtracted from ll (keeps float32 digits)
    scale_c: Array | None = None  # () Kahan compensation: the sum is scale − scale_c


class RegressionCarry(eqx.Module):
    """The regression path's carry of one hypothesis (data column, regressor columns, sums)."""

    xd: Array  # (n, Mc) state mean of the filter run on the data
    X: Array  # (n, p, Mc) response of the state mean to each regressor column
    P: Array  # (n, n, Mc)
    s00: Array  # (Mc,)  Σ e0ᵀ Λ⁻¹ e0
    s0: Array  # (p, Mc) Σ Eᵀ Λ⁻¹ e0
    S: Array  # (p, p, Mc) Σ Eᵀ Λ⁻¹ E
    c: Array  # (Mc,)  Σ (log det Λ + m_obs log 2π)
    # Kahan compensations of the four sums (each sum is value − compensation; see
    # `kf.kahan_add`): without them float32 drifts by tens of nats over 3e4 steps
    s00_c: Array | None = None  # (Mc,)
    s0_c: Array | None = None  # (p, Mc)
    S_c: Array | None = None  # (p, p, Mc)
    c_c: Array | None = None  # (Mc,)
    # plain local sums of s00 and s0 inside a sub-block of steps (`with_local_sums`): one
    # compensated addition per sub-block instead of one per step on the batched data sums
    s00_l: Array | None = None  # (Mc,)
    s0_l: Array | None = None  # (p, Mc)


def init_carry(plan: Plan, arrs: NodeArrays) -> SharedCarry | RegressionCarry:
    """The carry before the first measurement: x̄_0 and P_0 at every node, zero sums."""
    model = arrs.model
    dtype = arrs.log_prior.dtype
    P0 = over_cov(arrs, lambda th: model.initial(th)[1]).astype(dtype)
    Mc, n, p = plan.Mc, plan.n, plan.p
    if plan.regression:
        xd = over_cov(arrs, lambda th: model.initial(th)[0]).astype(dtype)
        z = jnp.zeros((Mc,), dtype)
        zp = jnp.zeros((p, Mc), dtype)
        zpp = jnp.zeros((p, p, Mc), dtype)
        return RegressionCarry(xd, jnp.zeros((n, p, Mc), dtype), P0, z, zp, zpp, z, z, zp, zpp, z)
    x0 = over_nodes(arrs, lambda th: model.initial(th)[0]).astype(dtype)
    zero = jnp.zeros((), dtype)
    return SharedCarry(x0, P0, jnp.zeros((Mc, plan.Mm), dtype), zero, zero)


def kadd(total, comp, x):
    """Compensated running sum (plain when the carry holds no compensation)."""
    if comp is None:
        return total + x, None
    return kf.kahan_add(total, comp, x)


def ksum(total, comp):
    """The value of a compensated sum (total − compensation)."""
    return total if comp is None else total - comp


def cov_matrices(arrs: NodeArrays, t, dt):
    """Φ (n, n, Mc), Γ (n, q, Mc), H (m, n, Mc), R = ΨΨᵀ (m, m, Mc) at this step."""
    model = arrs.model

    def one(th):
        Phi, Gamma = model.transition(th, t, dt)
        H, Psi = model.observation(th, t)
        return Phi, Gamma, H, kf.mm(Psi, kf.mT(Psi))

    return over_cov(arrs, one)


def predicted_cov(arrs: NodeArrays, P, t, dt):
    """Φ_i (n, n, Mc) and P_{i|i−1} = Φ P Φᵀ + Γ Γᵀ (n, n, Mc) from the filtered P (n, n, Mc)."""
    dtype = arrs.log_prior.dtype
    Phi, Gamma, _, _ = (a.astype(dtype) for a in cov_matrices(arrs, t, dt))
    return Phi, kf.predict_cov(P, Phi, Gamma)


class _CovStep(NamedTuple):
    """The covariance half of one step (no data in it when the observed components are given)."""

    Phi: Array  # (n, n, Mc)
    Pp: Array  # (n, n, Mc) P_{i|i−1}
    Hm: Array  # (m, n, Mc) H with unobserved rows zeroed
    f: Array | None  # (m,) 1.0 where observed, 0.0 where missing; None: all observed
    nobs: Array  # () number of observed components
    S_inv: Array  # (m, m, Mc) Λ⁻¹
    K: Array  # (n, m, Mc) gain
    logdet: Array  # (Mc,) log det Λ
    P: Array  # (n, n, Mc) filtered covariance (Joseph form)


def _covariance_step(plan: Plan, arrs: NodeArrays, P, y, t, dt, obs) -> _CovStep:
    """Predict P, the gain, Λ⁻¹ and log det Λ over the observed components (see `step_one`)."""
    dtype = arrs.log_prior.dtype
    Phi, Gamma, H, R = (a.astype(dtype) for a in cov_matrices(arrs, t, dt))
    if obs is True:
        Hm, Rm, f = H, R, None
        nobs = jnp.asarray(plan.m, dtype)
    else:
        mask = ~jnp.isnan(y) if obs is None else obs
        zero = jnp.zeros((plan.m,), dtype)  # the data stay out of the covariance half
        _, Hm, Rm, _, f = kf.mask_observed(mask, zero, H, R, zero)
        nobs = jnp.sum(f)
    Pp = kf.predict_cov(P, Phi, Gamma)
    S, K, logdet = kf.gain(Pp, Hm, Rm)
    S_inv, _ = kf.spd_solve(S, kf.eye_like(plan.m, S))
    S_inv = kf.symmetrize(jnp.broadcast_to(S_inv, S.shape))
    return _CovStep(Phi, Pp, Hm, f, nobs, S_inv, K, logdet, kf.joseph_cov(Pp, K, Hm, Rm))


def _observed_data(y, obs):
    """y with its missing components set to 0 (they are multiplied by zero rows of H)."""
    if obs is True:
        return y
    return jnp.where(~jnp.isnan(y) if obs is None else obs, y, 0.0)


def regression_cov_step(plan: Plan, arrs: NodeArrays, carry: RegressionCarry, t, dt, y=None,
                        obs=None):  # fmt: skip
    """The data-free half of one regression-path step: P, the regressor columns' recursion X
    and their sums S and c (the data fields of `carry` pass through untouched).

    Returns the new carry and the step's covariance half (`_CovStep`: Φ, H_obs, K, Λ⁻¹, …)
    with Eᵀ (p, m, Mc), the coefficients of the data column's recursion: x̂_d ← Φ x̂_d + K e0
    with e0 = y_obs − H_obs Φ x̂_d, s00 += e0ᵀ Λ⁻¹ e0, s0 += Eᵀ Λ⁻¹ e0. With `obs` given (True
    or a boolean (m,)) none of it reads y, so under vmap over records sharing `obs` all of it
    is computed once per batch; `obs=None` takes the missing components from y's NaNs.
    """
    dtype = arrs.log_prior.dtype
    cs = _covariance_step(plan, arrs, carry.P, y, t, dt, obs)
    B = arrs.model.linear_chi()[0](theta_any(arrs), t).astype(dtype)
    B = B if cs.f is None else B * cs.f[:, None]
    Xp = kf.mm(cs.Phi, carry.X)  # (n, p, Mc)
    E = B[:, :, None] - kf.mm(cs.Hm, Xp)  # (m, p, Mc)
    SiE = kf.mm(cs.S_inv, E)
    ET = kf.mT(E)
    S_, S_c = kadd(carry.S, carry.S_c, kf.mm(ET, SiE))
    c, c_c = kadd(carry.c, carry.c_c, cs.logdet + cs.nobs * kf.LOG_2PI)
    new = dataclasses.replace(carry, X=Xp + kf.mm(cs.K, E), P=cs.P, S=S_, c=c, S_c=S_c, c_c=c_c)
    return new, cs, ET


def _regression_step(plan, arrs, carry, y, t, dt, obs):
    carry, cs, ET = regression_cov_step(plan, arrs, carry, t, dt, y, obs)
    y0 = _observed_data(y, obs)
    xdp = kf.mv(cs.Phi, carry.xd)  # (n, Mc)
    e0 = y0[:, None] - kf.mv(cs.Hm, xdp)  # (m, Mc)
    Sie0 = kf.mv(cs.S_inv, e0)
    q, r = kf.sum0(e0 * Sie0), kf.mv(ET, Sie0)
    xd = xdp + kf.mv(cs.K, e0)
    if carry.s00_l is not None:
        new = dataclasses.replace(carry, xd=xd, s00_l=carry.s00_l + q, s0_l=carry.s0_l + r)
    else:
        s00, s00_c = kadd(carry.s00, carry.s00_c, q)
        s0, s0_c = kadd(carry.s0, carry.s0_c, r)
        new = dataclasses.replace(carry, xd=xd, s00=s00, s0=s0, s00_c=s00_c, s0_c=s0_c)
    return new, cs


def _shared_step(plan, arrs, carry, y, t, dt, obs):
    dtype = arrs.log_prior.dtype
    cs = _covariance_step(plan, arrs, carry.P, y, t, dt, obs)
    y0 = _observed_data(y, obs)
    if plan.linear:  # χ per node from the precomputed coefficients: p multiply-adds
        B = arrs.model.linear_chi()[0](theta_any(arrs), t).astype(dtype)  # (m, p)
        chi = jnp.zeros((plan.m, plan.Mc, plan.Mm), dtype)
        for k in range(plan.p):
            chi = chi + B[:, k, None, None] * arrs.G[k][None]
    else:
        chi = over_nodes(arrs, lambda th: arrs.model.chi(th, t)).astype(dtype)  # (m, Mc, Mm)
    chi = chi if cs.f is None else chi * cs.f[:, None, None]
    xp = kf.mv(cs.Phi[..., None], carry.x)  # (n, Mc, Mm)
    e = y0[:, None, None] - kf.mv(cs.Hm[..., None], xp) - chi  # (m, Mc, Mm)
    quad = kf.sum0(e * kf.mv(cs.S_inv[..., None], e))
    ll = carry.ll - 0.5 * (quad + cs.logdet[:, None] + cs.nobs * kf.LOG_2PI)
    top = jnp.max(jnp.where(jnp.isfinite(ll), ll, -jnp.inf))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    scale, scale_c = kadd(carry.scale, carry.scale_c, top)
    return SharedCarry(xp + kf.mv(cs.K[..., None], e), cs.P, ll - top, scale, scale_c), cs


def step_with_prediction(plan: Plan, arrs: NodeArrays, carry, y, t, dt, obs=None):
    """`step_one`, also returning this step's Φ_i and P_{i|i−1} (n, n, Mc) (the smoother's
    backward pass needs them): (new carry, Φ_i, P_{i|i−1})."""
    run = _regression_step if plan.regression else _shared_step
    new, cs = run(plan, arrs, carry, y, t, dt, obs)
    return new, cs.Phi, cs.Pp


def step_one(plan: Plan, arrs: NodeArrays, carry, y, t, dt, obs=None):
    """One time step of one hypothesis' sub-bank (predict, update, accumulate eq. (5)).

    y (m,) at time t after a step dt. `obs`: None (missing components are y's NaNs), True
    (every component observed), or a boolean (m,) of observed components. Given, the
    covariance side (P, Λ⁻¹, K, log det Λ) and the regressor columns' recursions depend on
    obs, not on y: under vmap over records that share obs they stay unbatched and are
    computed once per batch.
    """
    return step_with_prediction(plan, arrs, carry, y, t, dt, obs)[0]


def node_loglik(plan: Plan, arrs: NodeArrays, carry) -> Float[Array, "Mc Mm"]:
    """Cumulative log-likelihood Σ_i log L_i of every node (eq. (5) over the steps so far)."""
    if plan.regression:
        G = arrs.G  # (p, Mc, Mm); the quadratic form unrolled over the p regressors
        s0 = ksum(carry.s0, carry.s0_c)
        s00 = ksum(carry.s00, carry.s00_c)
        if carry.s00_l is not None:  # inside a sub-block (the probability floor reads it)
            s0, s00 = s0 + carry.s0_l, s00 + carry.s00_l
        S = ksum(carry.S, carry.S_c)
        # the quadratic form (of order T) before c (of order T log σ²): its digits first
        acc = jnp.broadcast_to(s00[:, None], arrs.log_prior.shape)
        for i in range(plan.p):
            acc = acc - 2 * G[i] * s0[i][:, None]
            for j in range(plan.p):
                acc = acc + G[i] * G[j] * S[i, j][:, None]
        return -0.5 * (acc + ksum(carry.c, carry.c_c)[:, None])
    return carry.ll + ksum(carry.scale, carry.scale_c)


def node_logw(plan: Plan, arrs: NodeArrays, carry):
    """Unnormalised node log-weights log μ0 + Σ log L (Mc, Mm), and which nodes are usable.

    A node whose filter has failed (log-likelihood NaN or ±inf: overflow, a NaN time, a
    degenerate Λ) gets log-weight −inf, so it cannot poison the sums; the caller counts it.
    """
    ll = node_loglik(plan, arrs, carry)
    ok = jnp.isfinite(ll)
    return jnp.where(ok, arrs.log_prior + ll, -jnp.inf), ok


def mean_columns(plan: Plan, carry) -> Array:
    """Filtered mean columns (n, Mc, J): every node's mean (shared path, J = Mm), or the data
    column and the p regressor columns (regression: x̂(g) = column 0 − Σ_k g_k column 1 + k)."""
    if plan.regression:
        return jnp.concatenate([carry.xd[:, :, None], jnp.moveaxis(carry.X, 1, 2)], axis=2)
    return carry.x


def node_states(plan: Plan, arrs: NodeArrays, cols) -> Array:
    """The state mean of every node (n, Mc, Mm) from mean columns (n, Mc, J) laid out as
    `mean_columns` (filtered or smoothed: the map is linear)."""
    if plan.regression:
        out = cols[:, :, 0][..., None]
        for k in range(plan.p):
            out = out - cols[:, :, 1 + k][..., None] * arrs.G[k][None]
        return out
    return cols


def with_local_sums(carries, on: bool) -> tuple:
    """Regression carries with (on) zero local sums of s00 and s0 for a sub-block, or (off)
    with their local sums folded into the running sums and dropped."""
    out = []
    for c in carries:
        if not isinstance(c, RegressionCarry):
            out.append(c)
        elif on:
            out.append(
                dataclasses.replace(c, s00_l=jnp.zeros_like(c.s00), s0_l=jnp.zeros_like(c.s0))
            )
        else:
            s00, s00_c = kadd(c.s00, c.s00_c, c.s00_l)
            s0, s0_c = kadd(c.s0, c.s0_c, c.s0_l)
            out.append(
                dataclasses.replace(
                    c, s00=s00, s0=s0, s00_c=s00_c, s0_c=s0_c, s00_l=None, s0_l=None
                )
            )
    return tuple(out)
