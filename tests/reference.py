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
    ys = np.asarray(ys, dtype=float)
    x = mats["x0"].copy()
    P = mats["P0"].copy()
    ll = 0.0
    means, covs = [], []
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
        means.append(x.copy())
        covs.append(P.copy())
    return ll, np.array(means), np.array(covs)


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
