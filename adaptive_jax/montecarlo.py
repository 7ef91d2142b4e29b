"""Monte Carlo accuracy studies at scale (DESIGN.md §8-9).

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
uses `fold_in(key, r)`, so per-run results do not depend on the chunk size or device count.

Output folder (`out`). Each finished chunk is written atomically (temporary file, then
`os.replace`) as `chunk_NNNNNN.npz` holding the per-run outputs of its runs and their indices;
`study.json` holds the settings, the metrics, the run count, chunk size, key and precision, and
a SHA-256 hash of them. Restarting with `resume=True` skips the chunks on disk, so a killed
study loses at most the chunk in flight. A folder holding a study with another hash is refused
(nothing is overwritten); so is a folder holding this very study without `resume=True`, and a
non-empty folder that holds no study.

Reduction. Statistics are streamed through the per-run outputs in run order, chunk after chunk,
each sum accumulated sequentially over runs (`np.cumsum` along the runs axis, carried from chunk
to chunk) in float64. The sums, hence every statistic, are bit-identical whatever the chunk
size or device count, given the same per-run outputs. Memory: one chunk's working set plus the
per-run final values (the last saved step of every (S, ...) output, scalars as they are).

Statistics per saved step (over the n runs whose values are finite there; n = R normally):
RMSE = sqrt(Σ e² / n); RMS SD = sqrt(Σ sd² / n); their ratio with the Monte Carlo interval
ratio × (1 ± 1.96 / sqrt(2n)) (the relative SE of an RMS of n Gaussian values is 1/sqrt(2n));
mean NEES = Σ (e² / sd²) / n, whose 95 % interval under calibration is [χ²_n(0.025), χ²_n(0.975)]
/ n (computed here without scipy); per hypothesis the mean probability, the fraction of runs in
which it is the most probable, the fraction of runs that decided for it by that step, and the
decision-time distribution (counts per saved step, quantiles).

Several hosts: call `jax.distributed.initialize()` first (the CLI does with `--distributed` or
ADAPTIVE_JAX_DISTRIBUTED=1). With `jax.process_count() > 1` process p computes the chunks i
with i % process_count == p on its local devices and writes its own chunk files into `out`,
which must be a folder shared by all processes; process 0 creates `study.json`; after a barrier
every process reduces all chunks from the folder.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np

from ._progress import Progress

FORMAT = "adaptive_jax.montecarlo/1"
STUDY_FILE = "study.json"
_CHUNK_RE = re.compile(r"^chunk_(\d{6})\.npz$")
_RUN_INDEX = "__run_index__"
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


@dataclasses.dataclass
class MonteCarloResult:
    """Reduced study. Per quantity (dict `quantities[name]`, arrays over saved steps (S,)):
    count, rmse, rms_sd, ratio, ratio_lo, ratio_hi, nees, nees_lo, nees_hi (the last six only
    with an SD). Hypotheses, arrays (S, K): probability_mean, argmax_fraction, decided_fraction,
    decision_counts (runs deciding at each saved step); decision_time: per hypothesis the count
    and quantiles of the decision times. `final`: per-run final values (R, ...); `per_run`: all
    per-run outputs (only with keep_runs=True)."""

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

    def add(self, data: Mapping[str, np.ndarray]) -> None:
        m = self.metrics
        n = len(data[_RUN_INDEX])
        self.n += n
        for name, q in m.quantities.items():
            e = _need(data, q.error).astype(np.float64)
            ok = np.isfinite(e)
            if q.sd is not None:
                sd = _need(data, q.sd).astype(np.float64)
                ok &= np.isfinite(sd) & (sd > 0)
                sd = np.where(ok, sd, 1.0)
            e = np.where(ok, e, 0.0)
            self._acc(f"{name}/count", ok.astype(np.int64))
            self._acc(f"{name}/e2", e * e)
            if q.sd is not None:
                self._acc(f"{name}/sd2", np.where(ok, sd * sd, 0.0))
                self._acc(f"{name}/nees", np.where(ok, (e / sd) ** 2, 0.0))
        if m.probabilities is not None:
            p = _need(data, m.probabilities).astype(np.float64)  # (n, S, K)
            self._acc("prob/sum", p)
            top = np.argmax(p, axis=-1)
            self._acc("prob/argmax", (top[..., None] == np.arange(p.shape[-1])).astype(np.int64))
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
        quantities = {}
        with np.errstate(divide="ignore", invalid="ignore"):
            for name, q in m.quantities.items():
                cnt = self.sums[f"{name}/count"]
                st = {"count": cnt, "rmse": np.sqrt(self.sums[f"{name}/e2"] / cnt)}
                if q.sd is not None:
                    st["rms_sd"] = np.sqrt(self.sums[f"{name}/sd2"] / cnt)
                    st["ratio"] = st["rmse"] / st["rms_sd"]
                    st["ratio_lo"], st["ratio_hi"] = ratio_interval(st["ratio"], cnt)
                    st["nees"] = self.sums[f"{name}/nees"] / cnt
                    st["nees_lo"], st["nees_hi"] = _chi2_interval_over_n(cnt)
                quantities[name] = st
        prob = argmax = decided = counts = dtime = None
        if m.probabilities is not None:
            prob = self.sums["prob/sum"] / runs
            argmax = self.sums["prob/argmax"] / runs
        if m.decision is not None and m.decision_step is not None:
            K = len(m.hypotheses) if m.hypotheses else (prob.shape[-1] if prob is not None else 0)
            K = max(K, int(final[m.decision].max()) + 1)
            dec = final[m.decision].astype(np.int64)
            step = final[m.decision_step].astype(np.int64)
            names = list(m.hypotheses) + [f"h{k}" for k in range(len(m.hypotheses), K)]
            dt = m.dt if m.dt is not None else 1.0
            dtime = {"undecided": int(np.sum(dec < 0))}
            for k in range(K):
                t = np.sort((step[dec == k] + 1) * dt)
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
                hit = dec >= 0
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
        )


def _need(data, key):
    if key not in data:
        raise KeyError(f"run_fn output has no {key!r} (outputs: {sorted(data)})")
    return np.asarray(data[key])


# --------------------------------------------------------------------------------------------
# files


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


def _atomic_write(path: str, write: Callable[[Any], None]) -> None:
    tmp = os.path.join(
        os.path.dirname(path),
        f".{os.path.basename(path)}.p{jax.process_index()}.{os.getpid()}.tmp",
    )
    try:
        with open(tmp, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def _chunk_path(out: str, i: int) -> str:
    return os.path.join(out, f"chunk_{i:06d}.npz")


def _finished_chunks(out: str, nchunks: int) -> set[int]:
    done = set()
    for name in os.listdir(out):
        mt = _CHUNK_RE.match(name)
        if mt:
            i = int(mt.group(1))
            if i >= nchunks:
                raise ValueError(f"{out}: chunk file {name} is beyond this study's {nchunks}")
            done.add(i)
    return done


def _load_chunk(out: str, i: int, lo: int, n: int) -> dict:
    with np.load(_chunk_path(out, i)) as z:
        data = {k: z[k] for k in z.files}
    idx = data.get(_RUN_INDEX)
    if idx is None or not np.array_equal(idx, np.arange(lo, lo + n)):
        raise ValueError(f"{_chunk_path(out, i)} does not hold runs {lo}..{lo + n - 1}")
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
        raise ValueError(f"{path} is not a {FORMAT} study (format {head.get('format')!r})")
    return head


def _diff_keys(a, b, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: {a!r} -> {b!r}"]


def _prepare_folder(out: str, header: dict, hash_: str, resume: bool, extra) -> dict:
    """Create or validate the study folder; returns the stored extra."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"out={out!r} exists and is not a folder")
    path = os.path.join(out, STUDY_FILE)
    if os.path.isdir(out) and os.path.exists(path):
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
        return old.get("extra", {})
    if os.path.isdir(out) and [n for n in os.listdir(out) if not n.startswith(".")]:
        raise ValueError(f"{out!r} is not empty and holds no study; choose another folder")
    os.makedirs(out, exist_ok=True)
    extra = extra() if callable(extra) else (extra or {})
    doc = {**_jsonable(header), "hash": hash_, "extra": _jsonable(extra)}
    _atomic_write(path, lambda fh: fh.write(json.dumps(doc, indent=1).encode()))
    return doc["extra"]


def _clean_tmp(out: str) -> None:
    mark = f".p{jax.process_index()}."
    for name in os.listdir(out):
        if name.startswith(".chunk_") and name.endswith(".tmp") and mark in name:
            os.remove(os.path.join(out, name))


def _barrier(name: str) -> None:
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices(name)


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
) -> MonteCarloResult:
    """Run `run_fn(fold_in(key, r))` for r < runs in chunks and reduce (module docstring).

    Args:
        run_fn: key -> dict of arrays (one run), jittable and vmappable.
        runs: number of runs (> 0).
        key: root PRNG key (or an int seed).
        metrics: what the outputs are (`Metrics`); None: only per-run final values.
        chunk: runs per chunk (one compiled batch shape; the chunk files' size).
        out: folder for the chunk files and study.json; None: in memory only.
        settings: JSON-able description of the study (hashed with runs, chunk, key, precision
            and metrics; a different hash in `out` is refused).
        extra: JSON-able data stored in study.json when it is created (not hashed), or a
            callable returning it (called only then), e.g. a bound curve.
        resume: continue the study in `out`, skipping its finished chunks.
        progress: True for a stderr progress line, False for none, or a callable (done, total).
        devices: devices to shard the runs axis over (default: all local devices).
        keep_runs: also return all per-run outputs (`result.per_run`; memory grows with runs).
        on_chunk: called with the chunk index after each chunk computed (and written).

    Raises ValueError on runs <= 0, chunk <= 0 or an unusable `out` folder.
    """
    if isinstance(runs, bool) or int(runs) != runs or runs < 1:
        raise ValueError(f"runs must be a positive integer, got {runs!r}")
    if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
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
    }
    hash_ = _study_hash(header)
    out = None if out is None else os.fspath(out)
    done: set[int] = set()
    if out is not None:
        if proc == 0:
            extra = _prepare_folder(out, header, hash_, resume, extra)
        if nproc > 1:
            _barrier("adaptive_jax.montecarlo.start")
            if proc != 0:
                extra = read_study(out).get("extra", {})
                if read_study(out).get("hash") != hash_:
                    raise ValueError(f"{out!r}: process {proc} has other settings than 0")
        _clean_tmp(out)
        done = _finished_chunks(out, nchunks)
    else:
        if nproc > 1:
            raise ValueError("several processes need a shared `out` folder")
        extra = extra() if callable(extra) else dict(extra or {})
    extra = _jsonable(extra)

    if progress is True:
        progress = Progress("runs")
    elif progress is False or progress is None:
        progress = Progress("runs", quiet=True)
    todo = [i for i in range(nchunks) if i % nproc == proc and i not in done]
    total_new = sum(min(chunk, runs - i * chunk) for i in todo)
    ndev = len(devices)
    # at least 2 runs per device: XLA compiles a batch of 1 with the batch axis squeezed out,
    # which changes the last bits of some results; batches of >= 2 agree bit for bit
    B = max(-(-chunk // ndev), 2) * ndev
    fn = sharding = None
    reducer = _Reducer(metrics, keep_runs)
    new = 0
    for i in range(nchunks) if nproc == 1 else todo:
        lo = i * chunk
        n = min(chunk, runs - lo)
        if i in done:
            reducer.add(_load_chunk(out, i, lo, n))
            continue
        if fn is None:
            fn, sharding = _batch_fn(run_fn, key, devices)
        idx = jax.device_put(np.arange(lo, lo + B, dtype=np.uint32), sharding)
        res = jax.device_get(fn(idx))
        if not isinstance(res, Mapping):
            raise TypeError(f"run_fn must return a dict of arrays, got {type(res)}")
        data = {str(k): np.asarray(v)[:n] for k, v in res.items()}
        if _RUN_INDEX in data:
            raise ValueError(f"run_fn output key {_RUN_INDEX!r} is reserved")
        data[_RUN_INDEX] = np.arange(lo, lo + n, dtype=np.int64)
        if out is not None:
            _atomic_write(_chunk_path(out, i), lambda fh, d=data: np.savez(fh, **d))
        if nproc == 1:
            reducer.add(data)
        new += n
        progress(new, total_new)
        if on_chunk is not None:
            on_chunk(i)
    if nproc > 1:
        _barrier("adaptive_jax.montecarlo.done")
        reducer = _Reducer(metrics, keep_runs)
        for i in range(nchunks):
            reducer.add(_load_chunk(out, i, i * chunk, min(chunk, runs - i * chunk)))
    return reducer.result(runs, settings, extra, hash_ if out else None, out)


def load_study(out: str | os.PathLike, *, keep_runs: bool = False) -> MonteCarloResult:
    """Reduce the study stored in `out` (all its chunks must be there)."""
    out = os.fspath(out)
    head = read_study(out)
    runs, chunk = int(head["runs"]), int(head["chunk"])
    nchunks = -(-runs // chunk)
    missing = sorted(set(range(nchunks)) - _finished_chunks(out, nchunks))
    if missing:
        raise ValueError(
            f"{out!r}: {len(missing)} of {nchunks} chunks missing (first {missing[:5]}); "
            "finish the study with resume"
        )
    reducer = _Reducer(Metrics.from_dict(head["metrics"]), keep_runs)
    for i in range(nchunks):
        reducer.add(_load_chunk(out, i, i * chunk, min(chunk, runs - i * chunk)))
    return reducer.result(runs, head["settings"], head.get("extra", {}), head["hash"], out)


def load_runs(out: str | os.PathLike, keys=None) -> dict[str, np.ndarray]:
    """All per-run outputs of the (finished part of the) study in `out`, in run order."""
    out = os.fspath(out)
    head = read_study(out)
    runs, chunk = int(head["runs"]), int(head["chunk"])
    parts: dict[str, list] = {}
    for i in sorted(_finished_chunks(out, -(-runs // chunk))):
        data = _load_chunk(out, i, i * chunk, min(chunk, runs - i * chunk))
        for k, v in data.items():
            if keys is None or k in keys or k == _RUN_INDEX:
                parts.setdefault("run_index" if k == _RUN_INDEX else k, []).append(v)
    return {k: np.concatenate(v) for k, v in parts.items()}
