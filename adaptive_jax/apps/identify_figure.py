"""The identification figure: structure probabilities and Allan deviations."""

from __future__ import annotations

import numpy as np

from ..identify.allan import theoretical_adev
from ..identify.components import Bias, Structure, parse_structure
from ..identify.result import Identification, model_adev, raw_theta
from .plotting import _pyplot


def identification_figure(path, ident: Identification, taus, adev, title: str = ""):
    """Left: structure probabilities over time. Right: the data's Allan deviation with the
    identified model's (and its components') overlaid."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), constrained_layout=True)
    ax = axes[0]
    for k, s in enumerate(ident.structures):
        (line,) = ax.plot(ident.time_s, ident.probabilities[:, k], label=s)
        if ident.final_probabilities is not None:  # the refined evidences' end point
            ax.plot(ident.time_s[-1], ident.p_end(s), "o", color=line.get_color(), ms=6)
    if ident.decided_time_s is not None:
        ax.axvline(ident.decided_time_s, color="0.5", ls=":", lw=1)
    ax.set(xscale="log", ylim=(-0.02, 1.02), xlabel="t, s", ylabel="posterior probability")
    ax.set_title("structure probabilities")
    ax.legend(fontsize=8)
    ax = axes[1]
    ok = np.isfinite(adev)
    ax.loglog(taus[ok], adev[ok], "k.", ms=4, label="data (overlapping ADEV)")
    s = ident.decided or ident.best
    tt = taus
    if ident.decided is None:  # the posterior's model average, and its most probable part
        ax.loglog(tt, model_adev(ident, tt), "C3-", lw=1.5, label="model average (undecided)")
        ax.loglog(tt, model_adev(ident, tt, s), "C1-", lw=1.0, label=f"most probable: {s}")
    else:
        ax.loglog(tt, model_adev(ident, tt), "C3-", lw=1.5, label=f"model {s}")
    th = raw_theta(ident, s)
    for comp in parse_structure(s):  # each component's own Allan deviation
        if isinstance(comp, Bias):
            continue
        part = Structure(comp.label, (comp.code,), (comp,))
        ax.loglog(
            tt,
            theoretical_adev(part, th, ident.raw_rate_hz, tt, flicker_taus=ident.flicker_taus),
            "--",
            lw=0.8,
            label=f"  {comp.label}",
        )
    ax.set(xlabel="τ, s", ylabel="Allan deviation, deg/s", title=title or "Allan deviation")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)
