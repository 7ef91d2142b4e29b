"""The bank state and the streaming API: `bank_init`, `bank_update` (one measurement at a
time, compiled), `bank_summary` (hypothesis probabilities and per-hypothesis posteriors,
eqs (6)-(8)), the probability floor and the threshold decision."""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from .._grid import Hypothesis
from .._numerics import logsumexp as _safe_lse
from .plans import Plan, Structure, make_plans, node_arrays, without_pdf
from .step import init_carry, node_logw, step_one
from .summary import summarise


@eqx.filter_jit
def _build(h: Hypothesis, plan: Plan, dtype_name: str):
    """The arrays and initial carry of one hypothesis, compiled once per model structure and
    grid size (evaluated op by op, the vmaps over the nodes cost 10-20 ms per `bank_init`)."""
    arrs = node_arrays(h, plan, jnp.dtype(dtype_name))
    return arrs, init_carry(plan, arrs)


class BankState(eqx.Module):
    """Everything the bank carries between measurements (a pytree; see `bank_init`)."""

    plans: tuple = eqx.field(static=True)
    arrays: tuple  # NodeArrays per hypothesis
    carries: tuple  # carry per hypothesis
    log_prior_h: Array  # (K,) log prior probability of each hypothesis
    log_offset: Array  # (K,) shifts from the probability floor
    step: Int[Array, ""]  # measurements processed
    t_prev: Array  # () time of the last measurement
    decision: Int[Array, ""]  # −1 until a hypothesis passes the threshold
    decision_step: Int[Array, ""]  # step index (0-based) of that crossing, −1 if none
    threshold: Array
    floor: float = eqx.field(static=True)
    save_nodes: bool = eqx.field(static=True)


def bank_init(
    hypotheses: Sequence[Hypothesis],
    *,
    prior_probs=None,
    threshold: float = 0.99,
    floor: float = 0.0,
    t0=0.0,
    structure: Structure | str = "auto",
    dtype=None,
    save_nodes: bool = False,
) -> BankState:
    """Build the bank for a list of hypotheses (priors over nodes and over hypotheses).

    `t0` is the time of the initial state x_0 (the first measurement's step is t_1 − t0).
    `floor` > 0 keeps every hypothesis probability at least `floor` (against lock-out); then the
    top probability cannot exceed 1 − (K−1)·floor, which `threshold` must respect.
    """
    hyps = list(hypotheses) if not isinstance(hypotheses, Hypothesis) else [hypotheses]
    if not hyps:
        raise ValueError("hypotheses must hold at least one Hypothesis")
    K = len(hyps)
    if not isinstance(t0, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(t0, float))):
        raise ValueError(f"t0 must be a finite time, got {t0}")
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)
    plans = make_plans(hyps, structure, dtype)
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold must be in (0, 1], got {threshold}")
    if not 0.0 <= floor < 1.0 / K:
        raise ValueError(f"floor must be in [0, 1/K) = [0, {1 / K:.3g}), got {floor}")
    if floor > 0 and threshold > 1 - (K - 1) * floor:
        raise ValueError(
            f"threshold {threshold} cannot be reached under floor {floor}: the top probability "
            f"is capped at 1 - (K-1)*floor = {1 - (K - 1) * floor:.6g}"
        )
    if prior_probs is None:
        lph = jnp.full((K,), -math.log(K), dtype)
    else:
        pp = np.asarray(prior_probs, dtype=float)
        if pp.shape != (K,) or np.any(pp < 0) or not abs(pp.sum() - 1) < 1e-9:
            raise ValueError(f"prior_probs must be {K} non-negative numbers summing to 1, got {pp}")
        with np.errstate(divide="ignore"):
            lph = jnp.asarray(np.log(pp), dtype)
    arrays, carries = [], []
    for h, plan in zip(hyps, plans, strict=True):
        arrs, carry = _build(without_pdf(h), plan, jnp.dtype(dtype).name)
        arrays.append(arrs)
        carries.append(carry)
    if len({p.m for p in plans}) != 1:
        raise ValueError(f"hypotheses must share the measurement dim, got {[p.m for p in plans]}")
    return BankState(
        tuple(plans),
        tuple(arrays),
        tuple(carries),
        lph,
        jnp.zeros((K,), dtype),
        jnp.zeros((), jnp.int32),
        jnp.asarray(t0, dtype),
        jnp.asarray(-1, jnp.int32),
        jnp.asarray(-1, jnp.int32),
        jnp.asarray(threshold, dtype),
        float(floor),
        save_nodes,
    )


def advance(state: BankState, y, t, dt, obs=None) -> BankState:
    """Every sub-bank one step on (`step_one`), then the probability floor (no decision)."""
    carries = tuple(
        step_one(p, a, c, y, t, dt, obs)
        for p, a, c in zip(state.plans, state.arrays, state.carries, strict=True)
    )
    state = eqx.tree_at(
        lambda s: (s.carries, s.step, s.t_prev), state, (carries, state.step + 1, t)
    )
    if state.floor > 0:
        state = _apply_floor(state)
    return state


def _log_evidence(state: BankState):
    return jnp.stack(
        [
            _safe_lse(node_logw(p, a, c)[0])
            for p, a, c in zip(state.plans, state.arrays, state.carries, strict=True)
        ]
    )


def _apply_floor(state: BankState) -> BankState:
    logp = state.log_prior_h + _log_evidence(state) + state.log_offset
    logp = logp - _safe_lse(logp)
    p = jnp.exp(logp)
    # project onto {q >= floor, Σq = 1}: floored ones at the floor, the rest scaled down
    # (max-then-renormalise would leave them at floor/(1 + floor), below the floor)
    low = p < state.floor
    for _ in range(p.shape[0]):
        rest = jnp.sum(jnp.where(low, 0.0, p))
        scale = (1 - jnp.sum(low) * state.floor) / jnp.where(rest > 0, rest, 1.0)
        q = jnp.where(low, state.floor, p * scale)
        low = low | (q < state.floor)
    shift = jnp.where(p > 0, jnp.log(q) - jnp.where(p > 0, logp, 0.0), 0.0)
    return eqx.tree_at(lambda s: s.log_offset, state, state.log_offset + shift)


class BankSummary(eqx.Module):
    """The bank's output at one step (or, in `BankResult`, stacked over saved steps)."""

    probabilities: Array  # (K,) Pr(h_k | Y_i)
    log_evidence: Array  # (K,) log p(Y_i | h_k)
    hypotheses: tuple  # HypothesisSummary per hypothesis
    nonfinite: Array  # (K,) int: nodes of h_k whose log-likelihood is non-finite (failed)


def bank_summary(state: BankState) -> BankSummary:
    """Hypothesis probabilities, log-evidences and per-hypothesis posteriors (eqs (7)-(8)).

    `nonfinite[k]` counts the nodes of h_k whose filter has failed (log-likelihood NaN or
    ±inf); they are left out of every sum, so while any count is > 0 the probabilities compare
    what is left of the hypotheses. With every node of a hypothesis failed its evidence is
    −inf and its θ and x moments NaN; with every hypothesis failed the probabilities are NaN.
    """
    hs = tuple(
        summarise(p, a, c, state.save_nodes)
        for p, a, c in zip(state.plans, state.arrays, state.carries, strict=True)
    )
    logZ = jnp.stack([h.log_evidence for h in hs])
    logp = state.log_prior_h + logZ + state.log_offset
    probs = jnp.exp(logp - _safe_lse(logp))
    return BankSummary(probs, logZ, hs, jnp.stack([h.nonfinite for h in hs]))


def observe_decision(state: BankState, probs) -> BankState:
    """Record the first hypothesis whose probability passes the threshold (and its step)."""
    crossed = (state.decision < 0) & (jnp.max(probs) > state.threshold)
    decision = jnp.where(crossed, jnp.argmax(probs).astype(jnp.int32), state.decision)
    when = jnp.where(crossed, state.step - 1, state.decision_step)
    return eqx.tree_at(lambda s: (s.decision, s.decision_step), state, (decision, when))


@eqx.filter_jit
def bank_update(state: BankState, y, t, dt=None) -> BankState:
    """Feed one measurement y (m,) taken at time t (step dt, default t − previous t).

    Compiled, so nothing is refused by value: NaN in y is missing; a time step that is not
    finite and positive, or a y that overflows, makes the filters of the nodes it breaks fail,
    and `bank_summary(state).nonfinite` counts them.
    """
    y = jnp.atleast_1d(jnp.asarray(y, state.log_prior_h.dtype))
    m = state.plans[0].m
    if y.shape != (m,):
        raise ValueError(f"y must have shape ({m},), got {y.shape}")
    t = jnp.asarray(t, state.t_prev.dtype)
    dt = t - state.t_prev if dt is None else jnp.asarray(dt, t.dtype)
    state = advance(state, y, t, dt)
    return observe_decision(state, bank_summary(state).probabilities)
