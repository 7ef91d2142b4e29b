"""Command line: `adaptive-jax north-finding` (the main job), `adaptive-jax demo`, and the
Monte Carlo studies `adaptive-jax montecarlo north-finding` / `adaptive-jax report`."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from .._devices import init_distributed, use_all_cpu_cores
from .._filter import kalman_filter, simulate
from .._jsonio import write_json
from .._models import Harmonic, Param, RandomConstant, RandomWalk, WhiteNoise
from .._progress import Progress
from ..montecarlo import load_study
from . import north_finding as nf
from . import north_finding_mc as nfm
from .identify_cli import add_identify_parser
from .plotting import montecarlo_figure, north_finding_figure


def _enable_precision(float32: bool) -> None:
    # importing JAX starts nothing: the precision is still free to choose here
    jax.config.update("jax_enable_x64", not float32)


def _problem_flags(p, *, hypotheses_help: str | None = None) -> None:
    """The north-finding problem's flags, shared by `north-finding` and `montecarlo
    north-finding` (one definition, so the two commands cannot drift apart)."""
    p.add_argument("--duration", type=float, default=300.0, help="record length, s (300)")
    p.add_argument("--omega-deg", type=float, default=36.0, help="rotation rate, deg/s (36)")
    p.add_argument("--latitude", type=float, default=60.0, help="latitude, deg (60)")
    p.add_argument("--sigma-w", type=float, default=1e-4, help="Wiener drift SD per sample, deg/s")
    p.add_argument("--drift", choices=("wiener", "markov"), default="wiener", help="true drift")
    p.add_argument("--hypotheses", choices=("both", "wiener"), default="both", help=hypotheses_help)
    p.add_argument("--float32", action="store_true", help="single precision throughout")
    p.add_argument("--quiet", action="store_true", help="no progress line")


def _north_finding_parser(sub):
    p = sub.add_parser(
        "north-finding",
        help="the paper's example: heading from a rotating gyro, adaptive bank vs LSQ",
        description="North finding with a rotating gyro (Stepanov & Motorin eq. (9)): a few "
        "Monte Carlo runs of the adaptive bank (drift structure and sigma_w unknown) against "
        "least squares and the Cramer-Rao bound. Prints a table, writes a figure.",
    )
    _problem_flags(
        p,
        hypotheses_help="drift hypotheses of the bank: both structures, or Wiener alone "
        "(paper's figure)",
    )
    p.add_argument("--runs", type=int, default=8, help="Monte Carlo runs (8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plot", default="north_finding.png", help="figure path ('' for none)")
    p.add_argument("--json", default=None, help="write a machine-readable summary here")
    p.add_argument(
        "--refine",
        action="store_true",
        help="refine each run's sigma_w and Gauss-Markov (sigma, tau) grids on its record "
        "(the heading stays on its grid)",
    )
    p.add_argument(
        "--sensor",
        default=None,
        help="JSON written by `adaptive-jax identify --json`: its identified error model is the "
        "truth's sensor errors (replacing the drift truth and white noise)",
    )
    p.set_defaults(handler=north_finding)
    return p


def _with_sensor(cfg, path):
    """cfg with the sensor of an identify JSON as the truth's errors; σ_v = its white noise."""
    try:
        with open(path) as fh:
            ident = json.load(fh)
        sensor = nf.sensor_from_identify(ident, cfg.dt_s, source=str(path))
    except (OSError, json.JSONDecodeError, ValueError, KeyError) as err:
        raise SystemExit(f"error: --sensor {path}: {err}") from err
    return dataclasses.replace(cfg, sensor=sensor, sigma_v=nf.sensor_white_sd(sensor))


def _fmt(v, spec=".2f"):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _check_rotation(omega_deg_s: float, duration_s: float, dt_s: float = 0.01) -> str | None:
    """`--omega-deg` checked: SystemExit unless the rotation makes the heading observable
    (finite; ωΔt not a multiple of 360°, where cos ωt and sin ωt are constant at the samples
    and LSQ's normal equations are singular, nor an odd multiple of 180°, where sin ωt is 0
    at every sample and K and −K give the same record); a warning (returned) when the record
    covers less than one turn (heading and bias then separate poorly)."""
    w = float(omega_deg_s)
    if not math.isfinite(w):
        raise SystemExit(f"error: --omega-deg must be a finite rotation rate in deg/s, got {w}")
    step = math.remainder(w * dt_s, 360.0)  # the rotation per sample seen by the samples
    if abs(step) < 1e-9:
        why = "0" if w == 0 else f"{w:g} deg/s × {dt_s:g} s = {w * dt_s:g}°, a whole turn"
        raise SystemExit(
            f"error: --omega-deg {w:g}: the gyro turns by {why} per sample, so cos ωt and "
            "sin ωt are constant at the samples and the heading is unobservable (LSQ singular, "
            "bound infinite); give a rotation rate such as 36 (deg/s)"
        )
    if abs(abs(step) - 180.0) < 1e-9:
        raise SystemExit(
            f"error: --omega-deg {w:g}: {w * dt_s:g}° per sample is the Nyquist rate, where "
            "sin ωt is 0 at every sample and headings K and −K give the same record; give a "
            "rotation rate such as 36 (deg/s)"
        )
    if math.isfinite(duration_s) and abs(step) / dt_s * duration_s < 360.0:
        return (
            f"--omega-deg {w:g} covers {abs(step) / dt_s * duration_s:.3g}° in --duration "
            f"{duration_s:g} s, less than one turn: heading and bias separate poorly"
        )
    return None


def _north_finding_config(args):
    """The NorthFinding settings named on the command line (warns when the truth is off-grid)."""
    turn = _check_rotation(args.omega_deg, args.duration, nf.NorthFinding.dt_s)
    if turn:
        print(f"warning: {turn}", file=sys.stderr)
    try:
        cfg = nf.NorthFinding(
            duration_s=args.duration,
            omega_deg_s=args.omega_deg,
            latitude_deg=args.latitude,
            sigma_w=args.sigma_w,
            drift=args.drift,
            hypotheses=args.hypotheses,
            refine=bool(getattr(args, "refine", False)),
        )
    except ValueError as err:
        raise SystemExit(f"error: {err}") from err
    if getattr(args, "sensor", None):
        cfg = _with_sensor(cfg, args.sensor)
        return cfg  # the drift-grid check is about the drift truth the sensor replaces
    for w in cfg.check_grid():
        print(
            f"warning: {w}; the estimate can only be as good as the nearest node", file=sys.stderr
        )
    return cfg


def north_finding(args) -> int:
    _enable_precision(args.float32)
    if args.runs < 1:
        raise SystemExit("error: --runs must be >= 1")
    cfg = _north_finding_config(args)
    t0 = time.perf_counter()
    runs = nfm.run_study(
        cfg, args.runs, args.seed, batch=min(8, args.runs), progress=Progress(quiet=args.quiet)
    )
    exact = nf.exact_accuracy(cfg)
    summary = nf.summarise(cfg, runs, exact=exact)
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
    print(f"heading errors in deg (RMSE over {summary['runs']} runs; SD = RMS of the computed SD)")
    for key, n in summary.get("excluded_runs", {}).items():
        print(f"warning: {key}: {n} of {summary['runs']} runs not finite, left out of its RMS")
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
    print(
        "adaptive = model average over the hypotheses; most probable hypothesis' estimate: "
        + ", ".join(
            f"{t[i]:.0f} s RMSE {summary['most_probable_rmse_deg'][i]:.2f} / SD "
            f"{summary['most_probable_rms_sd_deg'][i]:.2f}"
            for i in rows
        )
    )
    print(
        "true hypothesis' estimate (oracle, for comparison): "
        + ", ".join(
            f"{t[i]:.0f} s RMSE {summary['true_hypothesis_rmse_deg'][i]:.2f} / SD "
            f"{summary['true_hypothesis_rms_sd_deg'][i]:.2f}"
            for i in rows
        )
    )
    if "sigma_w_rmse" in summary:
        print(
            "sigma_w (Wiener hypothesis), RMSE / RMS SD: "
            + ", ".join(
                f"{t[i]:.0f} s {summary['sigma_w_rmse'][i]:.3g} / "
                f"{summary['sigma_w_rms_sd'][i]:.3g}"
                for i in rows
            )
        )
    if "refine_result_counts" in summary:
        print(f"refinement results (runs): {summary['refine_result_counts']}")
    _print_every_estimator(cfg, summary, rows)
    print(f"(wall time {wall:.1f} s, compile included)")

    if args.plot:
        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), 0)
        ts, ys, signal, bias_plus_drift, _ = nf.one_realisation(cfg, key)  # = run 0
        real = {
            "t_s": ts,
            "y": ys,
            "signal": signal,
            "bias_plus_drift": bias_plus_drift,
            "saved_t_s": t,
            "adaptive_error_deg": runs["error_deg"][0],
            "adaptive_sd_deg": runs["sd_deg"][0],
            "lsq_error_deg": runs["lsq_error_deg"][0],
            "lsq_trend_error_deg": runs["lsq_trend_error_deg"][0],
            "probabilities": runs["probabilities"][0],
            "names": list(names),
            "threshold": 0.99,  # run_bank's default, which the job uses
        }
        step0 = int(runs["decision_step"][0])
        if step0 >= 0:
            real["decision_time_s"] = (step0 + 1) * cfg.dt_s
        truth = cfg.drift if cfg.sensor is None else f"sensor {cfg.sensor['structure']}"
        cap = (
            f"{args.runs} runs, {cfg.duration_s:g} s at {1 / cfg.dt_s:g} Hz, ω {cfg.omega_deg_s:g} "
            f"deg/s, latitude {cfg.latitude_deg:g} deg, σ_v {cfg.sigma_v:g} deg/s, grid "
            f"{cfg.n_heading} K × {cfg.n_sigma_w} σ_w, seed {args.seed}"
        )
        north_finding_figure(
            args.plot, real, summary, title=f"North finding, true drift: {truth}", caption_text=cap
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
        write_json(args.json, out)  # NaN / inf as null: strict JSON
        print(f"summary written to {args.json}")
    return 0


def _print_every_estimator(cfg, summary, rows) -> None:
    """Every estimator side by side: exact RMSE (error analysis) next to Monte Carlo RMSE,
    the adaptive-KF baselines' RMSE and calibration (RMSE / RMS computed SD), the bound."""
    t = summary["time_s"]
    if cfg.sensor is not None:
        sen = cfg.sensor
        th = ", ".join(f"{k} {v:.4g}" for k, v in sen["theta"].items())
        print(
            f"sensor truth: {sen['structure']} from {sen['source']} (per sample at "
            f"{1 / cfg.dt_s:g} Hz: {th}); bias prior SD {cfg.bias_sd:g} deg/s"
        )
    print("every estimator, heading RMSE in deg: exact (error analysis) / Monte Carlo")
    lin = (
        ("lsq", "LSQ"),
        ("lsq_trend", "LSQ+trend"),
        ("kf_x0.1", "KF sw*0.1"),
        ("kf_x10", "KF sw*10"),
    )
    head = f"{'t, s':>7} " + " ".join(f"{lab:>15}" for _, lab in lin) + f" {'bound':>7}"
    print(head)
    for i in rows:
        cells = []
        for name, _ in lin:
            ex = summary.get(f"exact_{name}_rmse_deg")
            mc = summary.get(f"{name}_rmse_deg")
            cells.append(
                f"{_fmt(None if ex is None else float(ex[i])):>7}/"
                f"{_fmt(None if mc is None else float(mc[i])):<7}"
            )
        print(f"{t[i]:7.0f} " + " ".join(cells) + f" {summary['bound_deg'][i]:7.2f}")
    names = [n for n in ("sage_husa", "cov_matching", "vb_akf") if f"{n}_rmse_deg" in summary]
    if names:
        print("adaptive-KF baselines (Monte Carlo): RMSE deg (RMSE / RMS computed SD)")
        print(f"{'t, s':>7} " + " ".join(f"{n:>18}" for n in names))
        for i in rows:
            cells = []
            for n in names:
                r, sd = float(summary[f"{n}_rmse_deg"][i]), float(summary[f"{n}_rms_sd_deg"][i])
                cells.append(f"{r:9.2f} ({r / sd if sd > 0 else float('nan'):5.2f})")
            print(f"{t[i]:7.0f} " + " ".join(f"{c:>18}" for c in cells))


def demo(args) -> int:
    """Simulate the gyro model for 60 s and run one Kalman filter at the true parameters."""
    _enable_precision(False)
    model = (
        Harmonic(0.00209, math.radians(36.0), Param("K"))
        + RandomConstant(0.03)
        + RandomWalk(1e-4)
        + WhiteNoise(0.002)
    )
    ts = jnp.arange(1, 6001) * 0.01
    theta = {"K": 1.0}
    keys = jax.random.split(jax.random.PRNGKey(args.seed), 64)
    xs, ys = jax.vmap(lambda k: simulate(model, theta, k, ts))(keys)
    res = jax.vmap(lambda y: kalman_filter(model, theta, y, ts))(ys)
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


def _montecarlo_parser(sub):
    p = sub.add_parser(
        "montecarlo",
        help="large Monte Carlo accuracy studies, chunked and resumable, into a folder",
    )
    msub = p.add_subparsers(dest="problem", required=True)
    q = msub.add_parser(
        "north-finding",
        help="the north-finding example: adaptive bank vs LSQ over many runs",
        description="Monte Carlo study of the north-finding example. Runs go in chunks "
        "through one compiled function, sharded over all local devices; each finished chunk "
        "is written to --out, so an interrupted study continues with --resume. Reduce and "
        "plot with `adaptive-jax report DIR`.",
    )
    q.add_argument("--runs", type=int, required=True, help="number of Monte Carlo runs")
    q.add_argument("--out", required=True, help="study folder (created; must be new or empty)")
    _problem_flags(q)
    q.add_argument("--seed", type=int, default=0, help="run r uses fold_in(PRNGKey(seed), r)")
    q.add_argument("--chunk", type=int, default=32, help="runs per chunk / compiled batch (32)")
    q.add_argument(
        "--refine",
        action="store_true",
        help="refine each run's sigma_w and Gauss-Markov (sigma, tau) grids on its record",
    )
    q.add_argument("--resume", action="store_true", help="continue the study in --out")
    q.add_argument(
        "--baselines",
        action="store_true",
        help="also the adaptive-KF baselines and the KFs tuned to sigma_w x 0.1, x 10 per run",
    )
    q.add_argument(
        "--distributed",
        action="store_true",
        help="several processes / hosts on jax.distributed, their coordinator, count and "
        "index read from the SLURM (srun) or Open MPI (mpirun) environment (also "
        "ADAPTIVE_JAX_DISTRIBUTED=1); --out must be a folder all processes share",
    )
    q.add_argument(
        "--coordinator",
        metavar="HOST:PORT",
        default=None,
        help="several processes on jax.distributed: address of process 0, which listens on "
        "PORT (the same in every process); --out must be a folder all processes share",
    )
    q.add_argument(
        "--num-processes", type=int, default=None, metavar="N", help="with --coordinator"
    )
    q.add_argument(
        "--process-id", type=int, default=None, metavar="I", help="0..N-1, with --coordinator"
    )
    q.set_defaults(handler=montecarlo)
    r = sub.add_parser(
        "report",
        help="reduce a Monte Carlo study folder to accuracy curves (figure, JSON)",
        description="Accuracy curves of a study written by `adaptive-jax montecarlo`: RMSE "
        "and RMS computed SD over time per estimator, the bound, calibration with its Monte "
        "Carlo interval, hypothesis probabilities and decisions over time.",
    )
    r.add_argument("dir", help="study folder")
    r.add_argument("--plot", default=None, help="figure path (PNG, PDF, ...)")
    r.add_argument("--json", default=None, help="summary JSON path")
    r.set_defaults(handler=report)


def montecarlo(args) -> int:
    given = [args.coordinator, args.num_processes, args.process_id]
    auto = args.distributed or os.environ.get("ADAPTIVE_JAX_DISTRIBUTED", "") not in ("", "0")
    nproc, proc = 1, 0
    if auto or any(v is not None for v in given):
        try:  # first: jax.distributed must start before anything else uses JAX
            proc, nproc = init_distributed(*given)
        except (ValueError, TypeError, RuntimeError) as err:
            raise SystemExit(f"error: {err}") from err
    _enable_precision(args.float32)
    if args.runs < 1:
        raise SystemExit(f"error: --runs must be >= 1, got {args.runs}")
    if args.chunk < 1:
        raise SystemExit(f"error: --chunk must be >= 1, got {args.chunk}")
    cfg = _north_finding_config(args)
    t0 = time.perf_counter()
    try:
        res = nfm.study(
            cfg,
            args.runs,
            args.seed,
            chunk=args.chunk,
            out=args.out,
            resume=args.resume,
            progress=Progress("runs", quiet=args.quiet),
            baselines=args.baselines,
        )
    except (ValueError, RuntimeError) as err:
        raise SystemExit(f"error: {err}") from err
    wall = time.perf_counter() - t0
    if proc != 0:  # process 0 speaks for a multi-process study
        return 0
    if nproc > 1:
        print(f"{nproc} processes wrote {args.out}")
    q = res.quantities["adaptive"]
    print(
        f"{args.runs} runs in {args.out} ({wall:.1f} s this session); at {res.times[-1]:g} s: "
        f"adaptive RMSE {q['rmse'][-1]:.3g} deg, RMS SD {q['rms_sd'][-1]:.3g} deg, "
        f"LSQ RMSE {res.quantities['lsq']['rmse'][-1]:.3g} deg"
    )
    counts = nfm.refine_counts(res, cfg)
    if counts:
        print(f"refinement results over {res.runs} runs: {counts}")
    print(f"report: adaptive-jax report {args.out} --plot study.png --json study.json")
    return 0


def report(args) -> int:
    try:
        res = load_study(args.dir)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from err
    summary = res.summary()
    t = res.times
    names = list(res.quantities)
    R = res.runs
    print(f"{args.dir}: {R} runs; settings hash {res.hash[:12]}")
    if t is not None and len(t):
        rows = sorted({int(np.searchsorted(t, 60.0 - 1e-9)), len(t) - 1} & set(range(len(t))))
        print(
            f"{'t':>7} {'quantity':>10} {'runs':>6} {'RMSE':>10} {'SD runs':>7} {'RMS SD':>10} "
            f"{'ratio':>6} {'NEES runs':>9} {'NEES':>6}"
        )

        def col(s, k, i, spec):
            cast = int if spec == "d" else float
            return _fmt(cast(s[k][i]) if k in s else None, spec)

        for i in rows:
            for n in names:
                s = res.quantities[n]
                print(
                    f"{t[i]:7.4g} {n:>10} {int(s['count'][i]):6d} {s['rmse'][i]:10.3g} "
                    f"{col(s, 'sd_count', i, 'd'):>7} {col(s, 'rms_sd', i, '10.3g'):>10} "
                    f"{col(s, 'ratio', i, '6.2f'):>6} {col(s, 'nees_count', i, 'd'):>9} "
                    f"{col(s, 'nees', i, '6.2f'):>6}"
                )
    for n in names:  # what each statistic left out, and why (the last saved step; the most)
        ex = res.quantities[n]["excluded"]
        why = {
            "error_nonfinite": "with a non-finite error, left out of every statistic",
            "sd_invalid": "with a non-finite or negative computed SD, left out of the SD "
            "statistics",
            "sd_zero": "with computed SD 0 (over-confident), kept in the RMSE and RMS SD, left "
            "out of NEES (infinite there)",
        }
        for k, text in why.items():
            c = np.atleast_1d(np.asarray(ex.get(k, 0)))
            if c.max() > 0:
                most = f" (up to {int(c.max())} at other steps)" if c.max() > c[-1] else ""
                print(f"{n}: {int(c[-1])} of {R} runs {text}{most}")
    if res.probability_count is not None:
        pc = np.atleast_1d(res.probability_count)
        if np.all(pc == R):
            print(f"hypothesis probabilities over {R} runs (all finite)")
        else:
            fewest = f"; as few as {int(pc.min())} finite" if pc.min() < pc[-1] else ""
            print(
                f"hypothesis probabilities over {R} runs, {int(pc[-1])} at the last step "
                f"({R - int(pc[-1])} not finite{fewest}): means and argmax fractions are over "
                "the finite ones"
            )
    if res.decision_time:
        print("decisions:", json.dumps(summary["decision_time"]))
    if args.plot:
        montecarlo_figure(args.plot, summary)
        print(f"figure written to {args.plot}")
    if args.json:
        write_json(args.json, summary)  # NaN / inf as null: strict JSON
        print(f"summary written to {args.json}")
    return 0


def main(argv=None) -> int:
    """`adaptive-jax COMMAND ...`: every command registers its parser and its handler here
    (identify's parser and handler live with the identification)."""
    use_all_cpu_cores()  # before JAX starts: studies shard their runs over the cores
    parser = argparse.ArgumentParser(
        prog="adaptive-jax",
        description="Bayesian adaptive estimation (Stepanov & Motorin) with a JAX filter bank.",
    )
    sub = parser.add_subparsers(dest="command")
    _north_finding_parser(sub)
    d = sub.add_parser("demo", help="simulate the gyro model and run one Kalman filter")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(handler=demo)
    _montecarlo_parser(sub)
    add_identify_parser(sub)
    args = parser.parse_args(argv)
    if getattr(args, "handler", None) is None:
        parser.print_help()
        return 0
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
