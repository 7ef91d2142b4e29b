"""Studies over several processes on jax.distributed (multi-controller JAX), two processes on
localhost CPU: each writes its share of the chunks into one folder, and the result equals a
one-process study bit for bit (and with other device counts per process). One process is
started with explicit arguments, the other from a SLURM environment, as `srun` sets it."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import pytest
from test_montecarlo import HERE, toy

from adaptive_jax.montecarlo import load_study, read_study

_PROC = """
import json, sys
sys.path.insert(0, {here!r})
import jax
jax.config.update("jax_enable_x64", True)
from test_montecarlo import toy  # starts no JAX backend: jax.distributed can still start
kw = json.loads(sys.argv[1])
res = toy(14, chunk=3, out={out!r}, **kw)
assert jax.process_count() == 2, jax.process_count()
with open(sys.argv[2], "w") as fh:
    json.dump({{"summary": res.summary(), "devices": len(jax.local_devices())}}, fh)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _clean_env(devices: int) -> dict:
    # no scheduler or JAX settings from outside, except the run's shared compilation cache
    keep = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")
    keep += ("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES",)
    env = {
        k: v
        for k, v in os.environ.items()
        if k in keep or not k.startswith(("SLURM_", "OMPI_", "JAX_"))
    }
    env["JAX_PLATFORMS"] = "cpu"
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}"
    env["XLA_FLAGS"] = flags.strip()
    env["PJRT_NPROC"] = str(devices + 1)  # more CPU pool threads than devices (docs/montecarlo.md)
    return env


def _run_pair(cmds_envs, timeout=180):
    """Start the processes together; wait for all (killing all on a timeout)."""
    procs = [
        subprocess.Popen(c, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for c, e in cmds_envs
    ]
    outs = []
    try:
        for p in procs:
            outs.append(p.communicate(timeout=timeout))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    return [(p.returncode, o[0], o[1]) for p, o in zip(procs, outs, strict=True)]


def _slurm_env(devices: int, port: int, rank: int, ntasks: int = 2) -> dict:
    env = _clean_env(devices)
    env.update(
        SLURM_JOB_ID="4242",
        SLURM_STEP_NODELIST="localhost",
        SLURM_NTASKS=str(ntasks),
        SLURM_PROCID=str(rank),
        SLURM_LOCALID=str(rank),
        JAX_COORDINATOR_PORT=str(port),
    )
    return env


def _same(a: dict, b: dict) -> None:
    a, b = dict(a), dict(b)
    a.pop("hash"), b.pop("hash")
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def test_two_processes_equal_one_process(tmp_path):
    out, port = tmp_path / "s", _free_port()
    code = textwrap.dedent(_PROC.format(here=HERE, out=str(out)))
    explicit = {"coordinator": f"localhost:{port}", "num_processes": 2, "process_id": 0}
    res = _run_pair(
        [
            (
                [sys.executable, "-c", code, json.dumps(explicit), str(tmp_path / "r0.json")],
                _clean_env(2),
            ),
            (
                [
                    sys.executable,
                    "-c",
                    code,
                    json.dumps({"distributed": True}),
                    str(tmp_path / "r1.json"),
                ],
                _slurm_env(1, port, rank=1),
            ),
        ]
    )
    for rc, _, err in res:
        assert rc == 0, err[-3000:]
    ref = toy(14, chunk=3).summary()  # one process, one device
    got = [json.loads((tmp_path / f"r{p}.json").read_text()) for p in (0, 1)]
    assert [g["devices"] for g in got] == [2, 1]
    for g in got:  # every process returns the whole study
        _same(g["summary"], ref)
    _same(load_study(out).summary(), ref)
    assert sorted(n for n in os.listdir(out) if n.startswith("process_")) == [
        "process_00000.lock",
        "process_00001.lock",
    ]
    assert read_study(out)["runs"] == 14
    # the folder resumes with one process (nothing left to do) and gives the same again
    done = []
    _same(toy(14, chunk=3, out=out, resume=True, on_chunk=done.append).summary(), ref)
    assert done == []


@pytest.mark.slow
def test_processes_that_disagree_fail_together(tmp_path):
    """Process 1 (started from an Open MPI environment, as mpirun sets it) with other
    settings: both processes stop with an error naming it, no hang."""
    out, port = tmp_path / "s", _free_port()
    code = textwrap.dedent(_PROC.format(here=HERE, out=str(out)))
    p0 = {"coordinator": f"localhost:{port}", "num_processes": 2, "process_id": 0}
    ompi = _clean_env(1)
    ompi.update(
        OMPI_MCA_orte_hnp_uri="4096.0;tcp://127.0.0.1:1234",
        OMPI_COMM_WORLD_SIZE="2",
        OMPI_COMM_WORLD_RANK="1",
        OMPI_COMM_WORLD_LOCAL_RANK="1",
        JAX_COORDINATOR_PORT=str(port),
    )
    p1 = {"distributed": True, "settings": {"other": 1}}
    res = _run_pair(
        [
            ([sys.executable, "-c", code, json.dumps(p0), "-"], _clean_env(1)),
            ([sys.executable, "-c", code, json.dumps(p1), "-"], ompi),
        ]
    )
    assert res[0][0] != 0 and res[1][0] != 0
    assert "process 1 of 2 failed" in res[0][2], res[0][2][-2000:]
    assert "other settings than process 0" in res[1][2], res[1][2][-2000:]


def test_cli_distributed_arguments_checked(capsys):
    import jax

    from adaptive_jax.apps import cli

    jax.devices()  # JAX has started here (else the last call below would start a real job)
    args = ["montecarlo", "north-finding", "--runs", "3", "--out", "unused", "--quiet"]
    with pytest.raises(SystemExit, match=r"coordinator must be 'HOST:PORT'"):
        cli.main([*args, "--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"])
    with pytest.raises(SystemExit, match=r"process_id must be in 0\.\.num_processes - 1 = 1"):
        cli.main([*args, "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"])
    with pytest.raises(SystemExit, match="num_processes must be >= 1"):
        cli.main([*args, "--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"])
    # this test process has started JAX already: the message says what to do
    with pytest.raises(SystemExit, match="must start before anything in this process uses JAX"):
        cli.main([*args, "--coordinator", "h:1", "--num-processes", "2", "--process-id", "0"])
    assert not os.path.exists("unused")


@pytest.mark.slow
def test_cli_two_processes_then_report_equals_one_process(tmp_path):
    """`adaptive-jax montecarlo ... --coordinator --num-processes --process-id` in two
    processes, then `adaptive-jax report`: the same JSON as a one-process study's."""
    port = _free_port()
    common = ["--runs", "5", "--duration", "2", "--chunk", "2", "--quiet"]
    cli = [sys.executable, "-m", "adaptive_jax", "montecarlo", "north-finding", *common]
    root = os.path.dirname(HERE)

    def env(devices):
        e = _clean_env(devices)
        e["PYTHONPATH"] = root
        return e

    dist = ["--coordinator", f"localhost:{port}", "--num-processes", "2"]
    res = _run_pair(
        [
            ([*cli, "--out", str(tmp_path / "two"), *dist, "--process-id", "0"], env(2)),
            ([*cli, "--out", str(tmp_path / "two"), *dist, "--process-id", "1"], env(1)),
        ],
        timeout=400,
    )
    for rc, _, err in res:
        assert rc == 0, err[-3000:]
    assert "2 processes wrote" in res[0][1] and res[1][1] == ""
    ((rc, _, err),) = _run_pair([([*cli, "--out", str(tmp_path / "one")], env(1))], timeout=400)
    assert rc == 0, err[-3000:]
    reports = []
    for name in ("two", "one"):
        js = tmp_path / f"{name}.json"
        rep = [sys.executable, "-m", "adaptive_jax", "report", str(tmp_path / name)]
        subprocess.run([*rep, "--json", str(js)], env=env(1), check=True, timeout=120)
        reports.append(json.loads(js.read_text()))
    _same(*reports)
