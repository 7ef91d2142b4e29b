"""Fixed grids against refined grids (adaptive_jax.refine), DESIGN.md §5.

Two problems, Monte Carlo over records simulated at a fixed truth:

- "north": the north-finding Wiener hypothesis (examples.north_finding.NorthFinding,
  hypotheses="wiener"); the σ_w axis is fixed (log-spaced over sigma_w_range, log-uniform prior)
  or refined from a 5-node coarse grid; the heading axis (a mean axis) is untouched;
- "gm": Gauss–Markov (σ, τ) + white noise; both axes fixed (n × n) or refined (n × n rotated
  Gauss–Hermite nodes) from a 5 × 5 coarse grid.

Per grid: RMSE of the posterior mean θ̂ (relative to the truth), RMS of the reported posterior SD,
their ratio (calibration), RMSE of the filtered state x̂ at the end (RMS over its components;
north finding also the heading K, in degrees), RMS log-evidence error against a very fine fixed
grid, and warm wall
time per record (refined: `refine` — coarse posterior, optimisation, Laplace grid — plus the
bank pass on the refined grid; compile excluded by timing runs after the first). Refined rows
use the default solver (`LatticeNewton`); "refined-bfgs" rows use optimistix BFGS on
forward-mode gradients with the autodiff Hessian, for comparison.

    python benchmarks/grid_vs_refinement.py [--runs 20] [--problems north gm] [--png PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import adaptive_jax as aj  # noqa: E402
from adaptive_jax.examples.north_finding import NorthFinding  # noqa: E402
from adaptive_jax.refine import refine  # noqa: E402


def log_uniform(names_ranges):
    log_norm = sum(math.log(math.log(hi / lo)) for lo, hi in names_ranges.values())

    def prior(th):
        lp = -log_norm
        ok = True
        for k, (lo, hi) in names_ranges.items():
            lp = lp - jnp.log(th[k])
            ok = ok & (th[k] >= lo) & (th[k] <= hi)
        return jnp.where(ok, lp, -jnp.inf)

    return prior


def log_midpoints(lo, hi, num):
    du = math.log(hi / lo) / num
    return np.exp(math.log(lo) + (np.arange(num) + 0.5) * du)


def timed(fn):
    t = time.perf_counter()
    out = fn()
    jax.block_until_ready(jax.tree.leaves(out))
    return out, time.perf_counter() - t


def evaluate(problem, runs, fixed_sizes, refined_sizes, fine_size):
    """Per method: dict of arrays over runs (errors, sds, log-evidence, times)."""
    names = problem["names"]
    truth = problem["truth"]
    prior = problem["prior"]
    out = {}

    def record(key, r, logz_ref, wall, run, truth_x):
        d = out.setdefault(key, {"err": [], "sd": [], "dz": [], "time": [], "x": [], "k": []})
        # the filtered state at the end against the simulated one (RMS over its components)
        dx = np.asarray(r.x_mean[0][-1]) - truth_x["x"]
        d["x"].append(float(np.sqrt(np.mean(dx**2))))
        if truth_x.get("K") is not None:  # the heading (a mean axis), wrapped, in degrees
            dk = float(r.theta_mean[0]["K"][-1]) - truth_x["K"]
            d["k"].append(math.degrees((dk + math.pi) % (2 * math.pi) - math.pi))
        d["err"].append([float(r.theta_mean[0][k][-1]) / truth[k] - 1 for k in names])
        d["sd"].append([float(r.theta_sd[0][k][-1]) / truth[k] for k in names])
        d["dz"].append(float(r.log_evidence[-1, 0]) - logz_ref)
        if run > 0:  # the first run compiles
            d["time"].append(wall)

    for run in range(runs):
        ys, ts, truth_x = problem["simulate"](run)
        T = len(ts)
        fine = problem["hyp"](problem["fixed_axes"](fine_size))
        rf = aj.run_bank([fine], ys, ts, save_every=T)
        logz_ref = float(rf.log_evidence[-1, 0])
        for n in fixed_sizes:
            h = problem["hyp"](problem["fixed_axes"](n))
            r, wall = timed(lambda h=h, ys=ys, ts=ts, T=T: aj.run_bank([h], ys, ts, save_every=T))
            record(("fixed", n), r, logz_ref, wall, run, truth_x)
        coarse = problem["hyp"](problem["fixed_axes"](5))
        methods = [("refined", n, None) for n in refined_sizes]
        methods.append(("refined-bfgs", refined_sizes[0], optx.BFGS(rtol=1e-5, atol=1e-5)))
        for kind, n, solver in methods:

            def go(n=n, coarse=coarse, ys=ys, ts=ts, T=T, solver=solver):
                hyps, rep = refine([coarse], ys, ts, num_nodes=n, priors=[prior], solver=solver)
                return aj.run_bank(hyps, ys, ts, save_every=T), rep

            (r, rep), wall = timed(go)
            if not rep.all_refined:
                print(f"  run {run} {kind} {n}: {rep}")
            record((kind, n), r, logz_ref, wall, run, truth_x)
        print(f"  run {run + 1}/{runs} done", flush=True)
    rows = []
    for (kind, n), d in out.items():
        err, sd = np.array(d["err"]), np.array(d["sd"])
        rmse = np.sqrt(np.mean(err**2, 0))
        rsd = np.sqrt(np.mean(sd**2, 0))
        nodes = n ** len(names) if problem["per_axis"] else n
        rows.append(
            dict(
                kind=kind,
                n=n,
                nodes=int(nodes),
                rmse={k: float(v) for k, v in zip(names, rmse, strict=True)},
                rms_sd={k: float(v) for k, v in zip(names, rsd, strict=True)},
                ratio={k: float(v) for k, v in zip(names, rmse / rsd, strict=True)},
                dz_rms=float(np.sqrt(np.mean(np.square(d["dz"])))),
                x_rmse=float(np.sqrt(np.mean(np.square(d["x"])))),
                k_rmse_deg=float(np.sqrt(np.mean(np.square(d["k"])))) if d["k"] else None,
                time_s=float(np.median(d["time"])) if d["time"] else float("nan"),
            )
        )
    return rows


def north_problem(duration_s):
    cfg = NorthFinding(duration_s=duration_s, hypotheses="wiener", n_heading=90)
    lo, hi = cfg.sigma_w_range
    prior_sw = log_uniform({"sigma_w": (lo, hi)})

    def prior(th):
        return prior_sw(th) - math.log(2 * math.pi)

    model = cfg.hypotheses_list()[0].model
    K = aj.circular_axis(cfg.n_heading)
    truth_model = cfg.truth_model()
    ts = cfg.times()

    def simulate(run):
        key = jax.random.PRNGKey(run)
        k1, k2 = jax.random.split(key)
        Ktrue = jax.random.uniform(k1, (), minval=-math.pi, maxval=math.pi)
        xs, ys = aj.simulate(truth_model, {"K": Ktrue}, k2, ts)
        return ys[:, 0], ts, {"x": np.asarray(xs[-1]), "K": float(Ktrue)}

    return dict(
        names=["sigma_w"],
        truth={"sigma_w": cfg.sigma_w},
        prior=prior,
        per_axis=False,
        hyp=lambda axes: aj.Hypothesis(model, {"K": K, **axes}, prior=prior, name="wiener"),
        fixed_axes=lambda n: {"sigma_w": log_midpoints(lo, hi, n)},
        simulate=simulate,
        label=f"north finding σ_w ({cfg.num_steps} samples, {cfg.n_heading} headings)",
    )


def gm_problem(T):
    s, tau, sv = 0.8, 4.0, 0.3
    ranges = {"s": (0.05, 5.0), "tau": (0.3, 30.0)}
    prior = log_uniform(ranges)
    model = aj.GaussMarkov(aj.Param("s"), aj.Param("tau")) + aj.WhiteNoise(sv)
    ts = jnp.arange(T, dtype=float)

    def simulate(run):
        xs, ys = aj.simulate(model, {"s": s, "tau": tau}, jax.random.PRNGKey(1000 + run), ts)
        return ys[:, 0], ts, {"x": np.asarray(xs[-1])}

    return dict(
        names=["s", "tau"],
        truth={"s": s, "tau": tau},
        prior=prior,
        per_axis=True,
        hyp=lambda axes: aj.Hypothesis(model, axes, prior=prior, name="gm"),
        fixed_axes=lambda n: {k: log_midpoints(*ranges[k], n) for k in ranges},
        simulate=simulate,
        label=f"Gauss–Markov (σ, τ) + white noise ({T} samples)",
    )


def table(rows, names):
    head = "| grid | n | nodes | " + " | ".join(
        f"RMSE {k} (rel) | RMS SD {k} | RMSE/RMS SD {k}" for k in names
    )
    heading = rows[0]["k_rmse_deg"] is not None
    head += " | RMSE x̂ (end)" + (" | RMSE K, deg" if heading else "")
    head += " | RMS log-evidence error | wall s/record |"
    sep = "|" + "---|" * (3 + 3 * len(names) + 3 + heading)
    lines = [head, sep]
    for r in rows:
        cells = [r["kind"], str(r["n"]), str(r["nodes"])]
        for k in names:
            cells += [f"{r['rmse'][k]:.4g}", f"{r['rms_sd'][k]:.4g}", f"{r['ratio'][k]:.3f}"]
        cells += [f"{r['x_rmse']:.4g}"]
        if r["k_rmse_deg"] is not None:
            cells += [f"{r['k_rmse_deg']:.4g}"]
        cells += [f"{r['dz_rms']:.3g}", f"{r['time_s']:.3g}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 4, figsize=(16, 3.6 * len(results)), squeeze=False)
    for row, (label, names, rows) in zip(axes, results, strict=True):
        for kind, style in (("fixed", "o-"), ("refined", "s-"), ("refined-bfgs", "x")):
            rs = [r for r in rows if r["kind"] == kind]
            x = [r["nodes"] for r in rs]
            for k in names:
                row[0].loglog(x, [r["rmse"][k] for r in rs], style, label=f"{kind} {k}")
                row[1].semilogx(x, [r["ratio"][k] for r in rs], style, label=f"{kind} {k}")
            row[2].loglog(x, [max(r["dz_rms"], 1e-12) for r in rs], style, label=kind)
            row[3].loglog(x, [r["time_s"] for r in rs], style, label=kind)
        row[1].axhspan(0.85, 1.15, color="0.9")
        for ax, t in zip(
            row,
            ("RMSE of θ̂ / θ", "RMSE / RMS reported SD", "RMS log-evidence error", "wall s/record"),
            strict=True,
        ):
            ax.set_title(f"{t}\n{label}", fontsize=9)
            ax.set_xlabel("nodes")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--duration", type=float, default=60.0, help="north-finding record, s")
    p.add_argument("--gm-length", type=int, default=500)
    p.add_argument("--png", default="benchmarks/grid_vs_refinement.png")
    p.add_argument("--json", default=None)
    p.add_argument("--problems", nargs="+", choices=("north", "gm"), default=["north", "gm"])
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    results = []
    if "north" in a.problems:
        north = north_problem(a.duration)
        print(north["label"], flush=True)
        rows = evaluate(north, a.runs, [5, 20, 50, 200, 500], [5, 9, 15], fine_size=4000)
        results.append((north["label"], north["names"], rows))
    if "gm" in a.problems:
        gm = gm_problem(a.gm_length)
        print(gm["label"], flush=True)
        rows = evaluate(gm, a.runs, [5, 10, 20, 50], [5, 7], fine_size=150)
        results.append((gm["label"], gm["names"], rows))
    for label, names, rows in results:
        print(f"\n{label}\n{table(rows, names)}")
    if a.png:
        figure(results, a.png)
    if a.json:
        with open(a.json, "w") as f:
            json.dump([{"label": lab, "rows": rows} for lab, _, rows in results], f, indent=1)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
