"""Per-hypothesis posterior summaries at one step: θ moments (eq. (7)), the state mixture
(eq. (8)), the log-evidence and marginal weights, from the carry of one sub-bank."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Int

from .. import _kalman as kf
from .._numerics import normalise_log_weights
from .plans import NodeArrays, Plan, to_grid_order
from .step import node_logw


def wrap(d, period):
    """d wrapped into [−period/2, period/2] (deviations on a circular axis)."""
    return d - period * jnp.round(d / period)


class HypothesisSummary(eqx.Module):
    """Posterior summary of one hypothesis at one step (arrays gain a leading step axis in runs)."""

    log_evidence: Array  # () log Σ_j μ0^{kj} L^{kj}
    theta_mean: dict  # name -> ()  (circular mean for angle axes)
    theta_sd: dict  # name -> ()
    theta_cov: Array  # (d, d) over `names`, deviations wrapped for angle axes
    marginals: dict  # name -> (M_axis,) marginal posterior weights (product grids)
    x_mean: Array  # (n,) mixture mean, eq. (8)
    x_cov: Array  # (n, n) mixture covariance, eq. (8)
    log_weights: Array | None  # (M,) normalised log-weights in grid order, when asked
    nonfinite: Int[Array, ""]  # nodes whose log-likelihood is NaN or ±inf (left out of all sums)


def summarise(plan: Plan, arrs: NodeArrays, carry, save_nodes: bool) -> HypothesisSummary:
    """The posterior summary of one hypothesis from its carry (`save_nodes`: also the
    normalised node log-weights in grid order)."""
    # Every grid parameter varies along one side of the (Mc, Mm) layout only (a covariance
    # parameter with c, a mean parameter with m), so its moments need the marginal weights
    # on that side and, between the two sides, one contraction μ d_m per pair; on the
    # regression path the mixture moments of the state follow from per-covariance-node
    # contractions of μ with the regression coefficients (`_regression_state_moments`).
    # Deviations are centred before they are squared (two-pass, for float32).
    logw, ok = node_logw(plan, arrs, carry)
    # (Mc, Mm), sums to 1; NaN everywhere when no node is usable (every filter failed), so
    # that θ and x read NaN, not a confident 0 ± 0
    mu, logZ = normalise_log_weights(logw)
    mu_c, mu_m = jnp.sum(mu, 1), jnp.sum(mu, 0)
    means, sds, devs = {}, {}, []
    for i, (k, vals, trig, period) in enumerate(
        zip(plan.names, arrs.node_values, arrs.node_trig, plan.periods, strict=True)
    ):
        on_c = i in plan.cov_axes
        wts = mu_c if on_c else mu_m

        def side(a, on_c=on_c):
            return a[:, 0] if on_c else a[0, :]

        v = side(vals)
        if period is None:
            mean = _dot(wts, v)
            dev = v - mean
        else:
            mean = jnp.arctan2(_dot(wts, side(trig[0])), _dot(wts, side(trig[1])))
            mean = mean * (period / (2 * math.pi))
            dev = wrap(v - mean, period)
        means[k] = mean
        devs.append((on_c, dev))
    cov = _side_cov(mu, mu_c, mu_m, devs)
    for i, k in enumerate(plan.names):
        sds[k] = jnp.sqrt(jnp.maximum(cov[i, i], 0.0))
    # failed nodes carry weight 0 but may hold NaN states: keep 0 × NaN out of the sums
    okc = jnp.any(ok, 1)
    Ps = jnp.where(okc, carry.P, 0.0)
    if plan.regression:
        x_mean, x_cov = _regression_state_moments(plan, arrs, carry, mu, mu_c, okc)
    else:
        xs = jnp.where(ok, carry.x, 0.0)
        x_mean = _moments(mu, [xs[i] for i in range(plan.n)])
        x_cov = _weighted_cov(mu, [xs[i] - x_mean[i] for i in range(plan.n)])
    marg = plan.layout.marginals(mu)
    if plan.n:
        x_cov = x_cov + jnp.sum(mu_c * Ps, -1)
    lw = None
    if save_nodes:
        lw = to_grid_order(plan, logw - logZ)
    nonfinite = jnp.sum(~ok).astype(jnp.int32)
    return HypothesisSummary(
        logZ, means, sds, cov, marg, x_mean, kf.symmetrize(x_cov), lw, nonfinite
    )


def _dot(a, b):
    return jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST)


def _side_cov(mu, mu_c, mu_m, devs):
    """Σ μ d_i d_j over the nodes for deviations d_i given on one side each: (on_c, (Mc,))
    or (False, (Mm,)); same side: one weighted sum, across: d_cᵀ μ d_m."""
    d = len(devs)
    if d == 0:
        return jnp.zeros((0, 0), mu.dtype)
    rows = [[None] * d for _ in range(d)]
    hp = jax.lax.Precision.HIGHEST
    for i, (ci, di) in enumerate(devs):
        for j in range(i, d):
            cj, dj = devs[j]
            if ci == cj:
                val = _dot(mu_c if ci else mu_m, di * dj)
            elif ci:
                val = _dot(di, jnp.matmul(mu, dj, precision=hp))
            else:
                val = _dot(dj, jnp.matmul(mu, di, precision=hp))
            rows[i][j] = rows[j][i] = val
    return jnp.stack([jnp.stack(r) for r in rows])


def _regression_state_moments(plan: Plan, arrs: NodeArrays, carry, mu, mu_c, okc):
    """Mixture mean and spread of the node state means x_cm = x̂_d,c − X_c g_cm (eq. (8)
    without the Σ μ P term), from per-covariance-node contractions over the mean nodes:
    ḡ_c = Σ_m μ_cm g_cm / μ_c, x̄_c = x̂_d,c − X_c ḡ_c, x̄ = Σ_c μ_c x̄_c and
    Σ_cm μ_cm (x_cm − x̄)(x_cm − x̄)ᵀ = Σ_c μ_c (x̄_c − x̄)(x̄_c − x̄)ᵀ + Σ_c X_c M_c X_cᵀ with
    M_c = Σ_m μ_cm (g_cm − ḡ_c)(g_cm − ḡ_c)ᵀ (both terms sums of centred squares)."""
    xd = jnp.where(okc, carry.xd, 0.0)  # (n, Mc)
    X = jnp.where(okc, carry.X, 0.0)  # (n, p, Mc)
    G = arrs.G  # (p, Mc, Mm)
    p = plan.p
    safe = jnp.where(mu_c > 0, mu_c, 1.0)
    gbar = jnp.stack([jnp.sum(mu * G[k], 1) for k in range(p)]) / safe if p else G[:, :, 0]
    xc = xd - kf.mv(X, gbar)  # (n, Mc)
    x_mean = jnp.stack([_dot(mu_c, xc[i]) for i in range(plan.n)])
    a = xc - x_mean[:, None]
    dg = [G[k] - gbar[k][:, None] for k in range(p)]
    M = (
        jnp.stack([jnp.stack([jnp.sum(mu * dg[k] * dg[l], 1) for l in range(p)]) for k in range(p)])
        if p
        else jnp.zeros((0, 0) + mu_c.shape, mu.dtype)
    )
    spread = jnp.sum(mu_c * a[:, None] * a[None, :] + kf.mm(kf.mm(X, M), kf.mT(X)), -1)
    return x_mean, spread


def _moments(mu, feats):
    """Σ μ f over all nodes for each array f of a list (shaped like μ): one contraction."""
    if not feats:
        return jnp.zeros(0, mu.dtype)
    F = jnp.stack([jnp.broadcast_to(f, mu.shape) for f in feats]).reshape(len(feats), -1)
    return jnp.matmul(F, mu.reshape(-1), precision=jax.lax.Precision.HIGHEST)


def _weighted_cov(mu, devs):
    """Σ μ d_i d_j over all nodes, for a list of deviation arrays shaped like μ."""
    d = len(devs)
    if d == 0:
        return jnp.zeros((0, 0), mu.dtype)
    D = jnp.stack([jnp.broadcast_to(v, mu.shape) for v in devs]).reshape(d, -1)
    C = jnp.matmul(D * mu.reshape(-1), D.T, precision=jax.lax.Precision.HIGHEST)
    return kf.symmetrize(C)
