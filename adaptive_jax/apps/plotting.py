"""Figures (matplotlib, Agg backend): the north-finding figure after the paper's Fig. 1."""

from __future__ import annotations

import sys
import textwrap

import matplotlib
import numpy as np
from matplotlib.ticker import LogFormatterSciNotation

from ..montecarlo import chi2_quantile


def _pyplot():

    if "matplotlib.pyplot" not in sys.modules:  # a notebook's inline backend stays as it is
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def north_finding_figure(
    path, realisation: dict, summary: dict, title: str = "", caption_text: str = ""
):
    """The paper's Fig. 1 and more, in four panels with letters, saved to `path` (None:
    the figure is returned instead).

    (a) one realisation: measurements, error-free signal A cos(ωt + K), bias plus drift.
    (b) the same run's heading errors of LSQ and of the adaptive estimate with its computed
    ±SD band, on a log time axis and a symmetric-log error axis, so the first seconds
    (errors of tens of degrees) and the end (hundredths) are both readable.
    (c) the same run's hypothesis probabilities over time (`realisation["probabilities"]`
    (S, K) with `realisation["names"]`) and the decision moment (`decision_time_s`), when given.
    (d) over all runs: RMSE and RMS computed SD against the Cramér–Rao bound and the other
    estimators in `summary`. `caption_text`: a line with the settings under the panels."""
    plt = _pyplot()
    has_p = realisation.get("probabilities") is not None
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.6), constrained_layout=True)
    axes = axes.ravel()
    ax = axes[0]
    t = np.asarray(realisation["t_s"])
    ax.plot(t, realisation["y"], lw=0.3, color="0.6", label="measurement y")
    ax.plot(t, realisation["signal"], lw=0.8, color="C0", label="signal A cos(ωt + K)")
    ax.plot(t, realisation["bias_plus_drift"], lw=1.2, color="C3", label="bias + drift d + ξ")
    ax.set(xlabel="t, s", ylabel="angular rate, deg/s", title="one realisation")
    ax.legend(loc="upper right", fontsize=8)

    ax = axes[1]
    ts = np.asarray(realisation["saved_t_s"], dtype=float)
    sd = np.asarray(realisation["adaptive_sd_deg"], dtype=float)
    ax.fill_between(ts, -sd, sd, color="C2", alpha=0.25, lw=0, label="adaptive ±SD (computed)")
    ax.plot(ts, realisation["adaptive_error_deg"], color="C2", label="adaptive")
    ax.plot(ts, realisation["lsq_error_deg"], color="C1", lw=0.9, label="LSQ [cos, sin, 1]")
    ax.plot(
        ts, realisation["lsq_trend_error_deg"], color="C4", lw=0.9, label="LSQ [cos, sin, 1, t]"
    )
    ax.axhline(0, color="k", lw=0.5)
    _symlog_degrees(ax, sd)
    if ts.size and ts[0] > 0:
        ax.set_xscale("log")
    ax.set(xlabel="t, s (log scale)", ylabel="heading error, deg (symmetric log)",
           title="heading error, same run")  # fmt: skip
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=4, fontsize=8)

    ax = axes[2]
    if has_p:
        names = list(
            realisation.get("names")
            or [f"h{k}" for k in range(np.shape(realisation["probabilities"])[1])]
        )
        plot_probabilities(
            ax, ts, realisation["probabilities"], names,
            decision_time=realisation.get("decision_time_s"),
            threshold=realisation.get("threshold"),
            xlabel="t, s (log scale)", logx=bool(ts.size and ts[0] > 0),
        )  # fmt: skip
        ax.set_title("hypothesis probabilities, same run")
    else:
        ax.text(0.5, 0.5, "no hypothesis probabilities given", ha="center", va="center",
                transform=ax.transAxes)  # fmt: skip
        ax.set_axis_off()

    ax = axes[3]
    ts = summary["time_s"]
    ax.semilogy(ts, summary["adaptive_rmse_deg"], color="C2", label="adaptive RMSE")
    ax.semilogy(ts, summary["adaptive_rms_sd_deg"], "--", color="C2", label="adaptive RMS SD")
    ax.semilogy(ts, summary["lsq_rmse_deg"], color="C1", label="LSQ [cos, sin, 1] RMSE")
    ax.semilogy(ts, summary["lsq_trend_rmse_deg"], color="C4", label="LSQ with trend RMSE")
    ax.semilogy(ts, summary["bound_deg"], color="k", lw=1, label="Cramér–Rao bound")
    _other_estimators(ax, ts, summary)
    ax.set(xlabel="t, s", ylabel="heading RMSE / SD, deg", title=f"over {summary['runs']} runs")
    ax.set_ylim(bottom=max(0.3 * np.nanmin(summary["bound_deg"]), 1e-3))
    ax.legend(loc="upper right", fontsize=7, ncol=2)
    for ax in axes:
        _log_labels(ax)
    panel_letters(axes)
    return _finish(fig, path, title, caption_text, dpi=100)


def _finish(fig, path, title, caption_text, dpi):
    """Title and caption line, then the figure written to `path` (and closed), or returned
    when `path` is None (a notebook shows it)."""
    if title:
        fig.suptitle(title)
    caption(fig, caption_text)
    if path is None:
        return fig
    fig.savefig(path, dpi=dpi)
    _pyplot().close(fig)
    return None


def _symlog_degrees(ax, sd):
    """A ±180° error axis, linear below a power of ten under the smallest SD and logarithmic
    above it, ticked at 0 and ±powers of ten only (no crowded labels at the threshold)."""
    fin = np.asarray(sd, dtype=float)
    fin = fin[np.isfinite(fin) & (fin > 0)]
    lin = 10.0 ** np.floor(np.log10(np.min(fin))) if fin.size else 1.0
    lin = float(min(max(lin, 1e-3), 10.0))
    ax.set_yscale("symlog", linthresh=lin, linscale=0.5)
    ax.set_ylim(-200, 200)
    pos = [v for v in (1e-3, 1e-2, 0.1, 1.0, 10.0, 100.0) if v >= lin]
    ax.set_yticks([-v for v in pos[::-1]] + [0.0] + pos)
    ax.set_yticklabels([f"{-v:g}" for v in pos[::-1]] + ["0"] + [f"{v:g}" for v in pos])
    ax.minorticks_off()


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


def montecarlo_figure(path, summary: dict, title: str = "", *, caption_text: str | None = None):
    """The accuracy figure of a Monte Carlo study from `MonteCarloResult.summary()`, in
    lettered panels with a caption line of the study's settings; saved to `path` (None: the
    figure is returned instead).

    Per unit, one panel of accuracy over time: RMSE over the runs (solid), the RMS of the
    computed SD (dashed), the stored bounds (`extra["bounds"]`, black) and the exact RMSE of
    the linear estimators (`extra["exact_rmse"]`, dotted) where the study has them. Then the
    calibration RMSE / RMS SD with its 95 % Monte Carlo interval, the mean NEES with its
    χ² interval (runs·NEES ~ χ²(runs), each quantity being scalar), and the mean hypothesis
    probabilities P(h_k | Y_i) (solid) with the fraction of runs decided for each hypothesis
    (dashed). `caption_text` replaces the settings line (None: built from the summary)."""
    plt = _pyplot()
    runs = int(summary["runs"])
    quantities = summary["quantities"]
    t = _arr(summary.get("time"))
    if t is None:  # no saved steps declared: every step was saved
        size = len(next(iter(quantities.values()))["rmse"]) if quantities else 0
        t = np.arange(1.0, size + 1.0)
    units = summary["metrics"]["quantities"]
    groups: dict[str, list] = {}
    for name in quantities:
        groups.setdefault(units[name].get("unit", ""), []).append(name)
    calibrated = [n for n in quantities if "ratio" in quantities[n]]
    with_nees = [n for n in quantities if "nees" in quantities[n]]
    hyps = list(summary.get("hypotheses") or [])
    has_h = summary.get("probability_mean") is not None and bool(hyps)
    kinds = [("accuracy", u) for u in groups] + [("calibration", None)] * bool(calibrated)
    kinds += [("nees", None)] * bool(with_nees) + [("hypotheses", None)] * has_h
    n = max(len(kinds), 1)
    ncol = min(n, 3)
    nrow = -(-n // ncol)
    fig, axes = plt.subplots(
        nrow, ncol, figsize=(5.6 * ncol, 4.9 * nrow), constrained_layout=True, squeeze=False
    )
    axes = list(axes.ravel())
    for ax in axes[n:]:
        ax.set_axis_off()
    extra = summary.get("extra") or {}
    bounds = extra.get("bounds", {})
    blabel = extra.get("bound_label", "bound")
    exact = extra.get("exact_rmse", {})
    if len(quantities) <= 10:
        colors = {q: f"C{i}" for i, q in enumerate(quantities)}
    else:  # more curves than the default cycle: no two quantities may share a colour
        cmap = plt.get_cmap("tab20")
        colors = {q: matplotlib.colors.to_hex(cmap(i % 20)) for i, q in enumerate(quantities)}
    styles = {q: "-" if i < 20 else "-." for i, q in enumerate(quantities)}
    dt = summary["metrics"].get("dt")
    xl = "t, s" if dt is not None else "saved step"
    for ax, (kind, unit) in zip(axes[: len(kinds)], kinds, strict=True):
        if kind == "accuracy":
            names = groups[unit]
            handles = []
            for q in names:
                s = quantities[q]
                plot_accuracy(
                    ax, t, _arr(s["rmse"]), _arr(s["rms_sd"]) if "rms_sd" in s else None,
                    label=q, unit=f"RMSE / RMS SD, {unit}" if unit else "RMSE / RMS SD",
                    color=colors[q], xlabel=xl,
                )  # fmt: skip
                ax.get_lines()[-1 - ("rms_sd" in s)].set_linestyle(styles[q])
                handles.append((ax.get_lines()[-1 - ("rms_sd" in s)], q))
                if q in bounds:
                    (h,) = ax.semilogy(t, _arr(bounds[q]), color="k", lw=1.0)
                    if all(lab != blabel for _, lab in handles):
                        handles.append((h, blabel))
                if f"{q}_rmse_deg" in exact and unit == "deg":
                    (h,) = ax.semilogy(t, _arr(exact[f"{q}_rmse_deg"]), ":", color=colors[q],
                                       lw=1.6)  # fmt: skip
                    handles.append((h, f"{q} exact RMSE"))
            ax.set_title(f"accuracy over {runs} runs: RMSE (solid), RMS SD (dashed)")
            _outside_legend(ax, handles)
        elif kind == "calibration":
            for i, q in enumerate(calibrated):
                s = quantities[q]
                plot_calibration(
                    ax, t, _arr(s["ratio"]), _arr(s["ratio_lo"]), _arr(s["ratio_hi"]), label=q,
                    color=colors[q], xlabel=xl,
                    interval_label="95 % Monte Carlo interval" if i == 0 else None,
                )  # fmt: skip
            ax.set_title("calibration: RMSE / RMS computed SD")
            _outside_legend(ax, list(zip(*ax.get_legend_handles_labels(), strict=True)))
        elif kind == "nees":
            counts = [_arr(quantities[q]["nees_count"]) for q in with_nees]
            # the interval of the fewest runs any NEES point rests on: the widest, so no
            # point is called inconsistent on the strength of runs it did not have
            fewest = int(max(np.nanmin(np.concatenate(counts)), 1))
            vals = np.concatenate([_arr(quantities[q]["nees"]) for q in with_nees])
            vals = vals[np.isfinite(vals) & (vals > 0)]
            logy = bool(vals.size) and np.max(vals) > 20 * max(np.min(vals), 1e-12)
            for i, q in enumerate(with_nees):
                plot_nees(ax, t, _arr(quantities[q]["nees"]), dof=1, runs=fewest, xlabel=xl,
                          color=colors[q], label=q, interval=i == 0, logy=logy)  # fmt: skip
            ax.set_title("mean NEES" + (" (log scale)" if logy else ""))
            _outside_legend(ax, list(zip(*ax.get_legend_handles_labels(), strict=True)))
        else:
            pm = np.array(summary["probability_mean"], dtype=float)
            plot_probabilities(ax, t, pm, hyps, xlabel=xl)
            handles = [(h, f"P({k} | Y) mean") for h, k in zip(ax.get_lines(), hyps, strict=True)]
            dec = summary.get("decided_fraction")
            if dec is not None:
                d = np.array(dec, dtype=float)
                for k, h in enumerate(hyps):
                    (line,) = ax.plot(t, d[:, k], "--", color=f"C{k}", lw=1.1)
                    handles.append((line, f"decided {h}"))
            ax.set(ylabel="probability / fraction of runs")
            ax.set_title("hypotheses: mean probability, runs decided")
            _outside_legend(ax, handles)
        _log_labels(ax)
    panel_letters(axes[: len(kinds)])
    if caption_text is None:
        caption_text = _settings_caption(summary, width=int(45 * ncol))
    return _finish(fig, path, title, caption_text, dpi=110)


def _outside_legend(ax, handles):
    """A legend under the axis (constrained layout makes room), so no curve is covered."""
    if ax.get_legend() is not None:
        ax.get_legend().remove()
    if handles:
        h, lab = zip(*handles, strict=True)
        ax.legend(h, lab, fontsize=7, ncol=2, loc="upper center",
                  bbox_to_anchor=(0.5, -0.14))  # fmt: skip


def _settings_caption(summary: dict, width: int = 130) -> str:
    """The caption line(s): runs, the settings' scalar entries (nested dicts flattened) and
    the settings hash, wrapped to `width` characters."""
    items = []

    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, (list, tuple)):
                if len(v) <= 4:
                    items.append(f"{prefix}{k} = {list(v)}")
            elif v is not None:
                items.append(f"{prefix}{k} = {v:g}" if isinstance(v, float) else
                             f"{prefix}{k} = {v}")  # fmt: skip

    settings = dict(summary.get("settings") or {})
    inner = settings.pop("config", None)  # a problem's configuration: its fields by name
    walk(settings)
    if isinstance(inner, dict):
        walk(inner)
    head = f"{summary['runs']} runs"
    if summary.get("hash"):
        head += f", settings hash {str(summary['hash'])[:12]}"
    return "\n".join(textwrap.wrap("; ".join([head, *items]), width=width))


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


class _LogLabels(LogFormatterSciNotation):
    """Log-axis tick labels: a×10ⁿ over a wide range, as matplotlib does; on a narrow axis
    (under two decades, where matplotlib labels the minor ticks or falls back to linear
    ticks and its one-digit coefficients can repeat a label, e.g. "2×10⁻¹" twice) plain
    numbers with the fewest significant digits that tell every pair of visible ticks apart."""

    def __init__(self, *, minor: bool):
        super().__init__(labelOnlyBase=False)
        self._minor = minor
        self._digits = None
        self._wide = False

    def set_locs(self, locs=None):
        super().set_locs(locs)
        self._digits = None
        vmin, vmax = sorted(self.axis.get_view_interval())
        if not (vmin > 0 and np.isfinite(vmax)) or np.log10(vmax / vmin) >= 2.0:
            return
        self._wide = np.log10(vmax / vmin) >= 0.7
        # the other kind's ticks share the axis: labels must differ across both
        other = self.axis.get_majorticklocs() if self._minor else self.axis.get_minorticklocs()
        ticks = np.concatenate([np.asarray(locs if locs is not None else [], dtype=float),
                                np.asarray(other, dtype=float)])  # fmt: skip
        ticks = np.unique(ticks[(ticks >= vmin * (1 - 1e-9)) & (ticks <= vmax * (1 + 1e-9))])
        for d in range(1, 8):
            if len({float(f"{v:.{d}g}") for v in ticks}) == ticks.size:
                break
        self._digits = d

    def __call__(self, x, pos=None):
        if self._digits is None:
            return super().__call__(x, pos)
        vmin, vmax = sorted(self.axis.get_view_interval())
        if not vmin * (1 - 1e-9) <= x <= vmax * (1 + 1e-9):
            return ""
        if self._minor and self._wide:
            m = x / 10.0 ** np.floor(np.log10(x) + 1e-12)
            if not any(abs(m - k) < 1e-6 for k in (2.0, 3.0, 5.0)):
                return ""  # over most of a decade: the 2, 3, 5 ticks only (no crowding)
        text = f"{x:.{self._digits}g}"
        if "e" in text and 1e-6 <= abs(x) < 1e6:  # 200 and 0.00002, not 2e+02, 2e-05
            text = f"{x:.{max(0, self._digits - 1 - int(np.floor(np.log10(abs(x)))))}f}"
        return text


def log_labels(ax):
    """Label the log-scaled axes of `ax` readably: a×10ⁿ over two decades or more, plain
    distinct numbers on a narrower axis (the helpers call it; call it yourself after your
    own `loglog`/`semilogy`). Returns `ax`."""
    return _log_labels(ax)


def _log_labels(ax):
    """Install `_LogLabels` on every log-scaled axis of `ax` (called by the helpers after
    they set their scales; the formatters stay through later `set_xscale`/`set_yscale`)."""
    for axis, scale in ((ax.xaxis, ax.get_xscale()), (ax.yaxis, ax.get_yscale())):
        if scale == "log":
            axis.set_major_formatter(_LogLabels(minor=False))
            axis.set_minor_formatter(_LogLabels(minor=True))
    return ax


# ---------------------------------------------------------------------------------------
# axis-level helpers for bank results (used by the CLI's figures and the notebooks)

_LETTERS = "abcdefghijklmnopqrstuvwxyz"


def panel_letters(axes, *, start: int = 0):
    """Letter the panels (a), (b), …: each axis' title becomes "(a) title", left-aligned (one
    line, so a long title cannot run into its letter). Call it after the titles are set.
    Returns the axes as a flat list."""
    flat = list(np.ravel(np.asarray(axes, dtype=object)))
    for i, ax in enumerate(flat):
        title = ax.get_title() or ax.get_title(loc="left")
        ax.set_title("")
        letter = f"({_LETTERS[(start + i) % 26]})"
        ax.set_title(f"{letter} {title}".strip(), loc="left", fontsize=10)
    return flat


def caption(fig, text: str, *, fontsize: float = 8):
    """A caption line with the settings under the panels (`fig.supxlabel`, so constrained
    layout makes room for it instead of overlapping the axes' labels)."""
    if text:
        fig.supxlabel(text, fontsize=fontsize, color="0.25")
    return fig


def _np(x, name: str, ndim: int) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {a.shape}")
    return a


def plot_probabilities(
    ax,
    t,
    probabilities,
    names,
    *,
    decision_time=None,
    threshold: float | None = None,
    xlabel: str = "t, s",
    logx: bool = False,
):
    """Hypothesis probabilities P(h_k | Y_i) over time on `ax` (one line per hypothesis),
    the decision threshold as a dotted line and the decision moment (the first saved time the
    top probability passes it, e.g. from `BankResult.decision_step`) as a vertical line.

    t (S,); probabilities (S, K); names K labels. ValueError when the shapes disagree."""
    t = _np(t, "t", 1)
    p = _np(probabilities, "probabilities", 2)
    names = list(names)
    if p.shape != (t.shape[0], len(names)):
        raise ValueError(
            f"probabilities must be (len(t), len(names)) = ({t.shape[0]}, {len(names)}), "
            f"got {p.shape}"
        )
    for k, n in enumerate(names):
        ax.plot(t, p[:, k], color=f"C{k}", lw=1.3, label=f"P({n} | Y)")
    if threshold is not None:
        ax.axhline(threshold, color="0.4", ls=":", lw=0.9, label=f"threshold {threshold:g}")
    if decision_time is not None and np.isfinite(decision_time):
        ax.axvline(
            decision_time, color="k", ls="--", lw=0.9, label=f"decision {decision_time:.3g} s"
        )
    if logx:
        ax.set_xscale("log")
    ax.set_ylim(-0.03, 1.03)
    ax.set(xlabel=xlabel, ylabel="probability", title="hypothesis probabilities")
    ax.legend(fontsize=7, loc="best")
    _log_labels(ax)
    return ax


def plot_theta(
    ax,
    t,
    mean,
    sd,
    *,
    truth=None,
    label: str = "θ",
    unit: str = "",
    color: str = "C0",
    logy: bool = False,
    logx: bool = False,
    xlabel: str = "t, s",
):
    """A parameter's posterior mean E[θ | Y_i] ± SD over time (eq. (7)) with the true value
    as a horizontal line when given. t, mean, sd (S,). With `logy` the band is drawn as
    mean·exp(±SD/mean) (the same relative width, never below zero)."""
    t = _np(t, "t", 1)
    m = _np(mean, "mean", 1)
    s = _np(sd, "sd", 1)
    if not (m.shape == s.shape == t.shape):
        raise ValueError(f"t, mean and sd must have one shape, got {t.shape}, {m.shape}, {s.shape}")
    if logy:
        r = np.exp(s / np.where(m > 0, m, np.nan))
        lo, hi = m / r, m * r
    else:
        lo, hi = m - s, m + s
    ax.fill_between(t, lo, hi, color=color, alpha=0.25, lw=0, label="± SD")
    ax.plot(t, m, color=color, lw=1.2, label=f"posterior mean of {label}")
    if truth is not None:
        ax.axhline(float(truth), color="k", lw=0.8, ls="--", label=f"true {label}")
    if logy:
        ax.set_yscale("log")
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel=xlabel, ylabel=f"{label}, {unit}" if unit else label)
    ax.legend(fontsize=7, loc="best")
    _log_labels(ax)
    return ax


def plot_grid_weights(
    ax,
    x_values,
    y_values,
    weights,
    *,
    truth=None,
    xlabel: str = "",
    ylabel: str = "",
    logx: bool = False,
    logy: bool = False,
    decades: float = 4.0,
):
    """The grid's node weights μ_i^j (eq. (6)) over a 2-D product grid, as log10 of the
    weight relative to the largest, clipped `decades` below it (a posterior that has
    collapsed onto a few nodes stays visible). x_values (nx,), y_values (ny,), weights
    (nx, ny) (axis order of the grid); truth (x, y) marked with a star. Returns the image."""
    x = _np(x_values, "x_values", 1)
    y = _np(y_values, "y_values", 1)
    w = _np(weights, "weights", 2)
    if w.shape != (x.shape[0], y.shape[0]):
        raise ValueError(
            f"weights must be (len(x), len(y)) = {(x.shape[0], y.shape[0])}, got {w.shape}"
        )
    with np.errstate(divide="ignore"):
        lw = np.log10(np.maximum(w, 0.0) / np.max(w))
    im = ax.pcolormesh(
        _edges(x, logx), _edges(y, logy), np.maximum(lw, -decades).T, cmap="viridis",
        vmin=-decades, vmax=0.0, shading="flat",
    )  # fmt: skip
    if truth is not None:
        ax.plot([truth[0]], [truth[1]], marker="*", color="r", ms=12, ls="", label="truth")
        ax.legend(fontsize=7, loc="upper right")
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set(xlabel=xlabel, ylabel=ylabel)
    ax.figure.colorbar(im, ax=ax, label="log10(weight / max weight)")
    _log_labels(ax)
    return im


def _edges(v: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around node values (midpoints; in log space for a log axis)."""
    u = np.log(v) if log else v
    if u.shape[0] == 1:
        e = np.array([u[0] - 0.5, u[0] + 0.5])
    else:
        mid = 0.5 * (u[1:] + u[:-1])
        e = np.concatenate([[2 * u[0] - mid[0]], mid, [2 * u[-1] - mid[-1]]])
    return np.exp(e) if log else e


def plot_accuracy(
    ax,
    t,
    rmse,
    rms_sd=None,
    *,
    bound=None,
    label: str = "",
    unit: str = "",
    color: str = "C0",
    bound_label: str = "Cramér–Rao bound",
    xlabel: str = "t, s",
    logx: bool = False,
):
    """Monte Carlo accuracy: RMSE over runs (solid) and the RMS of the computed SD (dashed)
    on a log scale, with a bound (black) when given. All (S,)."""
    t = _np(t, "t", 1)
    ax.semilogy(t, _np(rmse, "rmse", 1), color=color, lw=1.3, label=f"{label} RMSE".strip())
    if rms_sd is not None:
        ax.semilogy(t, _np(rms_sd, "rms_sd", 1), "--", color=color, lw=1.1,
                    label=f"{label} RMS computed SD".strip())  # fmt: skip
    if bound is not None:
        ax.semilogy(t, _np(bound, "bound", 1), color="k", lw=0.9, label=bound_label)
    if logx:
        ax.set_xscale("log")
    ax.set(xlabel=xlabel, ylabel=unit or "error")
    ax.legend(fontsize=7, loc="best")
    _log_labels(ax)
    return ax


def plot_calibration(ax, t, ratio, lo=None, hi=None, *, label: str = "", color: str = "C0",
                     ylabel: str = "RMSE / RMS computed SD", xlabel: str = "t, s",
                     interval_label: str | None = "95 % Monte Carlo interval"):  # fmt: skip
    """Calibration: RMSE / RMS computed SD over time (1 = the computed SD is right) with its
    Monte Carlo interval [lo, hi] shaded when given. All (S,)."""
    t = _np(t, "t", 1)
    r = _np(ratio, "ratio", 1)
    if lo is not None and hi is not None:
        ax.fill_between(t, _np(lo, "lo", 1), _np(hi, "hi", 1), color=color, alpha=0.2, lw=0,
                        label=interval_label)  # fmt: skip
    ax.plot(t, r, color=color, lw=1.2, label=label or "ratio")
    ax.axhline(1.0, color="k", lw=0.7)
    top = np.nanmax(np.concatenate([r, np.atleast_1d(hi) if hi is not None else r]))
    ax.set_ylim(0, max(2.0, min(1.15 * top, 5.0)) if np.isfinite(top) else 2.0)
    ax.set(xlabel=xlabel, ylabel=ylabel)
    ax.legend(fontsize=7, loc="best")
    _log_labels(ax)
    return ax


def plot_nees(ax, t, nees, dof: int, runs: int, *, xlabel: str = "t, s", color: str = "C0",
              label: str = "mean NEES", interval: bool = True, logy: bool = False):  # fmt: skip
    """Mean NEES over `runs` runs against its 95 % interval for a consistent estimator:
    runs·NEES ~ χ²(runs·dof), so the mean lies in [χ²_{0.025}, χ²_{0.975}](runs·dof) / runs.
    `interval=False` draws the curve only (for a second estimator on the same axis)."""
    t = _np(t, "t", 1)
    lo = chi2_quantile(0.025, float(runs * dof)) / runs
    hi = chi2_quantile(0.975, float(runs * dof)) / runs
    ax.plot(t, _np(nees, "nees", 1), color=color, lw=1.2, label=label)
    if interval:
        ax.axhspan(lo, hi, color="0.7", alpha=0.4, lw=0, label=f"95 % interval ({runs} runs)")
        ax.axhline(dof, color="k", lw=0.7)
    if logy:
        ax.set_yscale("log")
    ax.set(xlabel=xlabel, ylabel=f"NEES (dimension {dof})")
    ax.legend(fontsize=7, loc="best")
    _log_labels(ax)
    return ax
