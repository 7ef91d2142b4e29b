"""The bank's static plan of each hypothesis: which parameters are covariance or mean axes,
which kernel runs it, and its traced numbers in the (Mc, Mm) node layout.

For each hypothesis the grid is split into covariance axes (parameters that enter Φ, Γ, H, Ψ or
P0, found from the traced program) and mean axes (parameters that enter only χ and x0). Nodes
are laid out as an (Mc, Mm) array: one Riccati recursion per covariance node, shared by its Mm
mean nodes (docs/fast_paths.md). Two kernels (`BankPath`) act on this layout:

- `BankPath.SHARED`: every node carries its own state mean; P, the gain and Λ are per
  covariance node.
- `BankPath.REGRESSION`: χ(θ, t) = B(t) g(θ) with B free of grid parameters (and x0 free of
  mean parameters); per covariance node the filter runs on the data and on each regressor
  column, and the exact log-likelihood of every mean node follows from running sums (de Jong's
  augmented filter, docs/fast_paths.md): log L = −½ (c + s00 − 2 gᵀ s0 + gᵀ S g).

`Structure.GENERAL` forces one covariance node per grid node (no sharing) with the shared
kernel: that is the per-node reference path every fast path is tested against.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from .._grid import Hypothesis, NodeLayout, dependent_params


class Structure(enum.StrEnum):
    """Which exact path the bank may take (the `structure=` option). A string enum: its
    members equal their values, so `structure="general"` and `Structure.GENERAL` are one.

    A Python enum, not an `eqx.Enumeration`: it is static structure (part of the compiled
    program's cache key, so it must be hashable), never a traced value.
    """

    AUTO = "auto"  # the fastest exact path: regression where χ is linear, else shared
    SHARED = "shared"  # covariance nodes shared by their mean nodes, no regression sums
    GENERAL = "general"  # one independent filter per grid node: the reference path (χ from
    # its linear form B(t) g(θ) where the model declares one, as on the shared path)

    @classmethod
    def of(cls, value: Structure | str) -> Structure:
        """`value` as a `Structure`; raises ValueError naming the argument otherwise."""
        if isinstance(value, cls):
            return value
        try:
            return cls(value)
        except (ValueError, TypeError):
            raise ValueError(
                f"structure must be 'auto', 'shared' or 'general', got {value!r}"
            ) from None


class BankPath(enum.StrEnum):
    """The kernel that runs one hypothesis' sub-bank (static, a string enum like `Structure`:
    `plan.kind == "regression"` reads as it did when kinds were strings)."""

    SHARED = "shared"  # every node carries its own state mean
    REGRESSION = "regression"  # data and regressor columns per covariance node, running sums


class Plan(eqx.Module):
    """What the bank does with one hypothesis: everything here is static structure."""

    kind: BankPath = eqx.field(static=True)
    linear: bool = eqx.field(static=True)  # χ = B(t) g(θ) with B free of grid parameters
    names: tuple = eqx.field(static=True)  # grid parameter names, in the hypothesis' order
    periods: tuple = eqx.field(static=True)
    layout: NodeLayout = eqx.field(static=True)
    n: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    p: int = eqx.field(static=True)
    label: str = eqx.field(static=True)

    @property
    def cov_axes(self) -> tuple:
        """Indices (into `names`) of the covariance-side parameters."""
        return self.layout.cov_axes

    @property
    def mean_axes(self) -> tuple:
        """Indices (into `names`) of the mean-side parameters."""
        return self.layout.mean_axes

    @property
    def Mc(self) -> int:
        return self.layout.Mc

    @property
    def Mm(self) -> int:
        return self.layout.Mm

    @property
    def regression(self) -> bool:
        return self.kind is BankPath.REGRESSION


class NodeArrays(eqx.Module):
    """Traced numbers of one hypothesis in the (Mc, Mm) layout."""

    model: Any
    fixed: dict
    cov_theta: dict  # name -> (Mc,)
    mean_theta: dict  # name -> (Mm,)
    log_prior: Array  # (Mc, Mm)
    node_values: tuple  # per grid name: (Mc, Mm)
    node_trig: tuple  # per grid name: (sin, cos) of the node angle for circular axes, else None
    G: Array  # (p, Mc, Mm) regression coefficients (p = 0 on the shared path)


def theta_at(arrs: NodeArrays, c_theta, m_theta) -> dict:
    """θ of one node: the fixed values, a covariance node's and a mean node's parameters."""
    return {**arrs.fixed, **c_theta, **m_theta}


def theta_any(arrs: NodeArrays) -> dict:
    """θ of the first node (for quantities that do not depend on the grid parameters)."""
    c0 = {k: v[0] for k, v in arrs.cov_theta.items()}
    m0 = {k: v[0] for k, v in arrs.mean_theta.items()}
    return theta_at(arrs, c0, m0)


_ANALYSIS_CACHE: dict = {}


def _analyse(h: Hypothesis, structure: Structure, dtype):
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
    if lin is not None:
        # χ = B(t) g(θ) with B free of grid parameters: per node only g varies (every path,
        # the per-node one included: p multiply-adds per node instead of the model's χ)
        linear = not (dependent_params(lambda th, t: lin[0](th, t), probe, t) & set(names))
    if structure is Structure.AUTO and linear:
        x0_deps = dependent_params(lambda th: model.initial(th)[0], probe) & set(names)
        regression = not (x0_deps - cov_names) and bool(set(names) - cov_names)
    p = jax.eval_shape(lambda th: lin[0](th, t), probe).shape[1] if linear else 0
    out = (frozenset(cov_names), linear, regression, dims, p)
    try:
        _ANALYSIS_CACHE[key] = out
    except TypeError:  # unhashable static field: no caching
        pass
    return out


def make_plans(hyps: Sequence[Hypothesis], structure: Structure | str, dtype) -> list[Plan]:
    """The plans of a list of hypotheses (each must be a Hypothesis, labels distinct).

    structure: a `Structure` or its value ("auto", "shared", "general"); dtype: the record's
    floating dtype (the model is traced in it). Raises ValueError naming the bad argument.
    """
    structure = Structure.of(structure)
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


def _make_plan(h: Hypothesis, index: int, structure: Structure, dtype) -> Plan:
    """The plan of one hypothesis (axes split, path, sizes) without its arrays."""
    cov_names, linear, regression, dims, p = _analyse(h, structure, dtype)
    if structure is Structure.GENERAL:  # one covariance node per grid node
        cov_names = frozenset(h.names)
    return Plan(
        kind=BankPath.REGRESSION if regression else BankPath.SHARED,
        linear=linear,
        names=h.names,
        periods=h.periods,
        layout=h.layout(cov_names),
        n=dims["n"],
        m=dims["m"],
        p=p,
        label=h.name if h.name is not None else f"h{index}",
    )


def without_pdf(h: Hypothesis) -> Hypothesis:
    """h without its prior density callable (the bank needs only the weights; a new callable
    must not recompile what is compiled per hypothesis structure)."""
    if getattr(h, "prior_pdf", None) is None:
        return h
    return eqx.tree_at(lambda x: x.prior_pdf, h, None)


def node_arrays(h: Hypothesis, plan: Plan, dtype) -> NodeArrays:
    """The traced numbers of hypothesis `h` in its plan's (Mc, Mm) layout."""
    fixed = {k: jnp.asarray(v, dtype) for k, v in h.fixed.items()}
    names = plan.names
    layout = plan.layout
    nodes = h.nodes()
    full = [layout.to_layout(jnp.asarray(nodes[k], dtype)) for k in names]
    lp = layout.to_layout(h.log_prior)
    cov_theta = {names[i]: full[i][:, 0] for i in plan.cov_axes}
    mean_theta = {names[i]: full[i][0, :] for i in plan.mean_axes}
    trig = tuple(
        None
        if period is None
        else (jnp.sin(v * (2 * math.pi / period)), jnp.cos(v * (2 * math.pi / period)))
        for v, period in zip(full, plan.periods, strict=True)
    )
    arrs = NodeArrays(
        h.model, fixed, cov_theta, mean_theta, lp.astype(dtype), tuple(full), trig, jnp.zeros(())
    )
    if plan.linear:
        coef = h.model.linear_chi()[1]
        G = over_nodes(arrs, lambda th: coef(th).astype(dtype))
    else:
        G = jnp.zeros((0, plan.Mc, plan.Mm), dtype)
    return eqx.tree_at(lambda a: a.G, arrs, G)


def over_nodes(arrs: NodeArrays, fn):
    """Evaluate fn(θ) over all nodes; outputs gain trailing (Mc, Mm) axes (batch-last)."""

    def over_mean(c_theta):
        return _vmap_dict(lambda m: fn(theta_at(arrs, c_theta, m)), arrs.mean_theta)

    return _vmap_dict(over_mean, arrs.cov_theta, leading=1)


def over_cov(arrs: NodeArrays, fn):
    """Evaluate fn(θ) over the Mc covariance nodes (mean parameters at their first node);
    outputs gain a trailing Mc axis."""
    m0 = {k: v[0] for k, v in arrs.mean_theta.items()}
    return _vmap_dict(lambda c: fn(theta_at(arrs, c, m0)), arrs.cov_theta)


def _vmap_dict(fn, theta: dict, leading: int = 0):
    """vmap over a dict of (M,) arrays, the new axis placed before the last `leading` axes of
    each output (batch-last); an empty dict is one node."""
    if not theta:
        return jax.tree.map(lambda a: jnp.expand_dims(a, a.ndim - leading), fn({}))
    out = jax.eval_shape(fn, jax.tree.map(lambda v: v[0], theta))
    axes = jax.tree.map(lambda o: o.ndim - leading, out)
    return jax.vmap(fn, out_axes=axes)(theta)


def to_grid_order(plan: Plan, a) -> Array:
    """(Mc, Mm) node array back to the hypothesis' own node order, flattened to (M,)."""
    return plan.layout.to_grid_order(a)
