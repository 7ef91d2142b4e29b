"""Test configuration: float64 everywhere (tests that need float32 use explicit float32 arrays),
and the order in which the two xdist workers receive the test files."""

import jax

jax.config.update("jax_enable_x64", True)

# Approximate CPU seconds of each file in the default run (one process per file on a 2-core
# CPU; most of it is XLA compilation). pyproject runs the suite as `-n 2 --dist loadfile
# --no-loadscope-reorder`: whole files, handed in collection order to whichever worker is free.
# Collecting the longest files first (the longest-processing-time rule) lets the two workers
# finish together; by default xdist orders files by their number of tests, which put a long
# file with few tests last and left one worker idle for minutes. A file not listed goes last;
# a stale number only costs balance, never coverage.
FILE_CPU_S = {
    "test_refine.py": 250,
    "test_notebooks_models.py": 200,
    "test_notebooks_paper.py": 200,
    "test_north_finding.py": 170,
    "test_notebooks.py": 150,
    "test_error_analysis.py": 105,
    "test_smooth.py": 105,
    "test_bank.py": 95,
    "test_montecarlo.py": 90,
    "test_identify.py": 420,
    "test_bank_shared.py": 80,
    "test_trust_bank.py": 45,
    "test_adaptive_kf.py": 25,
    "test_baselines.py": 25,
    "test_study_folder.py": 22,
    "test_kalman.py": 20,
    "test_distributed.py": 15,
    "test_models.py": 12,
    "test_plotting.py": 8,
    "test_numerics.py": 7,
    "test_layers.py": 5,
    "test_grid.py": 3,
}


def pytest_collection_modifyitems(config, items):
    # a stable sort: the tests of one file keep their order
    items.sort(key=lambda item: -FILE_CPU_S.get(item.path.name, 0))
