"""Command line: `adaptive-jax north-finding` (the main job) and `adaptive-jax demo`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time


def _enable_precision(float32: bool) -> None:
    import jax

    jax.config.update("jax_enable_x64", not float32)


def _north_finding_parser(sub):
    p = sub.add_parser(
        "north-finding",
        help="the paper's example: heading from a rotating gyro, adaptive bank vs LSQ",
        description="North finding with a rotating gyro (Stepanov & Motorin eq. (9)): a few "
        "Monte Carlo runs of the adaptive bank (drift structure and sigma_w unknown) against "
        "least squares and the Cramer-Rao bound. Prints a table, writes a figure.",
    )
    p.add_argument("--duration", type=float, default=300.0, help="record length, s (300)")
    p.add_argument("--omega-deg", type=float, default=36.0, help="rotation rate, deg/s (36)")
    p.add_argument("--latitude", type=float, default=60.0, help="latitude, deg (60)")
    p.add_argument("--sigma-w", type=float, default=1e-4, help="Wiener drift SD per sample, deg/s")
    p.add_argument("--drift", choices=("wiener", "markov"), default="wiener", help="true drift")
    p.add_argument(
        "--hypotheses",
        choices=("both", "wiener"),
        default="both",
        help="drift hypotheses of the bank: both structures, or Wiener alone (paper's figure)",
    )
    p.add_argument("--runs", type=int, default=8, help="Monte Carlo runs (8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", default="north_finding.png", help="figure path ('' for none)")
    p.add_argument("--json", default=None, help="write a machine-readable summary here")
    p.add_argument("--float32", action="store_true", help="single precision throughout")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def _fmt(v, spec=".2f"):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def north_finding(args) -> int:
    _enable_precision(args.float32)
    import jax
    import numpy as np

    from ._progress import Progress
    from .examples import north_finding as nf

    if args.runs < 1:
        raise SystemExit("error: --runs must be >= 1")
    try:
        cfg = nf.NorthFinding(
            duration_s=args.duration,
            omega_deg_s=args.omega_deg,
            latitude_deg=args.latitude,
            sigma_w=args.sigma_w,
            drift=args.drift,
            hypotheses=args.hypotheses,
        )
    except ValueError as err:
        raise SystemExit(f"error: {err}") from err
    for w in cfg.check_grid():
        print(
            f"warning: {w}; the estimate can only be as good as the nearest node", file=sys.stderr
        )
    t0 = time.perf_counter()
    runs = nf.run_study(
        cfg, args.runs, args.seed, batch=min(8, args.runs), progress=Progress(quiet=args.quiet)
    )
    summary = nf.summarise(cfg, runs)
    summary["runs"] = args.runs
    wall = time.perf_counter() - t0

    t = summary["time_s"]
    rows = [i for i in (int(np.searchsorted(t, 60.0 - 1e-9)), len(t) - 1) if i < len(t)]
    rows = sorted(set(rows))
    names = cfg.hypothesis_names
    print(
        f"North finding: {args.runs} runs, {cfg.duration_s:g} s at {cfg.omega_deg_s:g} deg/s, "
        f"latitude {cfg.latitude_deg:g} deg, true drift {cfg.drift}, hypotheses {list(names)}"
    )
    head = (
        f"{'t, s':>7} {'adaptive RMSE':>14} {'adaptive SD':>12} {'LSQ':>8} {'LSQ+trend':>10} "
        f"{'bound':>8} {'sigma_w post.':>14} {'P(true)':>8} {'decided':>8}"
    )
    print("heading errors in deg (RMSE over runs; SD = RMS of the computed SD)")
    print(head)
    for i in rows:
        ptrue = summary.get("true_hypothesis_probability_mean")
        dec = summary.get("decided_true_fraction")
        print(
            f"{t[i]:7.0f} {summary['adaptive_rmse_deg'][i]:14.2f} "
            f"{summary['adaptive_rms_sd_deg'][i]:12.2f} {summary['lsq_rmse_deg'][i]:8.2f} "
            f"{summary['lsq_trend_rmse_deg'][i]:10.2f} {summary['bound_deg'][i]:8.2f} "
            f"{summary['sigma_w_posterior_mean'][i]:14.3g} "
            f"{_fmt(None if ptrue is None else float(ptrue[i]), '.3f'):>8} "
            f"{_fmt(None if dec is None else float(dec[i]), '.2f'):>8}"
        )
    print(f"(wall time {wall:.1f} s, compile included)")

    if args.plot:
        from .plotting import north_finding_figure

        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), 0)
        ts, ys, signal, drift, _ = nf.one_realisation(cfg, key)
        K, xs, _ = nf.simulate_run(cfg, key)
        real = {
            "t_s": ts,
            "y": ys,
            "signal": signal,
            "bias_plus_drift": np.asarray(xs[:, 0] + xs[:, 1]),
            "saved_t_s": t,
            "adaptive_error_deg": runs["error_deg"][0],
            "adaptive_sd_deg": runs["sd_deg"][0],
            "lsq_error_deg": runs["lsq_error_deg"][0],
            "lsq_trend_error_deg": runs["lsq_trend_error_deg"][0],
        }
        north_finding_figure(
            args.plot, real, summary, title=f"North finding, true drift: {cfg.drift}"
        )
        print(f"figure written to {args.plot}")
    if args.json:
        out = {
            "settings": {
                **dataclasses.asdict(cfg),
                "runs": args.runs,
                "seed": args.seed,
                "float32": args.float32,
            },
            "hypotheses": list(names),
            "wall_time_s": wall,
            "per_step": {k: np.asarray(v).tolist() for k, v in summary.items() if k != "runs"},
        }
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
        print(f"summary written to {args.json}")
    return 0


def demo(args) -> int:
    """Simulate the gyro model for 60 s and run one Kalman filter at the true parameters."""
    _enable_precision(False)
    import jax
    import jax.numpy as jnp
    import numpy as np

    import adaptive_jax as aj

    model = (
        aj.Harmonic(0.00209, math.radians(36.0), aj.Param("K"))
        + aj.RandomConstant(0.03)
        + aj.RandomWalk(1e-4)
        + aj.WhiteNoise(0.002)
    )
    ts = jnp.arange(1, 6001) * 0.01
    theta = {"K": 1.0}
    keys = jax.random.split(jax.random.PRNGKey(args.seed), 64)
    xs, ys = jax.vmap(lambda k: aj.simulate(model, theta, k, ts))(keys)
    res = jax.vmap(lambda y: aj.kalman_filter(model, theta, y, ts))(ys)
    # d + xi is what the gyro sees (d and xi apart are only weakly observable)
    err = np.asarray(res.means.sum(-1) - xs.sum(-1))
    var = np.asarray(res.covariances.sum((-1, -2)))
    print("simulated 64 x 60 s of the rotating-gyro model; Kalman filter at the true parameters")
    print(f"mean log-likelihood {float(res.log_likelihood.mean()):.2f}")
    for t in (1.0, 10.0, 60.0):
        i = int(round(t / 0.01)) - 1
        print(
            f"t = {t:4.0f} s: RMS error of d + xi {np.sqrt(np.mean(err[:, i] ** 2)):.2e} deg/s, "
            f"RMS computed SD {np.sqrt(np.mean(var[:, i])):.2e} deg/s"
        )
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="adaptive-jax",
        description="Bayesian adaptive estimation (Stepanov & Motorin) with a JAX filter bank.",
    )
    sub = parser.add_subparsers(dest="command")
    _north_finding_parser(sub)
    d = sub.add_parser("demo", help="simulate the gyro model and run one Kalman filter")
    d.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.command == "north-finding":
        return north_finding(args)
    if args.command == "demo":
        return demo(args)
    parser.print_help()
    return 0


if __name__ == "__main__":
    sys.exit(main())
