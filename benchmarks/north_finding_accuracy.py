"""North-finding accuracy study (issue: the paper's example): ≥ 200 Monte Carlo runs per truth.

Checks, at the default settings with random true headings:
- adaptive RMSE ≤ 1.15 × the Cramér–Rao bound at 60 s and at the end; below both LSQ variants,
  by ≥ 25 % against LSQ [cos, sin, 1] (Wiener drift);
- calibration: RMSE / RMS(computed SD) within [0.85, 1.15] at every second after 10 s;
- Markov (stationary) drift: LSQ within 20 % of the adaptive RMSE at the end, still calibrated;
- the true drift structure decided (P > 0.99) in ≥ 95 % of runs by the end, for both truths;
- no heading error above 180° (circular statistics).

    python benchmarks/north_finding_accuracy.py --runs 200 --json out.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

from adaptive_jax._devices import use_all_cpu_cores

use_all_cpu_cores()  # one XLA device per core: the runs are sharded over them

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from adaptive_jax._progress import Progress  # noqa: E402
from adaptive_jax.examples import north_finding as nf  # noqa: E402


def study(drift: str, runs: int, seed: int):
    cfg = nf.NorthFinding(drift=drift)
    t0 = time.perf_counter()
    res = nf.run_study(cfg, runs, seed, batch=8, progress=Progress(f"{drift} runs"))
    wall = time.perf_counter() - t0
    s = nf.summarise(cfg, res)
    t = s["time_s"]
    i60 = int(np.searchsorted(t, 60.0 - 1e-9))
    end = len(t) - 1
    after10 = t > 10.0
    ratio = s["adaptive_rmse_deg"] / s["adaptive_rms_sd_deg"]
    checks = {
        "rmse_over_bound_60s": s["adaptive_rmse_deg"][i60] / s["bound_deg"][i60],
        "rmse_over_bound_end": s["adaptive_rmse_deg"][end] / s["bound_deg"][end],
        "lsq_over_adaptive_end": s["lsq_rmse_deg"][end] / s["adaptive_rmse_deg"][end],
        "lsq_trend_over_adaptive_end": s["lsq_trend_rmse_deg"][end] / s["adaptive_rmse_deg"][end],
        "calibration_min_after_10s": float(np.min(ratio[after10])),
        "calibration_max_after_10s": float(np.max(ratio[after10])),
        "decided_true_fraction_end": float(s["decided_true_fraction"][end]),
        "max_abs_error_deg": float(np.max(np.abs(res["error_deg"]))),
        "wall_s": wall,
    }
    rows = {k: float(s[k][i]) for k in s for i in (end,)}
    return checks, {k: np.asarray(v).tolist() for k, v in s.items()}, rows, s, i60, end


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out = {"machine": platform.processor() or platform.machine(), "runs": args.runs}
    for drift in ("wiener", "markov"):
        checks, curves, _, s, i60, end = study(drift, args.runs, args.seed)
        out[drift] = {"checks": checks, "curves": curves}
        print(f"\n== true drift {drift}, {args.runs} runs ({checks['wall_s']:.0f} s)")
        print(
            f"{'t, s':>6} {'adaptive':>9} {'SD':>7} {'LSQ':>7} {'LSQ+t':>7} {'bound':>7} "
            f"{'P(true)':>8} {'decided':>8}"
        )
        for i in (i60, end):
            print(
                f"{s['time_s'][i]:6.0f} {s['adaptive_rmse_deg'][i]:9.2f} "
                f"{s['adaptive_rms_sd_deg'][i]:7.2f} {s['lsq_rmse_deg'][i]:7.2f} "
                f"{s['lsq_trend_rmse_deg'][i]:7.2f} {s['bound_deg'][i]:7.2f} "
                f"{s['true_hypothesis_probability_mean'][i]:8.3f} "
                f"{s['decided_true_fraction'][i]:8.3f}"
            )
        for k, v in checks.items():
            print(f"  {k}: {v:.3f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh)


if __name__ == "__main__":
    main()
