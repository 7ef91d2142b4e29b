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
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _entries as E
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
    """Compensated running sum (plain when the carry holds no compensation); arrays or split
    entries."""
    if comp is None:
        return jax.tree.map(jnp.add, total, x), None
    return E.kahan_add(total, comp, x)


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
    """The covariance half of one step (no data in it when the observed components are given).

    Matrices and vectors as split entries (`adaptive_jax._entries`), each over the Mc axis."""

    Phi: tuple  # n×n Φ_i
    Pp: tuple  # n×n P_{i|i−1}
    Hm: tuple  # m×n H with unobserved rows zeroed
    f: Array | None  # (m,) 1.0 where observed, 0.0 where missing; None: all observed
    nobs: Array  # () number of observed components
    S_inv: tuple  # m×m Λ⁻¹
    K: tuple  # n×m gain
    logdet: Array  # (Mc,) log det Λ
    P: tuple  # n×n filtered covariance (Joseph form)


def _covariance_step(plan: Plan, arrs: NodeArrays, P, y, t, dt, obs) -> _CovStep:
    """Predict P, the gain, Λ⁻¹ and log det Λ over the observed components (see `step_one`);
    P (n×n split entries, each (Mc,))."""
    dtype = arrs.log_prior.dtype
    Phi, Gamma, H, R = (E.split(a.astype(dtype), 2) for a in cov_matrices(arrs, t, dt))
    m, n = plan.m, plan.n
    if obs is True:
        Hm, Rm, f = H, R, None
        nobs = jnp.asarray(m, dtype)
    else:
        f = (~jnp.isnan(y) if obs is None else obs).astype(dtype)
        Hm = tuple(tuple(h * f[i] for h in H[i]) for i in range(m))
        Rm = tuple(
            tuple(R[i][j] * f[i] * f[j] + ((1 - f[i]) if i == j else 0.0) for j in range(m))
            for i in range(m)
        )
        nobs = jnp.sum(f)
    PPt = E.mm(E.mm(Phi, P), E.tr(Phi))
    Pp = E.sym(E.add(PPt, E.mm(Gamma, E.tr(Gamma))) if Gamma[0] else PPt)  # Γ: n×q, q ≥ 0
    PHt = E.mm(Pp, E.tr(Hm))  # n×m
    S = E.sym(E.add(E.mm(Hm, PHt), Rm))
    S_inv, KT, logdet = E.spd_inverse_solve(S, E.tr(PHt))
    K = E.tr(KT)
    KH = E.mm(K, Hm)
    A = tuple(tuple((1.0 - KH[i][j]) if i == j else -KH[i][j] for j in range(n))
              for i in range(n))  # fmt: skip
    Pn = E.sym(E.add(E.mm(E.mm(A, Pp), E.tr(A)), E.mm(E.mm(K, Rm), E.tr(K))))
    return _CovStep(Phi, Pp, Hm, f, nobs, S_inv, K, jnp.broadcast_to(logdet, (plan.Mc,)), Pn)


def _observed_data(y, obs):
    """y with its missing components set to 0 (they are multiplied by zero rows of H)."""
    if obs is True:
        return y
    return jnp.where(~jnp.isnan(y) if obs is None else obs, y, 0.0)


def _regressors(plan: Plan, arrs: NodeArrays, t, f):
    """B (m×p, scalar entries) of χ = B g, with unobserved rows zeroed."""
    B = arrs.model.linear_chi()[0](theta_any(arrs), t).astype(arrs.log_prior.dtype)
    B = B if f is None else B * f[:, None]
    return E.split(B, 2)


def regression_cov_step(plan: Plan, arrs: NodeArrays, carry: RegressionCarry, t, dt, y=None,
                        obs=None):  # fmt: skip
    """The data-free half of one regression-path step on a split carry (`split_carry`): P,
    the regressor columns' recursion X and their sums S and c (the data fields pass through).

    Returns the new carry and the step's covariance half (`_CovStep`: Φ, H_obs, K, Λ⁻¹, …)
    with Eᵀ (p×m), the coefficients of the data column's recursion: x̂_d ← Φ x̂_d + K e0
    with e0 = y_obs − H_obs Φ x̂_d, s00 += e0ᵀ Λ⁻¹ e0, s0 += Eᵀ Λ⁻¹ e0. With `obs` given (True
    or a boolean (m,)) none of it reads y, so under vmap over records sharing `obs` all of it
    is computed once per batch; `obs=None` takes the missing components from y's NaNs.
    """
    cs = _covariance_step(plan, arrs, carry.P, y, t, dt, obs)
    B = _regressors(plan, arrs, t, cs.f)
    Xp = E.mm(cs.Phi, carry.X)  # n×p
    HX = E.mm(cs.Hm, Xp)
    Em = tuple(tuple(B[i][k] - HX[i][k] for k in range(plan.p)) for i in range(plan.m))
    ET = E.tr(Em)
    S_, S_c = kadd(carry.S, carry.S_c, E.mm(ET, E.mm(cs.S_inv, Em)))
    c, c_c = kadd(carry.c, carry.c_c, cs.logdet + cs.nobs * kf.LOG_2PI)
    X = E.add(Xp, E.mm(cs.K, Em))
    new = dataclasses.replace(carry, X=X, P=cs.P, S=S_, c=c, S_c=S_c, c_c=c_c)
    return new, cs, ET


def _regression_step(plan, arrs, carry, y, t, dt, obs):
    carry, cs, ET = regression_cov_step(plan, arrs, carry, t, dt, y, obs)
    y0 = _observed_data(y, obs)
    xdp = E.mv(cs.Phi, carry.xd)  # n entries (Mc,)
    e0 = E.vsub(tuple(y0[i] for i in range(plan.m)), E.mv(cs.Hm, xdp))
    Sie0 = E.mv(cs.S_inv, e0)
    q, r = E.dot(e0, Sie0), E.mv(ET, Sie0)
    xd = E.vadd(xdp, E.mv(cs.K, e0))
    if carry.s00_l is not None:
        new = dataclasses.replace(carry, xd=xd, s00_l=carry.s00_l + q, s0_l=E.vadd(carry.s0_l, r))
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
        B = _regressors(plan, arrs, t, cs.f)
        chi = tuple(
            sum((B[i][k] * arrs.G[k] for k in range(plan.p)), jnp.zeros(arrs.G.shape[1:], dtype))
            for i in range(plan.m)
        )
    else:
        chi = over_nodes(arrs, lambda th: arrs.model.chi(th, t)).astype(dtype)  # (m, Mc, Mm)
        chi = tuple(chi[i] if cs.f is None else chi[i] * cs.f[i] for i in range(plan.m))
    Phi, Hm = E.expand(cs.Phi, 2), E.expand(cs.Hm, 2)  # entries (Mc, 1) against (Mc, Mm)
    xp = E.mv(Phi, carry.x)
    e = tuple(y0[i] - hx - chi[i] for i, hx in enumerate(E.mv(Hm, xp)))
    quad = E.dot(e, E.mv(E.expand(cs.S_inv, 2), e))
    ll = carry.ll - 0.5 * (quad + cs.logdet[:, None] + cs.nobs * kf.LOG_2PI)
    top = jnp.max(jnp.where(jnp.isfinite(ll), ll, -jnp.inf))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    scale, scale_c = kadd(carry.scale, carry.scale_c, top)
    x = E.vadd(xp, E.mv(E.expand(cs.K, 2), e))
    return SharedCarry(x, cs.P, ll - top, scale, scale_c), cs


# The leading (matrix) axes of each carry field: `split_carry` takes them apart into entries
_LEAD = {
    SharedCarry: dict(x=1, P=2, ll=0, scale=0, scale_c=0),
    RegressionCarry: dict(
        xd=1, X=2, P=2, s00=0, s0=1, S=2, c=0, s00_c=0, s0_c=1, S_c=2, c_c=0, s00_l=0, s0_l=1
    ),
}


def split_carry(carry):
    """The carry with its matrix and vector fields as split entries (the step loop's form)."""
    lead = _LEAD[type(carry)]
    return dataclasses.replace(carry, **{f: E.split(getattr(carry, f), k) for f, k in lead.items()})


def join_carry(carry):
    """Inverse of `split_carry`: every field an array again."""
    lead = _LEAD[type(carry)]
    return dataclasses.replace(carry, **{f: E.join(getattr(carry, f), k) for f, k in lead.items()})


def step_split(plan: Plan, arrs: NodeArrays, carry, y, t, dt, obs=None):
    """`step_one` on a split carry (`split_carry`): (new split carry, the step's `_CovStep`)."""
    run = _regression_step if plan.regression else _shared_step
    return run(plan, arrs, carry, y, t, dt, obs)


def step_with_prediction(plan: Plan, arrs: NodeArrays, carry, y, t, dt, obs=None):
    """`step_one`, also returning this step's Φ_i and P_{i|i−1} (n, n, Mc) (the smoother's
    backward pass needs them): (new carry, Φ_i, P_{i|i−1})."""
    new, cs = step_split(plan, arrs, split_carry(carry), y, t, dt, obs)
    return join_carry(new), E.join(cs.Phi, 2), E.join(cs.Pp, 2)


def step_one(plan: Plan, arrs: NodeArrays, carry, y, t, dt, obs=None):
    """One time step of one hypothesis' sub-bank (predict, update, accumulate eq. (5)).

    y (m,) at time t after a step dt. `obs`: None (missing components are y's NaNs), True
    (every component observed), or a boolean (m,) of observed components. Given, the
    covariance side (P, Λ⁻¹, K, log det Λ) and the regressor columns' recursions depend on
    obs, not on y: under vmap over records that share obs they stay unbatched and are
    computed once per batch. The carry's fields are arrays; the record loop steps the split
    form (`step_split`) and converts once per block.
    """
    return join_carry(step_split(plan, arrs, split_carry(carry), y, t, dt, obs)[0])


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
