"""The plotting helpers draw labelled, lettered panels from bank-shaped arrays and refuse
arrays of the wrong shape (Agg backend, small synthetic inputs: cheap)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from adaptive_jax import plotting as pl  # noqa: E402


def test_axis_helpers_label_their_axes():
    t = np.arange(1, 51, dtype=float)
    p = np.stack([1 - 0.5 / t, 0.5 / t], axis=1)
    fig, ax = plt.subplots(2, 3, constrained_layout=True)
    ax = pl.panel_letters(ax)
    pl.plot_probabilities(ax[0], t, p, ["a", "b"], decision_time=20.0, threshold=0.99)
    pl.plot_theta(ax[1], t, 2 + 1 / t, 1 / t, truth=2.0, label="σ", unit="deg/s", logy=True)
    w = np.exp(-np.add.outer(np.linspace(-3, 3, 5) ** 2, np.linspace(-3, 3, 4) ** 2))
    im = pl.plot_grid_weights(ax[2], np.arange(1, 6.0), np.logspace(0, 1, 4), w, logy=True,
                              xlabel="K, deg", ylabel="σ_w, deg/s", truth=(3, 2))  # fmt: skip
    pl.plot_accuracy(ax[3], t, 1 / np.sqrt(t), 1.1 / np.sqrt(t), bound=0.9 / np.sqrt(t),
                     label="K", unit="deg")  # fmt: skip
    pl.plot_calibration(ax[4], t, np.ones_like(t), 0.8 * np.ones_like(t), 1.2 * np.ones_like(t))
    pl.plot_nees(ax[5], t, np.full_like(t, 2.0), dof=2, runs=100)
    pl.caption(fig, "settings line")
    assert [a.get_title(loc="left")[:3] for a in ax] == [f"({c})" for c in "abcdef"]
    for a in ax:
        assert a.get_xlabel() and a.get_ylabel(), a
    assert ax[1].get_ylabel() == "σ, deg/s" and ax[1].get_yscale() == "log"
    assert len(ax[0].get_lines()) == 4  # two hypotheses, threshold, decision
    # the weights image: log10 relative to the largest, clipped at -4 decades
    arr = np.asarray(im.get_array()).reshape(4, 5)
    assert arr.max() == 0.0 and arr.min() >= -4.0
    assert arr[0, 0] == pytest.approx(max(np.log10(w[0, 0] / w.max()), -4.0))
    # the NEES interval is the chi-square one: 100 runs × 2 dof
    from scipy.stats import chi2

    span = ax[5].patches[0]
    assert span.get_y() == pytest.approx(chi2.ppf(0.025, 200) / 100)
    assert span.get_y() + span.get_height() == pytest.approx(chi2.ppf(0.975, 200) / 100)
    assert fig._supxlabel.get_text() == "settings line"
    plt.close(fig)


def test_axis_helpers_refuse_bad_shapes():
    fig, ax = plt.subplots()
    t = np.arange(5.0)
    with pytest.raises(ValueError, match="probabilities"):
        pl.plot_probabilities(ax, t, np.ones((4, 2)), ["a", "b"])
    with pytest.raises(ValueError, match="mean and sd"):
        pl.plot_theta(ax, t, np.ones(5), np.ones(4))
    with pytest.raises(ValueError, match="weights"):
        pl.plot_grid_weights(ax, np.arange(3.0), np.arange(2.0), np.ones((2, 3)))
    plt.close(fig)


def test_north_finding_figure_has_four_lettered_panels(tmp_path):
    t = np.arange(1, 3001) * 0.01
    ts = np.arange(1, 31, dtype=float)
    real = {
        "t_s": t, "y": np.sin(t), "signal": np.cos(t), "bias_plus_drift": 0 * t,
        "saved_t_s": ts, "adaptive_error_deg": 90 / ts, "adaptive_sd_deg": 100 / ts,
        "lsq_error_deg": 120 / ts, "lsq_trend_error_deg": -120 / ts,
        "probabilities": np.stack([1 - 0.5 / ts, 0.5 / ts], 1), "names": ["wiener", "markov"],
        "decision_time_s": 12.0, "threshold": 0.99,
    }  # fmt: skip
    summary = {
        "time_s": ts, "adaptive_rmse_deg": 10 / ts, "adaptive_rms_sd_deg": 11 / ts,
        "lsq_rmse_deg": 12 / ts, "lsq_trend_rmse_deg": 13 / ts, "bound_deg": 9 / ts, "runs": 3,
    }  # fmt: skip
    fig = pl.north_finding_figure(None, real, summary, title="t", caption_text="cap")
    axes = fig.axes
    assert [a.get_title(loc="left")[:3] for a in axes] == ["(a)", "(b)", "(c)", "(d)"]
    assert axes[0].get_title(loc="left") == "(a) one realisation" and not axes[0].get_title()
    # the heading-error panel shows the first seconds: ±90° at t = 1 s is inside the limits
    lo, hi = axes[1].get_ylim()
    assert lo <= -120 and hi >= 120 and axes[1].get_yscale() == "symlog"
    assert axes[2].get_ylabel() == "probability"
    plt.close(fig)
    pl.north_finding_figure(tmp_path / "nf.png", real, summary)
    assert (tmp_path / "nf.png").stat().st_size > 10_000
