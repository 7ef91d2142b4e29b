"""Log-space weight arithmetic shared by the bank, smoothing and refinement (the lowest layer).

The bank keeps every node weight as a log-weight ln w_j (eq. (6) in log space), so the sums
of eqs (7)-(8) are log-sum-exps: ln Σ_j exp(ln w_j) = c + ln Σ_j exp(ln w_j − c) with
c = max_j ln w_j, exact in any float precision. Two things go wrong in the textbook form and
are handled once, here:

* every term −inf (every filter of a hypothesis failed, or a prior of zero mass): the max is
  −inf and `ln w − c` is NaN; the sum is reported as −inf and the weights as `fill`;
* gradients through the max: c is a constant of the sum (it cancels exactly), so it is held
  out of differentiation (`stop_gradient`), which keeps the gradient finite and equal to the
  softmax weights.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["logsumexp", "normalise_log_weights"]


def _shift(a, axis):
    top = jnp.max(a, axis=axis, keepdims=True)
    return jax.lax.stop_gradient(jnp.where(jnp.isfinite(top), top, 0.0))


def logsumexp(a: Float[Array, "*shape"], axis: int | None = None) -> Float[Array, "*reduced"]:
    """ln Σ exp(a) over `axis` (all axes when None); −inf, not NaN, when every term is −inf.

    Its gradient is finite everywhere (zero where every term is −inf)."""
    top = _shift(a, axis)
    s = jnp.sum(jnp.exp(a - top), axis=axis, keepdims=True)
    safe = jnp.where(s > 0, s, 1.0)
    out = jnp.where(s > 0, jnp.log(safe) + top, -jnp.inf)
    return jnp.squeeze(out, axis) if axis is not None else out.reshape(())


def normalise_log_weights(
    log_w: Float[Array, "*nodes"], fill: float = float("nan")
) -> tuple[Float[Array, "*nodes"], Float[Array, ""]]:
    """(μ, ln Z): the normalised weights μ_j = w_j / Z over every entry and ln Z = ln Σ_j w_j.

    When no entry has positive weight (every ln w_j = −inf) μ is `fill` everywhere (NaN by
    default, so that moments computed from it read NaN rather than a confident 0 ± 0) and
    ln Z = −inf."""
    log_z = logsumexp(log_w)
    ok = jnp.isfinite(log_z)
    mu = jnp.exp(log_w - jnp.where(ok, log_z, 0.0))
    return jnp.where(ok, mu, jnp.asarray(fill, mu.dtype)), log_z
