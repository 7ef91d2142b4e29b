"""The refinement's fallback on the Monte Carlo notebook's Gauss–Markov study: runs whose
refinement fails (no Laplace region: a posterior against the prior's edge) on the coarse grid
(`CoarseGrid()`) against the local grid (`LocalGrid()`, the default).

Setup (notebooks/montecarlo_study.ipynb): truth GM (s, τ) drawn from the bank's log-uniform
prior on [0.1, 3] × [1, 30], σ_v = 0.3, T = 1000; bank GM on a 7 × 7 grid of log-midpoints and
RW on 7 nodes, `run_refined(..., RefineOptions(fallback=...))`. Reports per fallback: the refinement
codes of GM over the runs, how many runs used the local grid, how many have a collapsed
posterior (final SD of s below 1e-3), and at the last step the RMSE, RMS SD, their ratio and
the mean NEES of s and τ over all runs.

    PYTHONPATH=. python benchmarks/refine_fallback.py --runs 48
"""

import argparse
import collections
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
import adaptive_jax as aj  # noqa: E402
from adaptive_jax.refinement import result_codes  # noqa: E402

SV = 0.3
RANGES = {"s": (0.1, 3.0), "tau": (1.0, 30.0)}
Q_RANGE = (0.005, 0.5)
T = 1000


def log_uniform_prior(th):
    lp, ok = 0.0, True
    for k, (lo, hi) in RANGES.items():
        lp = lp - jnp.log(th[k]) - math.log(math.log(hi / lo))
        ok = ok & (th[k] >= lo) & (th[k] <= hi)
    return jnp.where(ok, lp, -jnp.inf)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=48)
    ap.add_argument("--chunk", type=int, default=12)
    ap.add_argument("--seed", type=int, default=2024)
    args = ap.parse_args()
    ts = jnp.arange(1, T + 1, dtype=float)
    gm = aj.GaussMarkov(aj.Param("s"), aj.Param("tau")) + aj.WhiteNoise(SV)
    rw = aj.RandomWalk(aj.Param("q")) + aj.WhiteNoise(SV)
    axes = {
        k: np.exp(np.log(lo) + (np.arange(7) + 0.5) * math.log(hi / lo) / 7)
        for k, (lo, hi) in RANGES.items()
    }
    hyps = [
        aj.Hypothesis(gm, axes, prior=log_uniform_prior, name="GM"),
        aj.Hypothesis(rw, {"q": aj.log_axis(*Q_RANGE, 7)}, name="RW"),
    ]
    names = {v: k for k, v in result_codes().items()}
    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.runs)

    def make(fallback):
        @jax.jit
        @jax.vmap
        def run(key):
            ks, kt, kx = jax.random.split(key, 3)
            th = {
                k: jnp.exp(jax.random.uniform(kk, (), minval=math.log(lo), maxval=math.log(hi)))
                for kk, (k, (lo, hi)) in zip((ks, kt), RANGES.items(), strict=True)
            }
            _, y = aj.simulate(gm, th, kx, ts)
            rr = aj.run_refined(
                hyps, y[:, 0], ts, aj.RefineOptions(fallback=fallback), save_every=T
            )
            o, r = rr.refinement["GM"], rr.bank
            out = {"code": o.result._value, "local": o.local_grid}
            for k in RANGES:
                out[k + "_err"] = r.theta_mean[0][k][-1] - th[k]
                out[k + "_sd"] = r.theta_sd[0][k][-1]
            return out

        return run

    for fallback in (aj.CoarseGrid(), aj.LocalGrid()):
        run = make(fallback)
        t0 = time.perf_counter()
        parts = [
            jax.device_get(run(keys[i : i + args.chunk])) for i in range(0, args.runs, args.chunk)
        ]
        dt = time.perf_counter() - t0
        res = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        codes = collections.Counter(names[int(c)] for c in res["code"])
        print(f"fallback={fallback}: {args.runs} runs, {dt:.1f} s (with compilation)")
        print(f"  GM refinement codes: {dict(codes)}; local grid used in {int(res['local'].sum())}")
        print(f"  collapsed (final SD of s < 1e-3): {int(np.sum(res['s_sd'] < 1e-3))}")
        failed = res["code"] != result_codes()["successful"]
        for label, sel in (("all", np.ones_like(failed)), ("failed", failed)):
            if not sel.any():  # no run failed: no statistics over an empty set
                continue
            for k in RANGES:
                e, s = res[k + "_err"][sel], res[k + "_sd"][sel]
                rmse, rms = np.sqrt(np.mean(e**2)), np.sqrt(np.mean(s**2))
                nees = np.mean(e**2 / np.maximum(s, 1e-300) ** 2)
                print(
                    f"  {k:>3}: RMSE {rmse:.4f}  RMS SD {rms:.4f}  RMSE/SD {rmse / rms:.3f}  "
                    f"mean NEES {nees:.3g}  (over the {int(sel.sum())} {label} runs)"
                )


if __name__ == "__main__":
    main()
