"""Monte Carlo throughput: the north-finding study (default settings, 300 s records) through
`adaptive_jax.monte_carlo` with an output folder, as `adaptive-jax montecarlo north-finding`.

Target (issue 5): 1000 runs × 300 s in under 5 minutes on this 2-core machine.

Reports compile + first chunk apart from the steady state: the first chunk's wall time minus
the steady per-chunk time ≈ compile; runs/s over the chunks after the first; the whole
study's wall time (including the Cramér–Rao bound computed when the study is created, and the
final reduction) and an extrapolation to 1000 runs = compile + 1000 / (steady runs/s).

    python benchmarks/montecarlo_speed.py --runs 200          # ~3-4 min here
    python benchmarks/montecarlo_speed.py --runs 1000 --chunk 32

`--sharing` instead measures, side by side in one process (float64), what sharing the
data-free work across a vmapped batch buys: `jax.jit(jax.vmap(run_fn))` at 1 and 32 runs
(per-run cost and its ratio), the paper's bank (180 headings × 24 σ_w, T = 6000) at 1 and 128
runs, each with `observed=True` (shared) and `observed=None` (per-run path), and the trace and
compile times of the default bank and of the run function (`jit(...).lower`, `.compile`).

    python benchmarks/montecarlo_speed.py --sharing --json sharing.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time

from adaptive_jax._devices import use_all_cpu_cores

use_all_cpu_cores()  # one XLA device per core: the runs are sharded over them

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from adaptive_jax.apps import north_finding as nf  # noqa: E402
from adaptive_jax.apps import north_finding_mc as nfm  # noqa: E402


def _timed(fn, arg, cpu=None):
    """(trace s, compile s, run s of a warm call) of jax.jit(fn) at arg, wall clock; with a
    dict `cpu`, the same three in process CPU seconds are stored in it (on a loaded machine
    they are the steadier measure)."""
    f = jax.jit(fn)
    c0, t0 = time.process_time(), time.perf_counter()
    lowered = f.lower(arg)
    c1, t1 = time.process_time(), time.perf_counter()
    comp = lowered.compile()
    c2, t2 = time.process_time(), time.perf_counter()
    jax.block_until_ready(comp(arg))
    c3, t3 = time.process_time(), time.perf_counter()
    jax.block_until_ready(comp(arg))
    if cpu is not None:
        cpu.update(trace_cpu_s=c1 - c0, compile_cpu_s=c2 - c1, run_cpu_s=time.process_time() - c3)
    return t1 - t0, t2 - t1, time.perf_counter() - t3


def sharing(args):
    import jax.numpy as jnp

    from adaptive_jax import run_bank

    info = {"machine": f"{platform.machine()} {os.cpu_count()} cores", "jax": jax.__version__}
    info["load_average_start"] = os.getloadavg()
    cfg = nf.NorthFinding(duration_s=args.duration)

    def keys(R):
        return jax.vmap(lambda r: jax.random.fold_in(jax.random.PRNGKey(0), r))(jnp.arange(R))

    # the default bank on one record: trace and compile
    ts = cfg.times()
    y1 = nf.simulate_run(cfg, jax.random.PRNGKey(1))[2]
    hyps = cfg.hypotheses_list()
    cpu = {}
    tr, co, run = _timed(
        lambda y: run_bank(hyps, y, ts, save_every=cfg.save_stride, observed=True).log_evidence,
        y1,
        cpu,
    )
    info["bank_default"] = {"trace_s": tr, "compile_s": co, "run_s": run, **cpu}
    for obs in (True, None):
        name = "shared" if obs else "per_run"
        for R in (1, 32):
            cpu = {}
            tr, co, run = _timed(jax.vmap(nfm.run_fn(cfg, observed=obs)), keys(R), cpu)
            info[f"run_fn_{name}_R{R}"] = {
                "trace_s": tr, "compile_s": co, "per_run_ms": 1e3 * run / R,
                "per_run_cpu_ms": 1e3 * cpu["run_cpu_s"] / R, **cpu,
            }  # fmt: skip
        a, b = info[f"run_fn_{name}_R32"], info[f"run_fn_{name}_R1"]
        info[f"run_fn_{name}_ratio_32_over_1"] = a["per_run_ms"] / b["per_run_ms"]
    # the paper's bank alone: 180 headings x 24 sigma_w, T = 6000
    pcfg = nf.NorthFinding(duration_s=60.0, hypotheses="wiener")
    pts = pcfg.times()
    ph = pcfg.hypotheses_list()
    for obs in (True, None):
        name = "shared" if obs else "per_run"
        for R in (1, 128):
            ys = jax.vmap(lambda k: nf.simulate_run(pcfg, k)[2])(keys(R))
            cpu = {}
            tr, co, run = _timed(
                jax.vmap(
                    lambda y, o=obs: run_bank(ph, y, pts, save_every=100, observed=o).log_evidence
                ),
                ys,
                cpu,
            )
            info[f"paper_bank_{name}_R{R}"] = {
                "compile_s": co, "per_run_ms": 1e3 * run / R,
                "per_run_cpu_ms": 1e3 * cpu["run_cpu_s"] / R, **cpu,
            }  # fmt: skip
    info["load_average_end"] = os.getloadavg()
    for k, v in info.items():
        print(f"{k:>32}: {v}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(info, fh, indent=1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sharing", action="store_true", help="batch sharing and compile times")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--out", default=None, help="study folder (default: a temporary one)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.sharing:
        return sharing(args)
    cfg = nf.NorthFinding(duration_s=args.duration)
    tmp = None
    out = args.out
    if out is None:
        tmp = tempfile.mkdtemp(prefix="mc_speed_")
        out = os.path.join(tmp, "study")
    stamps = []

    t0 = time.perf_counter()
    try:
        res = nfm.study(
            cfg,
            args.runs,
            0,
            chunk=args.chunk,
            out=out,
            on_chunk=lambda i: stamps.append(time.perf_counter()),
        )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - t0
    first = stamps[0] - t0
    nch = len(stamps)
    if nch > 1:
        # full chunks after the first (the last may be partial)
        steady_runs = min(args.chunk * (nch - 1), args.runs - args.chunk)
        steady = steady_runs / (stamps[-1] - stamps[0])
    else:
        steady = args.runs / first
    compile_s = max(first - args.chunk / steady, 0.0)
    extrap = compile_s + 1000 / steady
    info = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "jax": jax.__version__,
        "devices": len(jax.local_devices()),
        "runs": args.runs,
        "chunk": args.chunk,
        "duration_s": args.duration,
        "total_s": total,
        "first_chunk_s": first,
        "compile_estimate_s": compile_s,
        "steady_runs_per_s": steady,
        "extrapolated_1000_runs_s": extrap,
        "adaptive_rmse_end_deg": float(res.quantities["adaptive"]["rmse"][-1]),
        "bound_end_deg": res.extra["bounds"]["adaptive"][-1],
    }
    for k, v in info.items():
        print(f"{k:>26}: {v:.4g}" if isinstance(v, float) else f"{k:>26}: {v}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(info, fh, indent=1)


if __name__ == "__main__":
    main()
