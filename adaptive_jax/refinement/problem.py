"""The objective of one hypothesis' refinement, log p(θ_c | Y) + const as a density of u (the
bank's log-likelihood marginalised over the mean nodes, the prior density and the Jacobian),
its forward-mode derivatives, and the prior densities: the one a grid's weights imply
(`_GridDensity`) and the quadrature prior of a refined grid (`_QuadraturePrior`)."""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._grid import Hypothesis
from .._grid import log_cell_volume as _log_cell_volume
from .._grid import outer_cell_edges as _cell_edges
from .._numerics import logsumexp
from ..bank import run_bank
from .transform import _from_u, _log_jac, _to_u, _transform_of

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
