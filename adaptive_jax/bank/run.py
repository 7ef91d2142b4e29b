"""Batch runs of the bank over a record: `run_bank`, `continue_bank`, `BankResult`.

The record is scanned in blocks of `save_every` steps (a summary after each block and after
the last step), optionally in time chunks through one compiled function. On the regression
path the data sums add plainly inside sub-blocks and join the running sums in one compensated
addition per sub-block.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .._filter import as_records, check_record_values, check_times, time_steps
from .._grid import Hypothesis
from .._result import hypothesis_index
from .plans import Structure
from .step import with_local_sums
from .stream import BankState, BankSummary, advance, bank_init, bank_summary, observe_decision


class BankResult(eqx.Module):
    """`run_bank` output; leading axis S = number of saved steps.

    probabilities (S, K); log_evidence (S, K); per hypothesis (tuples in hypothesis order, or
    look up by name with `result[name]`): theta_mean / theta_sd {name: (S,)}, theta_cov
    (S, d, d), marginals {name: (S, M_axis)}, x_mean (S, n_k), x_cov (S, n_k, n_k); decision
    (index of the first hypothesis to pass the threshold at a saved step, −1 if none) and
    decision_step (its 0-based step index, −1 if none); saved_steps (S,) 0-based indices.

    nonfinite (S, K) int: per saved step and hypothesis, the number of grid nodes whose filter
    has failed (log-likelihood NaN or ±inf, e.g. from overflow or a bad time step inside jit);
    such nodes are left out, so any count > 0 means the probabilities and moments are those of
    the remaining nodes (see `failed`). It is an array, so it survives jit and vmap over records.
    """

    probabilities: Float[Array, "S K"]
    log_evidence: Float[Array, "S K"]
    theta_mean: tuple
    theta_sd: tuple
    theta_cov: tuple
    marginals: tuple
    x_mean: tuple
    x_cov: tuple
    log_weights: tuple  # per hypothesis (S, M) when save_nodes, else None
    decision: Int[Array, ""]
    decision_step: Int[Array, ""]
    saved_steps: Int[Array, " S"]
    state: BankState  # final state: feed more data with `bank_update` or `continue_bank`
    nonfinite: Int[Array, "S K"]  # failed nodes per saved step and hypothesis
    names: tuple = eqx.field(static=True)

    def __getitem__(self, key: str | int) -> dict:
        """All per-hypothesis fields of hypothesis `key` (its name or index) as a dict."""
        k = hypothesis_index(self.names, key)
        return {
            "probability": self.probabilities[..., k],
            "log_evidence": self.log_evidence[..., k],
            "theta_mean": self.theta_mean[k],
            "theta_sd": self.theta_sd[k],
            "theta_cov": self.theta_cov[k],
            "marginals": self.marginals[k],
            "x_mean": self.x_mean[k],
            "x_cov": self.x_cov[k],
            "nonfinite": self.nonfinite[..., k],
        }

    @property
    def failed(self) -> Array:
        """(S,) bool: some node of some hypothesis has a non-finite log-likelihood."""
        return jnp.any(self.nonfinite > 0, axis=-1)


def _scan_record(state: BankState, ys, ts, dts, save_every: int, unroll: int, obs=None):
    """Scan the record; summaries after every `save_every` steps and after the last.

    `obs`: None (NaN = missing), True (complete record) or a boolean (T, m) of observed
    components (see `step_one`)."""
    T = ys.shape[0]
    plans = state.plans
    # the scan carries only the arrays: a model may hold callables (LinearGaussian)
    state, static = eqx.partition(state, eqx.is_array)
    scanned = obs is not None and obs is not True

    def step(st, inp):
        y, t, dt = inp[:3]
        o = inp[3] if scanned else obs
        return eqx.filter(advance(eqx.combine(st, static), y, t, dt, o), eqx.is_array), None

    local = any(p.regression for p in plans)

    def sub_block(st, inp):
        st = eqx.tree_at(lambda s: s.carries, st, with_local_sums(st.carries, True))
        st, _ = jax.lax.scan(step, st, inp, unroll=unroll)
        return eqx.tree_at(lambda s: s.carries, st, with_local_sums(st.carries, False)), None

    def block(st, inp):
        L = inp[0].shape[0]
        sub = _sub_length(L) if local else None
        if sub is None:
            st, _ = jax.lax.scan(step, st, inp, unroll=unroll)
        else:  # the data sums in sub-blocks (`with_local_sums`)
            parts = jax.tree.map(lambda a: a.reshape((L // sub, sub) + a.shape[1:]), inp)
            st, _ = jax.lax.scan(sub_block, st, parts)
        st = eqx.combine(st, static)
        summ = bank_summary(st)
        st = observe_decision(st, summ.probabilities)
        return eqx.filter(st, eqx.is_array), summ

    nblk, rem = divmod(T, save_every)
    outs = []
    xs = (ys, ts, dts, obs) if scanned else (ys, ts, dts)
    if nblk:
        head = jax.tree.map(
            lambda a: a[: nblk * save_every].reshape((nblk, save_every) + a.shape[1:]), xs
        )
        state, summ = jax.lax.scan(block, state, head)
        outs.append(summ)
    if rem:
        tail = jax.tree.map(lambda a: a[nblk * save_every :][None], xs)
        state, summ = jax.lax.scan(block, state, tail)
        outs.append(summ)
    summ = jax.tree.map(lambda *a: jnp.concatenate(a), *outs) if len(outs) > 1 else outs[0]
    return eqx.combine(state, static), summ


# Sub-blocks of the regression path's data sums: within one, s00 and s0 add plainly into
# local sums (≤ _SUB_MAX terms), which join the running sums in one compensated addition
_SUB_MIN, _SUB_MAX = 8, 256


def _sub_length(steps: int) -> int | None:
    """Sub-block length for blocks of `steps` steps (its largest divisor in [_SUB_MIN,
    _SUB_MAX]), or None when it has none (then every step's addition is compensated)."""
    for d in range(min(steps, _SUB_MAX), _SUB_MIN - 1, -1):
        if steps % d == 0:
            return d
    return None


def saved_indices(T: int, save_every: int) -> np.ndarray:
    """0-based steps after which a run over T steps saves: every save_every-th and the last."""
    saved = np.arange(save_every - 1, T, save_every)
    if T % save_every:
        saved = np.append(saved, T - 1)
    return saved


def _result(state: BankState, summ: BankSummary, saved) -> BankResult:
    hs = summ.hypotheses
    return BankResult(
        summ.probabilities,
        summ.log_evidence,
        tuple(h.theta_mean for h in hs),
        tuple(h.theta_sd for h in hs),
        tuple(h.theta_cov for h in hs),
        tuple(h.marginals for h in hs),
        tuple(h.x_mean for h in hs),
        tuple(h.x_cov for h in hs),
        tuple(h.log_weights for h in hs),
        state.decision,
        state.decision_step,
        jnp.asarray(saved),
        state,
        summ.nonfinite,
        tuple(p.label for p in state.plans),
    )


@eqx.filter_jit
def _run_jit(state, ys, ts, dts, save_every, unroll, obs=None):
    return _scan_record(state, ys, ts, dts, save_every, unroll, obs)


def _observed_mask(observed, ys):
    """Validate `observed` against ys (T, m): None, True, or a boolean (T,) / (T, m) mask.

    Where it declares a component observed, ys must not be NaN there: that is reported as an
    error (inside jit too) rather than passed on as a NaN log-evidence."""
    if observed is None:
        return None, ys
    T, m = ys.shape
    if observed is True:
        bad = jnp.isnan(ys)
        mask = True
    elif observed is False or isinstance(observed, bool | int | float | str):
        raise ValueError(f"observed must be None, True or a boolean mask, got {observed!r}")
    else:
        mask = jnp.asarray(observed)
        if mask.dtype != jnp.bool_:
            raise ValueError(f"observed must be a boolean mask, got dtype {mask.dtype}")
        if mask.ndim == 1 and m == 1:
            mask = mask[:, None]
        if mask.shape != (T, m):
            raise ValueError(f"observed must have shape ({T}, {m}), got {mask.shape}")
        bad = jnp.isnan(ys) & mask
        ys = jnp.where(mask, ys, jnp.nan)  # values outside the mask are never used
    ys = eqx.error_if(ys, jnp.any(bad), "ys holds NaN where `observed` declares it observed")
    return mask, ys


def run_bank(
    hypotheses: Sequence[Hypothesis],
    ys: Float[Array, "T m"],
    ts: Float[Array, " T"],
    *,
    save_every: int = 1,
    threshold: float = 0.99,
    prior_probs=None,
    floor: float = 0.0,
    structure: Structure | str = "auto",
    save_nodes: bool = False,
    chunk_size: int | None = None,
    unroll: int = 1,
    progress=None,
    on_nonfinite: str = "report",
    observed=None,
    **unexpected: Any,
) -> BankResult:
    """Run the adaptive bank (paper §3) over a record and return its saved summaries.

    One Kalman filter per (hypothesis, node); node log-weights log μ0 + Σ log L (eqs (5)-(6))
    normalised with log-sum-exp; per hypothesis the θ posterior mean and covariance (eq. (7);
    circular for angle axes), the mixture state mean and covariance (eq. (8)) and the
    log-evidence; hypothesis probabilities from prior_probs × evidence; the decision is the first
    hypothesis whose probability exceeds `threshold` at a saved step.

    ys: (T, m) or (T,) for m = 1, NaN = missing; ts: (T,). Summaries are saved after every
    `save_every` steps and after the last. `chunk_size` (a multiple of save_every) processes the
    record in time chunks through one compiled function, passing the carry on. `structure`
    (a `Structure` or its value): "auto" picks the fastest exact path, "shared" disables the
    regression path, "general" forces one independent filter per node. Works under jit and
    vmap (over records) and is differentiable w.r.t. data and grid node values. Grid
    refinement before the run is the refine layer's `adaptive_jax.run_refined`.

    `progress`: a callable (steps done, steps in all) called after each time chunk.

    Bad input. ts must be finite and strictly increasing and ys finite or NaN, with squares
    that do not overflow (±inf is refused, not read as missing: it is a fault, not a gap);
    concrete values that break this raise ValueError naming the argument and the index. Grid
    problems are refused by `Hypothesis`. Inside jit/vmap nothing can be refused by value:
    a node whose filter then fails (log-likelihood NaN or ±inf) is left out and counted in
    `result.nonfinite` (S, K). `on_nonfinite="raise"` turns any count > 0 into an error:
    FloatingPointError naming the hypotheses when the result is concrete, an `eqx.error_if`
    runtime error when traced; the default "report" only counts.

    `observed` declares the missing-data pattern instead of reading it from ys' NaNs: True
    (the record is complete) or a boolean (T, m) (or (T,) for m = 1) mask of observed
    components. A NaN in ys where `observed` says observed raises an error (also under jit);
    values outside the mask are ignored. Results equal those of the NaN-derived pattern, but
    the pattern no longer depends on ys: under `jax.vmap` over records sharing it (an
    unbatched mask, or True) every covariance-side quantity (P, Λ, K, log det Λ) and, on the
    regression path, the regressor columns' recursions and their sums are computed once for
    the whole batch, and each record carries only its data-dependent recursions.
    """
    if unexpected:
        _refuse_unexpected(unexpected)
    if int(save_every) != save_every or save_every < 1:
        raise ValueError(f"save_every must be a positive integer, got {save_every}")
    _check_on_nonfinite(on_nonfinite)
    check_record_values(ys, ts)  # refuse bad values before anything is compiled
    state = bank_init(
        hypotheses,
        prior_probs=prior_probs,
        threshold=threshold,
        floor=floor,
        structure=structure,
        save_nodes=save_nodes,
        dtype=record_dtype(ys),
    )
    ys, ts = as_records(ys, ts, state.plans[0].m)
    ys = ys.astype(state.log_prior_h.dtype)
    ts = ts.astype(state.log_prior_h.dtype)
    dts = time_steps(ts)
    state = eqx.tree_at(lambda s: s.t_prev, state, ts[0] - dts[0])
    return continue_bank(
        state, ys, ts, dts, save_every=save_every, chunk_size=chunk_size, unroll=unroll,
        progress=progress, on_nonfinite=on_nonfinite, observed=observed,
    )  # fmt: skip


def continue_bank(
    state: BankState,
    ys,
    ts,
    dts=None,
    *,
    save_every: int = 1,
    chunk_size: int | None = None,
    unroll: int = 1,
    start: int = 0,
    progress=None,
    on_nonfinite: str = "report",
    observed=None,
) -> BankResult:
    """Feed a further record segment to a bank state (the carry is passed on).

    `progress` (done, total) is called after each chunk, once its work is done; `observed` as
    in `run_bank`. Checks and failure reporting as in `run_bank`; ts[0] must also come after
    the state's last time, and given `dts` must be finite and positive (when concrete).
    """
    _check_on_nonfinite(on_nonfinite)
    ys, ts = as_records(ys, ts, state.plans[0].m)
    if dts is None:
        check_times(ts, before=state.t_prev)
    elif not isinstance(dts, jax.core.Tracer):
        d = np.asarray(dts, dtype=float)
        if d.shape != ts.shape or not np.all(np.isfinite(d) & (d > 0)):
            raise ValueError(f"dts must be {ts.shape[0]} finite positive steps, got {d}")
    dtype = state.log_prior_h.dtype
    ys, ts = ys.astype(dtype), ts.astype(dtype)
    obs, ys = _observed_mask(observed, ys)
    T = ys.shape[0]
    if dts is None:
        dts = jnp.concatenate([ts[:1] - state.t_prev, jnp.diff(ts)])
    if chunk_size is None:
        chunk_size = T  # one chunk: any save_every (the last step is saved too)
    elif int(chunk_size) != chunk_size or chunk_size < 1 or chunk_size % save_every:
        raise ValueError(f"chunk_size must be a positive multiple of save_every, got {chunk_size}")
    results = []
    for lo in range(0, T, chunk_size):
        hi = min(T, lo + chunk_size)
        o = obs if obs is None or obs is True else obs[lo:hi]
        state, summ = _run_jit(state, ys[lo:hi], ts[lo:hi], dts[lo:hi], save_every, unroll, o)
        results.append((summ, saved_indices(hi - lo, save_every) + lo + start))
        if progress is not None:
            jax.block_until_ready(state)  # dispatch is asynchronous: count finished work
            progress(hi, T)
    summ = jax.tree.map(lambda *a: jnp.concatenate(a), *[r[0] for r in results])
    saved = np.concatenate([r[1] for r in results])
    return _handle_nonfinite(_result(state, summ, saved), on_nonfinite)


def _refuse_unexpected(kwargs: dict):
    """A keyword `run_bank` does not take: `refine=` moved up to the refine layer (the bank
    never calls the layer above it), anything else is a plain typo."""
    if "refine" in kwargs:
        raise TypeError(
            "run_bank() takes no refine= argument: to refine the grids on the record and run "
            "the bank on the refined grids, call adaptive_jax.run_refined(hypotheses, ys, ts, "
            "...) (the refine layer)"
        )
    raise TypeError(f"run_bank() got unexpected keyword arguments {sorted(kwargs)}")


def _check_on_nonfinite(on_nonfinite):
    if on_nonfinite not in ("report", "raise"):
        raise ValueError(f"on_nonfinite must be 'report' or 'raise', got {on_nonfinite!r}")


def _handle_nonfinite(res: BankResult, on_nonfinite: str) -> BankResult:
    """`on_nonfinite="raise"`: refuse a result with failed nodes (see `run_bank`)."""
    if on_nonfinite == "report":
        return res
    bad = res.nonfinite
    if not isinstance(bad, jax.core.Tracer):
        counts = np.asarray(bad)
        if np.any(counts > 0):
            first = int(np.flatnonzero(np.any(counts > 0, axis=1))[0])
            step = int(np.asarray(res.saved_steps)[first])
            sizes = [p.Mc * p.Mm for p in res.state.plans]
            which = ", ".join(
                f"{name!r}: {int(c)} of {size}"
                for name, c, size in zip(res.names, counts[-1], sizes, strict=True)
                if c
            )
            raise FloatingPointError(
                f"non-finite log-likelihood at grid nodes (failed filters), first seen at saved "
                f"step {step}; "
                f"at the end, per hypothesis, {which}. Check ts (finite, increasing), ys (no "
                "overflow) and the grid (nodes inside the model's domain)"
            )
        return res
    probs = eqx.error_if(
        res.probabilities,
        jnp.any(bad > 0),
        "run_bank: non-finite log-likelihood at some grid nodes (failed filters); see "
        "result.nonfinite with on_nonfinite='report'",
    )
    return dataclasses.replace(res, probabilities=probs)


def record_dtype(ys) -> jnp.dtype:
    """The dtype a record runs in: its own floating dtype, else the default float."""
    dt = jnp.asarray(ys).dtype
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)
