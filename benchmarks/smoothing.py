"""Smoothing cost and memory: `smooth_bank` against `run_bank` on the paper's bank, and against
dynamax's `lgssm_smoother` vmapped over the same nodes.

Workload: the north-finding bank (adaptive_jax.apps.north_finding defaults: T = 3·10⁴ steps
of 0.01 s; h1 Wiener drift 180 headings × 24 σ_w, h2 Gauss–Markov drift 180 × 11 σ_m × 11 τ:
26 100 nodes, 145 covariance nodes, regression path), one simulated record, float64.

Configurations (each in a fresh subprocess; call 1 = compile + run, then the best of up to 3
warm calls = run; memory = peak RSS during a warm call minus RSS before it, VmHWM reset through
/proc/self/clear_refs, as in bank_throughput.py):

  filter        run_bank(hyps, ys, ts, save_every=S)
  smooth        smooth_bank(hyps, ys, ts, save_every=S)             checkpointed (chunk ≈ √T)
  smooth-whole  smooth_bank(..., chunk_size=T)                      the whole record's moments
  dynamax       jit(vmap(lgssm_smoother)) over the same nodes, in node batches, mixture of the
                nodes' smoothed moments with their marginal log-likelihoods as weights
  dynamax-jitter0  the same with psd_solve's fixed 1e-9 diagonal boost removed (the drift's
                predicted variances are 1e-10..1e-6 (deg/s)²: the boost changes the gains)

S = 100 (the example's 1 s saves) and S = 1 (every step). dynamax stores every node's whole
record (T × nodes × (2n + 2n²) floats), so it runs at a shorter T and the comparison is in
node-steps per second, against `smooth` at the same T; its mixture is checked against ours.

    python benchmarks/smoothing.py            # ≈ 6-10 min on 2 shared cores
    python benchmarks/smoothing.py --quick    # T = 3000 only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def record(T: int):
    import jax

    from adaptive_jax.apps import north_finding as nf

    cfg = nf.NorthFinding(duration_s=T * 0.01)
    _, xs, ys = nf.simulate_run(cfg, jax.random.PRNGKey(0))
    return cfg, xs, ys, cfg.times()


def dynamax_call(cfg, ys, ts, save_every: int, batch: int = 512):
    """jit(vmap(lgssm_smoother)) over every node of every hypothesis, in node batches; returns
    a callable giving per hypothesis the mixture mean (S, n) and covariance (S, n, n)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from dynamax.linear_gaussian_ssm import lgssm_smoother
    from dynamax.linear_gaussian_ssm.inference import (
        ParamsLGSSM,
        ParamsLGSSMDynamics,
        ParamsLGSSMEmissions,
        ParamsLGSSMInitial,
    )

    from adaptive_jax.bank import saved_indices

    T = ys.shape[0]
    saved = jnp.asarray(saved_indices(T, save_every))
    dt = float(ts[1] - ts[0])
    emissions = jnp.asarray(ys)[:, None]
    out = []
    for h in cfg.hypotheses_list():
        model = h.model
        fixed = {k: jnp.asarray(v) for k, v in h.fixed.items()}
        nodes = {k: jnp.asarray(v) for k, v in h.nodes().items()}
        B, coef = model.linear_chi()
        any_node = {**fixed, **{k: v[0] for k, v in nodes.items()}}
        inputs = jax.vmap(lambda t, B=B, th=any_node: B(th, t))(ts)[:, 0, :]  # (T, p)

        def params(node, model=model, coef=coef, fixed=fixed):
            theta = {**fixed, **node}
            Phi, Gamma = model.transition(theta, ts[0], dt)
            H, Psi = model.observation(theta, ts[0])
            x0, P0 = model.initial(theta)
            Q = Gamma @ Gamma.T
            n = Phi.shape[0]
            # dynamax conditions on y_1 first: its initial law is that of the predicted x_1
            return ParamsLGSSM(
                initial=ParamsLGSSMInitial(mean=Phi @ x0, cov=Phi @ P0 @ Phi.T + Q),
                dynamics=ParamsLGSSMDynamics(
                    weights=Phi, bias=jnp.zeros(n), input_weights=jnp.zeros((n, 2)), cov=Q
                ),
                emissions=ParamsLGSSMEmissions(
                    weights=H, bias=jnp.zeros(1), input_weights=coef(theta)[None, :],
                    cov=Psi @ Psi.T,
                ),
            )  # fmt: skip

        @jax.jit
        def run(theta, inputs=inputs, params=params):
            def one(th):
                post = lgssm_smoother(params(th), emissions, inputs)
                return (
                    post.marginal_loglik,
                    post.smoothed_means[saved],
                    post.smoothed_covariances[saved],
                )

            return jax.vmap(one)(theta)

        lp = np.asarray(h.log_prior).reshape(-1)
        out.append((run, nodes, lp))

    def call():
        res = []
        for run, nodes, lp in out:
            M = lp.shape[0]
            parts = [
                run({k: v[i : i + batch] for k, v in nodes.items()}) for i in range(0, M, batch)
            ]
            ll = jnp.concatenate([p[0] for p in parts])
            m = jnp.concatenate([p[1] for p in parts])
            C = jnp.concatenate([p[2] for p in parts])
            logw = lp + ll
            w = jnp.exp(logw - jax.scipy.special.logsumexp(logw))
            mean = jnp.einsum("j,jsi->si", w, m)
            d = m - mean[None]
            cov = jnp.einsum("j,jsab->sab", w, C + d[..., :, None] * d[..., None, :])
            res.append((mean, cov))
        return jax.block_until_ready(res)

    return call


def worker(cfg: dict) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from bank_throughput import measured

    import adaptive_jax as aj

    load1 = os.getloadavg()[0]
    T, S, kind = cfg["T"], cfg["save_every"], cfg["kind"]
    ncfg, _, ys, ts = record(T)
    hyps = ncfg.hypotheses_list()
    if kind == "filter":

        def call():
            return jax.block_until_ready(aj.run_bank(hyps, ys, ts, save_every=S).x_mean)
    elif kind in ("smooth", "smooth-whole"):
        chunk = T if kind == "smooth-whole" else None

        def call():
            r = aj.smooth_bank(hyps, ys, ts, save_every=S, chunk_size=chunk)
            return jax.block_until_ready((r.x_mean, r.x_cov))
    elif kind in ("dynamax", "dynamax-jitter0"):
        if kind == "dynamax-jitter0":  # psd_solve's fixed 1e-9 diagonal boost removed
            import functools

            import dynamax.linear_gaussian_ssm.inference as dyn_inf
            from dynamax.utils.utils import psd_solve

            dyn_inf.psd_solve = functools.partial(psd_solve, diagonal_boost=0.0)
        call = dynamax_call(ncfg, ys, ts, S)
    else:
        raise ValueError(kind)
    r = measured(call, min_total=cfg.get("min_total", 1.0), max_reps=3)
    r.update(cfg)
    nodes = sum(int(np.prod(h.shape)) for h in hyps)
    r["nodes"] = nodes
    r["node_steps_per_s"] = nodes * T / r["run_s"]
    r["load1"] = max(load1, os.getloadavg()[0])
    if kind.startswith("dynamax"):  # agreement with smooth_bank on the same record
        ours = aj.smooth_bank(hyps, ys, ts, save_every=S)
        theirs = call()
        r["max_rel_diff_mean"] = max(
            float(np.max(np.abs(ours.x_mean[k] - m)) / np.max(np.abs(m)))
            for k, (m, _) in enumerate(theirs)
        )
        r["max_rel_diff_cov"] = max(
            float(np.max(np.abs(ours.x_cov[k] - c)) / np.max(np.abs(c)))
            for k, (_, c) in enumerate(theirs)
        )
    return r


def run_one(cfg: dict) -> dict:
    env = dict(os.environ)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run(
        [sys.executable, __file__, "--worker", json.dumps(cfg)],
        capture_output=True,
        text=True,
        env=env,
    )
    if p.returncode:
        return {**cfg, "error": p.stderr.strip().splitlines()[-1] if p.stderr else "failed"}
    return json.loads(p.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--worker")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    cfgs = []
    T_full = 3000 if args.quick else 30000
    for S in (100, 1):
        for kind in ("filter", "smooth", "smooth-whole"):
            cfgs.append({"kind": kind, "T": T_full, "save_every": S})
    T_short = 3000
    if not args.quick:
        cfgs += [{"kind": k, "T": T_short, "save_every": 100} for k in ("filter", "smooth")]
    for k in ("dynamax", "dynamax-jitter0"):
        cfgs.append({"kind": k, "T": T_short, "save_every": 100, "min_total": 0.0})
    rows = []
    hdr = (
        f"{'config':<14}{'T':>7}{'S':>5}{'compile s':>11}{'run s':>9}{'node-steps/s':>14}"
        f"{'run MiB':>9}{'load':>6}"
    )
    print(hdr, flush=True)
    for c in cfgs:
        r = run_one(c)
        rows.append(r)
        if "error" in r:
            print(f"{c['kind']:<14}{c['T']:>7}{c['save_every']:>5}  ERROR {r['error']}", flush=True)
            continue
        print(
            f"{r['kind']:<14}{r['T']:>7}{r['save_every']:>5}{r['compile_s']:>11.1f}"
            f"{r['run_s']:>9.2f}{r['node_steps_per_s']:>14.3g}{r['run_mib']:>9.0f}"
            f"{r['load1']:>6.1f}",
            flush=True,
        )
        if r["kind"].startswith("dynamax"):
            print(
                f"  dynamax vs smooth_bank: max rel diff mean {r['max_rel_diff_mean']:.1e}, "
                f"cov {r['max_rel_diff_cov']:.1e}",
                flush=True,
            )

    def get(kind, T, S):
        for r in rows:
            if r.get("kind") == kind and r["T"] == T and r["save_every"] == S and "run_s" in r:
                return r
        return None

    print("\nsmooth / filter run time (same T, same save_every):")
    for T, S in ((T_full, 100), (T_full, 1), (T_short, 100)):
        f, s = get("filter", T, S), get("smooth", T, S)
        if f and s:
            print(f"  T={T} S={S}: {s['run_s'] / f['run_s']:.2f}x")
    d, s = get("dynamax-jitter0", T_short, 100), get("smooth", T_short, 100)
    if d and s:
        print(f"  smooth_bank / dynamax node-steps/s at T={T_short}: "
              f"{s['node_steps_per_s'] / d['node_steps_per_s']:.0f}x")  # fmt: skip
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
