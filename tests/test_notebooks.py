"""The notebooks run end to end: their code cells in order, figures on the Agg backend, and
the numbers they show agree with their own reference (the finest fixed grid)."""

import json
import pathlib

import matplotlib
import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"


def run_notebook(name: str) -> dict:
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns: dict = {}
    for i, cell in enumerate(json.loads((NOTEBOOKS / name).read_text())["cells"]):
        if cell["cell_type"] == "code":
            exec(compile("".join(cell["source"]), f"{name}[{i}]", "exec"), ns)
    plt.close("all")
    return ns


def test_grid_refinement_notebook():
    ns = run_notebook("grid_refinement.ipynb")
    assert ns["rep"].all_refined, ns["rep"]
    ref, _ = ns["rows"]["fixed 150x150"]
    new, _ = ns["rows"]["refined 5x5"]
    for k in ("s", "tau"):
        m0, s0 = float(ref.theta_mean[0][k][-1]), float(ref.theta_sd[0][k][-1])
        assert abs(float(new.theta_mean[0][k][-1]) - m0) < 0.02 * s0
        assert float(new.theta_sd[0][k][-1]) == pytest.approx(s0, rel=0.02)
    assert float(new.log_evidence[-1, 0]) == pytest.approx(float(ref.log_evidence[-1, 0]), abs=0.01)
    assert all(r.all_refined for r in ns["reps"])
    assert ns["sd_t"][-1] < ns["sd_t"][0]


def test_smoothing_notebook(monkeypatch):
    """At its small size (ADAPTIVE_JAX_NOTEBOOK_SMALL): the smoothed drift d + ξ it plots
    equals a loop RTS smoother over every node (numpy, pseudo-inverse gain) mixed with the
    loop filter's full-record weights; the GM structure is identified."""
    import numpy as np
    import reference as ref

    monkeypatch.setenv("ADAPTIVE_JAX_NOTEBOOK_SMALL", "1")
    ns = run_notebook("smoothing.ipynb")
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
