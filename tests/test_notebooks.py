"""The notebooks run end to end as a person runs them: each in its own Jupyter kernel (one
kernel per notebook, started in `notebooks/` with this checkout on the path), at the small
sizes (ADAPTIVE_JAX_NOTEBOOK_SMALL), with warnings as errors; no cell may leave an error or
stderr output. The numbers each notebook shows are then checked inside the same kernel against
independent references (`check_*` functions of these test files, called with the notebook's
globals).

This file: the grid-refinement and smoothing notebooks, and the runner the other notebook tests
share."""

import os
import pathlib

import nbformat
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parent.parent
NOTEBOOKS = ROOT / "notebooks"
TESTS = ROOT / "tests"

# run before the notebook's first cell: warnings fail the run, as in the test suite
_SETUP = "import warnings\nwarnings.simplefilter('error')"


def run_notebook(
    name: str, check: str | None = None, timeout_s: float = 600.0, devices: int = 1
) -> None:
    """Execute `notebooks/<name>` headless in a fresh kernel at the small sizes, then, when
    `check` ("module:function", a module in tests/) is given, call that function with the
    kernel's globals in the same kernel. Raises nbclient's CellExecutionError (with the
    cell's traceback) on any exception, including a failed check, and AssertionError on any
    error or stderr output of the notebook's own cells."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    cells = [c for c in nb.cells if c.cell_type == "code"]
    for c in cells:
        c.outputs = []
    run = nbformat.v4.new_notebook(metadata=nb.metadata)
    run.cells = [nbformat.v4.new_code_cell(_SETUP), *cells]
    if check is not None:
        module, fn = check.split(":")
        run.cells.append(
            nbformat.v4.new_code_cell(
                f"import sys\nsys.path.insert(0, {str(TESTS)!r})\n"
                f"import {module}\n{module}.{fn}(globals())"
            )
        )
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    # `devices` XLA CPU devices (1, as a notebook gets by default): a test that ran the CLI in
    # this worker may have left one device per core in XLA_FLAGS (`use_all_cpu_cores`)
    flags = os.environ.get("XLA_FLAGS", "").split()
    flags = [f for f in flags if not f.startswith("--xla_force_host_platform_device_count")]
    pool = {}
    if devices > 1:  # and a CPU pool of more threads than devices, as use_all_cpu_cores sets
        flags.append(f"--xla_force_host_platform_device_count={devices}")
        pool = {"PJRT_NPROC": str(devices + 1)}
    env = {
        **os.environ,
        "ADAPTIVE_JAX_NOTEBOOK_SMALL": "1",
        "PYTHONPATH": path,
        "XLA_FLAGS": " ".join(flags),
        **pool,
    }
    client = NotebookClient(
        run,
        timeout=timeout_s,
        startup_timeout=180,
        kernel_name="python3",
        resources={"metadata": {"path": str(NOTEBOOKS)}},
    )
    client.execute(env=env)
    bad = [
        (i, o.get("text") or o.get("evalue"))
        for i, c in enumerate(run.cells)
        for o in c.outputs
        if o.output_type == "error" or o.get("name") == "stderr"
    ]
    assert not bad, f"{name}: error or stderr outputs (cell, text): {bad}"


def test_grid_refinement_notebook():
    run_notebook("grid_refinement.ipynb", "test_notebooks:check_grid_refinement")


def check_grid_refinement(ns: dict) -> None:
    """The refined 5 × 5 grid reproduces the finest fixed grid's posterior moments and
    log-evidence; every refinement of the schedule succeeded and the SDs shrink along it."""
    import pytest

    assert ns["rep"].all_refined, ns["rep"]
    names = list(ns["rows"])
    ref, _ = ns["rows"][names[-2]]  # the finest fixed grid (the reference)
    new, _ = ns["rows"]["refined 5x5"]
    for k in ("s", "tau"):
        m0, s0 = float(ref.theta_mean[0][k][-1]), float(ref.theta_sd[0][k][-1])
        assert abs(float(new.theta_mean[0][k][-1]) - m0) < 0.02 * s0
        assert float(new.theta_sd[0][k][-1]) == pytest.approx(s0, rel=0.02)
    assert float(new.log_evidence[-1, 0]) == pytest.approx(float(ref.log_evidence[-1, 0]), abs=0.01)
    assert all(r.all_refined for r in ns["reps"])
    assert ns["sd_t"][-1] < ns["sd_t"][0]


def test_smoothing_notebook():
    run_notebook("smoothing.ipynb", "test_notebooks:check_smoothing")


def check_smoothing(ns: dict) -> None:
    """The smoothed drift d + ξ it plots equals a loop RTS smoother over every node (numpy,
    pseudo-inverse gain) mixed with the loop filter's full-record weights; the GM structure is
    identified."""
    import numpy as np
    import reference as ref

    h = ns["hyps"][0]
    mean, cov = ref.loop_smoothing_mixture(
        h.model,
        h.nodes(),
        np.asarray(ns["ys"]),
        np.asarray(ns["ts"]),
        log_prior=np.asarray(h.log_prior).reshape(-1),
        fixed=h.fixed,
    )
    steps = np.asarray(ns["sm"].steps)
    want_v = mean[steps] @ [1.0, 1.0]
    want_sd = np.sqrt(np.einsum("i,sij,j->s", [1.0, 1.0], cov[steps], [1.0, 1.0]))
    assert np.max(np.abs(ns["s_v"] - want_v)) < 1e-9 * np.max(np.abs(want_v))
    assert np.max(np.abs(ns["s_sd"] - want_sd)) < 1e-9 * np.max(want_sd)
    assert ns["sm_id"].names[int(np.argmax(ns["sm_id"].probabilities))] == "WN+B+GM"
