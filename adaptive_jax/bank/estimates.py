"""Estimates without knowing the true hypothesis: the most probable one's, and the model
average over the hypotheses that share a parameter or a state component."""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Int

from .run import BankResult
from .summary import wrap


class SharedEstimates(eqx.Module):
    """Estimates of the parameters and state components that several hypotheses share, at
    each saved step (leading axis S), without knowing which hypothesis is true.

    most_probable (S,): index of the most probable hypothesis (the paper's rule: report its
    estimate). `best_*`: that hypothesis' estimate; `average_*`: the model average over the
    hypotheses that have the quantity, weights Pr(h_k | Y) renormalised over them:
    mean m̄ = Σ p_k m_k (circular for angle axes: atan2(Σ p_k sin m_k, Σ p_k cos m_k)),
    variance Σ p_k (s_k² + (m_k − m̄)²) (deviations wrapped for angles); states alike with
    covariances Σ p_k (P_k + (x_k − x̄)(x_k − x̄)ᵀ). Parameters {name: (S,)}; states
    (S, n_s) and (S, n_s, n_s) over `state_names`. A quantity the most probable hypothesis
    lacks is NaN in `best_*`.
    """

    most_probable: Int[Array, " S"]
    best_theta_mean: dict
    best_theta_sd: dict
    average_theta_mean: dict
    average_theta_sd: dict
    best_x_mean: Array
    best_x_cov: Array
    average_x_mean: Array
    average_x_cov: Array
    param_names: tuple = eqx.field(static=True)
    state_names: tuple = eqx.field(static=True)


def shared_estimates(
    result: BankResult,
    params: Sequence[str] | None = None,
    states: dict | None = None,
) -> SharedEstimates:
    """The most probable hypothesis' estimates and the model average (`SharedEstimates`) of
    the parameters and states the hypotheses of a `run_bank` result share.

    params: grid parameter names (default: those on every hypothesis' grid); each must be on
    at least one. states: {label: per-hypothesis state index, or None where a hypothesis lacks
    the component}, an explicit mapping; default: the common layout, components 0 … n − 1
    with n the smallest state dimension, labelled "x0", "x1", … (hypotheses built as sums of
    the same leading components share them position by position). Traceable (under jit/vmap).
    Raises ValueError for a name no hypothesis has, or a mapping of the wrong length or range.
    """
    K = len(result.names)
    plans = result.state.plans
    if params is None:
        params = [n for n in plans[0].names if all(n in p.names for p in plans)]
    params = tuple(params)
    for n in params:
        if not any(n in p.names for p in plans):
            raise ValueError(f"params: no hypothesis has a parameter {n!r}")
    if states is None:
        n_min = min(p.n for p in plans)
        states = {f"x{i}": (i,) * K for i in range(n_min)}
    states = {k: tuple(v) for k, v in states.items()}
    for k, v in states.items():
        if len(v) != K:
            raise ValueError(f"states[{k!r}] must give one index (or None) per hypothesis, got {v}")
        for j, i in enumerate(v):
            if i is not None and not 0 <= int(i) < plans[j].n:
                raise ValueError(
                    f"states[{k!r}][{j}] must be in [0, {plans[j].n}) or None, got {i}"
                )
    probs = result.probabilities  # (S, K)
    best = jnp.argmax(probs, axis=-1)
    S = probs.shape[0]
    dtype = probs.dtype
    nan = jnp.full((S,), jnp.nan, dtype)

    def pick(stack):  # (S, K, ...) -> (S, ...) at the most probable hypothesis
        idx = best.reshape((S, 1) + (1,) * (stack.ndim - 2))
        return jnp.take_along_axis(stack, idx, axis=1)[:, 0]

    bm, bs, am, asd = {}, {}, {}, {}
    for n in params:
        has = [n in p.names for p in plans]
        period = next(p.periods[p.names.index(n)] for p in plans if n in p.names)
        m = jnp.stack([result.theta_mean[k][n] if has[k] else nan for k in range(K)], 1)
        s = jnp.stack([result.theta_sd[k][n] if has[k] else nan for k in range(K)], 1)
        w = probs * jnp.asarray(has, dtype)
        w = w / jnp.sum(w, axis=1, keepdims=True)
        m0 = jnp.where(jnp.asarray(has), m, 0.0)
        s0 = jnp.where(jnp.asarray(has), s, 0.0)
        if period is None:
            mean = jnp.sum(w * m0, 1)
            dev = m0 - mean[:, None]
        else:
            a = m0 * (2 * math.pi / period)
            mean = jnp.arctan2(jnp.sum(w * jnp.sin(a), 1), jnp.sum(w * jnp.cos(a), 1))
            mean = mean * (period / (2 * math.pi))
            dev = wrap(m0 - mean[:, None], period)
        am[n] = mean
        asd[n] = jnp.sqrt(jnp.sum(w * (s0**2 + dev**2), 1))
        bm[n] = pick(m)
        bs[n] = pick(s)
    names = tuple(states)
    ns = len(names)
    xm = jnp.full((S, K, ns), jnp.nan, dtype)
    xc = jnp.full((S, K, ns, ns), jnp.nan, dtype)
    have = np.zeros((K, ns), bool)
    for k in range(K):
        idx = [states[c][k] for c in names]
        for a, i in enumerate(idx):
            if i is None:
                continue
            have[k, a] = True
            xm = xm.at[:, k, a].set(result.x_mean[k][:, int(i)])
            for b, j in enumerate(idx):
                if j is not None:
                    xc = xc.at[:, k, a, b].set(result.x_cov[k][:, int(i), int(j)])
    if ns:
        w = probs[:, :, None] * jnp.asarray(have, dtype)[None]  # (S, K, ns)
        w = w / jnp.sum(w, axis=1, keepdims=True)
        x0 = jnp.where(jnp.asarray(have)[None], xm, 0.0)
        xbar = jnp.sum(w * x0, 1)
        dx = jnp.where(jnp.asarray(have)[None], x0 - xbar[:, None, :], 0.0)
        c0 = jnp.where(jnp.asarray(have[:, :, None] & have[:, None, :])[None], xc, 0.0)
        # pairwise weights: the renormalised weight of hypotheses holding both components
        wp = probs[:, :, None, None] * jnp.asarray(have[:, :, None] & have[:, None, :], dtype)
        wp = wp / jnp.sum(wp, axis=1, keepdims=True)
        xcov = jnp.sum(wp * (c0 + dx[..., :, None] * dx[..., None, :]), 1)
    else:
        xbar = jnp.zeros((S, 0), dtype)
        xcov = jnp.zeros((S, 0, 0), dtype)
    return SharedEstimates(best, bm, bs, am, asd, pick(xm), pick(xc), xbar, xcov, params, names)
