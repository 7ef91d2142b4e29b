"""The paper-example, streaming and Monte Carlo notebooks at their small sizes
(ADAPTIVE_JAX_NOTEBOOK_SMALL), each in its own kernel (`test_notebooks.run_notebook`): they
run end to end, and the numbers they show agree with
independent references (a loop of numpy Kalman filters over every node, numpy least squares,
the chi-square interval)."""

import numpy as np
import pytest
import reference as ref
from test_notebooks import run_notebook


def _bank_reference(hyps, ys, ts):
    return ref.bank_reference(
        [
            dict(
                model=h.model,
                nodes={k: np.asarray(v) for k, v in h.nodes().items()},
                log_prior=np.asarray(h.log_prior).reshape(-1),
                fixed=h.fixed,
                periods={n: p for n, p in zip(h.names, h.periods, strict=True) if p is not None},
            )
            for h in hyps
        ],
        np.asarray(ys),
        np.asarray(ts),
    )


def test_north_finding_notebook():
    run_notebook("north_finding.ipynb", "test_notebooks_paper:check_north_finding")


def check_north_finding(ns: dict) -> None:
    """The bank's probabilities and heading posterior equal the loop-filter bank; the LSQ
    heading error it plots equals numpy's least squares on the same record."""
    res, cfg = ns["res"], ns["cfg"]
    want = _bank_reference(ns["hyps"], ns["ys"], ns["ts"])
    steps = np.asarray(res.saved_steps)
    np.testing.assert_allclose(
        np.asarray(res.probabilities), want["probabilities"][steps], rtol=0, atol=1e-9
    )
    wh = want["hyps"][0]
    for k in ("K", "sigma_w"):
        np.testing.assert_allclose(
            np.asarray(res.theta_sd[0][k]), wh["theta_sd"][k][steps], rtol=1e-7
        )
    dK = ref.wrap(np.asarray(res.theta_mean[0]["K"]) - wh["theta_mean"]["K"][steps], 2 * np.pi)
    assert np.max(np.abs(dK)) < 1e-8
    # LSQ [cos, sin, 1] on run 0 (the same record: key fold_in(0, 0)) at the last step
    t = np.asarray(ns["ts_r"])
    X = np.stack([np.cos(cfg.omega * t), np.sin(cfg.omega * t), np.ones_like(t)], 1)
    a, b, _ = np.linalg.lstsq(X, np.asarray(ns["ys_r"]), rcond=None)[0]
    err = np.degrees(ref.wrap(np.arctan2(-b, a) - float(ns["K_true"]), 2 * np.pi))
    assert float(ns["real"]["lsq_error_deg"][-1]) == pytest.approx(err, abs=1e-6)
    assert np.allclose(ns["ys_r"], np.asarray(ns["ys"]))  # the one record is run 0


def test_streaming_notebook():
    run_notebook("streaming.ipynb", "test_notebooks_paper:check_streaming")


def check_streaming(ns: dict) -> None:
    """Sample by sample, the stream reaches the loop-filter bank's posterior, and its decision
    moment is the first step at which the reference's top probability passes 0.99."""
    want = _bank_reference(ns["hyps"], ns["ys"], ns["cfg"].times())
    final = ns["final"]
    np.testing.assert_allclose(
        np.asarray(final.probabilities), want["probabilities"][-1], rtol=0, atol=1e-9
    )
    for k, h in enumerate(want["hyps"]):
        assert float(final.hypotheses[k].theta_sd["K"]) == pytest.approx(
            h["theta_sd"]["K"][-1], rel=1e-7
        )
    crossed = np.flatnonzero(want["probabilities"].max(-1) > 0.99)
    assert int(ns["state"].decision_step) == (int(crossed[0]) if crossed.size else -1)
    assert ns["d_p"] < 1e-12 and ns["d_K"] < 1e-9
    # the logged series is the one plotted: one row per summary, probabilities summing to 1
    assert ns["log"]["p"].shape == (len(ns["log"]["t"]), 2)
    np.testing.assert_allclose(ns["log"]["p"].sum(-1), 1.0, atol=1e-12)


def test_montecarlo_notebook():
    # on two XLA CPU devices, as `adaptive-jax montecarlo` runs a study on a 2-core host: the
    # notebook's refined study deadlocked there while the runs axis was one program
    # partitioned over the devices (now one program per device)
    run_notebook("montecarlo_study.ipynb", "test_notebooks_paper:check_montecarlo", devices=2)


def check_montecarlo(ns: dict) -> None:
    """Run 0 of the coarse fixed study equals the loop-filter bank on its record (state
    model average, s posterior); the RMSE, ratio and NEES the notebook plots are the numpy
    statistics of the per-run outputs, with the chi-square NEES interval."""
    import jax
    from scipy.stats import chi2

    assert jax.local_device_count() == 2  # the studies ran over two devices
    study = ns["first"]
    th, x, y = ns["draw"](jax.random.fold_in(ns["key"], 0))
    want = _bank_reference(ns["hypotheses"](ns["N_COARSE"]), y, ns["ts"])
    idx = np.asarray(ns["saved"])
    p = want["probabilities"][idx]
    xm = sum(p[:, k] * want["hyps"][k]["x_mean"][idx, 0] for k in range(2))
    run0 = {k: np.asarray(v[0]) for k, v in study.per_run.items()}
    np.testing.assert_allclose(run0["x_err"], xm - np.asarray(x)[idx, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(run0["s_sd"], want["hyps"][0]["theta_sd"]["s"][idx], rtol=1e-7)
    np.testing.assert_allclose(np.asarray(run0["probabilities"]), p, rtol=0, atol=1e-9)
    R = ns["RUNS"]
    for q, (ek, sk) in {"s": ("s_err", "s_sd"), "τ": ("tau_err", "tau_sd")}.items():
        e, sd = np.asarray(study.per_run[ek]), np.asarray(study.per_run[sk])
        st = study.quantities[q]
        np.testing.assert_allclose(st["rmse"], np.sqrt(np.mean(e**2, 0)), rtol=1e-12)
        np.testing.assert_allclose(st["rms_sd"], np.sqrt(np.mean(sd**2, 0)), rtol=1e-12)
        ok = np.all(sd > 0, axis=0)
        np.testing.assert_allclose(st["nees"][ok], np.mean(e**2 / sd**2, 0)[ok], rtol=1e-10)
    lo, hi = chi2.ppf([0.025, 0.975], R) / R
    assert study.quantities["s"]["nees_lo"][-1] == pytest.approx(lo, rel=1e-6)
    assert study.quantities["s"]["nees_hi"][-1] == pytest.approx(hi, rel=1e-6)
    assert all(r.runs == R for r in ns["studies"].values())
