"""Smoothing for the bank: x̂_{i|T}, P_{i|T} per node, per hypothesis and overall.

For every (hypothesis, node) the Rauch–Tung–Striebel backward pass over that node's filtered
(x̂_i, P_i) and predicted (x̂_{i+1|i}, P_{i+1|i}) moments,

    C_i = P_i Φ_{i+1}ᵀ (P_{i+1|i})⁻,
    x̂_{i|T} = x̂_i + C_i (x̂_{i+1|T} − Φ_{i+1} x̂_i),
    P_{i|T} = P_i + C_i (P_{i+1|T} − P_{i+1|i}) C_iᵀ,

then the mixture over nodes and hypotheses with the full-record weights μ_T (eq. (8) with the
final posterior). (·)⁻ is a generalised inverse: singular predicted covariances (a state with
no prior variance and no process noise) are normal, and any solution C of C P_{i+1|i} =
P_i Φ_{i+1}ᵀ gives the same smoothed moments because x̂_{i+1|T} − x̂_{i+1|i} and P_{i+1|T} −
P_{i+1|i} lie in the range of P_{i+1|i}; it comes from an LDLᵀ factorisation that drops pivots
below a relative tolerance (`_psd_ginv`).

The gain is covariance-side only, so it is computed once per covariance node and shared by its
mean nodes. On the regression path the filtered state of a mean node is linear in its
coefficients g, x̂_i(g) = x̂_i^d − X_i g (data column minus regressor columns), and so is the
backward pass: smoothing the data column and the p regressor columns once per covariance node
gives every mean node's smoothed state, and the mixture over mean nodes needs only the weighted
first and second moments of g per covariance node.

Memory. A first pass filters the record and keeps the carry at the start of every time chunk
(checkpoints); the backward pass then re-filters one chunk at a time from its checkpoint, keeping
that chunk's moments, and runs the RTS recursion over it. Memory is O((T / chunk + chunk) × the
per-covariance-node moments), not O(T × nodes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .. import _kalman as kf
from .._filter import as_records, time_steps
from .._grid import Hypothesis
from .._numerics import logsumexp, normalise_log_weights
from .._result import Result, hypothesis_index
from .plans import Structure, to_grid_order
from .run import record_dtype, saved_indices
from .step import (
    mean_columns,
    node_loglik,
    node_states,
    predicted_cov,
    step_one,
    step_with_prediction,
)
from .stream import BankState, bank_init, bank_update

# --------------------------------------------------------------------------------------------
# Array kernels


def _psd_ginv(A: Float[Array, "n n *batch"]) -> Float[Array, "n n *batch"]:
    """A generalised inverse G (A G A = A) of symmetric positive semi-definite A, batch-last.

    A = L D Lᵀ (L unit lower triangular), unrolled over the small matrix axes; a pivot d_k at or
    below `tol · A_kk` (tol = 100 ε of the dtype) is a zero of D: for PSD A its column of the
    Schur complement is then zero too, so G = L⁻ᵀ D⁺ L⁻¹ satisfies A G A = A. Exact zeros give
    exact zeros (no NaN), and the gradient is finite.
    """
    n = A.shape[0]
    if n == 0:
        return A
    tol = 100 * jnp.finfo(A.dtype).eps
    L = [[None] * n for _ in range(n)]
    d, inv_d = [None] * n, [None] * n
    for k in range(n):
        acc = A[k, k]
        for j in range(k):
            acc = acc - L[k][j] * L[k][j] * d[j]
        ok = acc > tol * A[k, k]
        d[k] = jnp.where(ok, acc, 0.0)
        inv_d[k] = jnp.where(ok, 1.0 / jnp.where(ok, acc, 1.0), 0.0)
        for i in range(k + 1, n):
            acc_i = A[i, k]
            for j in range(k):
                acc_i = acc_i - L[i][j] * L[k][j] * d[j]
            L[i][k] = acc_i * inv_d[k]
    # W = L⁻¹ (unit lower triangular), by forward substitution
    W = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            if i == j:
                W[i][j] = jnp.ones_like(A[0, 0])
                continue
            acc = -L[i][j]
            for k in range(j + 1, i):
                acc = acc - L[i][k] * W[k][j]
            W[i][j] = acc
    # G = Wᵀ D⁺ W: G_ab = Σ_k W_ka inv_d_k W_kb over k ≥ max(a, b)
    rows = []
    for a in range(n):
        row = []
        for b in range(n):
            acc = None
            for k in range(max(a, b), n):
                term = W[k][a] * inv_d[k] * W[k][b]
                acc = term if acc is None else acc + term
            row.append(acc)
        rows.append(jnp.stack(row))
    return jnp.stack(rows)


def _rts_step(entry, nxt):
    """One RTS step back: smoothed moments at step i from the filtered ones at i and the
    smoothed and predicted ones at i + 1 (all batch-last).

    entry: (x̂_i (n, *cols), P_i (n, n, *b), Φ_i, P_{i|i−1}); nxt: (x̂_{i+1|T}, P_{i+1|T},
    Φ_{i+1}, P_{i+1|i}). Returns (x̂_{i|T}, P_{i|T}, Φ_i, P_{i|i−1}), the `nxt` of step i − 1.
    With Φ_{i+1} = 0 (after the last step, or padding: `_dummy`) the gain is exactly 0 and
    x̂_{i|T} = x̂_i.
    """
    x, P, Phi, Pp = entry
    xs_n, Ps_n, Phi_n, Pp_n = nxt
    C = kf.mm(kf.mm(P, kf.mT(Phi_n)), _psd_ginv(Pp_n))
    extra = (None,) * (x.ndim - P.ndim + 1)
    Ce = C[(...,) + extra]
    xs = x + kf.mv(Ce, xs_n - kf.mv(Phi_n[(...,) + extra], x))
    Ps = kf.symmetrize(P + kf.mm(kf.mm(C, Ps_n - Pp_n), kf.mT(C)))
    return xs, Ps, Phi, Pp


# --------------------------------------------------------------------------------------------
# The forward side: what one step stores for the backward pass


def _forward(plan, arrs, carry, y, t, dt, *, likelihood: bool):
    """One bank step of one hypothesis and its entry (x̂_i columns, P_i, Φ_i, P_{i|i−1}).

    With likelihood=False the log-likelihood sums are passed through unchanged, so XLA drops
    their arithmetic (the backward pass re-filters chunks only for the moments).
    """
    new, Phi, Pp = step_with_prediction(plan, arrs, carry, y, t, dt)
    if not likelihood:
        if plan.regression:
            new = eqx.tree_at(
                lambda c: (c.s00, c.s0, c.S, c.c), new, (carry.s00, carry.s0, carry.S, carry.c)
            )
        else:
            new = eqx.tree_at(lambda c: (c.ll, c.scale), new, (carry.ll, carry.scale))
    return new, (mean_columns(plan, new), new.P, Phi, Pp)


# --------------------------------------------------------------------------------------------
# Mixtures with the final weights


class _Weights(eqx.Module):
    """Full-record node weights of one hypothesis, in the forms the mixtures use."""

    mu: Array  # (Mc, Mm) normalised node weights μ_T
    mu_c: Array  # (Mc,) their sums over mean nodes
    g_mean: Array  # (p, Mc) Σ_j μ_cj g_cj / μ_c (regression)
    g_cov: Array  # (p, p, Mc) weighted covariance of g within covariance node c
    log_evidence: Array  # ()


def _weights(plan, arrs, carry) -> _Weights:
    logw = arrs.log_prior + node_loglik(plan, arrs, carry)
    mu, logZ = normalise_log_weights(logw, fill=0.0)
    mu_c = jnp.sum(mu, 1)
    safe = jnp.where(mu_c > 0, mu_c, 1.0)
    G = arrs.G  # (p, Mc, Mm)
    g_mean = jnp.sum(mu[None] * G, 2) / safe
    dg = G - g_mean[:, :, None]
    p = G.shape[0]
    g_cov = (
        jnp.stack(
            [jnp.stack([jnp.sum(mu * dg[a] * dg[b], 1) / safe for b in range(p)]) for a in range(p)]
        )
        if p
        else jnp.zeros((0, 0, plan.Mc), mu.dtype)
    )
    return _Weights(mu, mu_c, g_mean, g_cov, logZ)


def _mixture(plan, arrs, w: _Weights, xs, Ps, save_nodes: bool):
    """Mixture mean (n,) and covariance (n, n) over the nodes of one hypothesis (eq. (8) with
    μ_T), and, when asked, every node's smoothed moments in grid order (M, n), (M, n, n)."""
    n = plan.n
    if plan.regression:
        # per covariance node: mean at the mean-node average of g, spread X Cov(g) Xᵀ
        X = xs[:, :, 1:]  # (n, Mc, p)
        m = xs[:, :, 0] - jnp.sum(X * kf.mT(w.g_mean)[None], 2)  # (n, Mc)
        XV = kf.mm(jnp.moveaxis(X, 2, 1), w.g_cov)  # (n, p, Mc)
        spread = kf.mm(XV, kf.mT(jnp.moveaxis(X, 2, 1)))  # (n, n, Mc)
        x_mean = jnp.stack([jnp.sum(w.mu_c * m[i]) for i in range(n)])
        dm = m - x_mean[:, None]
        x_cov = jnp.stack(
            [
                jnp.stack(
                    [jnp.sum(w.mu_c * (Ps[i, j] + spread[i, j] + dm[i] * dm[j])) for j in range(n)]
                )
                for i in range(n)
            ]
        )
    else:
        x_mean = jnp.stack([jnp.sum(w.mu * xs[i]) for i in range(n)])
        dx = xs - x_mean[:, None, None]
        x_cov = jnp.stack(
            [
                jnp.stack(
                    [jnp.sum(w.mu * dx[i] * dx[j]) + jnp.sum(w.mu_c * Ps[i, j]) for j in range(n)]
                )
                for i in range(n)
            ]
        )
    x_cov = kf.symmetrize(x_cov)
    if not save_nodes:
        return x_mean, x_cov, None, None
    nodes = node_states(plan, arrs, xs)
    node_mean = jnp.stack([to_grid_order(plan, nodes[i]) for i in range(n)], -1)
    Pn = jnp.broadcast_to(Ps[..., None], (n, n, plan.Mc, plan.Mm))
    node_cov = jnp.stack(
        [jnp.stack([to_grid_order(plan, Pn[i, j]) for j in range(n)], -1) for i in range(n)], -2
    )
    return x_mean, x_cov, node_mean, node_cov


class SmoothResult(eqx.Module):
    """Smoothed state moments x̂_{i|T}, P_{i|T} at S steps (`steps`, 0-based).

    Per hypothesis (tuples in hypothesis order, or by name with `result[name]`): x_mean
    (S, n_k), x_cov (S, n_k, n_k) — the mixture over the hypothesis' nodes with the weights
    given all the data; node_means (S, M, n_k) and node_covs (S, M, n_k, n_k) in grid order
    when `save_nodes`, else None. Overall (when every hypothesis has the same state dim n, else
    None): mean (S, n), cov (S, n, n), the mixture over hypotheses with `probabilities`.
    probabilities (K,) Pr(h_k | all data) and log_evidence (K,) log p(all data | h_k).
    nonfinite: the number of non-finite entries in the per-hypothesis moments (0 unless the
    model produced non-finite matrices or the record non-finite times): check it rather than
    meet NaN downstream; `result` is `Result.nonfinite` when it is > 0, else
    `Result.successful`.
    """

    probabilities: Float[Array, " K"]
    log_evidence: Float[Array, " K"]
    x_mean: tuple
    x_cov: tuple
    mean: Any
    cov: Any
    node_means: tuple
    node_covs: tuple
    steps: Int[Array, " S"]
    nonfinite: Int[Array, ""]
    result: Result
    names: tuple = eqx.field(static=True)

    def __getitem__(self, key: str | int) -> dict:
        """All per-hypothesis fields of hypothesis `key` (its name or index) as a dict."""
        k = hypothesis_index(self.names, key)
        return {
            "probability": self.probabilities[k],
            "log_evidence": self.log_evidence[k],
            "x_mean": self.x_mean[k],
            "x_cov": self.x_cov[k],
            "node_means": self.node_means[k],
            "node_covs": self.node_covs[k],
        }


def _hypothesis_probs(state: BankState, weights):
    logZ = jnp.stack([w.log_evidence for w in weights])
    logp = state.log_prior_h + logZ
    return jnp.exp(logp - logsumexp(logp)), logZ


def _assemble(state: BankState, weights, outs, steps) -> SmoothResult:
    """outs: per hypothesis (x_mean (S, n), x_cov, node_mean or None, node_cov or None)."""
    probs, logZ = _hypothesis_probs(state, weights)
    means = tuple(o[0] for o in outs)
    covs = tuple(o[1] for o in outs)
    mean = cov = None
    if len({p.n for p in state.plans}) == 1:
        mean = sum(probs[k] * means[k] for k in range(len(means)))
        cov = sum(
            probs[k] * (covs[k] + (means[k] - mean)[..., :, None] * (means[k] - mean)[..., None, :])
            for k in range(len(means))
        )
        cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    nonfinite = sum(jnp.sum(~jnp.isfinite(a)) for a in means + covs).astype(jnp.int32)
    return SmoothResult(
        probs,
        logZ,
        means,
        covs,
        mean,
        cov,
        tuple(o[2] for o in outs),
        tuple(o[3] for o in outs),
        steps,
        nonfinite,
        Result.where(nonfinite > 0, Result.nonfinite, Result.successful),
        tuple(p.label for p in state.plans),
    )


# --------------------------------------------------------------------------------------------
# Fixed-interval smoothing over a record


def _tmap(f, *trees):
    return jax.tree.map(f, *trees)


def _backward_block(plans, arrs_all, weights, save_nodes, nxt, entries):
    """RTS over one block of steps (time-leading entries, per hypothesis); the mixture is taken
    at the block's last step (the one processed first)."""
    last = _tmap(lambda a: a[-1], entries)
    rest = _tmap(lambda a: a[:-1], entries)
    nxt = tuple(_rts_step(e, c) for e, c in zip(last, nxt, strict=True))
    out = tuple(
        _mixture(p, a, w, c[0], c[1], save_nodes)
        for p, a, w, c in zip(plans, arrs_all, weights, nxt, strict=True)
    )
    if rest[0][0].shape[0]:

        def back(c, e):
            return tuple(_rts_step(ei, ci) for ei, ci in zip(e, c, strict=True)), None

        nxt, _ = jax.lax.scan(back, nxt, rest, reverse=True)
    return nxt, out


def _backward_chunk(plans, arrs_all, weights, save_nodes, save_every, nxt, entries):
    """RTS over one chunk (a whole number of blocks of `save_every` steps); outputs at each
    block's last step, in time order."""
    L = entries[0][0].shape[0]
    head = _tmap(lambda a: a.reshape((L // save_every, save_every) + a.shape[1:]), entries)

    def block(c, e):
        return _backward_block(plans, arrs_all, weights, save_nodes, c, e)

    return jax.lax.scan(block, nxt, head, reverse=True)


def _held(real, new, old):
    """The new carry on a real step, the old one on padding (keeps padding finite)."""
    return _tmap(lambda a, b: jnp.where(real, a, b), new, old)


def _dummy(entry):
    """A padding entry: zero mean, unit covariances, Φ = 0 (the step before gets gain 0)."""
    x, P, Phi, Pp = entry
    eye = kf.eye_like(P.shape[0], P) + jnp.zeros_like(P)
    return jnp.zeros_like(x), eye, jnp.zeros_like(Phi), eye


def _forward_chunk(plans, arrs_all, carries, inp):
    def step(cs, yi):
        y, t, dt, real = yi
        res = tuple(
            _forward(p, a, c, y, t, dt, likelihood=False)
            for p, a, c in zip(plans, arrs_all, cs, strict=True)
        )
        new = tuple(_held(real, r[0], c) for r, c in zip(res, cs, strict=True))
        entries = tuple(_held(real, r[1], _dummy(r[1])) for r in res)
        return new, entries

    return jax.lax.scan(step, carries, inp)


def _plain_chunk(plans, arrs_all, carries, inp):
    def step(cs, yi):
        y, t, dt, real = yi
        new = tuple(
            step_one(p, a, c, y, t, dt) for p, a, c in zip(plans, arrs_all, cs, strict=True)
        )
        return _held(real, new, cs), None

    return jax.lax.scan(step, carries, inp)[0]


@eqx.filter_jit
def _smooth_jit(state: BankState, ys, ts, dts, save_every: int, chunk: int, save_nodes: bool):
    """Checkpointed filter pass, then per chunk (last first) a re-filter and the RTS pass.

    The record is padded to whole chunks with missing measurements at the last real (t, Δt),
    the carry held and the entries replaced by `_dummy` there, so one compiled chunk body
    serves every chunk. Returns the weights, the mixtures at the block ends before T and the
    mixture at step T − 1 (its smoothed moments are its filtered ones: the final carry).
    """
    plans, arrs_all = state.plans, state.arrays
    T = ys.shape[0]
    nchunks = -(-T // chunk)
    pad = nchunks * chunk - T

    def padded(a, fill):
        return jnp.concatenate([a, jnp.broadcast_to(fill, (pad,) + a.shape[1:])])

    inp = (
        padded(ys, jnp.nan),
        padded(ts, ts[-1]),
        padded(dts, dts[-1]),
        jnp.arange(nchunks * chunk) < T,
    )
    inp = _tmap(lambda a: a.reshape((nchunks, chunk) + a.shape[1:]), inp)

    def pass1(cs, x):
        return _plain_chunk(plans, arrs_all, cs, x), cs  # checkpoint: the carry at chunk start

    final, checkpoints = jax.lax.scan(pass1, state.carries, inp)
    weights = tuple(_weights(p, a, c) for p, a, c in zip(plans, arrs_all, final, strict=True))

    def chunk_back(nxt, x):
        cp, xi = x
        _, entries = _forward_chunk(plans, arrs_all, cp, xi)
        return _backward_chunk(plans, arrs_all, weights, save_nodes, save_every, nxt, entries)

    nxt = tuple(
        _dummy((mean_columns(p, c), c.P, c.P, c.P)) for p, c in zip(plans, final, strict=True)
    )
    _, outs = jax.lax.scan(chunk_back, nxt, (checkpoints, inp), reverse=True)
    outs = _tmap(lambda a: a.reshape((-1,) + a.shape[2:])[: T // save_every], outs)
    if T % save_every:
        last = tuple(
            _mixture(p, a, w, mean_columns(p, c), c.P, save_nodes)
            for p, a, w, c in zip(plans, arrs_all, weights, final, strict=True)
        )
        outs = _tmap(lambda a, b: jnp.concatenate([a, b[None]]), outs, last)
    return weights, outs


def _default_chunk(T: int, save_every: int) -> int:
    """The multiple of save_every nearest above √T: checkpoints and one chunk's moments then
    take about the same memory, both O(√T)."""
    return save_every * max(1, math.ceil(math.sqrt(T) / save_every))


def smooth_bank(
    hypotheses: Sequence[Hypothesis],
    ys: Float[Array, "T m"],
    ts: Float[Array, " T"],
    *,
    save_every: int = 1,
    prior_probs=None,
    structure: Structure | str = "auto",
    save_nodes: bool = False,
    chunk_size: int | None = None,
) -> SmoothResult:
    """Fixed-interval (Rauch–Tung–Striebel) smoothing of the bank over a whole record.

    For every (hypothesis k, node j): x̂_{i|T}^{kj}, P_{i|T}^{kj} by the backward pass over the
    node's filtered and predicted moments (module docstring); per hypothesis the mixture with
    the full-record node weights μ_T^{kj} ∝ μ_0^{kj} L_T^{kj} (eqs (5)-(6), (8) with i = T):
    x̂_{i|T}^k = Σ_j μ_T^{kj} x̂_{i|T}^{kj}, P_{i|T}^k = Σ_j μ_T^{kj} (P_{i|T}^{kj} + d dᵀ),
    d = x̂_{i|T}^{kj} − x̂_{i|T}^k; overall, the same mixture over hypotheses with
    Pr(h_k | Y_T) (when all hypotheses share the state dim).

    ys: (T, m) or (T,) for m = 1, NaN = missing; ts: (T,). Moments are returned after every
    `save_every` steps and after the last (`result.steps`, as `run_bank`'s saved steps).
    `structure` as in `run_bank` ("general": one independent filter per node, the reference
    path). `save_nodes` also returns every node's smoothed moments. `chunk_size` (a multiple of
    save_every; default the multiple nearest above √T) is the checkpoint spacing: memory is
    O((T / chunk_size + chunk_size) × covariance nodes) (× mean nodes on the shared path); the
    record is filtered twice (once for the checkpoints and weights, once chunk by chunk).

    Works under jit, vmap (over records) and grad (w.r.t. data and grid values). Bad arguments
    raise ValueError naming them.
    """
    if int(save_every) != save_every or save_every < 1:
        raise ValueError(f"save_every must be a positive integer, got {save_every}")
    state = bank_init(
        hypotheses,
        prior_probs=prior_probs,
        structure=structure,
        dtype=record_dtype(ys),
    )
    ys, ts = as_records(ys, ts, state.plans[0].m)
    dtype = state.log_prior_h.dtype
    ys, ts = ys.astype(dtype), ts.astype(dtype)
    T = ys.shape[0]
    if chunk_size is None:
        chunk_size = _default_chunk(T, save_every)
    elif int(chunk_size) != chunk_size or chunk_size < 1 or chunk_size % save_every:
        raise ValueError(f"chunk_size must be a positive multiple of save_every, got {chunk_size}")
    dts = time_steps(ts)
    weights, outs = _smooth_jit(state, ys, ts, dts, int(save_every), int(chunk_size), save_nodes)
    return _assemble(state, weights, outs, jnp.asarray(saved_indices(T, save_every)))


# --------------------------------------------------------------------------------------------
# Fixed-lag smoothing for streaming users


class LagState(eqx.Module):
    """A bank state and the last `lag + 1` steps' moments for fixed-lag smoothing."""

    bank: BankState
    entries: tuple  # per hypothesis: ring buffer (lag + 1, ...) of (x̂ cols, P, Φ, P_{i|i−1})
    filled: Int[Array, ""]  # steps written since lag_init (newest at (filled − 1) mod (lag + 1))
    lag: int = eqx.field(static=True)


def lag_init(state: BankState, lag: int) -> LagState:
    """Wrap a bank state (from `bank_init`, or one that has seen data) for fixed-lag smoothing
    with lag L ≥ 0: a window of the last L + 1 steps is smoothed given all data so far. Raises
    ValueError on a negative or non-integer lag."""
    if int(lag) != lag or lag < 0:
        raise ValueError(f"lag must be a non-negative integer, got {lag}")
    if not isinstance(state, BankState):
        raise ValueError(f"state must be a BankState, got {type(state).__name__}")
    W = int(lag) + 1

    def ring(plan, arrs, carry):
        _, entry = jax.eval_shape(
            lambda c: _forward(
                plan, arrs, c, jnp.zeros((plan.m,), arrs.log_prior.dtype), 0.0, 1.0,
                likelihood=False,
            ),
            carry,
        )  # fmt: skip
        return _tmap(lambda s: jnp.zeros((W,) + s.shape, s.dtype), entry)

    entries = tuple(
        ring(p, a, c) for p, a, c in zip(state.plans, state.arrays, state.carries, strict=True)
    )
    return LagState(state, entries, jnp.zeros((), jnp.int32), int(lag))


@eqx.filter_jit
def lag_update(lstate: LagState, y, t, dt=None) -> LagState:
    """Feed one measurement (as `bank_update`) and store its moments in the lag window."""
    bank = lstate.bank
    dtype = bank.log_prior_h.dtype
    y = jnp.atleast_1d(jnp.asarray(y, dtype))
    t_ = jnp.asarray(t, bank.t_prev.dtype)
    dt_ = t_ - bank.t_prev if dt is None else jnp.asarray(dt, t_.dtype)
    new_bank = bank_update(bank, y, t_, dt_)
    W = lstate.lag + 1
    pos = lstate.filled % W
    entries = []
    for plan, arrs, carry, new, ring in zip(
        bank.plans, bank.arrays, bank.carries, new_bank.carries, lstate.entries, strict=True
    ):
        e = (mean_columns(plan, new), new.P, *predicted_cov(arrs, carry.P, t_, dt_))
        entries.append(_tmap(lambda r, v: r.at[pos].set(v), ring, e))
    return LagState(new_bank, tuple(entries), lstate.filled + 1, lstate.lag)


@eqx.filter_jit
def lag_smooth(lstate: LagState, *, save_nodes: bool = False) -> SmoothResult:
    """Smoothed moments of the last min(L + 1, steps so far) steps given all data so far.

    Row r of the result is step `steps[r]` (0-based, oldest first; −1 for rows not yet
    filled); the last row is the filtered estimate, the first x̂_{i−L|i}. With L + 1 ≥ the
    record length this is the fixed-interval result of `smooth_bank` at every step.
    """
    bank = lstate.bank
    W = lstate.lag + 1
    start = lstate.filled % W  # the oldest slot once the ring is full
    order = (start + jnp.arange(W)) % W
    row = jnp.arange(W)
    steps = jnp.where(row >= W - lstate.filled, bank.step - W + row, -1).astype(jnp.int32)
    entries = tuple(_tmap(lambda a: a[order], e) for e in lstate.entries)
    # the newest step is row W − 1 after the roll; empty rows are zeros (gain 0, no NaN)
    weights = tuple(
        _weights(p, a, c) for p, a, c in zip(bank.plans, bank.arrays, bank.carries, strict=True)
    )
    nxt = tuple(_dummy(_tmap(lambda a: a[-1], e)) for e in entries)
    _, outs = _backward_chunk(bank.plans, bank.arrays, weights, save_nodes, 1, nxt, entries)
    return _assemble(bank, weights, outs, steps)
