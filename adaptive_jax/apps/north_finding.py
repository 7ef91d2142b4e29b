"""North finding with a rotating gyro — the paper's example (eq. (9), docs/north_finding.md).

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
the heading SD stays conservative for other reasons, the average over the still-wide
(σ_m, τ) posterior and the mixture with the Wiener hypothesis, see benchmarks/README.md): τ
stops at 10 s, far below the record length, so h2 cannot mimic a Wiener drift (a
Gauss–Markov process with τ much longer than the record is a random walk) and a Wiener truth
is decided as well. The heading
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
from .._filter import kalman_filter, simulate
from ..bank import run_bank, shared_estimates

__all__ = [
    "NorthFinding",
    "heading_bound",
    "refine_options",
    "simulate",
    "summarise",
]
from .._grid import Hypothesis, circular_axis, log_axis
from ..adaptive_kf import covariance_matching, sage_husa, vb_akf
from ..baselines import running_lsq, signal_parameter_bound
from ..error_analysis import HeadingError, KalmanEstimator, LSQEstimator, error_covariance
from ..refinement import (
    CoarseGrid,
    LatticeNewton,
    RefineOptions,
    Regular,
    result_codes,
    run_refined,
)

EARTH_RATE_DEG_H = 15.041


@dataclasses.dataclass(frozen=True)
class NorthFinding:
    """Settings of the north-finding problem (defaults: the paper's, docs/north_finding.md)."""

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
    # an identified sensor's error model as the truth's sensor errors (`sensor_from_identify`):
    # {"structure", "theta" (per sample at 1/dt_s), "flicker_taus", "source"}; None: the drift
    # truth above with white noise sigma_v
    sensor: dict | None = None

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
        w = self.omega_deg_s
        # the rotation per sample as the samples see it: a whole turn (0 included) leaves
        # cos ωt and sin ωt constant, half a turn makes sin ωt vanish (K and −K look alike)
        step = math.remainder(w * self.dt_s, 360.0) if math.isfinite(w) else math.nan
        if not math.isfinite(step) or abs(step) < 1e-9 or abs(abs(step) - 180.0) < 1e-9:
            raise ValueError(
                f"omega_deg_s must be a finite rotation rate whose turn per sample (ω·dt_s) is "
                f"not a multiple of 180°, or the heading is unobservable; got {w} deg/s "
                f"({w * self.dt_s:g}° per sample)"
            )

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
        """The true model, heading as `Param("K")`; state [d, ξ] (with a `sensor`: the bias d
        and the sensor's error states)."""
        if self.sensor is not None:
            return sensor_truth(self, md.Param("K"))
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

    `baselines.signal_parameter_bound` of the truth (K enters χ only, so Σ does not depend on
    it and the Fisher information comes from the Kalman innovations of ∂μ/∂K), averaged over
    `n_headings` headings in [0, π) in the variance, like `baselines.heading_bound`.
    """
    Ks = jnp.arange(n_headings) * (math.pi / n_headings)
    return signal_parameter_bound(cfg.truth_model(), {}, "K", cfg.times(), Ks)


def simulate_run(cfg: NorthFinding, key):
    """One realisation: true heading (uniform), states [d, ξ] (T, 2), measurements (T,)."""
    k_head, k_sim = jax.random.split(key)
    K = jax.random.uniform(k_head, (), minval=-math.pi, maxval=math.pi, dtype=cfg_dtype())
    xs, ys = simulate(cfg.truth_model(), {"K": K}, k_sim, cfg.times().astype(cfg_dtype()))
    return K, xs, ys[:, 0]


def cfg_dtype():
    return jnp.result_type(float)


def refine_options(cfg: NorthFinding) -> RefineOptions:
    """`run_refined` options of the job: per hypothesis as many refined nodes per covariance
    axis as the coarse grid has (so the fallback onto the coarse grid needs no padding and the
    refined bank costs what the fixed one does). Of an axis' n nodes, n − 2⌊n/6⌋ lie on a
    regular grid over ±`refine_width` Laplace SDs of the whole record's posterior (σ_w: 16
    nodes, 1.07 SD spacing) and ⌊n/6⌋ cells on each side, their widths growing geometrically,
    reach out to the coarse grid's range (`Regular.outer_nodes`): the posterior at the early
    saved steps is much wider than the record's, and without them it would be cut to the final
    Laplace region (σ_w SD too small, log-evidence off by tenths of a nat before ~15 s).
    Regular rather than Gauss–Hermite: the cells of both parts tile one range. One optimiser
    start (`max_starts=1`): extra starts would run in every record under `vmap`; the number of
    coarse maxima is still reported.

    The solver starts from the coarse posterior's own quadratic fit (`coarse_start`) and
    accepts a Newton step below half a posterior SD from a lattice of ±1 SD
    (`LatticeNewton(fine=0.5, atol=0.5)`, `newton_tol=0.5`): usually one lattice pass
    instead of three. Each pass is a scan over the whole record, so the refined job costs the
    coarse pass, one lattice pass and the refined bank's pass. Looser than the defaults on
    purpose: the Laplace fit only places the refined nodes, which span ±`refine_width` SDs
    (plus the outer cells), and the posterior moments come from the bank on those nodes, so a
    mode off by a few hundredths of an SD changes nothing the job reports. A best coarse node
    on its grid's edge goes straight to the fallback (`edge_fallback`): under a Wiener truth
    the Gauss–Markov hypothesis' τ piles against the end of its prior, where the solver would
    otherwise walk 6 to 8 lattice passes to the boundary before falling back.

    The fallback is the coarse grid itself (`CoarseGrid()`): a record whose refinement fails
    gets the fixed job's answer for that hypothesis. Measured against fine reference grids on
    the same 16 Wiener-truth runs (`benchmarks/grid_vs_refinement.py`, whose Gauss–Markov
    reference has 40 × 40 (σ_m, τ) cells): the coarse grid's P(Wiener) is the reference's to
    0.02 at 10–60 s, while the local-grid fallback (`LocalGrid()`, laid on the whole record's
    posterior with graded outer cells) put the Gauss–Markov log-evidence 1.5–3 nats RMS low
    early on and P(Wiener) at 60 s at 0.986 against the reference's 0.852, and cost 2.4× more
    per run."""
    counts = {
        "sigma_w": cfg.n_sigma_w,
        "markov_sigma": cfg.n_markov_sigma,
        "markov_tau": cfg.n_markov_tau,
    }
    outer = {n: c // 6 for n, c in counts.items()}
    rule = Regular(
        num_nodes={n: c - 2 * outer[n] for n, c in counts.items()},
        width=cfg.refine_width,
        outer_nodes=outer,
    )
    return RefineOptions(
        rule=rule,
        max_starts=1,
        solver=LatticeNewton(fine=0.5, atol=0.5),
        newton_tol=0.5,
        coarse_start=True,
        edge_fallback=True,
        fallback=CoarseGrid(),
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
    if cfg.refine:
        refined = run_refined(
            hyps, ys, ts, refine_options(cfg), save_every=cfg.save_stride, observed=observed
        )
        res = refined.bank
    else:
        res = run_bank(hyps, ys, ts, save_every=cfg.save_stride, observed=observed)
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
        ref = refined.refinement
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
        np.asarray(xs.sum(-1)),  # every state enters y with weight 1: d + ξ (+ sensor terms)
        float(K),
    )


def code_counts(runs: dict, names) -> dict:
    """{hypothesis: {RefineResult name: number of runs}} from the per-run codes
    `refine_result_<hypothesis>` (R,)."""
    by_code = {v: k for k, v in result_codes().items()}
    out = {}
    for n in names:
        vals, counts = np.unique(np.asarray(runs[f"refine_result_{n}"]), return_counts=True)
        out[n] = {
            by_code.get(int(v), str(int(v))): int(c) for v, c in zip(vals, counts, strict=True)
        }
    return out


def summarise(cfg: NorthFinding, runs: dict, bound_rad=None, exact: dict | None = None) -> dict:
    """Accuracy curves over runs at the saved steps (units in the key names); with `exact`
    (`exact_accuracy`) its exact RMSE curves are added as `exact_<name>_rmse_deg`."""
    t = saved_times(cfg)
    idx = np.round(t / cfg.dt_s).astype(int) - 1
    if bound_rad is None:
        bound_rad = heading_bound(cfg)
    bound = np.degrees(np.asarray(bound_rad))[idx]

    def rms(a):
        # over the runs whose value is finite at each step; how many were left out is
        # reported in "excluded_runs" below, never silently
        a = np.asarray(a, dtype=float)
        ok = np.isfinite(a)
        n = np.sum(ok, axis=0)
        s2 = np.sum(np.where(ok, a, 0.0) ** 2, axis=0)
        return np.sqrt(np.where(n > 0, s2 / np.maximum(n, 1), np.nan))

    def excluded(a):
        return int(np.max(np.sum(~np.isfinite(np.asarray(a, dtype=float)), axis=0), initial=0))

    runs_total = int(np.asarray(runs["error_deg"]).shape[0])
    out = {
        "time_s": t,
        "runs": runs_total,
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
        out["refine_result_counts"] = code_counts(runs, cfg.hypothesis_names)
    k = cfg.true_index
    if k is not None:
        out["true_hypothesis_probability_mean"] = np.mean(runs["probabilities"][:, :, k], 0)
        decided = (runs["decision"][:, None] == k) & (
            (runs["decision_step"][:, None] >= 0) & (runs["decision_step"][:, None] <= idx)
        )
        out["decided_true_fraction"] = np.mean(decided, axis=0)
    for name in (*ADAPTIVE_KF, *(f"kf_x{f:g}" for f in EXACT_KF_FACTORS)):
        if f"{name}_error_deg" in runs:  # present when the runs come from `estimate_run_all`
            out[f"{name}_rmse_deg"] = rms(runs[f"{name}_error_deg"])
            out[f"{name}_rms_sd_deg"] = rms(runs[f"{name}_sd_deg"])
    for key, v in (exact or {}).items():
        out[f"exact_{key}"] = np.asarray(v)
    # per run output, the most runs left out at any saved step for a non-finite value
    out["excluded_runs"] = {
        k: n
        for k, v in runs.items()
        if k.endswith(("_deg", "_mean", "_sd")) and np.ndim(v) == 2
        for n in [excluded(v)]
        if n
    }
    return out


# --------------------------------------------------------------------------------------------
# Every estimator side by side: exact accuracy from the error analysis, adaptive-KF baselines


def kf_design_model(cfg: NorthFinding, sigma_w) -> md.LinearGaussian:
    """A Kalman filter's model of the gyro with the heading in its state: x = [a, b, d, ξ],

        y_i = a cos ωt_i + b sin ωt_i + d + ξ_i + σ_v v_i,   ξ_i = ξ_{i−1} + σ_w w_i,

    a = A cos K, b = −A sin K (random constants with prior N(0, A²)), d ~ N(0, σ_d²); the
    heading is K̂ = atan2(−b̂, â). This is the filter "tuned to σ_w" of the comparisons.
    """
    A, om = cfg.amplitude, cfg.omega

    def H(theta, t):
        return jnp.stack([jnp.cos(om * t), jnp.sin(om * t), jnp.ones_like(t), jnp.ones_like(t)])[
            None, :
        ]

    sw = jnp.asarray(sigma_w)
    Gamma = jnp.zeros((4, 1)).at[3, 0].set(1.0) * sw
    return md.LinearGaussian(
        jnp.eye(4),
        Gamma,
        H,
        jnp.full((1, 1), cfg.sigma_v),
        jnp.zeros(4),
        jnp.diag(jnp.asarray([A**2, A**2, cfg.bias_sd**2, 0.0])),
    )


def _lsq_regressors(cfg: NorthFinding, trend: bool):
    om = cfg.omega
    t1, tT = cfg.dt_s, cfg.num_steps * cfg.dt_s

    def X(t):
        cols = [jnp.cos(om * t), jnp.sin(om * t), jnp.ones_like(t)]
        if trend:  # as `running_lsq`: (t − t_1)/(t_T − t_1)
            cols.append((t - t1) / (tT - t1))
        return jnp.stack(cols)

    return X


EXACT_KF_FACTORS = (0.1, 10.0)


def exact_accuracy(cfg: NorthFinding, n_headings: int = 8) -> dict:
    """Exact heading RMSE (deg, at the saved steps) of the linear estimators, from the error
    analysis (`error_covariance`; the wrapped heading error's exact mean square, `HeadingError`):
    `lsq`, `lsq_trend` (running least squares) and `kf_x0.1`, `kf_x10` (the Kalman filter of
    `kf_design_model` tuned to σ_w × 0.1 and × 10; for a Markov truth, to the Wiener σ_w).
    Mean squares are averaged over `n_headings` true headings in [0, π) (the accuracy has
    period π in K). Also `<name>_formal_sd_deg`: the estimator's own SD, RMS over headings
    (LSQ: σ_v² (XᵀX)⁻¹)."""
    ts = cfg.times().astype(cfg_dtype())
    truth = cfg.truth_model()
    idx = np.round(saved_times(cfg) / cfg.dt_s).astype(int) - 1
    Ks = jnp.arange(n_headings) * (math.pi / n_headings)
    deg = 180.0 / math.pi

    def mse(est, K):
        r = error_covariance(truth, {"K": K}, est, ts, HeadingError(K))
        return r.mean[:, 0] ** 2 + r.covariance[:, 0, 0], r.estimator_covariance[:, 0, 0]

    curves = {}
    for name, trend in (("lsq", False), ("lsq_trend", True)):
        est = LSQEstimator(_lsq_regressors(cfg, trend), cfg.sigma_v)
        curves[name] = jax.lax.map(lambda K, est=est: mse(est, K), Ks)
    # one compiled function for every σ_w factor: the design's σ_w is an array leaf
    factors = jnp.asarray(EXACT_KF_FACTORS) * cfg.sigma_w
    kf_mse = jax.vmap(
        lambda sw: jax.lax.map(lambda K: mse(KalmanEstimator(kf_design_model(cfg, sw), {}), K), Ks)
    )(factors)
    for j, f in enumerate(EXACT_KF_FACTORS):
        curves[f"kf_x{f:g}"] = (kf_mse[0][j], kf_mse[1][j])
    out = {}
    for name, (m, own) in curves.items():
        out[f"{name}_rmse_deg"] = np.sqrt(np.asarray(jnp.mean(m, 0)))[idx] * deg
        out[f"{name}_formal_sd_deg"] = np.sqrt(np.asarray(jnp.mean(own, 0)))[idx] * deg
    return out


ADAPTIVE_KF = ("sage_husa", "cov_matching", "vb_akf")


def adaptive_kf_headings(cfg: NorthFinding, ys, ts) -> dict:
    """Heading (rad) and its computed SD from the adaptive-KF baselines on `kf_design_model`
    at the nominal σ_w (the geometric centre of the bank's σ_w grid): Sage–Husa (forgetting
    0.999, R and σ_w²), covariance matching (Myers–Tapley window of 10 s, R and σ_w²), the
    VB filter (R; σ_w nominal). SD = sqrt(gᵀ P_ab g), g = ∇K = [b, −a]/(a² + b²)."""
    lo, hi = cfg.sigma_w_range
    model = kf_design_model(cfg, math.sqrt(lo * hi))
    window = max(2, int(round(10.0 / cfg.dt_s)))
    runs = {
        "sage_husa": sage_husa(model, {}, ys, ts, forgetting=0.999),
        "cov_matching": covariance_matching(model, {}, ys, ts, window=window),
        "vb_akf": vb_akf(model, {}, ys, ts),
    }
    return {name: (*_heading_of(r.means, r.covariances), r.n_fixed) for name, r in runs.items()}


def estimate_run_all(cfg: NorthFinding, K, ys, observed=True) -> dict:
    """`estimate_run` plus the adaptive-KF baselines' heading errors (deg, wrapped) and
    computed SDs at the saved steps (`<name>_error_deg`, `<name>_sd_deg`, `<name>_n_fixed`).
    `observed` as in `estimate_run`."""
    out = estimate_run(cfg, K, ys, observed=observed)
    ts = cfg.times().astype(ys.dtype)
    idx = jnp.asarray(np.round(saved_times(cfg) / cfg.dt_s).astype(int) - 1)
    deg = 180.0 / math.pi
    for name, (head, sd, nfix) in adaptive_kf_headings(cfg, ys, ts).items():
        out[f"{name}_error_deg"] = wrap_deg((head[idx] - K) * deg)
        out[f"{name}_sd_deg"] = sd[idx] * deg
        out[f"{name}_n_fixed"] = nfix
    for f in EXACT_KF_FACTORS:  # the mistuned KFs whose exact RMSE `exact_accuracy` gives
        r = kalman_filter(kf_design_model(cfg, f * cfg.sigma_w), {}, ys, ts)
        head, sd = _heading_of(r.means, r.covariances)
        out[f"kf_x{f:g}_error_deg"] = wrap_deg((head[idx] - K) * deg)
        out[f"kf_x{f:g}_sd_deg"] = sd[idx] * deg
    return out


def _heading_of(means, covs):
    """K̂ = atan2(−b̂, â) and sqrt(gᵀ P_ab g), g = [b, −a]/(a² + b²), from [a, b, ...] states."""
    a, b = means[:, 0], means[:, 1]
    g = jnp.stack([b, -a], -1) / (a * a + b * b)[:, None]
    return jnp.arctan2(-b, a), jnp.sqrt(jnp.einsum("ti,tij,tj->t", g, covs[:, :2, :2], g))


def sensor_from_identify(ident: dict, dt_s: float, source: str = "") -> dict:
    """The `sensor` of a `NorthFinding` from the JSON `adaptive-jax identify --json` writes:
    the decided structure (else the most probable one) at its parameters, converted from
    per-sample values at the identification's rate (after decimation by N) to per-sample
    values at 1/dt_s: undo the block means (σ_w,raw = σ_w/√N, σ²_wn,raw = N(σ²_wn +
    σ²_w,raw (N² − 1)/(6N)), the inverse of `identify.decimated_theta`), then white terms
    scale as √(f/f_raw) and the walk as √(f_raw/f) (constant ARW and RRW); Gauss–Markov σ, τ
    and flicker B are per-rate invariant. The bias (B) becomes the job's bias prior σ_d.

    Raises ValueError on a JSON without the identify fields."""
    for key in ("theta", "raw_rate_hz", "decimate", "best"):
        if key not in ident:
            raise ValueError(
                f"sensor JSON has no {key!r}: is it from `adaptive-jax identify --json`?"
            )
    structure = ident.get("decided") or ident["best"]
    th = {k: float(v) for k, v in ident["theta"][structure].items()}
    n = int(ident["decimate"])
    r = (1.0 / dt_s) / float(ident["raw_rate_hz"])
    out = dict(th)
    s_rw = th.get("sigma_rw", 0.0) / math.sqrt(n)
    if "sigma_rw" in th:
        out["sigma_rw"] = s_rw / math.sqrt(r)
    if "sigma_wn" in th:
        raw2 = n * (th["sigma_wn"] ** 2 + s_rw**2 * (n * n - 1) / (6 * n))
        out["sigma_wn"] = math.sqrt(raw2 * r)
    q = float(ident.get("quantisation_sd") or 0.0) * math.sqrt(n * r)
    return {
        "structure": structure,
        "theta": out,
        "quantisation_sd": q,
        "flicker_taus": list(ident.get("flicker_taus") or []),
        "source": source,
    }


def sensor_white_sd(sensor: dict) -> float:
    """The sensor's white-noise SD per sample (its WN and quantisation terms together)."""
    return math.hypot(sensor["theta"].get("sigma_wn", 0.0), sensor.get("quantisation_sd", 0.0))


def sensor_truth(cfg: NorthFinding, heading) -> md.AbstractModel:
    """A cos(ωt + K) + d + the sensor's error terms (state: d, then the sensor's states)."""
    sen = cfg.sensor
    th = sen["theta"]
    comps = sen["structure"].split("+")
    parts = [cfg._signal(heading)]
    if "RW" in comps:
        parts.append(md.RandomWalk(th["sigma_rw"]))
    if "GM" in comps or "2GM" in comps:
        parts.append(md.GaussMarkov(th["sigma_gm"], th["tau_gm"]))
    if "2GM" in comps:
        parts.append(md.GaussMarkov(th["sigma_gm2"], th["tau_gm2"]))
    if "FL" in comps:
        parts.append(md.Flicker(th["b_fl"], sen["flicker_taus"]))
    white = sensor_white_sd(sen)
    parts.append(md.WhiteNoise(white if white > 0 else cfg.sigma_v))
    model = parts[0]
    for part in parts[1:]:
        model = model + part
    return model
