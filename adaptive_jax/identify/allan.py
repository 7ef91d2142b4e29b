"""Overlapping Allan deviation of a record, and the exact one of a composed model."""

from __future__ import annotations

import math

import numpy as np

from .components import Bias, RandomWalk, WhiteNoise, gm_avar, parse_structure
from .records import as_real_record, check_rate
from .units import quantisation_variance


def default_taus(n: int, rate_hz: float, per_decade: int = 8) -> np.ndarray:
    """Log-spaced averaging times from 1 sample to n/3 samples (distinct sample counts)."""
    top = max(1, n // 3)
    m = np.unique(np.round(np.geomspace(1, top, max(2, int(per_decade * math.log10(top) + 1)))))
    return m.astype(int) / rate_hz


def allan_deviation(y, rate_hz: float, taus=None):
    """Overlapping Allan deviation of rate samples y at `rate_hz`.

    σ²(τ) = Σ_i (x_{i+2m} − 2 x_{i+m} + x_i)² / (2 m² K), τ = m/f, x the running sum of the
    samples (x_{i+m} − x_i = m × the mean of y over the window), K the number of terms. The sum
    runs over the data with its mean removed first (two passes), so an offset of the record
    (a gyro's turn-on bias, a frequency around 10 MHz) costs no digits: the running sums grow
    like the noise, not like n × offset. O(n) per τ.

    τ: `taus` (s; default `default_taus`, 1 sample to n/3) are rounded to whole samples m and
    returned as m/f, sorted, duplicates merged. A τ that rounds to no sample (τ < 0.5/f) or
    that needs more than the record (2m > n: no pair of adjacent windows) raises `ValueError`
    naming it and the valid range [1/f, ⌊n/2⌋/f]. Near 2m = n only n − 2m + 1 windows remain
    (one at 2m = n, a value of one degree of freedom): `n_terms` says how many each value
    averages. Missing samples (NaN) leave out every window that holds one; a τ all of whose
    windows hold one has adev NaN with n_terms 0.

    Returns (taus (L,), adev (L,), n_terms (L,)). Bad input: `y` not 1-D, complex or not
    numeric (`TypeError`), ±inf samples, `rate_hz` not finite and > 0 (`ValueError`).
    """
    rate_hz = check_rate(rate_hz, "rate_hz")
    y = as_real_record(y, "y")
    n = y.shape[0]
    if n < 2:
        raise ValueError(f"y must hold at least 2 samples for an Allan deviation, got {n}")
    if taus is None:
        taus = default_taus(n, rate_hz)
    tau = np.asarray(taus, dtype=float).reshape(-1)
    if tau.size == 0 or not np.all(np.isfinite(tau)):
        raise ValueError(f"taus must be finite averaging times in s, got {taus}")
    m = np.round(tau * rate_hz)
    lo, hi = 1.0 / rate_hz, (n // 2) / rate_hz
    if np.any(m < 1):
        raise ValueError(
            f"taus {tau[m < 1].tolist()} s are below one sample: the shortest averaging time "
            f"at {rate_hz:g} Hz is 1/rate_hz = {lo:g} s (valid: {lo:g} .. {hi:g} s)"
        )
    if np.any(2 * m > n):
        raise ValueError(
            f"taus {tau[2 * m > n].tolist()} s need more than the record: {n} samples allow "
            f"at most n/2 = {n // 2} samples = {hi:g} s (valid: {lo:g} .. {hi:g} s)"
        )
    m = np.unique(m.astype(np.int64))
    bad = np.isnan(y)
    good = y[~bad]
    if good.size == 0:
        raise ValueError("y has no finite samples")
    mu = float(np.mean(good))
    mu += float(np.mean(good - mu))  # second pass: the first mean's own rounding
    z = np.where(bad, 0.0, y - mu)
    x = np.concatenate([[0.0], np.cumsum(z)])  # integrated rate × f, mean removed
    c = np.concatenate([[0], np.cumsum(bad)])
    adev = np.full(m.shape, np.nan)
    terms = np.zeros(m.shape, dtype=np.int64)
    gaps = bool(bad.any())
    for i, mi in enumerate(m):
        d = x[2 * mi :] - 2 * x[mi:-mi] + x[: -2 * mi]
        if gaps:
            ok = (c[2 * mi :] - c[: -2 * mi]) == 0
            d = d[ok]
        k = d.size
        terms[i] = k
        if k:
            adev[i] = math.sqrt(float(np.dot(d, d)) / (2.0 * mi * mi * k))
    return m / rate_hz, adev, terms


_gm_avar = gm_avar  # the name the tests and benchmarks use


def theoretical_adev(
    structure, theta: dict, rate_hz: float, taus, quantisation=0.0, flicker_taus=None
):
    """Allan deviation of a composed model at `taus` (whole samples at `rate_hz`), exact for
    the sampled processes: WN σ²/m, RW σ_w²(2m²+1)/(6m), GM from its autocovariance, FL the sum
    of its GM terms (correlation times `flicker_taus`, s), bias 0, quantisation q²/(12m);
    components add in variance (each component's `ErrorComponent.avar`). theta holds
    per-sample parameters; `structure` a structure string or `Structure`."""
    comps = parse_structure(structure)
    m = np.maximum(1, np.round(np.asarray(taus, dtype=float) * rate_hz)).astype(np.int64)
    mf = m.astype(float)
    avar = np.zeros(m.shape)
    for c in sorted(comps, key=lambda c: (c.order == 4, c.order, c.params), reverse=False):
        if isinstance(c, WhiteNoise):
            avar += c.avar(theta, rate_hz, mf)
    if quantisation:
        avar += quantisation_variance(quantisation) / mf
    for c in comps.__class__.__mro__ and sorted(comps, key=lambda c: (c.order, c.params)):
        if not isinstance(c, WhiteNoise | Bias):
            avar += c.avar(theta, rate_hz, mf if isinstance(c, RandomWalk) else m, flicker_taus)
    return np.sqrt(avar)
