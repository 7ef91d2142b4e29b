"""The result code every computation that can fail reports (one shared set, like optimistix's
`RESULTS`): a scalar `eqx.Enumeration` item, so it survives `jit` and `vmap` (one code per
record) and reads by name (`res.result == Result.nonfinite`).

Codes are reports, not exceptions: the computation returns what it could compute and says
which outputs to distrust; the counts on each result (`nonfinite`, `n_fixed`, `valid`) say
how much. `eqx.error_if(x, res.result != Result.successful, ...)` turns a code into an error
where the caller wants one.
"""

import equinox as eqx
import jax.numpy as jnp

__all__ = ["Result"]


class Result(eqx.Enumeration):
    """What happened: `successful`, or why some outputs should not be trusted."""

    successful = ""
    nonfinite = (
        "a non-finite value appeared (overflow, a NaN time or matrix): the affected outputs "
        "are NaN or left out of the sums; the result's counts say how many"
    )
    undetermined = (
        "the data do not determine the estimate (too few measurements, or a rank-deficient "
        "design): the outputs are NaN"
    )
    corrected = (
        "some noise-covariance estimates left the positive cone and were replaced by a "
        "positive one (counted in n_fixed); the filter ran on the replacements"
    )


def first_failure(*checks: tuple) -> Result:
    """The code of the first `(failed, code)` pair whose scalar `failed` is true, else
    `Result.successful` (so earlier pairs take precedence)."""
    out = Result.successful
    for failed, code in reversed(checks):
        out = Result.where(jnp.asarray(failed, bool), code, out)
    return out


def hypothesis_index(names: tuple, key) -> int:
    """The position of hypothesis `key` (its name, or an int index) among `names`: the one
    lookup behind every result's `result[key]`. KeyError naming what there is."""
    if isinstance(key, str):
        if key not in names:
            raise KeyError(f"no hypothesis {key!r}; have {names}")
        return names.index(key)
    if isinstance(key, int | jnp.integer) and not isinstance(key, bool):
        if not -len(names) <= int(key) < len(names):
            raise KeyError(f"hypothesis index {key} out of range for {len(names)} hypotheses")
        return int(key) % len(names)
    raise KeyError(f"a hypothesis is looked up by name or int index, got {key!r}")
