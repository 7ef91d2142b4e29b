"""North-finding accuracy study (issue: the paper's example): ≥ 200 Monte Carlo runs per truth.

Checks, at the default settings with random true headings:
- adaptive RMSE ≤ 1.15 × the Cramér–Rao bound at 60 s and at the end; below both LSQ variants,
  by ≥ 25 % against LSQ [cos, sin, 1] (Wiener drift);
- calibration: RMSE / RMS(computed SD) within [0.85, 1.15] at every second after 10 s;
- Markov (stationary) drift: LSQ within 20 % of the adaptive RMSE at the end, still calibrated;
- the true drift structure decided (P > 0.99) in ≥ 95 % of runs by the end, for both truths;
- no heading error above 180° (circular statistics);
- every estimator side by side: the exact RMSE (error analysis) of both LSQ variants and of
  the Kalman filter tuned to σ_w × 0.1 and × 10 against their Monte Carlo RMSE and its 95 %
  interval, and the adaptive-KF baselines' RMSE and calibration.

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
from adaptive_jax.apps import north_finding as nf  # noqa: E402
from adaptive_jax.apps import north_finding_mc as nfm  # noqa: E402


def study(drift: str, runs: int, seed: int):
    cfg = nf.NorthFinding(drift=drift)
    t0 = time.perf_counter()
    res = nfm.run_study(cfg, runs, seed, batch=8, progress=Progress(f"{drift} runs"))
    wall = time.perf_counter() - t0
    exact = nf.exact_accuracy(cfg)
    s = nf.summarise(cfg, res, exact=exact)
    s["_runs"] = res  # per-run errors for the Monte Carlo intervals of `every_estimator`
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
    rows = {k: float(s[k][i]) for k in s if k != "_runs" for i in (end,)}
    curves = {k: np.asarray(v).tolist() for k, v in s.items() if k != "_runs"}
    return checks, curves, rows, s, i60, end


def every_estimator(s: dict, rows) -> dict:
    """Exact RMSE (error analysis) against the Monte Carlo RMSE with its 95 % interval
    (sqrt of MSE ± 1.96 SE(MSE), SE from the per-run squared errors), and the adaptive-KF
    baselines' RMSE and calibration; printed, and returned for the JSON."""
    runs = s["_runs"]
    out = {}
    print(
        f"{'t, s':>6} {'estimator':>12} {'exact':>7} {'MC RMSE':>8} {'95 % interval':>16} {'in':>3}"
    )
    for i in rows:
        for name in ("lsq", "lsq_trend", "kf_x0.1", "kf_x10"):
            e2 = np.asarray(runs[f"{name}_error_deg"], dtype=float)[:, i] ** 2
            mse, se = e2.mean(), e2.std(ddof=1) / np.sqrt(e2.size)
            lo, hi = np.sqrt(max(mse - 1.96 * se, 0.0)), np.sqrt(mse + 1.96 * se)
            ex = float(s[f"exact_{name}_rmse_deg"][i])
            inside = bool(lo <= ex <= hi)
            out[f"{name}@{s['time_s'][i]:g}"] = {
                "exact": ex,
                "mc": float(np.sqrt(mse)),
                "interval": [lo, hi],
                "inside": inside,
            }
            print(
                f"{s['time_s'][i]:6.0f} {name:>12} {ex:7.2f} {np.sqrt(mse):8.2f} "
                f"[{lo:6.2f}, {hi:6.2f}] {'yes' if inside else 'no':>3}"
            )
    print(f"{'t, s':>6} {'adaptive KF':>12} {'RMSE':>7} {'RMSE/SD':>8} {'fixed':>6}")
    for i in rows:
        for name in nf.ADAPTIVE_KF:
            r, sd = s[f"{name}_rmse_deg"][i], s[f"{name}_rms_sd_deg"][i]
            nfix = float(np.mean(runs[f"{name}_n_fixed"]))
            out[f"{name}@{s['time_s'][i]:g}"] = {
                "rmse": float(r),
                "ratio": float(r / sd),
                "mean_n_fixed": nfix,
            }
            print(f"{s['time_s'][i]:6.0f} {name:>12} {r:7.2f} {r / sd:8.2f} {nfix:6.1f}")
    return out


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
        out[drift]["every_estimator"] = every_estimator(s, (i60, end))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh)


if __name__ == "__main__":
    main()
