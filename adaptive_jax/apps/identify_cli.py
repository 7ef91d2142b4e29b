"""`adaptive-jax identify`: the command line of the identification."""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import numpy as np

from .._jsonio import write_json
from .._progress import Progress
from ..identify.allan import allan_deviation
from ..identify.core import identify
from ..identify.files import load_record
from ..identify.grids import CANDIDATES, FLICKER
from ..identify.result import model_adev
from ..identify.units import SQRT_S_PER_SQRT_H
from .identify_figure import identification_figure


def add_identify_parser(subparsers):
    """Register `adaptive-jax identify` on an argparse subparsers object."""
    p = subparsers.add_parser(
        "identify",
        help="identify a static sensor's error model (structure probabilities, parameters)",
        description="Run the bank of candidate error structures (" + ", ".join(CANDIDATES) + ") "
        "over a static record (flicker structures " + ", ".join(FLICKER) + " on request); "
        "report structure probabilities over time, the decision and its "
        "time, parameters with SDs (ARW deg/√h, RRW deg/h/√h, GM σ deg/h, τ s, bias "
        "instability deg/h), and a figure.",
    )
    p.add_argument("--data", required=True, help=".npz (or .npy) file")
    p.add_argument("--key", default="gyro", help="array name in the .npz (gyro)")
    p.add_argument("--column", type=int, default=0, help="column of a 2-D array (0)")
    p.add_argument("--rate", type=float, required=True, help="sample rate, Hz")
    p.add_argument(
        "--decimate",
        type=int,
        default=None,
        help="average blocks of N samples (default: chosen from the record's Allan variance, "
        "said in the output; 1: none)",
    )
    p.add_argument(
        "--hypotheses", nargs="+", default=list(CANDIDATES), help="structures, e.g. WN+B+GM"
    )
    p.add_argument("--max-samples", type=int, default=None, help="use the first N raw samples")
    p.add_argument("--quantisation", type=float, default=None, help="LSB, same unit as data")
    p.add_argument("--threshold", type=float, default=0.99, help="decision threshold (0.99)")
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="parameters from the grid's nodes (default: the decided structure's refined, "
        "continuous posterior)",
    )
    p.add_argument(
        "--evidence",
        choices=("auto", "grid", "refined"),
        default="auto",
        help="structure probabilities at the end of the record from the grid's nodes (grid), "
        "from the close candidates' refined evidences (refined: slower), or the grid's where "
        "they decide and the refined ones where they do not (auto, default)",
    )
    p.add_argument("--json", default=None, help="summary JSON path")
    p.add_argument("--plot", default=None, help="figure path")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(handler=identify_command)
    return p


def identify_command(args) -> int:
    jax.config.update("jax_enable_x64", True)
    try:
        y = load_record(args.data, args.key, args.column)
        if args.max_samples is not None:
            if args.max_samples < 1:
                raise ValueError(f"--max-samples must be >= 1, got {args.max_samples}")
            y = y[: args.max_samples]
        if not (math.isfinite(args.rate) and args.rate > 0):
            raise ValueError(f"--rate must be a finite sample rate > 0 in Hz, got {args.rate}")
        if args.decimate is not None and args.decimate < 1:
            raise ValueError(f"--decimate must be >= 1 (1: none), got {args.decimate}")
        if args.quantisation is not None and not (
            math.isfinite(args.quantisation) and args.quantisation >= 0
        ):
            raise ValueError(
                f"--quantisation must be the sensor's LSB, finite and >= 0, got {args.quantisation}"
            )
        t0 = time.perf_counter()
        bar = {}

        def bank_progress(done, total):  # the line's clock starts with the bank
            if done == 0 or "p" not in bar:
                bar["p"] = Progress("bank: steps", quiet=getattr(args, "quiet", False))
            if done:
                bar["p"](done, total)

        ident = identify(
            y,
            args.rate,
            args.hypotheses,
            decimate_by=args.decimate,
            quantisation=args.quantisation,
            threshold=args.threshold,
            refine=not args.no_refine,
            evidence=args.evidence,
            progress=bank_progress,
        )
    except (ValueError, TypeError) as err:
        raise SystemExit(f"error: {err}") from err
    wall = time.perf_counter() - t0
    how = " (chosen from the record)" if ident.decimation is not None else ""
    print(
        f"{args.data}[{args.key}][:, {args.column}]: {ident.n_samples} samples at "
        f"{ident.rate_hz:g} Hz (decimated by {ident.decimate}{how}), {ident.n_missing} missing"
    )
    for note in ident.notes:
        print(f"note: {note}")
    head = "P(end)" if ident.evidence == "grid" else "P(refined)"
    print(f"{'structure':>12} {head:>10}  parameters (usual units, ± SD)")
    for s in ident.structures:
        ph = ident.physical[s]
        txt = ", ".join(f"{a} {ph[a]:.4g} ± {ph[a + '_sd']:.2g}" for a in ph if a + "_sd" in ph)
        print(f"{s:>12} {ident.p_end(s):10.4f}  {txt}")
    rf = ident.refinement
    if rf is not None and rf.refined:
        how = (
            "Gauss–Hermite nodes over the Laplace region"
            if rf.status == "refined"
            else "midpoint nodes of a local grid cut to the grid's support: " + rf.message
        )
        print(
            f"{rf.structure}: parameters from its refined posterior ({rf.num_nodes} {how}, "
            f"{rf.wall_s:.1f} s)"
        )
    print(ident.message())
    taus, adev, _ = allan_deviation(y, args.rate)
    s = ident.decided or ident.best
    sel = np.isfinite(adev)
    mad = model_adev(ident, taus[sel])
    i1 = int(np.argmin(np.abs(taus - 1.0)))
    arw_adev = adev[i1] * SQRT_S_PER_SQRT_H
    if "arw_deg_sqrt_h" in ident.physical[s]:
        print(
            f"ARW {ident.physical[s]['arw_deg_sqrt_h']:.4g} deg/√h; Allan deviation at "
            f"τ = {taus[i1]:.3g} s reads {arw_adev:.4g} deg/√h"
        )
    print(f"(wall time {wall:.1f} s)")
    if args.json:
        out = ident.to_dict()
        out["settings"] = {k: v for k, v in vars(args).items() if k != "handler"}
        out["wall_time_s"] = wall
        out["adev"] = {
            "tau_s": taus.tolist(),
            "data": [None if not np.isfinite(v) else float(v) for v in adev],
            "model_tau_s": taus[sel].tolist(),
            "model": mad.tolist(),
        }
        write_json(args.json, out)  # NaN / inf as null: strict JSON
        print(f"summary written to {args.json}")
    if args.plot:
        identification_figure(args.plot, ident, taus, adev, title=f"{Path(args.data).name}")
        print(f"figure written to {args.plot}")
    return 0
