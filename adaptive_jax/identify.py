"""Sensor error model identification: which error structure, which parameters (static gyro).

The measurements are the sensor's own errors (a static gyro: rate output minus nothing); each
hypothesis is a candidate error structure built from the shaping-filter components, and the bank
gives the posterior probability of each structure and the posterior of its parameters.

Components and their parameters (per-sample quantities at the rate `f` the bank runs at):

- ``B``   random constant (turn-on bias): `RandomConstant`, diffuse prior N(0, s_b²) with
  s_b = 10 (|mean| + SD) of the record (shared by every structure, so it cancels in the
  probabilities); reported as the posterior mean of its state.
- ``WN``  white rate noise (angle random walk): `WhiteNoise(sigma_wn)`, σ = per-sample SD.
  ARW N = σ/√f  [deg/√s] = 60 σ/√f [deg/√h].
- ``RW``  Wiener rate (rate random walk): `RandomWalk(sigma_rw)`, σ_w = per-sample increment SD.
  RRW K = σ_w √f [deg/s/√s] = 3600·60 σ_w √f [deg/h/√h].
- ``GM``  first-order Gauss–Markov (bias-instability surrogate): `GaussMarkov(sigma_gm, tau_gm)`,
  stationary SD σ_gm [deg/s] (×3600 → deg/h), correlation time τ [s]. ``2GM`` adds a second one
  (`sigma_gm2`, `tau_gm2`, τ₂ > τ₁): two GMs spread over a decade approximate a flicker floor.
- ``FL``  flicker (1/f) rate noise, bias instability B [deg/s] (×3600 → deg/h): `Flicker`, a
  fixed sum of GM terms with one correlation time per decade from `fl_tau_min` (10) samples
  to the record length (`flicker_band`) and stationary variances B² Δ/π; its Allan deviation
  is flat at ≈ 0.664 B from a few τ_min to a third of the record (the usual reading of bias
  instability from the floor of an Allan plot), the floor the ADIS16405 records show.
- ``Q``   quantisation (LSB q): a fixed white component of variance q²/12 per raw sample (valid
  when the noise SD is well above q, checked); with it the grid parameter `sigma_wn` is the
  sensor's own white noise, without it the quantisation is inside `sigma_wn`. For a rate
  output, quantisation is white rate noise: it adds to the τ^-1/2 (ARW) part of the Allan
  deviation, not a τ^-1 term.

Structures are '+'-joined names (``"WN+B+GM+RW"``); `CANDIDATES` is the usual set.

Averaging/decimation by N (block means, `decimate`): the bank then runs at f/N. In physical
units (ARW, RRW, σ_gm, τ) the model is the same; per sample at the new rate (exact discrete
forms of the Allan variance, see `decimated_theta`): σ_wn² → σ_wn²/N − σ_w²(N²−1)/(6N)
(the block means smooth the walk's within-block part: a negative white term), σ_w → σ_w √N,
GM σ and τ and FL's B unchanged
(the block mean of a GM process is a GM process with the same τ up to O(N dt/τ), so candidate
τ grids start at ≥ 20 samples of the decimated rate), quantisation variance q²/(12N).
`choose_decimation` reads N from a long record's Allan variance (the CLI's default): the
largest N that keeps its white-noise region and puts the lowest GM τ node at that region's end.

Grid extents of `candidate_hypotheses` (n samples at rate f, record T = n/f, σ̂ the white-noise
SD read from the Allan variance at 1 and 2 samples). Nested structures (WN+B inside all,
RW inside GM+RW, GM inside 2GM) make the evidence for a smaller true structure converge only to
1/(1 + f), f the prior mass of the bigger structure's nodes that the record cannot tell from
it; so every amplitude grid starts at the record's *detectability limit*: the smallest
amplitude whose spectrum is `kl_min` (10) nats from the white noise alone, the white noise
free to take any of its nodes (Whittle divergence Σ_k (r − 1 − log r), r the spectral ratio,
over the record's Fourier frequencies 2πk/n, k ≥ 1 — k = 0 is the bias's). 10 nats keeps the
lowest node's likelihood ratio below e⁻³ in ≥ 95 % of records (its log-ratio SD ≈ √(2·KL)).

- σ_wn: σ̂ · exp(±w), w = max(4/√n, 0.02), `n_wn` (7) log-spaced nodes;
- σ_w (RW): from the detectability limit up ×`rw_span` (40), `n_rw` (17) log-spaced nodes,
  ×1.26 apart (at 1 Hz, n = 10⁴: RW's Allan deviation at T/3 is then ≈ 10× the white noise's
  there). With 9 nodes (×1.6) the grid, not the record, set σ_w's posterior SD: a simulated
  RW truth's σ_w errors were 1.2× their computed SDs; with 17 they match them;
- GM: τ ∈ [20/f, T/50] (a GM with τ < 20 samples is white to the bank; τ > T/50 puts the
  spectrum's knee below the 8th Fourier frequency, where a GM and a random walk look alike),
  log-spaced at ≤ ×2 (`n_tau` default); per τ node σ_gm from its detectability limit up
  ×`gm_span` (6), `n_ratio` (5) nodes, ×1.57 apart (explicit node list: uniform prior =
  log-uniform);
- FL: B from its detectability limit up ×`fl_span` (30), `n_fl` (12) log-spaced nodes;
- 2GM: τ₁ < τ₂ pairs from the same τ nodes with τ₂/τ₁ ≥ `tau2_min_ratio` (3.5), each GM's σ
  on the same per-τ σ nodes as GM (`n_ratio2` = 3), so a single-GM truth on a GM node has no
  closer 2GM node than its own detectability limit.

Look-alikes and soft pruning. The GM+RW, 2GM and FL+RW nodes within `kl_min` nats of the
nested WN+B+RW / WN+B+GM / WN+B+FL families (the bigger structure's look-alikes of a smaller
one; for GM+RW the RW or GM family, for 2GM the GM one, for FL+RW the RW or FL one) make a
smaller true structure saturate at 1/(1 + f) (uniform priors: GM+RW at 10⁴ samples has 2693
look-alikes of 2975 nodes, 2GM 175 of 189). By default they stay in the grid but share,
together, a small prior mass of their hypothesis — `lookalike_mass_gmrw`, `lookalike_mass_2gm`,
`lookalike_mass_flrw`, 0.001 each — the other nodes the rest; so f shrinks in proportion to that
mass, while a record whose likelihood favours a look-alike by more than log(1/mass-ratio) nats
still reaches it. `GridSpec(prune=True)` leaves them out (hard pruning). The masses are set by
the simulated nested truths (RW, GM, FL). With 3 σ_gm nodes per τ (×2.45 apart) the GM+RW mass
was a trade-off: the ADIS16405 record imu1-z fitted GM+RW only on look-alike nodes (at
τ = 20 s its GM, 30 deg/h, fell between a look-alike node at 19 deg/h and a detectable one at
47 deg/h, too strong), so it needed a mass of 0.01, at which the simulated RW truth passed 0.99
in 91 % of runs, not 95 %. With 5 nodes the detectable node at 30 deg/h fits it (GM+RW
decided at masses 0.001, 0.005 and 0.01; P = 0.995 on the default grid), and the trade-off is
gone.
`benchmarks/README.md` has the measurements.

Parameters off the grid. The parameters of the decided structure (of the most probable one when
none is decided) come from its refined, continuous posterior (`refine_parameters`):
`adaptive_jax.refine` finds the mode and Laplace covariance of p(θ | record) under the
`grid_prior` (log-uniform over the grid's extents), lays Gauss–Hermite nodes over that region
and the bank, re-run on them, gives the posterior mean and SD. Where the likelihood is narrower
than a node cell (a GM's σ and τ, and a walk beside a GM, at 10⁴ samples) the grid's posterior
sits on the nearest node and its SD is the grid's, not the record's: with simulated truths
halfway between nodes the errors were 1.3–2.3× the grid's SDs. Where the posterior presses
against the edge of the grid's extents (a τ at the bottom of its range, real records'
posteriors), there is no Laplace region inside them: the posterior is then followed on a local
midpoint grid cut to the extents (`refine(..., fallback="grid")`, status "truncated").
`identify(..., refine=False)` reports the grid's.

Evidences off the grid. A coarse grid underestimates a structure's evidence where its
posterior is narrower than a cell: by 3 nats for GM+RW and 9 for 2GM (five parameters) on the
ADIS16405 record imu4-z, whose grid evidences leave it undecided, a single GM most probable,
whose Allan deviation misses the record's floor. `refined_log_evidence` takes each close
candidate's evidence on its refined nodes instead, under `grid_prior` with the soft pruning
carried over as a continuous factor (`LookalikeDensity`: the prior lowered where the spectrum
is within `kl_min` of the nested family, so that region holds the same 0.001 of the prior as
the look-alike nodes do). Without that factor the bigger structures' look-alike regions keep
their full prior mass and take the nested truths: on 10 simulated records each, the GM truth
was decided in 0 (2GM took up to 0.58) and the RW truth in 0 (GM+RW), against 10 and 10 with
it. `identify(evidence="auto")` (the default) keeps the grid's decision where it has one, and
refines the evidences of an undecided record: the grid decides most records at a fraction of
the cost, and its decisions stand, so the simulated identification rates measured on the
grid's probabilities are what "auto" gives, or less than it (an undecided run may be decided
by the refined evidences). `evidence="refined"` refines every record. Where none is decided,
the identified model (`model_adev`) is the posterior's model average, Σ_h P_h AVAR_h: where a
single GM and GM+RW share the probability, the most probable one alone is a coin toss.

Flicker. WN+B+FL and WN+B+FL+RW (`FLICKER`) are built on request (`structures`,
``--hypotheses``), not by default. With WN+B+FL in the set 7 of the 18 ADIS16405 records are
called flicker (the floor the data README describes), but the simulated GM truth falls from
100 % to 72 % of runs above 0.99 at 10⁴ s (a weak GM and a weak flicker share the band where
either shows above the white noise), and the FL truth itself reaches 91 %. With WN+B+FL+RW too
(measured on the 3-node σ_gm grid), it and WN+B+GM+RW cannot be told apart on 10⁴ samples when
the random walk is strong (the walk hides the flicker's long-τ part, where FL and a GM differ):
FL+RW and GM+RW truths 34 % and 51 %. `benchmarks/README.md` has the measurements.

With these limits a grid sized for a record of T is sized for T: at a fraction of the record
the lowest nodes are not yet detectable and the nesting shows again (the study reports
probability vs time). Records shorter than 40 samples have no τ range (GM, 2GM left out).
A structure whose grid cannot be built (record too short for its τ range) is left out, with a
note. Node priors are uniform on these (log-)grids, structures equally probable a priori.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._grid import Hypothesis, Nodes
from ._jsonio import write_json
from ._models import (
    Flicker,
    GaussMarkov,
    Param,
    RandomConstant,
    RandomWalk,
    Sum,
    WhiteNoise,
    flicker_weights,
)

CANDIDATES = ("WN+B", "WN+B+RW", "WN+B+GM", "WN+B+GM+RW", "WN+B+2GM")
FLICKER = ("WN+B+FL", "WN+B+FL+RW")  # built on request (module docstring: Flicker)
COMPONENTS = ("WN", "B", "RW", "GM", "2GM", "FL")
DEG_S_TO_DEG_H = 3600.0
SQRT_S_PER_SQRT_H = 60.0  # 1/√s = 60/√h
_GM_ADEV_AT_TAU = math.sqrt(2 * (1 - 0.5 * (3 - 4 * math.exp(-1) + math.exp(-2))))  # ≈ 0.580


# --------------------------------------------------------------------------------------------
# Units


def arw_from_sigma(sigma_wn, rate_hz):
    """White per-sample SD σ [deg/s] at `rate_hz` → ARW [deg/√h] (= 60 σ/√f)."""
    return np.asarray(sigma_wn) / np.sqrt(rate_hz) * SQRT_S_PER_SQRT_H


def sigma_from_arw(arw_deg_sqrt_h, rate_hz):
    """ARW [deg/√h] → white per-sample SD [deg/s] at `rate_hz`."""
    return np.asarray(arw_deg_sqrt_h) / SQRT_S_PER_SQRT_H * np.sqrt(rate_hz)


def rrw_from_sigma(sigma_rw, rate_hz):
    """Random-walk per-sample increment SD σ_w [deg/s] → RRW [deg/h/√h] (= 216000 σ_w √f)."""
    return np.asarray(sigma_rw) * np.sqrt(rate_hz) * DEG_S_TO_DEG_H * SQRT_S_PER_SQRT_H


def sigma_from_rrw(rrw_deg_h_sqrt_h, rate_hz):
    """RRW [deg/h/√h] → random-walk per-sample increment SD [deg/s] at `rate_hz`."""
    return np.asarray(rrw_deg_h_sqrt_h) / (DEG_S_TO_DEG_H * SQRT_S_PER_SQRT_H) / np.sqrt(rate_hz)


def quantisation_variance(q):
    """Variance of uniform rounding error with step q: q²/12."""
    return q * q / 12.0


def to_physical(theta: dict, rate_hz: float) -> dict:
    """Per-sample parameters at `rate_hz` → the usual units (keys gain their unit suffix)."""
    out = {}
    for k, v in theta.items():
        if k == "sigma_wn":
            out["arw_deg_sqrt_h"] = float(arw_from_sigma(v, rate_hz))
        elif k == "sigma_rw":
            out["rrw_deg_h_sqrt_h"] = float(rrw_from_sigma(v, rate_hz))
        elif k.startswith("sigma_gm"):
            out[k + "_deg_h"] = float(v) * DEG_S_TO_DEG_H
        elif k.startswith("tau_gm"):
            out[k + "_s"] = float(v)
        elif k == "b_fl":
            out["bias_instability_deg_h"] = float(v) * DEG_S_TO_DEG_H
        else:
            out[k] = float(v)
    return out


def decimated_theta(theta: dict, n: int) -> dict:
    """Per-sample parameters at rate f → at f/n after averaging blocks of n (exact in Allan
    variance for WN and RW; GM unchanged, accurate to O(n dt/τ))."""
    out = dict(theta)
    s_rw = float(theta.get("sigma_rw", 0.0))
    if "sigma_wn" in theta:
        out["sigma_wn"] = math.sqrt(
            max(theta["sigma_wn"] ** 2 / n - s_rw**2 * (n * n - 1) / (6 * n), 0.0)
        )
    if "sigma_rw" in theta:
        out["sigma_rw"] = s_rw * math.sqrt(n)
    return out


# --------------------------------------------------------------------------------------------
# Data preparation


def check_rate(rate_hz, name: str = "rate_hz") -> float:
    """`rate_hz` as a float, or `ValueError` naming `name` unless it is finite and > 0."""
    try:
        f = float(rate_hz)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a sample rate in Hz (a number > 0), got {rate_hz!r}"
        ) from None
    if not (math.isfinite(f) and f > 0):
        raise ValueError(
            f"{name} must be a finite sample rate > 0 in Hz, got {rate_hz!r} (the record's "
            "samples per second, e.g. 100 for the ADIS16405)"
        )
    return f


def check_quantisation(q) -> None:
    """`ValueError` unless the quantisation step `q` is None or a finite number >= 0."""
    if q is None:
        return
    ok = isinstance(q, int | float | np.floating | np.integer) and not isinstance(q, bool)
    if not (ok and math.isfinite(q) and q >= 0):
        raise ValueError(
            f"quantisation must be the sensor's LSB, finite and >= 0 (0 or None: no "
            f"quantisation term), got {q!r}"
        )


def as_real_record(y, name: str = "data") -> np.ndarray:
    """A record as a 1-D float64 array, NaN = missing. `TypeError` for a complex or
    non-numeric array (naming `name` and its dtype), `ValueError` for another shape or ±inf
    samples (say missing samples with NaN)."""
    arr = np.asarray(y)
    if np.iscomplexobj(arr):
        raise TypeError(
            f"{name} is complex (dtype {arr.dtype}): a sensor record is real; pass "
            f"{name}.real if its imaginary part is only a storage artefact"
        )
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise TypeError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D (one record), got shape {arr.shape}")
    inf = np.flatnonzero(np.isinf(arr))
    if inf.size:
        raise ValueError(
            f"{name} has {inf.size} infinite sample(s) (first at index {int(inf[0])}): "
            "a saturated or corrupt sample is not a measurement; mark missing samples as "
            "NaN (they are then left out)"
        )
    return arr


def decimate(y, n: int) -> np.ndarray:
    """Means of consecutive blocks of `n` samples (NaN-aware: mean of the finite samples of a
    block, NaN when a block has none); a trailing partial block is dropped. `y` as in
    `as_real_record` (complex, non-numeric or ±inf samples are refused)."""
    y = as_real_record(y, "y")
    if int(n) != n or n < 1:
        raise ValueError(f"decimation factor must be a positive integer, got {n}")
    n = int(n)
    if n == 1:
        return y.copy()
    k = y.shape[0] // n
    blocks = y[: k * n].reshape(k, n)
    good = np.isfinite(blocks)
    cnt = good.sum(1)
    s = np.where(good, blocks, 0.0).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)


@dataclasses.dataclass(frozen=True)
class DecimationChoice:
    """What `choose_decimation` read from a record (m in raw samples, W(m) = m·AVAR(m))."""

    factor: int  # N, the block length of the means the bank runs on
    white_start: int | None  # first m of the white region (None: there is none)
    white_end: int | None  # 4 × its last m
    limit: str  # which bound set N: "white region", "record length", "white start"
    n: int  # raw samples
    rate_hz: float  # raw rate
    tau_lo: float = 20.0  # the lowest GM τ node, decimated samples
    tol: float = 0.1
    rule_factor: int | None = None  # the rule's N, where `factor` was moved to split evenly

    @property
    def reason(self) -> str:
        """One line for the notes and the CLI."""
        f, nf = self.rate_hz, self.factor
        if self.white_start is None:
            if self.limit == "record length":
                return f"no decimation (record of {self.n} samples: too short to decimate)"
            return (
                f"no decimation: no white-noise region in the Allan variance (|W(4m)/W(m) − 1| "
                f"> {self.tol:g} + 2 SE for every m up to n/100)"
            )
        moved = (
            f"; {self.rule_factor} moved to {nf} so that the bank's time chunks are equal"
            if self.rule_factor not in (None, nf)
            else ""
        )
        return (
            f"decimated by {nf} (chosen from the record: white-noise region of the Allan "
            f"variance {self.white_start / f:.3g} s .. {self.white_end / f:.3g} s, "
            f"|W(4m)/W(m) − 1| ≤ {self.tol:g}; set by the {self.limit}: lowest GM τ node "
            f"{self.tau_lo:g} × {nf / f:.3g} s = {self.tau_lo * nf / f:.3g} s, "
            f"{self.n // nf} samples at {f / nf:.4g} Hz{moved})"
        )

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "reason": self.reason}


def choose_decimation(
    y, rate_hz: float, *, grid: GridSpec | None = None, tol: float = 0.1, min_samples: int = 2000
) -> DecimationChoice:
    """The decimation factor N for a raw record, read from its Allan variance.

    Averaging blocks of N samples is exact for the model (`decimated_theta`; `raw_theta` and
    `model_adev` map back to the raw rate): what it gives up is only the record's content at
    τ < N/f, and the bank's fastest modelled component is a GM whose lowest τ node is
    `grid.tau_range[0]` (20) decimated samples. Let W(m) = m·AVAR(m) (constant for white
    noise) and r(m) = W(4m)/W(m) − 1 on log-spaced m up to n/100 (the GM τ grid ends at
    T/50). The white region is the longest (in log m) unbroken run of m with |r(m)| ≤ `tol`
    + 2 SE (SE: the estimate's own white-noise scatter at 4m, from the overlapping
    estimator's degrees of freedom), from its first m (`white_start`: below it the samples
    are not yet white, e.g. a sensor's internal filter) to 4 × its last (`white_end`: there
    the slow components have added `tol` to the white noise). Then

        N = min(⌊white_end / tau_range[0]⌋, ⌊n / min_samples⌋), at least white_start, ≥ 1,

    so the lowest GM τ node lies at the end of the white region (components that show
    earlier than that are below `tol` of the white noise, i.e. inside it), the decimated
    samples are white from lag 1 (the white SD is read from them), and the decimated record
    keeps ≥ `min_samples` samples (the τ range needs T/50 ≥ 2 × 20 samples). No white
    region: N = 1. `benchmarks/README.md` has the measurement behind it."""
    f = check_rate(rate_hz)
    g = grid or GridSpec()
    y = as_real_record(y, "data")
    n = y.shape[0]
    n_len = max(1, n // int(min_samples))
    top = n // 100  # 4m ≤ T/25: the GM τ grid ends at T/50 (tau_range[1])
    tau_lo = float(g.tau_range[0])
    if top < 2 or n_len == 1:
        return DecimationChoice(1, None, None, "record length", n, f, tau_lo, tol)
    m = np.unique(np.round(np.geomspace(1, top, max(2, int(8 * math.log10(top)) + 1))))
    m = m.astype(np.int64)
    t, ad, _ = allan_deviation(y, f, np.concatenate([m, 4 * m]) / f)
    mt = np.round(t * f).astype(np.int64)
    w = dict(zip(mt.tolist(), (ad**2 * mt).tolist(), strict=True))
    r = np.abs(np.array([w[4 * k] / w[k] - 1 for k in m.tolist()]))
    # the estimate's own scatter: relative SD of AVAR at 4m for white noise, √(2/dof) with
    # the overlapping estimator's degrees of freedom (Howe's white-noise formula)
    M = 4.0 * m
    dof = (3 * (n - 1) / (2 * M) - 2 * (n - 2) / n) * 4 * M * M / (4 * M * M + 5)
    ok = np.flatnonzero(r <= tol + 2 * np.sqrt(2 / np.maximum(dof, 1)))
    if not ok.size:
        return DecimationChoice(1, None, None, "white region", n, f, tau_lo, tol)
    runs = np.split(ok, np.flatnonzero(np.diff(ok) > 1) + 1)  # unbroken runs of white m
    run = max(runs, key=lambda k: (m[k[-1]] / m[k[0]], -k[0]))  # the longest in log m
    i0, i1 = int(run[0]), int(run[-1])
    start, end = int(m[i0]), int(4 * m[i1])
    n_white = max(1, int(end // tau_lo))
    cands = {"white region": n_white, "record length": n_len}
    limit = min(cands, key=cands.get)
    nf = cands[limit]
    if nf < start <= n_len:
        nf, limit = start, "white start"
    nf = max(1, nf)
    return DecimationChoice(nf, start, end, limit, n, f, tau_lo, tol)


def _read_text_table(path: Path) -> np.ndarray:
    """A numeric table from a text file (CSV, TSV, whitespace): the delimiter is read from the
    first data line (',' ';' or tab, else whitespace); leading lines that are not numbers
    (a header) and '#' comments are skipped; 'nan' or an empty field is a missing sample."""
    with open(path, encoding="utf-8", errors="replace") as fh:
        lines = fh.readlines()
    body = [(i, ln) for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith("#")]

    def split(ln, sep):
        return [f.strip() for f in (ln.split(sep) if sep else ln.split())]

    def numeric(fields):
        try:
            [float(f) if f else math.nan for f in fields]
        except ValueError:
            return False
        return bool(fields)

    first = next((k for k, (_, ln) in enumerate(body) if numeric(split(ln, _sniff(ln)))), None)
    if first is None:
        raise ValueError(f"{str(path)!r} is not an .npz/.npy file and holds no numeric text table")
    sep = _sniff(body[first][1])
    try:  # the fast reader, where every field is a number
        arr = np.loadtxt(path, delimiter=sep, skiprows=body[first][0], comments="#", ndmin=2)
        return arr[:, 0] if arr.shape[1] == 1 else arr
    except ValueError:
        pass  # empty fields, ragged rows: read line by line below, naming the line
    rows, width = [], None
    for i, ln in body[first:]:
        fields = split(ln, sep)
        try:
            row = [float(f) if f else math.nan for f in fields]
        except ValueError as err:
            raise ValueError(f"{str(path)!r} line {i + 1}: not a number ({err})") from None
        if width is None:
            width = len(row)
        elif len(row) != width:
            raise ValueError(
                f"{str(path)!r} line {i + 1}: {len(row)} fields, the table has {width}"
            )
        rows.append(row)
    arr = np.asarray(rows, dtype=float)
    return arr[:, 0] if width == 1 else arr


def _sniff(line: str):
    for sep in (",", ";", "\t"):
        if sep in line:
            return sep
    return None


def load_record(path, key: str = "gyro", column: int | None = 0) -> np.ndarray:
    """One column of a record file, as float64: an array `key` of an .npz, an .npy array, or
    a text table (CSV/TSV/whitespace-separated; a header line of names is skipped, `key` is
    not used; see `_read_text_table`). The format is told by the file's content (the numpy
    magic bytes), not by its name. Clear errors for a missing file/key, a column out of
    range, an array of objects, complex or non-numeric values, a record without finite
    values."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"data file {str(path)!r} does not exist")
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic.startswith(b"PK") or magic == b"\x93NUMPY":
        try:
            obj = np.load(path, allow_pickle=False)
        except ValueError as err:
            if "pickle" not in str(err):
                raise ValueError(f"cannot read {str(path)!r} as .npz/.npy: {err}") from err
            raise ValueError(
                f"{str(path)!r} holds an array of Python objects (dtype object, stored "
                "pickled), which is not read for safety: save the record as a numeric array "
                "(np.save(path, np.asarray(y, dtype=float)))"
            ) from err
        except Exception as err:
            raise ValueError(f"cannot read {str(path)!r} as .npz/.npy: {err}") from err
        if isinstance(obj, np.lib.npyio.NpzFile):
            with obj:
                if key not in obj.files:
                    raise ValueError(f"{str(path)!r} has no array {key!r}; it holds {obj.files}")
                try:
                    arr = np.asarray(obj[key])
                except ValueError as err:
                    raise ValueError(
                        f"array {key!r} of {str(path)!r} holds Python objects (pickled), "
                        "which are not read: save it as a numeric array"
                    ) from err
        else:
            arr = np.asarray(obj)
    else:
        arr = _read_text_table(path)
    if np.iscomplexobj(arr):
        raise ValueError(
            f"array {key!r} is complex (dtype {arr.dtype}): a sensor record is real; save "
            "its real part"
        )
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"array {key!r} is not numeric (dtype {arr.dtype})")
    arr = arr.astype(float)
    if arr.ndim == 2:
        if column is None:
            column = 0
        if not -arr.shape[1] <= column < arr.shape[1]:
            raise ValueError(
                f"column {column} is out of range: {key!r} has shape {arr.shape} "
                f"(columns 0..{arr.shape[1] - 1})"
            )
        arr = arr[:, column]
    elif arr.ndim != 1:
        raise ValueError(f"array {key!r} must be 1-D or 2-D, got shape {arr.shape}")
    if not np.any(np.isfinite(arr)):
        raise ValueError(f"array {key!r} has no finite values")
    return arr


def data_folder() -> Path | None:
    """The ADIS16405 folder: $ADAPTIVE_JAX_DATA, else ../shared/data/adis16405 from the repo
    root; None when absent."""
    env = os.environ.get("ADAPTIVE_JAX_DATA")
    cands = [Path(env)] if env else []
    root = Path(__file__).resolve().parent.parent
    cands.append(root.parent / "shared" / "data" / "adis16405")
    for c in cands:
        if c.is_dir() and any(c.glob("imu*_gyro.npz")):
            return c
    return None


# --------------------------------------------------------------------------------------------
# Allan deviation


def default_taus(n: int, rate_hz: float, per_decade: int = 8) -> np.ndarray:
    """Log-spaced averaging times from 1 sample to n/3 samples (distinct sample counts)."""
    top = max(1, n // 3)
    m = np.unique(np.round(np.geomspace(1, top, max(2, int(per_decade * math.log10(top) + 1)))))
    return m.astype(int) / rate_hz


def allan_deviation(y, rate_hz: float, taus=None):
    """Overlapping Allan deviation of rate samples y at `rate_hz`.

    σ²(τ) = Σ_i (x_{i+2m} − 2 x_{i+m} + x_i)² / (2 m² K), τ = m/f, x the running sum of the
    samples (x_{i+m} − x_i = m × the mean of y over the window), K the number of terms. The sum
    runs over the data with its mean removed first (two passes), so an offset of the record
    (a gyro's turn-on bias, a frequency around 10 MHz) costs no digits: the running sums grow
    like the noise, not like n × offset. O(n) per τ.

    τ: `taus` (s; default `default_taus`, 1 sample to n/3) are rounded to whole samples m and
    returned as m/f, sorted, duplicates merged. A τ that rounds to no sample (τ < 0.5/f) or
    that needs more than the record (2m > n: no pair of adjacent windows) raises `ValueError`
    naming it and the valid range [1/f, ⌊n/2⌋/f]. Near 2m = n only n − 2m + 1 windows remain
    (one at 2m = n, a value of one degree of freedom): `n_terms` says how many each value
    averages. Missing samples (NaN) leave out every window that holds one; a τ all of whose
    windows hold one has adev NaN with n_terms 0.

    Returns (taus (L,), adev (L,), n_terms (L,)). Bad input: `y` not 1-D, complex or not
    numeric (`TypeError`), ±inf samples, `rate_hz` not finite and > 0 (`ValueError`).
    """
    rate_hz = check_rate(rate_hz, "rate_hz")
    y = as_real_record(y, "y")
    n = y.shape[0]
    if n < 2:
        raise ValueError(f"y must hold at least 2 samples for an Allan deviation, got {n}")
    if taus is None:
        taus = default_taus(n, rate_hz)
    tau = np.asarray(taus, dtype=float).reshape(-1)
    if tau.size == 0 or not np.all(np.isfinite(tau)):
        raise ValueError(f"taus must be finite averaging times in s, got {taus}")
    m = np.round(tau * rate_hz)
    lo, hi = 1.0 / rate_hz, (n // 2) / rate_hz
    if np.any(m < 1):
        raise ValueError(
            f"taus {tau[m < 1].tolist()} s are below one sample: the shortest averaging time "
            f"at {rate_hz:g} Hz is 1/rate_hz = {lo:g} s (valid: {lo:g} .. {hi:g} s)"
        )
    if np.any(2 * m > n):
        raise ValueError(
            f"taus {tau[2 * m > n].tolist()} s need more than the record: {n} samples allow "
            f"at most n/2 = {n // 2} samples = {hi:g} s (valid: {lo:g} .. {hi:g} s)"
        )
    m = np.unique(m.astype(np.int64))
    bad = np.isnan(y)
    good = y[~bad]
    if good.size == 0:
        raise ValueError("y has no finite samples")
    mu = float(np.mean(good))
    mu += float(np.mean(good - mu))  # second pass: the first mean's own rounding
    z = np.where(bad, 0.0, y - mu)
    x = np.concatenate([[0.0], np.cumsum(z)])  # integrated rate × f, mean removed
    c = np.concatenate([[0], np.cumsum(bad)])
    adev = np.full(m.shape, np.nan)
    terms = np.zeros(m.shape, dtype=np.int64)
    gaps = bool(bad.any())
    for i, mi in enumerate(m):
        d = x[2 * mi :] - 2 * x[mi:-mi] + x[: -2 * mi]
        if gaps:
            ok = (c[2 * mi :] - c[: -2 * mi]) == 0
            d = d[ok]
        k = d.size
        terms[i] = k
        if k:
            adev[i] = math.sqrt(float(np.dot(d, d)) / (2.0 * mi * mi * k))
    return m / rate_hz, adev, terms


def _gm_avar(sigma, tau, rate_hz, m):
    """Exact Allan variance of a sampled stationary GM (AR(1)) process at m samples."""
    phi = math.exp(-1.0 / (rate_hz * tau))
    out = np.empty(m.shape)
    for i, mi in enumerate(m):
        mi = int(mi)
        if mi <= 2000:  # direct sum over the autocovariance (no cancellation)
            k = np.arange(1, 2 * mi)
            a = np.where(k <= mi, 2 * mi - 3 * k, -(2 * mi - k)).astype(float)
            r = phi**k
            out[i] = (2 * mi + 2 * np.sum(a * r)) / (2.0 * mi * mi)
        else:
            om = -math.expm1(-1.0 / (rate_hz * tau))  # 1 − φ
            pm = -math.expm1(-mi / (rate_hz * tau))  # 1 − φ^m
            var_mean = (mi * (1 + phi) / om - 2 * phi * pm / om**2) / mi**2
            cov = phi * pm**2 / om**2 / mi**2
            out[i] = var_mean - cov
    return sigma**2 * out


def theoretical_adev(
    structure: str, theta: dict, rate_hz: float, taus, quantisation=0.0, flicker_taus=None
):
    """Allan deviation of a composed model at `taus` (whole samples at `rate_hz`), exact for
    the sampled processes: WN σ²/m, RW σ_w²(2m²+1)/(6m), GM from its autocovariance, FL the sum
    of its GM terms (correlation times `flicker_taus`, s), bias 0, quantisation q²/(12m);
    components add in variance. theta holds per-sample parameters."""
    comps = _parse(structure)
    m = np.maximum(1, np.round(np.asarray(taus, dtype=float) * rate_hz)).astype(np.int64)
    mf = m.astype(float)
    avar = np.zeros(m.shape)
    if "WN" in comps:
        avar += theta["sigma_wn"] ** 2 / mf
    if quantisation:
        avar += quantisation_variance(quantisation) / mf
    if "RW" in comps:
        avar += theta["sigma_rw"] ** 2 * (2 * mf * mf + 1) / (6 * mf)
    if "GM" in comps or "2GM" in comps:
        avar += _gm_avar(theta["sigma_gm"], theta["tau_gm"], rate_hz, m)
    if "2GM" in comps:
        avar += _gm_avar(theta["sigma_gm2"], theta["tau_gm2"], rate_hz, m)
    if "FL" in comps:
        if flicker_taus is None:
            raise ValueError("a structure with FL needs its flicker_taus")
        for w, t in zip(flicker_weights(flicker_taus), flicker_taus, strict=True):
            avar += _gm_avar(theta["b_fl"] * math.sqrt(w), t, rate_hz, m)
    return np.sqrt(avar)


# --------------------------------------------------------------------------------------------
# Hypotheses


def _parse(structure: str) -> tuple:
    parts = tuple(p.strip().upper() for p in structure.split("+") if p.strip())
    bad = [p for p in parts if p not in COMPONENTS]
    if bad or not parts:
        raise ValueError(
            f"unknown component(s) {bad} in structure {structure!r}; components are "
            f"{list(COMPONENTS)} joined by '+'"
        )
    if len(set(parts)) != len(parts):
        raise ValueError(f"structure {structure!r} repeats a component")
    if "GM" in parts and "2GM" in parts:
        raise ValueError("use '2GM' alone for two Gauss-Markov terms")
    return parts


def flicker_band(n: int, rate_hz: float, grid: GridSpec | None = None) -> tuple:
    """Correlation times (s) of the FL terms for a record of n samples at `rate_hz`: log-spaced
    at ≤ `fl_per_decade`⁻¹ decade from `fl_tau_min` samples to the record length T (longer
    correlation times are a bias to the record)."""
    g = grid or GridSpec()
    lo, hi = g.fl_tau_min / rate_hz, n / rate_hz
    if not hi > 2 * lo:
        return ()
    k = max(2, math.ceil(g.fl_per_decade * math.log10(hi / lo) - 1e-9) + 1)
    return tuple(float(t) for t in np.geomspace(lo, hi, k))


def structure_params(structure: str) -> tuple:
    """Grid parameter names of a structure, in order."""
    comps = _parse(structure)
    names = []
    if "WN" in comps:
        names.append("sigma_wn")
    if "RW" in comps:
        names.append("sigma_rw")
    if "GM" in comps or "2GM" in comps:
        names += ["sigma_gm", "tau_gm"]
    if "2GM" in comps:
        names += ["sigma_gm2", "tau_gm2"]
    if "FL" in comps:
        names.append("b_fl")
    return tuple(names)


def error_model(
    structure: str, bias_sigma: float = 1.0, quantisation_sd: float = 0.0, flicker_taus=None
):
    """The shaping filter of a structure. State order: bias, random walk, GM(s), flicker terms
    (`flicker_taus`, s: needed with FL)."""
    comps = _parse(structure)
    parts = []
    if "B" in comps:
        parts.append(RandomConstant(bias_sigma))
    if "RW" in comps:
        parts.append(RandomWalk(Param("sigma_rw")))
    if "GM" in comps or "2GM" in comps:
        parts.append(GaussMarkov(Param("sigma_gm"), Param("tau_gm")))
    if "2GM" in comps:
        parts.append(GaussMarkov(Param("sigma_gm2"), Param("tau_gm2")))
    if "FL" in comps:
        if not flicker_taus:
            raise ValueError("a structure with FL needs its flicker_taus (see flicker_band)")
        parts.append(Flicker(Param("b_fl"), flicker_taus))
    if "WN" in comps:
        parts.append(WhiteNoise(Param("sigma_wn")))
    if quantisation_sd > 0:
        parts.append(WhiteNoise(quantisation_sd))
    model = parts[0]
    for p in parts[1:]:
        model = model + p
    return model


def white_sd_estimate(y) -> float:
    """White-noise SD from the Allan variance at 1 and 2 samples, removing a term linear in
    the averaging time (slow components): σ̂² = (4 A(1) − 2 A(2))/3 (A(1) if that is ≤ 0)."""
    _, ad, _ = allan_deviation(y, 1.0, [1.0, 2.0])
    a1, a2 = ad[0] ** 2, ad[1] ** 2
    est = (4 * a1 - 2 * a2) / 3
    return math.sqrt(est if est > 0 else a1)


@dataclasses.dataclass
class GridSpec:
    """Extents of the candidate grids (see the module docstring). The amplitude grids start at
    the record's detectability limit: the smallest amplitude whose spectrum is `kl_min` nats
    (Whittle divergence over the record's Fourier frequencies) away from white noise alone.
    GM+RW / 2GM look-alikes of the nested structures get `lookalike_mass_*` of their
    hypothesis's prior (soft pruning), or are left out with `prune=True`."""

    n_wn: int = 7
    wn_halfwidth: float | None = None  # log half-width; default max(4/√n, 0.02)
    n_rw: int = 17
    rw_crossover: tuple = (1e-3, 0.1)  # legacy (grids before the detectability rule); unused
    n_tau: int | None = None  # GM τ nodes; default: spacing ≤ ×2 over tau_range
    tau_range: tuple = (20.0, 0.02)  # (samples, fraction of the record)
    n_ratio: int = 5  # GM σ nodes per τ
    ratio_range: tuple = (1.0, 10.0)  # legacy; unused
    n_tau2: int = 3  # legacy; 2GM uses the GM τ nodes
    n_ratio2: int = 3  # σ nodes per GM of 2GM
    kl_min: float = 10.0  # detectability limit, nats over the record
    rw_span: float = 40.0  # σ_w upper / lower end
    gm_span: float = 6.0  # σ_gm upper / lower end (per τ)
    tau2_min_ratio: float = 3.5  # 2GM: τ₂ / τ₁ at least this
    # look-alikes: the GM+RW / 2GM nodes within kl_min nats of the WN+B+RW or WN+B+GM family.
    # Soft pruning (default): the look-alikes of a hypothesis hold, together, this prior mass
    # of it (GM+RW / 2GM), the other nodes the rest. None or 0: uniform priors. `prune=True`:
    # leave them out (hard pruning). Why these values: the module docstring.
    lookalike_mass_gmrw: float | None = 1e-3
    lookalike_mass_2gm: float | None = 1e-3
    prune: bool = False
    # flicker (FL): terms from fl_tau_min samples to the record length, fl_per_decade per
    # decade; its amplitude B from the detectability limit up ×fl_span, n_fl log-spaced nodes
    fl_tau_min: float = 10.0
    fl_per_decade: float = 1.0
    n_fl: int = 12
    fl_span: float = 30.0
    # FL+RW nodes within kl_min of WN+B+RW or WN+B+FL share this mass of FL+RW (as above)
    lookalike_mass_flrw: float | None = 1e-3


def _fourier_omegas(n: int) -> np.ndarray:
    """Fourier angular frequencies 2πk/n, k = 1 .. ⌊(n−1)/2⌋ (k = 0 is the bias's)."""
    return 2 * np.pi * np.arange(1, max(2, (n + 1) // 2)) / n


def _spectrum(comp: str, params, rate_hz: float, om) -> np.ndarray:
    """Per-sample spectral density (variance = (1/2π)∫S dω) of WN, RW or GM."""
    if comp == "WN":
        return np.full(om.shape, params**2)
    if comp == "RW":
        return params**2 / (4 * np.sin(om / 2) ** 2)
    if comp == "FL":
        b, taus = params
        return sum(
            _spectrum("GM", (b * math.sqrt(w), t), rate_hz, om)
            for w, t in zip(flicker_weights(taus), taus, strict=True)
        )
    s, tau = params
    phi = math.exp(-1.0 / (rate_hz * tau))
    return s * s * (1 - phi * phi) / (1 - 2 * phi * np.cos(om) + phi * phi)


def whittle_kl(s_true, s_alt) -> float:
    """Expected log-likelihood ratio (nats) of truth vs alternative over a record, Whittle
    approximation: Σ_k (r − 1 − log r), r = S_true/S_alt at the Fourier frequencies."""
    r = np.asarray(s_true) / np.asarray(s_alt)
    return float(np.sum(r - 1 - np.log(r)))


def _kl_bins(n: int, max_bins: int = 400):
    """Fourier frequencies binned in log k (every k up to ~60, then log bins): (ω, weight)."""
    kmax = max(1, (n - 1) // 2)
    ks = np.unique(np.round(np.geomspace(1, kmax, min(kmax, max_bins))).astype(int))
    edges = np.concatenate([[0.5], 0.5 * (ks[1:] + ks[:-1]), [kmax + 0.5]])
    return 2 * np.pi * ks / n, np.diff(edges)


def _family_min_kl(q_spec, p_specs, wts, chunk=2048):
    """min over the rows of p_specs (spectra of a smaller structure's family, truths) of
    KL(p ‖ q) for each row of q_spec (nodes of the bigger structure).

    KL(p ‖ q) = Σ_b w_b (p_b/q_b − 1 − log p_b + log q_b) splits into a matrix product
    (w/q)·p plus per-row and per-member sums, so the M × F divergences cost one matrix
    product and M + F logarithms per bin, not M·F (the terms are O(1) per bin, their sum
    O(10) nats: float64 keeps ~1e-12 of it)."""
    wts = np.asarray(wts, dtype=float)
    p = np.asarray(p_specs, dtype=float)
    lp = np.log(p) @ wts  # (F,)
    tot = float(np.sum(wts))
    out = np.empty(q_spec.shape[0])
    for i in range(0, q_spec.shape[0], chunk):
        q = np.asarray(q_spec[i : i + chunk], dtype=float)
        kl = (wts / q) @ p.T - tot - lp[None, :] + (np.log(q) @ wts)[:, None]
        out[i : i + chunk] = np.min(kl, 1)
    return out


def _min_detectable(spec_of, base, wn_alts, kl_min, lo, hi):
    """Smallest amplitude a in [lo, hi] (bisection in log) with min over the white-noise nodes
    c of KL(base ‖ c² + spec_of(a)) ≥ kl_min (the component cannot hide in the white noise)."""

    def kl(a):
        sa = spec_of(a)
        return min(whittle_kl(base, c * c + sa) for c in wn_alts)

    if kl(hi) < kl_min:
        return hi
    a, b = math.log(lo), math.log(hi)
    for _ in range(40):
        m = 0.5 * (a + b)
        if kl(math.exp(m)) >= kl_min:
            b = m
        else:
            a = m
    return math.exp(b)


def node_spectra(vals: dict, rate_hz: float, om, q_var: float = 0.0, fl_unit=None) -> np.ndarray:
    """(M, F) per-sample spectral densities at angular frequencies `om` of M parameter sets
    (`vals`: {name: (M,)} of grid parameters, per sample at `rate_hz`): WN (+ RW) (+ GM, 2GM)
    (+ FL, whose spectrum is B² × `fl_unit`) + a fixed white `q_var` (quantisation)."""
    m = len(next(iter(vals.values())))
    out = np.full((m, np.size(om)), q_var)
    out += np.asarray(vals["sigma_wn"])[:, None] ** 2
    if "sigma_rw" in vals:
        out += np.asarray(vals["sigma_rw"])[:, None] ** 2 / (4 * np.sin(om / 2) ** 2)
    for a, b in (("sigma_gm", "tau_gm"), ("sigma_gm2", "tau_gm2")):
        if a in vals:
            for j, (sg, tg) in enumerate(zip(vals[a], vals[b], strict=True)):
                out[j] += _spectrum("GM", (sg, tg), rate_hz, om)
    if "b_fl" in vals:
        if fl_unit is None:
            raise ValueError("spectra with FL need its unit spectrum (fl_unit)")
        out += np.asarray(vals["b_fl"])[:, None] ** 2 * np.asarray(fl_unit)[None, :]
    return out


def lookalike_nodes(node_specs, family_specs, wts, kl_min: float) -> np.ndarray:
    """(M,) bool: the nodes (rows of `node_specs`, binned spectra) within `kl_min` nats
    (Whittle, weights `wts`) of some member of any of the smaller families (`family_specs`,
    arrays of spectra): the bigger structure's look-alikes of a nested smaller one."""
    far = np.ones(node_specs.shape[0], bool)
    for fam in family_specs:
        far &= _family_min_kl(node_specs, fam, wts) >= kl_min
    return ~far


def lookalike_log_prior(look, mass: float) -> np.ndarray:
    """Node log-weights: the `look` nodes share `mass` uniformly, the others 1 − mass
    (normalised: logsumexp = 0). Needs at least one node of each kind."""
    look = np.asarray(look, bool)
    n_look, n_rest = int(look.sum()), int((~look).sum())
    if not (n_look and n_rest and 0 < mass < 1):
        raise ValueError("need look-alike and other nodes and 0 < mass < 1")
    return np.where(look, math.log(mass / n_look), math.log1p(-mass) - math.log(n_rest))


def candidate_hypotheses(
    data,
    rate_hz: float,
    structures: Sequence[str] = CANDIDATES,
    *,
    quantisation: float | None = None,
    grid: GridSpec | None = None,
    notes: list | None = None,
    lookalikes: dict | None = None,
) -> list[Hypothesis]:
    """The candidate error structures with log-spaced grids from the data's scale and rate.

    `data`: the record the bank will see (already decimated), NaN = missing. `quantisation`:
    LSB of the (decimated) record's white quantisation, given as its per-sample SD² =
    q²/12 (pass q; for a record decimated by N pass q/√N). Structures whose grid cannot be
    built are left out, with a line in `notes`. `lookalikes` (a dict), when given, receives
    for each soft-pruned structure a zero-argument callable that builds its
    `LookalikeDensity` (for `grid_prior`; built on demand, as it draws the prior: seconds).
    """
    g = grid or GridSpec()
    y = as_real_record(data, "data")
    fin = y[np.isfinite(y)]
    n = int(fin.size)
    if n < 10:
        raise ValueError(f"record too short: {n} finite samples (need at least 10)")
    f = check_rate(rate_hz, "rate_hz")
    T = y.shape[0] / f
    sd = float(np.std(fin))
    bias_sigma = 10.0 * (abs(float(np.mean(fin))) + sd) + 1e-12
    check_quantisation(quantisation)
    s_hat = white_sd_estimate(y)
    if not s_hat > 0:
        const = " (every finite sample is " + f"{fin[0]:g})" if np.all(fin == fin[0]) else ""
        raise ValueError(
            f"data has no noise: its Allan deviation at one sample is {s_hat:g}{const} (0, or "
            "no pair of adjacent samples present); a static sensor record has white noise: "
            "check the file, --key/--column, or the units"
        )
    q_sd = 0.0
    if quantisation:
        q_var = quantisation_variance(quantisation)
        if s_hat**2 <= 4 * q_var:
            raise ValueError(
                f"quantisation step {quantisation:g} is not small against the white noise SD "
                f"{s_hat:.3g}: rounding error is then not white; leave --quantisation out"
            )
        q_sd = math.sqrt(q_var)
        s_hat = math.sqrt(s_hat**2 - q_var)
    w = g.wn_halfwidth if g.wn_halfwidth is not None else max(4 / math.sqrt(n), 0.02)
    wn_axis = s_hat * np.exp(np.linspace(-w, w, g.n_wn))
    om = _fourier_omegas(n)
    q_var = q_sd**2
    base = np.full(om.shape, s_hat**2 + q_var)  # the record's white part (incl. quantisation)
    wn_alts = np.sqrt(wn_axis**2 + q_var)
    # RW: lower end at the detectability limit, upper = rw_span × lower
    rw_lo = _min_detectable(
        lambda a: _spectrum("RW", a, f, om), base, wn_alts, g.kl_min, 1e-8 * s_hat, 10 * s_hat
    )
    rw_axis = np.geomspace(rw_lo, rw_lo * g.rw_span, g.n_rw)
    t_lo, t_hi = g.tau_range[0] / f, g.tau_range[1] * T
    n_tau = g.n_tau or (max(2, math.ceil(math.log2(t_hi / t_lo) - 1e-9) + 1) if t_hi > t_lo else 2)
    tau_axis = np.geomspace(t_lo, t_hi, n_tau) if t_hi > 2 * t_lo else np.array([])
    gm_sigma = {}  # τ → σ nodes (lower end at the detectability limit)
    for tau in tau_axis:
        lo = _min_detectable(
            lambda a, tau=tau: _spectrum("GM", (a, tau), f, om),
            base,
            wn_alts,
            g.kl_min,
            1e-6 * s_hat,
            100 * s_hat,
        )
        gm_sigma[float(tau)] = np.geomspace(lo, lo * g.gm_span, g.n_ratio)
    om_b, wts = _kl_bins(n)  # binned Fourier frequencies for the look-alike divergences
    fl_taus = flicker_band(y.shape[0], f, g)
    fl_axis = np.array([])
    if fl_taus:
        fl_unit = _spectrum("FL", (1.0, fl_taus), f, om)  # FL's spectrum is B² × this
        fl_unit_b = _spectrum("FL", (1.0, fl_taus), f, om_b)
        fl_lo = _min_detectable(
            lambda a: a * a * fl_unit,
            base,
            wn_alts,
            g.kl_min,
            1e-6 * s_hat,
            100 * s_hat,
        )
        fl_axis = np.geomspace(fl_lo, fl_lo * g.fl_span, g.n_fl)
    notes = notes if notes is not None else []
    # nested families (truths of the smaller structures) on fine grids, in binned spectra
    fam_wn = s_hat * np.exp(np.linspace(-w, w, 5))
    masses = {}
    for key in ("lookalike_mass_gmrw", "lookalike_mass_2gm", "lookalike_mass_flrw"):
        masses[key] = float(getattr(g, key) or 0.0)
        if not 0.0 <= masses[key] < 1.0:
            raise ValueError(f"GridSpec.{key} must lie in [0, 1), got {getattr(g, key)}")
    sort_out = g.prune or max(masses.values()) > 0  # look-alike nodes are needed
    fam_rw = np.geomspace(rw_lo, rw_lo * g.rw_span, 20) if sort_out else np.array([])
    if tau_axis.size and sort_out:
        fam_tau = np.geomspace(t_lo, t_hi, 13)
        all_s = np.concatenate(list(gm_sigma.values()))
        fam_s = np.geomspace(all_s.min(), all_s.max(), 16)
    if fl_taus and sort_out:
        fam_fl = np.geomspace(fl_axis[0], fl_axis[-1], 20)
    white_p = fam_wn[:, None] ** 2 + q_var

    def family(kind: str) -> np.ndarray:
        """Spectra of a smaller structure's (continuous) family: WN+RW, WN+GM or WN+FL."""
        if kind == "RW":
            extra = fam_rw[:, None] ** 2 / (4 * np.sin(om_b / 2) ** 2)
        elif kind == "FL":
            extra = fam_fl[:, None] ** 2 * fl_unit_b[None, :]
        else:
            extra = np.stack([_spectrum("GM", (a, t), f, om_b) for a in fam_s for t in fam_tau])
        return (white_p[:, None, :] + extra[None, :, :]).reshape(-1, om_b.size)

    hyps = []
    for s in structures:
        comps = _parse(s)
        grid_axes: dict = {}
        if "WN" in comps:
            grid_axes["sigma_wn"] = wn_axis
        if "RW" in comps:
            grid_axes["sigma_rw"] = rw_axis
        if "GM" in comps or "2GM" in comps:
            if not t_hi > 2 * t_lo:
                notes.append(
                    f"{s} left out: record of {T:.4g} s too short for its τ range "
                    f"[{t_lo:.3g} s, {t_hi:.3g} s]"
                )
                continue
            if "2GM" in comps:
                pairs = [
                    (a, b) for a in tau_axis for b in tau_axis if b >= a * g.tau2_min_ratio * 0.999
                ]
                if not pairs:
                    notes.append(f"{s} left out: record of {T:.4g} s too short for two GM τ")
                    continue
                cols = {k: [] for k in ("sigma_gm", "tau_gm", "sigma_gm2", "tau_gm2")}
                for a, b in pairs:
                    sa = np.geomspace(gm_sigma[float(a)][0], gm_sigma[float(a)][-1], g.n_ratio2)
                    sb = np.geomspace(gm_sigma[float(b)][0], gm_sigma[float(b)][-1], g.n_ratio2)
                    for x in sa:
                        for y2 in sb:
                            cols["sigma_gm"].append(x)
                            cols["tau_gm"].append(a)
                            cols["sigma_gm2"].append(y2)
                            cols["tau_gm2"].append(b)
                gm = {k: np.asarray(v) for k, v in cols.items()}
            else:
                sg = np.concatenate([gm_sigma[float(t)] for t in tau_axis])
                tg = np.repeat(tau_axis, g.n_ratio)
                gm = {"sigma_gm": sg, "tau_gm": tg}
            grid_axes.update(gm)
        if "FL" in comps:
            if not fl_taus:
                notes.append(f"{s} left out: record of {T:.4g} s too short for a flicker band")
                continue
            grid_axes["b_fl"] = fl_axis
        h = _hypothesis(s, grid_axes, bias_sigma, q_sd, fl_taus)
        smaller = []
        if sort_out and "RW" in comps and ("GM" in comps or "2GM" in comps):
            smaller, mass_key = ["RW", "GM"], "lookalike_mass_gmrw"
        elif sort_out and "RW" in comps and "FL" in comps:
            smaller, mass_key = ["RW", "FL"], "lookalike_mass_flrw"
        elif sort_out and "2GM" in comps:
            smaller, mass_key = ["GM"], "lookalike_mass_2gm"
        mass = masses[mass_key] if smaller else 0.0
        if smaller and (g.prune or mass > 0):
            vals = {k: np.asarray(v) for k, v in h.nodes().items()}
            fam_specs = [family(k) for k in smaller]
            look = lookalike_nodes(
                node_spectra(vals, f, om_b, q_var, fl_unit_b if fl_taus else None),
                fam_specs,
                wts,
                g.kl_min,
            )
            fams = " or ".join("WN+B+" + k for k in smaller)
            n_look = int(look.sum())
            if g.prune:
                if n_look:
                    notes.append(
                        f"{s}: {n_look} of {look.size} nodes within {g.kl_min:g} nats of "
                        f"{fams} left out"
                    )
                if n_look == look.size:
                    notes.append(f"{s} left out: no node detectable against its nested structures")
                    continue
                h = Hypothesis(
                    error_model(s, bias_sigma, q_sd, fl_taus),
                    Nodes({k: v[~look] for k, v in vals.items()}),
                    name=s,
                )
            elif 0 < n_look < look.size:
                h = Hypothesis(
                    error_model(s, bias_sigma, q_sd, fl_taus),
                    Nodes(vals),
                    prior=lookalike_log_prior(look, mass),
                    name=s,
                )
                notes.append(
                    f"{s}: {n_look} of {look.size} nodes within {g.kl_min:g} nats of {fams} "
                    f"share prior mass {mass:g}"
                )
                if lookalikes is not None:  # built on demand (it draws the prior)
                    lookalikes[s] = functools.partial(
                        lookalike_density, h, mass, fam_specs, om_b, wts, q_var, f, g.kl_min,
                        fl_unit_b if fl_taus else None,
                    )  # fmt: skip
            elif n_look:
                notes.append(f"{s}: every node is within {g.kl_min:g} nats of {fams} (uniform)")
        hyps.append(h)
    if not hyps:
        raise ValueError("no candidate structure can be built for this record; " + "; ".join(notes))
    if len(hyps) == 1 and len(structures) > 1:
        notes.append(f"only {hyps[0].name} could be built: its probability is 1 by construction")
    return hyps


def _hypothesis(structure, axes: dict, bias_sigma, q_sd, fl_taus=()) -> Hypothesis:
    """Product of the per-component node lists as one explicit node list (uniform prior)."""
    names = structure_params(structure)
    groups = []  # tuples of names that vary together
    seen = set()
    for k in names:
        if k in seen:
            continue
        if k.startswith(("sigma_gm", "tau_gm")):
            grp = tuple(x for x in names if x.startswith(("sigma_gm", "tau_gm")))
        else:
            grp = (k,)
        seen.update(grp)
        groups.append(grp)
    sizes = [len(axes[grp[0]]) for grp in groups]
    idx = np.meshgrid(*[np.arange(s) for s in sizes], indexing="ij")
    values = {}
    for grp, ii in zip(groups, idx, strict=True):
        for k in grp:
            values[k] = np.asarray(axes[k])[ii.reshape(-1)]
    model = error_model(structure, bias_sigma, q_sd, fl_taus)
    return Hypothesis(model, Nodes({k: values[k] for k in names}), name=structure)


# --------------------------------------------------------------------------------------------
# Continuous posterior of the parameters (refinement)


class LookalikeDensity(eqx.Module):
    """The soft pruning as a continuous prior factor (`grid_prior(h, lookalike)`): θ → log of
    the factor by which a structure's log-uniform prior density is lowered where its spectrum
    lies within `kl_min` nats (Whittle, binned Fourier frequencies) of a member of a nested
    smaller family, and raised elsewhere, so that the look-alike region holds `mass` of the
    prior, as the look-alike nodes do on the grid, and the density stays normalised. The
    region's edge is smoothed over `width` nats of divergence, s(θ) = logistic((kl_min −
    min KL)/width), so the optimiser of the refined posterior sees a slope, not a cliff: the
    log factor is rest + s (look − rest), log-linear in s so that the edge stays at `kl_min`
    (a factor linear in s would keep e^rest far into the region, to about kl_min −
    width·(rest − look)). The two levels are the grid's (`lookalike_density`): look − rest =
    log(mass / A) − log((1 − mass) / (1 − A)), A the region's share of the log-uniform
    prior, and rest normalises the density."""

    families: tuple  # arrays (F, B): binned spectra of the nested families' members
    om: jnp.ndarray  # (B,) binned angular frequencies (rad per sample)
    wts: jnp.ndarray  # (B,) Fourier frequencies per bin
    fl_unit: jnp.ndarray | None  # (B,) FL's spectrum per unit B², when the structure has FL
    log_look: jnp.ndarray  # log factor deep inside the look-alike region
    log_rest: jnp.ndarray  # log factor far from it
    q_var: float = eqx.field(static=True)
    rate_hz: float = eqx.field(static=True)
    kl_min: float = eqx.field(static=True)
    width: float = eqx.field(static=True, default=1.0)
    family_wlogp: tuple | None = None  # per family (F,): Σ_b w_b log p_b of its members

    def spectrum(self, theta):
        """(B,) per-sample spectral density of the structure at θ (jnp: differentiable)."""
        om = self.om
        s = jnp.full(om.shape, self.q_var) + theta["sigma_wn"] ** 2
        if "sigma_rw" in theta:
            s = s + theta["sigma_rw"] ** 2 / (4 * jnp.sin(om / 2) ** 2)
        for a, b in (("sigma_gm", "tau_gm"), ("sigma_gm2", "tau_gm2")):
            if a in theta:
                phi = jnp.exp(-1.0 / (self.rate_hz * theta[b]))
                s = s + theta[a] ** 2 * (1 - phi**2) / (1 - 2 * phi * jnp.cos(om) + phi**2)
        if "b_fl" in theta:
            s = s + theta["b_fl"] ** 2 * self.fl_unit
        return s

    def min_kl(self, theta):
        """min over the nested families' members p of KL(p ‖ structure at θ), nats: Σ_b w_b
        (p_b/q_b − 1 − log p_b + log q_b) as p·(w/q) − Σw − Σ_b w_b log p_b + Σ_b w_b log q_b,
        a matrix-vector product with the members' log sums precomputed (`family_wlogp`)."""
        q = self.spectrum(theta)
        wq = self.wts / q
        c = jnp.sum(self.wts * jnp.log(q)) - jnp.sum(self.wts)
        wlogp = self.family_wlogp
        if wlogp is None:
            wlogp = tuple(jnp.log(f) @ self.wts for f in self.families)
        out = jnp.inf
        for fam, lp in zip(self.families, wlogp, strict=True):
            out = jnp.minimum(out, jnp.min(fam @ wq - lp) + c)
        return out

    def share_of(self, min_kl):
        """s in [0, 1] at a divergence `min_kl`: how far inside the region (smoothed edge)."""
        return jax.nn.sigmoid((self.kl_min - min_kl) / self.width)

    def share(self, theta):
        """s(θ) in [0, 1]: how far θ is inside the look-alike region (smoothed edge)."""
        return self.share_of(self.min_kl(theta))

    def __call__(self, theta):
        return self.log_rest + self.share(theta) * (self.log_look - self.log_rest)


def lookalike_density(
    h: Hypothesis, mass: float, families, om, wts, q_var, rate_hz, kl_min, fl_unit=None,
    n_draws: int = 32768, seed: int = 0,
) -> LookalikeDensity:  # fmt: skip
    """The `LookalikeDensity` of candidate `h`, its look-alikes (of the nested `families`'
    binned spectra) holding `mass` of its prior. The expectations under `grid_prior(h)` that
    set its two levels are taken over about `n_draws` draws of that prior, stratified: as many
    in each node's cell (cells of equal prior mass tiling the support), seeded, so the
    density is reproducible."""
    if not 0 < mass < 1:
        raise ValueError(f"need 0 < mass < 1, got {mass}")
    dens = LookalikeDensity(
        families=tuple(jnp.asarray(f) for f in families),
        om=jnp.asarray(om),
        wts=jnp.asarray(wts),
        fl_unit=None if fl_unit is None else jnp.asarray(fl_unit),
        log_look=jnp.asarray(0.0),
        log_rest=jnp.asarray(0.0),
        q_var=float(q_var),
        rate_hz=float(rate_hz),
        kl_min=float(kl_min),
        family_wlogp=tuple(jnp.asarray(np.log(np.asarray(f)) @ np.asarray(wts)) for f in families),
    )
    base = grid_prior(h)
    rng = np.random.default_rng(seed)
    nodes = {k: np.log(np.asarray(v, dtype=float)) for k, v in h.nodes().items()}
    reps = max(1, -(-n_draws // h.num_nodes))
    # stratified: `reps` points in every node's cell. Each parameter is uniform in log θ on
    # [lo, hi] (σ_gm's depending on its τ) cut in equal cells with the nodes at their middles:
    # a node's relative position in its cell is jittered, then mapped onto [lo, hi] at the
    # point's own (jittered) τ, so the strata tile the support with equal prior mass.
    U, order = {}, sorted(nodes, key=lambda k: base.tau_of[k] is not None)
    for k in order:
        v = np.repeat(nodes[k], reps)
        tk = base.tau_of[k]
        if tk is None:
            lo, hi = float(base.lo[k]), float(base.hi[k])
            lo0, hi0 = lo, hi
        else:
            lt = np.asarray(base.log_tau[k])
            lo0 = np.interp(np.repeat(nodes[tk], reps), lt, np.asarray(base.lo[k]))
            hi0 = np.interp(np.repeat(nodes[tk], reps), lt, np.asarray(base.hi[k]))
            lo = np.interp(U[tk], lt, np.asarray(base.lo[k]))
            hi = np.interp(U[tk], lt, np.asarray(base.hi[k]))
        one = np.unique(nodes[k] if tk is None else nodes[k][nodes[tk] == nodes[tk][0]])
        cells = one.size  # equal cells, one per node, tile [lo, hi]
        pos = (v - lo0) / (hi0 - lo0) + (rng.uniform(size=v.size) - 0.5) / cells
        U[k] = lo + pos * (hi - lo)
    th = {k: jnp.asarray(np.exp(U[k])) for k in nodes}
    # the points are draws of the prior itself: equal weights (0 where one falls outside the
    # support). For 2GM the cells tile its τ pairs' cells (τ₂ ≥ 3.5 τ₁), not the whole
    # τ₂ > τ₁ support: pairs closer than that are a single GM's look-alikes, of ~0 factor.
    w = np.isfinite(np.asarray(jax.vmap(base)(th))).astype(float)
    mk = np.asarray(jax.lax.map(dens.min_kl, th, batch_size=512))
    s = np.asarray(dens.share_of(jnp.asarray(mk)))
    w = w / np.sum(w)
    a = float(np.sum(w * (mk < dens.kl_min)))
    if not 0 < a < 1:
        raise ValueError(f"{h.name}: the look-alike region holds {a:g} of the prior")
    d = math.log(mass / a) - math.log1p(-mass) + math.log1p(-a)  # look − rest
    rest = -math.log(float(np.sum(w * np.exp(s * d))))  # E[factor] = 1
    return eqx.tree_at(
        lambda x: (x.log_look, x.log_rest),
        dens,
        (jnp.asarray(rest + d), jnp.asarray(rest)),
    )


class GridPrior(eqx.Module):
    """The continuous prior a candidate grid stands for (`grid_prior`): log-uniform on every
    parameter over its nodes' span widened by half a node step at each end, the GM σ span
    depending on its τ (the per-τ σ nodes' span, interpolated linearly in log τ), and τ₂ > τ₁
    for 2GM. θ → log pdf in θ (−∞ outside the support). The look-alike masses of the soft
    pruning are not in it: it is the structure's prior for its parameters once it is the one
    decided, where the posterior lies on its main nodes."""

    lo: dict  # name -> log lower edge (scalar, or per τ node)
    hi: dict
    log_tau: dict  # name -> log τ nodes its edges refer to (σ_gm*), else a dummy
    tau_of: dict = eqx.field(static=True)  # name -> its τ parameter's name, or None
    ordered: tuple = eqx.field(static=True)  # (τ₁, τ₂) name pairs with τ₂ > τ₁
    lookalike: LookalikeDensity | None = None  # the soft pruning's factor, when asked

    def _log_uniform(self, theta):
        """(log pdf of the log-uniform part, inside the support)."""
        out = jnp.zeros(())
        inside = jnp.asarray(True)
        for k in self.lo:
            x = jnp.log(theta[k])
            lo, hi = self.lo[k], self.hi[k]
            if self.tau_of[k] is not None:
                lt = jnp.log(theta[self.tau_of[k]])
                lo = jnp.interp(lt, self.log_tau[k], lo)
                hi = jnp.interp(lt, self.log_tau[k], hi)
            inside = inside & (x >= lo) & (x <= hi)
            out = out - x - jnp.log(hi - lo)
        for a, b in self.ordered:
            inside = inside & (theta[b] > theta[a])
        return out, inside

    def support(self, theta):
        """Whether θ lies in the support (without the look-alike factor's cost)."""
        return self._log_uniform(theta)[1]

    def __call__(self, theta):
        out, inside = self._log_uniform(theta)
        if self.lookalike is not None:
            out = out + self.lookalike(theta)
        return jnp.where(inside, out, -jnp.inf)


def _log_span(values) -> tuple:
    """log of the outer cell edges of log-spaced nodes (`refine`'s cells; ±5 % for one node)."""
    from .refine import _cell_edges

    xs = np.unique(np.asarray(values, dtype=float))
    lo, hi = _cell_edges(xs) if xs.size > 1 else (xs[0] / 1.05, xs[0] * 1.05)
    return math.log(lo), math.log(hi)


def grid_prior(h: Hypothesis, lookalike: LookalikeDensity | None = None) -> GridPrior:
    """The `GridPrior` of a candidate hypothesis (from its node list); with `lookalike` (from
    `candidate_hypotheses(..., lookalikes=)`) the soft pruning's factor is in it, so that the
    look-alikes of a nested structure hold the same small mass as on the grid."""
    nodes = {k: np.asarray(v, dtype=float) for k, v in h.nodes().items()}
    if any(np.any(v <= 0) for v in nodes.values()):
        raise ValueError(f"{h.name}: grid_prior needs positive parameters")
    lo, hi, log_tau, tau_of = {}, {}, {}, {}
    for k, v in nodes.items():
        tk = "tau_gm" + k[len("sigma_gm") :] if k.startswith("sigma_gm") else None
        if tk is not None and tk in nodes:
            taus = np.unique(nodes[tk])
            e = np.array([_log_span(v[nodes[tk] == t]) for t in taus])
            lo[k], hi[k] = jnp.asarray(e[:, 0]), jnp.asarray(e[:, 1])
            log_tau[k], tau_of[k] = jnp.asarray(np.log(taus)), tk
        else:
            a, b = _log_span(v)
            lo[k], hi[k], log_tau[k], tau_of[k] = jnp.asarray(a), jnp.asarray(b), jnp.zeros(1), None
    ordered = (("tau_gm", "tau_gm2"),) if "tau_gm2" in nodes else ()
    return GridPrior(lo, hi, log_tau, tau_of, ordered, lookalike)


@dataclasses.dataclass
class ParameterRefinement:
    """The refined (continuous) posterior of one structure's parameters (`refine_parameters`).
    status: "refined" (Laplace region), "truncated" (no Laplace region inside the prior's
    support: the posterior on a local grid cut to it), or why the grid's posterior stands
    (refine's statuses)."""

    structure: str
    status: str
    message: str
    theta: dict | None  # posterior mean (per sample), refined grid
    theta_sd: dict | None
    bias: dict | None  # posterior mean and SD of the bias state, deg/s
    map_theta: dict | None
    laplace_sd: dict | None
    num_nodes: int
    wall_s: float
    log_evidence: float | None = None  # log p(record | structure) on the refined nodes

    @property
    def refined(self) -> bool:
        from .refine import REFINED_STATUSES

        return self.status in REFINED_STATUSES


def refine_parameters(
    h: Hypothesis,
    y,
    rate_hz: float,
    *,
    log_weights=None,
    num_nodes: int | None = None,
    fallback: str | None = "grid",
    lookalike: LookalikeDensity | None = None,
) -> ParameterRefinement:
    """The posterior of a structure's parameters off its grid: `adaptive_jax.refine` lays a
    Gauss–Hermite grid (`num_nodes` per axis: 5 up to 4 parameters, 3 beyond) over the Laplace
    approximation of p(θ | record) under the `grid_prior`, and the bank re-run on it gives the
    posterior mean and SD. A grid node spacing wider than the posterior leaves the grid's
    posterior on the nearest node, with the grid's SD, not the record's; the refined one is
    the record's. Where the posterior presses against the edge of the grid's support (a τ at
    the end of its range) there is no Laplace region: with `fallback="grid"` (default) the
    posterior is then followed on a local midpoint grid clipped to the support (5 cells per
    axis up to 4 parameters, 4 beyond; status "truncated"); None keeps the grid's posterior.
    `log_weights`: the coarse run's final node log-weights (else evaluated). `lookalike`: the
    soft pruning's factor in the prior (`grid_prior`), as the refined evidences use it."""
    from ._bank import run_bank
    from .refine import refine

    t0 = time.perf_counter()
    y = jnp.asarray(y, dtype=float)
    n = y.shape[0]
    ts = jnp.arange(1, n + 1) / rate_hz
    d = len(h.names)
    nn = num_nodes or (5 if d <= 4 else 3)
    prior = grid_prior(h, lookalike)
    new, rep = refine(
        [h], y, ts, priors=[prior], num_nodes=nn,
        coarse=None if log_weights is None else [log_weights],
        fallback=fallback, fallback_nodes=5 if d <= 4 else 4,
    )  # fmt: skip
    e = rep[0]
    if not e.refined:
        return ParameterRefinement(
            h.name, e.status, e.message, None, None, None, e.map_theta, e.laplace_sd,
            e.num_nodes, time.perf_counter() - t0,
        )  # fmt: skip
    res = run_bank(new, y, ts, save_every=n)
    r = res[h.name]
    theta = {k: float(v[-1]) for k, v in r["theta_mean"].items()}
    theta_sd = {k: float(v[-1]) for k, v in r["theta_sd"].items()}
    xm, xc = np.asarray(r["x_mean"][-1]), np.asarray(r["x_cov"][-1])
    bias = (
        {"bias_deg_s": float(xm[0]), "bias_sd_deg_s": float(math.sqrt(max(xc[0, 0], 0)))}
        if "B" in _parse(h.name)
        else {}
    )
    return ParameterRefinement(
        h.name, e.status, e.message, theta, theta_sd, bias, e.map_theta, e.laplace_sd,
        e.num_nodes, time.perf_counter() - t0, float(res.log_evidence[-1, 0]),
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Identification


@dataclasses.dataclass
class Identification:
    """Result of `identify` (all arrays numpy). Per-sample parameters refer to `rate_hz` (the
    rate after decimation); `physical` holds them in the usual units."""

    structures: list
    rate_hz: float
    raw_rate_hz: float
    decimate: int
    n_samples: int
    n_missing: int
    time_s: np.ndarray  # (S,) time of the saved steps from the record start
    probabilities: np.ndarray  # (S, K)
    decided: str | None  # above the threshold at the end of the record
    decided_time_s: float | None  # start of its final stretch above the threshold
    best: str
    theta: dict  # per structure: {name: mean} at the end (per sample, rate_hz)
    theta_sd: dict
    physical: dict  # per structure: {name: mean}, {name_sd: sd} in the usual units
    bias: dict  # per structure: posterior mean and SD of the bias state, deg/s
    quantisation_sd: float
    notes: list
    first_crossing: str | None = None  # the first structure to pass the threshold (may lose)
    first_crossing_time_s: float | None = None
    flicker_taus: tuple = ()  # correlation times (s) of the FL terms, when FL is a candidate
    # the decided (else best) structure's parameters off the grid (`refine_parameters`): when
    # refined, theta / theta_sd / physical / bias of that structure are the refined ones and
    # the grid's are kept here
    refinement: ParameterRefinement | None = None
    grid_theta: dict | None = None
    grid_theta_sd: dict | None = None
    # the end-of-record probabilities the decision used, from the close candidates' refined
    # evidences; None: the grid's, probabilities[-1]
    final_probabilities: np.ndarray | None = None  # (K,)
    log_evidence: np.ndarray | None = None  # (K,) the refined log p(record | structure)
    decimation: DecimationChoice | None = None  # how the factor was read (decimate_by=None)

    @property
    def evidence(self) -> str:
        """Where the decision's end-of-record probabilities came from: "grid" or "refined"."""
        return "grid" if self.final_probabilities is None else "refined"

    def p_end(self, structure: str) -> float:
        """A structure's probability at the end of the record (the one the decision uses)."""
        p = self.probabilities[-1] if self.final_probabilities is None else self.final_probabilities
        return float(p[self.structures.index(structure)])

    def message(self) -> str:
        p_best = self.p_end(self.best)
        lost = ""
        if self.first_crossing is not None and (
            self.first_crossing != self.decided or self.first_crossing_time_s != self.decided_time_s
        ):
            lost = (
                f" ({self.first_crossing} first passed it at t = "
                f"{self.first_crossing_time_s:.4g} s but fell back)"
            )
        how = "; end-of-record probabilities from refined evidences" * (self.evidence != "grid")
        if self.decided is not None:
            return (
                f"decided: {self.decided} (probability > threshold from t = "
                f"{self.decided_time_s:.4g} s to the end, {self.time_s[-1]:.4g} s; "
                f"final probability {p_best:.4f}{how}){lost}"
            )
        return (
            f"no decision: no structure is above the threshold at the end of the record "
            f"({self.time_s[-1]:.4g} s){lost}; most probable {self.best} with probability "
            f"{p_best:.3f}{how}"
        )

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["time_s"] = self.time_s.tolist()
        d["probabilities"] = {
            s: self.probabilities[:, k].tolist() for k, s in enumerate(self.structures)
        }
        d["evidence"] = self.evidence
        d["final_probabilities"] = {s: self.p_end(s) for s in self.structures}
        d["grid_final_probabilities"] = {
            s: float(self.probabilities[-1, k]) for k, s in enumerate(self.structures)
        }
        if self.log_evidence is not None:
            d["log_evidence"] = dict(zip(self.structures, self.log_evidence.tolist(), strict=True))
        d["message"] = self.message()
        if self.decimation is not None:
            d["decimation"] = self.decimation.to_dict()
        return d


def even_chunks(n: int, n_saves: int, chunks=(8, 7, 9, 6, 10, 5, 11, 12, 4, 13, 14, 15, 16, 3)):
    """(save_every, chunk_size) that split n steps into equal time chunks (`chunks` tried in
    turn), so one compiled chunk serves the whole record (an unequal last chunk compiles
    again), with save_every a divisor of the chunk between n/(4 n_saves) and n/n_saves; None
    where n has no such split."""
    top = max(1, n // max(1, n_saves))
    low = max(1, n // (4 * max(1, n_saves)))
    for k in chunks:
        if n % k:
            continue
        c = n // k
        divs = [d for d in range(low, top + 1) if c % d == 0]
        if divs:
            return max(divs), c
    return None


def identify(
    data,
    rate_hz: float,
    structures: Sequence[str] = CANDIDATES,
    *,
    decimate_by: int | None = 1,
    quantisation: float | None = None,
    threshold: float = 0.99,
    grid: GridSpec | None = None,
    n_saves: int = 200,
    chunk_size: int | None = None,
    hypotheses: Sequence[Hypothesis] | None = None,
    refine: bool = True,
    evidence: str = "auto",
    screen: float = 30.0,
    progress=None,
) -> Identification:
    """Run the bank of candidate error structures over a static record.

    data: (n,) rate samples at `rate_hz` (NaN = missing); averaged in blocks of `decimate_by`
    first; `decimate_by=None`: the factor is read from the record (`choose_decimation`: the
    largest that keeps the white-noise region and the lowest GM τ node), said in `notes` and
    kept in `Identification.decimation`. `progress`: a callable (done, total) called with
    (0, total) as the bank's run starts and after each of its time chunks.

    Bad input fails early, naming the argument: `rate_hz` not finite and > 0, `data` not
    1-D, complex or not numeric (`TypeError`), ±inf samples (mark missing ones NaN), values
    whose squares overflow float64, a record without noise (constant), `quantisation` not
    finite and ≥ 0 (0 or None: none), `threshold` outside (0, 1].

    `quantisation`: the raw LSB (its q²/12 enters as a fixed white term, scaled 1/N by the
    averaging). About `n_saves` summaries are kept; long records go through the bank in
    time chunks of `chunk_size` steps (default: 50 saves' worth, a multiple of save_every).
    `refine` (default): the decided structure's parameters (the most probable one's when none
    is decided) come from its refined, continuous posterior (`refine_parameters`), not from
    the grid's nodes. `evidence`: where the end-of-record structure probabilities, and so the
    decision, come from. "grid": the bank's nodes. "refined": every candidate whose grid
    log-evidence is within `screen` nats of the best is refined (`refined_log_evidence`:
    `refine_parameters` under `grid_prior` with the soft pruning's look-alike factor) and its
    evidence taken on the refined nodes; a coarse grid underestimates it where the posterior
    is narrower than its cells (most for the five-parameter 2GM, by up to 9 nats on the
    ADIS16405 records). "auto" (default): the grid's where they decide, the refined ones where
    they do not (no structure above `threshold`), so a grid decision stands and the refinement
    is paid for only on undecided records. The probabilities over time are the grid's.
    """
    import jax.numpy as jnp

    from ._bank import run_bank

    rate_hz = check_rate(rate_hz, "rate_hz")
    y_raw = as_real_record(data, "data")
    check_quantisation(quantisation)
    if not (isinstance(threshold, int | float | np.floating) and 0 < threshold <= 1):
        raise ValueError(f"threshold must be a probability in (0, 1], got {threshold!r}")
    fin = y_raw[np.isfinite(y_raw)]
    big = float(np.max(np.abs(fin))) if fin.size else 0.0
    if not big * big * max(1, y_raw.size) < 1e300:
        raise ValueError(
            f"data reaches {big:.3g}: its squares overflow float64 in the filters; rescale "
            "the record (e.g. to deg/s)"
        )
    notes: list = []
    decimation = None
    if decimate_by is None:
        decimation = choose_decimation(y_raw, rate_hz, grid=grid)
        nr = decimation.factor
        for k in range(nr, max(1, int(0.9 * nr)) - 1, -1):  # the rule is not sharp to 10 %
            if nr > 1 and n_saves > 50 and even_chunks(y_raw.shape[0] // k, n_saves):
                decimation = dataclasses.replace(decimation, factor=k, rule_factor=nr)
                break
        decimate_by = decimation.factor
        notes.append(decimation.reason)
    y = decimate(y_raw, decimate_by)
    f = float(rate_hz) / decimate_by
    n = y.shape[0]
    n_missing = int(np.sum(~np.isfinite(y)))
    if n - n_missing < 10:
        raise ValueError(
            f"record too short: {n - n_missing} finite samples after decimation by "
            f"{decimate_by} (need at least 10)"
        )
    q = quantisation / math.sqrt(decimate_by) if quantisation else None
    if evidence not in ("grid", "refined", "auto"):
        raise ValueError(f"evidence must be 'grid', 'refined' or 'auto', got {evidence!r}")
    hyps = list(hypotheses) if hypotheses is not None else None
    lookalikes: dict = {}
    if hyps is None:
        hyps = candidate_hypotheses(
            y, f, structures, quantisation=q, grid=grid, notes=notes, lookalikes=lookalikes
        )
    names = [h.name for h in hyps]
    fl_taus = flicker_taus_of(hyps)
    save_every = max(1, n // max(1, n_saves))
    even = even_chunks(n, n_saves) if chunk_size is None and n_saves > 50 else None
    if even is not None:
        save_every, chunk_size = even
    elif chunk_size is None:
        chunk_size = save_every * 50
    chunk_size = max(save_every, chunk_size // save_every * save_every)
    ts = jnp.arange(1, n + 1) / f
    if progress is not None:
        progress(0, n)
    res = run_bank(
        hyps,
        jnp.asarray(y),
        ts,
        save_every=save_every,
        threshold=threshold,
        chunk_size=chunk_size,
        save_nodes=refine or evidence != "grid",
        progress=progress,
    )
    probs = np.asarray(res.probabilities)
    saved = np.asarray(res.saved_steps)
    dec = int(res.decision)
    theta, theta_sd, phys, bias = {}, {}, {}, {}
    for s in names:
        r = res[s]
        theta[s] = {k: float(v[-1]) for k, v in r["theta_mean"].items()}
        theta_sd[s] = {k: float(v[-1]) for k, v in r["theta_sd"].items()}
        p = to_physical(theta[s], f)
        psd = {k + "_sd": v for k, v in to_physical(theta_sd[s], f).items()}
        phys[s] = {**p, **psd}
        xm, xc = np.asarray(r["x_mean"][-1]), np.asarray(r["x_cov"][-1])
        bias[s] = (
            {"bias_deg_s": float(xm[0]), "bias_sd_deg_s": float(math.sqrt(max(xc[0, 0], 0)))}
            if "B" in _parse(s)
            else {}
        )
    best = names[int(np.argmax(probs[-1]))]
    decided, decided_t = final_decision(probs, saved, names, threshold, f)
    p_final = log_z = None
    by_end = False  # decided by the refined end-of-record evidences alone
    refined: dict = {}  # structure -> ParameterRefinement (evidence="refined")
    if evidence == "refined" or (evidence == "auto" and decided is None):
        if hypotheses is not None:
            notes.append("hypotheses given: refined evidences without look-alike factors")
        log_z, refined = refined_log_evidence(
            hyps, y, f, np.asarray(res.log_evidence[-1]),
            [np.asarray(res.log_weights[k][-1]) for k in range(len(hyps))],
            lookalikes=lookalikes, screen=screen, notes=notes,
        )  # fmt: skip
        p_final = np.exp(log_z - np.max(log_z))
        p_final /= p_final.sum()
        best = names[int(np.argmax(p_final))]
        grid_decided, decided = decided, (best if p_final.max() > threshold else None)
        if decided is not None and decided != grid_decided:
            decided_t, by_end = float(n / f), True
            notes.append(
                f"{decided} decided by its refined evidence at the end of the record (the "
                f"grid's probabilities over time do not end above the threshold for it)"
            )
        elif decided is None:
            decided_t = None
    refinement = grid_theta = grid_theta_sd = None
    target = decided or best
    if refine and structure_params(target):
        k = names.index(target)
        refinement = refined.get(target) or refine_parameters(
            hyps[k], y, f, log_weights=np.asarray(res.log_weights[k][-1])
        )
        if refinement.refined:
            grid_theta, grid_theta_sd = theta[target], theta_sd[target]
            theta[target], theta_sd[target] = refinement.theta, refinement.theta_sd
            p = to_physical(refinement.theta, f)
            psd = {k2 + "_sd": v for k2, v in to_physical(refinement.theta_sd, f).items()}
            phys[target] = {**p, **psd}
            bias[target] = refinement.bias
        else:
            notes.append(
                f"{target}: parameters from the grid (refinement: {refinement.status}; "
                f"{refinement.message})"
            )
    for s, pr in refined.items():  # refined evidences: the others' refined parameters too
        if refine and s != target and pr.refined:
            theta[s], theta_sd[s] = pr.theta, pr.theta_sd
            p = to_physical(pr.theta, f)
            psd = {k2 + "_sd": v for k2, v in to_physical(pr.theta_sd, f).items()}
            phys[s], bias[s] = {**p, **psd}, pr.bias
    first = names[dec] if dec >= 0 else None
    first_t = float((int(res.decision_step) + 1) / f) if dec >= 0 else None
    if decided is not None and decided == first and not by_end:
        k = names.index(first)
        later = saved >= int(res.decision_step)
        if np.all(probs[later, k] > threshold):  # the first crossing still holds
            decided_t = first_t
    return Identification(
        structures=names,
        rate_hz=f,
        raw_rate_hz=float(rate_hz),
        decimate=int(decimate_by),
        n_samples=n,
        n_missing=n_missing,
        time_s=(saved + 1) / f,
        probabilities=probs,
        decided=decided,
        decided_time_s=decided_t,
        best=best,
        theta=theta,
        theta_sd=theta_sd,
        physical=phys,
        bias=bias,
        quantisation_sd=math.sqrt(quantisation_variance(q)) if q else 0.0,
        notes=notes,
        first_crossing=first,
        first_crossing_time_s=first_t,
        flicker_taus=fl_taus,
        refinement=refinement,
        grid_theta=grid_theta,
        grid_theta_sd=grid_theta_sd,
        final_probabilities=p_final,
        log_evidence=log_z,
        decimation=decimation,
    )


def refined_log_evidence(
    hyps, y, rate_hz, log_evidence, log_weights, *, lookalikes=None, screen=30.0, notes=None
):
    """Each candidate's log-evidence on its refined nodes (`refine_parameters`, prior
    `grid_prior` with the structure's look-alike factor from `lookalikes`, as filled by
    `candidate_hypotheses`: built on first use and kept there) where its grid
    log-evidence (`log_evidence`, (K,)) is within `screen` nats of the best, the grid's
    elsewhere and where the refinement keeps the grid (a line in `notes`). `log_weights`: the
    grid's final node log-weights per hypothesis. Returns ((K,) log-evidences, {structure:
    ParameterRefinement})."""
    log_z = np.array(log_evidence, dtype=float)
    top = float(np.max(log_z))
    lookalikes = {} if lookalikes is None else lookalikes
    refined = {}
    for k, h in enumerate(hyps):
        if not structure_params(h.name) or not log_z[k] >= top - screen:
            continue
        la = lookalikes.get(h.name)
        if la is not None and not isinstance(la, LookalikeDensity):
            la = lookalikes[h.name] = la()  # build once, keep it for later records
        pr = refine_parameters(h, y, rate_hz, log_weights=log_weights[k], lookalike=la)
        refined[h.name] = pr
        if pr.refined:
            log_z[k] = pr.log_evidence
        elif notes is not None:
            notes.append(f"{h.name}: evidence from the grid (refinement: {pr.status})")
    return log_z, refined


def flicker_taus_of(hyps) -> tuple:
    """The FL terms' correlation times of the first hypothesis that has a Flicker component."""
    for h in hyps:
        comps = h.model.components if isinstance(h.model, Sum) else (h.model,)
        for c in comps:
            if isinstance(c, Flicker):
                return c.taus
    return ()


def final_decision(probs, saved_steps, names, threshold, rate_hz):
    """(structure, time) of the structure above `threshold` at the last saved step and the
    start of its final unbroken stretch above it (saved steps' resolution); (None, None) if no
    structure is above the threshold at the end."""
    probs = np.asarray(probs)
    k = int(np.argmax(probs[-1]))
    if not probs[-1, k] > threshold:
        return None, None
    above = probs[:, k] > threshold
    below = np.flatnonzero(~above)
    i0 = int(below[-1]) + 1 if below.size else 0
    return names[k], float((int(saved_steps[i0]) + 1) / rate_hz)


def raw_theta(ident: Identification, structure: str | None = None) -> dict:
    """The identified per-sample parameters converted back to the raw (undecimated) rate
    (inverse of `decimated_theta`)."""
    s = structure or ident.decided or ident.best
    th = dict(ident.theta[s])
    n = ident.decimate
    if n == 1:
        return th
    s_rw = th.get("sigma_rw", 0.0) / math.sqrt(n)
    if "sigma_rw" in th:
        th["sigma_rw"] = s_rw
    if "sigma_wn" in th:
        th["sigma_wn"] = math.sqrt(n * th["sigma_wn"] ** 2 + s_rw**2 * (n * n - 1) / 6)
    return th


def model_adev(ident: Identification, taus, structure: str | None = None, min_p: float = 1e-3):
    """Allan deviation implied by the identified model at `taus`, evaluated exactly at the raw
    rate (so τ may go below one decimated sample): a given `structure`'s; by default the
    decided structure's, and where none is decided the posterior's model average, √(Σ_h P_h
    AVAR_h) over the structures of end probability above `min_p` (renormalised): a record
    that is structure h with probability P_h has that expected Allan variance."""
    q = ident.quantisation_sd * math.sqrt(12 * ident.decimate) if ident.quantisation_sd else 0.0

    def one(s):
        return theoretical_adev(
            s, raw_theta(ident, s), ident.raw_rate_hz, taus, quantisation=q,
            flicker_taus=ident.flicker_taus,
        )  # fmt: skip

    if structure is not None or ident.decided is not None:
        return one(structure or ident.decided)
    ps = {s: ident.p_end(s) for s in ident.structures if ident.p_end(s) > min_p}
    tot = sum(ps.values())
    return np.sqrt(sum(p / tot * one(s) ** 2 for s, p in ps.items()))


# --------------------------------------------------------------------------------------------
# Figure and CLI


def identification_figure(path, ident: Identification, taus, adev, title: str = ""):
    """Left: structure probabilities over time. Right: the data's Allan deviation with the
    identified model's (and its components') overlaid."""
    from .plotting import _pyplot

    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), constrained_layout=True)
    ax = axes[0]
    for k, s in enumerate(ident.structures):
        (line,) = ax.plot(ident.time_s, ident.probabilities[:, k], label=s)
        if ident.final_probabilities is not None:  # the refined evidences' end point
            ax.plot(ident.time_s[-1], ident.p_end(s), "o", color=line.get_color(), ms=6)
    if ident.decided_time_s is not None:
        ax.axvline(ident.decided_time_s, color="0.5", ls=":", lw=1)
    ax.set(xscale="log", ylim=(-0.02, 1.02), xlabel="t, s", ylabel="posterior probability")
    ax.set_title("structure probabilities")
    ax.legend(fontsize=8)
    ax = axes[1]
    ok = np.isfinite(adev)
    ax.loglog(taus[ok], adev[ok], "k.", ms=4, label="data (overlapping ADEV)")
    s = ident.decided or ident.best
    tt = taus
    if ident.decided is None:  # the posterior's model average, and its most probable part
        ax.loglog(tt, model_adev(ident, tt), "C3-", lw=1.5, label="model average (undecided)")
        ax.loglog(tt, model_adev(ident, tt, s), "C1-", lw=1.0, label=f"most probable: {s}")
    else:
        ax.loglog(tt, model_adev(ident, tt), "C3-", lw=1.5, label=f"model {s}")
    th = raw_theta(ident, s)
    for comp in _parse(s):
        if comp == "B":
            continue
        part, sub = comp, dict(th)
        if comp == "2GM":
            sub = {"sigma_gm": th["sigma_gm2"], "tau_gm": th["tau_gm2"]}
            part = "GM"
        ax.loglog(
            tt,
            theoretical_adev(part, sub, ident.raw_rate_hz, tt, flicker_taus=ident.flicker_taus),
            "--",
            lw=0.8,
            label=f"  {comp}",
        )
    ax.set(xlabel="τ, s", ylabel="Allan deviation, deg/s", title=title or "Allan deviation")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    import jax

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
        from ._progress import Progress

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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="adaptive-jax")
    sub = parser.add_subparsers(dest="command", required=True)
    add_identify_parser(sub)
    args = parser.parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
