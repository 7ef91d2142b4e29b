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
    ax.set(xlabel="t, s", ylabel="deg", title=f"over {summary['runs']} runs")
    ax.set_ylim(bottom=max(0.3 * np.nanmin(summary["bound_deg"]), 1e-3))
    ax.legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=110)
    plt.close(fig)
