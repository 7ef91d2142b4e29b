"""The bank's step kernel on split entries, for sub-banks of small state dimension.

The same step as `step` (predict, gain, Joseph update, eq. (5) and the regression sums), with
every matrix and vector of the carry held as split entries: one array over the nodes per entry
(`adaptive_jax._entries`), products unrolled elementwise. For n ≤ `SPLIT_MAX_STATES` this runs
the step as a few fused loops instead of ~20 kernels over stacked arrays (the per-node bank of
4096 two-state filters 1.4× faster, the refined north-finding job under vmap 1.5×); for larger
n XLA's fusions recompute shared intermediates per output entry and the stacked kernel is
faster (6 states: 2.6×), so `uses_split` keeps those on `step` (docs/fast_paths.md §4b). The
record loop splits a carry once per block of steps (`split_carry`) and joins it where the
summaries read it (`join_carry`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array

from .. import _entries as E
from .. import _kalman as kf
from .plans import NodeArrays, Plan, over_nodes, theta_any
from .step import RegressionCarry, SharedCarry, _observed_data, cov_matrices

# the largest state dimension stepped on split entries (measured: 2 states 1.4× faster than
# stacked, 3 states 10 % slower, 4 states 10 % faster, 6 states 2.6× slower)
SPLIT_MAX_STATES = 2


def uses_split(plan: Plan) -> bool:
    """Whether the record loop steps this sub-bank on split entries."""
    return plan.n <= SPLIT_MAX_STATES


def kadd(total, comp, x):
    """Compensated running sum on split entries (plain without compensation)."""
    if comp is None:
        return jax.tree.map(jnp.add, total, x), None
    return E.kahan_add(total, comp, x)


class _SplitCovStep(NamedTuple):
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


def _covariance_step(plan: Plan, arrs: NodeArrays, P, y, t, dt, obs) -> _SplitCovStep:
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
    return _SplitCovStep(Phi, Pp, Hm, f, nobs, S_inv, K, jnp.broadcast_to(logdet, (plan.Mc,)), Pn)


def _regressors(plan: Plan, arrs: NodeArrays, t, f):
    """B (m×p, scalar entries) of χ = B g, with unobserved rows zeroed."""
    B = arrs.model.linear_chi()[0](theta_any(arrs), t).astype(arrs.log_prior.dtype)
    B = B if f is None else B * f[:, None]
    return E.split(B, 2)


def regression_cov_step(plan: Plan, arrs: NodeArrays, carry: RegressionCarry, t, dt, y=None,
                        obs=None):  # fmt: skip
    """The data-free half of one regression-path step on a split carry (`split_carry`): P,
    the regressor columns' recursion X and their sums S and c (the data fields pass through).

    Returns the new carry and the step's covariance half (`_SplitCovStep`: Φ, H_obs, K, Λ⁻¹, …)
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
    """`step_one` on a split carry (`split_carry`): (new split carry, its `_SplitCovStep`)."""
    run = _regression_step if plan.regression else _shared_step
    return run(plan, arrs, carry, y, t, dt, obs)


def step_split_with_prediction(plan: Plan, arrs: NodeArrays, carry, y, t, dt, obs=None):
    """`step_split` on a joined carry, also returning Φ_i and P_{i|i−1} (n, n, Mc) stacked."""
    new, cs = step_split(plan, arrs, split_carry(carry), y, t, dt, obs)
    return join_carry(new), E.join(cs.Phi, 2), E.join(cs.Pp, 2)
