"""Cost of the exact error analysis against the Monte Carlo it replaces.

Case: a 2-state Kalman filter (bias + random walk, σ_w = 1e-4) run against a 3-state truth
(bias + random walk + Gauss–Markov drift σ = 0.003, τ = 1 s, white noise 0.002) at 100 Hz,
T = 3·10⁴ steps; the error of d + ξ (e = [1 1 1] x − [1 1] x̂). The error analysis is one
covariance recursion of dimension 5. The Monte Carlo reference simulates the truth and runs
the filter (`simulate`, `kalman_filter`, vmapped over runs, in chunks), and its variance has a
relative standard error of √(2/runs) (3.2 % at 2000 runs) where the analysis is exact.

    PYTHONPATH=. python benchmarks/error_analysis.py [--runs 2000] [--chunk 100] [--mc-runs N]

`--mc-runs` times only N Monte Carlo runs and scales to `--runs` (a shared machine).
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import adaptive_jax as aj


def timed(f, *args, repeat=7):
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    ws = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ws.append(time.perf_counter() - t0)
    return first, float(np.median(ws)), float(np.min(ws))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=2000)
    ap.add_argument("--chunk", type=int, default=100)
    ap.add_argument("--mc-runs", type=int, default=None)
    ap.add_argument("--steps", type=int, default=30000)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    truth = (
        aj.RandomConstant(0.03)
        + aj.RandomWalk(1e-4)
        + aj.GaussMarkov(0.003, 1.0)
        + aj.WhiteNoise(0.002)
    )
    design = aj.RandomConstant(0.03) + aj.RandomWalk(aj.Param("sigma_w")) + aj.WhiteNoise(0.002)
    ts = jnp.arange(1, args.steps + 1) * 0.01
    fn = aj.LinearError(jnp.ones((1, 3)), jnp.ones((1, 2)))

    def analysis(sw):
        est = aj.KalmanEstimator(design, {"sigma_w": sw})
        return aj.error_covariance(truth, {}, est, ts, fn).covariance

    first, med, best = timed(analysis, 1e-4)
    print(
        f"error analysis, T = {args.steps}: compile + run {first:.2f} s; run median "
        f"{1e3 * med:.1f} ms, min {1e3 * best:.1f} ms"
    )
    kf = jax.jit(
        lambda sw: aj.kalman_filter(design, {"sigma_w": sw}, jnp.zeros_like(ts), ts).covariances
    )
    f1, m1, b1 = timed(kf, 1e-4)
    print(
        f"one kalman_filter of the 2-state design (same T), for scale: median "
        f"{1e3 * m1:.1f} ms, min {1e3 * b1:.1f} ms (ratio {med / m1:.2f})"
    )

    def mc_chunk(keys):
        def one(key):
            xs, ys = aj.simulate(truth, {}, key, ts)
            xh = aj.kalman_filter(design, {"sigma_w": 1e-4}, ys, ts).means
            e = xs.sum(-1) - xh.sum(-1)
            return e * e

        return jnp.sum(jax.vmap(one)(keys), 0)

    mc = jax.jit(mc_chunk)
    n_mc = args.mc_runs or args.runs
    chunks = max(1, n_mc // args.chunk)
    keys = jax.random.split(jax.random.PRNGKey(0), chunks * args.chunk)
    t0 = time.perf_counter()
    jax.block_until_ready(mc(keys[: args.chunk]))
    mc_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    acc = 0.0
    for c in range(chunks):
        acc = acc + mc(keys[c * args.chunk : (c + 1) * args.chunk])
    jax.block_until_ready(acc)
    mc_run = time.perf_counter() - t0
    done = chunks * args.chunk
    scaled = mc_run * args.runs / done
    var_mc = np.asarray(acc) / done
    var_exact = np.asarray(analysis(1e-4))[:, 0, 0]
    rel = np.abs(var_mc[-1] / var_exact[-1] - 1)
    print(
        f"Monte Carlo: {done} runs in {mc_run:.1f} s after a {mc_first:.1f} s first chunk "
        f"(compile); {args.runs} runs: {scaled:.1f} s "
        f"({'scaled' if done != args.runs else 'measured'}); that is "
        f"{scaled / med:.0f}x the analysis"
    )
    print(
        f"check: final error variance MC / exact − 1 = {rel:.3f} "
        f"(MC relative SE {np.sqrt(2 / done):.3f})"
    )


if __name__ == "__main__":
    main()
