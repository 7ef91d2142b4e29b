"""The traceable refinement `refine_in_jit`: static shapes, every failure a `RefineResult` code,
the fallback selected with `jnp.where`; it runs under `jax.jit`, `jax.vmap` and `monte_carlo`."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._grid import Hypothesis, Nodes
from .._numerics import logsumexp
from ..bank import make_plans, record_dtype
from .fallback import _local_grid_traced
from .laplace import _counts, _pad, _with_outer_cells
from .options import HostGrid, LocalGrid, RefineOptions, check_options, per_name
from .problem import _derivatives
from .result import RefinedHypothesis, Refinement, RefineResult, _result_names
from .solver import LatticeNewton, _minimise, _minimise_lattice, _poly_design, _poly_hessian
from .spec import _Options, _prepare, _Spec
from .transform import _from_u, _log_jac


def _local_max_mask(lp, periodic):
    """Strict local maxima over the full 3^d neighbourhood (jnp; edges compare inward only)."""
    d = lp.ndim
    is_max = jnp.ones(lp.shape, bool)
    for shift in np.ndindex(*(3,) * d):
        off = tuple(s - 1 for s in shift)
        if not any(off):
            continue
        nb = lp
        valid = np.ones(lp.shape, bool)
        for ax, o in enumerate(off):
            if o == 0:
                continue
            nb = jnp.roll(nb, -o, axis=ax)
            if not periodic[ax]:
                v = np.ones(lp.shape[ax], bool)
                if o > 0:
                    v[-o:] = False
                else:
                    v[:-o] = False
                valid &= v.reshape([-1 if i == ax else 1 for i in range(d)])
        is_max = is_max & (jnp.asarray(~valid) | (lp > nb))
    return is_max & jnp.isfinite(lp)


def _at_most_once(need, fn, *args):
    """fn(*args) where `need`, else zeros shaped as its output, without computing fn where
    nothing needs it: a loop of at most one pass rather than a `lax.cond`, because under
    `jax.vmap` over records a cond computes its branch for every record, while a loop runs
    while any record needs it (none: fn costs nothing). The body reads its inputs through the
    loop's flag: a body independent of the carry would be hoisted out of the loop by XLA
    (loop-invariant code motion) and always run."""
    unused = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(fn, *args))

    def once(carry):
        done = carry[0]
        through = jax.tree.map(lambda a: jnp.where(done, jnp.zeros_like(a), a), args)
        return jnp.asarray(True), fn(*through)

    return jax.lax.while_loop(lambda c: need & ~c[0], once, (jnp.asarray(False), unused))[1]


def _coarse_fit(spec: _Spec, logp, best, start, scale):
    """The start of `RefineOptions.coarse_start`: a quadratic fitted (least squares) to the
    coarse log-density in u (logp, (Mc,)) over the 3^d neighbourhood of the best node; its mode
    and the whitening of its curvature (u = mode + A z, z in posterior SDs) where the curvature
    is positive definite, the mode within one coarse step of the best node and (d ≥ 2) the
    quadratic within half a nat of every point, else the given (start, scale). Product grids,
    3 or more nodes per axis, no periodic axis; else unchanged."""
    csize = spec.csize
    if not spec.product or any(spec.periodic) or min(csize) < 3:
        return start, scale
    d = len(csize)
    idx = jnp.stack(jnp.unravel_index(best, csize))
    offs = np.stack(np.meshgrid(*([np.arange(-1, 2)] * d), indexing="ij"), -1).reshape(-1, d)
    lim = jnp.asarray(np.asarray(csize) - 1)
    nb = jnp.clip(idx[None, :] + jnp.asarray(offs), 0, lim[None, :])
    inside = jnp.all((idx >= 1) & (idx <= lim - 1))
    flat = jnp.ravel_multi_index(tuple(nb.T), csize, mode="clip")
    du = spec.coarse_u[flat] - start[None, :]  # (3^d, d)
    f = logp[flat] - logp[best]
    X, pairs = _poly_design(du, cubic=False)
    f0 = jnp.where(jnp.isfinite(f), f, 0.0)
    beta = jnp.linalg.lstsq(X, f0)[0]
    g = beta[1 : d + 1]
    N = -_poly_hessian(beta, d, pairs)  # the fitted precision (negative Hessian of log p)
    eye = jnp.eye(d, dtype=du.dtype)
    # d ≥ 2: 3^d points for (d + 1)(d + 2)/2 coefficients; a quadratic that misses them by
    # more than half a nat is no model of the posterior there (d = 1: exact through 3 points)
    fits = jnp.max(jnp.abs(X @ beta - f0)) <= 0.5
    ok = inside & fits & jnp.all(jnp.isfinite(f)) & jnp.all(jnp.isfinite(N))
    eig = jnp.linalg.eigvalsh(jnp.where(ok, N, eye))
    ok = ok & (eig[0] > 0)
    N = jnp.where(ok, N, eye)
    step = jnp.linalg.solve(N, g)
    ok = ok & jnp.all(jnp.abs(step) <= spec.spacing)
    L = jnp.linalg.cholesky(N)
    A = jax.scipy.linalg.solve_triangular(L, eye, lower=True).T  # Aᵀ N A = I
    return jnp.where(ok, start + step, start), jnp.where(ok, A, scale)


def _fit_traced(problem, u0, scale, ys, ts, opts: _Options, stop=False):
    """One optimisation from u0 (traceable): the lattice solver (first lattice u0 + scale·h·k,
    scale (d, d); `stop` True skips its steps), or another minimiser on forward-mode
    gradients whitened by the autodiff Hessian at the start."""
    if opts.lattice:
        out = _minimise_lattice(problem, u0, scale, ys, ts, opts.solver, opts.max_steps, stop)
        if opts.exact_hessian:
            _, g, H = _derivatives(problem, out["u"], ys, ts)
            out = {**out, "grad": g, "hessian": H}
        return out
    v0, _, H0 = _derivatives(problem, u0, ys, ts)
    ok = jnp.all(jnp.isfinite(H0)) & jnp.isfinite(v0)
    w, V = jnp.linalg.eigh(jnp.where(ok, H0, jnp.eye(u0.shape[0], dtype=u0.dtype)))
    w = jnp.abs(w)
    w = jnp.maximum(w, 1e-8 * jnp.max(w) + 1e-300)
    A = jnp.where(ok, V / jnp.sqrt(w)[None, :], scale)
    g0 = jnp.where(jnp.isfinite(v0), -v0, 0.0)
    u, code, steps = _minimise(problem, u0, A, g0, ys, ts, opts.solver, opts.max_steps)
    v, g, H = _derivatives(problem, u, ys, ts)
    return dict(
        u=u, value=-v, grad=g, hessian=H, code=code, steps=steps,
        decrement=jnp.asarray(jnp.nan, u.dtype), boundary=jnp.asarray(False),
    )  # fmt: skip


def _refine_traced(spec: _Spec, ys, ts, coarse_lw, opts: _Options):
    """Refine one hypothesis inside jit: (combined hypothesis, RefinedHypothesis). The combined
    hypothesis has the refined nodes where the refinement succeeded and the coarse grid
    elsewhere, in one layout of static shape (padded with zero-weight copies of a node)."""
    h, problem = spec.h, spec.problem
    cov_names, kinds = problem.cov_names, problem.kinds
    d = len(cov_names)
    dtype = spec.coarse_u.dtype
    U0 = spec.coarse_u

    # 1. coarse posterior over the covariance nodes: start, local maxima, edge
    if coarse_lw is None:
        lt = jax.vmap(lambda u: problem.log_target(u, ys, ts))(U0)
        cov_lp = lt + spec.coarse_u_logvol
    elif spec.product:
        full = jnp.transpose(
            jnp.reshape(coarse_lw, h.shape), spec.cov_axes + spec.mean_axes
        ).reshape(spec.csize + (-1,))
        cov_lp = jax.scipy.special.logsumexp(full, axis=-1).reshape(-1)
    else:
        cov_lp = jnp.asarray(coarse_lw, dtype)
    cov_lp = jnp.where(jnp.isfinite(cov_lp), cov_lp, -jnp.inf)
    best = jnp.argmax(cov_lp)
    top = cov_lp[best]
    rel = jnp.exp(cov_lp - top)
    if spec.product:
        mask = _local_max_mask(cov_lp.reshape(spec.csize), spec.periodic).reshape(-1)
        idx = jnp.unravel_index(best, spec.csize)
        at_edge = jnp.asarray(False)
        for j, n in enumerate(spec.csize):
            if not spec.periodic[j] and n > 1:
                at_edge = at_edge | (idx[j] == 0) | (idx[j] == n - 1)
    else:
        mask = jnp.arange(cov_lp.shape[0]) == best
        at_edge = jnp.asarray(False)
    mask = mask & (rel >= opts.mode_threshold)
    num_modes = jnp.sum(mask)
    Q = min(8, cov_lp.shape[0])
    order = jnp.argsort(-jnp.where(mask, cov_lp, -jnp.inf))[:Q]
    mode_u = U0[order]
    mode_weight = jnp.where(mask[order], rel[order], 0.0)
    start, scale = U0[best], jnp.diag(spec.spacing)
    if opts.coarse_start:
        start, scale = _coarse_fit(spec, cov_lp - spec.coarse_u_logvol, best, start, scale)
    # `RefineOptions.edge_fallback`: no solve (without it the program is unchanged)
    skip = at_edge if opts.edge_fallback else False

    # 2. optimise in u (from the best node; from the next maxima too where there are several)
    fit = _fit_traced(problem, start, scale, ys, ts, opts, stop=skip)
    distinct = jnp.asarray(False)
    if opts.max_starts > 1 and cov_lp.shape[0] > 1:
        extra = jnp.where(jnp.arange(cov_lp.shape[0]) == best, -jnp.inf, cov_lp)
        extra = jnp.where(mask, extra, -jnp.inf)
        n_extra = min(opts.max_starts - 1, cov_lp.shape[0] - 1)
        eidx = jnp.argsort(-extra)[:n_extra]
        evalid = jnp.isfinite(extra[eidx])

        def others(starts, u_fit, H0):
            fits = jax.vmap(
                lambda u0: _fit_traced(problem, u0, jnp.diag(spec.spacing), ys, ts, opts)
            )(starts)
            du = fits["u"] - u_fit[None, :]
            md = jnp.einsum("si,ij,sj->s", du, H0, du)
            same = jnp.isfinite(md) & (jnp.abs(md) < 0.01)
            same = same & jnp.all(jnp.isfinite(H0)) & jnp.all(jnp.isfinite(u_fit))
            return jnp.any(evalid & ~same)

        distinct = _at_most_once(num_modes > 1, others, U0[eidx], fit["u"], fit["hessian"])
    multimodal = (num_modes > 1) & distinct

    u, H, grad = fit["u"], fit["hessian"], fit["grad"]
    H = 0.5 * (H + H.T)
    finite = jnp.all(jnp.isfinite(u)) & jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(grad))
    eye = jnp.eye(d, dtype=dtype)

    def is_pd(H):
        ok = jnp.all(jnp.isfinite(H))
        eig = jnp.linalg.eigvalsh(jnp.where(ok, H, eye))
        return ok & (eig[0] > 1e-8 * jnp.maximum(jnp.abs(eig[-1]), 1.0))

    pd = is_pd(H)
    exact = jnp.asarray(opts.exact_hessian or not opts.lattice)
    if opts.retry_autodiff:
        # a lattice fit with points outside the support can leave a direction unfitted
        def retry(_):
            _, g2, H2 = _derivatives(problem, u, ys, ts)
            H2 = 0.5 * (H2 + H2.T)
            use = is_pd(H2) & jnp.all(jnp.isfinite(g2))
            return jnp.where(use, H2, H), jnp.where(use, g2, grad), use

        H, grad, used = jax.lax.cond(
            finite & ~pd, retry, lambda _: (H, grad, jnp.asarray(False)), None
        )
        pd = pd | used
        exact = exact | used
    H_safe = jnp.where(pd, H, eye)
    C = jnp.linalg.inv(H_safe)
    C = 0.5 * (C + C.T)
    dec_exact = jnp.sqrt(jnp.maximum(grad @ C @ grad, 0.0))
    dec = jnp.where(exact, dec_exact, fit["decrement"]) if opts.lattice else dec_exact
    ok_code = fit["code"] == _result_names().index("successful")
    converged = ok_code & (dec <= opts.newton_tol)
    too_wide = jnp.asarray(False)
    for i, a in enumerate(spec.cov_axes):
        if kinds[i] == "angle":
            too_wide = too_wide | (2 * opts.rule.width * jnp.sqrt(C[i, i]) > h.periods[a])

    # 3. refined nodes in u and their log quadrature weights in u
    rules = [opts.rule.nodes(c) for c in (opts.inner or opts.counts)]
    if opts.rotated:
        wv, V = jnp.linalg.eigh(C)
        wv = jnp.maximum(wv, 0.0)
        L = V * jnp.sqrt(wv)[None, :]
        Z = np.stack(np.meshgrid(*[r[0] for r in rules], indexing="ij"), -1).reshape(-1, d)
        logq_z = sum(
            np.meshgrid(*[r[1] for r in rules], indexing="ij")[i].reshape(-1) for i in range(d)
        )
        logq = jnp.asarray(logq_z, dtype) + jnp.sum(jnp.log(jnp.sqrt(wv)))
        U = u[None, :] + jnp.asarray(Z, dtype) @ L.T
        axes_u = None
    else:
        sd_u = jnp.sqrt(jnp.maximum(jnp.diag(C), 0.0))
        axes_u, logq_axes = [], []
        for i in range(d):
            z, lq = rules[i]
            ax = u[i] + sd_u[i] * jnp.asarray(z, dtype)
            lq = jnp.asarray(lq, dtype) + jnp.log(sd_u[i])
            if opts.outer and opts.outer[i] and kinds[i] != "angle":
                h_in = sd_u[i] * (2 * opts.rule.width / max(len(z) - 1, 1))
                ax, lq = _with_outer_cells(ax, lq, h_in, spec.u_edges[i], opts.outer[i])
            axes_u.append(ax)
            logq_axes.append(lq)
        U = jnp.stack([m.reshape(-1) for m in jnp.meshgrid(*axes_u, indexing="ij")], -1)
        logq = sum(m.reshape(-1) for m in jnp.meshgrid(*logq_axes, indexing="ij"))
    logs = [i for i, k in enumerate(kinds) if k == "log"]
    overflow = ~jnp.all(jnp.isfinite(U))
    if logs:
        overflow = overflow | (jnp.max(jnp.abs(U[:, logs])) > 700)
    U = jnp.where(overflow | ~pd, jnp.broadcast_to(u, U.shape), U)
    U = jnp.where(jnp.isfinite(U), U, 0.0)
    logjac = _log_jac(kinds, U.T) if logs else jnp.zeros(U.shape[0], dtype)
    th_c = {n: _from_u(k, U[:, i]) for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))}

    # node weights: prior pdf × quadrature weight × |dθ/du| (× the mean nodes' cell volumes)
    def pdf_at(tc):
        def one(tm):
            return jnp.asarray(problem.log_pdf({**problem.fixed, **tc, **tm}), dtype)

        if spec.mean_theta:
            return jax.vmap(one)(spec.mean_theta)
        return one({})[None]

    lp = jax.vmap(pdf_at)(th_c) + (logq + logjac)[:, None] + spec.mean_logvol[None, :]
    any_in = jnp.any(jnp.isfinite(lp))
    all_in = jnp.all(jnp.isfinite(lp) | ~jnp.isfinite(logq)[:, None])  # −inf cells: unused

    R = RefineResult
    result = R.successful
    result = R.where(~any_in, R.outside_support, result)
    result = R.where(overflow, R.too_wide, result)
    result = R.where(too_wide, R.too_wide, result)
    result = R.where(~converged, R.not_converged, result)
    result = R.where(~pd, R.hessian_not_pd, result)
    result = R.where(~finite, R.nonfinite, result)
    if opts.lattice:
        result = R.where(fit["boundary"] | skip, R.at_boundary, result)
    result = R.where(multimodal, R.multimodal, result)
    ok = result == R.successful

    node_values = tuple(
        _from_u(k, axes_u[i]) if axes_u is not None else th_c[n]
        for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))
    )
    node_log_weights = lp

    # 3b. no Laplace region (but one optimum): the local grid over the posterior's support
    local = jnp.asarray(False)
    lost = jnp.asarray(jnp.nan, dtype)
    loc_m = loc_s = jnp.full((d,), jnp.nan, dtype)
    if opts.local is not None:
        c0 = jnp.where(jnp.all(jnp.isfinite(u)), u, start)
        Hd = jnp.diag(H)
        s0 = jnp.where(jnp.isfinite(Hd) & (Hd > 0), 1.0 / jnp.sqrt(jnp.abs(Hd)), spec.spacing)
        s0 = jnp.clip(s0, 0.25 * spec.spacing, spec.u_edges[:, 1] - spec.u_edges[:, 0])
        # with outer cells on an axis (`Regular(outer_nodes=...)`) the local grid lays its
        # inner cells on the record's posterior and adds the same graded cells out to the
        # coarse range as the Laplace nodes: the earlier saved steps' wider posteriors (and
        # with them the evidence) are not cut to the final posterior's region
        outer = opts.outer or (0,) * d
        counts = tuple(c - 2 * o for c, o in zip(opts.counts, outer, strict=True))
        # also where the support's edge cuts off more than 1e-3 of the Laplace Gaussian's mass
        # on the refined nodes: the posterior is truncated there, not Gaussian
        du = U - u[None, :]
        lg = logq - 0.5 * jnp.einsum("ni,ij,nj->n", du, H_safe, du)
        lg = jnp.where(jnp.isfinite(lg), lg, -jnp.inf)
        out = ~jnp.all(jnp.isfinite(lp), axis=1)
        top = jnp.max(jnp.where(jnp.isfinite(lg), lg, 0.0))
        mass = jnp.exp(lg - top)
        lost = jnp.sum(jnp.where(out, mass, 0.0)) / jnp.maximum(jnp.sum(mass), 1e-300)
        need = (~ok & ~(result == R.multimodal)) | (ok & (lost > 1e-3))

        def grid(c0, s0):
            return _local_grid_traced(problem, spec, c0, s0, counts, ys, ts, opts.local)

        axes_l, lv_l, loc_m, loc_s, fin_l = _at_most_once(need, grid, c0, s0)
        if any(outer):
            ext = [
                _with_outer_cells(a, lv, jnp.exp(lv[0]), spec.u_edges[i], outer[i])
                if outer[i]
                else (a, lv)
                for i, (a, lv) in enumerate(zip(axes_l, lv_l, strict=True))
            ]
            axes_l, lv_l = [e[0] for e in ext], [e[1] for e in ext]
        U_l = jnp.stack([g.reshape(-1) for g in jnp.meshgrid(*axes_l, indexing="ij")], -1)
        lq_l = sum(g.reshape(-1) for g in jnp.meshgrid(*lv_l, indexing="ij"))
        lj_l = _log_jac(kinds, U_l.T) if logs else jnp.zeros(U_l.shape[0], dtype)
        th_l = {
            n: _from_u(k, U_l[:, i]) for i, (n, k) in enumerate(zip(cov_names, kinds, strict=True))
        }
        lp_l = jax.vmap(pdf_at)(th_l) + (lq_l + lj_l)[:, None] + spec.mean_logvol[None, :]
        local = need & fin_l & jnp.any(jnp.isfinite(lp_l))
        th_c = {n: jnp.where(local, th_l[n], th_c[n]) for n in cov_names}
        lp = jnp.where(local, lp_l, lp)
        if axes_u is not None:
            axes_u = [jnp.where(local, a_l, a) for a_l, a in zip(axes_l, axes_u, strict=True)]
        loc_m = jnp.where(local, loc_m, jnp.nan)
        loc_s = jnp.where(local, loc_s, jnp.nan)

    combined = _combine(spec, ok | local, th_c, axes_u, lp, opts)
    outcome = RefinedHypothesis(
        result=result,
        map_u=u,
        hessian_u=H,
        laplace_cov_u=jnp.where(pd, C, jnp.nan),
        grad_u=grad,
        log_target=fit["value"],
        decrement=dec,
        hessian_pd=pd,
        optimiser_result=fit["code"],
        steps=fit["steps"],
        start_u=start,
        at_edge=at_edge,
        num_modes=num_modes,
        mode_u=mode_u,
        mode_weight=mode_weight,
        distinct_optima=distinct,
        all_in_support=all_in,
        local_grid=local,
        laplace_mass_outside=lost,
        local_mean_u=loc_m,
        local_sd_u=loc_s,
        node_values=node_values,
        node_log_weights=node_log_weights,
        name=spec.label,
        cov_names=cov_names,
        kinds=kinds,
    )
    return combined, outcome


def _placeholder(w):
    """Normalised log-weights with w's zeros (−inf) for building the combined hypothesis: its
    padding copies a node, which `Hypothesis` accepts only with prior weight 0; the node
    weights w themselves (a quadrature, not normalised) are set afterwards."""
    p = jnp.where(jnp.isfinite(w), 0.0, -jnp.inf)
    return jnp.where(jnp.any(jnp.isfinite(w)), p - logsumexp(p), -math.log(w.shape[0]))


def _combine(spec: _Spec, ok, th_c, axes_u, lp, opts: _Options) -> Hypothesis:
    """One hypothesis holding the refined nodes where `ok`, else the coarse grid: both laid
    out in the same padded shape (padding = copies of the last node with log-weight −inf)."""
    h, problem = spec.h, spec.problem
    cov_names, kinds, names = problem.cov_names, problem.kinds, h.names
    circ = {names[a]: h.periods[a] for a in spec.mean_axes if h.periods[a] is not None}
    coarse_lp = jnp.asarray(h.log_prior, lp.dtype)
    if spec.product and axes_u is not None:
        # product layout: per covariance axis max(refined, coarse) nodes
        sizes = [max(c, h.shape[a]) for c, a in zip(opts.counts, spec.cov_axes, strict=True)]
        grid = {}
        for i, (n, k, a) in enumerate(zip(cov_names, kinds, spec.cov_axes, strict=True)):
            ref = _pad(_from_u(k, axes_u[i]), sizes[i])
            crs = _pad(jnp.asarray(h.axis_values[a], ref.dtype), sizes[i])
            grid[n] = jnp.where(ok, ref, crs)
        mshape = tuple(h.shape[a] for a in spec.mean_axes)
        w_ref = lp.reshape(tuple(opts.counts) + mshape)
        w_crs = jnp.transpose(coarse_lp.reshape(h.shape), spec.cov_axes + spec.mean_axes).reshape(
            tuple(h.shape[a] for a in spec.cov_axes) + mshape
        )
        for i, s in enumerate(sizes):
            w_ref = _pad(w_ref, s, axis=i, fill=-jnp.inf)
            w_crs = _pad(w_crs, s, axis=i, fill=-jnp.inf)
        w = jnp.where(ok, w_ref, w_crs)
        order = spec.cov_axes + spec.mean_axes
        w = jnp.transpose(w, np.argsort(order)).reshape(-1)
        full = {}
        for a, n in enumerate(names):
            full[n] = grid[n] if n in grid else h.axis_values[a]
        new = Hypothesis(
            h.model, full, prior=_placeholder(w), name=h.name, fixed=dict(h.fixed), circular=circ
        )
    else:
        # list layout over the covariance parameters (no mean axes here)
        n_ref = lp.shape[0]
        n_crs = h.num_nodes
        size = max(n_ref, n_crs)
        coarse_nodes = h.nodes()
        vals = {}
        for n in cov_names:
            ref = _pad(th_c[n], size)
            crs = _pad(jnp.asarray(coarse_nodes[n], ref.dtype), size)
            vals[n] = jnp.where(ok, ref, crs)
        w = jnp.where(ok, _pad(lp[:, 0], size, fill=-jnp.inf), _pad(coarse_lp, size, fill=-jnp.inf))
        new = Hypothesis(
            h.model, Nodes(vals), prior=_placeholder(w), name=h.name, fixed=dict(h.fixed),
            circular=circ,
        )  # fmt: skip
    new = eqx.tree_at(lambda x: x.log_prior, new, w)
    return eqx.tree_at(lambda x: x.prior_pdf, new, problem.log_pdf, is_leaf=lambda x: x is None)


def _options(h, spec: _Spec, options: RefineOptions, host: bool = False) -> _Options:
    """The static options of one hypothesis' refinement (per-axis counts resolved).
    `host`: the host-side `refine`, whose `HostGrid` fallback retries a non-PD lattice Hessian
    with the autodiff one; the traced path takes `LocalGrid` (or keeps the coarse grid)."""
    cov_names = spec.problem.cov_names
    rule = options.rule
    inner = tuple(_counts(per_name(rule.num_nodes), cov_names))
    outer = _outer_counts(rule.outer(), cov_names, spec.problem.kinds)
    solver = options.with_solver(len(cov_names))
    lattice = isinstance(solver, LatticeNewton)
    if lattice and len(cov_names) > 6:
        raise ValueError(
            f"LatticeNewton handles up to 6 covariance parameters, {h.name} has "
            f"{len(cov_names)}: pass RefineOptions(solver=optx.BFGS(...))"
        )
    fb = options.fallback
    rotated = rule.rotate and len(cov_names) >= 2 and not spec.mean_axes and not any(outer)
    return _Options(
        counts=tuple(c + 2 * o for c, o in zip(inner, outer, strict=True)),
        rule=rule,
        rotated=bool(rotated),
        solver=solver,
        lattice=lattice,
        max_steps=int(options.max_steps),
        newton_tol=float(options.newton_tol),
        mode_threshold=float(options.mode_threshold),
        max_starts=int(options.max_starts),
        exact_hessian=bool(options.exact_hessian),
        retry_autodiff=bool(host and isinstance(fb, HostGrid) and lattice),
        inner=inner,
        outer=outer,
        local=fb
        if not host and isinstance(fb, LocalGrid) and "angle" not in spec.problem.kinds
        else None,
        coarse_start=bool(options.coarse_start and lattice),
        edge_fallback=bool(options.edge_fallback and lattice),
    )


def _outer_counts(outer_nodes, cov_names, kinds) -> tuple:
    """Per covariance axis the outer cells per side (0 on an angle axis: it has no range)."""
    if isinstance(outer_nodes, dict):  # as num_nodes: entries for other hypotheses' axes pass
        counts = [outer_nodes.get(n, 0) for n in cov_names]
    else:
        counts = [outer_nodes] * len(cov_names)
    for c in counts:
        if isinstance(c, bool) or int(c) != c or c < 0:
            raise ValueError(f"outer_nodes must be integers >= 0, got {outer_nodes!r}")
    return tuple(0 if k == "angle" else int(c) for c, k in zip(counts, kinds, strict=True))


_refine_jit = eqx.filter_jit(_refine_traced)


def refine_in_jit(
    hypotheses: Sequence[Hypothesis] | Hypothesis,
    ys: Float[Array, "T m"] | Float[Array, " T"],
    ts: Float[Array, " T"],
    options: RefineOptions | None = None,
    *,
    priors: Sequence[Callable | None] | None = None,
    structure: str = "auto",
    coarse: Sequence | None = None,
    **old,
) -> tuple[list[Hypothesis], Refinement]:
    """The traceable refinement: static shapes, for `jax.jit`, `jax.vmap` over records and
    `monte_carlo`.

    Per hypothesis: the coarse posterior over the covariance nodes (one batched pass), the
    minimisation of −log p(θ_c | Y) in u by `options.solver` inside optimistix' own loop (at
    most `options.max_steps` steps; from the `options.max_starts − 1` next coarse local maxima
    too, where there are several), the Laplace covariance C = (−∇²_u log p)⁻¹, and the refined
    nodes of `options.rule` per covariance axis (u = u* + L z) with weights prior pdf ×
    quadrature weight × |dθ/du|. Every failure is a `RefineResult` code, and the returned
    hypothesis then holds the fallback's nodes: refined, fallback and coarse nodes share one
    layout of static shape, per covariance axis max(refined nodes, coarse nodes) (padded with
    zero-weight copies of a node; a rotated grid or a node list: max(refined, coarse) nodes in
    a list), selected with `jnp.where`. So the returned hypotheses have the same structure
    whatever the data, and `run_bank` on them compiles once.

    The hypotheses are configuration: their grids must be concrete (build them outside the
    traced function, or from constants inside it); ys and ts may be traced (batched under
    `jax.vmap`: each record gets its own nodes). `priors`: per hypothesis a callable
    θ -> log prior pdf, or None (the hypothesis' own density, else the one its grid implies).
    `coarse`: per hypothesis a (traced) array of final node log-weights of a coarse
    `run_bank(..., save_nodes=True)`, or None. `structure`: the bank's.

    `options.fallback` (an `AbstractFallback`): what a hypothesis gets where its code is
    neither `successful` nor `multimodal`. `LocalGrid()` (default): the posterior truncated by
    the support on a local midpoint grid re-laid on its own moments
    (`RefinedHypothesis.local_grid` is True, the code still says why the Laplace region was
    refused); also used where a `successful` Laplace Gaussian has more than 1e-3 of its mass
    (on the refined nodes) outside the prior's support (`laplace_mass_outside`); a hypothesis
    with an angle covariance axis keeps its coarse grid. `CoarseGrid()`: the coarse grid is
    kept. `HostGrid()` is host-side only (`refine`). A `multimodal` result always keeps the
    coarse grid (a local grid would drop the other modes).

    Returns (hypotheses, Refinement). Hypotheses that cannot be refined at all (only mean
    axes, no prior density) are returned unchanged, without an entry in the Refinement.
    Raises ValueError for bad options, TypeError for a keyword of the old interface (naming
    its replacement).
    """
    options = check_options("refine_in_jit", options, old, RefineOptions())
    if isinstance(options.fallback, HostGrid):
        raise ValueError(
            "refine_in_jit: options.fallback must be LocalGrid() or CoarseGrid() (traceable), "
            "got HostGrid(), which runs host-side: use refine(...) or run_refined(...)"
        )
    hyps = [hypotheses] if isinstance(hypotheses, Hypothesis) else list(hypotheses)
    priors = [None] * len(hyps) if priors is None else list(priors)
    if len(priors) != len(hyps):
        raise ValueError(
            f"priors must have one entry per hypothesis ({len(hyps)}), got {len(priors)}"
        )
    coarse = [None] * len(hyps) if coarse is None else list(coarse)
    if len(coarse) != len(hyps):
        raise ValueError(
            f"coarse must have one entry per hypothesis ({len(hyps)}), got {len(coarse)}"
        )
    ys = jnp.asarray(ys)
    ts = jnp.asarray(ts)
    plans = make_plans(hyps, structure, jnp.result_type(float))
    out, entries = [], []
    for k, (h, plan) in enumerate(zip(hyps, plans, strict=True)):
        # the grid is configuration: its derived constants are computed now, even inside a
        # traced function (they must not become part of the traced program)
        with jax.ensure_compile_time_eval():
            why, spec = _prepare(h, plan, priors[k], structure, record_dtype(ys))
        if spec is None:
            out.append(h)
            continue
        new, entry = _refine_traced(spec, ys, ts, coarse[k], _options(h, spec, options))
        out.append(new)
        entries.append(entry)
    return out, Refinement(tuple(entries))
