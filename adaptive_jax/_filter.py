"""One Kalman filter over one record, and exact simulation from a model's law."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from . import _kalman as kf
from ._models import AbstractModel, Theta


def time_steps(ts: Float[Array, " T"]) -> Float[Array, " T"]:
    """Δt_i = t_i − t_{i−1}, with Δt_1 = t_2 − t_1 (x_0 sits one step before t_1)."""
    if ts.shape[0] < 2:
        return jnp.ones_like(ts)
    d = jnp.diff(ts)
    return jnp.concatenate([d[:1], d])


def _real(x, name: str):
    """x as an array of a real (non-complex) number type; TypeError naming `name` otherwise."""
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.complexfloating) or not (
        jnp.issubdtype(x.dtype, jnp.number) or x.dtype == jnp.bool_
    ):
        raise TypeError(f"{name} must be real numbers, got dtype {x.dtype}")
    return x


def check_times(ts, name: str = "ts", before=None):
    """Refuse non-finite or non-increasing concrete times (traced times pass unchecked).

    `before` is the time of the state before ts[0] (it must be < ts[0]), or None.
    """
    if isinstance(ts, jax.core.Tracer):
        return
    t = np.asarray(ts, dtype=np.float64)
    # one pass for the usual, valid case (a NaN or ±inf makes some step fail the test)
    sound = t.size == 0 or (
        bool(np.all(np.diff(t) > 0)) and np.isfinite(t[0]) and np.isfinite(t[-1])
    )
    if sound and (before is None or isinstance(before, jax.core.Tracer) or float(before) < t[0]):
        return
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        j = int(bad[0])
        raise ValueError(
            f"{name} must be finite, got {name}[{j}] = {float(t[j])} ({bad.size} non-finite)"
        )
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        j = int(back[0]) + 1
        raise ValueError(
            f"{name} must be strictly increasing, got {name}[{j}] = {float(t[j])!r} after "
            f"{name}[{j - 1}] = {float(t[j - 1])!r} ({back.size} such steps)"
        )
    if before is not None and not isinstance(before, jax.core.Tracer) and t.size:
        b = float(before)
        if not b < t[0]:
            raise ValueError(
                f"{name}[0] = {float(t[0])!r} must come after the previous time {b!r} (the "
                "bank's last measurement, or t0)"
            )


def check_measurements(ys, name: str = "ys"):
    """Refuse ±inf and values whose square overflows in concrete ys (NaN = missing passes)."""
    if isinstance(ys, jax.core.Tracer):
        return
    y = np.asarray(ys)
    if not np.issubdtype(y.dtype, np.floating) or y.size == 0:
        return  # integers and booleans are finite, and their squares fit a float
    # the filter squares innovations: beyond √max the quadratic form overflows to inf
    limit = float(np.sqrt(np.finfo(y.dtype).max))
    if not np.any(np.abs(y) >= limit):  # one pass; NaN compares False, ±inf True
        return
    inf = np.isinf(y)
    if np.any(inf):
        j = tuple(int(i) for i in np.argwhere(inf)[0])
        raise ValueError(
            f"{name} must be finite or NaN (missing), got {name}[{', '.join(map(str, j))}] = "
            f"{y[j]} ({int(inf.sum())} infinite): mark missing samples with NaN"
        )
    big = np.abs(y) >= limit
    if np.any(big):
        j = tuple(int(i) for i in np.argwhere(big)[0])
        wider = " or use float64" if y.dtype != np.float64 else ""
        raise ValueError(
            f"{name}[{', '.join(map(str, j))}] = {y[j]:.3g} overflows {y.dtype} arithmetic (its "
            f"square exceeds the largest {y.dtype}, |y| must be < {limit:.3g}): rescale the "
            f"data{wider}"
        )


def check_record_values(ys, ts):
    """The by-value checks of `as_records` before any shape is known (to refuse early)."""
    ys, ts = _real(ys, "ys"), _real(ts, "ts")
    check_measurements(ys)
    if ts.ndim == 1:
        check_times(ts)


def as_records(ys, ts, m: int):
    """Validate and shape a record: ys (T, m) (or (T,) when m = 1), ts (T,).

    Concrete inputs are checked by value: ts finite and strictly increasing, ys finite or
    NaN (missing) with squares that do not overflow (ValueError naming the argument and the
    index); complex inputs raise TypeError. Traced inputs (inside jit/vmap/grad) are only
    checked for shape; a failure they cause shows as a non-finite log-likelihood.
    """
    ys = _real(ys, "ys")
    ts = _real(ts, "ts")
    check_measurements(ys)  # before reshaping: the message indexes the caller's array
    if not jnp.issubdtype(ys.dtype, jnp.floating):
        ys = ys.astype(jnp.result_type(float))
    if ys.ndim == 1 and m == 1:
        ys = ys[:, None]
    if ys.ndim != 2 or ys.shape[1] != m:
        raise ValueError(f"ys must have shape (T, {m}), got {ys.shape}")
    if ts.ndim != 1 or ts.shape[0] != ys.shape[0]:
        raise ValueError(f"ts must have shape ({ys.shape[0]},), got {ts.shape}")
    if ys.shape[0] == 0:
        raise ValueError("ys must hold at least one measurement")
    check_times(ts)
    return ys, ts.astype(jnp.result_type(ts.dtype, float))


class FilterResult(eqx.Module):
    """Output of `kalman_filter` for a record of T measurements (m-dim, state n)."""

    log_likelihood: Float[Array, ""]  # Σ_i log N(y_i; H x̂_{i|i−1} + χ, Λ_i)   (eq. (5))
    means: Float[Array, "T n"]  # x̂_i
    covariances: Float[Array, "T n n"]  # P_i
    predicted_means: Float[Array, "T n"]  # x̂_{i|i−1}
    predicted_covariances: Float[Array, "T n n"]  # P_{i|i−1}
    innovations: Float[Array, "T m"]  # y_i − H x̂_{i|i−1} − χ (0 where missing)
    innovation_covariances: Float[Array, "T m m"]  # Λ_i


def kalman_filter(
    model: AbstractModel,
    theta: Theta,
    ys: Float[Array, "T m"],
    ts: Float[Array, " T"],
    *,
    square_root: bool = False,
) -> FilterResult:
    """Run one Kalman filter of `model` at parameters `theta` over the record (ys, ts).

    Covariance form with Joseph update by default; `square_root=True` carries QR-based factors
    (for float32, singular and diffuse covariances). NaN entries of ys are missing components;
    ±inf entries, entries whose square overflows, and non-finite or non-increasing ts raise
    ValueError (when concrete; traced values give a non-finite log-likelihood instead). Works
    under jit, vmap (over theta and ys) and grad/jvp with respect to theta and ys.
    """
    dims = model.check(theta)
    ys, ts = as_records(ys, ts, dims["m"])  # by value here, where ys and ts may be concrete
    return _kalman_filter(model, theta, ys, ts, square_root=square_root)


@eqx.filter_jit
def _kalman_filter(model, theta, ys, ts, *, square_root):
    x0, P0 = model.initial(theta)
    dtype = jnp.result_type(ys.dtype, x0.dtype)
    x0 = x0.astype(dtype)
    P0 = P0.astype(dtype)
    dts = time_steps(ts)

    def step(carry, inp):
        x, P = carry
        y, t, dt = inp
        Phi, Gamma = model.transition(theta, t, dt)
        H, Psi = model.observation(theta, t)
        chi = model.chi(theta, t)
        if square_root:
            xp, Lp = kf.sqrt_predict(x, P, Phi, Gamma)
            xn, Ln, ll, e, S = kf.sqrt_update(xp, Lp, y, H, Psi, chi)
            out = (xn, Ln @ Ln.T, xp, Lp @ Lp.T, e, S, ll)
            return (xn, Ln), out
        xp, Pp = kf.predict(x, P, Phi, Gamma)
        xn, Pn, ll, e, S = kf.update(xp, Pp, y, H, Psi @ Psi.T, chi)
        return (xn, Pn), (xn, Pn, xp, Pp, e, S, ll)

    init = (x0, _sqrt_psd(P0) if square_root else P0)
    _, (xs, Ps, xps, Pps, es, Ss, lls) = jax.lax.scan(step, init, (ys, ts, dts))
    return FilterResult(jnp.sum(lls), xs, Ps, xps, Pps, es, Ss)


def _sqrt_psd(P):
    """A square factor L with L Lᵀ = P for symmetric PSD P (via eigh; P may be singular)."""
    if P.shape[0] == 0:
        return P
    w, V = jnp.linalg.eigh(kf.symmetrize(P))
    return kf.tria(V * jnp.sqrt(jnp.clip(w, 0.0))[None, :])


def simulate(
    model: AbstractModel,
    theta: Theta,
    key: PRNGKeyArray,
    ts: Float[Array, " T"],
):
    """Draw states (T, n) and measurements (T, m) exactly from the model's law at θ.

    ts: (T,) finite, strictly increasing times (T ≥ 1); ValueError otherwise (checked when
    concrete). The draws take ts's floating dtype (float32 times give float32 draws, also
    with x64 on).
    """
    dims = model.check(theta)
    ts = _real(ts, "ts")
    if ts.ndim != 1 or ts.shape[0] == 0:
        raise ValueError(
            f"ts must be a non-empty 1-D array of times (T,), got shape {ts.shape}; for several "
            "records vmap simulate over the keys"
        )
    check_times(ts)
    return _simulate(model, theta, key, ts.astype(jnp.result_type(ts.dtype, float)), dims)


@eqx.filter_jit
def _simulate(model, theta, key, ts, dims):
    x0, P0 = model.initial(theta)
    k0, kw, kv = jr.split(key, 3)
    T = ts.shape[0]
    dtype = ts.dtype
    x = x0.astype(dtype) + _sqrt_psd(P0.astype(dtype)) @ jr.normal(k0, (dims["n"],), dtype)
    ws = jr.normal(kw, (T, dims["q"]), dtype)
    vs = jr.normal(kv, (T, dims["r"]), dtype)

    def step(x, inp):
        t, dt, w, v = inp
        Phi, Gamma = model.transition(theta, t, dt)
        H, Psi = model.observation(theta, t)
        # the model's numbers may be wider than ts (float64 parameters, float32 times): the
        # scan carry keeps ts's dtype
        x = (Phi @ x + Gamma @ w).astype(dtype)
        y = (H @ x + model.chi(theta, t) + Psi @ v).astype(dtype)
        return x, (x, y)

    _, (xs, ys) = jax.lax.scan(step, x, (ts, time_steps(ts), ws, vs))
    return xs, ys
