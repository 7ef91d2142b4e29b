"""Gradient-based grid refinement (docs/refinement.md): put the θ-nodes where the posterior is.

A fixed grid over a wide prior range collapses onto one node once the posterior of a scale
parameter narrows below the node spacing: the estimate is biased by up to half a spacing, the
reported SD is too small and the log-evidence is a poor quadrature. `refine` replaces the grid of
each hypothesis by one laid over its Laplace approximation:

1. the coarse posterior over the covariance nodes (the objective of step 2 at every coarse
   node, in one batched pass, or a given `run_bank(..., save_nodes=True)` result) gives the
   starting point, its best node, and is checked for several well-separated local maxima of
   non-negligible weight (then the coarse grid is kept);
2. an optimistix minimiser maximises log p(θ_c | Y) over the *covariance* parameters θ_c
   (those entering Φ, Γ, H, Ψ or P0) in an unconstrained parametrisation u (u = log θ for
   positive axes, the angle itself for circular axes, θ otherwise), including the Jacobian, so
   the mode and the Hessian are those of the density of u. The default, `LatticeNewton`, takes
   Newton steps from fits on a lattice of points evaluated side by side in one bank pass per
   step (the bank's cost is the sequential scan, not the number of points), so a refinement
   costs 3-7 passes over the record; any other minimiser (e.g. `optx.BFGS`) runs on
   forward-mode gradients in coordinates whitened by the autodiff Hessian at the start (each
   gradient about 3 passes, each Hessian about 8) — the two agree (tests/test_refine.py);
3. the Laplace covariance C = (−∇²_u log p)⁻¹ at the mode gives a new grid on ±`width` SDs
   (regular nodes) or Gauss–Hermite nodes in z, u = u* + L z (L Lᵀ = C: rotated onto the
   posterior axes when the hypothesis has no mean axes, axis-aligned with the marginal SDs
   otherwise); with `outer_nodes` (regular rule) each axis also gets cells of geometrically
   growing width on either side out to the coarse grid's range, so that the bank re-run from
   the start also holds the early posteriors of a long record, wider than its final one;
4. the new hypothesis' node weights are prior pdf × quadrature weight × |dθ/du|, i.e. the cell
   volume of each node in the original parameter space, so re-running the bank gives the
   posterior and a log-evidence that is a quadrature of ∫ L(θ) p(θ) dθ over the refined region.

One computation, traceable. Steps 1-4 are `refine_in_jit`: static shapes (a fixed number of
refined nodes per covariance axis, at most `max_steps` optimiser steps inside optimistix' own
loop, a fixed number of optimiser starts), every failure a `RefineResult` code in the returned
pytree, and the fallback an array computation — refined and coarse nodes share one padded
layout and `jnp.where` selects, where the code is not `successful`, a local midpoint grid
re-laid on the posterior's own moments (`fallback="local"`, the default) or the coarse grid. It runs
under `jax.jit`, `jax.vmap` over records and inside `monte_carlo`; new data never recompile.
`refine` is a host-side wrapper over the same compiled function: it reads the codes into a
`RefineReport`, returns the input hypothesis where the refinement failed, and adds the
host-only `fallback="grid"` and `refine_schedule`.

No Laplace region. Where the mode lies on the edge of the prior's support (a grid-implied
prior's outer cell edge, a τ at the end of its range), where −∇² log p is not positive definite,
or where the optimiser stops short, there is no Gaussian to lay nodes on. `refine_in_jit` (and
`run_bank(refine=...)`) then fall back by default to a local product midpoint grid in u, cut
to the coarse grid's range and re-laid on its own posterior mean and SD (`_local_grid_traced`),
and the host-side `refine` keeps the coarse grid (with the reason). Its `fallback="grid"`
follows the posterior instead on a local product midpoint grid in u along its principal axes
(from the Hessian, or the conditional SDs), cut to the bounding box of the prior's support,
and moved to that grid's posterior mean and covariance until they settle (a few batched
passes): the truncated posterior, with the resolution of its cells (a posterior pressed against
an edge: SDs 5-12 % low on 5 cells).

Mean axes. Parameters that enter only χ and x0 (e.g. a heading K in a `Harmonic`) are not
refined: their axes are kept node for node. The objective for θ_c is the log of the marginal
over the mean grid, log Σ_j p(θ_c, m_j) vol_j L(θ_c, m_j), which the bank computes exactly for all
mean nodes at once (the regression path: one Riccati recursion per θ_c) and which is smooth in
θ_c. The refined hypothesis is the product of the refined covariance axes and the untouched
mean axes, so the bank still marginalises over the mean parameters exactly on their grid.

Prior density. The new weights need the prior *density* at off-grid points. By default it is
the hypothesis' own (`Hypothesis(prior=callable)` keeps the callable as `prior_pdf`); pass
another with `priors=[log_pdf, ...]` (θ -> log pdf); for a hypothesis whose prior is a weight
array, the density implied by its grid is used: log weight − log cell volume,
interpolated linearly in u between the covariance nodes (extrapolated into the outer half-cells),
−inf beyond the outer cell edges (the coarse grid's cells are the prior's support) and
normalised to unit mass there. A uniform prior over a `log_axis` so implies the log-uniform
density on its cells. Angle covariance axes and explicit node lists need `priors=`. A prior
callable with a `support` method (θ -> bool) has it used where only the support matters (the
fallback's bounding box of the support): cheaper than the density where that is costly.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from ._bank import BankResult, _make_plans, _record_dtype, run_bank
from ._grid import Hypothesis, Nodes
from ._grid import log_cell_volume as _log_cell_volume
from ._grid import outer_cell_edges as _cell_edges
from ._numerics import logsumexp

__all__ = [
    "HypothesisRefinement",
    "LatticeNewton",
    "RefineReport",
    "RefineResult",
    "RefinedHypothesis",
    "Refinement",
    "refine",
    "refine_in_jit",
    "refine_schedule",
    "result_codes",
    "result_name",
    "run_refined",
]

# statuses of a refinement that replaced the coarse grid (Laplace region, or the local grid)
REFINED_STATUSES = ("refined", "truncated")

_RESULT_NAMES = (
    "successful",
    "max_steps_reached",
    "nonlinear_max_steps_reached",
    "nonlinear_divergence",
    "nonfinite",
    "singular",
    "breakdown",
    "stagnation",
    "conlim",
    "nonfinite_input",
)


# --------------------------------------------------------------------------------------------
# Report


def _by_name(entries, key):
    """Per-hypothesis entry by position or by hypothesis name (KeyError naming the choices)."""
    if isinstance(key, str):
        for e in entries:
            if e.name == key:
                return e
        raise KeyError(f"no hypothesis {key!r}; have {[e.name for e in entries]}")
    return entries[key]


@dataclasses.dataclass(frozen=True)
class HypothesisRefinement:
    """What `refine` did with one hypothesis (angles in radians, u = unconstrained coordinates).

    status: "refined", or why the coarse grid was kept: "multimodal" (several well-separated
    coarse local maxima of non-negligible weight, listed in `modes`, from which the optimiser
    reaches distinct optima; maxima that lead to one optimum are noted in `message`),
    "not_converged" (the optimiser stopped without success, or the Newton decrement at its
    end exceeds the tolerance), "hessian_not_pd" (−∇² log p not positive definite at the optimum),
    "nonfinite", "at_boundary" (the mode lies on the edge of the prior's support, e.g. a
    coarse grid's outer cell edge with the grid-implied prior), "too_wide" (an angle's Laplace
    region spans more than a period),
    "no_covariance_axes" (only mean axes: nothing to refine), "no_prior_pdf" (an explicit node
    list needs `priors=`). With `refine(..., fallback="grid")`, "truncated": no Laplace region
    inside the support (mode on its edge, −∇² log p not positive definite even with the
    autodiff Hessian, optimiser not converged, or Laplace nodes outside the support), so the
    posterior was followed on a local midpoint grid in u cut to the prior's support
    (`message` says why and how many passes); it counts as refined.
    """

    name: str
    status: str
    message: str
    cov_names: tuple
    mean_names: tuple
    transforms: dict  # cov name -> "log" | "angle" | "identity"
    start_theta: dict | None  # best coarse node
    map_theta: dict | None  # θ(u*), u* the mode of the density of u
    map_u: np.ndarray | None
    laplace_cov_u: np.ndarray | None  # (d, d) in u
    laplace_cov: np.ndarray | None  # (d, d) in θ (delta method)
    laplace_sd: dict | None  # sqrt diag of laplace_cov
    log_target: float | None  # log p(θ_c | Y) + const at the mode (unnormalised, in u)
    result: str | None  # optimistix RESULTS name
    steps: int | None
    newton_decrement: float | None  # √(gᵀ H⁻¹ g) at the end, in posterior SDs
    hessian_pd: bool | None
    multimodal: bool
    modes: tuple  # coarse local maxima: ({name: value}, weight relative to the top)
    at_edge: bool  # the best coarse node lies on the edge of its grid
    num_nodes: int  # nodes of the returned hypothesis
    log_pdf: Any  # the prior density used (pass on to a later refinement)

    @property
    def refined(self) -> bool:
        return self.status in REFINED_STATUSES

    @property
    def converged(self) -> bool:
        return self.result == "successful" and self.status not in ("not_converged", "nonfinite")


@dataclasses.dataclass(frozen=True)
class RefineReport:
    """Per-hypothesis `HypothesisRefinement`s (index or look up by name) and the record length."""

    entries: tuple
    record_length: int
    outcome: Any = None  # the traceable refinement's `Refinement` (result codes, arrays)

    def __getitem__(self, key) -> HypothesisRefinement:
        return _by_name(self.entries, key)

    def __len__(self):
        return len(self.entries)

    def __iter__(self):
        return iter(self.entries)

    @property
    def all_refined(self) -> bool:
        return all(e.refined for e in self.entries)

    @property
    def priors(self) -> list:
        """The prior densities used, in hypothesis order (for `refine(..., priors=...)`)."""
        return [e.log_pdf for e in self.entries]

    def __str__(self) -> str:
        lines = [f"refinement on {self.record_length} measurements:"]
        for e in self.entries:
            head = f"  {e.name}: {e.status}"
            if e.map_theta is not None:
                th = ", ".join(
                    f"{k}={e.map_theta[k]:.6g}±{e.laplace_sd[k]:.3g}"
                    if e.laplace_sd
                    else f"{k}={e.map_theta[k]:.6g}"
                    for k in e.cov_names
                )
                head += f" ({th}; {e.result}, {e.steps} steps, {e.num_nodes} nodes)"
            if e.message:
                head += f" — {e.message}"
            lines.append(head)
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Parametrisation


def _to_u(kind, theta):
    return jnp.log(theta) if kind == "log" else theta


def _from_u(kind, u):
    return jnp.exp(u) if kind == "log" else u


def _log_jac(kinds, u):
    """log |dθ/du| summed over the axes."""
    return sum((u[i] for i, k in enumerate(kinds) if k == "log"), jnp.zeros((), u.dtype))


def _transform_of(values, period) -> str:
    if period is not None:
        return "angle"
    return "log" if np.all(np.asarray(values) > 0) else "identity"


# --------------------------------------------------------------------------------------------
# Prior densities


class _GridDensity(eqx.Module):
    """The prior density implied by a product grid (log weight − log cell volume), linear in u
    between the covariance nodes, exact at the mean nodes, −inf beyond the outer cell edges."""

    u_nodes: tuple  # per cov axis (M_a,) in u, ascending
    u_lo: tuple  # outer cell edges in u
    u_hi: tuple
    mean_nodes: tuple  # per mean axis (M_a,)
    table: jax.Array  # log density, shape (cov sizes..., mean sizes...)
    order: tuple  # per cov axis: argsort used to make it ascending
    cov_names: tuple = eqx.field(static=True)
    kinds: tuple = eqx.field(static=True)
    mean_names: tuple = eqx.field(static=True)
    mean_periods: tuple = eqx.field(static=True)

    def __call__(self, theta):
        tab = self.table
        inside = jnp.asarray(True)
        # mean axes: index of the (exactly matching) node
        idx_mean = []
        for name, nodes, period in zip(
            self.mean_names, self.mean_nodes, self.mean_periods, strict=True
        ):
            diff = theta[name] - nodes
            if period is not None:
                diff = diff - period * jnp.round(diff / period)
            idx_mean.append(jnp.argmin(jnp.abs(diff)))
        # cov axes: multilinear interpolation in u
        corners = [(jnp.ones((), tab.dtype), ())]
        for name, kind, un, lo, hi, order in zip(
            self.cov_names, self.kinds, self.u_nodes, self.u_lo, self.u_hi, self.order, strict=True
        ):
            u = _to_u(kind, theta[name])
            inside = inside & (u >= lo) & (u <= hi)
            uc = jnp.clip(u, lo, hi)  # linear extrapolation into the outer half-cells
            if un.shape[0] == 1:
                pairs = [(order[0], jnp.ones((), tab.dtype))]
            else:
                j = jnp.clip(jnp.searchsorted(un, uc, side="right") - 1, 0, un.shape[0] - 2)
                f = (uc - un[j]) / (un[j + 1] - un[j])
                pairs = [(order[j], 1 - f), (order[j + 1], f)]
            corners = [(w * fw, ix + (k,)) for w, ix in corners for k, fw in pairs]
        # linear in u of the log density (exact for a log-uniform prior on a log axis)
        out = jnp.zeros((), tab.dtype)
        for w, ix in corners:
            v = tab[tuple(ix) + tuple(idx_mean)]
            fin = jnp.isfinite(v)
            out = out + jnp.where(fin, w * jnp.where(fin, v, 0.0), 0.0)
            inside = inside & (fin | (w == 0))
        return jnp.where(inside, out, -jnp.inf)


def _grid_density(h: Hypothesis, cov_axes, mean_axes) -> _GridDensity:
    """The density implied by a product grid's prior weights (see `_GridDensity`)."""
    vols = [
        _log_cell_volume(np.asarray(v), p) for v, p in zip(h.axis_values, h.periods, strict=True)
    ]
    logw = np.asarray(h.log_prior, dtype=float).reshape(h.shape)
    for a, lv in enumerate(vols):
        logw = logw - lv.reshape([-1 if i == a else 1 for i in range(len(vols))])
    table = np.transpose(logw, tuple(cov_axes) + tuple(mean_axes))
    u_nodes, u_lo, u_hi, orders, kinds = [], [], [], [], []
    for a in cov_axes:
        x = np.asarray(h.axis_values[a], dtype=float)
        kind = _transform_of(x, h.periods[a])
        if kind == "angle":
            raise ValueError("grid-implied density over an angle covariance axis: pass priors=")
        order = np.argsort(x)
        xs = x[order]
        lo, hi = _cell_edges(xs)
        u = np.log(xs) if kind == "log" else xs
        u_nodes.append(jnp.asarray(u))
        u_lo.append(float(np.log(lo) if kind == "log" else lo))
        u_hi.append(float(np.log(hi) if kind == "log" else hi))
        orders.append(jnp.asarray(order))
        kinds.append(kind)
    dens = _GridDensity(
        tuple(u_nodes),
        tuple(u_lo),
        tuple(u_hi),
        tuple(jnp.asarray(h.axis_values[a]) for a in mean_axes),
        jnp.asarray(table),
        tuple(orders),
        tuple(h.names[a] for a in cov_axes),
        tuple(kinds),
        tuple(h.names[a] for a in mean_axes),
        tuple(h.periods[a] for a in mean_axes),
    )
    # normalise: the log-linear interpolation integrates to slightly more or less than the
    # grid's total weight (e.g. du / (2 sinh(du/2)) on a log axis); a midpoint rule in u over
    # the support fixes the constant
    d = len(cov_axes)
    n = {1: 4000, 2: 400}.get(d, 60)
    fine = [lo + (np.arange(n) + 0.5) * (hi - lo) / n for lo, hi in zip(u_lo, u_hi, strict=True)]
    mesh = [m.reshape(-1) for m in np.meshgrid(*fine, indexing="ij")]
    logdu = sum(math.log((hi - lo) / n) for lo, hi in zip(u_lo, u_hi, strict=True))
    grids = np.meshgrid(*[np.asarray(h.axis_values[a]) for a in mean_axes], indexing="ij")
    mean_nodes = {
        h.names[a]: jnp.asarray(g.reshape(-1)) for a, g in zip(mean_axes, grids, strict=True)
    }
    mean_vols = [_log_cell_volume(np.asarray(h.axis_values[a]), h.periods[a]) for a in mean_axes]
    mean_lv = (
        sum(m.reshape(-1) for m in np.meshgrid(*mean_vols, indexing="ij"))
        if mean_vols
        else np.zeros(1)
    )
    th_c = {
        name: np.exp(v) if kind == "log" else v
        for name, kind, v in zip(dens.cov_names, kinds, mesh, strict=True)
    }
    jac = sum(
        (v for kind, v in zip(kinds, mesh, strict=True) if kind == "log"), np.zeros(mesh[0].shape)
    )
    M = mean_lv.shape[0]

    def at(th_c):
        th = {**{k: jnp.full((M,), v) for k, v in th_c.items()}, **mean_nodes}
        return jax.scipy.special.logsumexp(jax.vmap(dens)(th) + mean_lv)

    vals = jax.jit(lambda th: jax.lax.map(at, th, batch_size=256))(
        {k: jnp.asarray(v) for k, v in th_c.items()}
    )
    total = float(jax.scipy.special.logsumexp(np.asarray(vals) + jac)) + logdu
    return eqx.tree_at(lambda g: g.table, dens, dens.table - total)


class _QuadraturePrior(eqx.Module):
    """Prior callable for a refined hypothesis: log pdf(θ) + log quadrature weight of the node
    (in θ space) − the log cell volume `Hypothesis` multiplies in (looked up by nearest node)."""

    log_pdf: Any
    u_table: jax.Array  # (Mc, d) refined covariance nodes in u
    correction: jax.Array  # (Mc,)
    cov_names: tuple = eqx.field(static=True)
    kinds: tuple = eqx.field(static=True)

    def __call__(self, theta):
        u = jnp.stack([_to_u(k, theta[n]) for n, k in zip(self.cov_names, self.kinds, strict=True)])
        j = jnp.argmin(jnp.sum((self.u_table - u) ** 2, axis=1))
        return jnp.asarray(self.log_pdf(theta)) + self.correction[j]


# --------------------------------------------------------------------------------------------
# The objective and its optimisation


class _Problem(eqx.Module):
    """log p(θ_c | Y) + const as a function of u, marginalised over the mean grid by the bank."""

    model: Any
    fixed: dict
    mean_values: tuple  # per mean axis
    mean_logvol: jax.Array  # (Mm,) log cell volumes of the mean nodes (C order)
    log_pdf: Any
    names: tuple = eqx.field(static=True)  # all grid names, in the hypothesis' order
    cov_names: tuple = eqx.field(static=True)
    mean_names: tuple = eqx.field(static=True)
    mean_periods: tuple = eqx.field(static=True)
    kinds: tuple = eqx.field(static=True)
    structure: str = eqx.field(static=True)

    def theta_c(self, u):
        return {
            n: _from_u(k, u[i])
            for i, (n, k) in enumerate(zip(self.cov_names, self.kinds, strict=True))
        }

    def log_target(self, u, ys, ts):
        tc = self.theta_c(u)
        mean = dict(zip(self.mean_names, self.mean_values, strict=True))
        axes = {n: (tc[n][None] if n in tc else mean[n]) for n in self.names}
        circ = {
            n: p for n, p in zip(self.mean_names, self.mean_periods, strict=True) if p is not None
        }
        h1 = Hypothesis(self.model, axes, fixed=self.fixed, circular=circ)
        T = ys.shape[0]
        r = run_bank([h1], ys, ts, save_every=T, save_nodes=True, structure=self.structure)
        Mm = self.mean_logvol.shape[0]
        ll = r.log_weights[0][-1] + r.log_evidence[-1, 0] + math.log(Mm)
        nodes = h1.nodes()
        lp = jax.vmap(lambda th: jnp.asarray(self.log_pdf({**self.fixed, **th})))(nodes)
        total = lp + self.mean_logvol + ll
        lse = logsumexp(total)
        return (lse + _log_jac(self.kinds, u)).astype(u.dtype)


def _fwd_value_grad(fn):
    """(value, gradient) of a scalar fn of a small vector by forward mode (d JVPs): much cheaper
    to compile through the bank's scan than reverse mode."""

    def with_aux(u):
        v = fn(u)
        return v, v

    return lambda u: jax.jacfwd(with_aux, has_aux=True)(u)[::-1]


def _fwd_grad_fn(fn):
    """fn with a custom VJP whose backward pass is the forward-mode gradient (for optimistix)."""

    @jax.custom_vjp
    def f(u):
        return fn(u)

    def f_fwd(u):
        v, g = _fwd_value_grad(fn)(u)
        return v, g

    def f_bwd(g, ct):
        return (ct * g,)

    f.defvjp(f_fwd, f_bwd)
    return f


@eqx.filter_jit
def _derivatives(problem: _Problem, u, ys, ts):
    """−log p, its gradient and Hessian at u (forward over forward mode)."""

    def neg(u):
        return -problem.log_target(u, ys, ts)

    def grad_and_value(u):
        v, g = _fwd_value_grad(neg)(u)
        return g, (v, g)

    H, (v, g) = jax.jacfwd(grad_and_value, has_aux=True)(u)
    return v, g, 0.5 * (H + H.T)


@eqx.filter_jit
def _minimise(problem: _Problem, u0, A, g0, ys, ts, solver, max_steps):
    """Minimise −log p(u0 + A z) + g0 over z from z = 0; returns u, result code, steps."""
    neg = _fwd_grad_fn(lambda u: -problem.log_target(u, ys, ts))

    def f(z, args):
        return neg(u0 + A @ z) + g0

    sol = optx.minimise(f, solver, jnp.zeros_like(u0), max_steps=max_steps, throw=False)
    codes = jnp.stack([sol.result == getattr(optx.RESULTS, n) for n in _result_names()])
    return u0 + A @ sol.value, jnp.argmax(codes), sol.stats["num_steps"]


def _fit(problem: _Problem, u0, fallback_scale, ys, ts, solver, max_steps):
    """Whiten with the Hessian at the start, minimise, and evaluate the Hessian at the end."""
    v0, _, H0 = jax.device_get(_derivatives(problem, u0, ys, ts))
    H0 = np.asarray(H0, dtype=float)
    if np.all(np.isfinite(H0)) and np.isfinite(v0):
        w, V = np.linalg.eigh(H0)
        w = np.abs(w)
        w = np.maximum(w, 1e-8 * np.max(w) + 1e-300)
        A = V / np.sqrt(w)[None, :]
    else:
        A = np.diag(np.asarray(fallback_scale, dtype=float))
    g0 = -float(v0) if np.isfinite(v0) else 0.0
    u, code, steps = _minimise(
        problem, u0, jnp.asarray(A), jnp.asarray(g0), ys, ts, solver, max_steps
    )
    v, g, H = jax.device_get(_derivatives(problem, u, ys, ts))
    return dict(u=u, value=-v, grad=g, hessian=H, code=code, steps=steps)


def _result_names():
    return tuple(n for n in _RESULT_NAMES if hasattr(optx.RESULTS, n))


# --------------------------------------------------------------------------------------------
# The default solver: Newton steps from quadratic fits on a lattice, one batched pass per step


def _lattice(d: int) -> np.ndarray:
    """Lattice offsets (m, d): 5 points per axis up to d = 3, 3 per axis beyond (and ±2 on
    each axis), so every quadratic coefficient is determined with room to spare."""
    if d < 1 or d > 6:
        raise ValueError(f"LatticeNewton handles 1 to 6 parameters, got {d}")
    k = np.arange(-2, 3) if d <= 3 else np.arange(-1, 2)
    Z = np.stack(np.meshgrid(*([k] * d), indexing="ij"), -1).reshape(-1, d).astype(float)
    if d > 3:
        axial = np.concatenate([2 * np.eye(d), -2 * np.eye(d)])
        Z = np.concatenate([Z, axial])
    return Z


def _cubic_design(Z) -> tuple:
    """Design matrix [1, z, z_i z_j (i ≤ j), z_i z_j z_k (i ≤ j ≤ k)] and the (i, j) index pairs
    of the quadratic part. The cubic terms keep the objective's skewness out of the gradient:
    fitted by a quadratic alone, f‴ h² (Σk⁴/Σk²)/6 would shift the fitted mode."""
    d = Z.shape[1]
    pairs = [(i, j) for i in range(d) for j in range(i, d)]
    triples = [(i, j, k) for i in range(d) for j in range(i, d) for k in range(j, d)]
    cols = [np.ones(Z.shape[0])] + [Z[:, i] for i in range(d)]
    cols += [Z[:, i] * Z[:, j] for i, j in pairs]
    cols += [Z[:, i] * Z[:, j] * Z[:, k] for i, j, k in triples]
    return np.stack(cols, -1), pairs


class _LatticeState(eqx.Module):
    A: jax.Array  # (d, d): u = y + A z
    h: jax.Array  # lattice spacing in z
    value: jax.Array  # objective at the centre of the last fit
    grad: jax.Array  # (d,) fitted gradient in u at that centre
    hessian: jax.Array  # (d, d) fitted Hessian in u at that centre
    decrement: jax.Array  # √(gᵀ Q⁻¹ g) of the last fit: the step taken, in posterior SDs
    pd: jax.Array  # the last fit's Hessian is positive definite
    fine: jax.Array  # the last fit was on the finest lattice
    bad_fits: jax.Array  # consecutive fits without a positive definite Hessian
    retreats: jax.Array  # steps that left the objective's support (non-finite centre)
    boundary: jax.Array  # retreats reached max_retreats: the minimum is on the support's edge
    y_ok: jax.Array  # the last lattice centre with a finite value
    seen_ok: jax.Array  # some centre had a finite value
    terminate: jax.Array
    result: optx.RESULTS


class LatticeNewton(optx.AbstractMinimiser):
    """Newton's method for a smooth objective of a few parameters whose gradient and Hessian
    come from a weighted least-squares fit on a lattice of points around the iterate, all
    evaluated in one batch (`jax.vmap` of the objective).

    Built for `refine`: the objective is a Kalman bank pass over the whole record, whose cost
    is the sequential scan over the measurements, nearly independent of how many points are
    evaluated side by side (49 points cost about twice one); a forward-mode gradient costs about
    3 passes and a forward-over-forward Hessian about 8, so BFGS with an exact Hessian at the
    end spends most of its time on derivatives that a lattice fit gives almost for free.

    Each step lays the lattice y + A·h·k (k ∈ {−2, …, 2}^d up to d = 3, {−1, 0, 1}^d and the
    axial points ±2 beyond; A whitens with the last fitted curvature, h is the spacing in
    posterior SDs), fits f ≈ c + gᵀz + ½zᵀQz + cubic terms (fitted by a quadratic alone, the
    skewness f‴ would shift g by f‴h²(Σk⁴/Σk²)/6) with weights 1/(1 + Δf/10) (Δf the rise above
    the lattice's best value, in the objective's units: nats for a negative log density;
    non-finite points get weight 0), and takes the Newton step −Q⁻¹g, capped at 3h. Far from
    the minimum the lattice is wide (h = 1: ±2 SD); as the steps shrink it narrows to `fine`
    SDs, where the fit is a finite-difference gradient and Hessian with O(fine²) error in the
    Hessian. It stops when a fit on the finest lattice asks for a step below `atol` SDs (the
    Newton decrement √(gᵀQ⁻¹g)). A fit whose Q is not positive definite moves to the lattice's
    best point and doubles h (divides it by 4 when fewer points than coefficients are finite,
    or when the centre is already the best point: a minimum sharper than the lattice, whose
    rise over many SDs is not quadratic);
    after `max_bad_fits` such fits in a row the solver stops with `pd` False (a flat or
    non-convex objective). A step onto a non-finite point (outside the objective's support)
    is taken back (to the best finite lattice point around it, or to the last finite centre)
    with h halved; after `max_retreats` of
    them the solver stops with `boundary` True (the minimum lies on the support's edge, where
    a Laplace approximation does not hold). `rtol` and `norm` are part of optimistix'
    interface and not used: the tolerance is already relative (in SDs).

    The starting scale comes from `options["scale"]` ((d,) or (d, d): the first lattice is
    y + scale·h0·k), default the identity. y must be a 1-D array of 1 to 6 parameters. The
    state after the solve (`Solution.state`) holds the fitted value, gradient and Hessian at
    the last lattice's centre and the last Newton decrement.
    """

    rtol: float = 0.0
    atol: float = 1e-2
    norm: Callable = optx.max_norm
    h0: float = 0.5
    fine: float | None = None  # None: 0.1 in float64, 0.5 in float32
    max_bad_fits: int = 8
    max_retreats: int = 3

    def _fine(self, dtype) -> float:
        if self.fine is not None:
            return float(self.fine)
        return 0.1 if jnp.finfo(dtype).bits >= 64 else 0.5

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        if y.ndim != 1:
            raise ValueError(f"LatticeNewton needs a 1-D y, got shape {y.shape}")
        d = y.shape[0]
        scale = (options or {}).get("scale")
        scale = jnp.ones(d, y.dtype) if scale is None else jnp.asarray(scale, y.dtype)
        A = jnp.diag(scale) if scale.ndim == 1 else scale
        return _LatticeState(
            A=A,
            h=jnp.asarray(self.h0, y.dtype),
            value=jnp.asarray(jnp.inf, y.dtype),
            grad=jnp.zeros(d, y.dtype),
            hessian=jnp.zeros((d, d), y.dtype),
            decrement=jnp.asarray(jnp.inf, y.dtype),
            pd=jnp.asarray(False),
            fine=jnp.asarray(False),
            bad_fits=jnp.asarray(0),
            retreats=jnp.asarray(0),
            boundary=jnp.asarray(False),
            y_ok=y,
            seen_ok=jnp.asarray(False),
            terminate=jnp.asarray(False),
            result=optx.RESULTS.successful,
        )

    def step(self, fn, y, args, options, state, tags):
        d = y.shape[0]
        dt = y.dtype
        fine = self._fine(dt)
        Zl = _lattice(d)
        X, pairs = _cubic_design(Zl)
        centre = int(np.flatnonzero(np.all(Zl == 0, axis=1))[0])
        h = state.h
        U = y[None, :] + (h * jnp.asarray(Zl, dt)) @ state.A.T
        F = jax.vmap(lambda u: fn(u, args)[0])(U).astype(dt)
        fin = jnp.isfinite(F)
        F0 = jnp.min(jnp.where(fin, F, jnp.inf))
        dF = jnp.where(fin, F - F0, 0.0)
        w = jnp.where(fin, 1.0 / (1.0 + dF / 10.0), 0.0)
        sw = jnp.sqrt(w)[:, None]
        # fit in lattice units k (well conditioned), then scale to z = h k
        beta = jnp.linalg.lstsq(sw * jnp.asarray(X, dt), jnp.sqrt(w) * jnp.where(fin, dF, 0.0))[0]
        g_k = beta[1 : d + 1]
        Q_k = jnp.zeros((d, d), dt)
        for c, (i, j) in enumerate(pairs):
            v = beta[1 + d + c]
            Q_k = Q_k.at[i, j].add(v if i != j else 2 * v)
            if i != j:
                Q_k = Q_k.at[j, i].add(v)
        g_z, Q_z = g_k / h, Q_k / h**2
        eig = jnp.linalg.eigvalsh(Q_z)
        enough = jnp.sum(fin) >= X.shape[1]
        pd = enough & (eig[0] > 1e-8 * jnp.maximum(jnp.abs(eig[-1]), 1e-300))
        Q_safe = jnp.where(pd, Q_z, jnp.eye(d, dtype=dt))
        newton = -jnp.linalg.solve(Q_safe, g_z)
        dec = jnp.sqrt(jnp.maximum(-jnp.dot(g_z, newton), 0.0))
        cap = 3.0 * h
        nrm = jnp.sqrt(jnp.sum(newton**2))
        newton = newton * jnp.minimum(1.0, cap / jnp.maximum(nrm, 1e-300))
        best = jnp.argmin(jnp.where(fin, F, jnp.inf))
        z_best = h * jnp.asarray(Zl, dt)[best]
        # the last step left the objective's support (e.g. a mode on the prior's edge): back to
        # the best finite lattice point, on a finer lattice
        any_fin = jnp.any(fin)
        retreat = ~fin[centre]
        pd = pd & fin[centre]
        z_step = jnp.where(pd, newton, z_best)
        back = jnp.where(any_fin, y + state.A @ z_best, state.y_ok)
        new_y = jnp.where(retreat, back, y + state.A @ z_step)
        y_ok = jnp.where(fin[centre], y, state.y_ok)
        seen_ok = state.seen_ok | fin[centre]
        # rescale: whiten with the fitted curvature (Q_z = Lq Lqᵀ, new A = A Lq⁻ᵀ)
        Lq = jnp.linalg.cholesky(Q_safe)
        A_new = jnp.where(
            pd, jax.scipy.linalg.solve_triangular(Lq, state.A.T, lower=True).T, state.A
        )
        # no curvature: widen (flat or concave here), or narrow when too few points are finite
        # or when the centre is the lattice's best point (a sharp minimum spanned by a lattice
        # of many SDs: its rise is not quadratic there, e.g. a first lattice at the coarse step)
        narrow = ~enough | (best == centre)
        h_new = jnp.where(pd, jnp.clip(dec / 2.0, fine, 1.0), jnp.where(narrow, h / 4, 2.0 * h))
        h_new = jnp.where(retreat, h / 2, h_new)
        bad_fits = jnp.where(pd, 0, state.bad_fits + 1)
        retreats = state.retreats + retreat.astype(state.retreats.dtype)
        boundary = retreats >= self.max_retreats
        Ainv = jnp.linalg.inv(state.A)
        grad_u = Ainv.T @ g_z
        hess_u = Ainv.T @ Q_z @ Ainv
        value = F[centre]
        was_fine = h <= fine * (1 + 1e-9)
        done = pd & was_fine & (dec < self.atol)
        flat = bad_fits >= self.max_bad_fits
        bad = (~any_fin) & (~seen_ok)  # never a finite value: nothing to go back to
        result = optx.RESULTS.where(bad, optx.RESULTS.nonfinite, optx.RESULTS.successful)
        new_state = _LatticeState(
            A=A_new,
            h=h_new,
            value=value,
            grad=grad_u,
            hessian=hess_u,
            decrement=dec,
            pd=pd,
            fine=was_fine,
            bad_fits=bad_fits,
            retreats=retreats,
            boundary=boundary,
            y_ok=y_ok,
            seen_ok=seen_ok,
            terminate=done | flat | bad | boundary,
            result=result,
        )
        return new_y, new_state, None

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


@eqx.filter_jit
def _minimise_lattice(problem: _Problem, u0, scale, ys, ts, solver, max_steps):
    def f(u, args):
        return -problem.log_target(u, ys, ts)

    sol = optx.minimise(f, solver, u0, options={"scale": scale}, max_steps=max_steps, throw=False)
    codes = jnp.stack([sol.result == getattr(optx.RESULTS, n) for n in _result_names()])
    st = sol.state
    return dict(
        u=sol.value,
        value=-st.value,
        grad=st.grad,
        hessian=0.5 * (st.hessian + st.hessian.T),
        decrement=st.decrement,
        boundary=st.boundary,
        code=jnp.argmax(codes),
        steps=sol.stats["num_steps"],
    )


@eqx.filter_jit
def _node_log_targets(problem: _Problem, U, ys, ts):
    """log p(θ_c | Y) + const (density in u) at each row of U, in one batched pass."""
    return jax.vmap(lambda u: problem.log_target(u, ys, ts))(U)


# --------------------------------------------------------------------------------------------
# Coarse-grid analysis


# --------------------------------------------------------------------------------------------
# New nodes


def _median_step(values, kind) -> float:
    x = np.sort(np.asarray(values, dtype=float))
    if x.size < 2:
        return 1.0
    u = np.log(x) if kind == "log" else x
    return float(np.median(np.diff(u)))


def _rule_nodes(rule: str, num: int, width: float):
    """1-D nodes z and log weights for ∫ f(z) dz with f ≈ standard normal × smooth."""
    if num == 1:
        return np.zeros(1), np.array([0.5 * math.log(2 * math.pi)])  # Laplace
    if rule == "gauss-hermite":
        x, w = np.polynomial.hermite.hermgauss(num)
        return math.sqrt(2) * x, np.log(w) + x**2 + 0.5 * math.log(2)
    if rule == "regular":
        z = np.linspace(-width, width, num)
        return z, np.full(num, math.log(2 * width / (num - 1)))
    raise ValueError(f"rule must be 'regular' or 'gauss-hermite', got {rule!r}")


def _counts(num_nodes, cov_names):
    if isinstance(num_nodes, dict):
        missing = set(cov_names) - set(num_nodes)
        if missing:
            raise ValueError(f"num_nodes has no entry for {sorted(missing)}")
        counts = [num_nodes[n] for n in cov_names]
    else:
        counts = [num_nodes] * len(cov_names)
    for c in counts:
        if int(c) != c or c < 1:
            raise ValueError(f"num_nodes must be positive integers, got {num_nodes}")
    return [int(c) for c in counts]


# --------------------------------------------------------------------------------------------
# The traceable refinement: static shapes, failures as result codes, fallback by jnp.where


class RefineResult(eqx.Enumeration):
    """Outcome of refining one hypothesis (`RefinedHypothesis.result`). "coarse grid kept" in
    the messages below is `refine` and `refine_in_jit(..., fallback="coarse")`; by default
    `refine_in_jit` gives every failure but `multimodal` the local grid instead
    (`RefinedHypothesis.local_grid`)."""

    successful = "refined: nodes on the Laplace region of the posterior"
    multimodal = (
        "several well-separated coarse local maxima of non-negligible weight lead to distinct "
        "optima: coarse grid kept"
    )
    not_converged = (
        "the optimiser stopped without success, or its Newton decrement exceeds the "
        "tolerance: coarse grid kept"
    )
    hessian_not_pd = "−∇² log p is not positive definite at the optimum: coarse grid kept"
    at_boundary = "the mode lies on the edge of the prior's support: coarse grid kept"
    nonfinite = "non-finite objective, gradient or Hessian at the optimum: coarse grid kept"
    too_wide = (
        "the Laplace region spans more than an angle's period or overflows the "
        "parametrisation: coarse grid kept"
    )
    outside_support = "every refined node lies outside the prior's support: coarse grid kept"


# RefineResult item name -> the status string of `HypothesisRefinement`
_STATUS_OF = {
    "successful": "refined",
    "multimodal": "multimodal",
    "not_converged": "not_converged",
    "hessian_not_pd": "hessian_not_pd",
    "at_boundary": "at_boundary",
    "nonfinite": "nonfinite",
    "too_wide": "too_wide",
    "outside_support": "nonfinite",
}


def result_name(result: RefineResult) -> str | np.ndarray:
    """The item name(s) of a (concrete, possibly batched) `RefineResult`."""
    names = {int(item._value): n for n, item in RefineResult._name_to_item.items()}
    v = np.asarray(result._value)
    if v.ndim == 0:
        return names[int(v)]
    return np.vectorize(lambda i: names[int(i)])(v)


def result_codes() -> dict[str, int]:
    """{item name: integer code} of `RefineResult` (the codes stored by Monte Carlo runs)."""
    return {n: int(item._value) for n, item in RefineResult._name_to_item.items()}


class RefinedHypothesis(eqx.Module):
    """What the traceable refinement did with one hypothesis (a pytree; under `jax.vmap` every
    field gains the batch axis). u = unconstrained coordinates of the covariance parameters
    (`cov_names`), d of them; S = `max_starts` (1 + the extra optimiser starts), Q = the
    number of coarse maxima kept for the report.

    result: `RefineResult`; the bank runs on the refined nodes where it is `successful` and on
    the coarse grid (the same node set, selected with `jnp.where`) elsewhere.
    """

    result: RefineResult
    map_u: Float[Array, " d"]  # the optimiser's end point (the mode of the density of u)
    hessian_u: Float[Array, "d d"]  # −∇²_u log p there (lattice fit, or autodiff)
    laplace_cov_u: Float[Array, "d d"]  # its inverse (NaN where not positive definite)
    grad_u: Float[Array, " d"]
    log_target: Float[Array, ""]  # log p(θ_c | Y) + const at the end point (density of u)
    decrement: Float[Array, ""]  # Newton decrement in posterior SDs
    hessian_pd: Bool[Array, ""]
    optimiser_result: Int[Array, ""]  # index into the optimistix RESULTS names (`_result_names`)
    steps: Int[Array, ""]
    start_u: Float[Array, " d"]  # best coarse node
    at_edge: Bool[Array, ""]  # the best coarse node lies on the edge of its grid
    num_modes: Int[Array, ""]  # coarse local maxima with weight ≥ mode_threshold of the top
    mode_u: Float[Array, "Q d"]  # those maxima (heaviest first; rows past num_modes unused)
    mode_weight: Float[Array, " Q"]  # their weight relative to the top
    distinct_optima: Bool[Array, ""]  # the extra starts reached other optima
    all_in_support: Bool[Array, ""]  # every refined node has a finite prior density
    local_grid: Bool[Array, ""]  # the nodes are the local grid (a failure, or a cut block)
    laplace_mass_outside: Float[Array, ""]  # Laplace mass on refined nodes outside the support
    local_mean_u: Float[Array, " d"]  # that grid's posterior mean in u (its last pass)
    local_sd_u: Float[Array, " d"]  # and its posterior SDs in u
    node_values: tuple  # refined covariance node values per cov name, before the fallback
    node_log_weights: Array  # refined node log-weights (refined layout), before the fallback
    name: str = eqx.field(static=True)
    cov_names: tuple = eqx.field(static=True)
    kinds: tuple = eqx.field(static=True)

    @property
    def refined(self) -> Bool[Array, "..."]:
        """Whether the refined nodes replaced the coarse grid."""
        return self.result == RefineResult.successful

    def map_theta(self) -> dict:
        """θ_c at the mode, {name: value}."""
        return {
            n: _from_u(k, self.map_u[..., i])
            for i, (n, k) in enumerate(zip(self.cov_names, self.kinds, strict=True))
        }


class Refinement(eqx.Module):
    """Per-hypothesis `RefinedHypothesis` outcomes of one refinement (a pytree): index by
    position or hypothesis name; `codes()` gives the integer result codes (K,)."""

    hypotheses: tuple

    def __getitem__(self, key) -> RefinedHypothesis:
        return _by_name(self.hypotheses, key)

    def __len__(self):
        return len(self.hypotheses)

    def __iter__(self):
        return iter(self.hypotheses)

    @property
    def names(self) -> tuple:
        return tuple(e.name for e in self.hypotheses)

    def codes(self) -> Int[Array, "... K"]:
        """Integer `RefineResult` codes, last axis over hypotheses (see `result_codes`)."""
        return jnp.stack([e.result._value for e in self.hypotheses], -1)


@dataclasses.dataclass(frozen=True)
class _Options:
    """Static options of the traceable refinement (hashable: part of the compiled structure)."""

    counts: tuple  # refined nodes per covariance axis: inner + 2 × outer
    width: float
    rule: str
    rotated: bool
    solver: Any
    lattice: bool
    max_steps: int
    newton_tol: float
    mode_threshold: float
    max_starts: int
    exact_hessian: bool
    retry_autodiff: bool  # a non-PD lattice Hessian is retried with the autodiff one
    inner: tuple = ()  # per covariance axis: nodes of the rule over ±width Laplace SDs
    outer: tuple = ()  # per covariance axis: graded cells on each side out to the coarse range
    local: bool = False  # a failed refinement falls back to the local grid (`_local_grid_traced`)


class _Spec(eqx.Module):
    """One hypothesis prepared for the traceable refinement: its objective and the coarse grid
    as arrays (dynamic), its layout as static structure."""

    h: Hypothesis
    problem: _Problem
    coarse_u: Array  # (Mc, d) coarse covariance nodes in u (C order of the cov axes)
    coarse_u_logvol: Array  # (Mc,) their log cell volumes in u
    spacing: Array  # (d,) coarse node steps in u: the first lattice's scale
    u_edges: Array  # (d, 2) the coarse grid's outer cell edges in u per covariance axis
    mean_theta: dict  # mean name -> (Mm,) mean nodes (C order of the mean axes)
    mean_logvol: Array  # (Mm,)
    cov_axes: tuple = eqx.field(static=True)
    mean_axes: tuple = eqx.field(static=True)
    csize: tuple = eqx.field(static=True)  # coarse covariance shape (product) or (M,) (list)
    product: bool = eqx.field(static=True)
    periodic: tuple = eqx.field(static=True)
    label: str = eqx.field(static=True)  # the hypothesis' bank label


def _prepare(h: Hypothesis, plan, log_pdf, structure: str, dtype):
    """The `_Spec` of one hypothesis, or (status, message) when it cannot be refined. Needs
    concrete grid values (the coarse grid is configuration; only the record is traced).
    `dtype`: the record's (the optimisation runs in it: float32 data, float32 lattice)."""
    names = h.names
    if any(isinstance(x, jax.core.Tracer) for x in (*h.axis_values, h.log_prior)):
        raise ValueError(
            f"hypothesis {plan.label!r}: its grid and prior weights must be concrete arrays, got "
            "traced ones; build the hypotheses outside the traced function (the grid is "
            "configuration, only the record is traced)"
        )
    cov_axes, mean_axes = plan.cov_axes, plan.mean_axes
    if not h.product and mean_axes:
        cov_axes = ()
    if not cov_axes:
        return ("no_covariance_axes", "only mean axes: the bank handles them exactly"), None
    kinds = tuple(_transform_of(h.axis_values[a], h.periods[a]) for a in cov_axes)
    if log_pdf is None:
        log_pdf = getattr(h, "prior_pdf", None)
    if log_pdf is None:
        if not h.product:
            return ("no_prior_pdf", "an explicit node list needs priors= (a log pdf)"), None
        if any(k == "angle" for k in kinds):
            return ("no_prior_pdf", "an angle covariance axis needs priors= (a log pdf)"), None
        log_pdf = _grid_density(h, cov_axes, mean_axes)
    cov_names = tuple(names[a] for a in cov_axes)
    mean_names = tuple(names[a] for a in mean_axes)
    mean_vols = [_log_cell_volume(np.asarray(h.axis_values[a]), h.periods[a]) for a in mean_axes]
    if mean_vols:
        mean_logvol = np.sum(
            [m.reshape(-1) for m in np.meshgrid(*mean_vols, indexing="ij")], axis=0
        )
        mesh = np.meshgrid(*[np.asarray(h.axis_values[a]) for a in mean_axes], indexing="ij")
        mean_theta = {n: jnp.asarray(m.reshape(-1)) for n, m in zip(mean_names, mesh, strict=True)}
    else:
        mean_logvol, mean_theta = np.zeros(1), {}
    problem = _Problem(
        h.model,
        dict(h.fixed),
        tuple(h.axis_values[a] for a in mean_axes),
        jnp.asarray(mean_logvol),
        log_pdf,
        names,
        cov_names,
        mean_names,
        tuple(h.periods[a] for a in mean_axes),
        kinds,
        structure,
    )
    if h.product:
        u_axes = [
            np.asarray(_to_u(k, jnp.asarray(h.axis_values[a])), dtype=float)
            for a, k in zip(cov_axes, kinds, strict=True)
        ]
        U = np.stack([m.reshape(-1) for m in np.meshgrid(*u_axes, indexing="ij")], -1)
        vol_u = [
            _log_cell_volume(ua, h.periods[a] if k == "angle" else None)
            for ua, a, k in zip(u_axes, cov_axes, kinds, strict=True)
        ]
        lv = sum(m.reshape(-1) for m in np.meshgrid(*vol_u, indexing="ij"))
        csize = tuple(h.shape[a] for a in cov_axes)
        spacing = [_median_step(h.axis_values[a], k) for a, k in zip(cov_axes, kinds, strict=True)]
    else:
        nodes = {k: np.asarray(v) for k, v in h.nodes().items()}
        U = np.stack(
            [np.asarray(_to_u(k, jnp.asarray(nodes[n])), dtype=float)
             for n, k in zip(cov_names, kinds, strict=True)], -1
        )  # fmt: skip
        lv = np.zeros(U.shape[0])  # a list has no cells: its best node only starts the fit
        csize = (U.shape[0],)
        spacing = [
            _median_step(np.unique(nodes[n]), k) if k != "angle" else 1.0
            for n, k in zip(cov_names, kinds, strict=True)
        ]
    # the coarse range per axis: its nodes' extent plus half a median step on either side (the
    # outer cell edges of a regular grid in u; the support of a grid-implied prior)
    u_edges = np.stack(
        [U.min(0) - 0.5 * np.asarray(spacing), U.max(0) + 0.5 * np.asarray(spacing)], -1
    )
    spec = _Spec(
        h=h,
        problem=problem,
        coarse_u=jnp.asarray(U, dtype),
        coarse_u_logvol=jnp.asarray(lv, dtype),
        spacing=jnp.asarray(np.asarray(spacing, dtype=float), dtype),
        u_edges=jnp.asarray(u_edges, dtype),
        mean_theta=mean_theta,
        mean_logvol=jnp.asarray(mean_logvol),
        cov_axes=tuple(cov_axes),
        mean_axes=tuple(mean_axes),
        csize=csize,
        product=h.product,
        periodic=tuple(h.periods[a] is not None for a in cov_axes),
        label=plan.label,
    )
    return None, spec


def _local_max_mask(lp, periodic):
    """Strict local maxima over the full 3^d neighbourhood (jnp; edges compare inward only)."""
    d = lp.ndim
    is_max = jnp.ones(lp.shape, bool)
    for shift in np.ndindex(*(3,) * d):
        off = tuple(s - 1 for s in shift)
        if not any(off):
            continue
        nb = lp
        valid = np.ones(lp.shape, bool)
        for ax, o in enumerate(off):
            if o == 0:
                continue
            nb = jnp.roll(nb, -o, axis=ax)
            if not periodic[ax]:
                v = np.ones(lp.shape[ax], bool)
                if o > 0:
                    v[-o:] = False
                else:
                    v[:-o] = False
                valid &= v.reshape([-1 if i == ax else 1 for i in range(d)])
        is_max = is_max & (jnp.asarray(~valid) | (lp > nb))
    return is_max & jnp.isfinite(lp)


def _fit_traced(problem, u0, spacing, ys, ts, opts: _Options):
    """One optimisation from u0 (traceable): the lattice solver, or another minimiser on
    forward-mode gradients whitened by the autodiff Hessian at the start."""
    if opts.lattice:
        out = _minimise_lattice(problem, u0, spacing, ys, ts, opts.solver, opts.max_steps)
        if opts.exact_hessian:
            _, g, H = _derivatives(problem, out["u"], ys, ts)
            out = {**out, "grad": g, "hessian": H}
        return out
    v0, _, H0 = _derivatives(problem, u0, ys, ts)
    ok = jnp.all(jnp.isfinite(H0)) & jnp.isfinite(v0)
    w, V = jnp.linalg.eigh(jnp.where(ok, H0, jnp.eye(u0.shape[0], dtype=u0.dtype)))
    w = jnp.abs(w)
    w = jnp.maximum(w, 1e-8 * jnp.max(w) + 1e-300)
    A = jnp.where(ok, V / jnp.sqrt(w)[None, :], jnp.diag(spacing))
    g0 = jnp.where(jnp.isfinite(v0), -v0, 0.0)
    u, code, steps = _minimise(problem, u0, A, g0, ys, ts, opts.solver, opts.max_steps)
    v, g, H = _derivatives(problem, u, ys, ts)
    return dict(
        u=u, value=-v, grad=g, hessian=H, code=code, steps=steps,
        decrement=jnp.asarray(jnp.nan, u.dtype), boundary=jnp.asarray(False),
    )  # fmt: skip


def _refine_traced(spec: _Spec, ys, ts, coarse_lw, opts: _Options):
    """Refine one hypothesis inside jit: (combined hypothesis, RefinedHypothesis). The combined
    hypothesis has the refined nodes where the refinement succeeded and the coarse grid
    elsewhere, in one layout of static shape (padded with zero-weight copies of a node)."""
    h, problem = spec.h, spec.problem
    cov_names, kinds = problem.cov_names, problem.kinds
    d = len(cov_names)
    dtype = spec.coarse_u.dtype
    U0 = spec.coarse_u

    # 1. coarse posterior over the covariance nodes: start, local maxima, edge
    if coarse_lw is None:
        lt = jax.vmap(lambda u: problem.log_target(u, ys, ts))(U0)
        cov_lp = lt + spec.coarse_u_logvol
    elif spec.product:
        full = jnp.transpose(
            jnp.reshape(coarse_lw, h.shape), spec.cov_axes + spec.mean_axes
        ).reshape(spec.csize + (-1,))
        cov_lp = jax.scipy.special.logsumexp(full, axis=-1).reshape(-1)
    else:
        cov_lp = jnp.asarray(coarse_lw, dtype)
    cov_lp = jnp.where(jnp.isfinite(cov_lp), cov_lp, -jnp.inf)
    best = jnp.argmax(cov_lp)
    top = cov_lp[best]
    rel = jnp.exp(cov_lp - top)
    if spec.product:
        mask = _local_max_mask(cov_lp.reshape(spec.csize), spec.periodic).reshape(-1)
        idx = jnp.unravel_index(best, spec.csize)
        at_edge = jnp.asarray(False)
        for j, n in enumerate(spec.csize):
            if not spec.periodic[j] and n > 1:
                at_edge = at_edge | (idx[j] == 0) | (idx[j] == n - 1)
    else:
        mask = jnp.arange(cov_lp.shape[0]) == best
        at_edge = jnp.asarray(False)
    mask = mask & (rel >= opts.mode_threshold)
    num_modes = jnp.sum(mask)
    Q = min(8, cov_lp.shape[0])
    order = jnp.argsort(-jnp.where(mask, cov_lp, -jnp.inf))[:Q]
    mode_u = U0[order]
    mode_weight = jnp.where(mask[order], rel[order], 0.0)
    start = U0[best]

    # 2. optimise in u (from the best node; from the next maxima too where there are several)
    fit = _fit_traced(problem, start, spec.spacing, ys, ts, opts)
    distinct = jnp.asarray(False)
    if opts.max_starts > 1 and cov_lp.shape[0] > 1:
        extra = jnp.where(jnp.arange(cov_lp.shape[0]) == best, -jnp.inf, cov_lp)
        extra = jnp.where(mask, extra, -jnp.inf)
        n_extra = min(opts.max_starts - 1, cov_lp.shape[0] - 1)
        eidx = jnp.argsort(-extra)[:n_extra]
        evalid = jnp.isfinite(extra[eidx])

        def others(_):
            fits = jax.vmap(lambda u0: _fit_traced(problem, u0, spec.spacing, ys, ts, opts))(
                U0[eidx]
            )
            du = fits["u"] - fit["u"][None, :]
            H0 = fit["hessian"]
            md = jnp.einsum("si,ij,sj->s", du, H0, du)
            same = jnp.isfinite(md) & (jnp.abs(md) < 0.01)
            same = same & jnp.all(jnp.isfinite(H0)) & jnp.all(jnp.isfinite(fit["u"]))
            return jnp.any(evalid & ~same)

        distinct = jax.lax.cond(num_modes > 1, others, lambda _: jnp.asarray(False), None)
    multimodal = (num_modes > 1) & distinct

    u, H, grad = fit["u"], fit["hessian"], fit["grad"]
    H = 0.5 * (H + H.T)
    finite = jnp.all(jnp.isfinite(u)) & jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(grad))
    eye = jnp.eye(d, dtype=dtype)

    def is_pd(H):
        ok = jnp.all(jnp.isfinite(H))
        eig = jnp.linalg.eigvalsh(jnp.where(ok, H, eye))
        return ok & (eig[0] > 1e-8 * jnp.maximum(jnp.abs(eig[-1]), 1.0))

    pd = is_pd(H)
    exact = jnp.asarray(opts.exact_hessian or not opts.lattice)
    if opts.retry_autodiff:
        # a lattice fit with points outside the support can leave a direction unfitted
        def retry(_):
            _, g2, H2 = _derivatives(problem, u, ys, ts)
            H2 = 0.5 * (H2 + H2.T)
            use = is_pd(H2) & jnp.all(jnp.isfinite(g2))
            return jnp.where(use, H2, H), jnp.where(use, g2, grad), use

        H, grad, used = jax.lax.cond(
            finite & ~pd, retry, lambda _: (H, grad, jnp.asarray(False)), None
        )
        pd = pd | used
        exact = exact | used
    H_safe = jnp.where(pd, H, eye)
    C = jnp.linalg.inv(H_safe)
    C = 0.5 * (C + C.T)
    dec_exact = jnp.sqrt(jnp.maximum(grad @ C @ grad, 0.0))
    dec = jnp.where(exact, dec_exact, fit["decrement"]) if opts.lattice else dec_exact
    ok_code = fit["code"] == _result_names().index("successful")
    converged = ok_code & (dec <= opts.newton_tol)
    too_wide = jnp.asarray(False)
    for i, a in enumerate(spec.cov_axes):
        if kinds[i] == "angle":
            too_wide = too_wide | (2 * opts.width * jnp.sqrt(C[i, i]) > h.periods[a])

    # 3. refined nodes in u and their log quadrature weights in u
    rules = [_rule_nodes(opts.rule, c, opts.width) for c in (opts.inner or opts.counts)]
    if opts.rotated:
        wv, V = jnp.linalg.eigh(C)
        wv = jnp.maximum(wv, 0.0)
        L = V * jnp.sqrt(wv)[None, :]
        Z = np.stack(np.meshgrid(*[r[0] for r in rules], indexing="ij"), -1).reshape(-1, d)
        logq_z = sum(
            np.meshgrid(*[r[1] for r in rules], indexing="ij")[i].reshape(-1) for i in range(d)
        )
        logq = jnp.asarray(logq_z, dtype) + jnp.sum(jnp.log(jnp.sqrt(wv)))
        U = u[None, :] + jnp.asarray(Z, dtype) @ L.T
        axes_u = None
    else:
        sd_u = jnp.sqrt(jnp.maximum(jnp.diag(C), 0.0))
        axes_u, logq_axes = [], []
        for i in range(d):
            z, lq = rules[i]
            ax = u[i] + sd_u[i] * jnp.asarray(z, dtype)
            lq = jnp.asarray(lq, dtype) + jnp.log(sd_u[i])
            if opts.outer and opts.outer[i] and kinds[i] != "angle":
                h_in = sd_u[i] * (2 * opts.width / max(len(z) - 1, 1))
                ax, lq = _with_outer_cells(ax, lq, h_in, spec.u_edges[i], opts.outer[i])
            axes_u.append(ax)
            logq_axes.append(lq)
        U = jnp.stack([m.reshape(-1) for m in jnp.meshgrid(*axes_u, indexing="ij")], -1)
        logq = sum(m.reshape(-1) for m in jnp.meshgrid(*logq_axes, indexing="ij"))
    logs = [i for i, k in enumerate(kinds) if k == "log"]
    overflow = ~jnp.all(jnp.isfinite(U))
    if logs:
        overflow = overflow | (jnp.max(jnp.abs(U[:, logs])) > 700)
    U = jnp.where(overflow | ~pd, jnp.broadcast_to(u, U.shape), U)
    U = jnp.where(jnp.isfinite(U), U, 0.0)
    logjac = _log_jac(kinds, U.T) if logs else jnp.zeros(U.shape[0], dtype)
    th_c = {n: _from_u(k, U[:, i]) for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))}

    # node weights: prior pdf × quadrature weight × |dθ/du| (× the mean nodes' cell volumes)
    def pdf_at(tc):
        def one(tm):
            return jnp.asarray(problem.log_pdf({**problem.fixed, **tc, **tm}), dtype)

        if spec.mean_theta:
            return jax.vmap(one)(spec.mean_theta)
        return one({})[None]

    lp = jax.vmap(pdf_at)(th_c) + (logq + logjac)[:, None] + spec.mean_logvol[None, :]
    any_in = jnp.any(jnp.isfinite(lp))
    all_in = jnp.all(jnp.isfinite(lp) | ~jnp.isfinite(logq)[:, None])  # −inf cells: unused

    R = RefineResult
    result = R.successful
    result = R.where(~any_in, R.outside_support, result)
    result = R.where(overflow, R.too_wide, result)
    result = R.where(too_wide, R.too_wide, result)
    result = R.where(~converged, R.not_converged, result)
    result = R.where(~pd, R.hessian_not_pd, result)
    result = R.where(~finite, R.nonfinite, result)
    if opts.lattice:
        result = R.where(fit["boundary"], R.at_boundary, result)
    result = R.where(multimodal, R.multimodal, result)
    ok = result == R.successful

    node_values = tuple(
        _from_u(k, axes_u[i]) if axes_u is not None else th_c[n]
        for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))
    )
    node_log_weights = lp

    # 3b. no Laplace region (but one optimum): the local grid over the posterior's support
    local = jnp.asarray(False)
    lost = jnp.asarray(jnp.nan, dtype)
    loc_m = loc_s = jnp.full((d,), jnp.nan, dtype)
    if opts.local:
        c0 = jnp.where(jnp.all(jnp.isfinite(u)), u, start)
        Hd = jnp.diag(H)
        s0 = jnp.where(jnp.isfinite(Hd) & (Hd > 0), 1.0 / jnp.sqrt(jnp.abs(Hd)), spec.spacing)
        s0 = jnp.clip(s0, 0.25 * spec.spacing, spec.u_edges[:, 1] - spec.u_edges[:, 0])
        counts = tuple(opts.counts)
        # also where the support's edge cuts off more than 1e-3 of the Laplace Gaussian's mass
        # on the refined nodes: the posterior is truncated there, not Gaussian
        du = U - u[None, :]
        lg = logq - 0.5 * jnp.einsum("ni,ij,nj->n", du, H_safe, du)
        lg = jnp.where(jnp.isfinite(lg), lg, -jnp.inf)
        out = ~jnp.all(jnp.isfinite(lp), axis=1)
        top = jnp.max(jnp.where(jnp.isfinite(lg), lg, 0.0))
        mass = jnp.exp(lg - top)
        lost = jnp.sum(jnp.where(out, mass, 0.0)) / jnp.maximum(jnp.sum(mass), 1e-300)
        need = (~ok & ~(result == R.multimodal)) | (ok & (lost > 1e-3))

        def grid(_):
            return _local_grid_traced(problem, spec, c0, s0, counts, ys, ts)

        # skipped where refined (under vmap both branches run: the grid costs 4 batched passes)
        shapes = jax.eval_shape(grid, None)
        axes_l, lv_l, loc_m, loc_s, fin_l = jax.lax.cond(
            need, grid, lambda _: jax.tree.map(lambda x: jnp.ones(x.shape, x.dtype), shapes), None
        )
        U_l = jnp.stack([g.reshape(-1) for g in jnp.meshgrid(*axes_l, indexing="ij")], -1)
        lq_l = sum(g.reshape(-1) for g in jnp.meshgrid(*lv_l, indexing="ij"))
        lj_l = _log_jac(kinds, U_l.T) if logs else jnp.zeros(U_l.shape[0], dtype)
        th_l = {
            n: _from_u(k, U_l[:, i]) for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))
        }
        lp_l = jax.vmap(pdf_at)(th_l) + (lq_l + lj_l)[:, None] + spec.mean_logvol[None, :]
        local = need & fin_l & jnp.any(jnp.isfinite(lp_l))
        th_c = {n: jnp.where(local, th_l[n], th_c[n]) for n in cov_names}
        lp = jnp.where(local, lp_l, lp)
        if axes_u is not None:
            axes_u = [jnp.where(local, a_l, a) for a_l, a in zip(axes_l, axes_u, strict=True)]
        loc_m = jnp.where(local, loc_m, jnp.nan)
        loc_s = jnp.where(local, loc_s, jnp.nan)

    combined = _combine(spec, ok | local, th_c, axes_u, lp, opts)
    outcome = RefinedHypothesis(
        result=result,
        map_u=u,
        hessian_u=H,
        laplace_cov_u=jnp.where(pd, C, jnp.nan),
        grad_u=grad,
        log_target=fit["value"],
        decrement=dec,
        hessian_pd=pd,
        optimiser_result=fit["code"],
        steps=fit["steps"],
        start_u=start,
        at_edge=at_edge,
        num_modes=num_modes,
        mode_u=mode_u,
        mode_weight=mode_weight,
        distinct_optima=distinct,
        all_in_support=all_in,
        local_grid=local,
        laplace_mass_outside=lost,
        local_mean_u=loc_m,
        local_sd_u=loc_s,
        node_values=node_values,
        node_log_weights=node_log_weights,
        name=spec.label,
        cov_names=cov_names,
        kinds=kinds,
    )
    return combined, outcome


_LOCAL_PASSES = 4  # batched passes of the local grid: each re-lays it on the last one's moments
_LOCAL_WIDTH = 5.0


def _local_grid_traced(problem, spec: _Spec, c0, s0, counts, ys, ts):
    """The honest fallback where no Laplace region exists (traceable, static shapes): a product
    midpoint grid in u of `counts[i]` cells per covariance axis over
    [m_i − 5 s_i, m_i + 5 s_i] ∩ [lo_i, hi_i] (the coarse grid's outer cell edges), re-laid
    `_LOCAL_PASSES` times on the posterior mean m and SD s in u of the previous pass (one
    batched bank pass each; the first from c0, s0). A posterior pressed against the edge of
    the support is truncated there and resolved by the cells, never collapsed onto one node.
    s never drops below a quarter of the last pass' cell width: a posterior narrower than a
    cell shows an SD near 0 on that grid, so the next pass only narrows by a bounded factor.

    Returns (axes_u: per axis (counts[i],) midpoints, logvol_u: per axis (counts[i],) log
    cell widths, mean_u (d,), sd_u (d,), finite: some cell had a finite posterior)."""
    lo, hi = spec.u_edges[:, 0], spec.u_edges[:, 1]
    d = lo.shape[0]
    dt = lo.dtype
    ks = [jnp.arange(n, dtype=dt) + 0.5 for n in counts]

    def lay(m, sd):
        m = jnp.clip(m, lo, hi)
        a = jnp.maximum(m - _LOCAL_WIDTH * sd, lo)
        b = jnp.minimum(m + _LOCAL_WIDTH * sd, hi)
        w = [(b[i] - a[i]) / counts[i] for i in range(d)]
        return [a[i] + ks[i] * w[i] for i in range(d)], w

    def moments(m, sd):
        axes, w = lay(m, sd)
        U = jnp.stack([g.reshape(-1) for g in jnp.meshgrid(*axes, indexing="ij")], -1)
        lt = _node_log_targets(problem, U, ys, ts) + sum(jnp.log(wi) for wi in w)
        lt = jnp.where(jnp.isfinite(lt), lt, -jnp.inf)
        fin = jnp.any(jnp.isfinite(lt))
        p = jnp.exp(lt - jnp.max(jnp.where(fin, lt, 0.0)))
        p = jnp.where(fin, p / jnp.sum(p), 1.0 / p.shape[0])
        mean = p @ U
        var = p @ (U - mean[None, :]) ** 2
        floor = jnp.stack(w) / 4.0
        return mean, jnp.maximum(jnp.sqrt(var), floor), fin

    m, sd = jnp.clip(c0, lo, hi), s0
    fin = jnp.asarray(False)
    for _ in range(_LOCAL_PASSES - 1):
        m_new, sd_new, f = moments(m, sd)
        m, sd = jnp.where(f, m_new, m), jnp.where(f, sd_new, sd)
        fin = fin | f
    axes, w = lay(m, sd)
    m_last, sd_last, f = moments(m, sd)
    logvol = [jnp.full((counts[i],), jnp.log(w[i]), dt) for i in range(d)]
    return axes, logvol, m_last, sd_last, f


def _graded_widths(h0, D, n: int, iters: int = 60):
    """n cell widths h0·r^k (k = 0 … n−1) that sum to D > 0, r ≥ 1 (equal widths D/n where
    n·h0 ≥ D already): r by bisection on log r, a fixed number of steps (traceable)."""
    k = jnp.arange(n, dtype=D.dtype)
    if n == 1:
        return jnp.reshape(D, (1,))
    h0 = jnp.maximum(h0, jnp.finfo(D.dtype).tiny)

    def total(lr):
        return jnp.sum(h0 * jnp.exp(lr * k))

    hi0 = jnp.maximum(jnp.log(jnp.maximum(D / h0, 1.0)), 0.0)  # r^(n−1) ≤ D/h0

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        big = total(mid) > D
        return jnp.where(big, lo, mid), jnp.where(big, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iters, body, (jnp.zeros_like(hi0), hi0))
    w = h0 * jnp.exp(0.5 * (lo + hi) * k)
    w = w * (D / jnp.sum(w))  # the bisection's last relative error, removed exactly
    return jnp.where(n * h0 >= D, jnp.full((n,), D / n, D.dtype), w)


def _with_outer_cells(ax, lq, h_in, edges, n_out: int):
    """Regular inner nodes `ax` (spacing h_in, log weights lq) extended by `n_out` cells on
    each side out to the coarse range `edges` = (lo, hi) in u, their widths growing
    geometrically from h_in (`_graded_widths`); node = cell midpoint, weight = cell width (the
    midpoint rule). A side the inner block already passes gets cells of log weight −inf (kept
    as zero-weight nodes just outside the block, so the shape is static)."""
    lo, hi = edges[0], edges[1]
    a = ax[0] - 0.5 * h_in  # the inner block's cell edges
    b = ax[-1] + 0.5 * h_in

    def side(start, D, sign):
        use = D > 0
        w = _graded_widths(h_in, jnp.where(use, D, h_in), n_out)
        right = jnp.cumsum(w)
        mid = start + sign * (right - 0.5 * w)
        return mid, jnp.where(use, jnp.log(w), -jnp.inf)

    ml, ll = side(a, a - lo, -1.0)
    mr, lr = side(b, hi - b, 1.0)
    return (
        jnp.concatenate([ml[::-1], ax, mr]),
        jnp.concatenate([ll[::-1], lq, lr]),
    )


def _pad(a, n, axis=0, fill=None):
    """a padded to length n along axis with copies of its last entry (or `fill`)."""
    k = a.shape[axis]
    if k == n:
        return a
    last = jax.lax.slice_in_dim(a, k - 1, k, axis=axis)
    shape = list(a.shape)
    shape[axis] = n - k
    extra = jnp.broadcast_to(last, shape) if fill is None else jnp.full(shape, fill, a.dtype)
    return jnp.concatenate([a, extra], axis=axis)


def _combine(spec: _Spec, ok, th_c, axes_u, lp, opts: _Options) -> Hypothesis:
    """One hypothesis holding the refined nodes where `ok`, else the coarse grid: both laid
    out in the same padded shape (padding = copies of the last node with log-weight −inf)."""
    h, problem = spec.h, spec.problem
    cov_names, kinds, names = problem.cov_names, problem.kinds, h.names
    circ = {names[a]: h.periods[a] for a in spec.mean_axes if h.periods[a] is not None}
    coarse_lp = jnp.asarray(h.log_prior, lp.dtype)
    if spec.product and axes_u is not None:
        # product layout: per covariance axis max(refined, coarse) nodes
        sizes = [max(c, h.shape[a]) for c, a in zip(opts.counts, spec.cov_axes, strict=True)]
        grid = {}
        for i, (n, k, a) in enumerate(zip(cov_names, kinds, spec.cov_axes, strict=True)):
            ref = _pad(_from_u(k, axes_u[i]), sizes[i])
            crs = _pad(jnp.asarray(h.axis_values[a], ref.dtype), sizes[i])
            grid[n] = jnp.where(ok, ref, crs)
        mshape = tuple(h.shape[a] for a in spec.mean_axes)
        w_ref = lp.reshape(tuple(opts.counts) + mshape)
        w_crs = jnp.transpose(coarse_lp.reshape(h.shape), spec.cov_axes + spec.mean_axes).reshape(
            tuple(h.shape[a] for a in spec.cov_axes) + mshape
        )
        for i, s in enumerate(sizes):
            w_ref = _pad(w_ref, s, axis=i, fill=-jnp.inf)
            w_crs = _pad(w_crs, s, axis=i, fill=-jnp.inf)
        w = jnp.where(ok, w_ref, w_crs)
        order = spec.cov_axes + spec.mean_axes
        w = jnp.transpose(w, np.argsort(order)).reshape(-1)
        full = {}
        for a, n in enumerate(names):
            full[n] = grid[n] if n in grid else h.axis_values[a]
        new = Hypothesis(h.model, full, name=h.name, fixed=dict(h.fixed), circular=circ)
    else:
        # list layout over the covariance parameters (no mean axes here)
        n_ref = lp.shape[0]
        n_crs = h.num_nodes
        size = max(n_ref, n_crs)
        coarse_nodes = h.nodes()
        vals = {}
        for n in cov_names:
            ref = _pad(th_c[n], size)
            crs = _pad(jnp.asarray(coarse_nodes[n], ref.dtype), size)
            vals[n] = jnp.where(ok, ref, crs)
        w = jnp.where(ok, _pad(lp[:, 0], size, fill=-jnp.inf), _pad(coarse_lp, size, fill=-jnp.inf))
        new = Hypothesis(h.model, Nodes(vals), name=h.name, fixed=dict(h.fixed), circular=circ)
    new = eqx.tree_at(lambda x: x.log_prior, new, w)
    return eqx.tree_at(lambda x: x.prior_pdf, new, problem.log_pdf, is_leaf=lambda x: x is None)


def _options(h, spec: _Spec, *, num_nodes, width, rule, rotate, solver, max_steps, newton_tol,
             mode_threshold, max_starts, exact_hessian, fallback, outer_nodes=0,
             local_fallback=False):  # fmt: skip
    cov_names = spec.problem.cov_names
    inner = tuple(_counts(num_nodes, cov_names))
    outer = _outer_counts(outer_nodes, cov_names, spec.problem.kinds)
    if any(outer) and rule != "regular":
        raise ValueError(
            f"outer_nodes needs rule='regular' (cells that join the inner block's), got "
            f"rule={rule!r}"
        )
    if solver is None:  # the lattice grows as 5^d / 3^d: beyond 6 parameters, BFGS
        solver = LatticeNewton() if len(cov_names) <= 6 else optx.BFGS(rtol=1e-5, atol=1e-5)
    lattice = isinstance(solver, LatticeNewton)
    if lattice and len(cov_names) > 6:
        raise ValueError(
            f"LatticeNewton handles up to 6 covariance parameters, {h.name} has "
            f"{len(cov_names)}: pass solver=optx.BFGS(...)"
        )
    return _Options(
        counts=tuple(c + 2 * o for c, o in zip(inner, outer, strict=True)),
        width=float(width),
        rule=rule,
        rotated=bool(rotate and len(cov_names) >= 2 and not spec.mean_axes and not any(outer)),
        solver=solver,
        lattice=lattice,
        max_steps=int(max_steps),
        newton_tol=float(newton_tol),
        mode_threshold=float(mode_threshold),
        max_starts=int(max_starts),
        exact_hessian=bool(exact_hessian),
        retry_autodiff=bool(fallback == "grid" and lattice and not exact_hessian),
        inner=inner,
        outer=outer,
        local=bool(local_fallback and "angle" not in spec.problem.kinds),
    )


def _outer_counts(outer_nodes, cov_names, kinds) -> tuple:
    """Per covariance axis the outer cells per side (0 on an angle axis: it has no range)."""
    if isinstance(outer_nodes, dict):  # as num_nodes: entries for other hypotheses' axes pass
        counts = [outer_nodes.get(n, 0) for n in cov_names]
    else:
        counts = [outer_nodes] * len(cov_names)
    for c in counts:
        if isinstance(c, bool) or int(c) != c or c < 0:
            raise ValueError(f"outer_nodes must be integers >= 0, got {outer_nodes!r}")
    return tuple(0 if k == "angle" else int(c) for c, k in zip(counts, kinds, strict=True))


_refine_jit = eqx.filter_jit(_refine_traced)


def _check_common(width, rule, max_starts):
    if not width > 0:
        raise ValueError(f"width must be > 0, got {width}")
    if rule not in ("regular", "gauss-hermite"):
        raise ValueError(f"rule must be 'regular' or 'gauss-hermite', got {rule!r}")
    if int(max_starts) != max_starts or max_starts < 1:
        raise ValueError(f"max_starts must be a positive integer, got {max_starts}")


def refine_in_jit(
    hypotheses: Sequence[Hypothesis] | Hypothesis,
    ys: Float[Array, "T m"] | Float[Array, " T"],
    ts: Float[Array, " T"],
    *,
    num_nodes: int | dict = 7,
    width: float = 4.0,
    rule: str = "gauss-hermite",
    rotate: bool = True,
    priors: Sequence[Callable | None] | None = None,
    solver: optx.AbstractMinimiser | None = None,
    max_steps: int = 100,
    newton_tol: float = 1e-2,
    mode_threshold: float = 1e-3,
    max_starts: int = 4,
    structure: str = "auto",
    coarse: Sequence | None = None,
    exact_hessian: bool = False,
    outer_nodes: int | dict = 0,
    fallback: str = "local",
) -> tuple[list[Hypothesis], Refinement]:
    """The traceable refinement: `refine`'s computation with static shapes, for `jax.jit`,
    `jax.vmap` over records and `monte_carlo`.

    Per hypothesis: the coarse posterior over the covariance nodes (one batched pass), the
    `LatticeNewton` (or other optimistix) minimisation of −log p(θ_c | Y) in u inside
    optimistix' own loop (at most `max_steps` steps; from the `max_starts − 1` next coarse
    local maxima too, where there are several), the Laplace covariance C = (−∇²_u log p)⁻¹, and
    `num_nodes` refined nodes per covariance axis (Gauss–Hermite or regular in z, u = u* + L z)
    with weights prior pdf × quadrature weight × |dθ/du| — as `refine` (its arguments are
    these). Every failure is a `RefineResult` code, and the returned hypothesis then holds
    the coarse grid: refined and coarse nodes share one layout of static shape, per covariance
    axis max(num_nodes, coarse nodes) (padded with zero-weight copies of a node; a rotated grid
    or a node list: max(refined, coarse) nodes in a list), selected with `jnp.where`. So the
    returned hypotheses have the same structure whatever the data, and `run_bank` on them
    compiles once.

    The hypotheses are configuration: their grids must be concrete (build them outside the
    traced function, or from constants inside it); ys and ts may be traced (batched under
    `jax.vmap`: each record gets its own nodes). `coarse`: per hypothesis a (traced) array of
    final node log-weights of a coarse `run_bank(..., save_nodes=True)`, or None.

    `fallback`: what a hypothesis gets where its code is neither `successful` nor
    `multimodal` (one optimum, but no Laplace region: a mode on or near the edge of the
    prior's support, −∇² log p not positive definite, the optimiser stopped short, …).
    "local" (default): a product midpoint grid in u with the refined layout's node count per
    axis, laid over [m − 5 s, m + 5 s] ∩ the coarse grid's range (m, s: posterior mean and SD
    in u), re-laid 4 times on its own posterior moments (one batched pass each, from the
    optimiser's end point and 1/√(−∂²log p/∂u_i²)): the posterior truncated by the support,
    resolved by its cells, so its mean and SD approximate the quadrature's instead of
    collapsing onto one coarse node (`RefinedHypothesis.local_grid` is True, the code still
    says why the Laplace region was refused). It is cut to the coarse grid's range, not the
    prior's support where that is wider; a hypothesis with an angle covariance axis keeps its
    coarse grid. A `successful` refinement whose Laplace Gaussian has more than 1e-3 of its
    mass (on the refined nodes) outside the prior's support gets the local grid too (the
    posterior is cut by the edge there: `laplace_mass_outside`). "coarse": the coarse grid is
    kept, the Laplace nodes used as they are. A `multimodal` result always keeps the coarse
    grid (a local grid would drop the other modes).

    Returns (hypotheses, Refinement). Hypotheses that cannot be refined at all (only mean
    axes, no prior density) are returned unchanged, without an entry in the Refinement.
    Raises ValueError for bad options (as `refine`).
    """
    if fallback not in ("local", "coarse"):
        raise ValueError(f"fallback must be 'local' or 'coarse', got {fallback!r}")
    hyps = [hypotheses] if isinstance(hypotheses, Hypothesis) else list(hypotheses)
    priors = [None] * len(hyps) if priors is None else list(priors)
    if len(priors) != len(hyps):
        raise ValueError(
            f"priors must have one entry per hypothesis ({len(hyps)}), got {len(priors)}"
        )
    coarse = [None] * len(hyps) if coarse is None else list(coarse)
    if len(coarse) != len(hyps):
        raise ValueError(
            f"coarse must have one entry per hypothesis ({len(hyps)}), got {len(coarse)}"
        )
    _check_common(width, rule, max_starts)
    ys = jnp.asarray(ys)
    ts = jnp.asarray(ts)
    plans = _make_plans(hyps, structure, jnp.result_type(float))
    out, entries = [], []
    for k, (h, plan) in enumerate(zip(hyps, plans, strict=True)):
        # the grid is configuration: its derived constants are computed now, even inside a
        # traced function (they must not become part of the traced program)
        with jax.ensure_compile_time_eval():
            why, spec = _prepare(h, plan, priors[k], structure, _record_dtype(ys))
        if spec is None:
            out.append(h)
            continue
        opts = _options(
            h, spec, num_nodes=num_nodes, width=width, rule=rule, rotate=rotate, solver=solver,
            max_steps=max_steps, newton_tol=newton_tol, mode_threshold=mode_threshold,
            max_starts=max_starts, exact_hessian=exact_hessian, fallback=None,
            outer_nodes=outer_nodes, local_fallback=fallback == "local",
        )  # fmt: skip
        new, entry = _refine_traced(spec, ys, ts, coarse[k], opts)
        out.append(new)
        entries.append(entry)
    return out, Refinement(tuple(entries))


# --------------------------------------------------------------------------------------------
# The public host-side API: a thin wrapper over the traceable refinement


def refine(
    hypotheses: Sequence[Hypothesis] | Hypothesis,
    ys,
    ts,
    *,
    num_nodes: int | dict = 7,
    width: float = 4.0,
    rule: str = "gauss-hermite",
    rotate: bool = True,
    priors: Sequence[Callable | None] | None = None,
    solver: optx.AbstractMinimiser | None = None,
    max_steps: int = 100,
    newton_tol: float = 1e-2,
    mode_threshold: float = 1e-3,
    max_starts: int = 4,
    structure: str = "auto",
    coarse: BankResult | Sequence | None = None,
    exact_hessian: bool = False,
    fallback: str | None = None,
    fallback_nodes: int = 5,
    outer_nodes: int | dict = 0,
) -> tuple[list[Hypothesis], RefineReport]:
    """Refine each hypothesis' grid over its covariance parameters onto its Laplace region.

    The computation is `refine_in_jit`'s (compiled once per hypothesis structure); this
    wrapper reads its result codes into a `RefineReport`, returns the input hypothesis itself
    where the refinement failed and the refined one without padding where it succeeded, and
    adds the host-side `fallback="grid"`.

    Arguments:
        hypotheses: the current (coarse) hypotheses.
        ys, ts: the record the posterior is conditioned on (as for `run_bank`).
        num_nodes: nodes per refined covariance axis (int, or {name: int}).
        width: half-width of the regular rule in Laplace SDs (ignored by Gauss–Hermite).
        rule: "gauss-hermite" (default; exact for Gaussian × polynomial posteriors in u) or
            "regular" (equally spaced in u over ±width SDs, equal weights).
        rotate: without mean axes and with d ≥ 2 covariance parameters, lay the grid along the
            Laplace covariance's principal axes (an explicit `Nodes` list); otherwise a product
            grid over the marginal SDs.
        priors: per hypothesis, a callable θ -> log prior pdf (θ holds fixed and grid
            parameters), or None: the hypothesis' own density (`Hypothesis(prior=callable)`,
            kept as `prior_pdf`), else the density implied by its grid (module docstring).
        solver: an optimistix minimiser; None: `LatticeNewton()` up to 6 covariance
            parameters, `optx.BFGS(rtol=1e-5, atol=1e-5)` beyond. `LatticeNewton` takes
            Newton steps from cubic fits on a lattice of points evaluated in one batched bank
            pass per step; its Laplace Hessian is the fit on the finest lattice (±0.2 SD) at
            the mode. Any other minimiser runs on forward-mode gradients in coordinates
            whitened by the autodiff Hessian at the start, and the Laplace Hessian is the
            autodiff one at the optimum (forward over forward mode).
        max_steps: optimiser step limit; newton_tol: largest accepted Newton decrement
            √(gᵀH⁻¹g), in posterior SDs (`LatticeNewton`: of its last step, i.e. the distance
            from the mode before that step; other solvers: at the optimum).
        mode_threshold: a secondary coarse local maximum counts when its weight is at least
            this fraction of the top node's; the optimiser then also starts from it (up to
            `max_starts` − 1 more starts), and distinct optima mean several modes: the coarse
            grid is kept.
        structure: passed to `run_bank`.
        coarse: a `run_bank(hypotheses, ys, ts, save_nodes=True)` result to reuse for step 1,
            or one array per hypothesis of its final node log-weights (None: evaluate); by
            default the coarse posterior over the covariance nodes comes from one batched
            evaluation of the objective at those nodes (marginalised over the mean nodes).
        exact_hessian: with `LatticeNewton`, replace the fitted Laplace Hessian by the autodiff
            one at the mode (forward over forward mode: about 8 passes over the record).
        fallback: None (default): where no Laplace region exists the coarse grid is kept.
            "grid": where the mode lies on the edge of the prior's support, where −∇² log p is
            not positive definite (after a retry with the autodiff Hessian), where the
            optimiser did not converge, or where Laplace nodes fall outside the support, lay a
            product midpoint grid of `fallback_nodes` cells per covariance axis over ±3 SDs of
            the posterior in u (along its principal axes where `rotate` applies), cut to the
            bounding box of the support, and move it to the grid posterior's mean and
            covariance until they settle (up to 6 batched passes): the truncated posterior,
            status "truncated". Host-side (its passes depend on the data): not traceable.
        fallback_nodes: cells per covariance axis of that grid.
        outer_nodes: per covariance axis (int, or {name: int}; default 0: none) this many
            cells on each side of the regular rule's ±`width` SD block, out to the coarse
            grid's outer cell edges, their widths growing geometrically from the block's
            spacing (node = cell midpoint, weight = cell width). The refined grid then covers
            every posterior the coarse grid covers — the early, wider ones of a long record as
            well as the final one, which the inner block resolves as before. Needs
            rule="regular"; angle axes get none; a grid with outer cells is never rotated.
            The refined axis has `num_nodes` + 2 × `outer_nodes` nodes.

    Returns (hypotheses, report): a refined hypothesis where the refinement succeeded and the
    input hypothesis (unchanged) where it did not, with the reason in the report. Hypotheses
    keep their names; pass the same `prior_probs` to `run_bank`.
    """
    hyps = [hypotheses] if isinstance(hypotheses, Hypothesis) else list(hypotheses)
    if priors is None:
        priors = [None] * len(hyps)
    priors = list(priors)
    if len(priors) != len(hyps):
        raise ValueError(
            f"priors must have one entry per hypothesis ({len(hyps)}), got {len(priors)}"
        )
    _check_common(width, rule, max_starts)
    if fallback not in (None, "grid"):
        raise ValueError(f"fallback must be None or 'grid', got {fallback!r}")
    if int(fallback_nodes) != fallback_nodes or fallback_nodes < 2:
        raise ValueError(f"fallback_nodes must be an integer ≥ 2, got {fallback_nodes}")
    # (BFGS: tolerances of 1e-5 in the whitened coordinates = 1e-5 posterior SDs; the objective,
    # a sum over the whole record, is noisy at ~1e-8 in log p, and tighter tolerances make the
    # Armijo line search spend tens of steps on noise after BFGS has converged)
    if solver is not None and not isinstance(solver, optx.AbstractMinimiser):
        raise ValueError(f"solver must be an optimistix minimiser, got {type(solver).__name__}")
    ys_a = jnp.asarray(ys)
    ts_a = jnp.asarray(ts)
    T = ts_a.shape[0]
    if isinstance(coarse, BankResult):
        if coarse.log_weights[0] is None:
            raise ValueError("coarse must come from run_bank(..., save_nodes=True)")
        coarse_lw = [lw[-1] for lw in coarse.log_weights]
    elif coarse is not None:
        coarse_lw = list(coarse)
        if len(coarse_lw) != len(hyps):
            raise ValueError(
                f"coarse must have one entry per hypothesis ({len(hyps)}), got {len(coarse_lw)}"
            )
    else:
        coarse_lw = [None] * len(hyps)
    plans = _make_plans(hyps, structure, jnp.result_type(float))
    out_h, entries, outcomes = [], [], []
    for k, (h, plan) in enumerate(zip(hyps, plans, strict=True)):
        logw = None if coarse_lw[k] is None else np.asarray(coarse_lw[k], dtype=float)
        if logw is not None and logw.shape != (h.num_nodes,):
            raise ValueError(
                f"coarse log-weights of {h.name or k} must have shape ({h.num_nodes},), "
                f"got {logw.shape}"
            )
        nh, entry, outcome = _refine_one(
            h, plan, logw, priors[k], ys_a, ts_a,
            num_nodes=num_nodes, width=width, rule=rule, rotate=rotate, solver=solver,
            max_steps=max_steps, newton_tol=newton_tol, mode_threshold=mode_threshold,
            max_starts=max_starts, structure=structure, exact_hessian=exact_hessian,
            fallback=fallback, fallback_nodes=int(fallback_nodes), outer_nodes=outer_nodes,
        )  # fmt: skip
        out_h.append(nh)
        entries.append(entry)
        if outcome is not None:
            outcomes.append(outcome)
    return out_h, RefineReport(tuple(entries), int(T), Refinement(tuple(outcomes)))


def _refine_one(h, plan, logw, log_pdf, ys, ts, *, num_nodes, width, rule, rotate, solver,
                max_steps, newton_tol, mode_threshold, max_starts, structure, exact_hessian,
                fallback, fallback_nodes, outer_nodes=0):  # fmt: skip
    names = h.names
    why, spec = _prepare(h, plan, log_pdf, structure, _record_dtype(ys))
    cov_axes = spec.cov_axes if spec is not None else ()
    mean_axes = spec.mean_axes if spec is not None else plan.mean_axes
    cov_names = tuple(names[a] for a in cov_axes)
    mean_names = tuple(names[a] for a in mean_axes)
    kinds = tuple(_transform_of(h.axis_values[a], h.periods[a]) for a in cov_axes)
    base = dict(
        name=plan.label, cov_names=cov_names, mean_names=mean_names,
        transforms=dict(zip(cov_names, kinds, strict=True)), start_theta=None, map_theta=None,
        map_u=None, laplace_cov_u=None, laplace_cov=None, laplace_sd=None, log_target=None,
        result=None, steps=None, newton_decrement=None, hessian_pd=None, multimodal=False,
        modes=(), at_edge=False, num_nodes=h.num_nodes,
        log_pdf=None if spec is None else spec.problem.log_pdf, message="",
    )  # fmt: skip

    def keep(status, message, **kw):
        return h, HypothesisRefinement(**{**base, **kw, "status": status, "message": message})

    if spec is None:
        return (*keep(*why), None)
    problem = spec.problem
    opts = _options(
        h, spec, num_nodes=num_nodes, width=width, rule=rule, rotate=rotate, solver=solver,
        max_steps=max_steps, newton_tol=newton_tol, mode_threshold=mode_threshold,
        max_starts=max_starts, exact_hessian=exact_hessian, fallback=fallback,
        outer_nodes=outer_nodes,
    )  # fmt: skip
    lw = None if logw is None else jnp.asarray(logw)
    new_padded, oc = _refine_jit(spec, ys, ts, lw, opts)
    oc = jax.device_get(oc)
    code = result_name(oc.result)

    def theta_of(u):
        return {
            n: float(_from_u(k, jnp.asarray(u[i])))
            for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))
        }

    start = theta_of(np.asarray(oc.start_u))
    n_modes = int(oc.num_modes)
    modes = [
        (theta_of(np.asarray(oc.mode_u[i])), float(oc.mode_weight[i]))
        for i in range(min(n_modes, oc.mode_u.shape[0]))
    ]
    base.update(
        start_theta=start, at_edge=bool(oc.at_edge), modes=tuple(modes), multimodal=n_modes > 1
    )
    if code == "multimodal":
        return (*keep(
            "multimodal",
            f"{n_modes} separated coarse local maxima with weight ≥ {mode_threshold:g} of "
            "the top lead to distinct optima: coarse grid kept",
        ), oc)  # fmt: skip
    if n_modes > 1:
        base["multimodal"] = False
        base["message"] = f"{n_modes} coarse local maxima, one optimum"
    u = np.asarray(oc.map_u, dtype=float)
    H = np.asarray(oc.hessian_u, dtype=float)
    grad = np.asarray(oc.grad_u, dtype=float)
    result = _result_names()[int(oc.optimiser_result)]
    steps = int(oc.steps)
    base.update(
        map_theta=theta_of(u), map_u=u, result=result, steps=steps,
        log_target=float(oc.log_target),
    )  # fmt: skip
    mean_first = {names[a]: float(np.asarray(h.axis_values[a])[0]) for a in mean_axes}
    spacing = np.asarray(spec.spacing, dtype=float)

    def truncated(c, cov, reason):
        """The local midpoint grid clipped to the support (fallback="grid")."""
        rot = len(cov_names) >= 2 and not mean_axes
        out = _local_grid(
            problem, mean_first, c, cov, ys, ts, fallback_nodes, 3.0, 6, rotate and rot
        )
        if out is None:
            return keep("nonfinite", f"{reason}; no finite posterior on the local grid")
        U, logvol, axes_u, passes, settled, cut = out
        base["message"] = (
            f"{reason}: local {fallback_nodes}^{len(cov_names)} midpoint grid"
            + (" on the posterior's principal axes" if axes_u is None and rot else "")
            + f", {passes} pass(es), "
            + ("settled" if settled else "mean and covariance still moving")
            + ("; cut by the prior's support" if cut else "")
        )
        new = _new_hypothesis(h, problem, cov_axes, mean_axes, U, np.full(len(U), logvol), axes_u)
        if not np.any(np.isfinite(np.asarray(new.log_prior))):
            return keep("nonfinite", "every local grid node lies outside the prior's support")
        base["num_nodes"] = new.num_nodes
        return new, HypothesisRefinement(**{**base, "status": "truncated"})

    def diag_cov(H):
        """Conditional variances 1/H_ii where positive, else the coarse node step's square."""
        dg = np.diag(H) if np.all(np.isfinite(H)) else np.zeros(len(spacing))
        return np.diag(np.where(dg > 0, 1.0 / np.maximum(dg, 1e-300), spacing**2))

    grid_fb = fallback == "grid"
    if code == "at_boundary":
        if grid_fb:
            c = u if np.all(np.isfinite(u)) else np.asarray(oc.start_u, dtype=float)
            return (*truncated(c, diag_cov(H), "mode on the support's edge"), oc)
        return (*keep(
            "at_boundary",
            "the posterior's mode lies on the edge of the prior's support (the optimiser's "
            "steps kept leaving it): no Laplace region, coarse grid kept",
        ), oc)  # fmt: skip
    if code == "nonfinite":
        return (*keep("nonfinite", "non-finite objective, gradient or Hessian at the optimum"), oc)
    pd = bool(oc.hessian_pd)
    base["hessian_pd"] = pd
    if not pd:
        if grid_fb:
            return (*truncated(u, diag_cov(H), "−∇² log p not positive definite"), oc)
        base["newton_decrement"] = float(np.linalg.norm(grad))
        eig = np.linalg.eigvalsh(H) if np.all(np.isfinite(H)) else H
        return (*keep("hessian_not_pd", f"−∇² log p has eigenvalues {eig}: coarse grid kept"), oc)
    C = np.asarray(oc.laplace_cov_u, dtype=float)
    dec = float(oc.decrement)
    J = np.diag([math.exp(u[i]) if k == "log" else 1.0 for i, k in enumerate(kinds)])
    Ct = J @ C @ J
    base.update(
        newton_decrement=dec,
        laplace_cov_u=C,
        laplace_cov=Ct,
        laplace_sd={n: float(math.sqrt(Ct[i, i])) for i, n in enumerate(cov_names)},
    )
    if code == "not_converged":
        if grid_fb:
            return (*truncated(u, C, f"optimiser: {result}, Newton decrement {dec:.3g} SD"), oc)
        return (*keep(
            "not_converged",
            f"optimiser: {result} after {steps} steps, Newton decrement {dec:.3g} SD",
        ), oc)  # fmt: skip
    if code == "too_wide":
        return (*keep(
            "too_wide",
            "the Laplace region spans more than an angle's period or overflows the "
            "parametrisation",
        ), oc)  # fmt: skip
    if grid_fb and not bool(oc.all_in_support):
        return (*truncated(u, C, "Laplace nodes outside the prior's support"), oc)
    if code == "outside_support":
        return (*keep("nonfinite", "every refined node lies outside the prior's support"), oc)
    new = _unpadded(h, spec, opts, oc)
    base["num_nodes"] = new.num_nodes
    return new, HypothesisRefinement(**{**base, "status": "refined"}), oc


def _unpadded(h: Hypothesis, spec: _Spec, opts: _Options, oc: RefinedHypothesis) -> Hypothesis:
    """The refined hypothesis (concrete, no padding) from a successful traced outcome."""
    problem = spec.problem
    names, cov_names = h.names, problem.cov_names
    circ = {names[a]: h.periods[a] for a in spec.mean_axes if h.periods[a] is not None}
    lw = np.asarray(oc.node_log_weights, dtype=float)  # (refined cov nodes, Mm)
    if opts.rotated:
        grid = Nodes({n: np.asarray(v) for n, v in zip(cov_names, oc.node_values, strict=True)})
        w = lw[:, 0]
    else:
        axes = dict(zip(cov_names, (np.asarray(v) for v in oc.node_values), strict=True))
        grid = {
            n: axes[n] if n in axes else np.asarray(h.axis_values[a]) for a, n in enumerate(names)
        }
        mshape = tuple(h.shape[a] for a in spec.mean_axes) if h.product else ()
        full = lw.reshape(tuple(opts.counts) + mshape)
        order = spec.cov_axes + spec.mean_axes if h.product else tuple(range(len(cov_names)))
        w = np.transpose(full, np.argsort(order)).reshape(-1)
    new = Hypothesis(h.model, grid, name=h.name, fixed=dict(h.fixed), circular=circ)
    new = eqx.tree_at(lambda x: x.log_prior, new, jnp.asarray(w))
    return eqx.tree_at(lambda x: x.prior_pdf, new, problem.log_pdf, is_leaf=lambda x: x is None)


def _new_hypothesis(h, problem, cov_axes, mean_axes, U, logq, axes_u=None):
    """The refined hypothesis on covariance nodes U (rows in u) with log quadrature weights
    logq in u: an explicit node list, or with `axes_u` the product of those axes (U their mesh)
    and of the untouched mean axes. Node weights = prior pdf × quadrature weight × |dθ/du|."""
    names, kinds, cov_names = h.names, problem.kinds, problem.cov_names
    if axes_u is not None:
        axes_theta = [np.asarray(_from_u(k, jnp.asarray(axes_u[i]))) for i, k in enumerate(kinds)]
        vols = [_log_cell_volume(ax, None) for ax in axes_theta]
        vol_hyp = sum(np.meshgrid(*vols, indexing="ij")[i].reshape(-1) for i in range(len(vols)))
    else:
        vol_hyp = np.zeros(U.shape[0])
    logjac = (
        np.sum([U[:, i] for i, k in enumerate(kinds) if k == "log"], axis=0)
        if "log" in kinds
        else np.zeros(U.shape[0])
    )
    correction = logq + logjac - vol_hyp
    qprior = _QuadraturePrior(
        problem.log_pdf, jnp.asarray(U), jnp.asarray(correction), cov_names, kinds
    )
    circ = {names[a]: h.periods[a] for a in mean_axes if h.periods[a] is not None}
    if axes_u is None:
        grid = Nodes(
            {
                n: np.asarray(_from_u(k, jnp.asarray(U[:, i])))
                for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))
            }
        )
    else:
        grid = {}
        for a, n in enumerate(names):
            if n in cov_names:
                i = cov_names.index(n)
                grid[n] = np.asarray(_from_u(kinds[i], jnp.asarray(axes_u[i])))
            else:
                grid[n] = np.asarray(h.axis_values[a])
    new = Hypothesis(h.model, grid, prior=qprior, name=h.name, fixed=dict(h.fixed), circular=circ)
    # a later refinement uses the original density, not the node-specific quadrature weights
    return eqx.tree_at(lambda x: x.prior_pdf, new, problem.log_pdf)


def _support_box(problem, mean_first, c, L, lo, hi, max_points=20000, passes=3):
    """The bounding box, inside [lo, hi] (in z, u = c + L z), of the cells of a trial product
    grid whose midpoints lie in the prior's support; None if none does."""
    d = lo.size
    m = max(3, int(max_points ** (1.0 / d)))
    for _ in range(passes):
        dz = (hi - lo) / m
        axes = [lo[i] + (np.arange(m) + 0.5) * dz[i] for i in range(d)]
        Z = np.stack([g.reshape(-1) for g in np.meshgrid(*axes, indexing="ij")], -1)
        U = jnp.asarray(c[None, :] + Z @ L.T)
        fin = np.asarray(_inside_at(problem, U, mean_first)).reshape((m,) * d)
        if not fin.any():
            return None
        new_lo, new_hi = lo.copy(), hi.copy()
        for i in range(d):
            along = np.flatnonzero(np.any(fin, axis=tuple(j for j in range(d) if j != i)))
            new_lo[i] = lo[i] + along[0] * dz[i]
            new_hi[i] = lo[i] + (along[-1] + 1) * dz[i]
        if np.allclose(new_lo, lo) and np.allclose(new_hi, hi):
            break
        lo, hi = new_lo, new_hi
    return lo, hi


@eqx.filter_jit
def _inside_at(problem: _Problem, U, mean_first):
    """Whether the covariance points U lie in the prior's support: the prior's own `support`
    (θ -> bool), when it has one (cheaper than its density), else a finite log pdf."""
    support = getattr(problem.log_pdf, "support", None)

    def one(u):
        th = {**problem.fixed, **problem.theta_c(u), **mean_first}
        if support is not None:
            return jnp.asarray(support(th))
        return jnp.isfinite(jnp.asarray(problem.log_pdf(th)))

    return jax.vmap(one)(U)


def _frame(cov, rotate):
    """L with L Lᵀ = cov (principal axes) or its diagonal part (axis-aligned)."""
    if rotate:
        lam, V = np.linalg.eigh(0.5 * (cov + cov.T))
        return V * np.sqrt(np.maximum(lam, 1e-24 * max(lam.max(), 1e-300)))[None, :]
    return np.diag(np.sqrt(np.maximum(np.diag(cov), 1e-24)))


def _local_grid(problem, mean_first, c, cov, ys, ts, m, width, max_passes, rotate):
    """Follow the posterior on a product midpoint grid of m cells per axis in z, u = c + L z
    (L Lᵀ = cov: along its principal axes with `rotate`, else axis-aligned), over ±width,
    clipped to the prior's support (a side cut by the support: the other side reaches 2·width
    from the cut, where a pressed posterior has its tail), then moved to the grid posterior's
    mean and covariance (plus a quarter cell of resolution) until they settle. Where an outer
    cell on a side the support does not cut holds more than 15 % of the mass, the posterior
    runs on past the grid: the next grid is centred on that side's edge instead. Returns
    (U, log cell volume in u, axes in u or None when rotated, passes, settled, cut) of the
    last grid evaluated, or None without a finite posterior."""
    c = np.asarray(c, dtype=float)
    cov = np.asarray(cov, dtype=float)
    d = c.size
    out = None
    for p in range(1, max_passes + 1):
        L = _frame(cov, rotate)
        lo0, hi0 = np.full(d, -width), np.full(d, width)
        box = _support_box(problem, mean_first, c, L, lo0, hi0)
        if box is None:
            return out
        one_lo = (box[0] > lo0 + 1e-12) & ~(box[1] < hi0 - 1e-12)
        one_hi = (box[1] < hi0 - 1e-12) & ~(box[0] > lo0 + 1e-12)
        if one_lo.any() or one_hi.any():
            lo0 = np.where(one_hi, box[1] - 2 * width, lo0)
            hi0 = np.where(one_lo, box[0] + 2 * width, hi0)
            box = _support_box(problem, mean_first, c, L, lo0, hi0)
            if box is None:
                return out
        lo, hi = box
        cut_lo, cut_hi = lo > lo0 + 1e-12, hi < hi0 - 1e-12
        dz = (hi - lo) / m
        axes = [lo[i] + (np.arange(m) + 0.5) * dz[i] for i in range(d)]
        Z = np.stack([g.reshape(-1) for g in np.meshgrid(*axes, indexing="ij")], -1)
        U = c[None, :] + Z @ L.T
        lt = np.asarray(_node_log_targets(problem, jnp.asarray(U), ys, ts), dtype=float)
        fin = np.isfinite(lt)
        if not fin.any():
            return out
        w = np.where(fin, np.exp(lt - np.max(lt[fin])), 0.0)
        w = w / w.sum()
        mz = w @ Z
        Sz = (Z - mz).T @ (w[:, None] * (Z - mz)) + np.diag((dz / 4) ** 2)
        W = w.reshape((m,) * d)
        run_on = np.zeros(d, bool)
        for i in range(d):
            marg = np.sum(W, axis=tuple(j for j in range(d) if j != i))
            for side, cut, edge in ((0, cut_lo[i], lo[i]), (-1, cut_hi[i], hi[i])):
                if not cut and marg[side] > 0.15 and not run_on[i]:
                    run_on[i] = True
                    mz[i], Sz[i, i] = edge, max(Sz[i, i], 1.0)
        ev = np.linalg.eigvalsh(0.5 * (Sz + Sz.T))
        settled = bool(
            not run_on.any() and np.all(np.abs(mz) <= 0.5) and ev[0] >= 0.56 and ev[-1] <= 1.56
        )
        logvol = float(np.sum(np.log(dz)) + np.linalg.slogdet(L)[1])
        axes_u = None if rotate else [c[i] + L[i, i] * axes[i] for i in range(d)]
        out = (U, logvol, axes_u, p, settled, bool(cut_lo.any() or cut_hi.any()))
        if settled:
            break
        c, cov = c + L @ mz, L @ Sz @ L.T
    return out


def _lengths(T: int, refine_at) -> list[int]:
    if refine_at is None:
        return [T]
    if isinstance(refine_at, str):
        if refine_at != "doubling":
            raise ValueError(
                f"refine_at must be 'doubling', None or a list of lengths, got {refine_at!r}"
            )
        out = [T]
        while out[-1] // 2 >= max(16, T // 16):
            out.append(out[-1] // 2)
        return sorted(out)
    out = sorted({int(n) for n in refine_at})
    if not out or out[0] < 1 or out[-1] > T:
        raise ValueError(f"refinement lengths must lie in [1, {T}], got {refine_at}")
    return out


def refine_schedule(
    hypotheses: Sequence[Hypothesis],
    ys,
    ts,
    *,
    refine_at: Sequence[int] | str = "doubling",
    priors: Sequence[Callable | None] | None = None,
    pad: bool = True,
    **refine_kwargs,
) -> tuple[list[Hypothesis], list[RefineReport]]:
    """Refine repeatedly on growing prefixes of the record (for long records).

    refine_at: record lengths (numbers of measurements) at which to refine, or "doubling" for
    T/16, T/8, …, T (lengths ≥ 16). Each refinement starts from the previous one's grid (its
    best node) with the original prior densities, so the posterior is followed as it narrows
    and the coarse grid only needs to be good enough for the first, shortest prefix.
    With `pad` (default) a prefix of length L is the whole record with the measurements after
    L set missing (NaN): the same likelihood of the prefix, one compilation for every length.
    Returns the final hypotheses and one report per refinement.
    """
    ys = jnp.asarray(ys)
    ts = jnp.asarray(ts)
    hyps = [hypotheses] if isinstance(hypotheses, Hypothesis) else list(hypotheses)
    reports = []
    T = ts.shape[0]
    for L in _lengths(T, refine_at):
        if pad:
            keep = (jnp.arange(T) < L).reshape((T,) + (1,) * (ys.ndim - 1))
            y_L, t_L = jnp.where(keep, ys, jnp.nan), ts
        else:
            y_L, t_L = ys[:L], ts[:L]
        hyps, rep = refine(hyps, y_L, t_L, priors=priors, **refine_kwargs)
        rep = dataclasses.replace(rep, record_length=int(L))
        priors = rep.priors
        reports.append(rep)
    return hyps, reports


def run_refined(
    hypotheses: Sequence[Hypothesis],
    ys,
    ts,
    *,
    refine_at: Sequence[int] | str | None = None,
    priors: Sequence[Callable | None] | None = None,
    refine_kwargs: dict | None = None,
    **run_bank_kwargs,
) -> tuple[BankResult, list[RefineReport]]:
    """One call: refine (once on the whole record, or at `refine_at`), then `run_bank` over the
    whole record on the refined hypotheses. Returns (BankResult, reports).

    `run_bank_kwargs` go to the final run (and `structure` also to the refinement).
    """
    kw = dict(refine_kwargs or {})
    if "structure" in run_bank_kwargs:
        kw.setdefault("structure", run_bank_kwargs["structure"])
    hyps, reports = refine_schedule(hypotheses, ys, ts, refine_at=refine_at, priors=priors, **kw)
    return run_bank(hyps, ys, ts, **run_bank_kwargs), reports


def _run_bank_refined(hypotheses, ys, ts, opts: dict, bank_kwargs: dict) -> BankResult:
    """`run_bank(..., refine=opts)`: the traceable refinement and the bank on its grids, or
    with `refine_at` / `fallback` the host-side schedule (`run_refined`)."""
    opts = dict(opts)
    refine_at = opts.pop("refine_at", None)
    priors = opts.pop("priors", None)
    opts.setdefault("structure", bank_kwargs.get("structure", "auto"))
    if refine_at is not None or opts.get("fallback") not in (None, "local", "coarse"):
        res, reports = run_refined(
            hypotheses, ys, ts, refine_at=refine_at, priors=priors, refine_kwargs=opts,
            **bank_kwargs,
        )  # fmt: skip
        return dataclasses.replace(res, refinement=tuple(r.outcome for r in reports))
    hyps, outcome = refine_in_jit(hypotheses, ys, ts, priors=priors, **opts)
    res = run_bank(hyps, ys, ts, **bank_kwargs)
    return dataclasses.replace(res, refinement=(outcome,))
