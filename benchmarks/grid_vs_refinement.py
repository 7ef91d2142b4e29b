"""Fixed against refined grids at Monte Carlo scale, on the same simulated runs.

The north-finding job (`apps.north_finding`, default 300 s, Wiener truth, both drift
hypotheses unless --hypotheses wiener): every run r (key fold_in(PRNGKey(seed), r)) goes
through the fixed-grid bank and through the refined bank (`NorthFinding(refine=True)`: each run
refines its σ_w and (σ_m, τ) grids on its own record inside the compiled batch,
`run_refined`; the heading stays on its grid), both as `jax.jit(jax.vmap(...))`
over chunks of runs. Per estimator, at every saved step, over the runs where it is finite:

- σ_w under the Wiener hypothesis (Wiener truth): RMSE, RMS SD, RMSE / RMS SD with its Monte
  Carlo interval ratio × (1 ± 1.96/√(2n)), mean NEES with its χ² interval;
- heading K, model average over the hypotheses (no oracle) and the true hypothesis' (oracle):
  the same, and the Cramér–Rao bound;
- log-evidence of the Wiener hypothesis against a fine fixed reference grid (`--ref-nodes`
  σ_w cells tiling the same support, the same heading grid) on the first `--ref-runs` runs:
  RMS and max error; with both hypotheses, the Gauss–Markov log-evidence against a
  `--ref-markov-nodes`² (σ_m, τ) reference tiling the same support, and each estimator's
  P(Wiener) against the one the two references give, on the same runs;
- per-run time (warm: compile excluded, measured apart), and per hypothesis how many runs each
  `RefineResult` code took.

`--known-theta` adds the bank with the true drift parameters known (the true hypothesis' grid
is the single true node): the heading posterior given θ, against which the heading calibration
of the fixed and refined banks is read.

The per-run function is the job's own `estimate_run` (bank, model average, σ_w, the two
LSQ baselines) without the adaptive-KF baselines the job's full study adds: the study reports
neither, and they would cost both estimators the same time.

With `--out DIR` every chunk of runs is written to DIR as it finishes (`chunk_<first run>.npz`,
with its side-by-side times) and a rerun of the same command resumes: only the missing chunks
run, and the report is taken over every chunk in DIR. `--cache DIR` turns on JAX's persistent
compilation cache; observed here, it stored only the small helper programs, not the two study
programs (likely their host callbacks, e.g. `eqx.error_if`'s, keep them out), so a resumed
run compiles again.

    python benchmarks/grid_vs_refinement.py [--runs 500] [--chunk 16] [--out DIR] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from adaptive_jax import run_bank  # noqa: E402
from adaptive_jax.apps import north_finding as nf  # noqa: E402
from adaptive_jax.apps import north_finding_mc as nfm  # noqa: E402
from adaptive_jax.montecarlo import chi2_quantile, ratio_interval  # noqa: E402


def stats(err, sd):
    """RMSE, RMS SD, ratio and its interval, NEES and its χ² interval per saved step."""
    err = np.asarray(err, dtype=float)
    sd = np.asarray(sd, dtype=float)
    ok = np.isfinite(err) & np.isfinite(sd) & (sd > 0)
    n = ok.sum(0)
    e2 = np.where(ok, err, 0.0) ** 2
    s2 = np.where(ok, sd, 1.0) ** 2
    rmse = np.sqrt(e2.sum(0) / n)
    rms_sd = np.sqrt(np.where(ok, s2, 0.0).sum(0) / n)
    ratio = rmse / rms_sd
    lo, hi = ratio_interval(ratio, n)
    nees = np.where(ok, e2 / s2, 0.0).sum(0) / n
    nn = int(n.min())
    return dict(
        count=n,
        rmse=rmse,
        rms_sd=rms_sd,
        ratio=ratio,
        ratio_lo=lo,
        ratio_hi=hi,
        nees=nees,
        nees_lo=chi2_quantile(0.025, nn) / nn,
        nees_hi=chi2_quantile(0.975, nn) / nn,
    )


def reference_cfg(cfg: nf.NorthFinding, nodes: int) -> nf.NorthFinding:
    """The Wiener hypothesis alone on `nodes` log-spaced σ_w nodes whose cells tile exactly the
    support of the coarse grid's implied log-uniform prior (its outer cell edges)."""
    return dataclasses.replace(
        cfg,
        hypotheses="wiener",
        n_sigma_w=nodes,
        sigma_w_range=_tiling(*cfg.sigma_w_range, cfg.n_sigma_w, nodes),
        refine=False,
    )


def _tiling(lo: float, hi: float, n_coarse: int, nodes: int) -> tuple[float, float]:
    """The (first, last) of `nodes` log-spaced nodes whose cells tile exactly the support of
    an n_coarse-node log axis on [lo, hi] with equal weights (its outer cell edges)."""
    half = 0.5 * math.log(hi / lo) / (n_coarse - 1)
    a, b = math.log(lo) - half, math.log(hi) + half
    du = (b - a) / nodes
    return math.exp(a + du / 2), math.exp(b - du / 2)


def markov_reference_cfg(cfg: nf.NorthFinding, nodes: int) -> nf.NorthFinding:
    """The Gauss–Markov hypothesis on `nodes` × `nodes` (σ_m, τ) cells tiling the support of
    the job's coarse (σ_m, τ) grid (the same implied log-uniform prior), the same headings;
    the Wiener hypothesis on one node (only the Gauss–Markov log-evidence is read)."""
    return dataclasses.replace(
        cfg,
        hypotheses="both",
        n_markov_sigma=nodes,
        markov_sigma_range=_tiling(*cfg.markov_sigma_range, cfg.n_markov_sigma, nodes),
        n_markov_tau=nodes,
        markov_tau_range=_tiling(*cfg.markov_tau_range, cfg.n_markov_tau, nodes),
        n_sigma_w=1,
        sigma_w_range=(cfg.sigma_w, cfg.sigma_w),
        refine=False,
    )


def known_theta_cfg(cfg: nf.NorthFinding) -> nf.NorthFinding:
    """The true hypothesis' covariance parameters known: its grid is the single true node
    (the heading, and the other hypothesis' grid, as in `cfg`). Its heading posterior is then
    the exact one given θ: calibrated on average over the uniformly drawn headings, which
    separates the effect of not knowing θ from that of the grid."""
    if cfg.drift == "wiener":
        return dataclasses.replace(cfg, n_sigma_w=1, sigma_w_range=(cfg.sigma_w, cfg.sigma_w))
    return dataclasses.replace(
        cfg,
        n_markov_sigma=1,
        markov_sigma_range=(cfg.markov_sigma, cfg.markov_sigma),
        n_markov_tau=1,
        markov_tau_range=(cfg.markov_tau_s, cfg.markov_tau_s),
    )


def run_fn(cfg: nf.NorthFinding):
    """key -> the job's per-run outputs (`estimate_run`) on the simulated record, plus
    sigma_w_error (or the Gauss–Markov parameters' errors)."""

    def one(key):
        K, _, ys = nf.simulate_run(cfg, key)
        return nfm.with_parameter_errors(cfg, nf.estimate_run(cfg, K, ys, observed=True))

    return one


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=500)
    ap.add_argument("--chunk", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--drift", choices=("wiener", "markov"), default="wiener")
    ap.add_argument("--hypotheses", choices=("both", "wiener"), default="both")
    ap.add_argument("--ref-runs", type=int, default=16)
    ap.add_argument("--ref-nodes", type=int, default=400)
    ap.add_argument(
        "--ref-markov-nodes",
        type=int,
        default=40,
        help="(sigma_m, tau) nodes per axis of the Gauss-Markov fine reference (0: none)",
    )
    ap.add_argument("--time-budget", type=float, default=None, help="stop after this many s")
    ap.add_argument(
        "--known-theta",
        action="store_true",
        help="also the bank with the true hypothesis' drift parameters known (one node)",
    )
    ap.add_argument("--json", default=None)
    ap.add_argument("--out", default=None, help="folder of per-chunk results (resumable)")
    ap.add_argument("--cache", default=None, help="persistent compilation cache folder")
    ap.add_argument(
        "--estimators", default=None, help="comma-separated subset of fixed,refined,known_theta"
    )
    ap.add_argument(
        "--report-only", action="store_true", help="report over the chunks in --out, run none"
    )
    args = ap.parse_args()
    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)

    base = nf.NorthFinding(duration_s=args.duration, drift=args.drift, hypotheses=args.hypotheses)
    cfgs = {"fixed": base, "refined": dataclasses.replace(base, refine=True)}
    if args.known_theta:
        cfgs["known_theta"] = known_theta_cfg(base)
    if args.estimators:
        keep = args.estimators.split(",")
        unknown = set(keep) - set(cfgs)
        if unknown:
            raise SystemExit(f"--estimators: unknown {sorted(unknown)}, have {sorted(cfgs)}")
        cfgs = {n: c for n, c in cfgs.items() if n in keep}
    ref_cfg = reference_cfg(base, args.ref_nodes)
    root = jax.random.PRNGKey(args.seed)
    t_saved = nf.saved_times(base)

    fns = {name: jax.jit(jax.vmap(run_fn(c))) for name, c in cfgs.items()}
    ts_ref = ref_cfg.times()
    ref_hyps = ref_cfg.hypotheses_list()

    def ref_one(key):
        _, _, ys = nf.simulate_run(base, key)
        return run_bank(ref_hyps, ys, ts_ref, save_every=base.save_stride).log_evidence[:, 0]

    ref_fn = jax.jit(jax.vmap(ref_one))
    mref = args.ref_markov_nodes if args.hypotheses == "both" else 0
    if mref:
        mref_hyps = markov_reference_cfg(base, mref).hypotheses_list()[1:]

        def mref_one(key):
            _, _, ys = nf.simulate_run(base, key)
            res = run_bank(mref_hyps, ys, ts_ref, save_every=base.save_stride, observed=True)
            return res.log_evidence[:, 0]

        mref_fn = jax.jit(jax.vmap(mref_one))

    def keys_of(lo, n):
        return jax.vmap(lambda r: jax.random.fold_in(root, r))(jnp.arange(lo, lo + n))

    # the folder's settings must be this command's (apart from how it is run and reported)
    how = ("json", "out", "cache", "time_budget", "report_only")
    study = {k: v for k, v in vars(args).items() if k not in how}
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        sfile = os.path.join(args.out, "settings.json")
        if os.path.exists(sfile):
            with open(sfile) as fh:
                old = json.load(fh)
            diff = {k: (old.get(k), v) for k, v in study.items() if old.get(k) != v}
            if diff:
                raise SystemExit(f"--out {args.out} holds another study: (theirs, ours) {diff}")
        else:
            with open(sfile, "w") as fh:
                json.dump(study, fh, indent=1)

    def chunk_file(lo):
        return os.path.join(args.out, f"chunk_{lo:05d}.npz") if args.out else None

    starts = list(range(0, args.runs, args.chunk))
    todo = [lo for lo in starts if not (args.out and os.path.exists(chunk_file(lo)))]
    if args.report_only:
        if not args.out:
            raise SystemExit("--report-only needs --out")
        todo = []
    compile_s, per_run, outs = {}, {n: [] for n in fns}, {lo: None for lo in starts}
    per_run_cpu = {n: [] for n in fns}
    if args.out and os.path.exists(os.path.join(args.out, "compile.json")):
        with open(os.path.join(args.out, "compile.json")) as fh:
            compile_s = json.load(fh)
    for lo in starts:  # earlier chunks of a resumed study
        if args.out and os.path.exists(chunk_file(lo)):
            with np.load(chunk_file(lo)) as z:
                outs[lo] = {
                    n: {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith(n + "/")}
                    for n in fns
                }
                for n in fns:
                    per_run[n].append(float(z[f"time/{n}"]))
                    if f"cpu/{n}" in z.files:
                        per_run_cpu[n].append(float(z[f"cpu/{n}"]))
    if todo:
        k0 = keys_of(0, args.chunk)
        first = {}
        for name, f in fns.items():
            t = time.perf_counter()
            fns[name] = f.lower(k0).compile()
            first[name] = time.perf_counter() - t
            print(f"compiled {name} in {first[name]:.1f} s", flush=True)
        if not compile_s:  # the first process's compile times (a resumed one may hit the cache)
            compile_s = first
            if args.out:
                with open(os.path.join(args.out, "compile.json"), "w") as fh:
                    json.dump(compile_s, fh)
    t_start = time.perf_counter()
    for lo in todo:
        n = min(args.chunk, args.runs - lo)
        keys = keys_of(lo, args.chunk)  # a constant batch shape; the tail is dropped
        res, times, cpu = {}, {}, {}
        for name, f in fns.items():
            t, c = time.perf_counter(), time.process_time()
            out = jax.block_until_ready(f(keys))
            times[name] = (time.perf_counter() - t) / args.chunk
            # CPU seconds of all the process' threads: on a loaded machine the wall time
            # measures the scheduler's share as much as the work
            cpu[name] = (time.process_time() - c) / args.chunk
            per_run[name].append(times[name])
            per_run_cpu[name].append(cpu[name])
            res[name] = {k: np.asarray(v)[:n] for k, v in out.items()}
        outs[lo] = res
        if args.out:
            flat = {f"{a}/{k}": v for a, d in res.items() for k, v in d.items()}
            flat.update({f"time/{a}": np.asarray(v) for a, v in times.items()})
            flat.update({f"cpu/{a}": np.asarray(v) for a, v in cpu.items()})
            tmp = chunk_file(lo) + ".part.npz"
            np.savez(tmp, **flat)
            os.replace(tmp, chunk_file(lo))  # a chunk is there whole or not at all
        el = time.perf_counter() - t_start
        print(f"runs {lo}-{lo + n - 1} done, {el:.0f} s, wall {times}, cpu {cpu}", flush=True)
        if args.time_budget is not None and el > args.time_budget:
            print(f"time budget reached after run {lo + n - 1}", flush=True)
            break
    done = [lo for lo in starts if outs[lo] is not None]
    R = sum(min(args.chunk, args.runs - lo) for lo in done)
    data = {
        n: {k: np.concatenate([outs[lo][n][k] for lo in done]) for k in outs[done[0]][n]}
        for n in fns
    }

    # fine reference log-evidences on the first runs (cached in --out): the Wiener hypothesis,
    # and with both hypotheses the Gauss–Markov one on the same runs
    nref = min(args.ref_runs, R)

    def reference(fn, name):
        path = os.path.join(args.out, f"{name}.npy") if args.out else None
        if path and os.path.exists(path):
            return np.load(path)
        z = np.concatenate(
            [np.asarray(fn(keys_of(lo, min(8, nref - lo)))) for lo in range(0, nref, 8)]
        )
        if path:
            np.save(path, z)
        return z

    t = time.perf_counter()
    ref = reference(ref_fn, f"reference_{nref}")
    mref_z = reference(mref_fn, f"reference_markov_{mref}_{nref}") if mref else None
    ref_s = time.perf_counter() - t

    bound = np.degrees(np.asarray(nf.heading_bound(base)))[nfm.saved_steps(base)]
    report = {
        "settings": {**vars(args), "runs_done": R},
        "time_s": t_saved.tolist(),
        "compile_s": compile_s,
        "reference_s": ref_s,
        "per_run_s": {n: float(np.median(v)) for n, v in per_run.items()},
        "per_run_s_by_chunk": per_run,
        "per_run_cpu_s": {n: float(np.median(v)) for n, v in per_run_cpu.items() if v},
        "per_run_cpu_s_by_chunk": per_run_cpu,
        "bound_deg": bound.tolist(),
        "estimators": {},
    }
    wi = base.hypothesis_names.index("wiener")
    for name, d in data.items():
        est = {
            "heading_model_average": stats(d["error_deg"], d["sd_deg"]),
            "heading_most_probable": stats(d["map_error_deg"], d["map_sd_deg"]),
            "heading_true_hypothesis": stats(d["true_hyp_error_deg"], d["true_hyp_sd_deg"]),
        }
        if name == "known_theta":  # a single node: no parameter posterior
            pass
        elif base.drift == "wiener":
            est["sigma_w"] = stats(d["sigma_w_error"], d["sigma_w_sd"])
        else:
            for p in ("markov_sigma", "markov_tau"):
                if f"{p}_error" in d:
                    est[p] = stats(d[f"{p}_error"], d[f"{p}_sd"])
        lz = d["log_evidence"][:nref, :, wi]
        dz = lz - ref
        est["log_evidence_error"] = {
            "runs": nref,
            "rms": np.sqrt(np.mean(dz**2, 0)),
            "max_abs": np.max(np.abs(dz), 0),
        }
        if mref_z is not None:
            mi = base.hypothesis_names.index("markov")
            dm = d["log_evidence"][:nref, :, mi] - mref_z
            est["log_evidence_error_markov"] = {
                "runs": nref,
                "nodes": mref,
                "rms": np.sqrt(np.mean(dm**2, 0)),
                "max_abs": np.max(np.abs(dm), 0),
            }
            # P(Wiener) from the two fine references (equal hypothesis priors) against this
            # estimator's on the same runs
            p_ref = 1.0 / (1.0 + np.exp(np.clip(mref_z - ref, -700, 700)))
            p_est = d["probabilities"][:nref, :, wi]
            est["p_wiener_vs_reference"] = {
                "runs": nref,
                "estimator_mean": np.mean(p_est, 0),
                "reference_mean": np.mean(p_ref, 0),
                "rms_difference": np.sqrt(np.mean((p_est - p_ref) ** 2, 0)),
            }
        if cfgs[name].refine:
            est["refine_result_counts"] = nf.code_counts(d, base.hypothesis_names)
        # mean posterior probability of each hypothesis per saved step: the model average's
        # mixture, which widens its SD while the wrong structure still has weight
        est["mean_probability"] = dict(
            zip(base.hypothesis_names, np.mean(d["probabilities"], 0).T, strict=True)
        )
        report["estimators"][name] = est

    rows = [int(np.searchsorted(t_saved, s - 1e-9)) for s in (10, 16, 60, 300)]
    rows = [i for i in rows if i < len(t_saved)]
    print(f"\n{R} runs, {base.duration_s:g} s, truth {base.drift}, hypotheses {args.hypotheses}")
    print(f"per-run s (warm): {report['per_run_s']}; compile s: {compile_s}")
    for name, est in report["estimators"].items():
        print(f"--- {name}")
        for q, s in est.items():
            skip = ("refine_result_counts", "log_evidence_error", "mean_probability")
            if q in skip or q in ("log_evidence_error_markov", "p_wiener_vs_reference"):
                continue
            for i in rows:
                print(
                    f"{q:>24} t={t_saved[i]:5.0f}  RMSE {s['rmse'][i]:.4g}  RMS SD "
                    f"{s['rms_sd'][i]:.4g}  ratio {s['ratio'][i]:.3f} "
                    f"[{s['ratio_lo'][i]:.3f}, {s['ratio_hi'][i]:.3f}]  NEES {s['nees'][i]:.3g}"
                    f" [{s['nees_lo']:.3g}, {s['nees_hi']:.3g}]  n={int(s['count'][i])}"
                )
        le = est["log_evidence_error"]
        print(
            "       log-evidence error (Wiener, vs fine reference, "
            f"{le['runs']} runs): "
            + ", ".join(
                f"t={t_saved[i]:.0f} RMS {le['rms'][i]:.3g} max {le['max_abs'][i]:.3g}"
                for i in rows
            )
        )
        if "log_evidence_error_markov" in est:
            le, pw = est["log_evidence_error_markov"], est["p_wiener_vs_reference"]
            print(
                f"       log-evidence error (Markov, vs {le['nodes']}² reference, "
                f"{le['runs']} runs): "
                + ", ".join(
                    f"t={t_saved[i]:.0f} RMS {le['rms'][i]:.3g} max {le['max_abs'][i]:.3g}"
                    for i in rows
                )
            )
            print(
                "       P(wiener) on those runs, this / reference (RMS difference): "
                + ", ".join(
                    f"t={t_saved[i]:.0f} {pw['estimator_mean'][i]:.3f} / "
                    f"{pw['reference_mean'][i]:.3f} ({pw['rms_difference'][i]:.3f})"
                    for i in rows
                )
            )
        if "refine_result_counts" in est:
            print(f"       refinement results: {est['refine_result_counts']}")
        print(
            "       mean probability: "
            + "; ".join(
                f"t={t_saved[i]:.0f} "
                + ", ".join(f"{h} {p[i]:.3f}" for h, p in est["mean_probability"].items())
                for i in rows
            )
        )
    print("bound (deg): " + ", ".join(f"t={t_saved[i]:.0f} {bound[i]:.3g}" for i in rows))
    if "refined" in per_run and "fixed" in per_run:
        ratio = report["per_run_s"]["refined"] / report["per_run_s"]["fixed"]
        print(f"refined / fixed per-run time: {ratio:.2f}")
        report["refined_over_fixed_time"] = ratio
        if per_run_cpu["refined"] and per_run_cpu["fixed"]:
            r_cpu = report["per_run_cpu_s"]["refined"] / report["per_run_cpu_s"]["fixed"]
            print(f"refined / fixed per-run CPU time: {r_cpu:.2f}")
            report["refined_over_fixed_cpu"] = r_cpu
    if args.json:

        def js(x):
            if isinstance(x, dict):
                return {k: js(v) for k, v in x.items()}
            if isinstance(x, np.ndarray | np.generic):
                return x.tolist()
            return x

        with open(args.json, "w") as fh:
            json.dump(js(report), fh, indent=1)
        print(f"written to {args.json}")


if __name__ == "__main__":
    main()
