"""Independent numpy references for the Kalman filter (no adaptive_jax kernels are used).

A model is given here as plain numpy callables / arrays, sampled at the measurement times:

    x_0 ~ N(x0, P0)
    x_i = Phi_i x_{i-1} + Gamma_i w_i
    y_i = H_i x_i + chi_i + Psi_i v_i

`sample_model` turns an adaptive_jax model into the per-step numpy matrices by calling only its
public `transition` / `observation` / `chi` / `initial` methods (the model definition), never the
filter kernels.
"""

from __future__ import annotations

import math

import numpy as np


def time_steps(ts):
    ts = np.asarray(ts, dtype=float)
    if ts.shape[0] < 2:
        return np.ones_like(ts)
    d = np.diff(ts)
    return np.concatenate([d[:1], d])


def sample_model(model, theta, ts):
    """Per-step numpy matrices (Phi, Gamma, H, Psi, chi: lists of length T) and x0, P0."""
    ts = np.asarray(ts, dtype=float)
    dts = time_steps(ts)
    Phis, Gammas, Hs, Psis, chis = [], [], [], [], []
    for t, dt in zip(ts, dts, strict=True):
        Phi, Gamma = model.transition(theta, t, dt)
        H, Psi = model.observation(theta, t)
        Phis.append(np.asarray(Phi, dtype=float))
        Gammas.append(np.asarray(Gamma, dtype=float))
        Hs.append(np.asarray(H, dtype=float))
        Psis.append(np.asarray(Psi, dtype=float))
        chis.append(np.asarray(model.chi(theta, t), dtype=float))
    x0, P0 = model.initial(theta)
    return dict(
        Phi=Phis,
        Gamma=Gammas,
        H=Hs,
        Psi=Psis,
        chi=chis,
        x0=np.asarray(x0, dtype=float),
        P0=np.asarray(P0, dtype=float),
    )


def loop_filter(mats, ys):
    """Textbook Kalman filter (standard update, explicit inverse) with NaN = missing component.

    Returns (log-likelihood, filtered means (T, n), filtered covariances (T, n, n)).
    """
    lls, means, covs = loop_filter_path(mats, ys)
    return (float(lls[-1]) if len(lls) else 0.0), means, covs


def joint_moments(mats):
    """Exact mean and covariance of the stacked states x_1:T and measurements y_1:T.

    Returns (mx (T, n), Pxx (T, n, n) marginal state covariances, my (T*m,), Syy (T*m, T*m)).
    """
    T = len(mats["Phi"])
    n = mats["x0"].shape[0]
    m = mats["H"][0].shape[0]
    mx = np.zeros((T, n))
    Px = np.zeros((T, n, n))
    x, P = mats["x0"], mats["P0"]
    for i in range(T):
        x = mats["Phi"][i] @ x
        P = mats["Phi"][i] @ P @ mats["Phi"][i].T + mats["Gamma"][i] @ mats["Gamma"][i].T
        mx[i], Px[i] = x, P
    my = np.concatenate([mats["H"][i] @ mx[i] + mats["chi"][i] for i in range(T)])
    Syy = np.zeros((T * m, T * m))
    for j in range(T):
        C = Px[j]  # Cov(x_i, x_j) for i >= j, propagated forward
        for i in range(j, T):
            if i > j:
                C = mats["Phi"][i] @ C
            block = mats["H"][i] @ C @ mats["H"][j].T
            if i == j:
                block = block + mats["Psi"][i] @ mats["Psi"][i].T
            Syy[i * m : (i + 1) * m, j * m : (j + 1) * m] = block
            Syy[j * m : (j + 1) * m, i * m : (i + 1) * m] = block.T
    return mx, Px, my, Syy


def dense_loglik(mats, ys):
    """log N(y_1:T; mu, Sigma) of the stacked observed components (NaN entries dropped)."""
    _, _, my, Syy = joint_moments(mats)
    y = np.asarray(ys, dtype=float).reshape(-1)
    obs = ~np.isnan(y)
    e = y[obs] - my[obs]
    S = Syy[np.ix_(obs, obs)]
    sign, logdet = np.linalg.slogdet(S)
    assert sign > 0
    return -0.5 * (e @ np.linalg.solve(S, e) + logdet + obs.sum() * np.log(2 * np.pi))


def random_model_arrays(rng, n, m, q=None, r=None, T=20):
    """Random well-conditioned time-varying model matrices as numpy arrays of shape (T, ...)."""
    q = n if q is None else q
    r = m if r is None else r
    A = rng.normal(size=(T, n, n))
    # scale to spectral radius < 1.1 to keep the process well behaved
    Phi = np.stack([a / max(1.0, np.max(np.abs(np.linalg.eigvals(a))) / 0.95) for a in A])
    Gamma = 0.5 * rng.normal(size=(T, n, q))
    H = rng.normal(size=(T, m, n))
    Psi = 0.3 * rng.normal(size=(T, m, r)) + 0.3 * np.eye(m, r)[None]
    chi = rng.normal(size=(T, m))
    x0 = rng.normal(size=n)
    L = rng.normal(size=(n, n))
    P0 = L @ L.T + 0.1 * np.eye(n)
    return dict(Phi=Phi, Gamma=Gamma, H=H, Psi=Psi, chi=chi, x0=x0, P0=P0)


# --------------------------------------------------------------------------------------------
# Bank references: many nodes, each an independent loop filter; weights and eqs (5)-(8) in numpy


def sample_model_batch(model, thetas, ts):
    """`sample_model` for many θ at once: thetas {name: (M,)} -> list of M matrix dicts.

    Calls only the model's public methods (jit + vmap over nodes and steps, for speed); the
    per-step matrices come back as numpy arrays of shape (T, ...).
    """
    import jax
    import jax.numpy as jnp

    ts_j = jnp.asarray(ts, dtype=float)
    dts_j = jnp.asarray(time_steps(ts))

    def one(theta):
        def at(t, dt):
            Phi, Gamma = model.transition(theta, t, dt)
            H, Psi = model.observation(theta, t)
            return Phi, Gamma, H, Psi, model.chi(theta, t)

        Phi, Gamma, H, Psi, chi = jax.vmap(at)(ts_j, dts_j)
        x0, P0 = model.initial(theta)
        return dict(Phi=Phi, Gamma=Gamma, H=H, Psi=Psi, chi=chi, x0=x0, P0=P0)

    thetas = {k: jnp.asarray(v, dtype=float) for k, v in thetas.items()}
    M = next(iter(thetas.values())).shape[0]
    out = jax.jit(jax.vmap(one))(thetas)
    out = {k: np.asarray(v, dtype=float) for k, v in out.items()}
    return [{k: v[j] for k, v in out.items()} for j in range(M)]


def loop_filter_path(mats, ys):
    """`loop_filter` that also returns the cumulative log-likelihood after every step.

    Returns (cumulative log-likelihoods (T,), filtered means (T, n), filtered covs (T, n, n)).
    """
    ys = np.asarray(ys, dtype=float)
    x = mats["x0"].copy()
    P = mats["P0"].copy()
    ll = 0.0
    lls, means, covs = [], [], []
    for i, y in enumerate(ys):
        Phi, Gamma = mats["Phi"][i], mats["Gamma"][i]
        H, Psi, chi = mats["H"][i], mats["Psi"][i], mats["chi"][i]
        x = Phi @ x
        P = Phi @ P @ Phi.T + Gamma @ Gamma.T
        obs = ~np.isnan(y)
        if obs.any():
            Ho = H[obs]
            Ro = (Psi @ Psi.T)[np.ix_(obs, obs)]
            e = y[obs] - Ho @ x - chi[obs]
            S = Ho @ P @ Ho.T + Ro
            Si = np.linalg.inv(S)
            K = P @ Ho.T @ Si
            x = x + K @ e
            P = P - K @ S @ K.T
            P = 0.5 * (P + P.T)
            _, logdet = np.linalg.slogdet(S)
            ll += -0.5 * (e @ Si @ e + logdet + obs.sum() * np.log(2 * np.pi))
        lls.append(ll)
        means.append(x.copy())
        covs.append(P.copy())
    return np.array(lls), np.array(means), np.array(covs)


def logsumexp(a, axis=None):
    """log Σ exp a in numpy (max-shifted)."""
    a = np.asarray(a, dtype=float)
    top = np.max(a, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    out = np.log(np.sum(np.exp(a - top), axis=axis, keepdims=True)) + top
    return np.squeeze(out, axis=axis) if axis is not None else out.reshape(())


def product_nodes(axes):
    """Nodes of the product grid of {name: 1-D axis} in C order: {name: (M,)}."""
    mesh = np.meshgrid(*[np.asarray(v, dtype=float) for v in axes.values()], indexing="ij")
    return {k: g.reshape(-1) for k, g in zip(axes, mesh, strict=True)}


def wrap(d, period):
    """Deviation wrapped to [-period/2, period/2)."""
    return np.mod(d + period / 2, period) - period / 2


def posterior_moments(w, nodes, periods=None):
    """Eq. (7) for weights w (..., M) over nodes {name: (M,)}: means, SDs, covariance (..., d, d).

    Angle parameters (periods {name: period}) get the circular mean atan2(Σ w sin, Σ w cos) and
    deviations wrapped about it.
    """
    periods = periods or {}
    means, devs = {}, []
    for k, v in nodes.items():
        if k in periods:
            c = 2 * np.pi / periods[k]
            mean = np.arctan2(w @ np.sin(c * v), w @ np.cos(c * v)) / c
            dev = wrap(v - mean[..., None], periods[k])
        else:
            mean = w @ v
            dev = v - mean[..., None]
        means[k] = mean
        devs.append(dev)
    D = np.stack(devs, -1)  # (..., M, d)
    cov = np.einsum("...m,...mi,...mj->...ij", w, D, D)
    sds = {k: np.sqrt(cov[..., i, i]) for i, k in enumerate(nodes)}
    return means, sds, cov


def bank_reference(hyps, ys, ts, prior_probs=None):
    """Brute-force bank: a Python loop of independent loop filters, one per (hypothesis, node).

    hyps: list of dicts with model, nodes {name: (M,)}, log_prior (M,) (default uniform), fixed
    {name: value}, periods {name: period}, shape (product grid shape, for marginals).
    Returns a dict: log_evidence (T, K), probabilities (T, K), hyps: per hypothesis a dict of
    log_weights (T, M) normalised, theta_mean / theta_sd {name: (T,)}, theta_cov (T, d, d),
    marginals {name: (T, M_axis)} (when shape is given), x_mean (T, n), x_cov (T, n, n).
    """
    ys = np.asarray(ys, dtype=float)
    if ys.ndim == 1:
        ys = ys[:, None]
    K = len(hyps)
    logZs, out = [], []
    for h in hyps:
        nodes = {k: np.asarray(v, dtype=float) for k, v in h["nodes"].items()}
        M = next(iter(nodes.values())).shape[0]
        lp = h.get("log_prior")
        lp = np.full(M, -np.log(M)) if lp is None else np.asarray(lp, dtype=float).reshape(-1)
        thetas = {**{k: np.full(M, float(v)) for k, v in h.get("fixed", {}).items()}, **nodes}
        runs = [loop_filter_path(mats, ys) for mats in sample_model_batch(h["model"], thetas, ts)]
        lls = np.stack([r[0] for r in runs], -1)  # (T, M)
        xs = np.stack([r[1] for r in runs], 1)  # (T, M, n)
        Ps = np.stack([r[2] for r in runs], 1)  # (T, M, n, n)
        logw = lp + lls
        logZ = logsumexp(logw, axis=-1)
        w = np.exp(logw - logZ[:, None])
        means, sds, cov = posterior_moments(w, nodes, h.get("periods"))
        x_mean = np.einsum("tm,tmi->ti", w, xs)
        x_cov = np.einsum("tm,tmij->tij", w, Ps + xs[..., :, None] * xs[..., None, :])
        x_cov = x_cov - x_mean[:, :, None] * x_mean[:, None, :]
        marg = {}
        if h.get("shape") is not None:
            shape = tuple(h["shape"])
            full = w.reshape((w.shape[0],) + shape)
            for a, k in enumerate(nodes):
                others = tuple(1 + j for j in range(len(shape)) if j != a)
                marg[k] = full.sum(axis=others)
        logZs.append(logZ)
        out.append(
            dict(
                log_weights=logw - logZ[:, None],
                theta_mean=means,
                theta_sd=sds,
                theta_cov=cov,
                marginals=marg,
                x_mean=x_mean,
                x_cov=x_cov,
            )
        )
    logZ = np.stack(logZs, -1)
    pp = np.full(K, 1.0 / K) if prior_probs is None else np.asarray(prior_probs, dtype=float)
    with np.errstate(divide="ignore"):
        logp = np.log(pp) + logZ
    probs = np.exp(logp - logsumexp(logp, axis=-1)[:, None])
    return dict(log_evidence=logZ, probabilities=probs, hyps=out)


def log_midpoints(lo, hi, num):
    """Geometric midpoints of `num` equal log-cells tiling [lo, hi]: cells = the bank's cells."""
    du = math.log(hi / lo) / num
    return np.exp(math.log(lo) + (np.arange(num) + 0.5) * du)


def white_sigma_quadrature(model, ys, ts, lo, hi, num):
    """Exact posterior of σ (white-noise SD, the only parameter, entering Ψ alone) under a
    log-uniform prior on [lo, hi], by the midpoint rule in log σ on `num` cells over the dense
    joint Gaussian: Σ_y(σ) = Σ_0 + σ² I. Returns (log-evidence, mean, SD)."""
    T = len(ys)
    mats = sample_model_batch(model, {"sigma": np.array([0.0, 0.77])}, ts)
    _, _, my, S0 = joint_moments(mats[0])
    lam, V = np.linalg.eigh(S0)
    z = V.T @ (np.asarray(ys, dtype=float) - my)

    def dense(sig):
        v = lam[None, :] + sig[:, None] ** 2
        return -0.5 * (np.sum(z**2 / v, 1) + np.sum(np.log(v), 1) + T * math.log(2 * math.pi))

    # the eigen-form must agree with the plain dense log-likelihood
    check = dense(np.array([0.77]))[0]
    direct = dense_loglik(mats[1], ys)
    assert abs(check - direct) <= 1e-12 * abs(direct), (check, direct)
    sig = log_midpoints(lo, hi, num)
    logw = dense(sig) - math.log(num)  # the prior is uniform in log σ
    logZ = float(logsumexp(logw))
    w = np.exp(logw - logZ)
    mean = float(w @ sig)
    return logZ, mean, math.sqrt(float(w @ (sig - mean) ** 2))


# --------------------------------------------------------------------------------------------
# Smoothing reference: the dense joint Gaussian posterior of the stacked state sequence


def dense_smoother(mats, ys):
    """E[x_i | y_1:T] and Cov(x_i | y_1:T) for every i, from the stacked joint Gaussian.

    Builds Cov(x_1:T) (Tn × Tn) from Cov(x_i, x_j) = Φ_i ⋯ Φ_{j+1} Cov(x_j) (i ≥ j), then
    conditions on the observed (non-NaN) components of y_1:T = H x + χ + Ψ v with one dense
    solve against Σ_yy (positive definite whenever the measurement noise is): no state
    covariance is ever inverted, so singular P0 and Q are fine. Returns means (T, n), covs
    (T, n, n).
    """
    T = len(mats["Phi"])
    n = mats["x0"].shape[0]
    m = mats["H"][0].shape[0]
    mx, Px, my, _ = joint_moments(mats)
    Sxx = np.zeros((T * n, T * n))
    for j in range(T):
        C = Px[j]
        for i in range(j, T):
            if i > j:
                C = mats["Phi"][i] @ C
            Sxx[i * n : (i + 1) * n, j * n : (j + 1) * n] = C
            Sxx[j * n : (j + 1) * n, i * n : (i + 1) * n] = C.T
    Hb = np.zeros((T * m, T * n))
    Rb = np.zeros((T * m, T * m))
    for i in range(T):
        Hb[i * m : (i + 1) * m, i * n : (i + 1) * n] = mats["H"][i]
        Rb[i * m : (i + 1) * m, i * m : (i + 1) * m] = mats["Psi"][i] @ mats["Psi"][i].T
    y = np.asarray(ys, dtype=float).reshape(-1)
    obs = ~np.isnan(y)
    Sxy = (Sxx @ Hb.T)[:, obs]
    Syy = (Hb @ Sxx @ Hb.T + Rb)[np.ix_(obs, obs)]
    gain = np.linalg.solve(Syy, Sxy.T).T
    mean = mx.reshape(-1) + gain @ (y[obs] - my[obs])
    cov = Sxx - gain @ Sxy.T
    covs = np.stack([cov[i * n : (i + 1) * n, i * n : (i + 1) * n] for i in range(T)])
    return mean.reshape(T, n), 0.5 * (covs + np.swapaxes(covs, 1, 2))


def smoothing_mixture_reference(hyps, ys, ts, prior_probs=None):
    """Brute-force smoothed mixture: one dense posterior per (hypothesis, node), weights from
    the dense log-likelihood of the whole record (eqs (5)-(6), (8) with i = T).

    hyps as for `bank_reference`. Returns dict: probabilities (K,), per hypothesis node means
    (M, T, n), node covs (M, T, n, n), x_mean (T, n), x_cov (T, n, n), and (when the state dims
    agree) the overall mean (T, n) and cov (T, n, n).
    """
    K = len(hyps)
    logZs, out = [], []
    for h in hyps:
        nodes = {k: np.asarray(v, dtype=float) for k, v in h["nodes"].items()}
        M = next(iter(nodes.values())).shape[0]
        lp = h.get("log_prior")
        lp = np.full(M, -np.log(M)) if lp is None else np.asarray(lp, dtype=float).reshape(-1)
        thetas = {**{k: np.full(M, float(v)) for k, v in h.get("fixed", {}).items()}, **nodes}
        mats = sample_model_batch(h["model"], thetas, ts)
        post = [dense_smoother(mt, ys) for mt in mats]
        logw = lp + np.array([dense_loglik(mt, ys) for mt in mats])
        logZ = logsumexp(logw)
        w = np.exp(logw - logZ)
        xs = np.stack([p[0] for p in post])  # (M, T, n)
        Ps = np.stack([p[1] for p in post])
        x_mean = np.einsum("m,mti->ti", w, xs)
        d = xs - x_mean[None]
        x_cov = np.einsum("m,mtij->tij", w, Ps + d[..., :, None] * d[..., None, :])
        logZs.append(logZ)
        out.append(dict(node_means=xs, node_covs=Ps, x_mean=x_mean, x_cov=x_cov))
    logZ = np.array(logZs)
    pp = np.full(K, 1.0 / K) if prior_probs is None else np.asarray(prior_probs, dtype=float)
    with np.errstate(divide="ignore"):
        logp = np.log(pp) + logZ
    probs = np.exp(logp - logsumexp(logp))
    res = dict(probabilities=probs, hyps=out)
    if len({o["x_mean"].shape[1] for o in out}) == 1:
        mean = sum(probs[k] * out[k]["x_mean"] for k in range(K))
        cov = sum(
            probs[k]
            * (
                out[k]["x_cov"]
                + (out[k]["x_mean"] - mean)[..., :, None] * (out[k]["x_mean"] - mean)[..., None, :]
            )
            for k in range(K)
        )
        res.update(mean=mean, cov=cov)
    return res


def loop_smoother(mats, ys):
    """Textbook Rauch–Tung–Striebel smoother in a Python loop (filter as `loop_filter_path`,
    gain C_i = P_i Φ_{i+1}ᵀ pinv(P_{i+1|i})). Returns (log-likelihood, smoothed means (T, n),
    smoothed covs (T, n, n))."""
    ys = np.asarray(ys, dtype=float)
    T = len(ys)
    x, P = mats["x0"].copy(), mats["P0"].copy()
    ll = 0.0
    xf, Pf, Ppred = [], [], []
    for i, y in enumerate(ys):
        Phi, Gamma = mats["Phi"][i], mats["Gamma"][i]
        H, Psi, chi = mats["H"][i], mats["Psi"][i], mats["chi"][i]
        x = Phi @ x
        P = Phi @ P @ Phi.T + Gamma @ Gamma.T
        Ppred.append(P.copy())
        obs = ~np.isnan(y)
        if obs.any():
            Ho = H[obs]
            e = y[obs] - Ho @ x - chi[obs]
            S = Ho @ P @ Ho.T + (Psi @ Psi.T)[np.ix_(obs, obs)]
            Si = np.linalg.inv(S)
            K = P @ Ho.T @ Si
            x = x + K @ e
            P = P - K @ S @ K.T
            P = 0.5 * (P + P.T)
            ll += -0.5 * (e @ Si @ e + np.linalg.slogdet(S)[1] + obs.sum() * np.log(2 * np.pi))
        xf.append(x.copy())
        Pf.append(P.copy())
    xs, Ps = [None] * T, [None] * T
    xs[-1], Ps[-1] = xf[-1], Pf[-1]
    for i in range(T - 2, -1, -1):
        Phi = mats["Phi"][i + 1]
        C = Pf[i] @ Phi.T @ np.linalg.pinv(Ppred[i + 1])
        xs[i] = xf[i] + C @ (xs[i + 1] - Phi @ xf[i])
        Ps[i] = Pf[i] + C @ (Ps[i + 1] - Ppred[i + 1]) @ C.T
    return ll, np.array(xs), np.array(Ps)


def loop_smoothing_mixture(model, nodes, ys, ts, log_prior=None, fixed=None):
    """Mixture over nodes {name: (M,)} of `loop_smoother` moments with the full-record weights
    (eqs (5)-(6), (8) at i = T). Returns (mean (T, n), cov (T, n, n))."""
    nodes = {k: np.asarray(v, dtype=float) for k, v in nodes.items()}
    M = next(iter(nodes.values())).shape[0]
    lp = np.full(M, -np.log(M)) if log_prior is None else np.asarray(log_prior, dtype=float)
    thetas = {**{k: np.full(M, float(v)) for k, v in (fixed or {}).items()}, **nodes}
    ys = np.asarray(ys, dtype=float)
    ys = ys[:, None] if ys.ndim == 1 else ys
    runs = [loop_smoother(mt, ys) for mt in sample_model_batch(model, thetas, ts)]
    logw = lp + np.array([r[0] for r in runs])
    w = np.exp(logw - logsumexp(logw))
    xs = np.stack([r[1] for r in runs])
    Ps = np.stack([r[2] for r in runs])
    mean = np.einsum("m,mti->ti", w, xs)
    d = xs - mean[None]
    return mean, np.einsum("m,mtij->tij", w, Ps + d[..., :, None] * d[..., None, :])
