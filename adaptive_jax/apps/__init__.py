"""Applications built on the library: nothing below imports from here.

- `north_finding`: the paper's example (a rotating gyro, heading K and drift parameters
  unknown), its bank, baselines, exact error curves and summaries; `north_finding_mc`: the
  same as a Monte Carlo study (`run_fn`, `study`, `run_study`).
- `plotting`: figures from bank, study and identification results.
- `identify_cli`, `identify_figure`: the `adaptive-jax identify` command and its figure.
- `cli`: the `adaptive-jax` command line (`python -m adaptive_jax --help`).
"""
