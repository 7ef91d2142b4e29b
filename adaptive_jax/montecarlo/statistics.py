"""Declarations of a study (`Quantity`, `Metrics`), its result (`MonteCarloResult`) and the
streamed reduction of per-run outputs to accuracy statistics (`_Reducer`), with the χ² and
ratio intervals they report."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Mapping

import equinox as eqx
import numpy as np

from .._result import hypothesis_index

FORMAT = "adaptive_jax.montecarlo/2"
STUDY_FILE = "study.json"
_CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")
_RUN_INDEX = "__run_index__"
_STUDY_KEY = "__study__"


def _jsonable(x):
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray | np.generic):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


_Z95 = 1.959963984540054


# --------------------------------------------------------------------------------------------
# declarations


@dataclasses.dataclass(frozen=True)
class Quantity:
    """One estimated quantity: output keys of its error (S,) and computed SD (S,), or None."""

    error: str
    sd: str | None = None
    unit: str = ""


@dataclasses.dataclass(frozen=True)
class Metrics:
    """What the outputs of a run_fn are (see the module docstring). All fields optional."""

    quantities: Mapping[str, Quantity] = dataclasses.field(default_factory=dict)
    probabilities: str | None = None  # output key, (S, K)
    decision: str | None = None  # output key, () int: hypothesis index or −1
    decision_step: str | None = None  # output key, () int: 0-based step index or −1
    hypotheses: tuple[str, ...] = ()
    true_hypothesis: int | None = None
    saved_steps: tuple[int, ...] | None = None  # 0-based step index of each saved step
    dt: float | None = None  # time per step (times of saved steps: (saved_steps + 1) · dt)

    def __post_init__(self):
        for name, q in self.quantities.items():
            if not isinstance(q, Quantity):
                raise TypeError(f"quantities[{name!r}] must be a Quantity, got {type(q)}")
        if self.saved_steps is not None:
            object.__setattr__(self, "saved_steps", tuple(int(s) for s in self.saved_steps))
        object.__setattr__(self, "hypotheses", tuple(self.hypotheses))

    @property
    def num_saved(self) -> int | None:
        return None if self.saved_steps is None else len(self.saved_steps)

    def times(self) -> np.ndarray | None:
        if self.saved_steps is None:
            return None
        s = np.asarray(self.saved_steps, dtype=float)
        return (s + 1) * self.dt if self.dt is not None else s

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["quantities"] = {k: dataclasses.asdict(q) for k, q in self.quantities.items()}
        d["hypotheses"] = list(self.hypotheses)
        d["saved_steps"] = None if self.saved_steps is None else list(self.saved_steps)
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> Metrics:
        d = dict(d)
        d["quantities"] = {k: Quantity(**q) for k, q in d.get("quantities", {}).items()}
        return cls(**d)


class MonteCarloResult(eqx.Module):
    """Reduced study; every statistic says over how many runs it is taken.

    Per quantity (dict `quantities[name]`, arrays over saved steps (S,)): `count` (runs with a
    finite error) and `rmse` over them; with an SD also `sd_count` (of those, runs with a
    finite SD >= 0) with `rms_sd`, `ratio` (RMSE / RMS SD over these same runs) and
    `ratio_lo`, `ratio_hi`; `nees_count` (of those, runs with SD > 0) with `nees`, `nees_lo`,
    `nees_hi`; `excluded`: per reason the runs left out (`error_nonfinite` from everything,
    `sd_invalid` (SD NaN, ±inf or < 0) from the SD statistics, `sd_zero` from NEES only).
    Hypotheses: `probability_count` (S,) runs whose probabilities are all finite at the step,
    over which `probability_mean` and `argmax_fraction` (S, K) are taken; `decided_fraction`
    (S, K) and `decision_counts` (runs deciding at each saved step) are over all runs;
    `decision_time`: runs, undecided, invalid, and per hypothesis the count and quantiles of
    the decision times. `final`: per-run final values (R, ...); `per_run`: all per-run
    outputs (only with keep_runs=True). `result[name]` (or an int index): the per-hypothesis
    statistics of hypothesis `name` as a dict."""

    runs: int
    metrics: Metrics
    times: np.ndarray | None
    quantities: dict
    probability_mean: np.ndarray | None
    argmax_fraction: np.ndarray | None
    decided_fraction: np.ndarray | None
    decision_counts: np.ndarray | None
    decision_time: dict | None
    final: dict
    settings: dict
    extra: dict
    hash: str | None = None
    out: str | None = None
    per_run: dict | None = None
    probability_count: np.ndarray | None = None

    def __getitem__(self, key: str | int) -> dict:
        """Per-hypothesis statistics of hypothesis `key` (name or index): probability_mean,
        argmax_fraction, decided_fraction (S,) and decision_time (a dict), None where the
        study did not record them."""
        names = tuple(self.metrics.hypotheses)
        if not names and self.probability_mean is not None:
            names = tuple(f"h{k}" for k in range(self.probability_mean.shape[-1]))
        k = hypothesis_index(names, key)

        def col(a):
            return None if a is None else a[..., k]

        return {
            "probability_mean": col(self.probability_mean),
            "argmax_fraction": col(self.argmax_fraction),
            "decided_fraction": col(self.decided_fraction),
            "decision_time": None
            if self.decision_time is None
            else self.decision_time.get(names[k]),
        }

    def summary(self) -> dict:
        """A JSON-able dict of everything but per_run (NaN → None)."""
        d = {
            "format": FORMAT,
            "runs": self.runs,
            "hash": self.hash,
            "settings": self.settings,
            "metrics": self.metrics.to_dict(),
            "time": self.times,
            "quantities": self.quantities,
            "hypotheses": list(self.metrics.hypotheses),
            "probability_count": self.probability_count,
            "probability_mean": self.probability_mean,
            "argmax_fraction": self.argmax_fraction,
            "decided_fraction": self.decided_fraction,
            "decision_counts": self.decision_counts,
            "decision_time": self.decision_time,
            "final": self.final,
            "extra": self.extra,
        }
        return _jsonable(d)


# --------------------------------------------------------------------------------------------
# χ² quantiles without scipy


def _gammainc_lower(a: float, x: float) -> float:
    """Regularised lower incomplete gamma P(a, x) (series / Lentz continued fraction)."""
    if x <= 0:
        return 0.0
    lead = math.exp(-x + a * math.log(x) - math.lgamma(a))
    if x < a + 1:
        term = total = 1.0 / a
        n = a
        for _ in range(100000):
            n += 1
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-17:
                break
        return min(1.0, total * lead)
    tiny = 1e-300
    b = x + 1 - a
    c = 1 / tiny
    d = 1 / b
    h = d
    for i in range(1, 100000):
        an = -i * (i - a)
        b += 2
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1 / d
        delta = d * c
        h *= delta
        if abs(delta - 1) < 1e-16:
            break
    return max(0.0, 1.0 - lead * h)


def chi2_quantile(p: float, k: float) -> float:
    """Quantile of the χ² distribution with k > 0 degrees of freedom (bisection on the exact
    CDF P(k/2, x/2), started from the Wilson–Hilferty approximation)."""
    if not 0 < p < 1:
        raise ValueError(f"p must be in (0, 1), got {p}")
    if not k > 0:
        raise ValueError(f"k must be > 0, got {k}")
    lo, hi = 0.0, max(1.0, 2 * k)
    while _gammainc_lower(k / 2, hi / 2) < p:
        lo, hi = hi, 2 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if _gammainc_lower(k / 2, mid / 2) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def ratio_interval(ratio, n):
    """95 % Monte Carlo interval of an RMSE / RMS-SD ratio over n runs:
    ratio × (1 ± 1.96 / sqrt(2n)), the lower end clipped at 0."""
    half = _Z95 / np.sqrt(2.0 * np.asarray(n, dtype=float))
    return ratio * np.maximum(1 - half, 0.0), ratio * (1 + half)


def _chi2_interval_over_n(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo = np.full(counts.shape, np.nan)
    hi = np.full(counts.shape, np.nan)
    for n in np.unique(counts):
        if n > 0:
            sel = counts == n
            lo[sel] = chi2_quantile(0.025, float(n)) / n
            hi[sel] = chi2_quantile(0.975, float(n)) / n
    return lo, hi


# --------------------------------------------------------------------------------------------
# reduction


class _Reducer:
    """Sequential, chunk-size independent sums over runs (float64, run order)."""

    def __init__(self, metrics: Metrics, keep_runs: bool):
        self.metrics = metrics
        self.n = 0
        self.sums: dict[str, np.ndarray] = {}
        self.final: dict[str, list] = {}
        self.keep = {} if keep_runs else None

    def _acc(self, name: str, x: np.ndarray) -> None:
        # cumsum is a strictly sequential accumulation; carrying the running sum from chunk to
        # chunk makes the result ((0 + x_0) + x_1) + ... whatever the chunking
        prev = self.sums.get(name)
        if prev is None:
            prev = np.zeros(x.shape[1:], dtype=x.dtype)
        self.sums[name] = np.cumsum(np.concatenate([prev[None], x]), axis=0)[-1]

    def _count(self, name: str, mask: np.ndarray) -> None:
        self._acc(name, mask.astype(np.int64))

    def add(self, data: Mapping[str, np.ndarray]) -> None:
        m = self.metrics
        n = len(data[_RUN_INDEX])
        self.n += n
        for name, q in m.quantities.items():
            e = _need(data, q.error).astype(np.float64)
            fe = np.isfinite(e)
            self._count(f"{name}/count", fe)
            self._acc(f"{name}/e2", np.where(fe, e, 0.0) ** 2)
            if q.sd is None:
                continue
            sd = _need(data, q.sd).astype(np.float64)
            # a computed SD of 0 is a value (a collapsed, over-confident estimator), not a
            # missing one: it stays in the RMS SD and the ratio; only NEES = (e / sd)^2, which
            # is infinite there, leaves it out, and counts it
            pair = fe & np.isfinite(sd) & (sd >= 0)
            pos = pair & (sd > 0)
            self._count(f"{name}/sd_count", pair)
            self._count(f"{name}/sd_invalid", fe & ~pair)
            self._count(f"{name}/sd_zero", pair & ~pos)
            self._count(f"{name}/nees_count", pos)
            self._acc(f"{name}/pair_e2", np.where(pair, e, 0.0) ** 2)
            self._acc(f"{name}/sd2", np.where(pair, sd, 0.0) ** 2)
            self._acc(f"{name}/nees", np.where(pos, e / np.where(pos, sd, 1.0), 0.0) ** 2)
        if m.probabilities is not None:
            p = _need(data, m.probabilities).astype(np.float64)  # (n, S, K)
            # a run whose probabilities are not finite (a failed bank) at a step is no
            # hypothesis' argmax and no part of the mean there; it is counted apart
            valid = np.all(np.isfinite(p), axis=-1)
            self._count("prob/count", valid)
            self._acc("prob/sum", np.where(valid[..., None], p, 0.0))
            top = np.argmax(np.where(valid[..., None], p, 0.0), axis=-1)
            onehot = (top[..., None] == np.arange(p.shape[-1])) & valid[..., None]
            self._count("prob/argmax", onehot)
        S = m.num_saved
        for k, v in data.items():
            if k == _RUN_INDEX:
                continue
            v = np.asarray(v)
            if v.ndim == 1:
                self.final.setdefault(k, []).append(v)
            elif S is not None and v.shape[1] == S:
                self.final.setdefault(k, []).append(v[:, -1])
        self.final.setdefault("run_index", []).append(np.asarray(data[_RUN_INDEX]))
        if self.keep is not None:
            for k, v in data.items():
                if k != _RUN_INDEX:
                    self.keep.setdefault(k, []).append(np.asarray(v))

    def result(self, runs, settings, extra, hash_, out) -> MonteCarloResult:
        m = self.metrics
        if self.n != runs:
            raise RuntimeError(f"reduced {self.n} runs, expected {runs}")
        final = {k: np.concatenate(v) for k, v in self.final.items()}
        s = self.sums
        quantities = {}
        with np.errstate(divide="ignore", invalid="ignore"):
            for name, q in m.quantities.items():
                cnt = s[f"{name}/count"]
                st = {"count": cnt, "rmse": np.sqrt(s[f"{name}/e2"] / cnt)}
                excluded = {"error_nonfinite": runs - cnt}
                if q.sd is not None:
                    n_sd, n_nees = s[f"{name}/sd_count"], s[f"{name}/nees_count"]
                    st["sd_count"] = n_sd
                    st["rms_sd"] = np.sqrt(s[f"{name}/sd2"] / n_sd)
                    # RMSE over the same runs as the RMS SD (all of them unless an SD is bad)
                    st["ratio"] = np.sqrt(s[f"{name}/pair_e2"] / s[f"{name}/sd2"])
                    st["ratio_lo"], st["ratio_hi"] = ratio_interval(st["ratio"], n_sd)
                    st["nees_count"] = n_nees
                    st["nees"] = s[f"{name}/nees"] / n_nees
                    st["nees_lo"], st["nees_hi"] = _chi2_interval_over_n(n_nees)
                    excluded["sd_invalid"] = s[f"{name}/sd_invalid"]
                    excluded["sd_zero"] = s[f"{name}/sd_zero"]
                st["excluded"] = excluded
                quantities[name] = st
        prob = argmax = pcount = decided = counts = dtime = None
        if m.probabilities is not None:
            pcount = s["prob/count"]
            with np.errstate(divide="ignore", invalid="ignore"):
                prob = s["prob/sum"] / pcount[:, None]
                argmax = s["prob/argmax"] / pcount[:, None]
        if m.decision is not None and m.decision_step is not None:
            K = len(m.hypotheses) if m.hypotheses else (prob.shape[-1] if prob is not None else 0)
            dec = final[m.decision].astype(np.int64)
            step = final[m.decision_step].astype(np.int64)
            # a decision is an index >= 0 with a step >= 0, or -1 (undecided); anything else
            # is counted as invalid, never as a hypothesis
            valid = ((dec >= 0) & (step >= 0)) | (dec == -1)
            hit = valid & (dec >= 0)
            K = max(K, int(dec[hit].max()) + 1 if hit.any() else 0)
            names = list(m.hypotheses) + [f"h{k}" for k in range(len(m.hypotheses), K)]
            dt = m.dt if m.dt is not None else 1.0
            dtime = {
                "runs": runs,
                "undecided": int(np.sum(valid & (dec == -1))),
                "invalid": int(np.sum(~valid)),
            }
            for k in range(K):
                t = np.sort((step[hit & (dec == k)] + 1) * dt)
                qs = (0.05, 0.25, 0.5, 0.75, 0.95)
                dtime[names[k]] = {
                    "count": int(t.size),
                    "fraction": t.size / runs,
                    "mean": float(t.mean()) if t.size else None,
                    "quantiles": {
                        str(p): (float(np.quantile(t, p)) if t.size else None) for p in qs
                    },
                }
            if m.saved_steps is not None:
                saved = np.asarray(m.saved_steps)
                counts = np.zeros((len(saved), K), dtype=np.int64)
                b = np.searchsorted(saved, step[hit], side="left")
                inside = b < len(saved)
                np.add.at(counts, (b[inside], dec[hit][inside]), 1)
                decided = np.cumsum(counts, axis=0) / runs
        return MonteCarloResult(
            runs=runs,
            metrics=m,
            times=m.times(),
            quantities=quantities,
            probability_mean=prob,
            argmax_fraction=argmax,
            decided_fraction=decided,
            decision_counts=counts,
            decision_time=dtime,
            final=final,
            settings=settings,
            extra=extra,
            hash=hash_,
            out=out,
            per_run=None
            if self.keep is None
            else {k: np.concatenate(v) for k, v in self.keep.items()},
            probability_count=pcount,
        )


def _need(data, key):
    if key not in data:
        raise KeyError(f"run_fn output has no {key!r} (outputs: {sorted(data)})")
    return np.asarray(data[key])


# --------------------------------------------------------------------------------------------
# files
