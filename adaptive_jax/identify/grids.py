"""The candidate error structures and their grids, from a record's scale and rate."""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

from .._grid import Hypothesis, Nodes
from .allan import allan_deviation
from .components import (
    Flicker,
    RandomWalk,
    WhiteNoise,
    error_model,
    parse_structure,
    structure_params,
)
from .priors import lookalike_density
from .records import as_real_record, check_quantisation, check_rate
from .spec import GridSpec
from .spectra import (
    _fourier_omegas,
    _kl_bins,
    _min_detectable,
    _spectrum,
    lookalike_log_prior,
    lookalike_nodes,
    node_spectra,
)
from .units import quantisation_variance

CANDIDATES = ("WN+B", "WN+B+RW", "WN+B+GM", "WN+B+GM+RW", "WN+B+2GM")
FLICKER = ("WN+B+FL", "WN+B+FL+RW")  # built on request (the package docstring: Flicker)


def white_sd_estimate(y) -> float:
    """White-noise SD from the Allan variance at 1 and 2 samples, removing a term linear in
    the averaging time (slow components): σ̂² = (4 A(1) − 2 A(2))/3 (A(1) if that is ≤ 0)."""
    _, ad, _ = allan_deviation(y, 1.0, [1.0, 2.0])
    a1, a2 = ad[0] ** 2, ad[1] ** 2
    est = (4 * a1 - 2 * a2) / 3
    return math.sqrt(est if est > 0 else a1)


def flicker_band(n: int, rate_hz: float, grid: GridSpec | None = None) -> tuple:
    """Correlation times (s) of the FL terms for a record of n samples at `rate_hz`: log-spaced
    at ≤ `fl_per_decade`⁻¹ decade from `fl_tau_min` samples to the record length T (longer
    correlation times are a bias to the record)."""
    g = grid or GridSpec()
    lo, hi = g.fl_tau_min / rate_hz, n / rate_hz
    if not hi > 2 * lo:
        return ()
    k = max(2, math.ceil(g.fl_per_decade * math.log10(hi / lo) - 1e-9) + 1)
    return tuple(float(t) for t in np.geomspace(lo, hi, k))


def candidate_hypotheses(
    data,
    rate_hz: float,
    structures: Sequence[str] = CANDIDATES,
    *,
    quantisation: float | None = None,
    grid: GridSpec | None = None,
    notes: list | None = None,
    lookalikes: dict | None = None,
) -> list[Hypothesis]:
    """The candidate error structures with log-spaced grids from the data's scale and rate.

    `data`: the record the bank will see (already decimated), NaN = missing. `quantisation`:
    LSB of the (decimated) record's white quantisation, given as its per-sample SD² =
    q²/12 (pass q; for a record decimated by N pass q/√N). Structures whose grid cannot be
    built are left out, with a line in `notes`. `lookalikes` (a dict), when given, receives
    for each soft-pruned structure a zero-argument callable that builds its
    `LookalikeDensity` (for `grid_prior`; built on demand, as it draws the prior: seconds).
    """
    g = grid or GridSpec()
    y = as_real_record(data, "data")
    fin = y[np.isfinite(y)]
    n = int(fin.size)
    if n < 10:
        raise ValueError(f"record too short: {n} finite samples (need at least 10)")
    f = check_rate(rate_hz, "rate_hz")
    T = y.shape[0] / f
    sd = float(np.std(fin))
    bias_sigma = 10.0 * (abs(float(np.mean(fin))) + sd) + 1e-12
    check_quantisation(quantisation)
    s_hat = white_sd_estimate(y)
    if not s_hat > 0:
        const = " (every finite sample is " + f"{fin[0]:g})" if np.all(fin == fin[0]) else ""
        raise ValueError(
            f"data has no noise: its Allan deviation at one sample is {s_hat:g}{const} (0, or "
            "no pair of adjacent samples present); a static sensor record has white noise: "
            "check the file, --key/--column, or the units"
        )
    q_sd = 0.0
    if quantisation:
        q_var = quantisation_variance(quantisation)
        if s_hat**2 <= 4 * q_var:
            raise ValueError(
                f"quantisation step {quantisation:g} is not small against the white noise SD "
                f"{s_hat:.3g}: rounding error is then not white; leave --quantisation out"
            )
        q_sd = math.sqrt(q_var)
        s_hat = math.sqrt(s_hat**2 - q_var)
    w = g.wn_halfwidth if g.wn_halfwidth is not None else max(4 / math.sqrt(n), 0.02)
    wn_axis = s_hat * np.exp(np.linspace(-w, w, g.n_wn))
    om = _fourier_omegas(n)
    q_var = q_sd**2
    base = np.full(om.shape, s_hat**2 + q_var)  # the record's white part (incl. quantisation)
    wn_alts = np.sqrt(wn_axis**2 + q_var)
    # RW: lower end at the detectability limit, upper = rw_span × lower
    rw_lo = _min_detectable(
        lambda a: _spectrum("RW", a, f, om), base, wn_alts, g.kl_min, 1e-8 * s_hat, 10 * s_hat
    )
    rw_axis = np.geomspace(rw_lo, rw_lo * g.rw_span, g.n_rw)
    t_lo, t_hi = g.tau_range[0] / f, g.tau_range[1] * T
    n_tau = g.n_tau or (max(2, math.ceil(math.log2(t_hi / t_lo) - 1e-9) + 1) if t_hi > t_lo else 2)
    tau_axis = np.geomspace(t_lo, t_hi, n_tau) if t_hi > 2 * t_lo else np.array([])
    gm_sigma = {}  # τ → σ nodes (lower end at the detectability limit)
    for tau in tau_axis:
        lo = _min_detectable(
            lambda a, tau=tau: _spectrum("GM", (a, tau), f, om),
            base,
            wn_alts,
            g.kl_min,
            1e-6 * s_hat,
            100 * s_hat,
        )
        gm_sigma[float(tau)] = np.geomspace(lo, lo * g.gm_span, g.n_ratio)
    om_b, wts = _kl_bins(n)  # binned Fourier frequencies for the look-alike divergences
    fl_taus = flicker_band(y.shape[0], f, g)
    fl_axis = np.array([])
    if fl_taus:
        fl_unit = _spectrum("FL", (1.0, fl_taus), f, om)  # FL's spectrum is B² × this
        fl_unit_b = _spectrum("FL", (1.0, fl_taus), f, om_b)
        fl_lo = _min_detectable(
            lambda a: a * a * fl_unit,
            base,
            wn_alts,
            g.kl_min,
            1e-6 * s_hat,
            100 * s_hat,
        )
        fl_axis = np.geomspace(fl_lo, fl_lo * g.fl_span, g.n_fl)
    notes = notes if notes is not None else []
    # nested families (truths of the smaller structures) on fine grids, in binned spectra
    fam_wn = s_hat * np.exp(np.linspace(-w, w, 5))
    masses = {}
    for key in ("lookalike_mass_gmrw", "lookalike_mass_2gm", "lookalike_mass_flrw"):
        masses[key] = float(getattr(g, key) or 0.0)
        if not 0.0 <= masses[key] < 1.0:
            raise ValueError(f"GridSpec.{key} must lie in [0, 1), got {getattr(g, key)}")
    sort_out = g.prune or max(masses.values()) > 0  # look-alike nodes are needed
    fam_rw = np.geomspace(rw_lo, rw_lo * g.rw_span, 20) if sort_out else np.array([])
    if tau_axis.size and sort_out:
        fam_tau = np.geomspace(t_lo, t_hi, 13)
        all_s = np.concatenate(list(gm_sigma.values()))
        fam_s = np.geomspace(all_s.min(), all_s.max(), 16)
    if fl_taus and sort_out:
        fam_fl = np.geomspace(fl_axis[0], fl_axis[-1], 20)
    white_p = fam_wn[:, None] ** 2 + q_var

    def family(kind: str) -> np.ndarray:
        """Spectra of a smaller structure's (continuous) family: WN+RW, WN+GM or WN+FL."""
        if kind == "RW":
            extra = fam_rw[:, None] ** 2 / (4 * np.sin(om_b / 2) ** 2)
        elif kind == "FL":
            extra = fam_fl[:, None] ** 2 * fl_unit_b[None, :]
        else:
            extra = np.stack([_spectrum("GM", (a, t), f, om_b) for a in fam_s for t in fam_tau])
        return (white_p[:, None, :] + extra[None, :, :]).reshape(-1, om_b.size)

    hyps = []
    for s in structures:
        st = parse_structure(s)
        grid_axes: dict = {}
        if st.has(WhiteNoise):
            grid_axes["sigma_wn"] = wn_axis
        if st.has(RandomWalk):
            grid_axes["sigma_rw"] = rw_axis
        if st.gm_count:
            if not t_hi > 2 * t_lo:
                notes.append(
                    f"{s} left out: record of {T:.4g} s too short for its τ range "
                    f"[{t_lo:.3g} s, {t_hi:.3g} s]"
                )
                continue
            if st.gm_count == 2:
                pairs = [
                    (a, b) for a in tau_axis for b in tau_axis if b >= a * g.tau2_min_ratio * 0.999
                ]
                if not pairs:
                    notes.append(f"{s} left out: record of {T:.4g} s too short for two GM τ")
                    continue
                cols = {k: [] for k in ("sigma_gm", "tau_gm", "sigma_gm2", "tau_gm2")}
                for a, b in pairs:
                    sa = np.geomspace(gm_sigma[float(a)][0], gm_sigma[float(a)][-1], g.n_ratio2)
                    sb = np.geomspace(gm_sigma[float(b)][0], gm_sigma[float(b)][-1], g.n_ratio2)
                    for x in sa:
                        for y2 in sb:
                            cols["sigma_gm"].append(x)
                            cols["tau_gm"].append(a)
                            cols["sigma_gm2"].append(y2)
                            cols["tau_gm2"].append(b)
                gm = {k: np.asarray(v) for k, v in cols.items()}
            else:
                sg = np.concatenate([gm_sigma[float(t)] for t in tau_axis])
                tg = np.repeat(tau_axis, g.n_ratio)
                gm = {"sigma_gm": sg, "tau_gm": tg}
            grid_axes.update(gm)
        if st.has(Flicker):
            if not fl_taus:
                notes.append(f"{s} left out: record of {T:.4g} s too short for a flicker band")
                continue
            grid_axes["b_fl"] = fl_axis
        h = _hypothesis(s, grid_axes, bias_sigma, q_sd, fl_taus)
        smaller = []
        if sort_out and st.has(RandomWalk) and st.gm_count:
            smaller, mass_key = ["RW", "GM"], "lookalike_mass_gmrw"
        elif sort_out and st.has(RandomWalk) and st.has(Flicker):
            smaller, mass_key = ["RW", "FL"], "lookalike_mass_flrw"
        elif sort_out and st.gm_count == 2:
            smaller, mass_key = ["GM"], "lookalike_mass_2gm"
        mass = masses[mass_key] if smaller else 0.0
        if smaller and (g.prune or mass > 0):
            vals = {k: np.asarray(v) for k, v in h.nodes().items()}
            fam_specs = [family(k) for k in smaller]
            look = lookalike_nodes(
                node_spectra(vals, f, om_b, q_var, fl_unit_b if fl_taus else None),
                fam_specs,
                wts,
                g.kl_min,
            )
            fams = " or ".join("WN+B+" + k for k in smaller)
            n_look = int(look.sum())
            if g.prune:
                if n_look:
                    notes.append(
                        f"{s}: {n_look} of {look.size} nodes within {g.kl_min:g} nats of "
                        f"{fams} left out"
                    )
                if n_look == look.size:
                    notes.append(f"{s} left out: no node detectable against its nested structures")
                    continue
                h = Hypothesis(
                    error_model(s, bias_sigma, q_sd, fl_taus),
                    Nodes({k: v[~look] for k, v in vals.items()}),
                    name=s,
                )
            elif 0 < n_look < look.size:
                h = Hypothesis(
                    error_model(s, bias_sigma, q_sd, fl_taus),
                    Nodes(vals),
                    prior=lookalike_log_prior(look, mass),
                    name=s,
                )
                notes.append(
                    f"{s}: {n_look} of {look.size} nodes within {g.kl_min:g} nats of {fams} "
                    f"share prior mass {mass:g}"
                )
                if lookalikes is not None:  # built on demand (it draws the prior)
                    lookalikes[s] = functools.partial(
                        lookalike_density, h, mass, fam_specs, om_b, wts, q_var, f, g.kl_min,
                        fl_unit_b if fl_taus else None,
                    )  # fmt: skip
            elif n_look:
                notes.append(f"{s}: every node is within {g.kl_min:g} nats of {fams} (uniform)")
        hyps.append(h)
    if not hyps:
        raise ValueError("no candidate structure can be built for this record; " + "; ".join(notes))
    if len(hyps) == 1 and len(structures) > 1:
        notes.append(f"only {hyps[0].name} could be built: its probability is 1 by construction")
    return hyps


def _hypothesis(structure, axes: dict, bias_sigma, q_sd, fl_taus=()) -> Hypothesis:
    """Product of the per-component node lists as one explicit node list (uniform prior)."""
    names = structure_params(structure)
    groups = []  # tuples of names that vary together
    seen = set()
    for k in names:
        if k in seen:
            continue
        if k.startswith(("sigma_gm", "tau_gm")):
            grp = tuple(x for x in names if x.startswith(("sigma_gm", "tau_gm")))
        else:
            grp = (k,)
        seen.update(grp)
        groups.append(grp)
    sizes = [len(axes[grp[0]]) for grp in groups]
    idx = np.meshgrid(*[np.arange(s) for s in sizes], indexing="ij")
    values = {}
    for grp, ii in zip(groups, idx, strict=True):
        for k in grp:
            values[k] = np.asarray(axes[k])[ii.reshape(-1)]
    model = error_model(structure, bias_sigma, q_sd, fl_taus)
    return Hypothesis(model, Nodes({k: values[k] for k in names}), name=structure)
