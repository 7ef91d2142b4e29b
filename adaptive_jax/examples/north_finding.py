"""North finding with a rotating gyro — the paper's example (eq. (9), DESIGN.md §7).

A single-axis gyro rotates in the horizontal plane at the known rate ω. Its output is

    y(t_i) = A cos(ω t_i + K) + d + ξ_i + v_i,        A = Ω_E cos φ,

with K the unknown heading, d a constant bias (prior SD σ_d), ξ the drift and v white noise
(SD σ_v). The drift is either a Wiener process ξ_i = ξ_{i−1} + σ_w w_i (the paper) or a
stationary first-order Gauss–Markov process (SD σ_m, correlation time τ).

The adaptive estimator has two hypotheses about the drift's structure:

- h1 "wiener": θ = [K, σ_w]; K on a circular grid over 360°, σ_w log-spaced over two decades
  around the truth;
- h2 "markov": θ = [K, σ_m, τ]; σ_m and τ log-spaced.

The heading enters only χ, linearly in the regressors [cos ωt, −sin ωt], so the bank takes the
regression fast path: one Riccati recursion per σ_w (or (σ_m, τ)) node, any number of headings.

Units: signals in deg/s, times in s, angles in radians inside the library (degrees in reports).
Baselines: least squares on [cos ωt, sin ωt, 1] and on [cos ωt, sin ωt, 1, t]; the accuracy
bound is the exact Cramér–Rao bound for the true model (Fisher information from the Kalman
innovations of ∂χ/∂K, averaged over headings).

Default Gauss–Markov truth: σ_m = 0.003 deg/s, τ = 1 s. Its short-term increments
(σ_m √(2Δt/τ) ≈ 4e-4 deg/s per sample) are of the order of the Wiener drift's, so the two
structures look alike over a fraction of a second, but the Markov spectrum is flat below
1/(2πτ) ≈ 0.16 Hz while the Wiener spectrum keeps rising as 1/f²: a 300 s record holds about
2·0.16·300 ≈ 100 independent low-frequency components that tell them apart. h2's grids are
σ_m ∈ [3e-4, 3e-2] deg/s and τ ∈ [0.1, 10] s (11 log-spaced nodes each, so the default truth
is the centre node; the (σ_m, τ) posterior collapses onto one node within seconds, and a truth
between nodes of this coarse grid makes the computed heading SD about 20 % conservative —
measured — which grid refinement (`NorthFinding(refine=True)`) removes; early in the record
the model average over the hypotheses stays conservative for another reason, the mixture with
the Wiener hypothesis, see benchmarks/README.md): τ stops at 10 s, far
below the record length, so h2 cannot mimic a Wiener drift (a Gauss–Markov process with τ much
longer than the record is a random walk) and a Wiener truth is decided as well. The heading
grid has 180 nodes (2°), several nodes per posterior SD even at the end of the record.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from .. import _models as md
from .._bank import run_bank, shared_estimates
from .._filter import kalman_filter, simulate

__all__ = [
    "NorthFinding",
    "heading_bound",
    "refine_options",
    "run_study",
    "simulate",
    "summarise",
]
from .._grid import Hypothesis, circular_axis, log_axis
from ..baselines import running_lsq

EARTH_RATE_DEG_H = 15.041


@dataclasses.dataclass(frozen=True)
class NorthFinding:
    """Settings of the north-finding problem (defaults: the paper's, DESIGN.md §7)."""

    duration_s: float = 300.0
    dt_s: float = 0.01
    omega_deg_s: float = 36.0
    latitude_deg: float = 60.0
    sigma_v: float = 0.002  # white noise SD, deg/s
    bias_sd: float = 0.03  # prior SD of the bias, deg/s
    sigma_w: float = 1e-4  # Wiener drift increment SD per sample, deg/s
    drift: Literal["wiener", "markov"] = "wiener"
    markov_sigma: float = 0.003  # stationary SD of the Gauss–Markov drift, deg/s
    markov_tau_s: float = 1.0
    hypotheses: Literal["both", "wiener"] = "both"
    n_heading: int = 180
    n_sigma_w: int = 24
    sigma_w_range: tuple = (1e-5, 1e-3)
    n_markov_sigma: int = 11
    markov_sigma_range: tuple = (3e-4, 3e-2)
    n_markov_tau: int = 11
    markov_tau_range: tuple = (0.1, 10.0)
    save_every_s: float = 1.0
    # grid refinement of the covariance axes on each record (σ_w; σ_m, τ), heading untouched
    refine: bool = False
    refine_width: float = 8.0  # half-width of the refined regular grids, in Laplace SDs

    def __post_init__(self):
        for name in ("duration_s", "dt_s", "sigma_v", "bias_sd", "markov_tau_s", "save_every_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        for name in ("sigma_w", "markov_sigma"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if not -90 < self.latitude_deg < 90:
            raise ValueError(f"latitude_deg must be in (-90, 90), got {self.latitude_deg}")
        if self.drift not in ("wiener", "markov"):
            raise ValueError(f"drift must be 'wiener' or 'markov', got {self.drift!r}")
        if self.hypotheses not in ("both", "wiener"):
            raise ValueError(f"hypotheses must be 'both' or 'wiener', got {self.hypotheses!r}")
        if self.num_steps < 2:
            raise ValueError("duration_s must cover at least two samples")
        if self.save_stride < 1:
            raise ValueError("save_every_s must be at least one sample")
        if not (math.isfinite(self.refine_width) and self.refine_width > 0):
            raise ValueError(f"refine_width must be finite and > 0, got {self.refine_width}")

    # derived quantities -----------------------------------------------------------------
    @property
    def amplitude(self) -> float:
        """A = Ω_E cos φ in deg/s."""
        return EARTH_RATE_DEG_H / 3600.0 * math.cos(math.radians(self.latitude_deg))

    @property
    def omega(self) -> float:
        """Rotation rate in rad/s."""
        return math.radians(self.omega_deg_s)

    @property
    def num_steps(self) -> int:
        return int(round(self.duration_s / self.dt_s))

    @property
    def save_stride(self) -> int:
        return int(round(self.save_every_s / self.dt_s))

    def times(self):
        return jnp.arange(1, self.num_steps + 1) * self.dt_s

    @property
    def hypothesis_names(self) -> tuple[str, ...]:
        return ("wiener", "markov") if self.hypotheses == "both" else ("wiener",)

    @property
    def true_index(self) -> int | None:
        """Index of the true drift structure among the hypotheses (None if not among them)."""
        names = self.hypothesis_names
        return names.index(self.drift) if self.drift in names else None

    # models -----------------------------------------------------------------------------
    def _signal(self, heading):
        return md.Harmonic(self.amplitude, self.omega, heading) + md.RandomConstant(self.bias_sd)

    def truth_model(self) -> md.AbstractModel:
        """The true model, heading as `Param("K")`; state [d, ξ]."""
        drift = (
            md.RandomWalk(self.sigma_w)
            if self.drift == "wiener"
            else md.GaussMarkov(self.markov_sigma, self.markov_tau_s)
        )
        return self._signal(md.Param("K")) + drift + md.WhiteNoise(self.sigma_v)

    def hypotheses_list(self) -> list[Hypothesis]:
        """h1 Wiener drift θ = [K, σ_w]; h2 Gauss–Markov drift θ = [K, σ_m, τ]."""
        K = circular_axis(self.n_heading)
        h1 = Hypothesis(
            self._signal(md.Param("K"))
            + md.RandomWalk(md.Param("sigma_w"))
            + md.WhiteNoise(self.sigma_v),
            {"K": K, "sigma_w": log_axis(*self.sigma_w_range, self.n_sigma_w)},
            name="wiener",
        )
        if self.hypotheses == "wiener":
            return [h1]
        h2 = Hypothesis(
            self._signal(md.Param("K"))
            + md.GaussMarkov(md.Param("markov_sigma"), md.Param("markov_tau"))
            + md.WhiteNoise(self.sigma_v),
            {
                "K": K,
                "markov_sigma": log_axis(*self.markov_sigma_range, self.n_markov_sigma),
                "markov_tau": log_axis(*self.markov_tau_range, self.n_markov_tau),
            },
            name="markov",
        )
        return [h1, h2]

    def check_grid(self) -> list[str]:
        """Warnings for true parameters outside the matching hypothesis' grid."""
        out = []
        if self.drift == "wiener":
            lo, hi = self.sigma_w_range
            if not lo <= self.sigma_w <= hi:
                out.append(f"true sigma_w {self.sigma_w} is outside the grid [{lo}, {hi}]")
        elif self.hypotheses == "both":
            for v, (lo, hi), n in (
                (self.markov_sigma, self.markov_sigma_range, "markov_sigma"),
                (self.markov_tau_s, self.markov_tau_range, "markov_tau"),
            ):
                if not lo <= v <= hi:
                    out.append(f"true {n} {v} is outside the grid [{lo}, {hi}]")
        return out


def wrap_deg(a):
    """Wrap angles in degrees to (−180, 180]."""
    return 180.0 - jnp.mod(180.0 - a, 360.0)


def heading_bound(cfg: NorthFinding, n_headings: int = 8):
    """Exact Cramér–Rao bound (SD, radians) on K from measurements 1..i, for the true model.

    y ~ N(μ(K), Σ) with Σ independent of K, so J_i = Σ_{j≤i} (∂e_j/∂K)ᵀ Λ_j⁻¹ (∂e_j/∂K) with e
    the Kalman innovations of the true model (∂e/∂K does not depend on the data). Averaged over
    `n_headings` headings in [0, π) in the variance, like `baselines.heading_bound`.
    """
    model = cfg.truth_model()
    ts = cfg.times()
    zeros = jnp.zeros_like(ts)

    # Λ does not depend on K (it enters χ only): one filter gives it for every heading
    lam = kalman_filter(model, {"K": jnp.zeros(())}, zeros, ts).innovation_covariances[:, 0, 0]

    def info(K):
        def innov(k):
            return kalman_filter(model, {"K": k}, zeros, ts).innovations[:, 0]

        return jnp.cumsum(jax.jacfwd(innov)(K) ** 2 / lam)

    Ks = jnp.arange(n_headings) * (math.pi / n_headings)
    J = jax.vmap(info)(Ks)
    return jnp.sqrt(jnp.mean(1.0 / J, axis=0))


def simulate_run(cfg: NorthFinding, key):
    """One realisation: true heading (uniform), states [d, ξ] (T, 2), measurements (T,)."""
    k_head, k_sim = jax.random.split(key)
    K = jax.random.uniform(k_head, (), minval=-math.pi, maxval=math.pi, dtype=cfg_dtype())
    xs, ys = simulate(cfg.truth_model(), {"K": K}, k_sim, cfg.times().astype(cfg_dtype()))
    return K, xs, ys[:, 0]


def cfg_dtype():
    return jnp.result_type(float)


def refine_options(cfg: NorthFinding) -> dict:
    """`run_bank(..., refine=...)` options of the job: per hypothesis as many refined nodes
    per covariance axis as the coarse grid has (so the fallback onto the coarse grid needs no
    padding and the refined bank costs what the fixed one does), on a regular grid over
    ±`refine_width` Laplace SDs of the whole record's posterior. Regular rather than
    Gauss–Hermite: the posterior at the early saved steps is wider than the record's, and a
    regular grid ±8 SDs wide still holds it (σ_w: 0.7 SD spacing; σ_m, τ: 1.6 SD) where 7
    Gauss–Hermite nodes reach ±3.8 SDs only. One optimiser start (`max_starts=1`): extra starts
    would run in every record under `vmap`; the number of coarse maxima is still reported."""
    return dict(
        num_nodes={
            "sigma_w": cfg.n_sigma_w,
            "markov_sigma": cfg.n_markov_sigma,
            "markov_tau": cfg.n_markov_tau,
        },
        rule="regular",
        width=cfg.refine_width,
        max_starts=1,
    )


def estimate_run(cfg: NorthFinding, K, ys, observed=True):
    """Adaptive bank and both LSQ baselines on one record; values at the saved steps.

    Heading (deg, no oracle): `error_deg` / `sd_deg` the model average over the hypotheses
    (`adaptive_jax.shared_estimates`: K is on both grids), `map_error_deg` / `map_sd_deg` the
    estimate of the most probable hypothesis at each saved step (the paper's rule), and
    `true_hyp_error_deg` / `true_hyp_sd_deg` the true hypothesis' (an oracle: it needs the
    truth, kept for comparison). σ_w (and σ_m, τ with both hypotheses): the posterior under
    its own hypothesis. With `cfg.refine`, the bank runs on grids refined on the record
    (`refine_result_<hypothesis>`: its `RefineResult` code, 0 = refined).

    `observed` (as in `run_bank`): True declares the record complete (a simulated one), which
    lets a vmapped batch of records share everything that does not depend on the data; None
    reads missing measurements from ys' NaNs.
    """
    ts = cfg.times().astype(ys.dtype)
    with jax.ensure_compile_time_eval():  # the grids are configuration, even inside a trace
        hyps = cfg.hypotheses_list()
    res = run_bank(
        hyps, ys, ts, save_every=cfg.save_stride, observed=observed,
        refine=refine_options(cfg) if cfg.refine else None,
    )  # fmt: skip
    idx = res.saved_steps
    k = cfg.true_index if cfg.true_index is not None else 0
    shared = shared_estimates(res, params=("K",))
    deg = 180.0 / math.pi
    lsq = running_lsq(ys, ts, cfg.omega, observed=observed, at=idx)
    lsq_t = running_lsq(ys, ts, cfg.omega, trend=True, observed=observed, at=idx)
    out = dict(
        error_deg=wrap_deg((shared.average_theta_mean["K"] - K) * deg),
        sd_deg=shared.average_theta_sd["K"] * deg,
        map_error_deg=wrap_deg((shared.best_theta_mean["K"] - K) * deg),
        map_sd_deg=shared.best_theta_sd["K"] * deg,
        true_hyp_error_deg=wrap_deg((res.theta_mean[k]["K"] - K) * deg),
        true_hyp_sd_deg=res.theta_sd[k]["K"] * deg,
        lsq_error_deg=wrap_deg((lsq.heading - K) * deg),
        lsq_trend_error_deg=wrap_deg((lsq_t.heading - K) * deg),
        lsq_sd_deg=lsq.heading_sd * deg,
        lsq_trend_sd_deg=lsq_t.heading_sd * deg,
        sigma_w_mean=res.theta_mean[0]["sigma_w"],
        sigma_w_sd=res.theta_sd[0]["sigma_w"],
        probabilities=res.probabilities,
        log_evidence=res.log_evidence,
        decision=res.decision,
        decision_step=res.decision_step,
    )
    if cfg.hypotheses == "both":
        for n in ("markov_sigma", "markov_tau"):
            out[f"{n}_mean"] = res.theta_mean[1][n]
            out[f"{n}_sd"] = res.theta_sd[1][n]
    if cfg.refine:  # scalars per run (a study keeps them among its per-run final values)
        ref = res.refinement[0]
        for n in cfg.hypothesis_names:
            out[f"refine_result_{n}"] = ref[n].result._value
    return out


def saved_times(cfg: NorthFinding) -> np.ndarray:
    """Times (s) of the saved steps."""
    stride = cfg.save_stride
    T = cfg.num_steps
    idx = np.arange(stride - 1, T, stride)
    if T % stride:
        idx = np.append(idx, T - 1)
    return (idx + 1) * cfg.dt_s


def one_realisation(cfg: NorthFinding, key):
    """One run's record for the figure: times, measurements, the error-free signal
    A cos(ωt + K), the bias plus drift d + ξ, and the true heading."""
    K, xs, ys = simulate_run(cfg, key)
    ts = cfg.times()
    signal = cfg.amplitude * jnp.cos(cfg.omega * ts + K)
    return (
        np.asarray(ts),
        np.asarray(ys),
        np.asarray(signal),
        np.asarray(xs[:, 0] + xs[:, 1]),
        float(K),
    )


def run_study(cfg: NorthFinding, runs: int, seed: int = 0, *, batch: int = 8, progress=None):
    """Monte Carlo over `runs` realisations (run r uses fold_in(PRNGKey(seed), r)).

    Returns a dict of numpy arrays with a leading run axis. `progress(done, total)` is called
    after each batch of runs. Runs through `adaptive_jax.monte_carlo` (batches of `batch` runs
    sharded over the local devices); for large studies use `north_finding_mc.study` with an
    output folder instead, which keeps only per-run final values in memory.
    """
    from .north_finding_mc import study  # the Monte Carlo engine, in memory

    res = study(
        cfg,
        runs,
        seed,
        bound=False,
        chunk=batch,
        progress=progress if progress is not None else False,
        keep_runs=True,
    )
    return res.per_run


def _code_counts(runs: dict, names) -> dict:
    """{hypothesis: {RefineResult name: number of runs}} from the per-run codes
    `refine_result_<hypothesis>` (R,)."""
    from ..refine import result_codes

    by_code = {v: k for k, v in result_codes().items()}
    out = {}
    for n in names:
        vals, counts = np.unique(np.asarray(runs[f"refine_result_{n}"]), return_counts=True)
        out[n] = {
            by_code.get(int(v), str(int(v))): int(c) for v, c in zip(vals, counts, strict=True)
        }
    return out


def summarise(cfg: NorthFinding, runs: dict, bound_rad=None) -> dict:
    """Accuracy curves over runs at the saved steps (units in the key names)."""
    t = saved_times(cfg)
    idx = np.round(t / cfg.dt_s).astype(int) - 1
    if bound_rad is None:
        bound_rad = heading_bound(cfg)
    bound = np.degrees(np.asarray(bound_rad))[idx]

    def rms(a):
        return np.sqrt(np.nanmean(np.asarray(a, dtype=float) ** 2, axis=0))

    out = {
        "time_s": t,
        "adaptive_rmse_deg": rms(runs["error_deg"]),
        "adaptive_rms_sd_deg": rms(runs["sd_deg"]),
        "lsq_rmse_deg": rms(runs["lsq_error_deg"]),
        "lsq_trend_rmse_deg": rms(runs["lsq_trend_error_deg"]),
        "lsq_rms_formal_sd_deg": rms(runs["lsq_sd_deg"]),
        "bound_deg": bound,
        "sigma_w_posterior_mean": np.mean(runs["sigma_w_mean"], axis=0),
        "adaptive_max_abs_error_deg": np.max(np.abs(runs["error_deg"]), axis=0),
        "most_probable_rmse_deg": rms(runs["map_error_deg"]),
        "most_probable_rms_sd_deg": rms(runs["map_sd_deg"]),
        "true_hypothesis_rmse_deg": rms(runs["true_hyp_error_deg"]),
        "true_hypothesis_rms_sd_deg": rms(runs["true_hyp_sd_deg"]),
    }
    if cfg.drift == "wiener":
        err = np.asarray(runs["sigma_w_mean"], dtype=float) - cfg.sigma_w
        out["sigma_w_rmse"] = rms(err)
        out["sigma_w_rms_sd"] = rms(runs["sigma_w_sd"])
    if cfg.refine:
        out["refine_result_counts"] = _code_counts(runs, cfg.hypothesis_names)
    k = cfg.true_index
    if k is not None:
        out["true_hypothesis_probability_mean"] = np.mean(runs["probabilities"][:, :, k], 0)
        decided = (runs["decision"][:, None] == k) & (
            (runs["decision_step"][:, None] >= 0) & (runs["decision_step"][:, None] <= idx)
        )
        out["decided_true_fraction"] = np.mean(decided, axis=0)
    return out
