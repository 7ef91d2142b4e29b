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
