"""Compile time against run time under XLA:CPU's compilation settings.

Three programs: the default north-finding bank on one 300 s record, the default study's run
function (one run), and a traced refinement (a Gauss–Markov (σ, τ) grid of 7 × 7 refined
under `jax.jit(jax.vmap(...))` over 3 records of 1000 samples). Each setting runs
in a fresh process (XLA reads XLA_FLAGS once); per program: trace (lower), compile and a warm
call, in process CPU seconds, and the optimised HLO's size.

    PYTHONPATH=. python benchmarks/compile_time.py [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys

SETTINGS = {
    "default": "",
    "classic emitters": "--xla_cpu_use_fusion_emitters=false",
    "classic emitters, O0": (
        "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
    ),
}

_CHILD = r"""
import json, math, time
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import adaptive_jax as aj
from adaptive_jax.apps import north_finding as nf, north_finding_mc as nfm
from adaptive_jax.refinement import run_refined

def timed(fn, arg):
    f = jax.jit(fn)
    c0 = time.process_time(); lowered = f.lower(arg); c1 = time.process_time()
    comp = lowered.compile(); c2 = time.process_time()
    jax.block_until_ready(comp(arg))
    best = math.inf
    for _ in range(3):
        c3 = time.process_time(); jax.block_until_ready(comp(arg))
        best = min(best, time.process_time() - c3)
    return {"trace_cpu_s": c1 - c0, "compile_cpu_s": c2 - c1, "run_cpu_s": best,
            "hlo_lines": comp.as_text().count("\n")}

out = {}
cfg = nf.NorthFinding()
ts = cfg.times()
y1 = nf.simulate_run(cfg, jax.random.PRNGKey(1))[2]
hyps = cfg.hypotheses_list()
out["default bank, one 300 s record"] = timed(
    lambda y: aj.run_bank(hyps, y, ts, save_every=cfg.save_stride, observed=True).log_evidence, y1)
keys = jax.vmap(lambda r: jax.random.fold_in(jax.random.PRNGKey(0), r))(jnp.arange(1))
out["run_fn, one run"] = timed(jax.vmap(nfm.run_fn(cfg)), keys)

model = aj.GaussMarkov(aj.Param("s"), aj.Param("tau")) + aj.WhiteNoise(0.3)
h = aj.Hypothesis(model, {"s": np.geomspace(0.05, 3.0, 7), "tau": np.geomspace(2.0, 200.0, 7)})
tr = jnp.arange(1.0, 1001.0)
Y = jnp.stack([aj.simulate(model, {"s": s, "tau": t}, jax.random.PRNGKey(i), tr)[1][:, 0]
               for i, (s, t) in enumerate([(0.5, 20.0), (1.0, 50.0), (0.2, 10.0)])])

def refined(y):
    rr = run_refined([h], y, tr, save_every=len(tr))
    return rr.bank.log_evidence[-1], rr.refinement[0].result._value

out["refinement, GM 7 x 7, vmap over 3 records"] = timed(jax.vmap(refined), Y)
print(json.dumps(out))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    info = {"machine": f"{platform.machine()} {os.cpu_count()} cores", "load": os.getloadavg()}
    for name, flags in SETTINGS.items():
        env = {**os.environ, "XLA_FLAGS": flags}
        proc = subprocess.run([sys.executable, "-c", _CHILD], env=env, capture_output=True,
                              text=True, check=True)  # fmt: skip
        info[name] = json.loads(proc.stdout.strip().splitlines()[-1])
        for prog, r in info[name].items():
            print(f"{name:>22} | {prog:<44} | trace {r['trace_cpu_s']:6.2f} s | compile "
                  f"{r['compile_cpu_s']:6.2f} s | run {r['run_cpu_s']:7.3f} s | HLO "
                  f"{r['hlo_lines']} lines", flush=True)  # fmt: skip
    info["load_end"] = os.getloadavg()
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(info, fh, indent=1)


if __name__ == "__main__":
    main()
