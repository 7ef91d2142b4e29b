"""The unconstrained parametrisation u of the covariance parameters: u = log θ on a positive
axis, the angle itself on a circular one, θ otherwise; log |dθ/du| for the change of density."""

from __future__ import annotations

import enum

import jax.numpy as jnp
import numpy as np


class Transform(enum.StrEnum):
    """How a covariance parameter is mapped to the unconstrained coordinate u (static, a string
    enum like the bank's `Structure`: `kind == "log"` reads as it did when kinds were strings)."""

    LOG = "log"  # a positive axis: u = log θ, |dθ/du| = θ
    ANGLE = "angle"  # a circular axis: u = θ, periodic
    IDENTITY = "identity"  # any other axis: u = θ


def _to_u(kind, theta):
    return jnp.log(theta) if kind == "log" else theta


def _from_u(kind, u):
    return jnp.exp(u) if kind == "log" else u


def _log_jac(kinds, u):
    """log |dθ/du| summed over the axes."""
    return sum((u[i] for i, k in enumerate(kinds) if k == "log"), jnp.zeros((), u.dtype))


def _transform_of(values, period) -> Transform:
    if period is not None:
        return Transform.ANGLE
    return Transform.LOG if np.all(np.asarray(values) > 0) else Transform.IDENTITY
