"""Checks and preparation of a record: rate, quantisation step, samples, block means."""

from __future__ import annotations

import math

import numpy as np


def check_rate(rate_hz, name: str = "rate_hz") -> float:
    """`rate_hz` as a float, or `ValueError` naming `name` unless it is finite and > 0."""
    try:
        f = float(rate_hz)
    except (TypeError, ValueError):
        raise ValueError(
            f"{name} must be a sample rate in Hz (a number > 0), got {rate_hz!r}"
        ) from None
    if not (math.isfinite(f) and f > 0):
        raise ValueError(
            f"{name} must be a finite sample rate > 0 in Hz, got {rate_hz!r} (the record's "
            "samples per second, e.g. 100 for the ADIS16405)"
        )
    return f


def check_quantisation(q) -> None:
    """`ValueError` unless the quantisation step `q` is None or a finite number >= 0."""
    if q is None:
        return
    ok = isinstance(q, int | float | np.floating | np.integer) and not isinstance(q, bool)
    if not (ok and math.isfinite(q) and q >= 0):
        raise ValueError(
            f"quantisation must be the sensor's LSB, finite and >= 0 (0 or None: no "
            f"quantisation term), got {q!r}"
        )


def as_real_record(y, name: str = "data") -> np.ndarray:
    """A record as a 1-D float64 array, NaN = missing. `TypeError` for a complex or
    non-numeric array (naming `name` and its dtype), `ValueError` for another shape or ±inf
    samples (say missing samples with NaN)."""
    arr = np.asarray(y)
    if np.iscomplexobj(arr):
        raise TypeError(
            f"{name} is complex (dtype {arr.dtype}): a sensor record is real; pass "
            f"{name}.real if its imaginary part is only a storage artefact"
        )
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise TypeError(f"{name} must be a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D (one record), got shape {arr.shape}")
    inf = np.flatnonzero(np.isinf(arr))
    if inf.size:
        raise ValueError(
            f"{name} has {inf.size} infinite sample(s) (first at index {int(inf[0])}): "
            "a saturated or corrupt sample is not a measurement; mark missing samples as "
            "NaN (they are then left out)"
        )
    return arr


def decimate(y, n: int) -> np.ndarray:
    """Means of consecutive blocks of `n` samples (NaN-aware: mean of the finite samples of a
    block, NaN when a block has none); a trailing partial block is dropped. `y` as in
    `as_real_record` (complex, non-numeric or ±inf samples are refused)."""
    y = as_real_record(y, "y")
    if int(n) != n or n < 1:
        raise ValueError(f"decimation factor must be a positive integer, got {n}")
    n = int(n)
    if n == 1:
        return y.copy()
    k = y.shape[0] // n
    blocks = y[: k * n].reshape(k, n)
    good = np.isfinite(blocks)
    cnt = good.sum(1)
    s = np.where(good, blocks, 0.0).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(cnt > 0, s / np.maximum(cnt, 1), np.nan)
