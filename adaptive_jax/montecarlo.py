"""Monte Carlo accuracy studies at scale.

`monte_carlo(run_fn, runs, key, ...)` runs `run_fn(fold_in(key, r))` for r = 0 .. runs − 1 and
reduces the per-run outputs to accuracy curves. `run_fn(key) -> dict[str, array]` is one
simulated run (simulate + estimate), jittable; `Metrics` declares which outputs are what:

- quantities: per estimated quantity the output holding its error (S,) (estimate − truth,
  already wrapped by run_fn for angles, so the RMSE here is a plain RMS) and, optionally, the
  output holding its computed SD (S,);
- the hypothesis probabilities (S, K), the decision (index of the hypothesis decided for, −1
  if none) and the decision step (0-based step index, −1 if none); `saved_steps` (S,) are the
  0-based step indices of the S saved steps, `dt` the time per step.

Execution. Runs go in chunks of `chunk` runs through one compiled function: `jax.vmap` over the
run indices, `jax.jit` with the runs axis sharded over a one-axis mesh of the local devices
(`NamedSharding(mesh, P("runs"))`). The compiled batch has a constant shape, `chunk` rounded
up to a multiple of the device count; the padding (and the unused tail of the last chunk) are
extra run indices whose outputs are dropped before anything is stored or reduced. Run r always
uses `fold_in(key, r)`, so per-run results do not depend on the chunk size, device count or
process count.

Output folder (`out`). Each finished chunk is written atomically (temporary file, fsync, then
`os.replace`) as `chunk_NNNNNN.npz` holding the per-run outputs of its runs, their indices and
the study hash; `study.json` holds the settings, the metrics, the run count, chunk size, key,
precision, the run function's identity (qualified name, SHA-256 of its source) and a SHA-256
hash of all these, and the library versions that created it. Restarting with `resume=True`
skips the chunks on disk, so a killed study (kill -9 at any moment) loses at most the chunks in
flight, and the resumed study is bit-identical to an uninterrupted one. Refused, with nothing
overwritten: a folder holding a study with another hash; this very study without
`resume=True`; a non-empty folder that holds no study; a chunk stamped with another study's
hash, or unreadable, or not holding its runs (the error names the file: move it aside and
resume to recompute it).

One writer. The writer holds `study.lock` (an advisory `flock`, released by the kernel when
the process dies) for the whole study; a second writer, from another process or from this one,
gets `StudyFolderInUse` naming the holder's pid, host and start time. In a study over several
processes, process 0 holds `study.lock` and alone creates or validates `study.json`, and each
process p holds `process_PPPPP.lock`, the lock of its slot, and writes only the chunks
i ≡ p (mod process count). Temporary files are named `.<file>.p<slot>.<host>.<pid>.tmp`: a
writer removes its own when a write fails; files left by a writer that died are removed by the
next holder of that slot's lock, never by a process that does not hold it.

Reduction. Statistics are streamed through the per-run outputs in run order, chunk after chunk,
each sum accumulated sequentially over runs (`np.cumsum` along the runs axis, carried from chunk
to chunk) in float64. The sums, hence every statistic, are bit-identical whatever the chunk
size, device count or process count, given the same per-run outputs. Memory: one chunk's
working set plus the per-run final values (the last saved step of every (S, ...) output,
scalars as they are).

Statistics per saved step; every run is kept, and each statistic reports over how many runs it
is taken (`count`, `sd_count`, `nees_count`, `probability_count`) and how many it left out and
why (`excluded`). With n runs whose error is finite (n = R normally): RMSE = sqrt(Σ e² / n);
over the n_sd of them whose computed SD is finite and >= 0 (an SD of 0, a collapsed filter,
stays in): RMS SD = sqrt(Σ sd² / n_sd) and the ratio RMSE / RMS SD over those same runs, with
the Monte Carlo interval ratio × (1 ± 1.96 / sqrt(2 n_sd)) (the relative SE of an RMS of n
Gaussian values is 1/sqrt(2n)); over the n_nees of them with SD > 0 (NEES is infinite at
SD 0): mean NEES = Σ (e² / sd²) / n_nees, whose 95 % interval under calibration is
[χ²_n(0.025), χ²_n(0.975)] / n with n = n_nees (computed here without scipy). Per hypothesis,
over the runs whose probabilities are all finite at the step: the mean probability and the
fraction of runs in which it is the most probable; over all runs: the fraction of runs that
decided for it by that step, and the decision-time distribution (counts per saved step,
quantiles; invalid decisions are counted apart).

Several processes or hosts (multi-controller JAX). Start every process alike with
`monte_carlo(..., coordinator="HOST:PORT", num_processes=N, process_id=I)` (or
`distributed=True` under SLURM / Open MPI, or after `jax.distributed.initialize()`); `out` must
be a folder all processes share. Process p computes its chunks on its local devices and writes
them into `out`; the processes agree through jax.distributed's key-value store that each
started (same study hash) and finished, and a failure in one is raised in all; then every
process reduces all chunks from the folder. The result, and `load_study(out)`, are
bit-identical to a one-process study. A study interrupted with N processes resumes with any
number.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import hashlib
import inspect
import json
import math
import os
import re
import socket
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import equinox as eqx
import jax
import numpy as np
from jax._src import distributed as jax_distributed

from ._devices import init_distributed
from ._progress import Progress
from ._result import hypothesis_index
from ._version import __version__

FORMAT = "adaptive_jax.montecarlo/2"
STUDY_FILE = "study.json"
_CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")
_RUN_INDEX = "__run_index__"
_STUDY_KEY = "__study__"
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


class StudyFolderInUse(ValueError):
    """The study folder is held by another writer (another process, or another study in this
    process); the message names the holder (pid, host, since when)."""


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


def _study_hash(header: dict) -> str:
    text = json.dumps(_jsonable(header), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def _run_fn_identity(run_fn) -> dict:
    """Module-qualified name and SHA-256 of the source of the run function (of the function a
    `functools.partial` or a jit wrapper holds); the source hash is None where Python keeps
    no source (code typed at a prompt)."""
    f = run_fn
    while isinstance(f, functools.partial):
        f = f.func
    f = inspect.unwrap(f)
    mod = getattr(f, "__module__", None) or type(f).__module__
    qual = getattr(f, "__qualname__", None) or type(f).__qualname__
    try:
        src = inspect.getsource(f)
    except (OSError, TypeError):
        sha = None
    else:
        sha = hashlib.sha256(src.encode()).hexdigest()
    return {"name": f"{mod}.{qual}", "source_sha256": sha}


def _library_versions() -> dict:
    return {"adaptive_jax": __version__, "jax": jax.__version__, "numpy": np.__version__}


# Temporary files: .<target>.p<slot>.<host>.<pid>.tmp, written by the process that holds the
# lock of process slot <slot> (process index in a jax.distributed job, 0 alone)
_TMP_RE = re.compile(r"^\.(?P<target>.+?)\.p(?P<slot>\d+)\.(?P<host>.+)\.(?P<pid>\d+)\.tmp$")
_LOCK_FILE = "study.lock"
_SLOT_RE = re.compile(r"^process_(\d{5})\.lock$")


def _slot_lock_name(slot: int) -> str:
    return f"process_{slot:05d}.lock"


def _atomic_write(path: str, write: Callable[[Any], None], slot: int) -> None:
    tmp = os.path.join(
        os.path.dirname(path),
        f".{os.path.basename(path)}.p{slot}.{socket.gethostname()}.{os.getpid()}.tmp",
    )
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        # this process wrote tmp (its name carries our host and pid): removing it is ours
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


_HELD: set[str] = set()  # real paths of the lock files this process holds


class _Lock:
    """An exclusive, non-blocking advisory lock on a file (flock; released by the kernel when
    the process dies, so kill -9 leaves no stale lock). The lock file is never deleted: removing
    a lock file while another process waits on it would let two writers in. Within one process
    a second holder is refused through `_HELD` (flock alone would allow it on some systems)."""

    def __init__(self, path: str):
        self.path = path
        self.real = os.path.realpath(path)
        self.fd: int | None = None

    def holder(self) -> str:
        if self.real in _HELD:
            return "this process (another study in progress here)"
        try:
            with open(self.path) as fh:
                info = json.loads(fh.read() or "{}")
        except (OSError, ValueError):
            info = {}
        if not info:
            return "another process"
        return (
            f"pid {info.get('pid')} on {info.get('host')} (process {info.get('slot')}), "
            f"since {info.get('since')}"
        )

    def acquire(self, slot: int) -> bool:
        if self.real in _HELD:
            return False
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            _flock(fd)
        except OSError as err:
            os.close(fd)
            if err.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES, errno.EDEADLK):
                return False  # held by another
            raise OSError(
                err.errno,
                f"cannot lock {self.path} ({err.strerror}): a study folder must be on a file "
                "system with file locks (local disks; NFS with its lock service; Lustre "
                "mounted with -o flock)",
            ) from err
        self.fd = fd
        _HELD.add(self.real)
        since = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        info = {"pid": os.getpid(), "host": socket.gethostname(), "slot": slot, "since": since}
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps(info).encode())
        return True

    def release(self) -> None:
        if self.fd is not None:
            os.ftruncate(self.fd, 0)
            os.close(self.fd)  # closing the descriptor releases the lock
            self.fd = None
            _HELD.discard(self.real)

    def busy(self) -> bool:
        """Whether someone holds the lock now (probed without keeping it)."""
        if self.real in _HELD:
            return True
        if not os.path.exists(self.path):
            return False
        if not self.acquire(-1):
            return True
        self.release()
        return False


try:
    import fcntl

    def _flock(fd: int) -> None:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)

except ImportError:  # Windows
    import msvcrt

    def _flock(fd: int) -> None:
        msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)


def _in_use(out: str, lock: _Lock) -> StudyFolderInUse:
    return StudyFolderInUse(
        f"study folder {out!r} is in use by {lock.holder()}; one writer at a time: wait for "
        "it to finish (then resume), or use another folder"
    )


def _chunk_path(out: str, i: int) -> str:
    return os.path.join(out, f"chunk_{i:06d}.npz")


def _finished_chunks(out: str, nchunks: int) -> set[int]:
    done = set()
    for name in os.listdir(out):
        mt = _CHUNK_RE.match(name)
        if mt:
            i = int(mt.group(1))
            if i >= nchunks:
                raise ValueError(
                    f"{os.path.join(out, name)} is beyond this study's {nchunks} chunks: "
                    "a file from another study; move it out of the folder"
                )
            done.add(i)
    return done


def _recompute_hint(path: str, lo: int, n: int) -> str:
    return (
        f"move it aside (mv {path} {path}.bad) and continue the study with resume=True "
        f"(--resume): its runs {lo}..{lo + n - 1} are computed again"
    )


def _check_chunk_head(path: str, hash_: str, lo: int, n: int) -> None:
    """Study hash and run indices of a chunk file (read without its data)."""
    try:
        # our own file handle: np.load leaks its own when the zip is unreadable
        with open(path, "rb") as fh, np.load(fh) as z:
            study = str(z[_STUDY_KEY]) if _STUDY_KEY in z.files else None
            idx = z[_RUN_INDEX] if _RUN_INDEX in z.files else None
    except Exception as err:  # zipfile.BadZipFile, EOFError, OSError, ValueError, ...
        raise ValueError(
            f"{path} is unreadable ({type(err).__name__}: {err}); {_recompute_hint(path, lo, n)}"
        ) from None
    if study != hash_:
        raise ValueError(
            f"{path} belongs to another study (study hash {str(study)[:12]}, this folder's "
            f"is {hash_[:12]}): a foreign chunk; {_recompute_hint(path, lo, n)}"
        )
    if idx is None or not np.array_equal(idx, np.arange(lo, lo + n)):
        raise ValueError(
            f"{path} does not hold runs {lo}..{lo + n - 1}; {_recompute_hint(path, lo, n)}"
        )


def _load_chunk(out: str, i: int, lo: int, n: int, hash_: str, spec: dict | None = None) -> dict:
    """A chunk's per-run outputs, checked: the study hash, the run indices, every array with
    n runs, and (given `spec`, {key: (per-run shape, dtype)} of the chunks before it) the same
    outputs as the other chunks. Any failure names the file and the way to recompute it."""
    path = _chunk_path(out, i)
    _check_chunk_head(path, hash_, lo, n)
    try:
        with open(path, "rb") as fh, np.load(fh) as z:
            data = {k: z[k] for k in z.files if k != _STUDY_KEY}
    except Exception as err:  # a CRC error in the data, a truncated member, ...
        raise ValueError(
            f"{path} is unreadable ({type(err).__name__}: {err}); {_recompute_hint(path, lo, n)}"
        ) from None
    mine = {k: (v.shape[1:], v.dtype.str) for k, v in data.items()}
    bad = [k for k, v in data.items() if v.ndim == 0 or len(v) != n]
    if bad or (spec is not None and mine != spec):
        why = f"outputs {bad} do not have {n} runs" if bad else "other outputs than its study"
        raise ValueError(f"{path} is corrupt ({why}); {_recompute_hint(path, lo, n)}")
    return data


def read_study(out: str) -> dict:
    """The contents of `out/study.json` (ValueError if there is none or it is not a study)."""
    path = os.path.join(out, STUDY_FILE)
    try:
        with open(path) as fh:
            head = json.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{out!r} holds no Monte Carlo study (no {STUDY_FILE})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not readable JSON: {err}") from None
    if head.get("format") != FORMAT:
        raise ValueError(
            f"{path} is not a {FORMAT} study (format {head.get('format')!r}; a study written "
            "by another version of adaptive_jax is read by that version)"
        )
    return head


def _diff_keys(a, b, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: {a!r} -> {b!r}"]


def _ours(name: str) -> bool:
    """Files a study folder may hold besides its study: locks and hidden files."""
    return name.startswith(".") or name == _LOCK_FILE or bool(_SLOT_RE.match(name))


def _prepare_folder(out: str, header: dict, hash_: str, resume: bool, extra) -> dict:
    """Validate the study folder (held under its lock) or create its study.json; returns the
    stored extra."""
    path = os.path.join(out, STUDY_FILE)
    if os.path.exists(path):
        old = read_study(out)
        if old.get("hash") != hash_:
            old_header = {k: old.get(k) for k in header}
            diff = _diff_keys(old_header, _jsonable(header))
            raise ValueError(
                f"{out!r} holds a different study (settings hash {old.get('hash', '?')[:12]} "
                f"!= {hash_[:12]}; changed: {'; '.join(diff[:8]) or '?'}); nothing was "
                "overwritten. Use another folder, or the old settings to resume it."
            )
        if not resume:
            raise ValueError(
                f"{out!r} already holds this study; pass resume=True (--resume) to continue it "
                "(finished chunks are kept), or choose another folder."
            )
        lib, now = old.get("library", {}), _library_versions()
        changed = {k: (lib.get(k), v) for k, v in now.items() if lib.get(k) != v}
        if changed:
            warnings.warn(
                f"{out!r} was started with other library versions ({changed}, old -> now); "
                "its new chunks may differ in the last bits from an uninterrupted study",
                RuntimeWarning,
                stacklevel=3,
            )
        return old.get("extra", {})
    extra = extra() if callable(extra) else (extra or {})
    doc = {
        **_jsonable(header),
        "hash": hash_,
        "library": _library_versions(),
        "extra": _jsonable(extra),
    }
    _atomic_write(path, lambda fh: fh.write(json.dumps(doc, indent=1).encode()), 0)
    return doc["extra"]


def _clean_tmp(out: str, slots) -> None:
    """Remove the temporary files of the given process slots (their locks are held here: a
    file of such a slot was left by a writer that died)."""
    slots = set(slots)
    for name in os.listdir(out):
        mt = _TMP_RE.match(name)
        if mt and int(mt.group("slot")) in slots:
            try:
                os.remove(os.path.join(out, name))
            except FileNotFoundError:
                pass


def _clean_dead_slots(out: str, nproc: int) -> None:
    """Temporary files of slots outside this job (left by an earlier job with more
    processes): removed only where that slot's lock is free, i.e. its writer is gone."""
    slots = {int(m.group("slot")) for n in os.listdir(out) if (m := _TMP_RE.match(n))}
    for q in sorted(s for s in slots if s >= nproc):
        lock = _Lock(os.path.join(out, _slot_lock_name(q)))
        if lock.acquire(q):
            try:
                _clean_tmp(out, [q])
            finally:
                lock.release()


class _Sync:
    """Messages between the processes of one study over jax.distributed's key-value store:
    each process posts "ok" or its error per phase, then waits for every other's. A process
    that dies is detected by jax's own heartbeat, which ends the others."""

    _count = 0

    def __init__(self, nproc: int, proc: int):
        # the key-value store of jax.distributed's running client (no public handle)
        self.client = jax_distributed.global_state.client
        if self.client is None:
            raise RuntimeError("jax.process_count() > 1 but jax.distributed is not running")
        # the n-th study of this job in every process (not its hash: a process with other
        # settings must meet the others, to be told so)
        self.tag = f"adaptive_jax/montecarlo/{_Sync._count}"
        _Sync._count += 1
        self.nproc, self.proc = nproc, proc

    def post(self, phase: str, err: BaseException | None) -> None:
        msg = "ok" if err is None else f"error: {type(err).__name__}: {err}"
        self.client.key_value_set(f"{self.tag}/{phase}/{self.proc}", msg)

    def wait(self, phase: str) -> None:
        pending = set(range(self.nproc))
        while pending:
            for q in sorted(pending):
                try:
                    msg = self.client.key_value_try_get(f"{self.tag}/{phase}/{q}")
                except jax.errors.JaxRuntimeError as err:
                    if str(err).startswith("NOT_FOUND"):  # not posted yet
                        continue
                    raise
                if msg != "ok":
                    raise RuntimeError(f"process {q} of {self.nproc} failed ({phase}): {msg[7:]}")
                pending.discard(q)
            if pending:
                time.sleep(0.05)


def _phase(sync: _Sync | None, name: str, fn: Callable[[], Any]):
    """fn() in every process; with several, all fail if any fails."""
    if sync is None:
        return fn()
    try:
        value = fn()
    except Exception as err:
        sync.post(name, err)
        raise
    sync.post(name, None)
    sync.wait(name)
    return value


# --------------------------------------------------------------------------------------------
# engine


def _key_data(key) -> list:
    if jax.dtypes.issubdtype(getattr(key, "dtype", None), jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(key)).tolist()
    return np.asarray(key).tolist()


_FN_CACHE: dict = {}


def _batch_fn(run_fn, key, devices):
    # one jitted function per (run_fn, key, devices): a resumed or repeated study in the same
    # process does not compile again (jit itself caches per batch shape)
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    kd = np.asarray(jax.random.key_data(key) if typed else key)
    ident = (run_fn, str(key.dtype), kd.tobytes(), tuple(devices))
    if ident not in _FN_CACHE:
        if len(_FN_CACHE) >= 8:
            _FN_CACHE.pop(next(iter(_FN_CACHE)))
        _FN_CACHE[ident] = _make_batch_fn(run_fn, key, devices)
    return _FN_CACHE[ident]


def _make_batch_fn(run_fn, key, devices):
    mesh = jax.sharding.Mesh(np.asarray(devices), ("runs",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))

    def batch(idx):
        return jax.vmap(lambda r: run_fn(jax.random.fold_in(key, r)))(idx)

    fn = jax.jit(batch, in_shardings=sharding, out_shardings=sharding)
    return fn, sharding


def monte_carlo(
    run_fn: Callable[[Any], Mapping[str, Any]],
    runs: int,
    key,
    *,
    metrics: Metrics | None = None,
    chunk: int = 64,
    out: str | os.PathLike | None = None,
    settings: Mapping | None = None,
    extra: Mapping | Callable[[], Mapping] | None = None,
    resume: bool = False,
    progress: bool | Callable[[int, int], None] = True,
    devices=None,
    keep_runs: bool = False,
    on_chunk: Callable[[int], None] | None = None,
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    distributed: bool = False,
) -> MonteCarloResult:
    """Run `run_fn(fold_in(key, r))` for r < runs in chunks and reduce (module docstring).

    Args:
        run_fn: key -> dict of arrays (one run), jittable and vmappable.
        runs: number of runs (> 0).
        key: root PRNG key (or an int seed; give an int in a multi-process study started
            here, since creating a key already starts JAX, after which jax.distributed cannot).
        metrics: what the outputs are (`Metrics`); None: only per-run final values.
        chunk: runs per chunk (one compiled batch shape; the chunk files' size).
        out: folder for the chunk files and study.json; None: in memory only.
        settings: JSON-able description of the study (hashed with runs, chunk, key, precision,
            metrics and the run function's identity; a different hash in `out` is refused).
        extra: JSON-able data stored in study.json when it is created (not hashed), or a
            callable returning it (called only then, by process 0), e.g. a bound curve.
        resume: continue the study in `out`, skipping its finished chunks.
        progress: True for a stderr progress line, False for none, or a callable (done, total).
        devices: local devices to shard the runs axis over (default: all local devices).
        keep_runs: also return all per-run outputs (`result.per_run`; memory grows with runs).
        on_chunk: called with the chunk index after each chunk computed (and written).
        coordinator, num_processes, process_id: start jax.distributed (multi-controller JAX)
            with these before anything else ("HOST:PORT" of process 0); each of the
            num_processes processes, started alike with its own process_id, computes its
            share of the chunks into the shared folder `out`. Unset ones are read from a
            SLURM or Open MPI environment. A running jax.distributed is used as it is.
        distributed: start jax.distributed from the SLURM / Open MPI environment alone.

    Raises ValueError on runs <= 0, chunk <= 0, an unusable `out` folder (a different study,
    this study without resume, a non-empty folder without a study, a foreign or corrupt chunk:
    named, with the way to recompute it), `StudyFolderInUse` (a ValueError) while another
    writer holds `out`, and RuntimeError (in every process) when a process of a multi-process
    study fails.
    """
    if isinstance(runs, bool) or int(runs) != runs or runs < 1:
        raise ValueError(f"runs must be a positive integer, got {runs!r}")
    if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if distributed or any(v is not None for v in (coordinator, num_processes, process_id)):
        init_distributed(coordinator, num_processes, process_id)
    runs, chunk = int(runs), min(int(chunk), int(runs))
    metrics = metrics if metrics is not None else Metrics()
    if isinstance(key, int):
        key = jax.random.PRNGKey(key)
    devices = list(devices) if devices is not None else jax.local_devices()
    if not devices:
        raise ValueError("devices is empty")
    nproc, proc = jax.process_count(), jax.process_index()
    nchunks = -(-runs // chunk)
    settings = dict(settings or {})
    header = {
        "format": FORMAT,
        "settings": settings,
        "runs": runs,
        "chunk": chunk,
        "key": _key_data(key),
        "x64": bool(jax.config.jax_enable_x64),
        "metrics": metrics.to_dict(),
        "run_fn": _run_fn_identity(run_fn),
    }
    hash_ = _study_hash(header)
    out = None if out is None else os.fspath(out)
    job = functools.partial(
        _run, run_fn, key, devices, metrics, runs, chunk, keep_runs=keep_runs,
        progress=progress, on_chunk=on_chunk, hash_=hash_,
    )  # fmt: skip
    if out is None:
        if nproc > 1:
            raise ValueError("a study over several processes needs a shared `out` folder")
        extra = _jsonable(extra() if callable(extra) else dict(extra or {}))
        return job(out=None, done=set(), mine=None).result(runs, settings, extra, None, None)

    sync = _Sync(nproc, proc) if nproc > 1 else None
    folder_lock = _Lock(os.path.join(out, _LOCK_FILE))
    slot_lock = _Lock(os.path.join(out, _slot_lock_name(proc)))
    try:

        def start():
            # process 0 alone holds the folder: it validates or writes study.json
            if proc != 0:
                return None
            if os.path.exists(out) and not os.path.isdir(out):
                raise ValueError(f"out={out!r} exists and is not a folder")
            if os.path.isdir(out) and not os.path.exists(os.path.join(out, STUDY_FILE)):
                if [n for n in os.listdir(out) if not _ours(n)]:
                    raise ValueError(f"{out!r} is not empty and holds no study; choose another")
            os.makedirs(out, exist_ok=True)
            if not folder_lock.acquire(0):
                raise _in_use(out, folder_lock)
            return _prepare_folder(out, header, hash_, resume, extra)

        _phase(sync, "start", start)

        def ready():
            # every process: the same study, its own slot, its own leftovers, its chunks on disk
            head = read_study(out)
            if head.get("hash") != hash_:
                raise ValueError(f"{out!r}: process {proc} has other settings than process 0")
            if not slot_lock.acquire(proc):
                raise _in_use(out, slot_lock)
            _clean_tmp(out, [proc])
            if proc == 0:
                _clean_dead_slots(out, nproc)
            done = _finished_chunks(out, nchunks)
            for i in sorted(done):
                if i % nproc == proc or nproc == 1:
                    _check_chunk_head(
                        _chunk_path(out, i), hash_, i * chunk, _chunk_n(i, chunk, runs)
                    )
            return head.get("extra", {}), done

        stored, done = _phase(sync, "ready", ready)

        mine = (lambda i: i % nproc == proc) if nproc > 1 else None
        reducer = _phase(sync, "done", lambda: job(out=out, done=done, mine=mine))
        if nproc > 1:  # every process reduces every chunk, in run order
            reducer = _reduce_folder(out, metrics, runs, chunk, hash_, keep_runs)
    finally:
        slot_lock.release()
        folder_lock.release()
    return reducer.result(runs, settings, _jsonable(stored), hash_, out)


def _chunk_n(i: int, chunk: int, runs: int) -> int:
    return min(chunk, runs - i * chunk)


def _run(
    run_fn, key, devices, metrics, runs, chunk, *, out, done, mine, keep_runs, progress,
    on_chunk, hash_,
) -> _Reducer:  # fmt: skip
    """Compute the chunks not in `done` (only those with mine(i), if given; then nothing is
    reduced here) and, alone, reduce every chunk in run order."""
    if progress is True:
        progress = Progress("runs")
    elif progress is False or progress is None:
        progress = Progress("runs", quiet=True)
    nchunks = -(-runs // chunk)
    todo = [i for i in range(nchunks) if i not in done and (mine is None or mine(i))]
    total_new = sum(_chunk_n(i, chunk, runs) for i in todo)
    ndev = len(devices)
    # at least 2 runs per device: XLA compiles a batch of 1 with the batch axis squeezed out,
    # which changes the last bits of some results; batches of >= 2 agree bit for bit
    B = max(-(-chunk // ndev), 2) * ndev
    fn = sharding = None
    reducer = _Reducer(metrics, keep_runs)
    spec = None
    new = 0
    slot = jax.process_index()
    for i in range(nchunks) if mine is None else todo:
        lo, n = i * chunk, _chunk_n(i, chunk, runs)
        if i in done:
            data = _load_chunk(out, i, lo, n, hash_, spec)
        else:
            if fn is None:
                fn, sharding = _batch_fn(run_fn, key, devices)
            idx = jax.device_put(np.arange(lo, lo + B, dtype=np.uint32), sharding)
            res = jax.device_get(fn(idx))
            if not isinstance(res, Mapping):
                raise TypeError(f"run_fn must return a dict of arrays, got {type(res)}")
            data = {str(k): np.asarray(v)[:n] for k, v in res.items()}
            if _RUN_INDEX in data or _STUDY_KEY in data:
                raise ValueError(f"run_fn output keys {_RUN_INDEX!r}, {_STUDY_KEY!r} are reserved")
            data[_RUN_INDEX] = np.arange(lo, lo + n, dtype=np.int64)
            if out is not None:
                stamped = {**data, _STUDY_KEY: np.array(hash_)}
                _atomic_write(_chunk_path(out, i), lambda fh, d=stamped: np.savez(fh, **d), slot)
            new += n
            progress(new, total_new)
            if on_chunk is not None:
                on_chunk(i)
        if spec is None:
            spec = {k: (v.shape[1:], v.dtype.str) for k, v in data.items()}
        if mine is None:
            reducer.add(data)
    return reducer


def _reduce_folder(out, metrics, runs, chunk, hash_, keep_runs) -> _Reducer:
    nchunks = -(-runs // chunk)
    missing = sorted(set(range(nchunks)) - _finished_chunks(out, nchunks))
    if missing:
        running = _Lock(os.path.join(out, _LOCK_FILE))
        state = (
            f"the study is still running ({running.holder()})"
            if running.busy()
            else "finish the study with resume=True (--resume)"
        )
        raise ValueError(
            f"{out!r}: {len(missing)} of {nchunks} chunks missing (first {missing[:5]}); {state}"
        )
    reducer = _Reducer(metrics, keep_runs)
    spec = None
    for i in range(nchunks):
        data = _load_chunk(out, i, i * chunk, _chunk_n(i, chunk, runs), hash_, spec)
        spec = spec or {k: (v.shape[1:], v.dtype.str) for k, v in data.items()}
        reducer.add(data)
    return reducer


def load_study(out: str | os.PathLike, *, keep_runs: bool = False) -> MonteCarloResult:
    """Reduce the study stored in `out` (all its chunks must be there; each is checked: study
    hash, run indices, readable data, or a ValueError names it)."""
    out = os.fspath(out)
    head = read_study(out)
    runs, chunk = int(head["runs"]), int(head["chunk"])
    reducer = _reduce_folder(
        out, Metrics.from_dict(head["metrics"]), runs, chunk, head["hash"], keep_runs
    )
    return reducer.result(runs, head["settings"], head.get("extra", {}), head["hash"], out)


def load_runs(out: str | os.PathLike, keys=None) -> dict[str, np.ndarray]:
    """All per-run outputs of the (finished part of the) study in `out`, in run order."""
    out = os.fspath(out)
    head = read_study(out)
    runs, chunk = int(head["runs"]), int(head["chunk"])
    parts: dict[str, list] = {}
    spec = None
    for i in sorted(_finished_chunks(out, -(-runs // chunk))):
        data = _load_chunk(out, i, i * chunk, _chunk_n(i, chunk, runs), head["hash"], spec)
        spec = spec or {k: (v.shape[1:], v.dtype.str) for k, v in data.items()}
        for k, v in data.items():
            if keys is None or k in keys or k == _RUN_INDEX:
                parts.setdefault("run_index" if k == _RUN_INDEX else k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}
