"""Monte Carlo accuracy studies at scale.

`monte_carlo(run_fn, runs, key, ...)` runs `run_fn(fold_in(key, r))` for r = 0 .. runs − 1 and
reduces the per-run outputs to accuracy curves. `run_fn(key) -> dict[str, array]` is one
simulated run (simulate + estimate), jittable; `Metrics` declares which outputs are what:

- quantities: per estimated quantity the output holding its error (S,) (estimate − truth,
  already wrapped by run_fn for angles, so the RMSE here is a plain RMS) and, optionally, the
  output holding its computed SD (S,);
- the hypothesis probabilities (S, K), the decision (index of the hypothesis decided for, −1
  if none) and the decision step (0-based step index, −1 if none); `saved_steps` (S,) are the
  0-based step indices of the S saved steps, `dt` the time per step.

Execution. Runs go in chunks of `chunk` runs through one compiled function: `jax.vmap` over the
run indices, `jax.jit` with the runs axis sharded over a one-axis mesh of the local devices
(`NamedSharding(mesh, P("runs"))`). The compiled batch has a constant shape, `chunk` rounded
up to a multiple of the device count; the padding (and the unused tail of the last chunk) are
extra run indices whose outputs are dropped before anything is stored or reduced. Run r always
uses `fold_in(key, r)`, so per-run results do not depend on the chunk size, device count or
process count.

Output folder (`out`). Each finished chunk is written atomically (temporary file, fsync, then
`os.replace`) as `chunk_NNNNNN.npz` holding the per-run outputs of its runs, their indices and
the study hash; `study.json` holds the settings, the metrics, the run count, chunk size, key,
precision, the run function's identity (qualified name, SHA-256 of its source) and a SHA-256
hash of all these, and the library versions that created it. Restarting with `resume=True`
skips the chunks on disk, so a killed study (kill -9 at any moment) loses at most the chunks in
flight, and the resumed study is bit-identical to an uninterrupted one. Refused, with nothing
overwritten: a folder holding a study with another hash; this very study without
`resume=True`; a non-empty folder that holds no study; a chunk stamped with another study's
hash, or unreadable, or not holding its runs (the error names the file: move it aside and
resume to recompute it).

One writer. The writer holds `study.lock` (an advisory `flock`, released by the kernel when
the process dies) for the whole study; a second writer, from another process or from this one,
gets `StudyFolderInUse` naming the holder's pid, host and start time. In a study over several
processes, process 0 holds `study.lock` and alone creates or validates `study.json`, and each
process p holds `process_PPPPP.lock`, the lock of its slot, and writes only the chunks
i ≡ p (mod process count). Temporary files are named `.<file>.p<slot>.<host>.<pid>.tmp`: a
writer removes its own when a write fails; files left by a writer that died are removed by the
next holder of that slot's lock, never by a process that does not hold it.

Reduction. Statistics are streamed through the per-run outputs in run order, chunk after chunk,
each sum accumulated sequentially over runs (`np.cumsum` along the runs axis, carried from chunk
to chunk) in float64. The sums, hence every statistic, are bit-identical whatever the chunk
size, device count or process count, given the same per-run outputs. Memory: one chunk's
working set plus the per-run final values (the last saved step of every (S, ...) output,
scalars as they are).

Statistics per saved step; every run is kept, and each statistic reports over how many runs it
is taken (`count`, `sd_count`, `nees_count`, `probability_count`) and how many it left out and
why (`excluded`). With n runs whose error is finite (n = R normally): RMSE = sqrt(Σ e² / n);
over the n_sd of them whose computed SD is finite and >= 0 (an SD of 0, a collapsed filter,
stays in): RMS SD = sqrt(Σ sd² / n_sd) and the ratio RMSE / RMS SD over those same runs, with
the Monte Carlo interval ratio × (1 ± 1.96 / sqrt(2 n_sd)) (the relative SE of an RMS of n
Gaussian values is 1/sqrt(2n)); over the n_nees of them with SD > 0 (NEES is infinite at
SD 0): mean NEES = Σ (e² / sd²) / n_nees, whose 95 % interval under calibration is
[χ²_n(0.025), χ²_n(0.975)] / n with n = n_nees (computed here without scipy). Per hypothesis,
over the runs whose probabilities are all finite at the step: the mean probability and the
fraction of runs in which it is the most probable; over all runs: the fraction of runs that
decided for it by that step, and the decision-time distribution (counts per saved step,
quantiles; invalid decisions are counted apart).

Several processes or hosts (multi-controller JAX). Start every process alike with
`monte_carlo(..., coordinator="HOST:PORT", num_processes=N, process_id=I)` (or
`distributed=True` under SLURM / Open MPI, or after `jax.distributed.initialize()`); `out` must
be a folder all processes share. Process p computes its chunks on its local devices and writes
them into `out`; the processes agree through jax.distributed's key-value store that each
started (same study hash) and finished, and a failure in one is raised in all; then every
process reduces all chunks from the folder. The result, and `load_study(out)`, are
bit-identical to a one-process study. A study interrupted with N processes resumes with any
number.

Modules: `statistics` (declarations, result, streamed reduction, intervals), `folder` (the
study folder, locks, resuming, reading back), `engine` (`monte_carlo`).
"""

from .engine import monte_carlo as monte_carlo
from .folder import StudyFolderInUse as StudyFolderInUse
from .folder import load_runs as load_runs
from .folder import load_study as load_study
from .folder import read_study as read_study
from .statistics import Metrics as Metrics
from .statistics import MonteCarloResult as MonteCarloResult
from .statistics import Quantity as Quantity
from .statistics import chi2_quantile as chi2_quantile
from .statistics import ratio_interval as ratio_interval
