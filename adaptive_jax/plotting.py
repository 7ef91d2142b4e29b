"""Figures (matplotlib, Agg backend): the north-finding figure after the paper's Fig. 1."""

from __future__ import annotations

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def north_finding_figure(path, realisation: dict, summary: dict, title: str = ""):
    """Left: one realisation (measurements, error-free signal, drift). Middle: heading errors of
    LSQ and of the adaptive estimate with its computed ±SD band, same run. Right: over all
    runs, RMSE and RMS computed SD against the Cramér–Rao bound."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8), constrained_layout=True)
    ax = axes[0]
    t = realisation["t_s"]
    ax.plot(t, realisation["y"], lw=0.3, color="0.6", label="measurement y")
    ax.plot(t, realisation["signal"], lw=0.8, color="C0", label="signal A cos(ωt + K)")
    ax.plot(t, realisation["bias_plus_drift"], lw=1.2, color="C3", label="bias + drift d + ξ")
    ax.set(xlabel="t, s", ylabel="deg/s", title="one realisation")
    ax.legend(loc="upper right", fontsize=8)

    ax = axes[1]
    ts = realisation["saved_t_s"]
    sd = realisation["adaptive_sd_deg"]
    ax.fill_between(ts, -sd, sd, color="C2", alpha=0.25, label="adaptive ±SD (computed)")
    ax.plot(ts, realisation["adaptive_error_deg"], color="C2", label="adaptive")
    ax.plot(ts, realisation["lsq_error_deg"], color="C1", label="LSQ [cos, sin, 1]")
    ax.plot(ts, realisation["lsq_trend_error_deg"], color="C4", label="LSQ [cos, sin, 1, t]")
    ax.axhline(0, color="k", lw=0.5)
    lim = 4 * np.nanmax(np.abs(sd[len(sd) // 10 :])) if len(sd) > 10 else 30
    ax.set_ylim(-lim, lim)
    ax.set(xlabel="t, s", ylabel="heading error, deg", title="heading error, same run")
    ax.legend(loc="upper right", fontsize=8)

    ax = axes[2]
    ts = summary["time_s"]
    ax.semilogy(ts, summary["adaptive_rmse_deg"], color="C2", label="adaptive RMSE")
    ax.semilogy(ts, summary["adaptive_rms_sd_deg"], "--", color="C2", label="adaptive RMS SD")
    ax.semilogy(ts, summary["lsq_rmse_deg"], color="C1", label="LSQ [cos, sin, 1] RMSE")
    ax.semilogy(ts, summary["lsq_trend_rmse_deg"], color="C4", label="LSQ with trend RMSE")
    ax.semilogy(ts, summary["bound_deg"], color="k", lw=1, label="Cramér–Rao bound")
    _other_estimators(ax, ts, summary)
    ax.set(xlabel="t, s", ylabel="deg", title=f"over {summary['runs']} runs")
    ax.set_ylim(bottom=max(0.3 * np.nanmin(summary["bound_deg"]), 1e-3))
    ax.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# every estimator side by side: exact (error analysis) dotted, Monte Carlo solid
_EXACT_STYLE = {
    "lsq": ("C1", "LSQ exact"),
    "lsq_trend": ("C4", "LSQ with trend exact"),
    "kf_x0.1": ("C5", "KF σ_w×0.1"),
    "kf_x10": ("C6", "KF σ_w×10"),
}
_ADAPTIVE_KF_STYLE = {"sage_husa": "C7", "cov_matching": "C8", "vb_akf": "C9"}


def _other_estimators(ax, ts, summary: dict):
    """Exact RMSE curves (`exact_<name>_rmse_deg`, dotted; the mistuned KFs' Monte Carlo RMSE
    solid) and the adaptive-KF baselines' Monte Carlo RMSE, where the summary has them."""
    for name, (color, label) in _EXACT_STYLE.items():
        if f"exact_{name}_rmse_deg" in summary:
            ax.semilogy(
                ts, summary[f"exact_{name}_rmse_deg"], ":", color=color, lw=1.5, label=label
            )
        if name.startswith("kf") and f"{name}_rmse_deg" in summary:
            ax.semilogy(ts, summary[f"{name}_rmse_deg"], color=color, lw=0.8, label=f"{label} MC")
    for name, color in _ADAPTIVE_KF_STYLE.items():
        if f"{name}_rmse_deg" in summary:
            ax.semilogy(ts, summary[f"{name}_rmse_deg"], color=color, lw=0.8, label=f"{name} RMSE")


def _arr(x):
    return np.array([np.nan if v is None else v for v in x], dtype=float) if x is not None else None


def montecarlo_figure(path, summary: dict, title: str = ""):
    """Accuracy curves of a Monte Carlo study from `MonteCarloResult.summary()`: per unit, RMSE
    (solid) and RMS computed SD (dashed) of every estimator over time with the stored bounds;
    calibration RMSE / RMS SD with its Monte Carlo interval; mean hypothesis probabilities
    (solid) and the fraction of runs decided for each hypothesis (dashed)."""
    plt = _pyplot()
    t = _arr(summary["time"])
    quantities = summary["quantities"]
    units = summary["metrics"]["quantities"]
    groups: dict[str, list] = {}
    for name in quantities:
        groups.setdefault(units[name].get("unit", ""), []).append(name)
    calibrated = [n for n in quantities if "ratio" in quantities[n]]
    hyps = summary.get("hypotheses") or []
    has_h = summary.get("probability_mean") is not None and bool(hyps)
    npanel = len(groups) + bool(calibrated) + has_h
    fig, axes = plt.subplots(
        1, max(npanel, 1), figsize=(5.2 * max(npanel, 1), 4.6), constrained_layout=True
    )
    axes = np.atleast_1d(axes)
    bounds = (summary.get("extra") or {}).get("bounds", {})
    blabel = (summary.get("extra") or {}).get("bound_label", "bound")
    colors = {n: f"C{i}" for i, n in enumerate(quantities)}
    xl = "t, s" if summary["metrics"].get("dt") is not None else "saved step"
    a = 0
    for unit, names in groups.items():
        ax = axes[a]
        a += 1
        for n in names:
            s = quantities[n]
            ax.semilogy(t, _arr(s["rmse"]), color=colors[n], label=f"{n} RMSE")
            if "rms_sd" in s:
                ax.semilogy(t, _arr(s["rms_sd"]), "--", color=colors[n], label=f"{n} RMS SD")
            if n in bounds:
                ax.semilogy(t, _arr(bounds[n]), color="k", lw=1, label=f"{blabel} ({n})")
        ax.set(xlabel=xl, ylabel=unit, title=f"accuracy over {summary['runs']} runs")
        ax.legend(fontsize=7, loc="upper right")
    if calibrated:
        ax = axes[a]
        a += 1
        for n in calibrated:
            s = quantities[n]
            ax.plot(t, _arr(s["ratio"]), color=colors[n], label=n)
            ax.fill_between(t, _arr(s["ratio_lo"]), _arr(s["ratio_hi"]), color=colors[n], alpha=0.2)
        ax.axhline(1.0, color="k", lw=0.7)
        ax.set_ylim(0, 3)
        ax.set(xlabel=xl, ylabel="RMSE / RMS SD", title="calibration (95 % MC interval)")
        ax.legend(fontsize=7, loc="upper right")
    if has_h:
        ax = axes[a]
        pm = np.array(summary["probability_mean"], dtype=float)
        dec = summary.get("decided_fraction")
        for k, h in enumerate(hyps):
            ax.plot(t, pm[:, k], color=f"C{k}", label=f"P({h}) mean")
            if dec is not None:
                ax.plot(
                    t, np.array(dec, dtype=float)[:, k], "--", color=f"C{k}", label=f"decided {h}"
                )
        ax.set_ylim(-0.02, 1.02)
        ax.set(xlabel=xl, ylabel="probability / fraction of runs", title="hypotheses")
        ax.legend(fontsize=7, loc="center right")
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def combination_band(mean, cov, weights):
    """A linear combination c·x of the state and its SD √(cᵀ P c), at every row.

    mean (S, n), cov (S, n, n) (e.g. a `SmoothResult`'s `x_mean[k]`, `x_cov[k]`); weights
    (n,) the combination c (e.g. [1, 1] for the bias plus drift d + ξ). Returns (value (S,),
    sd (S,)). Raises ValueError when the shapes disagree.
    """
    m = np.asarray(mean, dtype=float)
    P = np.asarray(cov, dtype=float)
    c = np.asarray(weights, dtype=float)
    if m.ndim != 2 or P.shape != m.shape + m.shape[-1:] or c.shape != m.shape[-1:]:
        raise ValueError(
            f"mean (S, n), cov (S, n, n), weights (n,) expected, got {m.shape}, {P.shape}, "
            f"{c.shape}"
        )
    return m @ c, np.sqrt(np.maximum(np.einsum("i,sij,j->s", c, P, c), 0.0))


def state_band(ax, t, mean, cov, weights, *, truth=None, label="", color="C0"):
    """Draw c·x̂ with its ±SD band (`combination_band`) on a matplotlib axis, and the true
    c·x when given (truth: (S,) already combined). Returns (value, sd)."""
    v, sd = combination_band(mean, cov, weights)
    ax.fill_between(t, v - sd, v + sd, color=color, alpha=0.25, lw=0)
    ax.plot(t, v, color=color, lw=1.0, label=f"{label} ± SD" if label else None)
    if truth is not None:
        ax.plot(t, np.asarray(truth, dtype=float), color="k", lw=0.7, label="truth")
    return v, sd
