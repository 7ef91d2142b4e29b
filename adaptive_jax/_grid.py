"""Hypotheses: a shaping filter, a grid of θ-nodes with prior weights (point-mass eq. (4))."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import Literal

from ._models import AbstractModel, params_of


class CircularNodes(np.ndarray):
    """A 1-D array of angle nodes that remembers its period (see `circular_axis`)."""

    period: float

    def __new__(cls, values, period):
        obj = np.asarray(values, dtype=float).view(cls)
        obj.period = float(period)
        return obj

    def __array_finalize__(self, obj):
        self.period = getattr(obj, "period", 2 * math.pi)


def linear_axis(lo: float, hi: float, num: int) -> np.ndarray:
    """`num` equally spaced nodes from lo to hi inclusive."""
    return np.linspace(lo, hi, _count(num))


def log_axis(lo: float, hi: float, num: int) -> np.ndarray:
    """`num` log-spaced nodes from lo to hi inclusive (lo, hi > 0)."""
    if not (lo > 0 and hi > 0):
        raise ValueError(f"log_axis needs lo, hi > 0, got {lo}, {hi}")
    return np.geomspace(lo, hi, _count(num))


def circular_axis(num: int, period: float = 2 * math.pi, offset: float = 0.0) -> CircularNodes:
    """`num` nodes spaced period/num apart over one full turn, starting at `offset`."""
    return CircularNodes(offset + np.arange(_count(num)) * (period / num), period)


def _count(num) -> int:
    if int(num) != num or num < 1:
        raise ValueError(f"num must be a positive integer, got {num}")
    return int(num)


class Nodes(eqx.Module):
    """An explicit list of M θ-nodes: {name: (M,) values}, all the same length (not a product)."""

    values: dict

    def __init__(self, values: Mapping[str, Any]):
        vals = {k: jnp.asarray(v) for k, v in values.items()}
        lengths = {k: v.shape for k, v in vals.items()}
        if len({s for s in lengths.values()}) != 1 or any(len(s) != 1 for s in lengths.values()):
            raise ValueError(f"Nodes values must all be 1-D of one length, got shapes {lengths}")
        self.values = vals


def cell_edges(xs: np.ndarray) -> np.ndarray:
    """The N + 1 edges of the cells of N sorted, distinct nodes on a non-circular axis.

    Positive geometric nodes: geometric midpoints (so a log-uniform prior gives equal cell
    weights). Otherwise arithmetic midpoints. The end cells mirror their inner half; a single
    node gets the cell [x − 1/2, x + 1/2] (log-width 0)."""
    xs = np.asarray(xs, dtype=float)
    if xs.size == 1:
        return np.array([xs[0] - 0.5, xs[0] + 0.5])
    ratios = xs[1:] / xs[:-1] if np.all(xs > 0) else None
    if ratios is not None and np.allclose(ratios, ratios[0], rtol=1e-9):
        u = np.log(xs)
        du = np.diff(u)
        mid = (u[1:] + u[:-1]) / 2
        return np.exp(np.concatenate([[u[0] - du[0] / 2], mid, [u[-1] + du[-1] / 2]]))
    d = np.diff(xs)
    return np.concatenate([[xs[0] - d[0] / 2], (xs[1:] + xs[:-1]) / 2, [xs[-1] + d[-1] / 2]])


def outer_cell_edges(xs: np.ndarray) -> tuple[float, float]:
    """The outer edges (lowest, highest) of the cells of sorted nodes (see `cell_edges`)."""
    edges = cell_edges(xs)
    return float(edges[0]), float(edges[-1])


def log_cell_volume(nodes: np.ndarray, period: float | None) -> np.ndarray:
    """Log of each node's cell width along one axis (in the nodes' own order).

    Circular axes: the period split by nearest-neighbour midpoints. Otherwise the cells of
    `cell_edges`. Raises ValueError when two nodes coincide."""
    x = np.asarray(nodes, dtype=float)
    if x.size == 1:
        return np.zeros(1)
    if period is not None:
        order = np.argsort(np.mod(x, period))
        xs = np.mod(x, period)[order]
        gaps = np.diff(np.concatenate([xs, xs[:1] + period]))
        width = 0.5 * (gaps + np.roll(gaps, 1))
    else:
        order = np.argsort(x)
        width = np.diff(cell_edges(x[order]))
    if np.any(width <= 0):
        raise ValueError("grid nodes along an axis must be distinct")
    out = np.empty_like(width)
    out[order] = width
    return np.log(out)


def _prior_values(prior, fixed, nodes):
    """prior(θ) at every node (fixed parameters included), vmapped."""
    return jax.vmap(lambda th: jnp.asarray(prior({**fixed, **th})))(nodes)


_prior_at_nodes = eqx.filter_jit(_prior_values)


class Hypothesis(eqx.Module):
    """One hypothesis h_k: a shaping filter with a grid of nodes θ^{kj} and prior log-weights.

    Arguments:
        model: the shaping filter (an `AbstractModel`).
        grid: `{name: 1-D array}` — the product grid of these axes, in this order (helpers
            `linear_axis`, `log_axis`, `circular_axis`) — or `Nodes({name: (M,)})` for an
            explicit node list.
        prior: None (uniform over nodes), an array of log-weights over the nodes (shape (M,) or
            the product grid's shape) that must normalise (logsumexp = 0), or a callable
            `theta -> log pdf`; then each node gets pdf × its cell volume, so a normalised pdf
            makes the log-evidence a quadrature of ∫ L(θ) p(θ) dθ. A callable is kept as
            `prior_pdf`: grid refinement uses it as the prior density by default.
        name: label (default "h{index}" in the bank).
        fixed: `{name: value}` for model parameters that are not on the grid.
        circular: `{name: period}` for angle axes (a `circular_axis` declares itself).

    Raises ValueError, naming the axis and the node, for: an empty or non-finite axis; a node
    or fixed value outside a component's domain (σ < 0, τ ≤ 0, …; see
    `AbstractModel.param_domains`); a θ that appears twice with prior weight at both (a product
    axis with a repeated value, the same value modulo the period on a circular axis, or a
    repeated row of an explicit list; a zero-weight copy, log prior −inf, is allowed); a
    model parameter with no grid axis and no value; a grid axis or `fixed` name the model does
    not use; array prior weights that are NaN, +inf or do not normalise; a callable prior that
    returns NaN or +inf at a node, is −inf at every node, or puts far more mass on a product
    grid than a normalised pdf can (Σ pdf × cell volume > 3; see `prior_mass`). Checks on values
    are skipped for traced grids (inside jit/grad).
    """

    model: AbstractModel
    axis_values: tuple  # (M_a,) per axis (product) or (M,) per parameter (explicit)
    log_prior: jax.Array  # (M,) over nodes in C order of the axes
    fixed: dict
    # the prior density θ -> log pdf when `prior` was a callable (refinement's default density)
    prior_pdf: Any
    names: tuple = eqx.field(static=True)
    periods: tuple = eqx.field(static=True)  # period per axis, None if not circular
    product: bool = eqx.field(static=True)
    name: str | None = eqx.field(static=True)

    def __init__(
        self,
        model: AbstractModel,
        grid: Mapping[str, Any] | Nodes,
        prior: Any = None,
        name: str | None = None,
        *,
        fixed: Mapping[str, Any] | None = None,
        circular: Mapping[str, float] | None = None,
    ):
        if not isinstance(model, AbstractModel):
            raise ValueError(f"model must be an AbstractModel, got {type(model).__name__}")
        self.model = model
        self.name = name
        self.product = not isinstance(grid, Nodes)
        raw = dict(grid.values if isinstance(grid, Nodes) else grid)
        if not raw:
            raise ValueError("grid must name at least one parameter axis")
        circular = dict(circular or {})
        periods = []
        values = []
        for key, v in raw.items():
            period = circular.get(key, getattr(v, "period", None))
            arr = np.asarray(v, dtype=float) if not isinstance(v, jax.core.Tracer) else v
            if arr.ndim != 1 or arr.shape[0] == 0:
                raise ValueError(
                    f"grid axis {key!r} must be a non-empty 1-D array, got {arr.shape}"
                )
            if isinstance(arr, np.ndarray) and not np.all(np.isfinite(arr)):
                raise ValueError(f"grid axis {key!r} has non-finite nodes")
            periods.append(None if period is None else float(period))
            values.append(jnp.asarray(arr))
        self.names = tuple(raw)
        self.periods = tuple(periods)
        self.axis_values = tuple(values)
        fixed = {k: jnp.asarray(v, dtype=jnp.result_type(float)) for k, v in (fixed or {}).items()}
        self.fixed = fixed
        needed = params_of(model)
        both = set(self.names) & set(fixed)
        if both:
            raise ValueError(f"parameters {sorted(both)} are both on the grid and fixed")
        missing = needed - set(self.names) - set(fixed)
        if missing:
            raise ValueError(f"model parameters {sorted(missing)} have no grid axis and no value")
        extra = set(self.names) - needed
        extra_fixed = set(fixed) - needed
        if extra or extra_fixed:  # user callables (LinearGaussian) read θ directly: keep those
            used = _used_by_model(model, self.names, fixed)
            extra, extra_fixed = extra - used, extra_fixed - used
        if extra:
            raise ValueError(f"grid axes {sorted(extra)} are not parameters of the model")
        if extra_fixed:
            raise ValueError(
                f"fixed names {sorted(extra_fixed)} are not parameters of the model (its "
                f"parameters: {sorted(needed)})"
            )
        _check_domains(model.param_domains(), raw, self.axis_values, fixed)
        self.log_prior = self._prior(prior)
        _check_duplicates(self)
        self.prior_pdf = prior if callable(prior) else None

    @property
    def shape(self) -> tuple[int, ...]:
        """Grid shape: one entry per axis (product) or (M,) (explicit list)."""
        return self._kind.shape(self)

    @property
    def _kind(self) -> _ProductAxes | _NodeList:
        """What this kind of grid does differently (the only branch on `product`)."""
        return _PRODUCT_AXES if self.product else _NODE_LIST

    @property
    def num_nodes(self) -> int:
        return int(np.prod(self.shape))

    @property
    def prior_mass(self) -> float:
        """Σ_j exp(log μ0^{kj}): 1 for log-weights; for a callable prior the quadrature of the
        pdf over the grid's cells (below 1 where the grid covers part of the prior: the
        log-evidence is then that of the prior restricted to the cells, times this mass)."""
        return float(np.exp(jax.scipy.special.logsumexp(np.asarray(self.log_prior, float))))

    def _check_logpdf(self, logpdf: np.ndarray):
        """A callable prior's log pdf at the nodes: no NaN or +inf, not −inf everywhere."""
        bad = np.flatnonzero(np.isnan(logpdf) | (logpdf == np.inf))
        if bad.size:
            j = int(bad[0])
            raise ValueError(
                f"prior returned {logpdf[j]} at node {j} ({self._describe_node(j)}); "
                f"{bad.size} of {logpdf.size} nodes are NaN or +inf: a log pdf must be finite "
                "or −inf (outside its support)"
            )
        if not np.any(np.isfinite(logpdf)):
            raise ValueError(
                "prior returned −inf (zero density) at every node: the grid lies outside its "
                "support"
            )

    def _describe_node(self, j: int) -> str:
        """'name=value, …' of node j (flat C-order index)."""
        nodes = self.nodes()
        return ", ".join(f"{k}={float(nodes[k][j]):.6g}" for k in self.names)

    def layout(self, cov_names: frozenset | set) -> NodeLayout:
        """How the bank lays this grid's nodes out as an (Mc, Mm) array, given the parameters
        `cov_names` that enter the covariance side (Φ, Γ, H, Ψ, P0).

        A product grid has one node axis per parameter: its covariance axes lead, its mean
        axes follow, Mc and Mm are the products of their sizes. An explicit list is one node
        axis that carries every parameter: on the covariance side (Mc, Mm) = (M, 1) when any
        of them enters the covariance, else (1, M). The bank reads the grid through the
        returned `NodeLayout` only, never through `product`.
        """
        return self._kind.layout(self, cov_names)

    def nodes(self) -> dict[str, jax.Array]:
        """All nodes as {name: (M,)} in C order of the axes."""
        return self._kind.nodes(self)

    def _prior(self, prior):
        M = self.num_nodes
        if prior is None:
            return jnp.full((M,), -math.log(M))
        if callable(prior):
            nodes = self.nodes()
            if isinstance(prior, eqx.Module):  # e.g. refine's: compiled once per structure
                logpdf = _prior_at_nodes(prior, self.fixed, nodes)
            else:  # a plain function may be new at every call: op by op, no compilation
                logpdf = _prior_values(prior, self.fixed, nodes)
            if logpdf.shape != (M,):
                raise ValueError(
                    f"prior must return a scalar log pdf, got shape {logpdf.shape[1:]}"
                )
            if not isinstance(logpdf, jax.core.Tracer):
                self._check_logpdf(np.asarray(logpdf))
            out = logpdf + jnp.asarray(self._kind.log_cell_volume(self))
            # Σ pdf × cell volume is a quadrature of the pdf over the cells: ≤ 1 for a
            # normalised pdf up to the end cells' error. Only a product grid of axes with ≥ 2
            # nodes has cells; elsewhere the weights are pdf values and carry its units.
            if self._kind.has_cells(self) and not isinstance(out, jax.core.Tracer):
                mass = float(np.exp(jax.scipy.special.logsumexp(np.asarray(out, dtype=float))))
                if not mass <= _MAX_PRIOR_MASS:
                    raise ValueError(
                        f"prior (a callable log pdf) puts mass Σ pdf × cell volume = {mass:.4g} "
                        f"on the grid, > {_MAX_PRIOR_MASS:g}: the pdf is not normalised (subtract "
                        "the log of its integral, or pass normalised log-weights), or the grid is "
                        "too coarse for the cell-volume quadrature"
                    )
            return out
        lp = jnp.asarray(prior, dtype=jnp.result_type(float))
        if lp.shape not in ((M,), self.shape):
            raise ValueError(
                f"prior log-weights must have shape ({M},) or {self.shape}, got {lp.shape}"
            )
        lp = lp.reshape(-1)
        if not isinstance(lp, jax.core.Tracer):
            if np.any(np.isnan(np.asarray(lp))) or np.any(np.asarray(lp) == np.inf):
                raise ValueError("prior log-weights must not be NaN or +inf")
            total = float(jax.scipy.special.logsumexp(lp))
            if not abs(total) < 1e-6:
                raise ValueError(
                    f"prior log-weights must normalise (logsumexp = 0), got logsumexp = {total:.3g}"
                )
        return lp


@dataclasses.dataclass(frozen=True)
class NodeLayout:
    """The (Mc, Mm) layout of a grid's nodes in the bank (static, hashable; `Hypothesis.layout`).

    `cov_axes` / `mean_axes`: indices (into the hypothesis' `names`) of the parameters that vary
    along the covariance side (rows, one Riccati recursion each) and the mean side (columns).
    The node array of the grid, shaped `node_shape` (the grid's shape), is transposed to
    `node_order` and reshaped: its first `n_cov` axes (in that order) make the rows, the rest
    the columns. `marginal_names`: the parameters with one node axis each (product grids),
    in the grid's axis order, for which marginal weights exist.
    """

    cov_axes: tuple
    mean_axes: tuple
    node_shape: tuple
    node_order: tuple
    n_cov: int
    marginal_names: tuple

    @property
    def _ordered_shape(self) -> tuple:
        return tuple(self.node_shape[a] for a in self.node_order)

    @property
    def Mc(self) -> int:
        return math.prod(self._ordered_shape[: self.n_cov])

    @property
    def Mm(self) -> int:
        return math.prod(self._ordered_shape[self.n_cov :])

    def to_layout(self, a):
        """An array over the nodes in grid (C) order, (M,) or `node_shape`, as (Mc, Mm)."""
        full = jnp.reshape(a, self.node_shape)
        return jnp.transpose(full, self.node_order).reshape(self.Mc, self.Mm)

    def to_grid_order(self, a):
        """An (Mc, Mm) node array back in grid (C) order, flattened to (M,)."""
        full = jnp.reshape(a, self._ordered_shape)
        return jnp.transpose(full, np.argsort(self.node_order)).reshape(-1)

    def marginals(self, mu) -> dict:
        """{name: (M_axis,)} marginal sums of (Mc, Mm) weights μ along each parameter's own
        axis, in layout order (empty for an explicit list: its parameters share one axis)."""
        if not self.marginal_names:
            return {}
        full = jnp.reshape(mu, self._ordered_shape)
        axes = range(len(self.node_order))
        return {
            self.marginal_names[axis]: jnp.sum(full, axis=tuple(j for j in axes if j != pos))
            for pos, axis in enumerate(self.node_order)
        }


# A normalised pdf puts ≤ 1 on the cells, plus the end cells' quadrature error (up to ≈ 2.5 for
# a log-uniform pdf on two nodes a decade apart).
_MAX_PRIOR_MASS = 3.0


def _check_domains(domains, raw, axis_values, fixed):
    """Refuse grid nodes and fixed values outside their components' domains (concrete only)."""
    tests = {">= 0": lambda v: v >= 0, "> 0": lambda v: v > 0}
    axes = [(f"grid axis {k!r}", k, v) for k, v in zip(raw, axis_values, strict=True)]
    fixeds = [(f"fixed value {k!r}", k, v) for k, v in fixed.items()]
    for label, name, vals in axes + fixeds:
        if name not in domains or isinstance(vals, jax.core.Tracer):
            continue
        arr = np.atleast_1d(np.asarray(vals, dtype=float))
        for domain, where in domains[name]:
            bad = np.flatnonzero(~tests[domain](arr))
            if bad.size:
                j = int(bad[0])
                at = f"node {arr[j]:.6g} at index {j}" if arr.size > 1 else f"{arr[j]:.6g}"
                count = f" ({bad.size} of {arr.size} nodes lie outside)" if arr.size > 1 else ""
                raise ValueError(
                    f"{label}: {at} is outside the domain of {where} ({name} {domain}){count}"
                )


def _check_duplicates(h: "Hypothesis"):
    """Refuse a θ that appears twice with prior weight at both (it would count twice)."""
    lp = h.log_prior
    if isinstance(lp, jax.core.Tracer) or any(
        isinstance(v, jax.core.Tracer) for v in h.axis_values
    ):
        return
    h._kind.check_duplicates(h, np.asarray(lp))


class _ProductAxes:
    """A product grid: one node axis per parameter, nodes in C order of the axes."""

    @staticmethod
    def shape(h: Hypothesis) -> tuple[int, ...]:
        return tuple(v.shape[0] for v in h.axis_values)

    @staticmethod
    def nodes(h: Hypothesis) -> dict[str, jax.Array]:
        mesh = jnp.meshgrid(*h.axis_values, indexing="ij")
        return {k: g.reshape(-1) for k, g in zip(h.names, mesh, strict=True)}

    @staticmethod
    def log_cell_volume(h: Hypothesis) -> np.ndarray:
        """(M,) log volume of each node's cell: the sum of its axes' log cell widths."""
        vols = [
            log_cell_volume(np.asarray(v), p) for v, p in zip(h.axis_values, h.periods, strict=True)
        ]
        return sum(
            np.reshape(lv, [-1 if i == a else 1 for i in range(len(vols))])
            for a, lv in enumerate(vols)
        ).reshape(-1)

    @staticmethod
    def has_cells(h: Hypothesis) -> bool:
        return min(h.shape) >= 2

    @staticmethod
    def check_duplicates(h: Hypothesis, lp: np.ndarray):
        for name, vals, period in zip(h.names, h.axis_values, h.periods, strict=True):
            x = np.asarray(vals, dtype=float)
            key = x if period is None else np.mod(x, period)
            order = np.argsort(key, kind="stable")
            same = np.flatnonzero(np.diff(key[order]) == 0)
            for s in same:
                i, j = sorted((int(order[s]), int(order[s + 1])))
                # a repeated axis value doubles a slice of nodes: refuse where a θ of the
                # slice has prior weight at both copies
                w = np.moveaxis(lp.reshape(h.shape), h.names.index(name), 0)
                if np.any(np.isfinite(w[i]) & np.isfinite(w[j])):
                    kind = f" (equal modulo the period {period:g})" if period is not None else ""
                    raise ValueError(
                        f"grid axis {name!r} repeats a node{kind}: {x[i]:.6g} at indices {i} and "
                        f"{j}; each θ must appear once (or the copy with prior weight 0)"
                    )

    @staticmethod
    def layout(h: Hypothesis, cov_names) -> NodeLayout:
        # covariance axes lead, mean axes follow; Mc, Mm are the products of their sizes
        cov = tuple(i for i, k in enumerate(h.names) if k in cov_names)
        mean = tuple(i for i, k in enumerate(h.names) if k not in cov_names)
        return NodeLayout(cov, mean, h.shape, cov + mean, len(cov), h.names)


class _NodeList:
    """An explicit node list: one node axis that carries every parameter."""

    @staticmethod
    def shape(h: Hypothesis) -> tuple[int, ...]:
        return (h.axis_values[0].shape[0],)

    @staticmethod
    def nodes(h: Hypothesis) -> dict[str, jax.Array]:
        return dict(zip(h.names, h.axis_values, strict=True))

    @staticmethod
    def log_cell_volume(h: Hypothesis) -> np.ndarray:
        return np.zeros(h.num_nodes)  # no cells: the pdf values are used as given

    @staticmethod
    def has_cells(h: Hypothesis) -> bool:
        return False

    @staticmethod
    def check_duplicates(h: Hypothesis, lp: np.ndarray):
        rows = np.stack(
            [
                np.asarray(v, dtype=float) if p is None else np.mod(np.asarray(v, dtype=float), p)
                for v, p in zip(h.axis_values, h.periods, strict=True)
            ],
            1,
        )
        live = np.flatnonzero(np.isfinite(lp))
        _, first, counts = np.unique(rows[live], axis=0, return_index=True, return_counts=True)
        if np.any(counts > 1):
            u = int(np.flatnonzero(counts > 1)[0])
            j = int(live[first[u]])
            copies = live[np.all(rows[live] == rows[j], axis=1)]
            raise ValueError(
                f"grid (an explicit Nodes list) repeats node {h._describe_node(j)} at indices "
                f"{[int(c) for c in copies]}; each θ must appear once (or the copies with prior "
                "weight 0)"
            )

    @staticmethod
    def layout(h: Hypothesis, cov_names) -> NodeLayout:
        # (M, 1) when any of its parameters enters the covariance side, else (1, M)
        on_cov = bool(set(h.names) & set(cov_names))
        every = tuple(range(len(h.names)))
        return NodeLayout(
            every if on_cov else (), () if on_cov else every, h.shape, (0,), int(on_cov), ()
        )


_PRODUCT_AXES, _NODE_LIST = _ProductAxes(), _NodeList()


def _used_by_model(model: AbstractModel, names, fixed) -> set[str]:
    """Grid names that any of the model's outputs depend on (empty if it cannot be traced)."""
    probe = {**fixed, **{k: jnp.zeros(()) for k in names}}
    t = jnp.zeros(())

    def everything(th, t):
        return (
            model.transition(th, t, t + 1),
            model.observation(th, t),
            model.chi(th, t),
            model.initial(th),
        )

    try:
        return dependent_params(everything, probe, t)
    except Exception:
        return set()


# --------------------------------------------------------------------------------------------
# Which parameters enter which part of the model (read off the jaxpr, conservatively)


def dependent_params(fn: Callable, theta: Mapping[str, Any], *args) -> set[str]:
    """Names of the θ entries that the outputs of `fn(theta, *args)` depend on.

    A walk over the traced program: an equation's outputs depend on everything its inputs
    depend on (conservative for control flow and nested calls), so the answer may include a
    parameter that cancels out but never misses one that matters.
    """
    names = list(theta)
    leaves = [jnp.asarray(theta[k]) for k in names]

    def flat_fn(leaves, *a):
        return fn(dict(zip(names, leaves, strict=True)), *a)

    jaxpr = jax.make_jaxpr(flat_fn)(leaves, *args).jaxpr
    dep: dict[Any, frozenset] = {}
    for v, k in zip(jaxpr.invars[: len(names)], names, strict=True):
        dep[v] = frozenset([k])
    empty = frozenset()
    for eqn in jaxpr.eqns:
        s = empty.union(*(dep.get(v, empty) for v in eqn.invars if not isinstance(v, Literal)))
        for o in eqn.outvars:
            dep[o] = s
    out = empty.union(*(dep.get(v, empty) for v in jaxpr.outvars if not isinstance(v, Literal)))
    return set(out)
