"""Gradient-based grid refinement, the refine layer (docs/refinement.md): put the θ-nodes where
the posterior is.

A fixed grid over a wide prior range collapses onto one node once the posterior of a scale
parameter narrows below the node spacing: the estimate is biased by up to half a spacing, the
reported SD is too small and the log-evidence is a poor quadrature. `refine` replaces the grid of
each hypothesis by one laid over its Laplace approximation (options: `RefineOptions`):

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
   otherwise: the `GaussHermite` or `Regular` node rule); with `Regular(outer_nodes=...)`
   each axis also gets cells of geometrically growing width on either side out to the coarse
   grid's range, so that the bank re-run from the start also holds the early posteriors of a
   long record, wider than its final one;
4. the new hypothesis' node weights are prior pdf × quadrature weight × |dθ/du|, i.e. the cell
   volume of each node in the original parameter space, so re-running the bank gives the
   posterior and a log-evidence that is a quadrature of ∫ L(θ) p(θ) dθ over the refined region.

One computation, traceable. Steps 1-4 are `refine_in_jit`: static shapes (a fixed number of
refined nodes per covariance axis, at most `max_steps` optimiser steps inside optimistix' own
loop, a fixed number of optimiser starts), every failure a `RefineResult` code in the returned
pytree, and the fallback an array computation — refined and coarse nodes share one padded
layout and `jnp.where` selects, where the code is not `successful`, a local midpoint grid
re-laid on the posterior's own moments (`LocalGrid()`, the default) or the coarse grid
(`CoarseGrid()`). It runs under `jax.jit`, `jax.vmap` over records and inside `monte_carlo`;
new data never recompile.
`refine` is a host-side wrapper over the same compiled function: it reads the codes into a
`RefineReport`, returns the input hypothesis where the refinement failed, and adds the
host-only `HostGrid` fallback and `refine_schedule`; `run_refined` refines and then runs the
bank on the refined grids (`RefinedBankResult`).

No Laplace region. Where the mode lies on the edge of the prior's support (a grid-implied
prior's outer cell edge, a τ at the end of its range), where −∇² log p is not positive definite,
or where the optimiser stops short, there is no Gaussian to lay nodes on. `refine_in_jit` (and
`run_refined`) then fall back by default to a local product midpoint grid in u, cut
to the coarse grid's range and re-laid on its own posterior mean and SD (`_local_grid_traced`),
and the host-side `refine` keeps the coarse grid (with the reason). Its `HostGrid()`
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

Modules (each imports only those before it): `transform` (the parametrisation u), `result`
(codes and reports), `problem` (the objective and prior densities), `solver` (`LatticeNewton`,
the BFGS path), `laplace` (node counts, outer cells), `options` (the typed options), `spec`
(one hypothesis prepared), `fallback` (local grids), `traced` (`refine_in_jit`), `host`
(`refine`, `refine_schedule`), `run` (`run_refined`).
"""

from .host import refine as refine
from .host import refine_schedule as refine_schedule
from .options import AbstractFallback as AbstractFallback
from .options import AbstractNodeRule as AbstractNodeRule
from .options import AbstractSchedule as AbstractSchedule
from .options import CoarseGrid as CoarseGrid
from .options import Doubling as Doubling
from .options import GaussHermite as GaussHermite
from .options import HostGrid as HostGrid
from .options import LocalGrid as LocalGrid
from .options import RefineOptions as RefineOptions
from .options import Regular as Regular
from .result import REFINED_STATUSES as REFINED_STATUSES
from .result import HypothesisRefinement as HypothesisRefinement
from .result import RefinedHypothesis as RefinedHypothesis
from .result import Refinement as Refinement
from .result import RefineReport as RefineReport
from .result import RefineResult as RefineResult
from .result import RefineStatus as RefineStatus
from .result import result_codes as result_codes
from .result import result_name as result_name
from .run import RefinedBankResult as RefinedBankResult
from .run import run_refined as run_refined
from .solver import LatticeNewton as LatticeNewton
from .traced import refine_in_jit as refine_in_jit
from .transform import Transform as Transform

__all__ = [
    "REFINED_STATUSES",
    "AbstractFallback",
    "AbstractNodeRule",
    "AbstractSchedule",
    "CoarseGrid",
    "Doubling",
    "GaussHermite",
    "HostGrid",
    "HypothesisRefinement",
    "LatticeNewton",
    "LocalGrid",
    "RefineOptions",
    "RefineReport",
    "RefineResult",
    "RefineStatus",
    "Transform",
    "RefinedBankResult",
    "RefinedHypothesis",
    "Refinement",
    "Regular",
    "refine",
    "refine_in_jit",
    "refine_schedule",
    "result_codes",
    "result_name",
    "run_refined",
]
