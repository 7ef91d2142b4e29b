"""Refine, then run the bank on the refined grids: `run_refined` and its `RefinedBankResult`.

The refinement calls the bank, never the reverse: the bank knows nothing of refined grids, and
this module is the one place that chains the two.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx

from .._grid import Hypothesis
from ..bank import BankResult, run_bank
from .host import refine_schedule
from .options import _REPLACED, AbstractSchedule, HostGrid, LocalGrid, RefineOptions, check_options
from .result import Refinement
from .traced import refine_in_jit


class RefinedBankResult(eqx.Module):
    """`run_refined` output (a pytree: under `jax.vmap` every array gains the batch axis).

    bank: the `BankResult` of the bank run over the whole record on the refined hypotheses.
    refinements: one `Refinement` per refinement (one, or one per length of a schedule), in
        order; `refinement` is the last, whose nodes the bank ran on.
    reports: the host-side path's `RefineReport`s (one per refinement), () on the traced path.

    `result[name]` (or an index) gives the bank's per-hypothesis fields (`BankResult[...]`)
    with "refinement": that hypothesis' `RefinedHypothesis` of the last refinement (None where
    the hypothesis had nothing to refine).
    """

    bank: BankResult
    refinements: tuple
    reports: tuple = ()

    @property
    def refinement(self) -> Refinement:
        return self.refinements[-1]

    @property
    def names(self) -> tuple:
        return self.bank.names

    def __getitem__(self, key: str | int) -> dict:
        out = self.bank[key]
        name = key if isinstance(key, str) else self.bank.names[key]
        found = [e for e in self.refinement if e.name == name]
        out["refinement"] = found[0] if found else None
        return out

    def codes(self) -> dict:
        """{hypothesis name: integer `RefineResult` code (..., batch axes)} of the last
        refinement (`result_codes()` names them)."""
        return {e.name: e.result._value for e in self.refinement}


def run_refined(
    hypotheses: Sequence[Hypothesis] | Hypothesis,
    ys,
    ts,
    options: RefineOptions | None = None,
    *,
    schedule: AbstractSchedule | Sequence[int] | None = None,
    priors: Sequence[Callable | None] | None = None,
    **bank_kwargs,
) -> RefinedBankResult:
    """Refine the hypotheses' grids on the record, then `run_bank` over the whole record on the
    refined hypotheses. Returns a `RefinedBankResult` (bank result + refinement outcomes).

    Without `schedule` and with a traceable fallback (`LocalGrid()`, the default, or
    `CoarseGrid()`), the refinement is `refine_in_jit`: static shapes, so the whole call runs
    under `jax.jit` and `jax.vmap` over records (each record gets its own nodes) and inside
    `monte_carlo`, and new data never recompile. With a `schedule` (record lengths at which
    to refine in turn, `refine_schedule`) or `HostGrid(...)`, the refinement runs host-side
    (not traceable; `reports` holds its `RefineReport`s).

    `priors`: per hypothesis a callable θ -> log prior pdf, or None (the hypothesis' own
    density). `bank_kwargs` go to `run_bank` (and its `structure` also to the refinement).
    Raises ValueError for bad options, TypeError for a keyword of the old interface.
    """
    # keywords of the old interface are refused by name; the rest go to the bank
    old = {k: bank_kwargs.pop(k) for k in list(bank_kwargs) if k in _REPLACED}
    options = check_options("run_refined", options, old, RefineOptions())
    structure = bank_kwargs.get("structure", "auto")
    if schedule is not None or isinstance(options.fallback, HostGrid):
        if isinstance(options.fallback, LocalGrid):
            raise ValueError(
                "run_refined: a schedule refines host-side, where options.fallback must be "
                "CoarseGrid() or HostGrid(...), got LocalGrid()"
            )
        hyps, reports = refine_schedule(
            hypotheses, ys, ts, options, schedule=schedule, priors=priors, structure=structure
        )
        res = run_bank(hyps, ys, ts, **bank_kwargs)
        return RefinedBankResult(res, tuple(r.outcome for r in reports), tuple(reports))
    hyps, outcome = refine_in_jit(hypotheses, ys, ts, options, priors=priors, structure=structure)
    return RefinedBankResult(run_bank(hyps, ys, ts, **bank_kwargs), (outcome,))
