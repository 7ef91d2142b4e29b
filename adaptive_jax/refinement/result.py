"""What a refinement reports: the `RefineResult` codes (an `eqx.Enumeration`), the traced
outcomes `RefinedHypothesis` / `Refinement` (pytrees, batched under `jax.vmap`), and the host
side's readable `HypothesisRefinement` / `RefineReport`."""

from __future__ import annotations

import enum
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .transform import _from_u


class RefineStatus(enum.StrEnum):
    """What the host-side `refine` did with one hypothesis (`HypothesisRefinement.status`). A
    string enum: `status == "refined"` reads as it did when statuses were strings, and it is
    written to JSON as its value. `refined` and `truncated` count as refined."""

    REFINED = "refined"
    TRUNCATED = "truncated"  # no Laplace region: the posterior followed on a local grid
    MULTIMODAL = "multimodal"
    NOT_CONVERGED = "not_converged"
    HESSIAN_NOT_PD = "hessian_not_pd"
    NONFINITE = "nonfinite"
    AT_BOUNDARY = "at_boundary"
    TOO_WIDE = "too_wide"
    NO_COVARIANCE_AXES = "no_covariance_axes"
    NO_PRIOR_PDF = "no_prior_pdf"


REFINED_STATUSES = (RefineStatus.REFINED, RefineStatus.TRUNCATED)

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


def _result_names():
    """The optimistix RESULTS names this version has (`RefinedHypothesis.optimiser_result`
    indexes them)."""
    return tuple(n for n in _RESULT_NAMES if hasattr(optx.RESULTS, n))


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


class HypothesisRefinement(eqx.Module):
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
    list needs `priors=`). With the `HostGrid()` fallback, "truncated": no Laplace region
    inside the support (mode on its edge, −∇² log p not positive definite even with the
    autodiff Hessian, optimiser not converged, or Laplace nodes outside the support), so the
    posterior was followed on a local midpoint grid in u cut to the prior's support
    (`message` says why and how many passes); it counts as refined.
    """

    name: str
    status: RefineStatus = eqx.field(converter=RefineStatus)
    message: str
    cov_names: tuple
    mean_names: tuple
    transforms: dict  # cov name -> Transform
    start_theta: dict | None  # the solver's start: the best coarse node (`coarse_start`: fitted)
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


class RefineReport(eqx.Module):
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


class RefineResult(eqx.Enumeration):
    """Outcome of refining one hypothesis (`RefinedHypothesis.result`). "coarse grid kept" in
    the messages below is `refine` and the `CoarseGrid()` fallback; by default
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
    start_u: Float[Array, " d"]  # the solver's start: best coarse node, or `coarse_start`'s fit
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
