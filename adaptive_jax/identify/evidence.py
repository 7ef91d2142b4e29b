"""Parameters and evidences off the grid: the refined posterior of a structure."""

from __future__ import annotations

import dataclasses
import math
import time

import jax.numpy as jnp
import numpy as np

from .._grid import Hypothesis
from ..bank import run_bank
from ..refinement import (
    REFINED_STATUSES,
    AbstractFallback,
    GaussHermite,
    HostGrid,
    RefineOptions,
    refine,
)
from .components import Bias, parse_structure, structure_params
from .priors import LookalikeDensity, grid_prior


@dataclasses.dataclass
class ParameterRefinement:
    """The refined (continuous) posterior of one structure's parameters (`refine_parameters`).
    status: "refined" (Laplace region), "truncated" (no Laplace region inside the prior's
    support: the posterior on a local grid cut to it), or why the grid's posterior stands
    (refine's statuses)."""

    structure: str
    status: str
    message: str
    theta: dict | None  # posterior mean (per sample), refined grid
    theta_sd: dict | None
    bias: dict | None  # posterior mean and SD of the bias state, deg/s
    map_theta: dict | None
    laplace_sd: dict | None
    num_nodes: int
    wall_s: float
    log_evidence: float | None = None  # log p(record | structure) on the refined nodes

    @property
    def refined(self) -> bool:
        return self.status in REFINED_STATUSES


def refine_parameters(
    h: Hypothesis,
    y,
    rate_hz: float,
    *,
    log_weights=None,
    num_nodes: int | None = None,
    fallback: AbstractFallback | None = None,
    lookalike: LookalikeDensity | None = None,
) -> ParameterRefinement:
    """The posterior of a structure's parameters off its grid: `adaptive_jax.refine` lays a
    Gauss–Hermite grid (`num_nodes` per axis: 5 up to 4 parameters, 3 beyond) over the Laplace
    approximation of p(θ | record) under the `grid_prior`, and the bank re-run on it gives the
    posterior mean and SD. A grid node spacing wider than the posterior leaves the grid's
    posterior on the nearest node, with the grid's SD, not the record's; the refined one is
    the record's. Where the posterior presses against the edge of the grid's support (a τ at
    the end of its range) there is no Laplace region: by default (`fallback=None`) the
    posterior is then followed on a local midpoint grid clipped to the support
    (`HostGrid(num_nodes=5)` up to 4 parameters, 4 cells per axis beyond; status "truncated");
    `fallback=CoarseGrid()` keeps the grid's posterior; any `AbstractFallback` of the refine
    layer is taken as given.
    `log_weights`: the coarse run's final node log-weights (else evaluated). `lookalike`: the
    soft pruning's factor in the prior (`grid_prior`), as the refined evidences use it."""
    t0 = time.perf_counter()
    y = jnp.asarray(y, dtype=float)
    n = y.shape[0]
    ts = jnp.asarray(np.arange(1, n + 1) / rate_hz)  # host-side: no compiled programs
    d = len(h.names)
    nn = num_nodes or (5 if d <= 4 else 3)
    prior = grid_prior(h, lookalike)
    if fallback is not None and not isinstance(fallback, AbstractFallback):
        raise TypeError(
            "fallback must be None (the local host grid) or a refine fallback such as "
            f"adaptive_jax.HostGrid() or adaptive_jax.CoarseGrid() (keep the grid's posterior), "
            f"got {fallback!r}"
        )
    fb = HostGrid(num_nodes=5 if d <= 4 else 4) if fallback is None else fallback
    new, rep = refine(
        [h], y, ts, RefineOptions(rule=GaussHermite(num_nodes=nn), fallback=fb), priors=[prior],
        coarse=None if log_weights is None else [log_weights],
    )  # fmt: skip
    e = rep[0]
    if not e.refined:
        return ParameterRefinement(
            h.name, e.status, e.message, None, None, None, e.map_theta, e.laplace_sd,
            e.num_nodes, time.perf_counter() - t0,
        )  # fmt: skip
    res = run_bank(new, y, ts, save_every=n)
    r = res[h.name]
    theta = {k: float(np.asarray(v)[-1]) for k, v in r["theta_mean"].items()}
    theta_sd = {k: float(np.asarray(v)[-1]) for k, v in r["theta_sd"].items()}
    xm, xc = np.asarray(r["x_mean"])[-1], np.asarray(r["x_cov"])[-1]
    bias = (
        {"bias_deg_s": float(xm[0]), "bias_sd_deg_s": float(math.sqrt(max(xc[0, 0], 0)))}
        if parse_structure(h.name).has(Bias)
        else {}
    )
    return ParameterRefinement(
        h.name, e.status, e.message, theta, theta_sd, bias, e.map_theta, e.laplace_sd,
        e.num_nodes, time.perf_counter() - t0, float(np.asarray(res.log_evidence)[-1, 0]),
    )  # fmt: skip


def refined_log_evidence(
    hyps, y, rate_hz, log_evidence, log_weights, *, lookalikes=None, screen=30.0, notes=None
):
    """Each candidate's log-evidence on its refined nodes (`refine_parameters`, prior
    `grid_prior` with the structure's look-alike factor from `lookalikes`, as filled by
    `candidate_hypotheses`: built on first use and kept there) where its grid
    log-evidence (`log_evidence`, (K,)) is within `screen` nats of the best, the grid's
    elsewhere and where the refinement keeps the grid (a line in `notes`). `log_weights`: the
    grid's final node log-weights per hypothesis. Returns ((K,) log-evidences, {structure:
    ParameterRefinement})."""
    log_z = np.array(log_evidence, dtype=float)
    top = float(np.max(log_z))
    lookalikes = {} if lookalikes is None else lookalikes
    refined = {}
    for k, h in enumerate(hyps):
        if not structure_params(h.name) or not log_z[k] >= top - screen:
            continue
        la = lookalikes.get(h.name)
        if la is not None and not isinstance(la, LookalikeDensity):
            la = lookalikes[h.name] = la()  # build once, keep it for later records
        pr = refine_parameters(h, y, rate_hz, log_weights=log_weights[k], lookalike=la)
        refined[h.name] = pr
        if pr.refined:
            log_z[k] = pr.log_evidence
        elif notes is not None:
            notes.append(f"{h.name}: evidence from the grid (refinement: {pr.status})")
    return log_z, refined
