"""The filter bank: hypotheses × θ-nodes, log-sum-exp weights, eqs (5)-(8), decisions.

Layout. For each hypothesis the grid is split into covariance axes (parameters that enter
Φ, Γ, H, Ψ or P0, found from the traced program) and mean axes (parameters that enter only χ
and x0). Nodes are laid out as an (Mc, Mm) array: one Riccati recursion per covariance node,
shared by its Mm mean nodes (docs/fast_paths.md). Two kernels act on this layout:

- "shared": every node carries its own state mean; P, the gain and Λ are per covariance node.
- "regression": χ(θ, t) = B(t) g(θ) with B free of grid parameters (and x0 free of mean
  parameters); per covariance node the filter runs on the data and on each regressor column, and
  the exact log-likelihood of every mean node follows from running sums (de Jong's augmented
  filter, docs/fast_paths.md): log L = −½ (c + s00 − 2 gᵀ s0 + gᵀ S g).

`structure="general"` forces one covariance node per grid node (no sharing) with the shared
kernel: that is the per-node reference path every fast path is tested against.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import _kalman as kf
from ._filter import as_records, check_record_values, check_times, time_steps
from ._grid import Hypothesis, dependent_params
from ._numerics import logsumexp as _safe_lse
from ._numerics import normalise_log_weights
from ._result import hypothesis_index

# --------------------------------------------------------------------------------------------
# Static plan of one hypothesis


class _Plan(eqx.Module):
    """What the bank does with one hypothesis: everything here is static structure."""

    kind: str = eqx.field(static=True)  # "shared" | "regression"
    linear: bool = eqx.field(static=True)  # χ = B(t) g(θ) with B free of grid parameters
    names: tuple = eqx.field(static=True)  # grid parameter names, in the hypothesis' order
    periods: tuple = eqx.field(static=True)
    cov_axes: tuple = eqx.field(static=True)  # axis indices on the covariance side
    mean_axes: tuple = eqx.field(static=True)
    axis_sizes: tuple = eqx.field(static=True)
    product: bool = eqx.field(static=True)
    n: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    p: int = eqx.field(static=True)
    Mc: int = eqx.field(static=True)
    Mm: int = eqx.field(static=True)
    label: str = eqx.field(static=True)


class _Arrays(eqx.Module):
    """Traced numbers of one hypothesis in the (Mc, Mm) layout."""

    model: Any
    fixed: dict
    cov_theta: dict  # name -> (Mc,)
    mean_theta: dict  # name -> (Mm,)
    log_prior: Array  # (Mc, Mm)
    node_values: tuple  # per grid name: (Mc, Mm)
    node_trig: tuple  # per grid name: (sin, cos) of the node angle for circular axes, else None
    G: Array  # (p, Mc, Mm) regression coefficients (p = 0 for "shared")


def _theta_at(arrs: _Arrays, c_theta, m_theta):
    return {**arrs.fixed, **c_theta, **m_theta}


_ANALYSIS_CACHE: dict = {}


def _analyse(h: Hypothesis, structure: str, dtype):
    """Which grid parameters enter the covariance part, and whether χ is linear in them.

    Depends only on the model's structure (tree structure, static fields, leaf shapes), so the
    result is cached: a new grid or new numbers reuse it.
    """
    leaves, treedef = jax.tree_util.tree_flatten(h.model)
    key = (
        treedef,
        tuple((x.shape, x.dtype) if hasattr(x, "dtype") else x for x in leaves),
        h.names,
        tuple(sorted(h.fixed)),
        structure,
        jnp.dtype(dtype),
    )
    try:
        return _ANALYSIS_CACHE[key]
    except (KeyError, TypeError):
        pass
    names = h.names
    scalar = jnp.zeros((), dtype)
    probe = {**{k: jnp.asarray(v, dtype) for k, v in h.fixed.items()}, **{k: scalar for k in names}}
    dims = h.model.check(probe)
    model = h.model
    t = jnp.zeros((), dtype)

    def cov_part(th, t, dt):
        return (
            model.transition(th, t, dt),
            model.observation(th, t),
            model.initial(th)[1],
        )

    cov_names = dependent_params(cov_part, probe, t, t) & set(names)
    lin = model.linear_chi()
    regression = linear = False
    if structure != "general" and lin is not None:
        # χ = B(t) g(θ) with B free of grid parameters: per node only g varies
        linear = not (dependent_params(lambda th, t: lin[0](th, t), probe, t) & set(names))
    if structure == "auto" and linear:
        x0_deps = dependent_params(lambda th: model.initial(th)[0], probe) & set(names)
        regression = not (x0_deps - cov_names) and bool(set(names) - cov_names)
    p = jax.eval_shape(lambda th: lin[0](th, t), probe).shape[1] if linear else 0
    out = (frozenset(cov_names), linear, regression, dims, p)
    try:
        _ANALYSIS_CACHE[key] = out
    except TypeError:  # unhashable static field: no caching
        pass
    return out


@eqx.filter_jit
def _build(h: Hypothesis, plan: _Plan, structure: str, dtype_name: str):
    """The arrays and initial carry of one hypothesis, compiled once per model structure and
    grid size (evaluated op by op, the vmaps over the nodes cost 10-20 ms per `bank_init`)."""
    arrs = _arrays(h, plan, structure, jnp.dtype(dtype_name))
    return arrs, _init_carry(plan, arrs)


def _without_pdf(h: Hypothesis) -> Hypothesis:
    """h without its prior density callable (the bank needs only the weights; a new callable
    must not recompile `_build`)."""
    if getattr(h, "prior_pdf", None) is None:
        return h
    return eqx.tree_at(lambda x: x.prior_pdf, h, None)


def _make_plans(hyps: Sequence[Hypothesis], structure: str, dtype) -> list[_Plan]:
    """The plans of a list of hypotheses (each must be a Hypothesis, labels distinct)."""
    plans, labels = [], set()
    for i, h in enumerate(hyps):
        if not isinstance(h, Hypothesis):
            raise ValueError(f"hypotheses[{i}] must be a Hypothesis, got {type(h).__name__}")
        plan = _make_plan(h, i, structure, dtype)
        if plan.label in labels:
            raise ValueError(f"hypothesis names must be distinct, {plan.label!r} repeats")
        labels.add(plan.label)
        plans.append(plan)
    return plans


def _make_plan(h: Hypothesis, index: int, structure: str, dtype) -> _Plan:
    """The plan of one hypothesis (axes split, path, sizes) without its arrays."""
    if structure not in ("auto", "shared", "general"):
        raise ValueError(f"structure must be 'auto', 'shared' or 'general', got {structure!r}")
    names = h.names
    cov_names, linear, regression, dims, p = _analyse(h, structure, dtype)
    if structure == "general":
        cov_names = set(names)

    if h.product and structure != "general":
        cov_axes = tuple(i for i, k in enumerate(names) if k in cov_names)
        mean_axes = tuple(i for i, k in enumerate(names) if k not in cov_names)
    elif not cov_names and structure != "general":
        cov_axes, mean_axes = (), tuple(range(len(names)))
    else:  # explicit list with mixed parameters, or forced general: one cov node per node
        cov_axes, mean_axes = tuple(range(len(names))), ()
    sizes = h.shape
    if h.product:
        Mc = int(np.prod([sizes[i] for i in cov_axes])) if cov_axes else 1
        Mm = int(np.prod([sizes[i] for i in mean_axes])) if mean_axes else 1
        if structure == "general":
            Mc, Mm = int(np.prod(sizes)), 1
    else:
        M = sizes[0]
        Mc, Mm = (M, 1) if cov_axes else (1, M)
    return _Plan(
        kind="regression" if regression else "shared",
        linear=linear,
        names=names,
        periods=h.periods,
        cov_axes=cov_axes,
        mean_axes=mean_axes,
        axis_sizes=tuple(sizes),
        product=h.product,
        n=dims["n"],
        m=dims["m"],
        p=p,
        Mc=Mc,
        Mm=Mm,
        label=h.name if h.name is not None else f"h{index}",
    )


def _arrays(h: Hypothesis, plan: _Plan, structure: str, dtype) -> _Arrays:
    fixed = {k: jnp.asarray(v, dtype) for k, v in h.fixed.items()}
    names = plan.names
    if h.product and structure != "general":
        order = plan.cov_axes + plan.mean_axes
        mesh = jnp.meshgrid(*[jnp.asarray(v, dtype) for v in h.axis_values], indexing="ij")
        full = [jnp.transpose(g, order).reshape(plan.Mc, plan.Mm) for g in mesh]
        lp = jnp.transpose(h.log_prior.reshape(plan.axis_sizes), order).reshape(plan.Mc, plan.Mm)
    else:
        nodes = h.nodes()
        full = [jnp.asarray(nodes[k], dtype).reshape(plan.Mc, plan.Mm) for k in names]
        lp = h.log_prior.reshape(plan.Mc, plan.Mm)
    cov_names = [names[i] for i in plan.cov_axes]
    mean_names = [names[i] for i in plan.mean_axes]
    cov_theta = {k: full[names.index(k)][:, 0] for k in cov_names}
    mean_theta = {k: full[names.index(k)][0, :] for k in mean_names}
    trig = tuple(
        None
        if period is None
        else (jnp.sin(v * (2 * math.pi / period)), jnp.cos(v * (2 * math.pi / period)))
        for v, period in zip(full, plan.periods, strict=True)
    )
    arrs = _Arrays(
        h.model, fixed, cov_theta, mean_theta, lp.astype(dtype), tuple(full), trig, jnp.zeros(())
    )
    if plan.linear:
        coef = h.model.linear_chi()[1]
        G = _over_nodes(arrs, lambda th: coef(th).astype(dtype))
    else:
        G = jnp.zeros((0, plan.Mc, plan.Mm), dtype)
    return eqx.tree_at(lambda a: a.G, arrs, G)


def _over_nodes(arrs: _Arrays, fn):
    """Evaluate fn(θ) over all nodes; outputs gain trailing (Mc, Mm) axes (batch-last)."""

    def over_mean(c_theta):
        return _vmap_dict(lambda m: fn(_theta_at(arrs, c_theta, m)), arrs.mean_theta)

    return _vmap_dict(over_mean, arrs.cov_theta, leading=1)


def _over_cov(arrs: _Arrays, fn):
    """Evaluate fn(θ) over the Mc covariance nodes (mean parameters at their first node);
    outputs gain a trailing Mc axis."""
    m0 = {k: v[0] for k, v in arrs.mean_theta.items()}
    return _vmap_dict(lambda c: fn(_theta_at(arrs, c, m0)), arrs.cov_theta)


def _vmap_dict(fn, theta: dict, leading: int = 0):
    """vmap over a dict of (M,) arrays, the new axis placed before the last `leading` axes of
    each output (batch-last); an empty dict is one node."""
    if not theta:
        return jax.tree.map(lambda a: jnp.expand_dims(a, a.ndim - leading), fn({}))
    out = jax.eval_shape(fn, jax.tree.map(lambda v: v[0], theta))
    axes = jax.tree.map(lambda o: o.ndim - leading, out)
    return jax.vmap(fn, out_axes=axes)(theta)


# --------------------------------------------------------------------------------------------
# Carries (layout: matrix/vector axes first, node axes last; see _kalman)


class _SharedCarry(eqx.Module):
    x: Array  # (n, Mc, Mm) filtered state mean per node
    P: Array  # (n, n, Mc) filtered covariance per covariance node
    ll: Array  # (Mc, Mm) cumulative log-likelihood minus `scale`
    scale: Array  # () running max subtracted from ll (keeps float32 digits)
    scale_c: Array | None = None  # () Kahan compensation: the sum is scale − scale_c


class _RegressionCarry(eqx.Module):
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
    # plain local sums of s00 and s0 inside a sub-block of steps (`_with_local_sums`): one
    # compensated addition per sub-block instead of one per step on the batched data sums
    s00_l: Array | None = None  # (Mc,)
    s0_l: Array | None = None  # (p, Mc)


def _init_carry(plan: _Plan, arrs: _Arrays):
    model = arrs.model
    dtype = arrs.log_prior.dtype
    P0 = _over_cov(arrs, lambda th: model.initial(th)[1]).astype(dtype)
    Mc, n, p = plan.Mc, plan.n, plan.p
    if plan.kind == "regression":
        xd = _over_cov(arrs, lambda th: model.initial(th)[0]).astype(dtype)
        z = jnp.zeros((Mc,), dtype)
        zp = jnp.zeros((p, Mc), dtype)
        zpp = jnp.zeros((p, p, Mc), dtype)
        return _RegressionCarry(xd, jnp.zeros((n, p, Mc), dtype), P0, z, zp, zpp, z, z, zp, zpp, z)
    x0 = _over_nodes(arrs, lambda th: model.initial(th)[0]).astype(dtype)
    zero = jnp.zeros((), dtype)
    return _SharedCarry(x0, P0, jnp.zeros((Mc, plan.Mm), dtype), zero, zero)


def _kadd(total, comp, x):
    """Compensated running sum (plain when the carry holds no compensation)."""
    if comp is None:
        return total + x, None
    return kf.kahan_add(total, comp, x)


def _ksum(total, comp):
    return total if comp is None else total - comp


def _cov_matrices(arrs: _Arrays, t, dt):
    """Φ (n, n, Mc), Γ (n, q, Mc), H (m, n, Mc), R = ΨΨᵀ (m, m, Mc) at this step."""
    model = arrs.model

    def one(th):
        Phi, Gamma = model.transition(th, t, dt)
        H, Psi = model.observation(th, t)
        return Phi, Gamma, H, kf.mm(Psi, kf.mT(Psi))

    return _over_cov(arrs, one)


def _regression_cov_step(plan: _Plan, arrs: _Arrays, carry, t, dt, y=None, obs=None):
    """The data-free half of one regression-path step: P, the regressor columns' recursion X
    and their sums S and c (the data fields of `carry` pass through untouched).

    Returns the new carry and this step's coefficients of the data column's recursion,
    (Φ, H_obs, K, Λ⁻¹, Eᵀ): x̂_d ← Φ x̂_d + K e0 with e0 = y_obs − H_obs Φ x̂_d,
    s00 += e0ᵀ Λ⁻¹ e0, s0 += Eᵀ Λ⁻¹ e0. With `obs` given (True or a boolean (m,)) none of it
    reads y, so under vmap over records sharing `obs` all of it is computed once per batch;
    `obs=None` takes the missing components from y's NaNs.
    """
    dtype = arrs.log_prior.dtype
    Phi, Gamma, H, R = (a.astype(dtype) for a in _cov_matrices(arrs, t, dt))
    zero_chi = jnp.zeros((plan.m,), dtype)
    if obs is True:
        Hm, Rm, f = H, R, None
        nobs = jnp.asarray(plan.m, dtype)
    else:
        mask = ~jnp.isnan(y) if obs is None else obs
        _, Hm, Rm, _, f = kf.mask_observed(mask, jnp.zeros((plan.m,), dtype), H, R, zero_chi)
        nobs = jnp.sum(f)
    Pp = kf.predict_cov(carry.P, Phi, Gamma)
    S, K, logdet = kf.gain(Pp, Hm, Rm)
    S_inv, _ = kf.spd_solve(S, kf.eye_like(plan.m, S))
    S_inv = kf.symmetrize(jnp.broadcast_to(S_inv, S.shape))
    P = kf.joseph_cov(Pp, K, Hm, Rm)
    B = arrs.model.linear_chi()[0](_theta_any(arrs), t).astype(dtype)
    B = B if f is None else B * f[:, None]
    Xp = kf.mm(Phi, carry.X)  # (n, p, Mc)
    E = B[:, :, None] - kf.mm(Hm, Xp)  # (m, p, Mc)
    SiE = kf.mm(S_inv, E)
    ET = kf.mT(E)
    S_, S_c = _kadd(carry.S, carry.S_c, kf.mm(ET, SiE))
    c, c_c = _kadd(carry.c, carry.c_c, logdet + nobs * kf.LOG_2PI)
    new = dataclasses.replace(carry, X=Xp + kf.mm(K, E), P=P, S=S_, c=c, S_c=S_c, c_c=c_c)
    return new, (Phi, Hm, K, S_inv, ET)


def _step_one(plan: _Plan, arrs: _Arrays, carry, y, t, dt, obs=None):
    """One time step of one hypothesis' sub-bank (predict, update, accumulate eq. (5)).

    `obs`: None (missing components are y's NaNs), True (every component observed), or a
    boolean (m,) of observed components. Given, the covariance side (P, Λ⁻¹, K, log det Λ) and
    the regressor columns' recursions depend on obs, not on y: under vmap over records that
    share obs they stay unbatched and are computed once per batch.
    """
    if plan.kind == "regression":
        carry, (Phi, Hm, K, S_inv, ET) = _regression_cov_step(plan, arrs, carry, t, dt, y, obs)
        y0 = y if obs is True else jnp.where(~jnp.isnan(y) if obs is None else obs, y, 0.0)
        xdp = kf.mv(Phi, carry.xd)  # (n, Mc)
        e0 = y0[:, None] - kf.mv(Hm, xdp)  # (m, Mc)
        Sie0 = kf.mv(S_inv, e0)
        q, r = kf.sum0(e0 * Sie0), kf.mv(ET, Sie0)
        xd = xdp + kf.mv(K, e0)
        if carry.s00_l is not None:
            return dataclasses.replace(carry, xd=xd, s00_l=carry.s00_l + q, s0_l=carry.s0_l + r)
        s00, s00_c = _kadd(carry.s00, carry.s00_c, q)
        s0, s0_c = _kadd(carry.s0, carry.s0_c, r)
        return dataclasses.replace(carry, xd=xd, s00=s00, s0=s0, s00_c=s00_c, s0_c=s0_c)
    dtype = arrs.log_prior.dtype
    Phi, Gamma, H, R = (a.astype(dtype) for a in _cov_matrices(arrs, t, dt))
    zero_chi = jnp.zeros((plan.m,), dtype)
    if obs is True:
        y0, Hm, Rm, f = y, H, R, None
        nobs = jnp.asarray(plan.m, dtype)
    else:
        mask = ~jnp.isnan(y) if obs is None else obs
        y0, Hm, Rm, _, f = kf.mask_observed(mask, y, H, R, zero_chi)
        nobs = jnp.sum(f)
    Pp = kf.predict_cov(carry.P, Phi, Gamma)
    S, K, logdet = kf.gain(Pp, Hm, Rm)
    S_inv, _ = kf.spd_solve(S, kf.eye_like(plan.m, S))
    S_inv = kf.symmetrize(jnp.broadcast_to(S_inv, S.shape))
    P = kf.joseph_cov(Pp, K, Hm, Rm)
    if plan.linear:  # χ per node from the precomputed coefficients: p multiply-adds
        B = arrs.model.linear_chi()[0](_theta_any(arrs), t).astype(dtype)  # (m, p)
        chi = jnp.zeros((plan.m, plan.Mc, plan.Mm), dtype)
        for k in range(plan.p):
            chi = chi + B[:, k, None, None] * arrs.G[k][None]
    else:
        chi = _over_nodes(arrs, lambda th: arrs.model.chi(th, t)).astype(dtype)  # (m, Mc, Mm)
    chi = chi if f is None else chi * f[:, None, None]
    xp = kf.mv(Phi[..., None], carry.x)  # (n, Mc, Mm)
    e = y0[:, None, None] - kf.mv(Hm[..., None], xp) - chi  # (m, Mc, Mm)
    quad = kf.sum0(e * kf.mv(S_inv[..., None], e))
    ll = carry.ll - 0.5 * (quad + logdet[:, None] + nobs * kf.LOG_2PI)
    top = jnp.max(jnp.where(jnp.isfinite(ll), ll, -jnp.inf))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    scale, scale_c = _kadd(carry.scale, carry.scale_c, top)
    return _SharedCarry(xp + kf.mv(K[..., None], e), P, ll - top, scale, scale_c)


def _theta_any(arrs: _Arrays):
    c0 = {k: v[0] for k, v in arrs.cov_theta.items()}
    m0 = {k: v[0] for k, v in arrs.mean_theta.items()}
    return _theta_at(arrs, c0, m0)


def _node_loglik(plan: _Plan, arrs: _Arrays, carry) -> Float[Array, "Mc Mm"]:
    """Cumulative log-likelihood of every node (eq. (5) summed over the steps so far)."""
    if plan.kind == "regression":
        G = arrs.G  # (p, Mc, Mm); the quadratic form unrolled over the p regressors
        s0 = _ksum(carry.s0, carry.s0_c)
        s00 = _ksum(carry.s00, carry.s00_c)
        if carry.s00_l is not None:  # inside a sub-block (the probability floor reads it)
            s0, s00 = s0 + carry.s0_l, s00 + carry.s00_l
        S = _ksum(carry.S, carry.S_c)
        # the quadratic form (of order T) before c (of order T log σ²): its digits first
        acc = jnp.broadcast_to(s00[:, None], arrs.log_prior.shape)
        for i in range(plan.p):
            acc = acc - 2 * G[i] * s0[i][:, None]
            for j in range(plan.p):
                acc = acc + G[i] * G[j] * S[i, j][:, None]
        return -0.5 * (acc + _ksum(carry.c, carry.c_c)[:, None])
    return carry.ll + _ksum(carry.scale, carry.scale_c)


def _node_means(plan: _Plan, arrs: _Arrays, carry):
    """State mean of every node (n, Mc, Mm) and covariance per covariance node (n, n, Mc)."""
    if plan.kind == "regression":
        return carry.xd[:, :, None] - kf.mv(carry.X[..., None], arrs.G), carry.P
    return carry.x, carry.P


# --------------------------------------------------------------------------------------------
# Summaries (eqs (7)-(8))


def _wrap(d, period):
    return d - period * jnp.round(d / period)


class HypothesisSummary(eqx.Module):
    """Posterior summary of one hypothesis at one step (arrays gain a leading step axis in runs)."""

    log_evidence: Array  # () log Σ_j μ0^{kj} L^{kj}
    theta_mean: dict  # name -> ()  (circular mean for angle axes)
    theta_sd: dict  # name -> ()
    theta_cov: Array  # (d, d) over `names`, deviations wrapped for angle axes
    marginals: dict  # name -> (M_axis,) marginal posterior weights (product grids)
    x_mean: Array  # (n,) mixture mean, eq. (8)
    x_cov: Array  # (n, n) mixture covariance, eq. (8)
    log_weights: Array | None  # (M,) normalised log-weights in grid order, when asked
    nonfinite: Int[Array, ""]  # nodes whose log-likelihood is NaN or ±inf (left out of all sums)


def _node_logw(plan: _Plan, arrs: _Arrays, carry):
    """Unnormalised node log-weights log μ0 + Σ log L (Mc, Mm), and which nodes are usable.

    A node whose filter has failed (log-likelihood NaN or ±inf: overflow, a NaN time, a
    degenerate Λ) gets log-weight −inf, so it cannot poison the sums; the caller counts it.
    """
    ll = _node_loglik(plan, arrs, carry)
    ok = jnp.isfinite(ll)
    return jnp.where(ok, arrs.log_prior + ll, -jnp.inf), ok


def _summarise(plan: _Plan, arrs: _Arrays, carry, save_nodes: bool):
    # Every grid parameter varies along one side of the (Mc, Mm) layout only (a covariance
    # parameter with c, a mean parameter with m), so its moments need the marginal weights
    # on that side and, between the two sides, one contraction μ d_m per pair; on the
    # regression path the mixture moments of the state follow from per-covariance-node
    # contractions of μ with the regression coefficients (`_regression_state_moments`).
    # Deviations are centred before they are squared (two-pass, for float32).
    logw, ok = _node_logw(plan, arrs, carry)
    # (Mc, Mm), sums to 1; NaN everywhere when no node is usable (every filter failed), so
    # that θ and x read NaN, not a confident 0 ± 0
    mu, logZ = normalise_log_weights(logw)
    mu_c, mu_m = jnp.sum(mu, 1), jnp.sum(mu, 0)
    means, sds, devs = {}, {}, []
    for i, (k, vals, trig, period) in enumerate(
        zip(plan.names, arrs.node_values, arrs.node_trig, plan.periods, strict=True)
    ):
        on_c = i in plan.cov_axes
        wts = mu_c if on_c else mu_m

        def side(a, on_c=on_c):
            return a[:, 0] if on_c else a[0, :]

        v = side(vals)
        if period is None:
            mean = _dot(wts, v)
            dev = v - mean
        else:
            mean = jnp.arctan2(_dot(wts, side(trig[0])), _dot(wts, side(trig[1])))
            mean = mean * (period / (2 * math.pi))
            dev = _wrap(v - mean, period)
        means[k] = mean
        devs.append((on_c, dev))
    cov = _side_cov(mu, mu_c, mu_m, devs)
    for i, k in enumerate(plan.names):
        sds[k] = jnp.sqrt(jnp.maximum(cov[i, i], 0.0))
    # failed nodes carry weight 0 but may hold NaN states: keep 0 × NaN out of the sums
    okc = jnp.any(ok, 1)
    Ps = jnp.where(okc, carry.P, 0.0)
    if plan.kind == "regression":
        x_mean, x_cov = _regression_state_moments(plan, arrs, carry, mu, mu_c, okc)
    else:
        xs = jnp.where(ok, carry.x, 0.0)
        x_mean = _moments(mu, [xs[i] for i in range(plan.n)])
        x_cov = _weighted_cov(mu, [xs[i] - x_mean[i] for i in range(plan.n)])
    marg = {}
    if plan.product:
        order = plan.cov_axes + plan.mean_axes
        grid = mu.reshape(tuple(plan.axis_sizes[i] for i in order))
        for pos_, axis in enumerate(order):
            others = tuple(j for j in range(len(order)) if j != pos_)
            marg[plan.names[axis]] = jnp.sum(grid, axis=others)
    if plan.n:
        x_cov = x_cov + jnp.sum(mu_c * Ps, -1)
    lw = None
    if save_nodes:
        lw = _to_grid_order(plan, logw - logZ)
    nonfinite = jnp.sum(~ok).astype(jnp.int32)
    return HypothesisSummary(
        logZ, means, sds, cov, marg, x_mean, kf.symmetrize(x_cov), lw, nonfinite
    )


def _dot(a, b):
    return jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST)


def _side_cov(mu, mu_c, mu_m, devs):
    """Σ μ d_i d_j over the nodes for deviations d_i given on one side each: (on_c, (Mc,))
    or (False, (Mm,)); same side: one weighted sum, across: d_cᵀ μ d_m."""
    d = len(devs)
    if d == 0:
        return jnp.zeros((0, 0), mu.dtype)
    rows = [[None] * d for _ in range(d)]
    hp = jax.lax.Precision.HIGHEST
    for i, (ci, di) in enumerate(devs):
        for j in range(i, d):
            cj, dj = devs[j]
            if ci == cj:
                val = _dot(mu_c if ci else mu_m, di * dj)
            elif ci:
                val = _dot(di, jnp.matmul(mu, dj, precision=hp))
            else:
                val = _dot(dj, jnp.matmul(mu, di, precision=hp))
            rows[i][j] = rows[j][i] = val
    return jnp.stack([jnp.stack(r) for r in rows])


def _regression_state_moments(plan: _Plan, arrs: _Arrays, carry, mu, mu_c, okc):
    """Mixture mean and spread of the node state means x_cm = x̂_d,c − X_c g_cm (eq. (8)
    without the Σ μ P term), from per-covariance-node contractions over the mean nodes:
    ḡ_c = Σ_m μ_cm g_cm / μ_c, x̄_c = x̂_d,c − X_c ḡ_c, x̄ = Σ_c μ_c x̄_c and
    Σ_cm μ_cm (x_cm − x̄)(x_cm − x̄)ᵀ = Σ_c μ_c (x̄_c − x̄)(x̄_c − x̄)ᵀ + Σ_c X_c M_c X_cᵀ with
    M_c = Σ_m μ_cm (g_cm − ḡ_c)(g_cm − ḡ_c)ᵀ (both terms sums of centred squares)."""
    xd = jnp.where(okc, carry.xd, 0.0)  # (n, Mc)
    X = jnp.where(okc, carry.X, 0.0)  # (n, p, Mc)
    G = arrs.G  # (p, Mc, Mm)
    p = plan.p
    safe = jnp.where(mu_c > 0, mu_c, 1.0)
    gbar = jnp.stack([jnp.sum(mu * G[k], 1) for k in range(p)]) / safe if p else G[:, :, 0]
    xc = xd - kf.mv(X, gbar)  # (n, Mc)
    x_mean = jnp.stack([_dot(mu_c, xc[i]) for i in range(plan.n)])
    a = xc - x_mean[:, None]
    dg = [G[k] - gbar[k][:, None] for k in range(p)]
    M = (
        jnp.stack([jnp.stack([jnp.sum(mu * dg[k] * dg[l], 1) for l in range(p)]) for k in range(p)])
        if p
        else jnp.zeros((0, 0) + mu_c.shape, mu.dtype)
    )
    spread = jnp.sum(mu_c * a[:, None] * a[None, :] + kf.mm(kf.mm(X, M), kf.mT(X)), -1)
    return x_mean, spread


def _moments(mu, feats):
    """Σ μ f over all nodes for each array f of a list (shaped like μ): one contraction."""
    if not feats:
        return jnp.zeros(0, mu.dtype)
    F = jnp.stack([jnp.broadcast_to(f, mu.shape) for f in feats]).reshape(len(feats), -1)
    return jnp.matmul(F, mu.reshape(-1), precision=jax.lax.Precision.HIGHEST)


def _weighted_cov(mu, devs):
    """Σ μ d_i d_j over all nodes, for a list of deviation arrays shaped like μ."""
    d = len(devs)
    if d == 0:
        return jnp.zeros((0, 0), mu.dtype)
    D = jnp.stack([jnp.broadcast_to(v, mu.shape) for v in devs]).reshape(d, -1)
    C = jnp.matmul(D * mu.reshape(-1), D.T, precision=jax.lax.Precision.HIGHEST)
    return kf.symmetrize(C)


def _to_grid_order(plan: _Plan, a):
    """(Mc, Mm) node array back to the hypothesis' own node order, flattened."""
    if not plan.product or len(plan.axis_sizes) == 1:
        return a.reshape(-1)
    order = plan.cov_axes + plan.mean_axes
    full = a.reshape(tuple(plan.axis_sizes[i] for i in order))
    return jnp.transpose(full, np.argsort(order)).reshape(-1)


# --------------------------------------------------------------------------------------------
# Bank state and the streaming API


class BankState(eqx.Module):
    """Everything the bank carries between measurements (a pytree; see `bank_init`)."""

    plans: tuple = eqx.field(static=True)
    arrays: tuple  # _Arrays per hypothesis
    carries: tuple  # carry per hypothesis
    log_prior_h: Array  # (K,) log prior probability of each hypothesis
    log_offset: Array  # (K,) shifts from the probability floor
    step: Int[Array, ""]  # measurements processed
    t_prev: Array  # () time of the last measurement
    decision: Int[Array, ""]  # −1 until a hypothesis passes the threshold
    decision_step: Int[Array, ""]  # step index (0-based) of that crossing, −1 if none
    threshold: Array
    floor: float = eqx.field(static=True)
    save_nodes: bool = eqx.field(static=True)


def bank_init(
    hypotheses: Sequence[Hypothesis],
    *,
    prior_probs=None,
    threshold: float = 0.99,
    floor: float = 0.0,
    t0=0.0,
    structure: str = "auto",
    dtype=None,
    save_nodes: bool = False,
) -> BankState:
    """Build the bank for a list of hypotheses (priors over nodes and over hypotheses).

    `t0` is the time of the initial state x_0 (the first measurement's step is t_1 − t0).
    `floor` > 0 keeps every hypothesis probability at least `floor` (against lock-out); then the
    top probability cannot exceed 1 − (K−1)·floor, which `threshold` must respect.
    """
    hyps = list(hypotheses) if not isinstance(hypotheses, Hypothesis) else [hypotheses]
    if not hyps:
        raise ValueError("hypotheses must hold at least one Hypothesis")
    K = len(hyps)
    if not isinstance(t0, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(t0, float))):
        raise ValueError(f"t0 must be a finite time, got {t0}")
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)
    plans = _make_plans(hyps, structure, dtype)
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold must be in (0, 1], got {threshold}")
    if not 0.0 <= floor < 1.0 / K:
        raise ValueError(f"floor must be in [0, 1/K) = [0, {1 / K:.3g}), got {floor}")
    if floor > 0 and threshold > 1 - (K - 1) * floor:
        raise ValueError(
            f"threshold {threshold} cannot be reached under floor {floor}: the top probability "
            f"is capped at 1 - (K-1)*floor = {1 - (K - 1) * floor:.6g}"
        )
    if prior_probs is None:
        lph = jnp.full((K,), -math.log(K), dtype)
    else:
        pp = np.asarray(prior_probs, dtype=float)
        if pp.shape != (K,) or np.any(pp < 0) or not abs(pp.sum() - 1) < 1e-9:
            raise ValueError(f"prior_probs must be {K} non-negative numbers summing to 1, got {pp}")
        with np.errstate(divide="ignore"):
            lph = jnp.asarray(np.log(pp), dtype)
    arrays, carries = [], []
    for h, plan in zip(hyps, plans, strict=True):
        arrs, carry = _build(_without_pdf(h), plan, structure, jnp.dtype(dtype).name)
        arrays.append(arrs)
        carries.append(carry)
    if len({p.m for p in plans}) != 1:
        raise ValueError(f"hypotheses must share the measurement dim, got {[p.m for p in plans]}")
    return BankState(
        tuple(plans),
        tuple(arrays),
        tuple(carries),
        lph,
        jnp.zeros((K,), dtype),
        jnp.zeros((), jnp.int32),
        jnp.asarray(t0, dtype),
        jnp.asarray(-1, jnp.int32),
        jnp.asarray(-1, jnp.int32),
        jnp.asarray(threshold, dtype),
        float(floor),
        save_nodes,
    )


def _advance(state: BankState, y, t, dt, obs=None) -> BankState:
    carries = tuple(
        _step_one(p, a, c, y, t, dt, obs)
        for p, a, c in zip(state.plans, state.arrays, state.carries, strict=True)
    )
    state = eqx.tree_at(
        lambda s: (s.carries, s.step, s.t_prev), state, (carries, state.step + 1, t)
    )
    if state.floor > 0:
        state = _apply_floor(state)
    return state


def _log_evidence(state: BankState):
    return jnp.stack(
        [
            _safe_lse(_node_logw(p, a, c)[0])
            for p, a, c in zip(state.plans, state.arrays, state.carries, strict=True)
        ]
    )


def _apply_floor(state: BankState) -> BankState:
    logp = state.log_prior_h + _log_evidence(state) + state.log_offset
    logp = logp - _safe_lse(logp)
    p = jnp.exp(logp)
    # project onto {q >= floor, Σq = 1}: floored ones at the floor, the rest scaled down
    # (max-then-renormalise would leave them at floor/(1 + floor), below the floor)
    low = p < state.floor
    for _ in range(p.shape[0]):
        rest = jnp.sum(jnp.where(low, 0.0, p))
        scale = (1 - jnp.sum(low) * state.floor) / jnp.where(rest > 0, rest, 1.0)
        q = jnp.where(low, state.floor, p * scale)
        low = low | (q < state.floor)
    shift = jnp.where(p > 0, jnp.log(q) - jnp.where(p > 0, logp, 0.0), 0.0)
    return eqx.tree_at(lambda s: s.log_offset, state, state.log_offset + shift)


class BankSummary(eqx.Module):
    """The bank's output at one step (or, in `BankResult`, stacked over saved steps)."""

    probabilities: Array  # (K,) Pr(h_k | Y_i)
    log_evidence: Array  # (K,) log p(Y_i | h_k)
    hypotheses: tuple  # HypothesisSummary per hypothesis
    nonfinite: Array  # (K,) int: nodes of h_k whose log-likelihood is non-finite (failed)


def bank_summary(state: BankState) -> BankSummary:
    """Hypothesis probabilities, log-evidences and per-hypothesis posteriors (eqs (7)-(8)).

    `nonfinite[k]` counts the nodes of h_k whose filter has failed (log-likelihood NaN or
    ±inf); they are left out of every sum, so while any count is > 0 the probabilities compare
    what is left of the hypotheses. With every node of a hypothesis failed its evidence is
    −inf and its θ and x moments NaN; with every hypothesis failed the probabilities are NaN.
    """
    hs = tuple(
        _summarise(p, a, c, state.save_nodes)
        for p, a, c in zip(state.plans, state.arrays, state.carries, strict=True)
    )
    logZ = jnp.stack([h.log_evidence for h in hs])
    logp = state.log_prior_h + logZ + state.log_offset
    probs = jnp.exp(logp - _safe_lse(logp))
    return BankSummary(probs, logZ, hs, jnp.stack([h.nonfinite for h in hs]))


def _observe_decision(state: BankState, probs) -> BankState:
    crossed = (state.decision < 0) & (jnp.max(probs) > state.threshold)
    decision = jnp.where(crossed, jnp.argmax(probs).astype(jnp.int32), state.decision)
    when = jnp.where(crossed, state.step - 1, state.decision_step)
    return eqx.tree_at(lambda s: (s.decision, s.decision_step), state, (decision, when))


@eqx.filter_jit
def bank_update(state: BankState, y, t, dt=None) -> BankState:
    """Feed one measurement y (m,) taken at time t (step dt, default t − previous t).

    Compiled, so nothing is refused by value: NaN in y is missing; a time step that is not
    finite and positive, or a y that overflows, makes the filters of the nodes it breaks fail,
    and `bank_summary(state).nonfinite` counts them.
    """
    y = jnp.atleast_1d(jnp.asarray(y, state.log_prior_h.dtype))
    m = state.plans[0].m
    if y.shape != (m,):
        raise ValueError(f"y must have shape ({m},), got {y.shape}")
    t = jnp.asarray(t, state.t_prev.dtype)
    dt = t - state.t_prev if dt is None else jnp.asarray(dt, t.dtype)
    state = _advance(state, y, t, dt)
    return _observe_decision(state, bank_summary(state).probabilities)


# --------------------------------------------------------------------------------------------
# Batch runs


class BankResult(eqx.Module):
    """`run_bank` output; leading axis S = number of saved steps.

    probabilities (S, K); log_evidence (S, K); per hypothesis (tuples in hypothesis order, or
    look up by name with `result[name]`): theta_mean / theta_sd {name: (S,)}, theta_cov
    (S, d, d), marginals {name: (S, M_axis)}, x_mean (S, n_k), x_cov (S, n_k, n_k); decision
    (index of the first hypothesis to pass the threshold at a saved step, −1 if none) and
    decision_step (its 0-based step index, −1 if none); saved_steps (S,) 0-based indices.

    nonfinite (S, K) int: per saved step and hypothesis, the number of grid nodes whose filter
    has failed (log-likelihood NaN or ±inf, e.g. from overflow or a bad time step inside jit);
    such nodes are left out, so any count > 0 means the probabilities and moments are those of
    the remaining nodes (see `failed`). It is an array, so it survives jit and vmap over records.
    """

    probabilities: Float[Array, "S K"]
    log_evidence: Float[Array, "S K"]
    theta_mean: tuple
    theta_sd: tuple
    theta_cov: tuple
    marginals: tuple
    x_mean: tuple
    x_cov: tuple
    log_weights: tuple  # per hypothesis (S, M) when save_nodes, else None
    decision: Int[Array, ""]
    decision_step: Int[Array, ""]
    saved_steps: Int[Array, " S"]
    state: BankState  # final state: feed more data with `bank_update` or `continue_bank`
    nonfinite: Int[Array, "S K"]  # failed nodes per saved step and hypothesis
    names: tuple = eqx.field(static=True)
    # `run_bank(..., refine=...)`: the `RefineReport`s (one per refinement), else None
    refinement: Any = None

    def __getitem__(self, key: str | int) -> dict:
        """All per-hypothesis fields of hypothesis `key` (its name or index) as a dict."""
        k = hypothesis_index(self.names, key)
        return {
            "probability": self.probabilities[..., k],
            "log_evidence": self.log_evidence[..., k],
            "theta_mean": self.theta_mean[k],
            "theta_sd": self.theta_sd[k],
            "theta_cov": self.theta_cov[k],
            "marginals": self.marginals[k],
            "x_mean": self.x_mean[k],
            "x_cov": self.x_cov[k],
            "nonfinite": self.nonfinite[..., k],
        }

    @property
    def failed(self) -> Array:
        """(S,) bool: some node of some hypothesis has a non-finite log-likelihood."""
        return jnp.any(self.nonfinite > 0, axis=-1)


def _scan_record(state: BankState, ys, ts, dts, save_every: int, unroll: int, obs=None):
    """Scan the record; summaries after every `save_every` steps and after the last.

    `obs`: None (NaN = missing), True (complete record) or a boolean (T, m) of observed
    components (see `_step_one`)."""
    T = ys.shape[0]
    plans = state.plans
    # the scan carries only the arrays: a model may hold callables (LinearGaussian)
    state, static = eqx.partition(state, eqx.is_array)
    scanned = obs is not None and obs is not True

    def step(st, inp):
        y, t, dt = inp[:3]
        o = inp[3] if scanned else obs
        return eqx.filter(_advance(eqx.combine(st, static), y, t, dt, o), eqx.is_array), None

    local = any(p.kind == "regression" for p in plans)

    def sub_block(st, inp):
        st = eqx.tree_at(lambda s: s.carries, st, _with_local_sums(st.carries, True))
        st, _ = jax.lax.scan(step, st, inp, unroll=unroll)
        return eqx.tree_at(lambda s: s.carries, st, _with_local_sums(st.carries, False)), None

    def block(st, inp):
        L = inp[0].shape[0]
        sub = _sub_length(L) if local else None
        if sub is None:
            st, _ = jax.lax.scan(step, st, inp, unroll=unroll)
        else:  # the data sums in sub-blocks (`_with_local_sums`)
            parts = jax.tree.map(lambda a: a.reshape((L // sub, sub) + a.shape[1:]), inp)
            st, _ = jax.lax.scan(sub_block, st, parts)
        st = eqx.combine(st, static)
        summ = bank_summary(st)
        st = _observe_decision(st, summ.probabilities)
        return eqx.filter(st, eqx.is_array), summ

    nblk, rem = divmod(T, save_every)
    outs = []
    xs = (ys, ts, dts, obs) if scanned else (ys, ts, dts)
    if nblk:
        head = jax.tree.map(
            lambda a: a[: nblk * save_every].reshape((nblk, save_every) + a.shape[1:]), xs
        )
        state, summ = jax.lax.scan(block, state, head)
        outs.append(summ)
    if rem:
        tail = jax.tree.map(lambda a: a[nblk * save_every :][None], xs)
        state, summ = jax.lax.scan(block, state, tail)
        outs.append(summ)
    summ = jax.tree.map(lambda *a: jnp.concatenate(a), *outs) if len(outs) > 1 else outs[0]
    return eqx.combine(state, static), summ


# Sub-blocks of the regression path's data sums: within one, s00 and s0 add plainly into
# local sums (≤ _SUB_MAX terms), which join the running sums in one compensated addition
_SUB_MIN, _SUB_MAX = 8, 256


def _sub_length(steps: int) -> int | None:
    """Sub-block length for blocks of `steps` steps (its largest divisor in [_SUB_MIN,
    _SUB_MAX]), or None when it has none (then every step's addition is compensated)."""
    for d in range(min(steps, _SUB_MAX), _SUB_MIN - 1, -1):
        if steps % d == 0:
            return d
    return None


def _with_local_sums(carries, on: bool):
    """Regression carries with (on) zero local sums of s00 and s0 for a sub-block, or (off)
    with their local sums folded into the running sums and dropped."""
    out = []
    for c in carries:
        if not isinstance(c, _RegressionCarry):
            out.append(c)
        elif on:
            out.append(
                dataclasses.replace(c, s00_l=jnp.zeros_like(c.s00), s0_l=jnp.zeros_like(c.s0))
            )
        else:
            s00, s00_c = _kadd(c.s00, c.s00_c, c.s00_l)
            s0, s0_c = _kadd(c.s0, c.s0_c, c.s0_l)
            out.append(
                dataclasses.replace(
                    c, s00=s00, s0=s0, s00_c=s00_c, s0_c=s0_c, s00_l=None, s0_l=None
                )
            )
    return tuple(out)


def _saved_indices(T: int, save_every: int) -> np.ndarray:
    """0-based steps after which `_scan_record` saves: every save_every-th and the last."""
    saved = np.arange(save_every - 1, T, save_every)
    if T % save_every:
        saved = np.append(saved, T - 1)
    return saved


def _result(state: BankState, summ: BankSummary, saved) -> BankResult:
    hs = summ.hypotheses
    return BankResult(
        summ.probabilities,
        summ.log_evidence,
        tuple(h.theta_mean for h in hs),
        tuple(h.theta_sd for h in hs),
        tuple(h.theta_cov for h in hs),
        tuple(h.marginals for h in hs),
        tuple(h.x_mean for h in hs),
        tuple(h.x_cov for h in hs),
        tuple(h.log_weights for h in hs),
        state.decision,
        state.decision_step,
        jnp.asarray(saved),
        state,
        summ.nonfinite,
        tuple(p.label for p in state.plans),
    )


@eqx.filter_jit
def _run_jit(state, ys, ts, dts, save_every, unroll, obs=None):
    return _scan_record(state, ys, ts, dts, save_every, unroll, obs)


def _observed_mask(observed, ys):
    """Validate `observed` against ys (T, m): None, True, or a boolean (T,) / (T, m) mask.

    Where it declares a component observed, ys must not be NaN there: that is reported as an
    error (inside jit too) rather than passed on as a NaN log-evidence."""
    if observed is None:
        return None, ys
    T, m = ys.shape
    if observed is True:
        bad = jnp.isnan(ys)
        mask = True
    elif observed is False or isinstance(observed, bool | int | float | str):
        raise ValueError(f"observed must be None, True or a boolean mask, got {observed!r}")
    else:
        mask = jnp.asarray(observed)
        if mask.dtype != jnp.bool_:
            raise ValueError(f"observed must be a boolean mask, got dtype {mask.dtype}")
        if mask.ndim == 1 and m == 1:
            mask = mask[:, None]
        if mask.shape != (T, m):
            raise ValueError(f"observed must have shape ({T}, {m}), got {mask.shape}")
        bad = jnp.isnan(ys) & mask
        ys = jnp.where(mask, ys, jnp.nan)  # values outside the mask are never used
    ys = eqx.error_if(ys, jnp.any(bad), "ys holds NaN where `observed` declares it observed")
    return mask, ys


def run_bank(
    hypotheses: Sequence[Hypothesis],
    ys: Float[Array, "T m"],
    ts: Float[Array, " T"],
    *,
    save_every: int = 1,
    threshold: float = 0.99,
    prior_probs=None,
    floor: float = 0.0,
    structure: str = "auto",
    save_nodes: bool = False,
    chunk_size: int | None = None,
    unroll: int = 1,
    refine: bool | dict | None = None,
    progress=None,
    on_nonfinite: str = "report",
    observed=None,
) -> BankResult:
    """Run the adaptive bank (paper §3) over a record and return its saved summaries.

    One Kalman filter per (hypothesis, node); node log-weights log μ0 + Σ log L (eqs (5)-(6))
    normalised with log-sum-exp; per hypothesis the θ posterior mean and covariance (eq. (7);
    circular for angle axes), the mixture state mean and covariance (eq. (8)) and the
    log-evidence; hypothesis probabilities from prior_probs × evidence; the decision is the first
    hypothesis whose probability exceeds `threshold` at a saved step.

    ys: (T, m) or (T,) for m = 1, NaN = missing; ts: (T,). Summaries are saved after every
    `save_every` steps and after the last. `chunk_size` (a multiple of save_every) processes the
    record in time chunks through one compiled function, passing the carry on. `structure`:
    "auto" picks the fastest exact path, "shared" disables the regression path, "general"
    forces one independent filter per node. Works under jit and vmap (over records) and is
    differentiable w.r.t. data and grid node values.

    `refine`: True, or a dict of options (`priors` and any `adaptive_jax.refine.refine_in_jit`
    keyword such as `num_nodes`, `rule`, `width`), first refines the hypotheses' grids on the
    record (gradient-based grid refinement) and runs the bank on the refined grids, where a
    hypothesis that fails to refine keeps its coarse grid; `result.refinement` holds one
    `adaptive_jax.refine.Refinement` (per hypothesis a result code and the mode and Laplace
    covariance). Traceable: under `jax.jit` and `jax.vmap` over records (each record gets its
    own nodes) with static shapes, so new data never recompile. With `refine_at` (record
    lengths at which to refine in turn, `refine_schedule`) or `fallback="grid"` the
    refinement runs host-side (not traceable); then `result.refinement` holds one
    `Refinement` per refinement.
    `progress`: a callable (steps done, steps in all) called after each time chunk.

    Bad input. ts must be finite and strictly increasing and ys finite or NaN, with squares
    that do not overflow (±inf is refused, not read as missing: it is a fault, not a gap);
    concrete values that break this raise ValueError naming the argument and the index. Grid
    problems are refused by `Hypothesis`. Inside jit/vmap nothing can be refused by value:
    a node whose filter then fails (log-likelihood NaN or ±inf) is left out and counted in
    `result.nonfinite` (S, K). `on_nonfinite="raise"` turns any count > 0 into an error:
    FloatingPointError naming the hypotheses when the result is concrete, an `eqx.error_if`
    runtime error when traced; the default "report" only counts.

    `observed` declares the missing-data pattern instead of reading it from ys' NaNs: True
    (the record is complete) or a boolean (T, m) (or (T,) for m = 1) mask of observed
    components. A NaN in ys where `observed` says observed raises an error (also under jit);
    values outside the mask are ignored. Results equal those of the NaN-derived pattern, but
    the pattern no longer depends on ys: under `jax.vmap` over records sharing it (an
    unbatched mask, or True) every covariance-side quantity (P, Λ, K, log det Λ) and, on the
    regression path, the regressor columns' recursions and their sums are computed once for
    the whole batch, and each record carries only its data-dependent recursions.
    """
    if int(save_every) != save_every or save_every < 1:
        raise ValueError(f"save_every must be a positive integer, got {save_every}")
    _check_on_nonfinite(on_nonfinite)
    if refine:
        from .refine import _run_bank_refined

        if not isinstance(refine, bool | dict):
            raise ValueError(f"refine must be True or a dict of options, got {refine!r}")
        bank_kwargs = dict(
            save_every=save_every, threshold=threshold, prior_probs=prior_probs, floor=floor,
            structure=structure, save_nodes=save_nodes, chunk_size=chunk_size, unroll=unroll,
            progress=progress, on_nonfinite=on_nonfinite, observed=observed,
        )  # fmt: skip
        return _run_bank_refined(
            hypotheses, ys, ts, dict(refine) if isinstance(refine, dict) else {}, bank_kwargs
        )
    check_record_values(ys, ts)  # refuse bad values before anything is compiled
    state = bank_init(
        hypotheses,
        prior_probs=prior_probs,
        threshold=threshold,
        floor=floor,
        structure=structure,
        save_nodes=save_nodes,
        dtype=_record_dtype(ys),
    )
    ys, ts = as_records(ys, ts, state.plans[0].m)
    ys = ys.astype(state.log_prior_h.dtype)
    ts = ts.astype(state.log_prior_h.dtype)
    dts = time_steps(ts)
    state = eqx.tree_at(lambda s: s.t_prev, state, ts[0] - dts[0])
    return continue_bank(
        state, ys, ts, dts, save_every=save_every, chunk_size=chunk_size, unroll=unroll,
        progress=progress, on_nonfinite=on_nonfinite, observed=observed,
    )  # fmt: skip


def continue_bank(
    state: BankState,
    ys,
    ts,
    dts=None,
    *,
    save_every: int = 1,
    chunk_size: int | None = None,
    unroll: int = 1,
    start: int = 0,
    progress=None,
    on_nonfinite: str = "report",
    observed=None,
) -> BankResult:
    """Feed a further record segment to a bank state (the carry is passed on).

    `progress` (done, total) is called after each chunk, once its work is done; `observed` as
    in `run_bank`. Checks and failure reporting as in `run_bank`; ts[0] must also come after
    the state's last time, and given `dts` must be finite and positive (when concrete).
    """
    _check_on_nonfinite(on_nonfinite)
    ys, ts = as_records(ys, ts, state.plans[0].m)
    if dts is None:
        check_times(ts, before=state.t_prev)
    elif not isinstance(dts, jax.core.Tracer):
        d = np.asarray(dts, dtype=float)
        if d.shape != ts.shape or not np.all(np.isfinite(d) & (d > 0)):
            raise ValueError(f"dts must be {ts.shape[0]} finite positive steps, got {d}")
    dtype = state.log_prior_h.dtype
    ys, ts = ys.astype(dtype), ts.astype(dtype)
    obs, ys = _observed_mask(observed, ys)
    T = ys.shape[0]
    if dts is None:
        dts = jnp.concatenate([ts[:1] - state.t_prev, jnp.diff(ts)])
    if chunk_size is None:
        chunk_size = T  # one chunk: any save_every (the last step is saved too)
    elif int(chunk_size) != chunk_size or chunk_size < 1 or chunk_size % save_every:
        raise ValueError(f"chunk_size must be a positive multiple of save_every, got {chunk_size}")
    results = []
    for lo in range(0, T, chunk_size):
        hi = min(T, lo + chunk_size)
        o = obs if obs is None or obs is True else obs[lo:hi]
        state, summ = _run_jit(state, ys[lo:hi], ts[lo:hi], dts[lo:hi], save_every, unroll, o)
        results.append((summ, _saved_indices(hi - lo, save_every) + lo + start))
        if progress is not None:
            jax.block_until_ready(state)  # dispatch is asynchronous: count finished work
            progress(hi, T)
    summ = jax.tree.map(lambda *a: jnp.concatenate(a), *[r[0] for r in results])
    saved = np.concatenate([r[1] for r in results])
    return _handle_nonfinite(_result(state, summ, saved), on_nonfinite)


def _check_on_nonfinite(on_nonfinite):
    if on_nonfinite not in ("report", "raise"):
        raise ValueError(f"on_nonfinite must be 'report' or 'raise', got {on_nonfinite!r}")


def _handle_nonfinite(res: BankResult, on_nonfinite: str) -> BankResult:
    """`on_nonfinite="raise"`: refuse a result with failed nodes (see `run_bank`)."""
    if on_nonfinite == "report":
        return res
    bad = res.nonfinite
    if not isinstance(bad, jax.core.Tracer):
        counts = np.asarray(bad)
        if np.any(counts > 0):
            first = int(np.flatnonzero(np.any(counts > 0, axis=1))[0])
            step = int(np.asarray(res.saved_steps)[first])
            sizes = [p.Mc * p.Mm for p in res.state.plans]
            which = ", ".join(
                f"{name!r}: {int(c)} of {size}"
                for name, c, size in zip(res.names, counts[-1], sizes, strict=True)
                if c
            )
            raise FloatingPointError(
                f"non-finite log-likelihood at grid nodes (failed filters), first seen at saved "
                f"step {step}; "
                f"at the end, per hypothesis, {which}. Check ts (finite, increasing), ys (no "
                "overflow) and the grid (nodes inside the model's domain)"
            )
        return res
    probs = eqx.error_if(
        res.probabilities,
        jnp.any(bad > 0),
        "run_bank: non-finite log-likelihood at some grid nodes (failed filters); see "
        "result.nonfinite with on_nonfinite='report'",
    )
    return dataclasses.replace(res, probabilities=probs)


def _record_dtype(ys):
    dt = jnp.asarray(ys).dtype
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)


# --------------------------------------------------------------------------------------------
# Estimates without knowing the true hypothesis: the most probable one's, and the model average


class SharedEstimates(eqx.Module):
    """Estimates of the parameters and state components that several hypotheses share, at
    each saved step (leading axis S), without knowing which hypothesis is true.

    most_probable (S,): index of the most probable hypothesis (the paper's rule: report its
    estimate). `best_*`: that hypothesis' estimate; `average_*`: the model average over the
    hypotheses that have the quantity, weights Pr(h_k | Y) renormalised over them:
    mean m̄ = Σ p_k m_k (circular for angle axes: atan2(Σ p_k sin m_k, Σ p_k cos m_k)),
    variance Σ p_k (s_k² + (m_k − m̄)²) (deviations wrapped for angles); states alike with
    covariances Σ p_k (P_k + (x_k − x̄)(x_k − x̄)ᵀ). Parameters {name: (S,)}; states
    (S, n_s) and (S, n_s, n_s) over `state_names`. A quantity the most probable hypothesis
    lacks is NaN in `best_*`.
    """

    most_probable: Int[Array, " S"]
    best_theta_mean: dict
    best_theta_sd: dict
    average_theta_mean: dict
    average_theta_sd: dict
    best_x_mean: Array
    best_x_cov: Array
    average_x_mean: Array
    average_x_cov: Array
    param_names: tuple = eqx.field(static=True)
    state_names: tuple = eqx.field(static=True)


def shared_estimates(
    result: BankResult,
    params: Sequence[str] | None = None,
    states: dict | None = None,
) -> SharedEstimates:
    """The most probable hypothesis' estimates and the model average (`SharedEstimates`) of
    the parameters and states the hypotheses of a `run_bank` result share.

    params: grid parameter names (default: those on every hypothesis' grid); each must be on
    at least one. states: {label: per-hypothesis state index, or None where a hypothesis lacks
    the component}, an explicit mapping; default: the common layout, components 0 … n − 1
    with n the smallest state dimension, labelled "x0", "x1", … (hypotheses built as sums of
    the same leading components share them position by position). Traceable (under jit/vmap).
    Raises ValueError for a name no hypothesis has, or a mapping of the wrong length or range.
    """
    K = len(result.names)
    plans = result.state.plans
    if params is None:
        params = [n for n in plans[0].names if all(n in p.names for p in plans)]
    params = tuple(params)
    for n in params:
        if not any(n in p.names for p in plans):
            raise ValueError(f"params: no hypothesis has a parameter {n!r}")
    if states is None:
        n_min = min(p.n for p in plans)
        states = {f"x{i}": (i,) * K for i in range(n_min)}
    states = {k: tuple(v) for k, v in states.items()}
    for k, v in states.items():
        if len(v) != K:
            raise ValueError(f"states[{k!r}] must give one index (or None) per hypothesis, got {v}")
        for j, i in enumerate(v):
            if i is not None and not 0 <= int(i) < plans[j].n:
                raise ValueError(
                    f"states[{k!r}][{j}] must be in [0, {plans[j].n}) or None, got {i}"
                )
    probs = result.probabilities  # (S, K)
    best = jnp.argmax(probs, axis=-1)
    S = probs.shape[0]
    dtype = probs.dtype
    nan = jnp.full((S,), jnp.nan, dtype)

    def pick(stack):  # (S, K, ...) -> (S, ...) at the most probable hypothesis
        idx = best.reshape((S, 1) + (1,) * (stack.ndim - 2))
        return jnp.take_along_axis(stack, idx, axis=1)[:, 0]

    bm, bs, am, asd = {}, {}, {}, {}
    for n in params:
        has = [n in p.names for p in plans]
        period = next(p.periods[p.names.index(n)] for p in plans if n in p.names)
        m = jnp.stack([result.theta_mean[k][n] if has[k] else nan for k in range(K)], 1)
        s = jnp.stack([result.theta_sd[k][n] if has[k] else nan for k in range(K)], 1)
        w = probs * jnp.asarray(has, dtype)
        w = w / jnp.sum(w, axis=1, keepdims=True)
        m0 = jnp.where(jnp.asarray(has), m, 0.0)
        s0 = jnp.where(jnp.asarray(has), s, 0.0)
        if period is None:
            mean = jnp.sum(w * m0, 1)
            dev = m0 - mean[:, None]
        else:
            a = m0 * (2 * math.pi / period)
            mean = jnp.arctan2(jnp.sum(w * jnp.sin(a), 1), jnp.sum(w * jnp.cos(a), 1))
            mean = mean * (period / (2 * math.pi))
            dev = _wrap(m0 - mean[:, None], period)
        am[n] = mean
        asd[n] = jnp.sqrt(jnp.sum(w * (s0**2 + dev**2), 1))
        bm[n] = pick(m)
        bs[n] = pick(s)
    names = tuple(states)
    ns = len(names)
    xm = jnp.full((S, K, ns), jnp.nan, dtype)
    xc = jnp.full((S, K, ns, ns), jnp.nan, dtype)
    have = np.zeros((K, ns), bool)
    for k in range(K):
        idx = [states[c][k] for c in names]
        for a, i in enumerate(idx):
            if i is None:
                continue
            have[k, a] = True
            xm = xm.at[:, k, a].set(result.x_mean[k][:, int(i)])
            for b, j in enumerate(idx):
                if j is not None:
                    xc = xc.at[:, k, a, b].set(result.x_cov[k][:, int(i), int(j)])
    if ns:
        w = probs[:, :, None] * jnp.asarray(have, dtype)[None]  # (S, K, ns)
        w = w / jnp.sum(w, axis=1, keepdims=True)
        x0 = jnp.where(jnp.asarray(have)[None], xm, 0.0)
        xbar = jnp.sum(w * x0, 1)
        dx = jnp.where(jnp.asarray(have)[None], x0 - xbar[:, None, :], 0.0)
        c0 = jnp.where(jnp.asarray(have[:, :, None] & have[:, None, :])[None], xc, 0.0)
        # pairwise weights: the renormalised weight of hypotheses holding both components
        wp = probs[:, :, None, None] * jnp.asarray(have[:, :, None] & have[:, None, :], dtype)
        wp = wp / jnp.sum(wp, axis=1, keepdims=True)
        xcov = jnp.sum(wp * (c0 + dx[..., :, None] * dx[..., None, :]), 1)
    else:
        xbar = jnp.zeros((S, 0), dtype)
        xcov = jnp.zeros((S, 0, 0), dtype)
    return SharedEstimates(best, bm, bs, am, asd, pick(xm), pick(xc), xbar, xcov, params, names)
