"""The study folder: `study.json`, atomically written chunks, the writer locks, resuming,
and reading a study back (`load_study`, `load_runs`, `read_study`)."""

from __future__ import annotations

import errno
import functools
import hashlib
import inspect
import json
import os
import re
import socket
import time
import warnings
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from .._version import __version__
from .statistics import (
    _CHUNK_RE,
    _RUN_INDEX,
    _STUDY_KEY,
    FORMAT,
    STUDY_FILE,
    Metrics,
    MonteCarloResult,
    _jsonable,
    _Reducer,
)


class StudyFolderInUse(ValueError):
    """The study folder is held by another writer (another process, or another study in this
    process); the message names the holder (pid, host, since when)."""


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


def _chunk_n(i: int, chunk: int, runs: int) -> int:
    return min(chunk, runs - i * chunk)
