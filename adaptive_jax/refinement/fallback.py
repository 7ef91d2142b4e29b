"""Local midpoint grids where no Laplace region exists: the traceable `LocalGrid` (static
shapes, re-laid on its own posterior moments) and the host-side `HostGrid` (cut to the bounding
box of the prior's support, moved until its mean and covariance settle)."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .laplace import _node_log_targets
from .options import LocalGrid
from .problem import _Problem
from .spec import _Spec


def _local_grid_traced(problem, spec: _Spec, c0, s0, counts, ys, ts, local: LocalGrid):
    """The honest fallback where no Laplace region exists (traceable, static shapes): a product
    midpoint grid in u of `counts[i]` cells per covariance axis over
    [m_i − w s_i, m_i + w s_i] ∩ [lo_i, hi_i] (w = `local.width`; the coarse grid's outer cell
    edges), re-laid `local.passes` times on the posterior mean m and SD s in u of the previous
    pass (one batched bank pass each; the first from c0, s0). A posterior pressed against the
    edge of the support is truncated there and resolved by the cells, never collapsed onto one node.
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
        a = jnp.maximum(m - local.width * sd, lo)
        b = jnp.minimum(m + local.width * sd, hi)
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

    # the passes in one loop, so the program holds one bank pass, not `passes` of them: each
    # pass lays the grid on the previous pass' moments (where it had a finite posterior)
    def one_pass(_, carry):
        m, sd = carry[:2]
        m_new, sd_new, f = moments(m, sd)
        return jnp.where(f, m_new, m), jnp.where(f, sd_new, sd), m, sd, m_new, sd_new, f

    m0 = jnp.clip(c0, lo, hi)
    init = (m0, s0, m0, s0, m0, s0, jnp.asarray(False))
    _, _, m, sd, m_last, sd_last, f = jax.lax.fori_loop(0, local.passes, one_pass, init)
    axes, w = lay(m, sd)
    logvol = [jnp.full((counts[i],), jnp.log(w[i]), dt) for i in range(d)]
    return axes, logvol, m_last, sd_last, f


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
