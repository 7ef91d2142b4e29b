"""The unconstrained parametrisation u of the covariance parameters: u = log θ on a positive
axis, the angle itself on a circular one, θ otherwise; log |dθ/du| for the change of density."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def _to_u(kind, theta):
    return jnp.log(theta) if kind == "log" else theta


def _from_u(kind, u):
    return jnp.exp(u) if kind == "log" else u


def _log_jac(kinds, u):
    """log |dθ/du| summed over the axes."""
    return sum((u[i] for i, k in enumerate(kinds) if k == "log"), jnp.zeros((), u.dtype))


def _transform_of(values, period) -> str:
    if period is not None:
        return "angle"
    return "log" if np.all(np.asarray(values) > 0) else "identity"
