"""The gyro-identification, own-model and potential-accuracy notebooks at their small sizes
(ADAPTIVE_JAX_NOTEBOOK_SMALL), each in its own kernel (`test_notebooks.run_notebook`): they
run end to end, and the numbers they show agree with independent references (a direct
Allan-deviation sum, the Allan variance of the identified model from its covariance matrix,
loop Kalman filters, Monte Carlo)."""

import numpy as np
import pytest
from test_notebooks import run_notebook


def _adev_direct(y, m):
    """Overlapping Allan deviation at m samples from the block sums, plainly."""
    c = np.concatenate([[0.0], np.cumsum(y - y.mean())])
    d = (c[2 * m :] - 2 * c[m:-m] + c[: -2 * m]) / m
    return np.sqrt(0.5 * np.mean(d**2))


def _model_avar(theta, q_var, rate, m):
    """Allan variance of WN (+ quantisation) + RW + GM at m samples: ½ aᵀ Σ a with a the
    difference of two adjacent m-sample means and Σ the covariance of 2m samples (a bias or
    the random walk's start cancel, as Σ a = 0)."""
    i = np.arange(2 * m)
    a = np.where(i < m, -1.0, 1.0) / m
    S = (theta.get("sigma_wn", 0.0) ** 2 + q_var) * np.eye(2 * m)
    if "sigma_rw" in theta:
        S += theta["sigma_rw"] ** 2 * np.minimum.outer(i + 1, i + 1)
    for s, t in (("sigma_gm", "tau_gm"), ("sigma_gm2", "tau_gm2")):
        if s in theta:
            S += theta[s] ** 2 * np.exp(-np.abs(np.subtract.outer(i, i)) / (rate * theta[t]))
    return 0.5 * a @ S @ a


def test_gyro_identification_notebook():
    run_notebook("gyro_identification.ipynb", "test_notebooks_models:check_gyro_identification")


def check_gyro_identification(ns: dict) -> None:
    raw, ident, best = ns["raw"], ns["ident"], ns["best"]
    # the data's Allan deviation it plots
    for k in (0, 5, len(ns["taus_raw"]) // 2):
        m = int(round(ns["taus_raw"][k] * ns["RATE"]))
        assert ns["adev_raw"][k] == pytest.approx(_adev_direct(raw, m), rel=1e-9)
    # the identified model's Allan deviation, from its covariance matrix
    f = ident.rate_hz
    for tau in ns["taus"][:: max(1, len(ns["taus"]) // 6)][:6]:
        m = int(round(tau * f))
        if m > 400:
            continue
        want = np.sqrt(_model_avar(ident.theta[best], ident.quantisation_sd**2, f, m))
        k = int(np.flatnonzero(np.isclose(ns["taus"], tau))[0])
        assert ns["model"][best][k] == pytest.approx(want, rel=1e-9)
    # the model explains the record: data / model ADEV within a factor of 1.5 everywhere
    assert 0.6 < ns["ratio"].min() and ns["ratio"].max() < 1.5
    # the white-noise density in deg/√h from the block means' variance (white at 1 Hz)
    arw = ns["phys"]["arw_deg_sqrt_h"]
    assert arw == pytest.approx(_adev_direct(raw, int(ns["RATE"])) * 60, rel=0.15)
    assert ns["b_sensor"][-1] > ns["b_paper"][-1]


def test_own_model_notebook():
    run_notebook("own_model.ipynb", "test_notebooks_models:check_own_model")


def check_own_model(ns: dict) -> None:
    """The user-written CV and Singer models in the bank equal loop Kalman filters over every
    node; the simulation check the notebook prints agrees with the model within Monte Carlo
    error; the decision rule matches the reference probabilities."""
    import reference as ref

    hyps = [
        dict(
            model=h.model,
            nodes={k: np.asarray(v) for k, v in h.nodes().items()},
            log_prior=np.asarray(h.log_prior).reshape(-1),
        )
        for h in ns["hyps"]
    ]
    for r, y in ((ns["r_man"], ns["y_man"]), (ns["r_cv"], ns["y_cv"])):
        want = ref.bank_reference(hyps, np.asarray(y), np.asarray(ns["ts"]))
        np.testing.assert_allclose(np.asarray(r.probabilities), want["probabilities"], atol=1e-9)
        for k in range(2):
            np.testing.assert_allclose(
                np.asarray(r.x_mean[k]), want["hyps"][k]["x_mean"], atol=1e-7
            )
        crossed = np.flatnonzero(want["probabilities"].max(-1) > 0.99)
        assert int(r.decision_step) == (int(crossed[0]) if crossed.size else -1)
    # the simulated state SDs against the numpy covariance: |z| below a 4-sigma bound (240
    # values), the mean normalised innovation within 4 SE of 1
    assert np.abs(ns["z_sd"]).max() < 4.0
    assert abs(ns["nis"].mean() - 1) < 4 * np.sqrt(2 / ns["nis"].size)


def test_potential_accuracy_notebook():
    run_notebook("potential_accuracy.ipynb", "test_notebooks_models:check_potential_accuracy")


def check_potential_accuracy(ns: dict) -> None:
    """At the end of its small record: the Cramér–Rao bound it plots equals the dense
    Gaussian's Fisher information μ'ᵀ Σ⁻¹ μ' (Σ the stacked measurements' covariance), and
    the exact LSQ RMSE equals a Monte Carlo over the exactly Gaussian LSQ coefficients
    (β̂ = S⁻¹ Xᵀ y with y ~ N(μ, Σ)), within 4 standard errors."""
    import reference as ref

    cfg = ns["cfg"]
    t = np.asarray(ns["ts"])
    Ks = np.asarray(ns["Ks"])
    mats = ref.sample_model(cfg.truth_model(), {"K": 0.0}, t)
    _, _, _, S = ref.joint_moments(mats)  # Σ does not depend on K (K enters χ only)
    A, om = cfg.amplitude, cfg.omega
    Si = np.linalg.inv(S)
    J = [(A * np.sin(om * t + K)) @ Si @ (A * np.sin(om * t + K)) for K in Ks]
    bound_deg = np.degrees(np.sqrt(np.mean(1.0 / np.asarray(J))))
    assert ns["bound"][-1] == pytest.approx(bound_deg, rel=1e-6)
    rng = np.random.default_rng(0)
    for name, trend in (("LSQ [cos, sin, 1]", False), ("LSQ [cos, sin, 1, t]", True)):
        cols = [np.cos(om * t), np.sin(om * t), np.ones_like(t)]
        X = np.stack(cols + ([(t - t[0]) / (t[-1] - t[0])] if trend else []), 1)
        W = np.linalg.solve(X.T @ X, X.T)[:2]  # (â, b̂) = W y
        C = W @ S @ W.T
        e2, var = [], []
        for K in Ks:
            ab = rng.multivariate_normal(W @ (A * np.cos(om * t + K)), C, size=100_000)
            e = ref.wrap(np.arctan2(-ab[:, 1], ab[:, 0]) - K, 2 * np.pi)
            e2.append(np.mean(e**2))
            var.append(np.var(e**2) / e.size)
        want, se = np.mean(e2), np.sqrt(np.sum(var)) / len(Ks)
        got = np.radians(ns["curves"][name][0][-1]) ** 2
        assert abs(got - want) < 4 * se, (name, got, want, se)
