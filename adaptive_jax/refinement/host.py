"""The host-side wrappers over the traced refinement: `refine` (codes read into a
`RefineReport`, unpadded refined hypotheses, the `HostGrid` fallback) and `refine_schedule`
(refinement on growing prefixes of a long record)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._grid import Hypothesis, Nodes
from .._grid import log_cell_volume as _log_cell_volume
from ..bank import BankResult, make_plans, record_dtype
from .fallback import _local_grid
from .options import (
    AbstractSchedule,
    CoarseGrid,
    Doubling,
    HostGrid,
    LocalGrid,
    RefineOptions,
    check_options,
    schedule_lengths,
)
from .problem import _QuadraturePrior
from .result import (
    HypothesisRefinement,
    RefinedHypothesis,
    Refinement,
    RefineReport,
    _result_names,
    result_name,
)
from .spec import _Options, _prepare, _Spec
from .traced import _options, _refine_jit
from .transform import _from_u, _transform_of

_HOST_DEFAULT = RefineOptions(fallback=CoarseGrid())
_DOUBLING = Doubling()


def refine(
    hypotheses: Sequence[Hypothesis] | Hypothesis,
    ys: Float[Array, "T m"] | Float[Array, " T"],
    ts: Float[Array, " T"],
    options: RefineOptions | None = None,
    *,
    priors: Sequence[Callable | None] | None = None,
    structure: str = "auto",
    coarse: BankResult | Sequence | None = None,
    **old,
) -> tuple[list[Hypothesis], RefineReport]:
    """Refine each hypothesis' grid over its covariance parameters onto its Laplace region.

    The computation is `refine_in_jit`'s (compiled once per hypothesis structure); this
    host-side wrapper reads its result codes into a `RefineReport`, returns the input
    hypothesis itself where the refinement failed and the refined one without padding where it
    succeeded, and adds the host-side `HostGrid` fallback.

    Arguments:
        hypotheses: the current (coarse) hypotheses.
        ys, ts: the record the posterior is conditioned on (as for `run_bank`).
        options: a `RefineOptions` (node rule, solver, fallback, tolerances); None:
            `RefineOptions(fallback=CoarseGrid())`. The fallback is `CoarseGrid()` (where no
            Laplace region exists the coarse grid is kept, with the reason in the report) or
            `HostGrid(...)` (the posterior truncated to the support on a local midpoint grid,
            status "truncated"); `LocalGrid()` is the traceable path's (`refine_in_jit`,
            `run_refined`).
        priors: per hypothesis, a callable θ -> log prior pdf (θ holds fixed and grid
            parameters), or None: the hypothesis' own density (`Hypothesis(prior=callable)`,
            kept as `prior_pdf`), else the density implied by its grid (docs/refinement.md).
        structure: passed to the bank.
        coarse: a `run_bank(hypotheses, ys, ts, save_nodes=True)` result to reuse for the
            coarse posterior, or one array per hypothesis of its final node log-weights
            (None: the objective is evaluated at the coarse covariance nodes in one batched
            pass, marginalised over the mean nodes).

    Returns (hypotheses, report): a refined hypothesis where the refinement succeeded and the
    input hypothesis (unchanged) where it did not, with the reason in the report. Hypotheses
    keep their names; pass the same `prior_probs` to `run_bank`. Raises ValueError for bad
    options, TypeError for a keyword of the old interface (naming its replacement).
    """
    options = check_options("refine", options, old, _HOST_DEFAULT)
    if isinstance(options.fallback, LocalGrid):
        raise ValueError(
            "refine: options.fallback must be CoarseGrid() or HostGrid(...) (host-side), got "
            "LocalGrid(), the traceable path's: use refine_in_jit(...) or run_refined(...), "
            "or RefineOptions(fallback=CoarseGrid())"
        )
    hyps = [hypotheses] if isinstance(hypotheses, Hypothesis) else list(hypotheses)
    if priors is None:
        priors = [None] * len(hyps)
    priors = list(priors)
    if len(priors) != len(hyps):
        raise ValueError(
            f"priors must have one entry per hypothesis ({len(hyps)}), got {len(priors)}"
        )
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
    plans = make_plans(hyps, structure, jnp.result_type(float))
    out_h, entries, outcomes = [], [], []
    for k, (h, plan) in enumerate(zip(hyps, plans, strict=True)):
        logw = None if coarse_lw[k] is None else np.asarray(coarse_lw[k], dtype=float)
        if logw is not None and logw.shape != (h.num_nodes,):
            raise ValueError(
                f"coarse log-weights of {h.name or k} must have shape ({h.num_nodes},), "
                f"got {logw.shape}"
            )
        nh, entry, outcome = _refine_one(h, plan, logw, priors[k], ys_a, ts_a, options, structure)
        out_h.append(nh)
        entries.append(entry)
        if outcome is not None:
            outcomes.append(outcome)
    return out_h, RefineReport(tuple(entries), int(T), Refinement(tuple(outcomes)))


def _refine_one(h, plan, logw, log_pdf, ys, ts, options: RefineOptions, structure: str):
    """One hypothesis through the compiled traced refinement, read back into a
    `HypothesisRefinement` (and, with `HostGrid`, the host-side fallback grid)."""
    names = h.names
    why, spec = _prepare(h, plan, log_pdf, structure, record_dtype(ys))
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
    opts = _options(h, spec, options, host=True)
    fb = options.fallback
    rotate = options.rule.rotate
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
            f"{n_modes} separated coarse local maxima with weight ≥ {options.mode_threshold:g} of "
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
        """The local midpoint grid clipped to the support (`HostGrid`)."""
        rot = len(cov_names) >= 2 and not mean_axes
        out = _local_grid(
            problem,
            mean_first,
            c,
            cov,
            ys,
            ts,
            fb.num_nodes,
            fb.width,
            fb.max_passes,
            rotate and rot,
        )
        if out is None:
            return keep("nonfinite", f"{reason}; no finite posterior on the local grid")
        U, logvol, axes_u, passes, settled, cut = out
        base["message"] = (
            f"{reason}: local {fb.num_nodes}^{len(cov_names)} midpoint grid"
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

    grid_fb = isinstance(fb, HostGrid)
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


def refine_schedule(
    hypotheses: Sequence[Hypothesis] | Hypothesis,
    ys: Float[Array, "T m"] | Float[Array, " T"],
    ts: Float[Array, " T"],
    options: RefineOptions | None = None,
    *,
    schedule: AbstractSchedule | Sequence[int] | None = _DOUBLING,
    priors: Sequence[Callable | None] | None = None,
    structure: str = "auto",
    pad: bool = True,
    **old,
) -> tuple[list[Hypothesis], list[RefineReport]]:
    """Refine repeatedly on growing prefixes of the record (for long records), host-side.

    schedule: the record lengths (numbers of measurements) at which to refine: an
    `AbstractSchedule` (default `Doubling()`: T/16, T/8, …, T, lengths ≥ 16), a sequence of
    lengths in [1, T], or None (the whole record once). Each refinement starts from the
    previous one's grid (its best node) with the original prior densities, so the posterior
    is followed as it narrows and the coarse grid only needs to be good enough for the first,
    shortest prefix. With `pad` (default) a prefix of length L is the whole record with the
    measurements after L set missing (NaN): the same likelihood of the prefix, one compilation
    for every length. `options` as for `refine` (default `RefineOptions(fallback=CoarseGrid())`).
    Returns the final hypotheses and one report per refinement.
    """
    options = check_options("refine_schedule", options, old, _HOST_DEFAULT)
    ys = jnp.asarray(ys)
    ts = jnp.asarray(ts)
    hyps = [hypotheses] if isinstance(hypotheses, Hypothesis) else list(hypotheses)
    reports = []
    T = ts.shape[0]
    for L in schedule_lengths(schedule, T):
        if pad:
            keep = (jnp.arange(T) < L).reshape((T,) + (1,) * (ys.ndim - 1))
            y_L, t_L = jnp.where(keep, ys, jnp.nan), ts
        else:
            y_L, t_L = ys[:L], ts[:L]
        hyps, rep = refine(hyps, y_L, t_L, options, priors=priors, structure=structure)
        rep = dataclasses.replace(rep, record_length=int(L))
        priors = rep.priors
        reports.append(rep)
    return hyps, reports
