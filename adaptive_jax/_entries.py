"""Small-matrix algebra on split entries: the bank's step loop runs on these.

A matrix is a tuple of rows, each row a tuple of arrays, one array per entry over the batch
axes (the bank's nodes, and records under vmap); a vector is a tuple of arrays. Every product
is unrolled into elementwise multiply-adds on whole batch arrays.

Why not stacked arrays (n, k, *batch)? Inside a compiled loop, every `stack` and every slice
of a stacked intermediate is a concatenation that XLA:CPU materialises: the step then runs as
~20 separate kernels over the batch, each reading and writing its operands. On split entries
nothing is concatenated, XLA fuses a whole step into a few loops, and a per-node bank of
4096 two-state filters steps 3-5 times faster (docs/fast_paths.md, "split entries").

Conversions: `split(a, k)` takes the k leading (matrix) axes of an array apart, `join(t, k)`
stacks them back; the bank converts its carry once per block of steps, not per step.
"""

from __future__ import annotations

import jax.numpy as jnp


def split(a, k: int):
    """The k leading axes of `a` as nested tuples of arrays (k = 0: `a` itself; None passes)."""
    if a is None or k == 0:
        return a
    return tuple(split(a[i], k - 1) for i in range(a.shape[0]))


def join(t, k: int):
    """Inverse of `split`: nested tuples of arrays stacked back into k leading axes."""
    if t is None or k == 0:
        return t
    if len(t) == 0:
        raise ValueError("cannot join an empty split axis (its batch shape is unknown)")
    return jnp.stack(jnp.broadcast_arrays(*[join(e, k - 1) for e in t]))


def dot(xs, ys):
    """Σ_l xs[l]·ys[l], added left to right (the order of `_kalman.mm`)."""
    acc = xs[0] * ys[0]
    for x, y in zip(xs[1:], ys[1:], strict=True):
        acc = acc + x * y
    return acc


def mm(a, b):
    """Matrix product a (n×k) · b (k×m)."""
    cols = tr(b)
    return tuple(tuple(dot(row, col) for col in cols) for row in a)


def mv(a, v):
    """Matrix-vector product a (n×k) · v (k)."""
    return tuple(dot(row, v) for row in a)


def tr(a):
    """Transpose."""
    return tuple(zip(*a, strict=True)) if a else ()


def add(a, b):
    return tuple(
        tuple(x + y for x, y in zip(ra, rb, strict=True)) for ra, rb in zip(a, b, strict=True)
    )


def vadd(u, v):
    return tuple(x + y for x, y in zip(u, v, strict=True))


def vsub(u, v):
    return tuple(x - y for x, y in zip(u, v, strict=True))


def sym(a):
    """(a + aᵀ)/2, each off-diagonal pair computed once."""
    n = len(a)
    half = {(i, j): 0.5 * (a[i][j] + a[j][i]) for i in range(n) for j in range(i, n)}
    return tuple(tuple(half[min(i, j), max(i, j)] for j in range(n)) for i in range(n))


def expand(a, depth: int, axes: int = 1):
    """Every entry of a (depth levels of tuples) with `axes` trailing unit axes."""
    if depth == 0:
        return a.reshape(a.shape + (1,) * axes)
    return tuple(expand(e, depth - 1, axes) for e in a)


def cholesky(S):
    """Lower-triangular factor of the SPD matrix S (m×m): L[i][j] for j ≤ i (others None)."""
    m = len(S)
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        d = S[j][j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(d)
        for i in range(j + 1, m):
            s = S[i][j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s / L[j][j]
    return L


def chol_solve(L, B):
    """X with (L Lᵀ) X = B for B (m×k), by forward and back substitution."""
    m, k = len(L), len(B[0])
    out = [[None] * k for _ in range(m)]
    for c in range(k):
        z = [None] * m
        for i in range(m):
            s = B[i][c]
            for j in range(i):
                s = s - L[i][j] * z[j]
            z[i] = s / L[i][i]
        x = [None] * m
        for i in reversed(range(m)):
            s = z[i]
            for j in range(i + 1, m):
                s = s - L[j][i] * x[j]
            x[i] = s / L[i][i]
        for i in range(m):
            out[i][c] = x[i]
    return tuple(tuple(r) for r in out)


def spd_inverse_solve(S, B):
    """Λ⁻¹ (symmetric), Λ⁻¹ B and log det Λ for an SPD Λ = S (m×m) and B (m×k).

    m = 1 divides (the same numbers as `_kalman.spd_solve`); larger m factor S once."""
    m = len(S)
    if m == 1:
        s = S[0][0]
        return ((1.0 / s,),), (tuple(b / s for b in B[0]),), jnp.log(s)
    L = cholesky(S)
    eye = tuple(tuple(jnp.ones_like(S[0][0]) if i == j else jnp.zeros_like(S[0][0])
                      for j in range(m)) for i in range(m))  # fmt: skip
    S_inv = sym(chol_solve(L, eye))
    logdet = 2 * sum(jnp.log(L[i][i]) for i in range(m))
    return S_inv, chol_solve(L, B), logdet


def kahan_add(total, comp, x):
    """Compensated addition entry by entry (see `_kalman.kahan_add`); nested tuples or arrays."""
    if isinstance(total, tuple):
        pairs = [kahan_add(t, c, v) for t, c, v in zip(total, comp, x, strict=True)]
        return tuple(p[0] for p in pairs), tuple(p[1] for p in pairs)
    y = x - comp
    t = total + y
    return t, (t - total) - y
