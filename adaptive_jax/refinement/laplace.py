"""The refined nodes around the Laplace region: per-axis node counts, the coarse grid's median
step, the graded outer cells out to the coarse range, the padding to a static layout, and the
batched objective at a set of nodes."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .problem import _Problem


@eqx.filter_jit
def _node_log_targets(problem: _Problem, U, ys, ts):
    """log p(θ_c | Y) + const (density in u) at each row of U, in one batched pass."""
    return jax.vmap(lambda u: problem.log_target(u, ys, ts))(U)


# --------------------------------------------------------------------------------------------
# Coarse-grid analysis


# --------------------------------------------------------------------------------------------
# New nodes


def _median_step(values, kind) -> float:
    x = np.sort(np.asarray(values, dtype=float))
    if x.size < 2:
        return 1.0
    u = np.log(x) if kind == "log" else x
    return float(np.median(np.diff(u)))


def _counts(num_nodes, cov_names):
    if isinstance(num_nodes, dict):
        missing = set(cov_names) - set(num_nodes)
        if missing:
            raise ValueError(f"num_nodes has no entry for {sorted(missing)}")
        counts = [num_nodes[n] for n in cov_names]
    else:
        counts = [num_nodes] * len(cov_names)
    for c in counts:
        if int(c) != c or c < 1:
            raise ValueError(f"num_nodes must be positive integers, got {num_nodes}")
    return [int(c) for c in counts]


# --------------------------------------------------------------------------------------------
# The traceable refinement: static shapes, failures as result codes, fallback by jnp.where


def _graded_widths(h0, D, n: int, iters: int = 60):
    """n cell widths h0·r^k (k = 0 … n−1) that sum to D > 0, r ≥ 1 (equal widths D/n where
    n·h0 ≥ D already): r by bisection on log r, a fixed number of steps (traceable)."""
    k = jnp.arange(n, dtype=D.dtype)
    if n == 1:
        return jnp.reshape(D, (1,))
    h0 = jnp.maximum(h0, jnp.finfo(D.dtype).tiny)

    def total(lr):
        return jnp.sum(h0 * jnp.exp(lr * k))

    hi0 = jnp.maximum(jnp.log(jnp.maximum(D / h0, 1.0)), 0.0)  # r^(n−1) ≤ D/h0

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        big = total(mid) > D
        return jnp.where(big, lo, mid), jnp.where(big, mid, hi)

    lo, hi = jax.lax.fori_loop(0, iters, body, (jnp.zeros_like(hi0), hi0))
    w = h0 * jnp.exp(0.5 * (lo + hi) * k)
    w = w * (D / jnp.sum(w))  # the bisection's last relative error, removed exactly
    return jnp.where(n * h0 >= D, jnp.full((n,), D / n, D.dtype), w)


def _with_outer_cells(ax, lq, h_in, edges, n_out: int):
    """Regular inner nodes `ax` (spacing h_in, log weights lq) extended by `n_out` cells on
    each side out to the coarse range `edges` = (lo, hi) in u, their widths growing
    geometrically from h_in (`_graded_widths`); node = cell midpoint, weight = cell width (the
    midpoint rule). A side the inner block already passes, or leaves less than a thousandth of
    an inner cell to (cells that thin would put nodes a rounding error apart), gets cells of log
    weight −inf (kept as zero-weight nodes just outside the block, so the shape is static)."""
    lo, hi = edges[0], edges[1]
    a = ax[0] - 0.5 * h_in  # the inner block's cell edges
    b = ax[-1] + 0.5 * h_in

    def side(start, D, sign):
        use = D > 1e-3 * h_in
        w = _graded_widths(h_in, jnp.where(use, D, h_in), n_out)
        right = jnp.cumsum(w)
        mid = start + sign * (right - 0.5 * w)
        return mid, jnp.where(use, jnp.log(w), -jnp.inf)

    ml, ll = side(a, a - lo, -1.0)
    mr, lr = side(b, hi - b, 1.0)
    return (
        jnp.concatenate([ml[::-1], ax, mr]),
        jnp.concatenate([ll[::-1], lq, lr]),
    )


def _pad(a, n, axis=0, fill=None):
    """a padded to length n along axis with copies of its last entry (or `fill`)."""
    k = a.shape[axis]
    if k == n:
        return a
    last = jax.lax.slice_in_dim(a, k - 1, k, axis=axis)
    shape = list(a.shape)
    shape[axis] = n - k
    extra = jnp.broadcast_to(last, shape) if fill is None else jnp.full(shape, fill, a.dtype)
    return jnp.concatenate([a, extra], axis=axis)
