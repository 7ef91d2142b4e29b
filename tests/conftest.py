"""Test configuration: float64 everywhere (tests that need float32 use explicit float32 arrays),
XLA's cheap compilation, one compilation cache shared by every process of a run, and the order
in which the two xdist workers receive the test files."""

import os
import shutil
import tempfile

# Most of the suite's time is XLA compilation of programs that then run for milliseconds. The
# suite compiles them the cheap way: XLA:CPU's classic (non-MLIR) fusion emitters at the
# lowest backend optimisation level, which cuts the compile time of a bank or a refinement by
# 3 to 4 times and slows the compiled code down (2 to 6 times on long records); in all, the
# suite takes about 15 % less CPU than with the classic emitters alone and 40 % less than with
# XLA's defaults. The optimised HLO is the same: `test_emitters.py` checks that XLA's default
# compilation gives the same numbers on the bank's paths and the refinement. Set here, before
# jax starts its backend, and so inherited by the xdist workers, the subprocesses and the
# notebook kernels. A person's own setting of either in XLA_FLAGS wins.
TEST_XLA_FLAGS = {
    "xla_cpu_use_fusion_emitters": "false",
    "xla_backend_optimization_level": "0",
}
_flags = os.environ.get("XLA_FLAGS", "")
for _name, _value in TEST_XLA_FLAGS.items():
    if _name not in _flags:
        _flags = f"{_flags} --{_name}={_value}".strip()
os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# JAX starts here, on the devices the environment gives (one CPU device unless XLA_FLAGS says
# otherwise): a CLI test run in-process then cannot split this process into one device per
# core (`use_all_cpu_cores` leaves a started JAX alone), whichever test a worker runs first
jax.devices()

# Most of the suite's time is XLA compilation, and many tests compile the same program: the
# two xdist workers, the CLI and Monte Carlo subprocesses, notebook kernels, and closures that
# are new Python objects but lower to the same HLO (the in-memory jit cache misses those, the
# persistent cache keys on the HLO). One persistent cache per run, in a fresh temporary folder
# made by the process that starts the run and handed to every other process through the
# environment (jax reads JAX_COMPILATION_CACHE_DIR at import), then removed: nothing survives
# between runs, so a fresh clone takes as long as any other run.
_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
_OWN_CACHE = []  # the folder this process made, to remove at the end


def pytest_configure(config):
    if os.environ.get("PYTEST_XDIST_WORKER") is None:  # the controller, or a run without xdist
        path = tempfile.mkdtemp(prefix="adaptive_jax_test_xla_")
        _OWN_CACHE.append(path)
        os.environ[_CACHE_ENV] = path
        # cache every program, however fast it compiled: most are small and many repeat
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
        os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "-1"
    if _CACHE_ENV not in os.environ:  # a worker started by something else than this controller
        return
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)


def pytest_unconfigure(config):
    while _OWN_CACHE:
        shutil.rmtree(_OWN_CACHE.pop(), ignore_errors=True)


# Approximate seconds of each file in the default run (one process per file on a 2-core
# CPU; most of it is XLA compilation). pyproject runs the suite as `-n 2 --dist loadfile
# --no-loadscope-reorder`: whole files, handed in collection order to whichever worker is free.
# Collecting the longest files first (the longest-processing-time rule) lets the two workers
# finish together; by default xdist orders files by their number of tests, which put a long
# file with few tests last and left one worker idle for minutes. A file not listed goes last;
# a stale number only costs balance, never coverage. Measured as the sum of each file's test
# durations in a whole run (`python -m pytest --durations=0`, both workers busy); refresh a
# file's number when its cost moves.
FILE_CPU_S = {
    "test_refine.py": 107,
    "test_identify.py": 103,
    "test_notebooks_paper.py": 68,
    "test_north_finding.py": 61,
    "test_notebooks_models.py": 55,
    "test_smooth.py": 30,
    "test_notebooks.py": 29,
    "test_montecarlo.py": 27,
    "test_bank.py": 26,
    "test_error_analysis.py": 21,
    "test_kalman.py": 18,
    "test_bank_shared.py": 18,
    "test_emitters.py": 17,
    "test_adaptive_kf.py": 15,
    "test_trust_bank.py": 13,
    "test_study_folder.py": 12,
    "test_baselines.py": 8,
    "test_models.py": 6,
    "test_distributed.py": 6,
    "test_multisensor.py": 5,
    "test_numerics.py": 2,
    "test_plotting.py": 2,
    "test_grid.py": 1,
    "test_layers.py": 1,
    "test_benchmarks.py": 1,
}


def pytest_collection_modifyitems(config, items):
    # a stable sort: the tests of one file keep their order
    items.sort(key=lambda item: -FILE_CPU_S.get(item.path.name, 0))
