"""The plotting helpers draw labelled, lettered panels from bank-shaped arrays and refuse
arrays of the wrong shape (Agg backend, small synthetic inputs: cheap)."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from adaptive_jax.apps import plotting as pl  # noqa: E402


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


def _fake_summary(runs=50, S=20):
    """The shape of `MonteCarloResult.summary()` for two units, one bound, hypotheses."""
    t = list(np.arange(1, S + 1) * 0.5)
    one = [1.0] * S

    def q(r):
        return {"count": [runs] * S, "rmse": list(r / np.sqrt(t)), "sd_count": [runs] * S,
                "rms_sd": list(1.1 * r / np.sqrt(t)), "ratio": [0.9] * S, "ratio_lo": [0.75] * S,
                "ratio_hi": [1.1] * S, "nees_count": [runs] * S, "nees": one,
                "excluded": {"error_nonfinite": [0] * S}}  # fmt: skip

    p = np.stack([1 - 0.4 / np.asarray(t), 0.4 / np.asarray(t)], 1)
    return {
        "runs": runs, "hash": "0123456789abcdef",
        "settings": {"problem": "toy", "seed": 3, "config": {"duration_s": 10.0, "n": 7}},
        "metrics": {"dt": 0.5, "quantities": {"K": {"unit": "deg"}, "s": {"unit": "deg/s"},
                                              "lsq": {"unit": "deg"}}},
        "time": t, "quantities": {"K": q(2.0), "s": q(0.01), "lsq": q(3.0)},
        "hypotheses": ["wiener", "markov"], "probability_mean": p.tolist(),
        "decided_fraction": (p > 0.9).astype(float).tolist(),
        "extra": {"bounds": {"K": list(1.5 / np.sqrt(t))}, "bound_label": "Cramér–Rao bound",
                  "exact_rmse": {"lsq_rmse_deg": list(3.0 / np.sqrt(t))}},
    }  # fmt: skip


def test_montecarlo_figure_panels(tmp_path):
    """The report figure: a lettered accuracy panel per unit (RMSE, RMS SD, the bound, the
    exact RMSE), calibration with its interval, NEES with the χ² interval, hypotheses, and
    the settings in the caption."""
    from scipy.stats import chi2

    fig = pl.montecarlo_figure(None, _fake_summary())
    axes = [a for a in fig.axes if a.get_visible() and a.axison]
    titles = [a.get_title(loc="left") for a in axes]
    assert [s[:3] for s in titles] == [f"({c})" for c in "abcde"], titles
    assert "calibration" in titles[2] and "NEES" in titles[3] and "hypotheses" in titles[4]
    assert axes[0].get_ylabel() == "RMSE / RMS SD, deg"
    assert axes[1].get_ylabel() == "RMSE / RMS SD, deg/s"
    for a in axes:
        assert a.get_xlabel() == "t, s" and a.get_ylabel()
    # (a): K and lsq RMSE + RMS SD, K's bound, lsq's exact RMSE
    assert len(axes[0].get_lines()) == 6
    leg = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert "Cramér–Rao bound" in leg and "lsq exact RMSE" in leg
    # (c) the MC interval is shaded; (d) the NEES interval is χ²(50) / 50
    assert len(axes[2].collections) == 3
    span = axes[3].patches[0]
    assert span.get_y() == pytest.approx(chi2.ppf(0.025, 50) / 50)
    assert span.get_y() + span.get_height() == pytest.approx(chi2.ppf(0.975, 50) / 50)
    # (e) mean probabilities and decided fractions of both hypotheses
    assert len(axes[4].get_lines()) == 4
    cap = fig._supxlabel.get_text()
    assert cap.startswith("50 runs, settings hash 0123456789ab") and "duration_s = 10" in cap
    plt.close(fig)
    pl.montecarlo_figure(tmp_path / "mc.png", _fake_summary())
    assert (tmp_path / "mc.png").stat().st_size > 20_000


@pytest.mark.parametrize("lo, hi", [(0.2, 0.25), (0.199, 0.2005), (0.04, 0.25)])
def test_narrow_log_axis_has_distinct_plain_labels(lo, hi):
    """A log axis spanning under two decades is labelled with plain numbers, none twice
    (matplotlib's own labels repeat "2×10⁻¹" on such axes)."""
    t = np.arange(1, 21.0)
    fig, ax = plt.subplots()
    pl.plot_accuracy(ax, t, np.linspace(lo, hi, 20), label="x")
    fig.canvas.draw()
    labels, values = [], []
    for tick in ax.yaxis.get_major_ticks() + ax.yaxis.get_minor_ticks():
        text = tick.label1.get_text()
        if text and tick.label1.get_visible():
            labels.append(text)
            values.append(tick.get_loc())
    assert len(labels) >= 2 and len(set(labels)) == len(labels), labels
    for text, v in zip(labels, values, strict=True):  # plain, and the value it names
        assert "times" not in text and float(text) == pytest.approx(v, rel=5e-3)
    plt.close(fig)


def test_montecarlo_figure_minimal_study():
    """One quantity without a computed SD, no hypotheses, no saved times: one panel."""
    e = {"count": [5] * 4, "rmse": [1.0, 0.5, 0.4, 0.3]}
    summary = {"runs": 5, "settings": {}, "metrics": {"dt": None, "quantities": {"e": {}}},
               "time": None, "quantities": {"e": e}}  # fmt: skip
    fig = pl.montecarlo_figure(None, summary)
    axes = [a for a in fig.axes if a.axison]
    assert len(axes) == 1 and axes[0].get_xlabel() == "saved step"
    assert axes[0].get_ylabel() == "RMSE / RMS SD" and fig._supxlabel.get_text() == "5 runs"
    plt.close(fig)


def test_log_labels_on_a_users_loglog():
    """`log_labels` on a user's own loglog axes: distinct plain labels on both narrow axes."""
    fig, ax = plt.subplots()
    x = np.array([125.0, 250, 500, 1000, 2000])
    ax.loglog(x, 0.28 * np.sqrt(125 / x))
    pl.log_labels(ax)
    fig.canvas.draw()
    for axis in (ax.xaxis, ax.yaxis):
        lo, hi = sorted(axis.get_view_interval())
        labels = [t.label1.get_text() for t in axis.get_major_ticks() + axis.get_minor_ticks()
                  if t.label1.get_text() and lo <= t.get_loc() <= hi]  # fmt: skip
        assert len(labels) >= 2 and len(set(labels)) == len(labels), labels
        assert not any("times" in t or "e" in t for t in labels), labels
    plt.close(fig)
