"""North finding as a Monte Carlo study (`adaptive_jax.monte_carlo`, docs/montecarlo.md).

One run = `north_finding.simulate_run` (uniform random true heading) + `estimate_run` (the
adaptive bank and both LSQ baselines) at a `NorthFinding` config. Quantities:

- adaptive: heading error (wrapped to (−180, 180] deg) and computed SD of the model average over
  the hypotheses (no oracle); adaptive_most_probable: the most probable hypothesis' estimate at
  each saved step (the paper's rule); adaptive_true_hypothesis: the true hypothesis' estimate
  (an oracle: it needs the truth; for comparison only);
- lsq, lsq_trend: least squares on [cos, sin, 1] and [cos, sin, 1, t], errors and formal SDs;
- sigma_w (Wiener truth only): posterior mean of σ_w − true σ_w and its posterior SD, deg/s;
  markov_sigma, markov_tau (Gauss–Markov truth, both hypotheses): alike under h2;
- with `baselines=True` only: sage_husa, cov_matching, vb_akf, the adaptive-KF baselines,
  and kf_x0.1, kf_x10, the Kalman filter tuned to σ_w × 0.1 and × 10 (`estimate_run_all`),
  heading errors and computed SDs. Off by default: the default study (both hypotheses, both
  LSQ, the bound) does not need them, and they cost more per run than the bank and its
  batch-shared work together (five more filters per run, none of them shared across runs).

With `cfg.refine` every run refines its own grids (`north_finding.refine_options`) inside the
compiled batch; each run stores its `RefineResult` code per hypothesis as
`refine_result_<hypothesis>`, and `refine_counts(result)` counts them over the study's runs.

The exact Cramér–Rao bound of the heading (`heading_bound`, deg, at the saved steps) is stored
in study.json as extra["bounds"]["adaptive"] when the study is created, and the exact RMSE of
the linear estimators (LSQ, LSQ with trend, KF tuned to σ_w × 0.1 and × 10; `exact_accuracy`)
as extra["exact_rmse"].
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from ..montecarlo import Metrics, Quantity, monte_carlo
from . import north_finding as nf


def run_fn(cfg: nf.NorthFinding, observed=True, baselines: bool = False):
    """key -> per-run outputs of `estimate_run` (`estimate_run_all` with `baselines`), plus
    heading_true (rad) and sigma_w_error.

    The simulated records are complete (`observed=True`): a vmapped chunk of runs computes
    the bank's covariance side, the regressor recursions and the LSQ Gram sums once for the
    chunk. `observed=None` gives the per-run path (for comparison; same results)."""
    estimate = nf.estimate_run_all if baselines else nf.estimate_run

    def one(key):
        K, _, ys = nf.simulate_run(cfg, key)
        out = estimate(cfg, K, ys, observed=observed)
        out["heading_true"] = K
        return with_parameter_errors(cfg, out)

    return one


def with_parameter_errors(cfg: nf.NorthFinding, out: dict) -> dict:
    """`out` (the job's per-run outputs) with the true hypothesis' drift-parameter errors:
    sigma_w_error under a Wiener truth, markov_sigma_error and markov_tau_error under a
    Gauss–Markov truth when its hypothesis is in the bank."""
    if cfg.drift == "wiener":
        out["sigma_w_error"] = out["sigma_w_mean"] - cfg.sigma_w
    elif cfg.hypotheses == "both":
        out["markov_sigma_error"] = out["markov_sigma_mean"] - cfg.markov_sigma
        out["markov_tau_error"] = out["markov_tau_mean"] - cfg.markov_tau_s
    return out


def saved_steps(cfg: nf.NorthFinding) -> np.ndarray:
    """0-based step indices of the saved steps."""
    return np.round(nf.saved_times(cfg) / cfg.dt_s).astype(int) - 1


def metrics(cfg: nf.NorthFinding, baselines: bool = False) -> Metrics:
    """The study's quantities (those `run_fn(cfg, baselines=baselines)` outputs)."""
    q = {
        "adaptive": Quantity("error_deg", "sd_deg", "deg"),
        "adaptive_most_probable": Quantity("map_error_deg", "map_sd_deg", "deg"),
        "adaptive_true_hypothesis": Quantity("true_hyp_error_deg", "true_hyp_sd_deg", "deg"),
        "lsq": Quantity("lsq_error_deg", "lsq_sd_deg", "deg"),
        "lsq_trend": Quantity("lsq_trend_error_deg", "lsq_trend_sd_deg", "deg"),
    }
    if cfg.drift == "wiener":
        q["sigma_w"] = Quantity("sigma_w_error", "sigma_w_sd", "deg/s")
    elif cfg.hypotheses == "both":
        q["markov_sigma"] = Quantity("markov_sigma_error", "markov_sigma_sd", "deg/s")
        q["markov_tau"] = Quantity("markov_tau_error", "markov_tau_sd", "s")
    # the adaptive-KF baselines and the mistuned KFs (`estimate_run_all`)
    for name in (
        (*nf.ADAPTIVE_KF, *(f"kf_x{f:g}" for f in nf.EXACT_KF_FACTORS)) if baselines else ()
    ):
        q[name] = Quantity(f"{name}_error_deg", f"{name}_sd_deg", "deg")
    return Metrics(
        quantities=q,
        probabilities="probabilities",
        decision="decision",
        decision_step="decision_step",
        hypotheses=cfg.hypothesis_names,
        true_hypothesis=cfg.true_index,
        saved_steps=tuple(saved_steps(cfg).tolist()),
        dt=cfg.dt_s,
    )


def settings(cfg: nf.NorthFinding, seed: int, baselines: bool = False) -> dict:
    out = {"problem": "north-finding", "config": dataclasses.asdict(cfg), "seed": int(seed)}
    if baselines:  # only then: the default study's hash stays what it was
        out["baselines"] = True
    return out


def bound_extra(cfg: nf.NorthFinding) -> dict:
    b = np.degrees(np.asarray(nf.heading_bound(cfg)))[saved_steps(cfg)]
    bounds = {n: b.tolist() for n in ("adaptive", "adaptive_most_probable")}
    return {"bounds": bounds, "bound_label": "Cramér–Rao bound"}


def refine_counts(result, cfg: nf.NorthFinding) -> dict:
    """{hypothesis: {RefineResult name: runs}} over a refined study's runs (from the per-run
    final values), or {} for a fixed-grid study."""
    if not cfg.refine:
        return {}
    return nf.code_counts(result.final, cfg.hypothesis_names)


def exact_extra(cfg: nf.NorthFinding) -> dict:
    """Exact heading RMSE (deg, saved steps) of the linear estimators (`exact_accuracy`)."""
    return {"exact_rmse": {k: np.asarray(v).tolist() for k, v in nf.exact_accuracy(cfg).items()}}


def study(
    cfg: nf.NorthFinding,
    runs: int,
    seed: int = 0,
    *,
    bound: bool = True,
    baselines: bool = False,
    **kwargs,
):
    """`monte_carlo` of the north-finding problem; kwargs go to `monte_carlo` (chunk, out,
    resume, progress, devices, keep_runs, on_chunk). Run r uses fold_in(PRNGKey(seed), r).
    `baselines`: also the adaptive-KF baselines and the mistuned KFs in every run."""
    return monte_carlo(
        run_fn(cfg, baselines=baselines),
        runs,
        jax.random.PRNGKey(seed),
        metrics=metrics(cfg, baselines=baselines),
        settings=settings(cfg, seed, baselines=baselines),
        extra=(lambda: {**bound_extra(cfg), **exact_extra(cfg)}) if bound else None,
        **kwargs,
    )


def run_study(
    cfg: nf.NorthFinding,
    runs: int,
    seed: int = 0,
    *,
    batch: int = 8,
    progress=None,
    baselines: bool = True,
):
    """Monte Carlo over `runs` realisations (run r uses fold_in(PRNGKey(seed), r)).

    The job's study: with `baselines` (the default) every run also carries the adaptive-KF
    baselines and the Kalman filters tuned to σ_w × 0.1 and × 10, so that the job's table and
    figure show every estimator side by side (the large study, `study`, leaves
    them out unless asked, for speed).

    Returns a dict of numpy arrays with a leading run axis. `progress(done, total)` is called
    after each batch of runs. Runs through `adaptive_jax.monte_carlo` (batches of `batch` runs
    sharded over the local devices); for large studies use `study` with an
    output folder instead, which keeps only per-run final values in memory.
    """
    res = study(
        cfg,
        runs,
        seed,
        bound=False,
        chunk=batch,
        progress=progress if progress is not None else False,
        keep_runs=True,
        baselines=baselines,
    )
    return res.per_run
