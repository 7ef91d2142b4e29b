"""Units of the identified parameters: per-sample quantities at a rate f ↔ the usual units."""

from __future__ import annotations

import math

import numpy as np

DEG_S_TO_DEG_H = 3600.0
SQRT_S_PER_SQRT_H = 60.0  # 1/√s = 60/√h


def arw_from_sigma(sigma_wn, rate_hz):
    """White per-sample SD σ [deg/s] at `rate_hz` → ARW [deg/√h] (= 60 σ/√f)."""
    return np.asarray(sigma_wn) / np.sqrt(rate_hz) * SQRT_S_PER_SQRT_H


def sigma_from_arw(arw_deg_sqrt_h, rate_hz):
    """ARW [deg/√h] → white per-sample SD [deg/s] at `rate_hz`."""
    return np.asarray(arw_deg_sqrt_h) / SQRT_S_PER_SQRT_H * np.sqrt(rate_hz)


def rrw_from_sigma(sigma_rw, rate_hz):
    """Random-walk per-sample increment SD σ_w [deg/s] → RRW [deg/h/√h] (= 216000 σ_w √f)."""
    return np.asarray(sigma_rw) * np.sqrt(rate_hz) * DEG_S_TO_DEG_H * SQRT_S_PER_SQRT_H


def sigma_from_rrw(rrw_deg_h_sqrt_h, rate_hz):
    """RRW [deg/h/√h] → random-walk per-sample increment SD [deg/s] at `rate_hz`."""
    return np.asarray(rrw_deg_h_sqrt_h) / (DEG_S_TO_DEG_H * SQRT_S_PER_SQRT_H) / np.sqrt(rate_hz)


def quantisation_variance(q):
    """Variance of uniform rounding error with step q: q²/12."""
    return q * q / 12.0


def decimated_theta(theta: dict, n: int) -> dict:
    """Per-sample parameters at rate f → at f/n after averaging blocks of n (exact in Allan
    variance for WN and RW; GM unchanged, accurate to O(n dt/τ))."""
    out = dict(theta)
    s_rw = float(theta.get("sigma_rw", 0.0))
    if "sigma_wn" in theta:
        out["sigma_wn"] = math.sqrt(
            max(theta["sigma_wn"] ** 2 / n - s_rw**2 * (n * n - 1) / (6 * n), 0.0)
        )
    if "sigma_rw" in theta:
        out["sigma_rw"] = s_rw * math.sqrt(n)
    return out
