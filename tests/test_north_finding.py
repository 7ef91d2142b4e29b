"""The paper's example, small versions of the accuracy claims (full study: benchmarks/).

Tolerances come from the Monte Carlo standard error: with R independent runs, the relative SE
of an RMSE (and of RMSE / RMS SD) at one time is about 1/sqrt(2R).
"""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_jax import baselines
from adaptive_jax.apps import north_finding as nf
from adaptive_jax.apps import north_finding_mc as nfm

R = 32
SE = 1 / math.sqrt(2 * R)

SMALL = dict(duration_s=60.0, n_heading=90, n_sigma_w=8, n_markov_sigma=6, n_markov_tau=6)


@pytest.fixture(scope="module")
def wiener_study():
    cfg = nf.NorthFinding(**SMALL)
    # the adaptive-KF baselines are not looked at here (the CLI test below runs them)
    return cfg, nfm.run_study(cfg, R, seed=3, batch=16, baselines=False)


def test_exact_bound_equals_independent_wiener_bound():
    # two independent computations of the Cramér–Rao bound: jacfwd of the library's Kalman
    # innovations vs the scalar-filter + Woodbury implementation in baselines
    cfg = nf.NorthFinding(duration_s=20.0)
    ours = np.asarray(nf.heading_bound(cfg))
    ref = np.asarray(
        baselines.heading_bound(
            cfg.times(), cfg.amplitude, cfg.omega, cfg.sigma_v, cfg.sigma_w, cfg.bias_sd
        )
    )
    np.testing.assert_allclose(ours[50:], ref[50:], rtol=1e-8)


def test_adaptive_accuracy_near_bound_and_calibrated(wiener_study):
    cfg, runs = wiener_study
    s = nf.summarise(cfg, runs)
    t = s["time_s"]
    for i in (int(np.searchsorted(t, 30.0)), len(t) - 1):
        ratio = s["adaptive_rmse_deg"][i] / s["bound_deg"][i]
        assert ratio < 1.15 + 3 * SE, (t[i], ratio)
        calib = s["adaptive_rmse_deg"][i] / s["adaptive_rms_sd_deg"][i]
        assert abs(calib - 1) < 3 * SE, (t[i], calib)
    # the bound is a bound: the adaptive estimate cannot beat it by more than MC noise
    assert s["adaptive_rmse_deg"][-1] > (1 - 3 * SE) * s["bound_deg"][-1]
    # LSQ on [cos, sin, 1] is clearly worse under a Wiener drift (about 1.4x the bound)
    assert s["lsq_rmse_deg"][-1] > s["adaptive_rmse_deg"][-1]
    assert np.all(np.abs(runs["error_deg"]) <= 180.0)
    # σ_w is learned: posterior mean within a grid spacing of the truth on average
    sw = np.mean(runs["sigma_w_mean"][:, -1])
    assert abs(math.log(sw / cfg.sigma_w)) < math.log(10) * 2 / (cfg.n_sigma_w - 1)


def test_wiener_structure_identified(wiener_study):
    cfg, runs = wiener_study
    # over 60 s (the full 300 s study decides in >= 95 % of runs, see benchmarks/) the Wiener
    # truth already gets the larger share of probability on average
    p_true = runs["probabilities"][:, -1, cfg.true_index]
    assert np.mean(p_true) > 0.5


def test_markov_structure_identified_and_lsq_nearly_efficient():
    cfg = nf.NorthFinding(drift="markov", **SMALL)
    runs = nfm.run_study(cfg, 16, seed=5, batch=16, baselines=False)
    s = nf.summarise(cfg, runs)
    assert s["decided_true_fraction"][-1] >= 0.9
    # stationary drift: LSQ is nearly as good as the adaptive estimate
    se = 1 / math.sqrt(2 * 16)
    assert s["lsq_rmse_deg"][-1] < (1.2 + 3 * se) * s["adaptive_rmse_deg"][-1]


WRAP_HEADINGS_DEG = (-179.5, 179.5, 0.2, 359.8)


@pytest.fixture(scope="module")
def wrap_runs():
    """One record per heading near the wrap point (the same noise), estimated in one
    vmapped, compiled call."""
    cfg = nf.NorthFinding(duration_s=30.0, n_heading=90, n_sigma_w=6, hypotheses="wiener")
    Ks = jnp.radians(jnp.asarray(WRAP_HEADINGS_DEG))
    model = cfg.truth_model()
    key = jax.random.PRNGKey(12)

    def one(K):
        _, ys = nf.simulate(model, {"K": K}, key, cfg.times())
        return nf.estimate_run(cfg, K, ys[:, 0])

    return jax.jit(jax.vmap(one))(Ks)


@pytest.mark.parametrize("i", range(len(WRAP_HEADINGS_DEG)), ids=map(str, WRAP_HEADINGS_DEG))
def test_headings_near_the_wrap_point(wrap_runs, i):
    err = np.asarray(wrap_runs["error_deg"][i])
    assert np.all(np.abs(err) <= 180.0)
    assert abs(err[-1]) < 4 * float(wrap_runs["sd_deg"][i, -1]) + 2.0


def test_refined_job_calibrates_sigma_w_where_its_coarse_grid_cannot():
    """`NorthFinding(refine=True)` in a small study (the Wiener hypothesis, the default 300 s
    and 24 σ_w nodes, 90 headings): every run refines its σ_w grid on its own record (code 0),
    and the refined σ_w posterior is calibrated at the end of the record (RMSE / RMS SD
    within 3 Monte Carlo SEs of 1), while the same runs on the coarse grid, whose nodes lie
    several posterior SDs apart at 300 s, are not (benchmarks: 0.96 against 1.66 over 512
    runs). The refined axis has as many nodes as the coarse one: with 8 coarse nodes its 6
    inner nodes lie 3 SDs apart, too few for the quadrature (ratio 0.5)."""
    R2 = 16
    se = 1 / math.sqrt(2 * R2)
    kw = dict(duration_s=300.0, n_heading=90, hypotheses="wiener")
    ratios = {}
    for refine in (True, False):
        cfg = nf.NorthFinding(**kw, refine=refine)
        runs = nfm.run_study(cfg, R2, seed=5, batch=16, baselines=False)
        s = nf.summarise(cfg, runs)
        ratios[refine] = s["sigma_w_rmse"][-1] / s["sigma_w_rms_sd"][-1]
        if refine:
            assert np.all(np.asarray(runs["refine_result_wiener"]) == 0)
            assert s["refine_result_counts"]["wiener"] == {"successful": R2}
    assert abs(ratios[True] - 1) < 3 * se, ratios
    assert abs(ratios[False] - 1) > 3 * se, ratios


def test_cli_small_job_writes_table_plot_and_json(tmp_path, capsys):
    from adaptive_jax.apps.cli import main

    plot = tmp_path / "nf.png"
    js = tmp_path / "nf.json"
    # the Wiener hypothesis alone: the same command (both hypotheses go through the same code,
    # tested at a small grid above) with a sixth of the default bank to compile and run
    rc = main(
        ["north-finding", "--duration", "20", "--runs", "2", "--plot", str(plot),
         "--json", str(js), "--quiet", "--hypotheses", "wiener"]
    )  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "adaptive RMSE" in out and "bound" in out
    assert plot.stat().st_size > 10_000
    data = json.loads(js.read_text())
    per = data["per_step"]
    for key in (
        "time_s",
        "adaptive_rmse_deg",
        "adaptive_rms_sd_deg",
        "lsq_rmse_deg",
        "lsq_trend_rmse_deg",
        "bound_deg",
        "sigma_w_posterior_mean",
        "true_hypothesis_probability_mean",
        "decided_true_fraction",
    ):
        assert len(per[key]) == 20, key
    assert data["settings"]["duration_s"] == 20.0


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="duration_s"):
        nf.NorthFinding(duration_s=-1)
    with pytest.raises(ValueError, match="drift"):
        nf.NorthFinding(drift="pink")
    with pytest.raises(ValueError, match="latitude"):
        nf.NorthFinding(latitude_deg=90)
    assert nf.NorthFinding(sigma_w=1.0).check_grid()


@pytest.mark.parametrize("omega", [0.0, 36000.0, -18000.0, float("nan"), float("inf")])
def test_config_refuses_a_rotation_that_hides_the_heading(omega):
    with pytest.raises(ValueError, match="omega_deg_s"):
        nf.NorthFinding(omega_deg_s=omega)


def test_summary_keeps_count_of_runs_left_out():
    """A run whose error is not finite is left out of that RMS and counted, never silently."""
    cfg = nf.NorthFinding(duration_s=3.0)
    S = len(nf.saved_times(cfg))
    err = np.full((4, S), 2.0)
    err[1, -1] = np.nan
    runs = {k: err.copy() for k in nf_keys()}
    runs["sigma_w_mean"] = np.full((4, S), cfg.sigma_w)
    runs["probabilities"] = np.full((4, S, 2), 0.5)
    runs["decision"] = np.full(4, -1)
    runs["decision_step"] = np.full(4, -1)
    out = nf.summarise(cfg, runs, bound_rad=np.ones(cfg.num_steps))
    assert out["runs"] == 4
    np.testing.assert_allclose(out["adaptive_rmse_deg"], 2.0)  # over the 3 finite runs
    assert out["excluded_runs"]["error_deg"] == 1


def nf_keys():
    return (
        "error_deg", "sd_deg", "lsq_error_deg", "lsq_trend_error_deg", "lsq_sd_deg",
        "map_error_deg", "map_sd_deg", "true_hyp_error_deg", "true_hyp_sd_deg", "sigma_w_sd",
    )  # fmt: skip
