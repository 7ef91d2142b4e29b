"""The decimation factor of a long record, read from its Allan variance."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .allan import allan_deviation
from .records import as_real_record, check_rate
from .spec import GridSpec


@dataclasses.dataclass(frozen=True)
class DecimationChoice:
    """What `choose_decimation` read from a record (m in raw samples, W(m) = m·AVAR(m))."""

    factor: int  # N, the block length of the means the bank runs on
    white_start: int | None  # first m of the white region (None: there is none)
    white_end: int | None  # 4 × its last m
    limit: str  # which bound set N: "white region", "record length", "white start"
    n: int  # raw samples
    rate_hz: float  # raw rate
    tau_lo: float = 20.0  # the lowest GM τ node, decimated samples
    tol: float = 0.1
    rule_factor: int | None = None  # the rule's N, where `factor` was moved to split evenly

    @property
    def reason(self) -> str:
        """One line for the notes and the CLI."""
        f, nf = self.rate_hz, self.factor
        if self.white_start is None:
            if self.limit == "record length":
                return f"no decimation (record of {self.n} samples: too short to decimate)"
            return (
                f"no decimation: no white-noise region in the Allan variance (|W(4m)/W(m) − 1| "
                f"> {self.tol:g} + 2 SE for every m up to n/100)"
            )
        moved = (
            f"; {self.rule_factor} moved to {nf} so that the bank's time chunks are equal"
            if self.rule_factor not in (None, nf)
            else ""
        )
        return (
            f"decimated by {nf} (chosen from the record: white-noise region of the Allan "
            f"variance {self.white_start / f:.3g} s .. {self.white_end / f:.3g} s, "
            f"|W(4m)/W(m) − 1| ≤ {self.tol:g}; set by the {self.limit}: lowest GM τ node "
            f"{self.tau_lo:g} × {nf / f:.3g} s = {self.tau_lo * nf / f:.3g} s, "
            f"{self.n // nf} samples at {f / nf:.4g} Hz{moved})"
        )

    def to_dict(self) -> dict:
        return {**dataclasses.asdict(self), "reason": self.reason}


def choose_decimation(
    y, rate_hz: float, *, grid: GridSpec | None = None, tol: float = 0.1, min_samples: int = 2000
) -> DecimationChoice:
    """The decimation factor N for a raw record, read from its Allan variance.

    Averaging blocks of N samples is exact for the model (`decimated_theta`; `raw_theta` and
    `model_adev` map back to the raw rate): what it gives up is only the record's content at
    τ < N/f, and the bank's fastest modelled component is a GM whose lowest τ node is
    `grid.tau_range[0]` (20) decimated samples. Let W(m) = m·AVAR(m) (constant for white
    noise) and r(m) = W(4m)/W(m) − 1 on log-spaced m up to n/100 (the GM τ grid ends at
    T/50). The white region is the longest (in log m) unbroken run of m with |r(m)| ≤ `tol`
    + 2 SE (SE: the estimate's own white-noise scatter at 4m, from the overlapping
    estimator's degrees of freedom), from its first m (`white_start`: below it the samples
    are not yet white, e.g. a sensor's internal filter) to 4 × its last (`white_end`: there
    the slow components have added `tol` to the white noise). Then

        N = min(⌊white_end / tau_range[0]⌋, ⌊n / min_samples⌋), at least white_start, ≥ 1,

    so the lowest GM τ node lies at the end of the white region (components that show
    earlier than that are below `tol` of the white noise, i.e. inside it), the decimated
    samples are white from lag 1 (the white SD is read from them), and the decimated record
    keeps ≥ `min_samples` samples (the τ range needs T/50 ≥ 2 × 20 samples). No white
    region: N = 1. `benchmarks/README.md` has the measurement behind it."""
    f = check_rate(rate_hz)
    g = grid or GridSpec()
    y = as_real_record(y, "data")
    n = y.shape[0]
    n_len = max(1, n // int(min_samples))
    top = n // 100  # 4m ≤ T/25: the GM τ grid ends at T/50 (tau_range[1])
    tau_lo = float(g.tau_range[0])
    if top < 2 or n_len == 1:
        return DecimationChoice(1, None, None, "record length", n, f, tau_lo, tol)
    m = np.unique(np.round(np.geomspace(1, top, max(2, int(8 * math.log10(top)) + 1))))
    m = m.astype(np.int64)
    t, ad, _ = allan_deviation(y, f, np.concatenate([m, 4 * m]) / f)
    mt = np.round(t * f).astype(np.int64)
    w = dict(zip(mt.tolist(), (ad**2 * mt).tolist(), strict=True))
    r = np.abs(np.array([w[4 * k] / w[k] - 1 for k in m.tolist()]))
    # the estimate's own scatter: relative SD of AVAR at 4m for white noise, √(2/dof) with
    # the overlapping estimator's degrees of freedom (Howe's white-noise formula)
    M = 4.0 * m
    dof = (3 * (n - 1) / (2 * M) - 2 * (n - 2) / n) * 4 * M * M / (4 * M * M + 5)
    ok = np.flatnonzero(r <= tol + 2 * np.sqrt(2 / np.maximum(dof, 1)))
    if not ok.size:
        return DecimationChoice(1, None, None, "white region", n, f, tau_lo, tol)
    runs = np.split(ok, np.flatnonzero(np.diff(ok) > 1) + 1)  # unbroken runs of white m
    run = max(runs, key=lambda k: (m[k[-1]] / m[k[0]], -k[0]))  # the longest in log m
    i0, i1 = int(run[0]), int(run[-1])
    start, end = int(m[i0]), int(4 * m[i1])
    n_white = max(1, int(end // tau_lo))
    cands = {"white region": n_white, "record length": n_len}
    limit = min(cands, key=cands.get)
    nf = cands[limit]
    if nf < start <= n_len:
        nf, limit = start, "white start"
    nf = max(1, nf)
    return DecimationChoice(nf, start, end, limit, n, f, tau_lo, tol)
