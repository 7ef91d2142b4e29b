"""`monte_carlo`: chunks of vmapped runs through one compiled, sharded function, written into
the study folder and reduced in run order; several processes agree through jax.distributed."""

from __future__ import annotations

import functools
import os
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
from jax._src import distributed as jax_distributed

from .._devices import cpu_pool_size, init_distributed
from .._progress import Progress
from .folder import (
    _LOCK_FILE,
    _atomic_write,
    _check_chunk_head,
    _chunk_n,
    _chunk_path,
    _clean_dead_slots,
    _clean_tmp,
    _finished_chunks,
    _in_use,
    _load_chunk,
    _Lock,
    _ours,
    _prepare_folder,
    _reduce_folder,
    _run_fn_identity,
    _slot_lock_name,
    _study_hash,
    read_study,
)
from .statistics import (
    _RUN_INDEX,
    _STUDY_KEY,
    FORMAT,
    STUDY_FILE,
    Metrics,
    MonteCarloResult,
    _jsonable,
    _Reducer,
)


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


def _safe_cpu_devices(devices: list) -> list:
    """At most cpu_pool_size() - 1 CPU devices (`adaptive_jax._devices.cpu_pool_size`: a
    program over as many CPU devices as the client's pool has threads can deadlock), with a
    warning saying how to use them all."""
    cpu = [d for d in devices if d.platform == "cpu"]
    pool = cpu_pool_size()
    if len(cpu) < 2 or len(cpu) < pool:
        return devices
    keep = max(pool - 1, 1)
    warnings.warn(
        f"monte_carlo: {len(cpu)} CPU devices but XLA's CPU thread pool has {pool} threads; "
        f"a program over that many devices can deadlock, so the runs are sharded over "
        f"{keep} of them. To use all, set PJRT_NPROC={len(cpu) + 1} (or more) in the "
        "environment before JAX starts (adaptive_jax.use_all_cpu_cores does).",
        RuntimeWarning,
        stacklevel=3,
    )
    drop = set(cpu[keep:])
    return [d for d in devices if d not in drop]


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
    devices = _safe_cpu_devices(devices)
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
