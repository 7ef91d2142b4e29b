"""Typed options of the refinement: the node rule, the fallback, the schedule, and
`RefineOptions` that gathers them with the solver (docs/refinement.md).

Each choice of behaviour is a type, as optimistix' solvers and diffrax' step-size controllers
are: `GaussHermite` or `Regular` lay the refined nodes, `LocalGrid`, `CoarseGrid` or
`HostGrid` say what a hypothesis without a Laplace region gets, `Doubling` (or explicit record
lengths) says when `refine_schedule` refines. The fields are validated when the object is
built, so a bad option fails before anything is compiled, with a message naming the field,
the expected and the actual value.
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np
import optimistix as optx

from .solver import LatticeNewton

__all__ = [
    "AbstractFallback",
    "AbstractNodeRule",
    "AbstractSchedule",
    "CoarseGrid",
    "Doubling",
    "GaussHermite",
    "HostGrid",
    "LocalGrid",
    "RefineOptions",
    "Regular",
]


def _frozen(value):
    """{name: int} as sorted (name, int) pairs: an option is hashable (part of the compiled
    structure); an int stays an int."""
    return tuple(sorted(value.items())) if isinstance(value, dict) else value


def per_name(value) -> int | dict:
    """A per-axis count option as an int or {name: int} (undoing `_frozen`)."""
    return dict(value) if isinstance(value, tuple) else value


def _positive_count(owner: str, field: str, value, minimum: int = 1, named=False) -> None:
    """An int ≥ minimum, or with `named` also {name: int ≥ minimum} (as pairs)."""
    values = [v for _, v in value] if named and isinstance(value, tuple) else [value]
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < minimum:
            per = " (or a dict of them per parameter name)" if named else ""
            raise ValueError(
                f"{owner}.{field} must be an integer >= {minimum}{per}, got {per_name(value)!r}"
            )


def _positive_float(owner: str, field: str, value) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating):
        raise ValueError(f"{owner}.{field} must be a finite number > 0, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{owner}.{field} must be a finite number > 0, got {value!r}")


# --------------------------------------------------------------------------------------------
# Node rules: the refined nodes on the Laplace region u = u* + L z


class AbstractNodeRule(eqx.Module):
    """How the refined nodes are laid in z (u = u* + L z, L Lᵀ = C the Laplace covariance):
    `num_nodes` per covariance axis (an int, or {name: int}), `width` (half-width of the region
    in Laplace SDs: the regular rule's extent; for every rule the span checked against an
    angle axis' period), `rotate` (without mean axes and with d ≥ 2 covariance parameters the
    grid lies along C's principal axes, an explicit node list; else a product grid over the
    marginal SDs)."""

    def nodes(self, num: int) -> tuple[np.ndarray, np.ndarray]:
        """1-D nodes z (num,) and log weights for ∫ f(z) dz, f ≈ standard normal × smooth."""
        raise NotImplementedError

    def outer(self) -> int | dict:
        """Graded outer cells per side of each axis (0: none)."""
        return 0


class GaussHermite(AbstractNodeRule):
    """Product Gauss–Hermite nodes in z (the default): exact for a posterior in u that is
    Gaussian × a polynomial of degree < 2 `num_nodes`. `width` only bounds an angle axis'
    Laplace region (2 × width SDs must fit in its period)."""

    num_nodes: int | tuple = eqx.field(default=7, converter=_frozen)
    width: float = 4.0
    rotate: bool = True

    def __check_init__(self):
        _positive_count("GaussHermite", "num_nodes", self.num_nodes, named=True)
        _positive_float("GaussHermite", "width", self.width)

    def nodes(self, num: int) -> tuple[np.ndarray, np.ndarray]:
        if num == 1:
            return np.zeros(1), np.array([0.5 * math.log(2 * math.pi)])  # Laplace
        x, w = np.polynomial.hermite.hermgauss(num)
        return math.sqrt(2) * x, np.log(w) + x**2 + 0.5 * math.log(2)


class Regular(AbstractNodeRule):
    """Equally spaced nodes over z ∈ [−width, width], equal weights (the midpoint grid of the
    Laplace block). `outer_nodes` (int or {name: int}, default 0): per covariance axis that
    many cells on each side of the block, out to the coarse grid's outer cell edges, their
    widths growing geometrically from the block's spacing (node = cell midpoint, weight = cell
    width), so the refined grid also holds the early, wider posteriors of a long record; angle
    axes get none, and a grid with outer cells is never rotated. An axis then has
    `num_nodes` + 2 × `outer_nodes` nodes (a dict passes names of other hypotheses' axes)."""

    num_nodes: int | tuple = eqx.field(default=7, converter=_frozen)
    width: float = 4.0
    rotate: bool = True
    outer_nodes: int | tuple = eqx.field(default=0, converter=_frozen)

    def __check_init__(self):
        _positive_count("Regular", "num_nodes", self.num_nodes, named=True)
        _positive_float("Regular", "width", self.width)
        _positive_count("Regular", "outer_nodes", self.outer_nodes, minimum=0, named=True)

    def nodes(self, num: int) -> tuple[np.ndarray, np.ndarray]:
        if num == 1:
            return np.zeros(1), np.array([0.5 * math.log(2 * math.pi)])  # Laplace
        z = np.linspace(-self.width, self.width, num)
        return z, np.full(num, math.log(2 * self.width / (num - 1)))

    def outer(self) -> int | dict:
        return per_name(self.outer_nodes)


# --------------------------------------------------------------------------------------------
# Fallbacks: what a hypothesis gets where there is no Laplace region


class AbstractFallback(eqx.Module):
    """What a hypothesis gets where its result code is neither `successful` nor `multimodal`
    (one optimum but no Laplace region). A `multimodal` result always keeps the coarse grid."""


class LocalGrid(AbstractFallback):
    """Traceable (the default of `refine_in_jit` and `run_refined`): a product midpoint grid in
    u with the refined layout's node count per axis over [m − width·s, m + width·s] ∩ the
    coarse grid's range (m, s: posterior mean and SD in u), re-laid `passes` times on its own
    posterior moments (one batched pass each): the posterior truncated by the support and
    resolved by its cells. Under a rule with outer cells (`Regular(outer_nodes=...)`) the
    passes lay the inner cells and the rule's graded outer cells reach out to the coarse
    grid's range, as around the Laplace nodes (the early saved steps' wider posteriors are not
    cut to the record's). Also used where a `successful` Laplace Gaussian has more than 1e-3
    of its mass outside the prior's support. A hypothesis with an angle covariance axis keeps
    its coarse grid."""

    passes: int = 4
    width: float = 5.0

    def __check_init__(self):
        _positive_count("LocalGrid", "passes", self.passes)
        _positive_float("LocalGrid", "width", self.width)


class CoarseGrid(AbstractFallback):
    """The coarse grid is kept (traceable; the default of the host-side `refine`)."""


class HostGrid(AbstractFallback):
    """Host-side only (`refine`, `refine_schedule`, `run_refined` then runs host-side; not
    traceable: its passes depend on the data). Where the mode lies on the edge of the prior's
    support, −∇² log p is not positive definite (after a retry with the autodiff Hessian), the
    optimiser did not converge or Laplace nodes fall outside the support: a product midpoint
    grid of `num_nodes` cells per covariance axis over ±`width` SDs of the posterior in u
    (along its principal axes where the rule rotates), cut to the bounding box of the support,
    moved to the grid posterior's mean and covariance until they settle (up to `max_passes`
    batched passes). Status "truncated"."""

    num_nodes: int = 5
    width: float = 3.0
    max_passes: int = 6

    def __check_init__(self):
        _positive_count("HostGrid", "num_nodes", self.num_nodes, minimum=2)
        _positive_float("HostGrid", "width", self.width)
        _positive_count("HostGrid", "max_passes", self.max_passes)


# --------------------------------------------------------------------------------------------
# Schedules of `refine_schedule`


class AbstractSchedule(eqx.Module):
    """The record lengths at which `refine_schedule` refines in turn."""

    def lengths(self, T: int) -> list[int]:
        raise NotImplementedError


class Doubling(AbstractSchedule):
    """T / 2^k for k = `max_halvings`, …, 1, 0, keeping the lengths ≥ `min_length`: each
    refinement starts from the previous one's grid, so the coarse grid only needs to hold the
    posterior of the shortest prefix."""

    min_length: int = 16
    max_halvings: int = 4

    def __check_init__(self):
        _positive_count("Doubling", "min_length", self.min_length)
        _positive_count("Doubling", "max_halvings", self.max_halvings, minimum=0)

    def lengths(self, T: int) -> list[int]:
        out = [T]
        while out[-1] // 2 >= max(self.min_length, T // 2**self.max_halvings):
            out.append(out[-1] // 2)
        return sorted(out)


def schedule_lengths(schedule, T: int) -> list[int]:
    """The sorted record lengths of a schedule: None (the whole record), an `AbstractSchedule`
    or a sequence of lengths in [1, T]."""
    if schedule is None:
        return [T]
    if isinstance(schedule, str):
        raise ValueError(
            f"schedule must be an AbstractSchedule (e.g. Doubling()), a sequence of record "
            f"lengths or None, got the string {schedule!r}; refine_at='doubling' is now "
            "schedule=Doubling()"
        )
    if isinstance(schedule, AbstractSchedule):
        return schedule.lengths(T)
    out = sorted({int(n) for n in schedule})
    if not out or out[0] < 1 or out[-1] > T:
        raise ValueError(f"schedule lengths must lie in [1, {T}], got {schedule}")
    return out


# --------------------------------------------------------------------------------------------
# All options of one refinement


class RefineOptions(eqx.Module):
    """The options of a refinement (one object for `refine`, `refine_in_jit`,
    `refine_schedule` and `run_refined`).

    rule: an `AbstractNodeRule` (default `GaussHermite()`: 7 nodes per covariance axis).
    solver: an optimistix minimiser with its own tolerances, or None: `LatticeNewton()` up to
        6 covariance parameters, `optx.BFGS(rtol=1e-5, atol=1e-5)` beyond (tolerances in
        coordinates whitened by the autodiff Hessian at the start, i.e. posterior SDs; the
        objective, a sum over the record, is noisy at ~1e-8 in log p, and tighter tolerances
        make the line search spend tens of steps on noise). `LatticeNewton` takes Newton steps
        from cubic fits on a lattice of points evaluated in one batched bank pass per step
        (its Laplace Hessian: the fit on the finest lattice at the mode); any other minimiser
        runs on forward-mode gradients whitened by the autodiff Hessian at the start (its
        Laplace Hessian: the autodiff one at the optimum).
    fallback: an `AbstractFallback` (default `LocalGrid()`; the host-side `refine` defaults to
        `CoarseGrid()` and also takes `HostGrid()`).
    max_steps: the solver's step limit (inside optimistix' loop: a static bound).
    newton_tol: largest accepted Newton decrement √(gᵀH⁻¹g) in posterior SDs
        (`LatticeNewton`: of its last step; other solvers: at the optimum).
    mode_threshold: a secondary coarse local maximum counts when its weight is at least this
        fraction of the top node's; the solver then also starts from it (up to
        `max_starts` − 1 more starts), and distinct optima mean several modes.
    exact_hessian: with `LatticeNewton`, replace the fitted Laplace Hessian by the autodiff
        one at the mode (forward over forward mode: about 8 passes over the record).
    coarse_start: with `LatticeNewton`, start from the quadratic fit of the coarse
        log-posterior over the best node's neighbours (its mode and curvature, read off the
        coarse pass: no extra pass), so that the first lattice is already laid in posterior SDs
        around a point near the mode; a solver whose `fine` spacing admits that first lattice
        (e.g. `LatticeNewton(fine=0.5, atol=0.5)` with `newton_tol=0.5`) then often stops after
        one step. Used on product grids with at least 3 nodes per covariance axis and no
        periodic covariance axis, where the fit's curvature is positive definite and its mode
        lies within one coarse step of the best node (not on the grid's edge); elsewhere the
        start is the best node, with the coarse spacing as the first lattice's scale.
    edge_fallback: with `LatticeNewton`, a best coarse node on the coarse grid's edge (a
        non-periodic axis' first or last node) skips the solver: the result is `at_boundary`
        and the fallback takes over at once (`LocalGrid`: the posterior on its support). A
        posterior piled against the end of the grid has no Laplace region inside it; without
        this the solver walks to the edge first (under a Wiener truth the Gauss–Markov
        hypothesis' τ runs to the end of its prior: 6 to 8 lattice passes per record).
    """

    rule: AbstractNodeRule = GaussHermite()
    solver: optx.AbstractMinimiser | None = None
    fallback: AbstractFallback = LocalGrid()
    max_steps: int = 100
    newton_tol: float = 1e-2
    mode_threshold: float = 1e-3
    max_starts: int = 4
    exact_hessian: bool = False
    coarse_start: bool = False
    edge_fallback: bool = False

    def __check_init__(self):
        if isinstance(self.rule, str):
            raise ValueError(
                f"RefineOptions.rule must be a node rule object, got the string {self.rule!r}: "
                "rule='gauss-hermite' is now rule=GaussHermite(...), rule='regular' "
                "rule=Regular(...)"
            )
        if not isinstance(self.rule, AbstractNodeRule):
            raise ValueError(
                f"RefineOptions.rule must be GaussHermite(...) or Regular(...), got {self.rule!r}"
            )
        if isinstance(self.fallback, str) or self.fallback is None:
            raise ValueError(
                f"RefineOptions.fallback must be a fallback object, got {self.fallback!r}: "
                "fallback='local' is now LocalGrid(), 'coarse' (or None) CoarseGrid(), "
                "'grid' HostGrid(num_nodes=...)"
            )
        if not isinstance(self.fallback, AbstractFallback):
            raise ValueError(
                "RefineOptions.fallback must be LocalGrid(), CoarseGrid() or HostGrid(), got "
                f"{self.fallback!r}"
            )
        if self.solver is not None and not isinstance(self.solver, optx.AbstractMinimiser):
            raise ValueError(
                "RefineOptions.solver must be an optimistix minimiser (e.g. LatticeNewton() or "
                f"optx.BFGS(rtol=1e-5, atol=1e-5)) or None, got {type(self.solver).__name__}"
            )
        _positive_count("RefineOptions", "max_steps", self.max_steps)
        _positive_count("RefineOptions", "max_starts", self.max_starts)
        _positive_float("RefineOptions", "newton_tol", self.newton_tol)
        _positive_float("RefineOptions", "mode_threshold", self.mode_threshold)
        for name in ("exact_hessian", "coarse_start", "edge_fallback"):
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValueError(
                    f"RefineOptions.{name} must be a bool, got {getattr(self, name)!r}"
                )

    def with_solver(self, num_cov: int) -> optx.AbstractMinimiser:
        """The solver for `num_cov` covariance parameters (the lattice grows as 5^d / 3^d:
        beyond 6 parameters, BFGS)."""
        if self.solver is not None:
            return self.solver
        return LatticeNewton() if num_cov <= 6 else optx.BFGS(rtol=1e-5, atol=1e-5)


# the keywords of the old string/kwarg interface -> the option that replaces each
_REPLACED = {
    "num_nodes": "RefineOptions(rule=GaussHermite(num_nodes=...)) (or Regular(num_nodes=...))",
    "width": "RefineOptions(rule=Regular(width=...)) (the rule's width)",
    "rule": "RefineOptions(rule=GaussHermite(...) or Regular(...))",
    "rotate": "RefineOptions(rule=GaussHermite(rotate=...)) (the rule's rotate)",
    "outer_nodes": "RefineOptions(rule=Regular(outer_nodes=...))",
    "fallback": "RefineOptions(fallback=LocalGrid() | CoarseGrid() | HostGrid(...))",
    "fallback_nodes": "RefineOptions(fallback=HostGrid(num_nodes=...))",
    "solver": "RefineOptions(solver=...)",
    "max_steps": "RefineOptions(max_steps=...)",
    "newton_tol": "RefineOptions(newton_tol=...)",
    "mode_threshold": "RefineOptions(mode_threshold=...)",
    "max_starts": "RefineOptions(max_starts=...)",
    "exact_hessian": "RefineOptions(exact_hessian=...)",
    "refine_at": "schedule=Doubling() or schedule=[lengths...]",
    "refine_kwargs": "a RefineOptions as the options argument",
}


def check_options(fn: str, options, old: dict, default: RefineOptions) -> RefineOptions:
    """`options` (None: `default`) after refusing the keywords of the old interface, each with
    its replacement named."""
    if old:
        name = sorted(old)[0]
        if name in _REPLACED:
            raise TypeError(
                f"{fn}() no longer takes {name}=: use {_REPLACED[name]} as the options argument"
            )
        raise TypeError(f"{fn}() got an unexpected keyword argument {name!r}")
    if options is None:
        return default
    if not isinstance(options, RefineOptions):
        raise ValueError(
            f"{fn}: options must be a RefineOptions, got {type(options).__name__} (a dict of "
            "keywords is now RefineOptions(rule=..., fallback=..., ...))"
        )
    return options
