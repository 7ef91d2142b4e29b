"""Cost of the exact error analysis against the Monte Carlo it replaces.

Case: a 2-state Kalman filter (bias + random walk, σ_w = 1e-4) run against a 3-state truth
(bias + random walk + Gauss–Markov drift σ = 0.003, τ = 1 s, white noise 0.002) at 100 Hz,
T = 3·10⁴ steps; the error of d + ξ (e = [1 1 1] x − [1 1] x̂). The error analysis is one
covariance recursion of dimension 5. The Monte Carlo reference simulates the truth and runs
the filter (`simulate`, `kalman_filter`, vmapped over runs, in chunks), and its variance has a
relative standard error of √(2/runs) (3.2 % at 2000 runs) where the analysis is exact.

    PYTHONPATH=. python benchmarks/error_analysis.py [--runs 2000] [--chunk 100] [--mc-runs N]

`--mc-runs` times only N Monte Carlo runs and scales to `--runs` (a shared machine).
`--nf-runs N` instead compares the exact heading RMSE of the linear north-finding estimators
with N Monte Carlo runs (`north_finding_linear`).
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
    ap.add_argument("--nf-runs", type=int, default=0, help="north-finding exact vs MC runs")
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    if args.nf_runs:
        north_finding_linear(args.nf_runs)
        return
    truth = (
        aj.RandomConstant(0.03)
        + aj.RandomWalk(1e-4)
        + aj.GaussMarkov(0.003, 1.0)
        + aj.WhiteNoise(0.002)
    )
    design = aj.RandomConstant(0.03) + aj.RandomWalk(aj.Param("sigma_w")) + aj.WhiteNoise(0.002)
    ts = jnp.arange(1, args.steps + 1) * 0.01
    fn = aj.LinearError(jnp.ones((1, 3)), jnp.ones((1, 2)))

    # ts is an argument of every timed function: the library traces it, and a ts closed over
    # as a constant would let XLA fold the truth's matrices at compile time
    @jax.jit
    def analysis_ts(sw, ts):
        est = aj.KalmanEstimator(design, {"sigma_w": sw})
        return aj.error_covariance(truth, {}, est, ts, fn).covariance

    def analysis(sw):
        return analysis_ts(sw, ts)

    first, med, best = timed(analysis_ts, 1e-4, ts, repeat=9)
    print(
        f"error analysis, T = {args.steps}: compile + run {first:.2f} s; run median "
        f"{1e3 * med:.1f} ms, min {1e3 * best:.1f} ms"
    )
    sws = jnp.geomspace(1e-5, 1e-3, 16)
    _, medb, _ = timed(jax.jit(jax.vmap(analysis_ts, (0, None))), sws, ts)
    print(
        f"vmapped over 16 design sigma_w: median {1e3 * medb:.1f} ms "
        f"({1e3 * medb / 16:.1f} ms per analysis)"
    )
    kf = jax.jit(
        lambda sw, ts: aj.kalman_filter(design, {"sigma_w": sw}, jnp.zeros_like(ts), ts).covariances
    )
    f1, m1, b1 = timed(kf, 1e-4, ts, repeat=9)
    print(
        f"one kalman_filter of the 2-state design (same T), for scale: median "
        f"{1e3 * m1:.1f} ms, min {1e3 * b1:.1f} ms (ratio of minima {best / b1:.2f})"
    )
    # the two again, alternated, so that a change in the machine's load shows in both
    alt = []
    for _ in range(5):
        alt.append((timed(analysis_ts, 1e-4, ts, repeat=3)[2], timed(kf, 1e-4, ts, repeat=3)[2]))
    print(
        "alternated minima, analysis / one KF (ms): "
        + ", ".join(f"{1e3 * a:.1f}/{1e3 * b:.1f}" for a, b in alt)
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


def north_finding_linear(runs: int, chunk: int = 50):
    """Exact heading RMSE of the linear north-finding estimators (both LSQ variants, the KF
    tuned to σ_w × 0.1 and × 10) against their Monte Carlo RMSE and 95 % interval at 60 s and
    300 s, both drift truths, default settings; the bank is not run (it is not linear)."""
    from adaptive_jax.apps import north_finding as nf
    from adaptive_jax.baselines import running_lsq

    for drift in ("wiener", "markov"):
        cfg = nf.NorthFinding(drift=drift)
        t0 = time.perf_counter()
        exact = nf.exact_accuracy(cfg)
        t_exact = time.perf_counter() - t0
        ts = cfg.times()
        idx = np.round(nf.saved_times(cfg) / cfg.dt_s).astype(int) - 1
        rows = [int(np.searchsorted(nf.saved_times(cfg), 60.0 - 1e-9)), len(idx) - 1]
        sel = jnp.asarray(idx[rows])

        def one(key, cfg=cfg, ts=ts, sel=sel):
            K, _, ys = nf.simulate_run(cfg, key)
            out = {
                "lsq": running_lsq(ys, ts, cfg.omega).heading,
                "lsq_trend": running_lsq(ys, ts, cfg.omega, trend=True).heading,
            }
            for f in nf.EXACT_KF_FACTORS:
                r = aj.kalman_filter(nf.kf_design_model(cfg, f * cfg.sigma_w), {}, ys, ts)
                out[f"kf_x{f:g}"] = nf._heading_of(r.means, r.covariances)[0]
            return {
                k: jnp.degrees(jnp.angle(jnp.exp(1j * (v[sel] - K)))) ** 2 for k, v in out.items()
            }

        f = jax.jit(jax.vmap(one))
        t0 = time.perf_counter()
        parts = [f(jax.random.split(jax.random.PRNGKey(c), chunk)) for c in range(runs // chunk)]
        e2 = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
        t_mc = time.perf_counter() - t0
        n = len(parts) * chunk
        print(
            f"\n{drift} truth: exact analysis {t_exact:.1f} s (8 headings x 4 estimators, "
            f"compile included); Monte Carlo {n} runs {t_mc:.1f} s"
        )
        print(
            f"{'t, s':>6} {'estimator':>10} {'exact':>7} {'MC':>7} {'95 % interval':>17} {'in':>3}"
        )
        for j, i in enumerate(rows):
            for k, v in e2.items():
                mse, se = v[:, j].mean(), v[:, j].std(ddof=1) / np.sqrt(n)
                lo, hi = np.sqrt(max(mse - 1.96 * se, 0)), np.sqrt(mse + 1.96 * se)
                ex = float(exact[f"{k}_rmse_deg"][i])
                print(
                    f"{nf.saved_times(cfg)[i]:6.0f} {k:>10} {ex:7.2f} {np.sqrt(mse):7.2f} "
                    f"[{lo:6.2f}, {hi:6.2f}] {'yes' if lo <= ex <= hi else 'no':>3}"
                )


if __name__ == "__main__":
    main()
