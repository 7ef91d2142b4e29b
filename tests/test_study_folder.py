"""Study folders with several processes: one writer (a lock), chunks stamped with the study hash,
temporary files removed only by their owner, the run function and library versions recorded,
corrupt chunks named with the way to recompute them, and kill -9 at any moment then resume
equal to an uninterrupted study. The toy problem and helpers come from test_montecarlo."""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from test_montecarlo import HERE, KEY, TOY, assert_same, toy, toy_run_fn

from adaptive_jax.montecarlo import (
    StudyFolderInUse,
    load_runs,
    load_study,
    monte_carlo,
    read_study,
)


@pytest.fixture(scope="module")
def ref14():
    return toy(14, chunk=3)


def _start(code: str, env_extra=None) -> subprocess.Popen:
    prelude = textwrap.dedent(
        f"""
        import os, sys, time
        sys.path.insert(0, {HERE!r})
        import jax
        jax.config.update("jax_enable_x64", True)
        from test_montecarlo import toy
        """
    )
    return subprocess.Popen(
        [sys.executable, "-c", prelude + textwrap.dedent(code)],
        env={**os.environ, **(env_extra or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _wait_for(path, proc, timeout=120):
    t0 = time.monotonic()
    while not os.path.exists(path):
        if proc.poll() is not None:
            raise AssertionError(f"subprocess ended early: {proc.communicate()}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"timed out waiting for {path}")
        time.sleep(0.05)


def test_second_writer_refused_while_a_study_runs(tmp_path, ref14, capsys):
    """Two processes on one folder: the second (another study, the same study resumed, a CLI
    study) is refused with the first's pid while the first runs; the first is undisturbed."""
    from adaptive_jax.apps import cli

    out, started, go = tmp_path / "s", tmp_path / "started", tmp_path / "go"
    code = f"""
        def hold(i):
            if i == 0:  # chunk 0 is written: tell the parent, wait for its word
                open({str(started)!r}, "w").close()
                t0 = time.monotonic()
                while not os.path.exists({str(go)!r}) and time.monotonic() - t0 < 90:
                    time.sleep(0.05)
        toy(14, chunk=3, out={str(out)!r}, on_chunk=hold)
        """
    proc = _start(code)
    try:
        _wait_for(started, proc)
        pid = str(proc.pid)
        with pytest.raises(StudyFolderInUse, match=rf"in use by .*pid {pid}"):
            toy(14, chunk=3, out=out, settings={"other": 1}, resume=True)
        with pytest.raises(StudyFolderInUse, match="one writer at a time"):
            toy(14, chunk=3, out=out, resume=True)
        args = ["montecarlo", "north-finding", "--runs", "3", "--out", str(out), "--quiet"]
        with pytest.raises(SystemExit, match=rf"in use by .*pid {pid}"):
            cli.main([*args, "--seed", "5"])
        with pytest.raises(ValueError, match=rf"still running .*pid {pid}"):
            load_study(out)
    finally:
        go.touch()
        stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert_same(load_study(out), ref14)
    assert read_study(out)["settings"] == {}
    assert not [n for n in os.listdir(out) if n.endswith(".tmp")]


def test_second_study_in_the_same_process_refused(tmp_path, ref14):
    out = tmp_path / "s"
    refused = []

    def second(i):
        if i == 1:
            with pytest.raises(StudyFolderInUse, match="this process"):
                toy(14, chunk=3, out=out, settings={"b": 2})
            refused.append(i)

    assert_same(toy(14, chunk=3, out=out, on_chunk=second), ref14)
    assert refused == [1]
    assert_same(load_study(out), ref14)


def test_foreign_chunk_refused(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    toy(14, chunk=3, out=a, settings={"seed": "a"})
    toy(14, chunk=3, out=b, settings={"seed": "b"})  # other settings: another study hash
    shutil.copy(b / "chunk_000001.npz", a / "chunk_000001.npz")  # same run indices 3..5
    match = r"chunk_000001\.npz belongs to another study .*move it aside.*resume"
    with pytest.raises(ValueError, match=match):
        load_study(a)
    with pytest.raises(ValueError, match=match):
        toy(14, chunk=3, out=a, settings={"seed": "a"}, resume=True)
    with pytest.raises(ValueError, match=match):
        load_runs(a)


def test_corrupt_chunk_named_and_recomputed_after_moving_it_aside(tmp_path, ref14):
    out = tmp_path / "s"
    toy(14, chunk=3, out=out)
    path = out / "chunk_000002.npz"
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])  # a truncated file (a full disk, a bad copy)
    with pytest.raises(ValueError, match=r"chunk_000002\.npz is unreadable.*mv .*--resume"):
        load_study(out)
    with pytest.raises(ValueError, match=r"chunk_000002\.npz is unreadable"):
        toy(14, chunk=3, out=out, resume=True)
    # flipped bytes inside an array: zip's CRC check names the chunk too
    bad = bytearray(blob)
    bad[len(blob) // 2] ^= 0xFF
    path.write_bytes(bytes(bad))
    with pytest.raises(ValueError, match=r"chunk_000002\.npz is unreadable"):
        load_study(out)
    path.rename(out / "chunk_000002.npz.bad")  # what the message says to do
    done = []
    assert_same(toy(14, chunk=3, out=out, resume=True, on_chunk=done.append), ref14)
    assert done == [2]
    assert_same(load_study(out), ref14)


def test_study_json_records_versions_and_run_fn(tmp_path):
    import jax

    import adaptive_jax

    out = tmp_path / "s"
    toy(6, chunk=3, out=out)
    head = read_study(out)
    assert head["library"]["adaptive_jax"] == adaptive_jax.__version__
    assert head["library"]["jax"] == jax.__version__
    assert head["run_fn"]["name"] == "test_montecarlo.toy_run_fn"
    assert len(head["run_fn"]["source_sha256"]) == 64
    with np.load(out / "chunk_000000.npz") as z:
        assert str(z["__study__"]) == head["hash"]

    def other_run_fn(key):
        return toy_run_fn(key)

    with pytest.raises(ValueError, match=r"different study.*run_fn\.name"):
        monte_carlo(other_run_fn, 6, KEY, metrics=TOY, chunk=3, out=out, resume=True)
    head["library"]["jax"] = "0.0.1"  # as if started with another jax
    (out / "study.json").write_text(json.dumps(head))
    with pytest.warns(RuntimeWarning, match=r"other library versions.*'jax': \('0\.0\.1'"):
        toy(6, chunk=3, out=out, resume=True)


def test_tmp_files_removed_only_by_their_owner(tmp_path, ref14):
    """A crashed writer's temporary files go when the next holder of its slot starts; a live
    writer's (its slot lock held) are left alone."""
    out = tmp_path / "s"
    toy(14, chunk=3, out=out)
    (out / "chunk_000004.npz").unlink()
    stale0 = out / ".chunk_000004.npz.p0.host.999999.tmp"
    stale5 = out / ".chunk_000005.npz.p5.host.999998.tmp"
    live1 = out / ".chunk_000001.npz.p1.otherhost.4242.tmp"
    for p in (stale0, stale5, live1):
        p.write_bytes(b"partial")
    holder = subprocess.Popen(  # holds slot 1's lock as a live writer of slot 1 would
        [
            sys.executable,
            "-c",
            "import fcntl, sys, time; f = open(sys.argv[1], 'a');"
            "fcntl.flock(f, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)",
            str(out / "process_00001.lock"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert_same(toy(14, chunk=3, out=out, resume=True), ref14)
        assert not stale0.exists() and not stale5.exists()
        assert live1.read_bytes() == b"partial"
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()


# --------------------------------------------------------------------------------------------
# kill -9 at any moment, then resume


_KILLER = """
import os, signal, io
import numpy as np
import adaptive_jax.montecarlo as mc
KILL_AT = int(os.environ["KILL_AT"])
events = [0]

def event(what):
    events[0] += 1
    if events[0] == KILL_AT:
        os.kill(os.getpid(), signal.SIGKILL)

real_savez, real_fsync, real_replace = np.savez, os.fsync, os.replace

def savez(fh, **arrays):  # the file is on disk half written when the kill comes
    buf = io.BytesIO()
    real_savez(buf, **arrays)
    blob = buf.getvalue()
    fh.write(blob[: len(blob) // 2])
    fh.flush()
    event("half written")
    fh.write(blob[len(blob) // 2 :])

def fsync(fd):
    real_fsync(fd)
    event("written, not yet in place")

def replace(a, b):
    real_replace(a, b)
    event("in place")

np.savez, os.fsync, os.replace = savez, fsync, replace
"""


def _killed_run(out, kill_at, chunk=3):
    code = _KILLER + f"\ntoy(14, chunk={chunk}, out={str(out)!r}, resume=True)\n"
    proc = _start(code, {"KILL_AT": str(kill_at)})
    _, stderr = proc.communicate(timeout=120)
    return proc.returncode, stderr


def _kill_chain(out, kill_points):
    for k in kill_points:
        rc, stderr = _killed_run(out, k)
        assert rc == -signal.SIGKILL, (k, rc, stderr)


def test_sigkill_at_any_moment_then_resume_equals_uninterrupted(tmp_path, ref14):
    """kill -9 with study.json written but not yet in place, with a chunk written but not
    yet in place, with a chunk half written; each time resume (test_montecarlo kills just
    after a chunk is in place)."""
    out = tmp_path / "s"
    # events of a run: study.json (fsync, replace), then 3 per chunk (half written, fsync,
    # replace); each resumed run counts from 1 again, so the kills land: study.json written
    # but not in place; chunk 0 written but not in place; chunk 1 half written (chunk 0 done)
    _kill_chain(out, [1, 4, 4])
    left = sorted(os.listdir(out))
    assert "study.json" in left and "chunk_000000.npz" in left, left
    assert "chunk_000001.npz" not in left, left
    assert any(n.endswith(".tmp") for n in left), left  # the killed writer's leftovers
    done = []
    resumed = toy(14, chunk=3, out=out, resume=True, on_chunk=done.append)
    assert done == [1, 2, 3, 4]
    assert_same(resumed, ref14)
    assert_same(load_study(out), ref14)
    assert not [n for n in os.listdir(out) if n.endswith(".tmp")]


@pytest.mark.slow
def test_sigkill_at_every_event_then_resume(tmp_path, ref14):
    """Every kill point of a 5-chunk study, one after another in one folder."""
    out = tmp_path / "s"
    for k in range(1, 18):
        rc, stderr = _killed_run(out, k)
        if rc == 0:
            break
        assert rc == -signal.SIGKILL, (k, rc, stderr)
        try:
            head = read_study(out)
        except ValueError:
            continue
        assert head["runs"] == 14
    assert_same(toy(14, chunk=3, out=out, resume=True), ref14)


def test_folder_files_are_plain_json_and_npz(tmp_path):
    out = tmp_path / "s"
    toy(6, chunk=3, out=out)
    names = sorted(os.listdir(out))
    assert names == [
        "chunk_000000.npz",
        "chunk_000001.npz",
        "process_00000.lock",
        "study.json",
        "study.lock",
    ], names
    json.loads((out / "study.json").read_text())
