"""Bank throughput: adaptive_jax's three bank paths against peer Kalman filter libraries.

Workload: the north-finding bank of docs/north_finding.md,

    y_i = A cos(ω t_i + K) + d + ξ_i + v_i,   A = 15.041/3600·cos 60° deg/s, ω = 36 deg/s,
    Δt = 0.01 s, σ_v = 0.002, d ~ N(0, 0.03²), ξ Wiener with per-sample SD σ_w (truth 1e-4),

over a product grid K (nK headings, circular) × σ_w (nS log-spaced nodes in [1e-5, 1e-3]).
Every path computes the same per-node log-likelihoods (checked in the "agreement" section).

Paths
  auto      adaptive_jax.run_bank(structure="auto")     regression fast path (docs/fast_paths.md)
  shared    adaptive_jax.run_bank(structure="shared")   one Riccati per σ_w node (§4a)
  general   adaptive_jax.run_bank(structure="general")  one full filter per node
  dynamax   jax.vmap(dynamax lgssm_filter) over nodes, harmonic as emission input D u_t
  simdkalman  numpy-batched filter over nodes (no known-input support: y − harmonic per node)
  filterpy  one filterpy KalmanFilter per node in a Python loop (timed on a subset, scaled)

Measurements: every configuration runs in its own fresh subprocess. Call 1 = compile + run;
then the same call again (best of up to 3 repeats) = run time; compile = call 1 − run.
node-steps/s = nodes · T / run time. Memory: Linux VmHWM (peak RSS) is reset through
/proc/self/clear_refs just before a call and read after it; "run MiB" = peak RSS during a
warm call minus RSS just before it (the working memory of the run itself: carry, temporaries,
outputs), "first MiB" the same for call 1 (includes XLA compilation). jax reports no memory
statistics on CPU (memory_stats() is None), and tracemalloc does not see XLA's allocations.

    python benchmarks/bank_throughput.py            # full, ~6-8 min on 2 cores
    python benchmarks/bank_throughput.py --quick    # ~1-2 min
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

A = 15.041 / 3600 * math.cos(math.radians(60.0))  # deg/s
OMEGA = math.radians(36.0)  # rad/s
DT = 0.01
SIGMA_V = 0.002
SIGMA_D = 0.03
SIGMA_W_TRUE = 1e-4
K_TRUE = math.radians(30.0)
SW_LO, SW_HI = 1e-5, 1e-3


# --------------------------------------------------------------------------------------------
# Shared helpers (imported lazily so the driver process stays light)


def make_data(T: int, seed: int = 0):
    """Deterministic record (numpy): ys (T,), ts (T,) with t_i = i·Δt, i = 1..T."""
    import numpy as np

    rng = np.random.default_rng(seed)
    ts = DT * np.arange(1, T + 1)
    d = SIGMA_D * rng.standard_normal()
    xi = np.cumsum(SIGMA_W_TRUE * rng.standard_normal(T))
    ys = A * np.cos(OMEGA * ts + K_TRUE) + d + xi + SIGMA_V * rng.standard_normal(T)
    return ys, ts


def grid_nodes(nK: int, nS: int):
    """Node values in the Hypothesis' C order (K outer, σ_w inner), as numpy arrays."""
    import numpy as np

    from adaptive_jax import circular_axis, log_axis

    K = np.asarray(circular_axis(nK), dtype=float)
    S = log_axis(SW_LO, SW_HI, nS)
    KK, SS = np.meshgrid(K, S, indexing="ij")
    return KK.reshape(-1), SS.reshape(-1)


def model_and_hypothesis(nK: int, nS: int):
    from adaptive_jax import (
        Harmonic,
        Hypothesis,
        Param,
        RandomConstant,
        RandomWalk,
        WhiteNoise,
        circular_axis,
        log_axis,
    )

    m = Harmonic(A, OMEGA, Param("K")) + RandomConstant(SIGMA_D) + RandomWalk(Param("sw"))
    m = m + WhiteNoise(SIGMA_V)
    h = Hypothesis(m, {"K": circular_axis(nK), "sw": log_axis(SW_LO, SW_HI, nS)})
    return m, h


def _mem_status():
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("VmHWM", "VmRSS")):
                k, v = line.split(":")
                out[k] = int(v.split()[0]) / 1024.0  # MiB
    return out


def _reset_peak():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def measured(fn, *, min_total=1.0, max_reps=3):
    """Call fn once (compile + run), then repeat; returns timings and peak-RSS deltas."""
    ok = _reset_peak()
    rss0 = _mem_status()["VmRSS"]
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    first_mib = _mem_status()["VmHWM"] - rss0 if ok else float("nan")
    runs, run_mib = [], []
    while len(runs) < max_reps and (not runs or sum(runs) < min_total):
        ok = _reset_peak()
        rss0 = _mem_status()["VmRSS"]
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
        run_mib.append(_mem_status()["VmHWM"] - rss0 if ok else float("nan"))
    run = min(runs)
    return {
        "first_s": first,
        "run_s": run,
        "compile_s": max(first - run, 0.0),
        "first_mib": first_mib,
        "run_mib": max(run_mib),
        "reps": len(runs),
    }


# --------------------------------------------------------------------------------------------
# Path implementations: each returns a zero-argument callable that runs the whole record and
# blocks, and a function giving per-node log-likelihoods (for the agreement check).


def adaptive_runner(nK, nS, T, structure, unroll=1, save_nodes=False):
    import jax
    import jax.numpy as jnp

    from adaptive_jax import run_bank

    ys, ts = make_data(T)
    ys, ts = jnp.asarray(ys), jnp.asarray(ts)
    _, h = model_and_hypothesis(nK, nS)

    def call():
        res = run_bank(
            [h], ys, ts, save_every=T, structure=structure, unroll=unroll, save_nodes=save_nodes
        )
        jax.block_until_ready(res)
        return res

    def logliks():
        res = call()
        M = nK * nS
        lw = res.log_weights[0][-1]
        logZ = res.log_evidence[-1, 0]
        return jnp.asarray(lw + logZ + math.log(M)), float(logZ)

    return call, logliks


def dynamax_runner(nK, nS, T):
    import jax
    import jax.numpy as jnp
    from dynamax.linear_gaussian_ssm import lgssm_filter
    from dynamax.linear_gaussian_ssm.inference import (
        ParamsLGSSM,
        ParamsLGSSMDynamics,
        ParamsLGSSMEmissions,
        ParamsLGSSMInitial,
    )

    ys, ts = make_data(T)
    Kn, Sn = grid_nodes(nK, nS)
    M = Kn.size
    Kn, Sn = jnp.asarray(Kn), jnp.asarray(Sn)
    ys = jnp.asarray(ys)[:, None]
    ts = jnp.asarray(ts)
    inputs = jnp.stack([jnp.cos(OMEGA * ts), -jnp.sin(OMEGA * ts)], -1)  # (T, 2)
    P0 = jnp.diag(jnp.array([SIGMA_D**2, 0.0]))

    def params(K, sw):
        Q = jnp.diag(jnp.stack([jnp.zeros(()), sw**2]))
        # dynamax conditions on y_1 first: its "initial" is the predicted x_1 = Φ x_0 + Γ w_1,
        # so initial cov = Φ P0 Φᵀ + Q = P0 + Q (adaptive_jax: x_0 one step before y_1).
        return ParamsLGSSM(
            initial=ParamsLGSSMInitial(mean=jnp.zeros(2), cov=P0 + Q),
            dynamics=ParamsLGSSMDynamics(
                weights=jnp.eye(2), bias=jnp.zeros(2), input_weights=jnp.zeros((2, 2)), cov=Q
            ),
            emissions=ParamsLGSSMEmissions(
                weights=jnp.ones((1, 2)),
                bias=jnp.zeros(1),
                input_weights=(A * jnp.stack([jnp.cos(K), jnp.sin(K)]))[None, :],
                cov=jnp.full((1, 1), SIGMA_V**2),
            ),
        )

    @jax.jit
    def run(Kn, Sn, ys, inputs):
        return jax.vmap(lambda K, s: lgssm_filter(params(K, s), ys, inputs).marginal_loglik)(Kn, Sn)

    def call():
        return jax.block_until_ready(run(Kn, Sn, ys, inputs))

    return call, (lambda: call()), M


def simdkalman_runner(nK, nS, T):
    import numpy as np
    import simdkalman

    ys, ts = make_data(T)
    Kn, Sn = grid_nodes(nK, nS)
    M = Kn.size
    # no known-input support: subtract each node's harmonic (same likelihood)
    data = ys[None, :] - A * np.cos(OMEGA * ts[None, :] + Kn[:, None])  # (M, T)
    Q = np.zeros((M, 2, 2))
    Q[:, 1, 1] = Sn**2
    P0 = np.diag([SIGMA_D**2, 0.0])[None] + Q  # predicted covariance of x_1 (see dynamax)
    kf = simdkalman.KalmanFilter(
        state_transition=np.eye(2),
        process_noise=Q,
        observation_model=np.ones((1, 2)),
        observation_noise=np.full((1, 1), SIGMA_V**2),
    )
    x1 = np.zeros((M, 2, 1))

    def call():
        r = kf.compute(
            data,
            0,
            initial_value=x1,
            initial_covariance=P0,
            smoothed=False,
            filtered=False,
            states=False,
            covariances=False,
            observations=False,
            log_likelihood=True,
        )
        # simdkalman drops the 2π constant of the Gaussian density
        return r.log_likelihood - 0.5 * T * math.log(2 * math.pi)

    return call, call, M


def filterpy_runner(node_idx, nK, nS, T):
    import numpy as np
    from filterpy.kalman import KalmanFilter

    ys, ts = make_data(T)
    Kn, Sn = grid_nodes(nK, nS)

    def call():
        out = []
        for j in node_idx:
            kf = KalmanFilter(dim_x=2, dim_z=1)
            kf.x = np.zeros((2, 1))
            kf.P = np.diag([SIGMA_D**2, 0.0])
            kf.F = np.eye(2)
            kf.Q = np.diag([0.0, Sn[j] ** 2])
            kf.H = np.ones((1, 2))
            kf.R = np.full((1, 1), SIGMA_V**2)
            z = ys - A * np.cos(OMEGA * ts + Kn[j])
            ll = 0.0
            for i in range(T):
                kf.predict()  # x_0 sits one step before y_1: predict first, as adaptive_jax
                kf.update(z[i])
                ll += kf.log_likelihood
            out.append(ll)
        return np.asarray(out)

    return call, call, len(node_idx)


# --------------------------------------------------------------------------------------------
# Worker (one configuration per fresh process)


def worker(cfg: dict) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    load1 = os.getloadavg()[0]  # other work on the machine distorts every timing: record it
    path, T = cfg["path"], cfg["T"]
    nK, nS = cfg.get("nK", 0), cfg.get("nS", 0)
    if path in ("auto", "shared", "general"):
        call, _ = adaptive_runner(nK, nS, T, path, unroll=cfg.get("unroll", 1))
        nodes = nK * nS
    elif path == "dynamax":
        call, _, nodes = dynamax_runner(nK, nS, T)
    elif path == "simdkalman":
        call, _, nodes = simdkalman_runner(nK, nS, T)
    elif path == "filterpy":
        call, _, nodes = filterpy_runner(list(range(cfg["sub_nodes"])), nK, nS, T)
    elif path == "check":
        return agreement(cfg)
    else:
        raise ValueError(path)
    r = measured(call, min_total=cfg.get("min_total", 1.0), max_reps=cfg.get("max_reps", 3))
    r.update(cfg)
    r["nodes"] = nodes
    r["node_steps_per_s"] = nodes * T / r["run_s"]
    r["load1"] = max(load1, os.getloadavg()[0])
    if path in ("auto", "shared", "general"):
        # Python-side bank_init cost included in run_s (planning, grid arrays)
        from adaptive_jax import bank_init

        _, h = model_and_hypothesis(nK, nS)
        t0 = time.perf_counter()
        jax.block_until_ready(bank_init([h], structure=path))
        r["init_s"] = time.perf_counter() - t0
    return r


def agreement(cfg: dict) -> dict:
    """Per-node log-likelihoods of every path against the general path and kalman_filter."""
    import jax.numpy as jnp
    import numpy as np
    from scipy.special import logsumexp

    from adaptive_jax import kalman_filter

    T, nK, nS = cfg["T"], cfg["nK"], cfg["nS"]
    M = nK * nS
    ys, ts = make_data(T)
    Kn, Sn = grid_nodes(nK, nS)
    m, _ = model_and_hypothesis(nK, nS)
    out = {"path": "check", "T": T, "nK": nK, "nS": nS}
    ref, logZ_ref = adaptive_runner(nK, nS, T, "general", save_nodes=True)[1]()
    ref = np.asarray(ref)
    out["loglik_scale"] = float(np.max(np.abs(ref)))
    # single filters of the library (independent code path: one kalman_filter per node)
    pick = [0, M // 3, M - 1]
    kf_ll = np.array(
        [
            float(
                kalman_filter(
                    m,
                    {"K": jnp.asarray(Kn[j]), "sw": jnp.asarray(Sn[j])},
                    jnp.asarray(ys),
                    jnp.asarray(ts),
                ).log_likelihood
            )
            for j in pick
        ]
    )
    out["general_vs_kalman_filter"] = float(np.max(np.abs(ref[pick] - kf_ll)))
    rows = {}
    for path in ("auto", "shared"):
        ll, logZ = adaptive_runner(nK, nS, T, path, save_nodes=True)[1]()
        rows[path] = (np.asarray(ll), logZ)
    rows["dynamax"] = (np.asarray(dynamax_runner(nK, nS, T)[1]()), None)
    # the same, with dynamax's fixed 1e-9 jitter on Λ (psd_solve's diagonal_boost) removed:
    # shows the residual above is that jitter, not a setup mismatch (docs/numerics.md)
    import functools

    import dynamax.linear_gaussian_ssm.inference as dyn_inf
    from dynamax.utils.utils import psd_solve

    dyn_inf.psd_solve = functools.partial(psd_solve, diagonal_boost=0.0)
    try:
        rows["dynamax (jitter 0)"] = (np.asarray(dynamax_runner(nK, nS, T)[1]()), None)
    finally:
        dyn_inf.psd_solve = psd_solve
    rows["simdkalman"] = (np.asarray(simdkalman_runner(nK, nS, T)[1]()), None)
    fp_idx = cfg.get("filterpy_nodes", [0, M - 1])
    fp = np.asarray(filterpy_runner(fp_idx, nK, nS, T)[1]())
    out["paths"] = {}
    for path, (ll, logZ) in rows.items():
        lz = logZ if logZ is not None else float(logsumexp(ll) - math.log(M))
        out["paths"][path] = {
            "max_abs_dll": float(np.max(np.abs(ll - ref))),
            "dlogZ": lz - logZ_ref,
        }
    out["paths"]["filterpy"] = {
        "max_abs_dll": float(np.max(np.abs(fp - ref[fp_idx]))),
        "dlogZ": None,
        "nodes": fp_idx,
    }
    out["logZ_general"] = logZ_ref
    return out


# --------------------------------------------------------------------------------------------
# Driver


def paper_configs():
    """The paper's grid (720 headings × 16 σ_w, T = 6000): automatic path against dynamax, and
    the per-node path against dynamax at 256 × 16 (each in its own subprocess, side by side)."""
    return [
        {"path": "auto", "T": 6000, "nK": 720, "nS": 16},
        {"path": "dynamax", "T": 6000, "nK": 720, "nS": 16, "max_reps": 1},
        {"path": "general", "T": 6000, "nK": 256, "nS": 16, "max_reps": 1},
        {"path": "dynamax", "T": 6000, "nK": 256, "nS": 16, "max_reps": 1},
    ]


def configs(quick: bool):
    cfgs = []
    if quick:
        Ts = [6000]
        grids_auto = [(64, 4), (256, 16), (1024, 64)]
        grids_slow = [(64, 4), (256, 16)]
        dyn = [((64, 4), 6000)]
        simd = [((64, 4), 6000)]
        fp_sub = (2, 1500)
    else:
        Ts = [6000, 30000]
        grids_auto = [(64, 4), (256, 16), (1024, 64)]
        grids_slow = [(64, 4), (256, 16), (1024, 64)]
        dyn = [((64, 4), 6000), ((256, 4), 6000), ((256, 16), 6000), ((64, 4), 30000)]
        simd = [((64, 4), 6000), ((256, 16), 6000), ((64, 4), 30000)]
        fp_sub = (4, 3000)
    for T in Ts:
        for nK, nS in grids_auto:
            cfgs.append({"path": "auto", "T": T, "nK": nK, "nS": nS})
        for path in ("shared", "general"):
            for nK, nS in grids_slow:
                if (T > 6000 or path == "general") and nK * nS > 4096:
                    continue  # 0.4-2e9 node-steps: minutes per call at 2e6-2e7/s
                cfgs.append({"path": path, "T": T, "nK": nK, "nS": nS})
    # default north-finding bank (360 headings × 16 σ_w), 300 s record: the compile target
    cfgs.append({"path": "auto", "T": 30000, "nK": 360, "nS": 16})
    if quick:
        cfgs.append({"path": "auto", "T": 30000, "nK": 256, "nS": 16})  # memory vs T
        cfgs.append({"path": "shared", "T": 30000, "nK": 64, "nS": 4})
    for path in ("shared", "general"):
        nK, nS = (64, 4) if quick and path == "general" else (256, 16)
        for u in (2, 8):
            cfgs.append({"path": path, "T": 6000, "nK": nK, "nS": nS, "unroll": u})
    for (nK, nS), T in dyn:
        cfgs.append({"path": "dynamax", "T": T, "nK": nK, "nS": nS})
    for (nK, nS), T in simd:
        cfgs.append({"path": "simdkalman", "T": T, "nK": nK, "nS": nS})
    sub, Tsub = fp_sub
    cfgs.append(
        {
            "path": "filterpy",
            "T": Tsub,
            "nK": 64,
            "nS": 4,
            "sub_nodes": sub,
            "min_total": 0.0,
            "max_reps": 1,
        }
    )
    # the same XLA with its (default-on) YNNPACK library fusions switched off
    if quick:
        off = [("auto", 1024, 64), ("shared", 256, 16), ("general", 256, 16), ("dynamax", 64, 4)]
    else:
        off = [
            ("auto", 1024, 64),
            ("shared", 256, 16),
            ("shared", 1024, 64),
            ("general", 64, 4),
            ("general", 256, 16),
            ("dynamax", 64, 4),
            ("dynamax", 256, 4),
        ]
    for path, nK, nS in off:
        cfgs.append({"path": path, "T": 6000, "nK": nK, "nS": nS, "xla": "no-ynn"})
    return cfgs


NO_YNN = "--xla_cpu_experimental_ynn_fusion_type="


def run_worker(cfg: dict, timeout: float = 600) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", json.dumps(cfg)]
    env = dict(os.environ)
    if cfg.get("xla") == "no-ynn":
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + NO_YNN).strip()
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    if p.returncode != 0:
        return {**cfg, "error": (p.stderr or p.stdout)[-2000:]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def fmt_table(rows):
    head = (
        "| path | XLA | nK×nS | nodes | T | unroll | run s | node-steps/s | compile s | run MiB |"
        " first-call MiB | load |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        if "error" in r:
            lines.append(
                f"| {r['path']} | {r.get('xla', 'default')} | {r.get('nK')}×{r.get('nS')}"
                f" | | {r['T']} | | ERROR | | | | | |"
            )
            continue
        grid = f"{r['nK']}×{r['nS']}"
        if r["path"] == "filterpy":
            grid = f"{r['sub_nodes']} of {r['nK']}×{r['nS']}"
        lines.append(
            f"| {r['path']} | {r.get('xla', 'default')} | {grid} | {r['nodes']} | {r['T']} | "
            f"{r.get('unroll', 1)} | "
            f"{r['run_s']:.4g} | {r['node_steps_per_s']:.3g} | {r['compile_s']:.2f} | "
            f"{r['run_mib']:.1f} | {r['first_mib']:.1f} | {r.get('load1', float('nan')):.1f} |"
        )
    return "\n".join(lines)


def rate(rows, path, xla="default", **match):
    vals = [
        r["node_steps_per_s"]
        for r in rows
        if r.get("path") == path
        and "error" not in r
        and r.get("xla", "default") == xla
        and all(r.get(k, 1 if k == "unroll" else None) == v for k, v in match.items())
    ]
    return max(vals) if vals else float("nan")


def summary(rows, check):
    out = []
    best = {p: rate(rows, p, unroll=1) for p in ("auto", "shared", "general")}
    for p in ("dynamax", "simdkalman", "filterpy"):
        best[p] = rate(rows, p)
    out.append(
        "Best node-steps/s per path (unroll=1, default XLA flags): "
        + ", ".join(f"{k} {v:.3g}" for k, v in best.items())
    )
    off = {p: rate(rows, p, xla="no-ynn") for p in ("auto", "shared", "general", "dynamax")}
    out.append(
        "Same, YNN fusions off (T=6000 subset): "
        + ", ".join(f"{k} {v:.3g}" for k, v in off.items())
    )
    r_sd = best["auto"] / best["dynamax"]
    r_sf = best["auto"] / best["filterpy"]
    r_gd = best["general"] / best["dynamax"]
    r_gd_off = off["general"] / off["dynamax"]
    comp = [
        r
        for r in rows
        if r.get("path") == "auto" and r.get("nK") == 360 and r.get("nS") == 16 and "error" not in r
    ]
    ct = comp[0]["compile_s"] if comp else float("nan")
    out.append("")
    out.append("| target | measured | met |\n|---|---|---|")
    out.append(f"| structured ≥ 100× dynamax | {r_sd:.3g}× | {'yes' if r_sd >= 100 else 'NO'} |")
    out.append(
        f"| structured ≥ 10,000× filterpy | {r_sf:.3g}× | {'yes' if r_sf >= 1e4 else 'NO'} |"
    )
    out.append(f"| general ≥ 5× dynamax | {r_gd:.3g}× | {'yes' if r_gd >= 5 else 'NO'} |")
    out.append(
        f"| general ≥ 5× dynamax, both with YNN off | {r_gd_off:.3g}× | "
        f"{'yes' if r_gd_off >= 5 else 'NO'} |"
    )
    out.append(
        f"| compile < 3 s (auto, 360×16, T=30000) | {ct:.2f} s | {'yes' if ct < 3 else 'NO'} |"
    )
    # equal-grid ratios (same nodes, same T, default flags, unroll 1)
    eq = []
    for r in rows:
        if r.get("path") != "dynamax" or "error" in r or r.get("xla", "default") != "default":
            continue
        g = {"nK": r["nK"], "nS": r["nS"], "T": r["T"], "unroll": 1}
        cells = []
        for p in ("auto", "shared", "general", "simdkalman"):
            v = rate(rows, p, **g)
            cells.append("—" if math.isnan(v) else f"{v / r['node_steps_per_s']:.3g}×")
        eq.append(f"| {r['nK']}×{r['nS']} | {r['T']} | " + " | ".join(cells) + " |")
    if eq:
        out.append("")
        out.append("Equal-grid speed-up over dynamax (same nodes and T, default flags):")
        out.append("")
        out.append("| grid | T | auto | shared | general | simdkalman |\n|---|---|---|---|---|---|")
        out.extend(eq)
    # memory vs T (same path and grid, unroll 1)
    mem = []
    for p in ("auto", "shared", "general", "dynamax", "simdkalman"):
        by = {}
        for r in rows:
            if (
                r.get("path") == p
                and "error" not in r
                and r.get("unroll", 1) == 1
                and r.get("xla", "default") == "default"
            ):
                by.setdefault((r["nK"], r["nS"]), {})[r["T"]] = r["run_mib"]
        for g, d in sorted(by.items()):
            if len(d) > 1:
                Ts = sorted(d)
                mem.append(f"{p} {g[0]}×{g[1]}: " + ", ".join(f"T={t}: {d[t]:.1f} MiB" for t in Ts))
    if mem:
        out.append("")
        out.append("Run memory (peak RSS growth during a warm call) vs T:")
        out.extend(f"- {m}" for m in mem)
    if check:
        out.append("")
        out.append(
            f"Agreement (T={check['T']}, grid {check['nK']}×{check['nS']}, per-node log-lik "
            f"scale {check['loglik_scale']:.4g}; reference = general path): general vs "
            f"kalman_filter max |Δ| = {check['general_vs_kalman_filter']:.3g}"
        )
        out.append("")
        out.append("| path | max abs Δ per-node log-lik | Δ log-evidence |\n|---|---|---|")
        for p, d in check["paths"].items():
            dz = "—" if d["dlogZ"] is None else f"{d['dlogZ']:.3g}"
            out.append(f"| {p} | {d['max_abs_dll']:.3g} | {dz} |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="small set (~1-2 min)")
    ap.add_argument("--json", default=None, help="write raw results to this file")
    ap.add_argument("--no-check", action="store_true", help="skip the agreement check")
    ap.add_argument("--paper", action="store_true", help="only the paper's grid vs dynamax")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(json.loads(args.worker))))
        return
    t_start = time.perf_counter()
    import jax  # noqa: F401  (version only)

    import adaptive_jax

    print(
        f"# bank_throughput: jax {jax.__version__}, nproc {os.cpu_count()}, "
        f"{'quick' if args.quick else 'full'} mode, adaptive_jax from "
        f"{os.path.dirname(adaptive_jax.__file__)}, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}",
        flush=True,
    )
    check = None
    if not args.no_check:
        cc = {"path": "check", "T": 2000 if args.quick else 6000, "nK": 16, "nS": 4}
        check = run_worker(cc)
        if "error" in check:
            print("agreement check failed:\n" + check["error"], flush=True)
            check = None
    rows = []
    for cfg in paper_configs() if args.paper else configs(args.quick):
        r = run_worker(cfg, timeout=1500 if args.paper else 600)
        rows.append(r)
        if "error" in r:
            print(f"{cfg}: ERROR\n{r['error']}", flush=True)
        else:
            print(
                f"{cfg['path']:>10} {cfg.get('xla', ''):>6} {r['nK']:>5}×{r['nS']:<3} "
                f"T={r['T']:<6} u={r.get('unroll', 1)} run {r['run_s']:.4g} s  "
                f"{r['node_steps_per_s']:.3g} node-steps/s  compile {r['compile_s']:.2f} s  "
                f"run {r['run_mib']:.1f} MiB  first {r['first_mib']:.1f} MiB"
                + (f"  init {r['init_s']:.3f} s" if "init_s" in r else ""),
                flush=True,
            )
    print()
    print(fmt_table(rows))
    print()
    if args.paper:
        ok = {(r["path"], r["nK"], r["nS"]): r for r in rows if "error" not in r}
        for path, grid in (("auto", (720, 16)), ("general", (256, 16))):
            a, d = ok.get((path, *grid)), ok.get(("dynamax", *grid))
            if a and d:
                print(
                    f"{path} vs dynamax at {grid[0]}×{grid[1]}: {d['run_s'] / a['run_s']:.0f}× "
                    f"(run {a['run_s']:.3g} s vs {d['run_s']:.3g} s; compile "
                    f"{a['compile_s']:.2f} s vs {d['compile_s']:.2f} s)"
                )
    else:
        print(summary(rows, check))
    print(
        f"\ntotal wall time {time.perf_counter() - t_start:.0f} s; load average at the end "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs (load column: max 1-min load average "
        "seen by each worker; above nproc, other processes shared the cores)"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "check": check}, f, indent=1)


if __name__ == "__main__":
    main()
