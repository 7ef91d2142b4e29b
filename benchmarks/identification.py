"""Sensor error identification study (issue 7): simulated structures and the ADIS16405 data.

    python benchmarks/identification.py --part sim --runs 20 --length 10000
    python benchmarks/identification.py --part real --decimate 100
    python benchmarks/identification.py --part long --record imu1 --axis 0

Simulated: each structure of the candidate set as truth at 1 Hz (parameters below, inside the
grids), `--runs` records of `--length` samples; the grids are built once per truth from run 0's
record (`candidate_hypotheses`) and shared by all its runs (one compiled, vmapped bank). Reports
the fraction of runs whose true structure has probability > 0.99 at the end and at earlier
times, and per parameter RMSE / RMS computed SD (in the decided-true runs) of the refined
estimates (`refine_parameters`, what `identify` reports; `--no-refine` skips them) and of the
grid's, and each truth's Whittle distance to the other families (`family_distances`).
`--true-only` runs each truth's own structure alone: the calibration over every run at a
fraction of the cost (its node weights are those of the full bank), no identification.
Real: every recording and axis, decimated, full candidate set with the 0.05 deg/s quantisation.
Long (`--part long`, issue 19): one raw 100 Hz record (1e6 samples) through the whole
`adaptive-jax identify` command, automatic decimation, with the time of each stage.
Both parts use the default grids (`GridSpec()`: look-alike GM+RW / 2GM / FL+RW nodes
soft-pruned to a small share of their hypothesis's prior); `--prune on` / `off` and
`--lookalike-mass` compare other grids.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import adaptive_jax as aj  # noqa: E402
from adaptive_jax import identify as idn  # noqa: E402
from adaptive_jax.montecarlo import ratio_interval  # noqa: E402

RATE = 1.0
S_WN = 0.04  # deg/s per sample at 1 Hz: ARW 2.4 deg/√h
STRUCTURES = idn.CANDIDATES
# per-truth seed offsets (fixed, so a truth's records do not depend on the candidate set)
SEED_OFFSET = {
    s: k
    for k, s in enumerate(
        ("WN+B", "WN+B+RW", "WN+B+GM", "WN+B+GM+RW", "WN+B+2GM", "WN+B+FL", "WN+B+FL+RW")
    )
}


def between_nodes(truth, nodes):
    """`truth` (on a node of `nodes`) moved, on every axis but σ_wn, to the geometric midpoint
    between its node and the next node up that axis (τ: the τ nodes; amplitudes: the nodes that
    share the truth's other coordinates, look-alikes included; the next node down at the top
    of an axis): the truth farthest from the grid."""
    keys = [k for k in truth if k != "sigma_wn"]
    out = dict(truth)
    for k in keys:
        same = np.ones(len(nodes[k]), bool)
        if not k.startswith("tau"):  # τ axes are shared by all σ nodes: every τ value counts
            for o in keys:
                if o != k:
                    same &= np.isclose(nodes[o], truth[o], rtol=1e-9)
        axis = np.unique(nodes[k][same])
        up, down = axis[axis > truth[k] * (1 + 1e-9)], axis[axis < truth[k] * (1 - 1e-9)]
        if up.size or down.size:
            out[k] = float(np.sqrt(truth[k] * (up.min() if up.size else down.max())))
    return out


def design_grid(
    length, seed=12345, grid=None, structures=STRUCTURES, between=False, lookalikes=None
):
    """The candidate grids for a `length`-sample 1 Hz record of white noise S_WN (the data's
    scale and rate fix every extent) and the study's truths placed on nodes shared by all the
    structures that hold that component: RW σ_w on the node nearest 2.5× its lowest; GM on the
    middle τ node and middle σ node; FL's B on its middle node; GM+RW, 2GM and FL+RW on the
    middle one of their main nodes (those
    detectable against the nested smaller structures: the nodes with the largest prior
    weight, or the kept nodes of a hard-pruned grid). All truths use σ_wn = S_WN (between the
    WN nodes, which follow the data)."""
    y = np.asarray(jax.random.normal(jax.random.PRNGKey(seed), (length,))) * S_WN
    # the single-component grids fix the truths, whether or not their structure is a candidate
    built = list(dict.fromkeys([*structures, "WN+B+RW", "WN+B+GM", "WN+B+FL"]))
    all_hyps = idn.candidate_hypotheses(y, RATE, built, grid=grid, lookalikes=lookalikes)
    hyps = [h for h in all_hyps if h.name in structures]
    nodes, every = {}, {}
    for h in all_hyps:
        lp = np.asarray(h.log_prior)
        main = lp >= lp.max() - 1e-9  # soft-pruned grids: the look-alikes weigh less
        every[h.name] = {k: np.asarray(v) for k, v in h.nodes().items()}
        nodes[h.name] = {k: v[main] for k, v in every[h.name].items()}
    rw = np.unique(nodes["WN+B+RW"]["sigma_rw"])
    rw_truth = rw[np.argmin(np.abs(np.log(rw / (2.5 * rw[0]))))]  # the node nearest 2.5× the lowest

    def surviving(name):  # the middle of the main nodes, WN at S_WN
        v = nodes[name]
        j = len(v["sigma_wn"]) // 2
        return {"sigma_wn": S_WN, **{k: float(x[j]) for k, x in v.items() if k != "sigma_wn"}}

    truth = {
        "WN+B": {"sigma_wn": S_WN},
        "WN+B+RW": {"sigma_wn": S_WN, "sigma_rw": float(rw_truth)},
    }
    if "WN+B+GM" in nodes:  # left out when the record is too short for a τ range
        gm = nodes["WN+B+GM"]
        taus = np.unique(gm["tau_gm"])
        t_mid = taus[len(taus) // 2]
        s_gm = np.unique(gm["sigma_gm"][gm["tau_gm"] == t_mid])
        s_mid = s_gm[len(s_gm) // 2]
        truth["WN+B+GM"] = {"sigma_wn": S_WN, "sigma_gm": float(s_mid), "tau_gm": float(t_mid)}
    if "WN+B+FL" in nodes:
        fl = np.unique(nodes["WN+B+FL"]["b_fl"])
        truth["WN+B+FL"] = {"sigma_wn": S_WN, "b_fl": float(fl[len(fl) // 2])}
    for name in ("WN+B+GM+RW", "WN+B+2GM", "WN+B+FL+RW"):
        if name in nodes:
            truth[name] = surviving(name)
    truth = {k: truth[k] for k in [h.name for h in hyps] if k in truth}
    if between:
        truth = {k: between_nodes(v, every[k]) for k, v in truth.items()}
    return hyps, truth


def _calibration(mean, sd, truth, ok):
    """RMSE, RMS SD, their ratio with its interval, fraction within 2 SD, over the runs `ok`."""
    if not ok.any():
        return {"truth": truth, "rmse": None, "rms_sd": None, "within_2sd": None}
    err, sdv = mean[ok] - truth, sd[ok]
    out = {
        "truth": truth,
        "rmse": float(np.sqrt(np.mean(err**2))),
        "rms_sd": float(np.sqrt(np.mean(sdv**2))),
        "within_2sd": float(np.mean(np.abs(err) <= 2 * sdv)),
    }
    if out["rms_sd"] > 0:
        out["ratio"] = out["rmse"] / out["rms_sd"]
        lo, hi = ratio_interval(out["ratio"], int(ok.sum()))
        out["ratio_interval"] = [float(lo), float(hi)]
    return out


def simulated(
    runs,
    length,
    seed=0,
    save_every=100,
    truths=STRUCTURES,
    grid=None,
    structures=None,
    between=False,
    refine=True,
    truths_from=None,
    true_only=False,
    evidence="grid",
):
    ts = jnp.arange(1, length + 1) / RATE
    lookalikes = {}
    hyps, TRUTH = design_grid(
        length,
        grid=grid,
        structures=structures or STRUCTURES,
        between=between,
        lookalikes=lookalikes,
    )
    if truths_from is not None:  # the truths of another record length's grid (fixed truths)
        TRUTH = design_grid(
            truths_from, grid=grid, structures=structures or STRUCTURES, between=between
        )[1]
    names = [h.name for h in hyps]
    left_out = [s for s in truths if s not in TRUTH]
    if left_out:
        print(f"truths left out (no grid for a {length}-sample record): {left_out}", flush=True)
        truths = [s for s in truths if s in TRUTH]
    print("truths", json.dumps(TRUTH), flush=True)
    print("nodes", {h.name: h.num_nodes for h in hyps}, flush=True)
    dist = family_distances(
        {k: v for k, v in TRUTH.items() if k in truths}, length, idn.flicker_taus_of(hyps)
    )
    print("distances (nats) to the closest member of the other families", dist, flush=True)
    out = {"truths": TRUTH, "nodes": {h.name: h.num_nodes for h in hyps}, "distances": dist}
    for s in truths:
        th = TRUTH[s]
        model = idn.error_model(s, bias_sigma=0.5, flicker_taus=idn.flicker_taus_of(hyps))
        keys = jax.random.split(jax.random.PRNGKey(seed + SEED_OFFSET[s]), runs)
        ys = jax.vmap(lambda k, m=model, th=th: aj.simulate(m, th, k, ts)[1][:, 0])(keys)
        k_true = names.index(s)
        # --true-only: the true structure's bank alone (its node weights, hence its grid and
        # refined posteriors, are those of the full bank; the identification is not measured)
        hyps_run, k_run = ([hyps[k_true]], 0) if true_only else (hyps, k_true)

        @eqx.filter_jit
        def run(ys, hyps=hyps_run, k_true=k_run):
            def one(y):
                r = aj.run_bank(hyps, y, ts, save_every=save_every, save_nodes=refine)
                lw = r.log_weights[k_true][-1] if refine else None
                return r.probabilities, r.theta_mean[k_true], r.theta_sd[k_true], lw

            return jax.lax.map(one, ys)

        t0 = time.perf_counter()
        probs, mean, sd, logw = run(ys)
        probs = np.asarray(probs)
        wall = time.perf_counter() - t0
        t = (np.arange(save_every - 1, length, save_every) + 1) / RATE
        correct = probs[:, :, k_run] > 0.99  # (R, S)
        # the decision's end-of-record probabilities (`identify(..., evidence=)`): the grid's,
        # or the refined evidences' (every run, or with "auto" the runs the grid leaves open)
        p_end = probs[:, -1, :].copy()
        redo = []
        if evidence != "grid" and not true_only:
            redo = [i for i in range(runs) if evidence == "refined" or p_end[i].max() <= 0.99]
        t2 = time.perf_counter()
        for i in redo:
            r = aj.run_bank(hyps, ys[i], ts, save_every=length, save_nodes=True)
            lz, _ = idn.refined_log_evidence(
                hyps, ys[i], RATE, np.asarray(r.log_evidence[-1]),
                [np.asarray(w[-1]) for w in r.log_weights], lookalikes=lookalikes,
            )  # fmt: skip
            p = np.exp(lz - lz.max())
            p_end[i] = p / p.sum()
            print(f"  {s}: run {i} refined evidences, P {np.round(p_end[i], 4)}", flush=True)
        wall_evidence = time.perf_counter() - t2
        ok = p_end[:, k_run] > 0.99  # --true-only: every run (P = 1 by construction)
        grid_mean = {k: np.asarray(v)[:, -1] for k, v in mean.items()}
        grid_sd = {k: np.asarray(v)[:, -1] for k, v in sd.items()}
        # the reported estimates (`identify`): the refined posterior of the decided structure,
        # the grid's where the refinement keeps the grid
        est_mean = {k: v.copy() for k, v in grid_mean.items()}
        est_sd = {k: v.copy() for k, v in grid_sd.items()}
        statuses = {}
        t1 = time.perf_counter()
        if refine:
            h_true = hyps[k_true]
            for i in np.flatnonzero(ok):
                pr = idn.refine_parameters(h_true, ys[i], RATE, log_weights=logw[i])
                statuses[pr.status] = statuses.get(pr.status, 0) + 1
                if pr.refined:
                    for k in th:
                        est_mean[k][i], est_sd[k][i] = pr.theta[k], pr.theta_sd[k]
                if i % 10 == 0:
                    print(f"  {s}: refined run {i} ({pr.status}, {pr.wall_s:.1f} s)", flush=True)
        wall_refine = time.perf_counter() - t1
        calib = {}
        for k in th:
            calib[k] = _calibration(est_mean[k], est_sd[k], th[k], ok)
            if refine:
                calib[k]["grid"] = _calibration(grid_mean[k], grid_sd[k], th[k], ok)
        marks = [m for m in (300, 1000, 2000, 3000, 5000, 10000, 20000, 30000) if m <= length]
        out[s] = {
            "true_structure_only": bool(true_only),
            "fraction_correct_end": None if true_only else float(ok.mean()),
            "evidence": evidence,
            "grid_fraction_correct_end": None if true_only else float(correct[:, -1].mean()),
            "refined_evidence_runs": len(redo),
            "refined_evidence_correct": int(np.sum(ok[redo])) if redo else 0,
            "wall_evidence_s": wall_evidence,
            "fraction_correct_vs_time": None
            if true_only
            else {f"{m:g}": float(correct[:, int(np.searchsorted(t, m))].mean()) for m in marks},
            "mean_final_probabilities": None
            if true_only
            else dict(zip(names, p_end.mean(0).tolist(), strict=True)),
            "min_final_p_true": None if true_only else float(p_end[:, k_true].min()),
            "calibration": calib,
            "refinement_status": statuses,
            "runs": runs,
            "wall_s": wall,
            "wall_refine_s": wall_refine,
        }
        print(s, json.dumps(out[s]), flush=True)
    return out


def family_distances(truth, length, flicker_taus=()):
    """Whittle divergence (nats over a `length`-sample record) from each truth's spectrum to the
    closest member of each family WN+B, WN+B+RW, WN+B+GM, WN+B+GM+RW that does not hold the
    truth (fine brute-force grids, σ_wn within ±3 % of S_WN): the expected log-likelihood
    ratio of the truth against that structure's best fit. A few nats cannot give P > 0.99 in
    most records (its SD is about √(2·KL)), whatever the grid."""
    om, w = idn._kl_bins(length)
    wn = S_WN * np.exp(np.linspace(-0.03, 0.03, 7))
    rw = np.geomspace(1e-5, 1e-2, 40)[:, None] ** 2 / (4 * np.sin(om / 2) ** 2)
    sg, tg = np.geomspace(1e-3, 0.1, 45), np.geomspace(5.0, length / 5.0, 60)
    gm = np.array([[idn._spectrum("GM", (a, t), RATE, om) for t in tg] for a in sg])
    gm = gm.reshape(-1, om.size)

    fl_unit = idn._spectrum("FL", (1.0, flicker_taus), RATE, om) if flicker_taus else None

    def kl(st, q):
        r = st / q
        return np.sum(w * (r - 1 - np.log(r)), -1)

    out = {}
    for name, th in truth.items():
        st = idn.node_spectra({k: [v] for k, v in th.items()}, RATE, om, fl_unit=fl_unit)[0]
        d = {"WN+B": min(float(kl(st, np.full(om.shape, c * c))) for c in wn)}
        d["WN+B+RW"] = min(float(kl(st, c * c + rw).min()) for c in wn)
        d["WN+B+GM"] = min(float(kl(st, c * c + gm).min()) for c in wn)
        d["WN+B+GM+RW"] = min(
            float(kl(st, c * c + g[None, :] + rw).min()) for c in wn for g in gm[::2]
        )
        own = set(idn.structure_params(name))
        # families that hold the truth (nested in them) are at 0 by construction: left out
        out[name] = {k: v for k, v in d.items() if not own <= set(idn.structure_params(k))}
    return out


def real(
    decimate, files=range(1, 7), axes=range(3), grid=None, structures=STRUCTURES, evidence="auto"
):
    folder = idn.data_folder()
    if folder is None:
        print(
            "real part skipped: data folder absent (../shared/data/adis16405 or $ADAPTIVE_JAX_DATA)"
        )
        return {}
    taus = np.geomspace(0.1, 300, 25)
    out = {}
    for i in files:
        g = np.load(folder / f"imu{i}_gyro.npz")["gyro"]
        for c in axes:
            y = g[:, c]
            t0 = time.perf_counter()
            r = idn.identify(
                y,
                100.0,
                structures,
                decimate_by=decimate,
                quantisation=0.05,
                grid=grid,
                evidence=evidence,
            )
            wall = time.perf_counter() - t0
            _, ad, _ = idn.allan_deviation(y, 100.0, taus)
            ma = idn.model_adev(r, taus)
            s = r.decided or r.best
            # ARW incl. quantisation (the white part the Allan deviation sees)
            arw_tot = float(np.sqrt(r.theta[s]["sigma_wn"] ** 2 + r.quantisation_sd**2))
            arw_tot = float(idn.arw_from_sigma(arw_tot, r.rate_hz))
            _, ad1, _ = idn.allan_deviation(y, 100.0, [1.0])
            row = {
                "structure": s,
                "decided": r.decided,
                "decided_time_s": r.decided_time_s,
                "p_end": r.p_end(s),
                "evidence": r.evidence,
                "final_probabilities": {k: r.p_end(k) for k in r.structures},
                "grid_p_end": float(r.probabilities[-1, r.structures.index(s)]),
                "arw_deg_sqrt_h": r.physical[s]["arw_deg_sqrt_h"],
                "arw_total_deg_sqrt_h": arw_tot,
                "adev_1s_deg_sqrt_h": float(ad1[0] * 60),
                "arw_vs_adev1s": arw_tot / float(ad1[0] * 60) - 1,
                # the identified model: the decided structure, else the model average
                "max_adev_rel_err": float(np.max(np.abs(ma / ad - 1))),
                "max_adev_rel_err_most_probable": float(
                    np.max(np.abs(idn.model_adev(r, taus, s) / ad - 1))
                ),
                "physical": r.physical[s],
                "refinement": r.refinement.status if r.refinement is not None else None,
                "wall_s": wall,
            }
            out[f"imu{i}-{'xyz'[c]}"] = row
            print(f"imu{i}-{'xyz'[c]}", json.dumps(row), flush=True)
    return out


def long_record(
    record="imu1", axis=0, decimate=None, evidence="auto", quantisation=0.05, refine=True
):
    """One raw ADIS16405 record (100 Hz, 1e6 samples) through `adaptive-jax identify` (the
    CLI's own code path, automatic decimation unless `decimate`): the whole command's wall
    time, the time of each stage (wrapped timers: reading, choosing the decimation, building
    the candidate grids, the bank over time chunks, the look-alike densities, the refined
    evidences / parameters), and the machine's load average before and after."""
    import contextlib
    import io
    import os

    from adaptive_jax.apps import cli
    from adaptive_jax.bank import run as _bank

    folder = idn.data_folder()
    if folder is None:
        print("long part skipped: data folder absent")
        return {}
    stages = {}

    # the package's modules import these by name: wrap the name in every module that holds it
    mods = [m for k, m in sorted(sys.modules.items()) if k.startswith("adaptive_jax.identify.")]
    saved = []

    def timed(name, label):
        for mod in [*mods, _bank]:
            fn = getattr(mod, name, None)
            if fn is None:
                continue

            def wrap(*a, _fn=fn, **k):
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **k)
                finally:
                    stages[label] = stages.get(label, 0.0) + time.perf_counter() - t0

            setattr(mod, name, wrap)
            saved.append((mod, name, fn))

    timed("load_record", "read")
    timed("choose_decimation", "choose decimation")
    timed("candidate_hypotheses", "candidate grids")
    timed("run_bank", "bank runs (grid + refined)")
    timed("lookalike_density", "look-alike densities")
    timed("refine_parameters", "refine_parameters")
    timed("allan_deviation", "allan deviations")
    argv = ["identify", "--data", str(folder / f"{record}_gyro.npz"), "--rate", "100"]
    argv += ["--column", str(axis), "--quantisation", str(quantisation), "--evidence", evidence]
    if decimate is not None:
        argv += ["--decimate", str(decimate)]
    if not refine:
        argv += ["--no-refine"]
    load0 = os.getloadavg()
    out = io.StringIO()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with contextlib.redirect_stdout(out):
            cli.main(argv)
    finally:
        for mod, name, fn in saved:
            setattr(mod, name, fn)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    load1 = os.getloadavg()
    text = out.getvalue()
    print(text)
    print(f"{' '.join(argv)}\nwall {wall:.1f} s, CPU {cpu:.1f} s (all threads)")
    print(f"load average (1, 5, 15 min) before {load0}, after {load1}")
    for k, v in stages.items():
        print(f"  {k:>28}: {v:7.1f} s")
    return {"argv": argv, "wall_s": wall, "cpu_s": cpu, "stages_s": stages, "load": [load0, load1],
            "output": text}  # fmt: skip


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--part", choices=("sim", "real", "both", "long"), default="both")
    p.add_argument("--runs", type=int, default=100)
    p.add_argument("--length", type=int, default=10000)
    p.add_argument("--decimate", type=int, default=None, help="real: 100; long: automatic")
    p.add_argument("--record", default="imu1", help="long: the ADIS16405 record (imu1)")
    p.add_argument("--axis", type=int, default=0, help="long: its axis (0)")
    p.add_argument("--truths", nargs="+", default=None, help="default: the candidates")
    p.add_argument(
        "--structures", nargs="+", default=list(STRUCTURES), help="candidate set (CANDIDATES)"
    )
    p.add_argument(
        "--prune",
        choices=("soft", "on", "off"),
        default="soft",
        help="look-alike GM+RW / 2GM / FL+RW nodes: soft = small prior mass (the default grid), "
        "on = left out, off = uniform priors",
    )
    p.add_argument(
        "--lookalike-mass",
        type=float,
        nargs=3,
        default=None,
        metavar=("GMRW", "TWOGM", "FLRW"),
        help="GridSpec.lookalike_mass_gmrw, _2gm and _flrw (soft)",
    )
    p.add_argument(
        "--between-nodes",
        action="store_true",
        help="truths halfway (geometric) between nodes on every axis but σ_wn, not on them",
    )
    p.add_argument(
        "--truths-from",
        type=int,
        default=None,
        metavar="N",
        help="take the truths from the grid of an N-sample record (default: --length's)",
    )
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="parameters from the grid's nodes (default: the decided structure's refined "
        "posterior, as `identify` reports them)",
    )
    p.add_argument(
        "--true-only",
        action="store_true",
        help="run each truth's own structure alone: the parameters' calibration in every run, "
        "at a fraction of the cost (the identification, which needs the whole set, is not "
        "measured: use where a full run has shown it)",
    )
    p.add_argument(
        "--evidence",
        choices=("auto", "grid", "refined"),
        default=None,
        help="where the decision's end-of-record probabilities come from (identify's "
        "evidence=): the grid's, the refined evidences', or the refined ones where the grid "
        "leaves the record undecided (default: grid for sim, auto for real, as identify)",
    )
    p.add_argument("--json", default=None)
    a = p.parse_args()
    res = {}
    if a.prune == "soft":
        kw = {}
        if a.lookalike_mass is not None:
            m_gmrw, m_2gm, m_flrw = a.lookalike_mass
            kw = {
                "lookalike_mass_gmrw": m_gmrw,
                "lookalike_mass_2gm": m_2gm,
                "lookalike_mass_flrw": m_flrw,
            }
        grid = idn.GridSpec(**kw)
    else:
        grid = idn.GridSpec(
            prune=a.prune == "on",
            lookalike_mass_gmrw=None,
            lookalike_mass_2gm=None,
            lookalike_mass_flrw=None,
        )
    print("grid", grid, flush=True)
    if a.part in ("sim", "both"):
        res["simulated"] = simulated(
            a.runs,
            a.length,
            truths=a.truths or a.structures,
            grid=grid,
            structures=a.structures,
            between=a.between_nodes,
            refine=not a.no_refine,
            truths_from=a.truths_from,
            true_only=a.true_only,
            evidence=a.evidence or "grid",
        )
    if a.part in ("real", "both"):
        res["real"] = real(
            a.decimate or 100, grid=grid, structures=a.structures, evidence=a.evidence or "auto"
        )
    if a.part == "long":
        res["long"] = long_record(
            a.record, a.axis, a.decimate, a.evidence or "auto", refine=not a.no_refine
        )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=1)


if __name__ == "__main__":
    main()
