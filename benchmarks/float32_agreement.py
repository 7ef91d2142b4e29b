"""float32 against float64 on the north-finding bank (both hypotheses, default grids).

One simulated record (default Wiener truth, seed 3) of `--duration` seconds at 100 Hz runs
through `run_bank` in float64 and in float32 (the same data, rounded); reported: the final
log-evidences, the Wiener-minus-Markov difference in both precisions, the largest error of
that difference and of either log-evidence over the saved steps (every 10 s), and whether
the decisions agree.

    python benchmarks/float32_agreement.py --duration 300      # T = 3e4, ~2 min
    python benchmarks/float32_agreement.py --duration 10000    # T = 1e6, ~6-8 min
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from adaptive_jax import run_bank  # noqa: E402
from adaptive_jax.apps import north_finding as nf  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=300.0)
    ap.add_argument("--structure", default="auto")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg = nf.NorthFinding(duration_s=args.duration)
    hyps = cfg.hypotheses_list()
    _, _, ys = nf.simulate_run(cfg, jax.random.PRNGKey(3))
    ts = cfg.times()
    out, secs = {}, {}
    for dt in (np.float64, np.float32):
        t0 = time.perf_counter()
        r = run_bank(
            hyps,
            jnp.asarray(ys, dt),
            jnp.asarray(ts, dt),
            save_every=cfg.save_stride * 10,
            structure=args.structure,
            chunk_size=cfg.save_stride * 1000,
            observed=True,
        )
        out[dt] = (np.asarray(r.log_evidence, np.float64), int(r.decision), int(r.decision_step))
        secs[dt.__name__] = time.perf_counter() - t0
    z64, z32 = out[np.float64][0], out[np.float32][0]
    d64, d32 = z64[:, 0] - z64[:, 1], z32[:, 0] - z32[:, 1]
    info = {
        "T": cfg.num_steps,
        "structure": args.structure,
        "log_evidence_f64_end": z64[-1].tolist(),
        "difference_f64_end": float(d64[-1]),
        "difference_f32_end": float(d32[-1]),
        "max_abs_error_difference": float(np.max(np.abs(d32 - d64))),
        "max_abs_error_log_evidence": float(np.max(np.abs(z32 - z64))),
        "decisions_f64_f32": [out[np.float64][1:], out[np.float32][1:]],
        "seconds": secs,
        "load_average": os.getloadavg(),
    }
    for k, v in info.items():
        print(f"{k:>28}: {v}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(info, fh, indent=1)


if __name__ == "__main__":
    main()
