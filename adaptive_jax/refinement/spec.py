"""One hypothesis prepared for the traced refinement (`_Spec`: its objective, the coarse grid
in u, its layout) and the static options of its compiled refinement (`_Options`)."""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from .._grid import Hypothesis
from .._grid import log_cell_volume as _log_cell_volume
from .laplace import _median_step
from .options import AbstractNodeRule, LocalGrid
from .problem import _grid_density, _Problem
from .transform import _to_u, _transform_of


@dataclasses.dataclass(frozen=True)
class _Options:
    """Static options of the traceable refinement (hashable: part of the compiled structure)."""

    counts: tuple  # refined nodes per covariance axis: inner + 2 × outer
    rule: AbstractNodeRule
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
    local: LocalGrid | None = None  # the local-grid fallback (`_local_grid_traced`), or none
    coarse_start: bool = False  # start from the coarse posterior's quadratic fit (`_coarse_fit`)
    edge_fallback: bool = False  # a best coarse node on the grid's edge: no solve, the fallback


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
