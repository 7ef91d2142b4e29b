"""The minimisers of −log p(θ_c | Y) in u: `LatticeNewton` (the default; an optimistix solver
whose Newton steps come from fits on a lattice evaluated in one batched bank pass) and any
other optimistix minimiser on forward-mode gradients whitened by the autodiff Hessian."""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .problem import _fwd_grad_fn, _Problem
from .result import _result_names


@eqx.filter_jit
def _minimise(problem: _Problem, u0, A, g0, ys, ts, solver, max_steps):
    """Minimise −log p(u0 + A z) + g0 over z from z = 0; returns u, result code, steps."""
    neg = _fwd_grad_fn(lambda u: -problem.log_target(u, ys, ts))

    def f(z, args):
        return neg(u0 + A @ z) + g0

    sol = optx.minimise(f, solver, jnp.zeros_like(u0), max_steps=max_steps, throw=False)
    codes = jnp.stack([sol.result == getattr(optx.RESULTS, n) for n in _result_names()])
    return u0 + A @ sol.value, jnp.argmax(codes), sol.stats["num_steps"]


# --------------------------------------------------------------------------------------------
# The default solver: Newton steps from quadratic fits on a lattice, one batched pass per step


def _lattice(d: int) -> np.ndarray:
    """Lattice offsets (m, d): 5 points per axis up to d = 3, 3 per axis beyond (and ±2 on
    each axis), so every quadratic coefficient is determined with room to spare."""
    if d < 1 or d > 6:
        raise ValueError(f"LatticeNewton handles 1 to 6 parameters, got {d}")
    k = np.arange(-2, 3) if d <= 3 else np.arange(-1, 2)
    Z = np.stack(np.meshgrid(*([k] * d), indexing="ij"), -1).reshape(-1, d).astype(float)
    if d > 3:
        axial = np.concatenate([2 * np.eye(d), -2 * np.eye(d)])
        Z = np.concatenate([Z, axial])
    return Z


def _poly_design(Z, cubic: bool = True) -> tuple:
    """Design matrix [1, z, z_i z_j (i ≤ j), and with `cubic` z_i z_j z_k (i ≤ j ≤ k)] of the
    points Z (n, d) (numpy or jax) and the (i, j) index pairs of the quadratic part; with
    `_poly_hessian` the fitted coefficients give the quadratic's Hessian. The cubic terms keep
    the objective's skewness out of the gradient: fitted by a quadratic alone, f‴ h² (Σk⁴/Σk²)/6
    would shift the fitted mode."""
    xp = np if isinstance(Z, np.ndarray) else jnp
    d = Z.shape[1]
    pairs = [(i, j) for i in range(d) for j in range(i, d)]
    cols = [xp.ones(Z.shape[0], Z.dtype)] + [Z[:, i] for i in range(d)]
    cols += [Z[:, i] * Z[:, j] for i, j in pairs]
    if cubic:
        triples = [(i, j, k) for i in range(d) for j in range(i, d) for k in range(j, d)]
        cols += [Z[:, i] * Z[:, j] * Z[:, k] for i, j, k in triples]
    return xp.stack(cols, -1), pairs


def _poly_hessian(beta, d: int, pairs):
    """The symmetric Hessian of the fitted polynomial (coefficients `beta` of `_poly_design`):
    the coefficient c of z_i z_j is H_ij = H_ji for i ≠ j and H_ii / 2 on the diagonal."""
    q = jnp.stack([beta[1 + d + c] * (2.0 if i == j else 1.0) for c, (i, j) in enumerate(pairs)])
    rows, cols = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    H = jnp.zeros((d, d), beta.dtype).at[rows, cols].set(q)
    return H.at[cols, rows].set(q)


class _LatticeState(eqx.Module):
    A: jax.Array  # (d, d): u = y + A z
    h: jax.Array  # lattice spacing in z
    value: jax.Array  # objective at the centre of the last fit
    grad: jax.Array  # (d,) fitted gradient in u at that centre
    hessian: jax.Array  # (d, d) fitted Hessian in u at that centre
    decrement: jax.Array  # √(gᵀ Q⁻¹ g) of the last fit: the step taken, in posterior SDs
    pd: jax.Array  # the last fit's Hessian is positive definite
    fine: jax.Array  # the last fit was on the finest lattice
    bad_fits: jax.Array  # consecutive fits without a positive definite Hessian
    retreats: jax.Array  # steps that left the objective's support (non-finite centre)
    boundary: jax.Array  # retreats reached max_retreats: the minimum is on the support's edge
    y_ok: jax.Array  # the last lattice centre with a finite value
    seen_ok: jax.Array  # some centre had a finite value
    terminate: jax.Array
    result: optx.RESULTS


class LatticeNewton(optx.AbstractMinimiser):
    """Newton's method for a smooth objective of a few parameters whose gradient and Hessian
    come from a weighted least-squares fit on a lattice of points around the iterate, all
    evaluated in one batch (`jax.vmap` of the objective).

    Built for `refine`: the objective is a Kalman bank pass over the whole record, whose cost
    is the sequential scan over the measurements, nearly independent of how many points are
    evaluated side by side (49 points cost about twice one); a forward-mode gradient costs about
    3 passes and a forward-over-forward Hessian about 8, so BFGS with an exact Hessian at the
    end spends most of its time on derivatives that a lattice fit gives almost for free.

    Each step lays the lattice y + A·h·k (k ∈ {−2, …, 2}^d up to d = 3, {−1, 0, 1}^d and the
    axial points ±2 beyond; A whitens with the last fitted curvature, h is the spacing in
    posterior SDs), fits f ≈ c + gᵀz + ½zᵀQz + cubic terms (fitted by a quadratic alone, the
    skewness f‴ would shift g by f‴h²(Σk⁴/Σk²)/6) with weights 1/(1 + Δf/10) (Δf the rise above
    the lattice's best value, in the objective's units: nats for a negative log density;
    non-finite points get weight 0), and takes the Newton step −Q⁻¹g, capped at 3h. Far from
    the minimum the lattice is wide (h = 1: ±2 SD); as the steps shrink it narrows to `fine`
    SDs, where the fit is a finite-difference gradient and Hessian with O(fine²) error in the
    Hessian. It stops when a fit on the finest lattice asks for a step below `atol` SDs (the
    Newton decrement √(gᵀQ⁻¹g)). A fit whose Q is not positive definite moves to the lattice's
    best point and doubles h (divides it by 4 when fewer points than coefficients are finite,
    or when the centre is already the best point: a minimum sharper than the lattice, whose
    rise over many SDs is not quadratic);
    after `max_bad_fits` such fits in a row the solver stops with `pd` False (a flat or
    non-convex objective). A step onto a non-finite point (outside the objective's support)
    is taken back (to the best finite lattice point around it, or to the last finite centre)
    with h halved; after `max_retreats` of
    them the solver stops with `boundary` True (the minimum lies on the support's edge, where
    a Laplace approximation does not hold). `rtol` and `norm` are part of optimistix'
    interface and not used: the tolerance is already relative (in SDs).

    The starting scale comes from `options["scale"]` ((d,) or (d, d): the first lattice is
    y + scale·h0·k), default the identity; `options["stop"]` (a boolean, default False) True
    ends the solve before its first step (y is returned, the state's value is inf): under
    `jax.vmap` a record that needs no solve then costs the batch no lattice passes. y must be
    a 1-D array of 1 to 6 parameters. The state after the solve (`Solution.state`) holds the
    fitted value, gradient and Hessian at the last lattice's centre and the last Newton
    decrement.
    """

    rtol: float = 0.0
    atol: float = 1e-2
    norm: Callable = optx.max_norm
    h0: float = 0.5
    fine: float | None = None  # None: 0.1 in float64, 0.5 in float32
    max_bad_fits: int = 8
    max_retreats: int = 3

    def _fine(self, dtype) -> float:
        if self.fine is not None:
            return float(self.fine)
        return 0.1 if jnp.finfo(dtype).bits >= 64 else 0.5

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        if y.ndim != 1:
            raise ValueError(f"LatticeNewton needs a 1-D y, got shape {y.shape}")
        d = y.shape[0]
        scale = (options or {}).get("scale")
        scale = jnp.ones(d, y.dtype) if scale is None else jnp.asarray(scale, y.dtype)
        A = jnp.diag(scale) if scale.ndim == 1 else scale
        return _LatticeState(
            A=A,
            h=jnp.asarray(self.h0, y.dtype),
            value=jnp.asarray(jnp.inf, y.dtype),
            grad=jnp.zeros(d, y.dtype),
            hessian=jnp.zeros((d, d), y.dtype),
            decrement=jnp.asarray(jnp.inf, y.dtype),
            pd=jnp.asarray(False),
            fine=jnp.asarray(False),
            bad_fits=jnp.asarray(0),
            retreats=jnp.asarray(0),
            boundary=jnp.asarray(False),
            y_ok=y,
            seen_ok=jnp.asarray(False),
            terminate=jnp.asarray((options or {}).get("stop", False), bool),
            result=optx.RESULTS.successful,
        )

    def step(self, fn, y, args, options, state, tags):
        d = y.shape[0]
        dt = y.dtype
        fine = self._fine(dt)
        Zl = _lattice(d)
        X, pairs = _poly_design(Zl)
        centre = int(np.flatnonzero(np.all(Zl == 0, axis=1))[0])
        h = state.h
        U = y[None, :] + (h * jnp.asarray(Zl, dt)) @ state.A.T
        F = jax.vmap(lambda u: fn(u, args)[0])(U).astype(dt)
        fin = jnp.isfinite(F)
        F0 = jnp.min(jnp.where(fin, F, jnp.inf))
        dF = jnp.where(fin, F - F0, 0.0)
        w = jnp.where(fin, 1.0 / (1.0 + dF / 10.0), 0.0)
        sw = jnp.sqrt(w)[:, None]
        # fit in lattice units k (well conditioned), then scale to z = h k
        beta = jnp.linalg.lstsq(sw * jnp.asarray(X, dt), jnp.sqrt(w) * jnp.where(fin, dF, 0.0))[0]
        g_k = beta[1 : d + 1]
        Q_k = _poly_hessian(beta, d, pairs)
        g_z, Q_z = g_k / h, Q_k / h**2
        eig = jnp.linalg.eigvalsh(Q_z)
        enough = jnp.sum(fin) >= X.shape[1]
        pd = enough & (eig[0] > 1e-8 * jnp.maximum(jnp.abs(eig[-1]), 1e-300))
        Q_safe = jnp.where(pd, Q_z, jnp.eye(d, dtype=dt))
        newton = -jnp.linalg.solve(Q_safe, g_z)
        dec = jnp.sqrt(jnp.maximum(-jnp.dot(g_z, newton), 0.0))
        cap = 3.0 * h
        nrm = jnp.sqrt(jnp.sum(newton**2))
        newton = newton * jnp.minimum(1.0, cap / jnp.maximum(nrm, 1e-300))
        best = jnp.argmin(jnp.where(fin, F, jnp.inf))
        z_best = h * jnp.asarray(Zl, dt)[best]
        # the last step left the objective's support (e.g. a mode on the prior's edge): back to
        # the best finite lattice point, on a finer lattice
        any_fin = jnp.any(fin)
        retreat = ~fin[centre]
        pd = pd & fin[centre]
        z_step = jnp.where(pd, newton, z_best)
        back = jnp.where(any_fin, y + state.A @ z_best, state.y_ok)
        new_y = jnp.where(retreat, back, y + state.A @ z_step)
        y_ok = jnp.where(fin[centre], y, state.y_ok)
        seen_ok = state.seen_ok | fin[centre]
        # rescale: whiten with the fitted curvature (Q_z = Lq Lqᵀ, new A = A Lq⁻ᵀ)
        Lq = jnp.linalg.cholesky(Q_safe)
        A_new = jnp.where(
            pd, jax.scipy.linalg.solve_triangular(Lq, state.A.T, lower=True).T, state.A
        )
        # no curvature: widen (flat or concave here), or narrow when too few points are finite
        # or when the centre is the lattice's best point (a sharp minimum spanned by a lattice
        # of many SDs: its rise is not quadratic there, e.g. a first lattice at the coarse step)
        narrow = ~enough | (best == centre)
        h_new = jnp.where(pd, jnp.clip(dec / 2.0, fine, 1.0), jnp.where(narrow, h / 4, 2.0 * h))
        h_new = jnp.where(retreat, h / 2, h_new)
        bad_fits = jnp.where(pd, 0, state.bad_fits + 1)
        retreats = state.retreats + retreat.astype(state.retreats.dtype)
        boundary = retreats >= self.max_retreats
        Ainv = jnp.linalg.inv(state.A)
        grad_u = Ainv.T @ g_z
        hess_u = Ainv.T @ Q_z @ Ainv
        value = F[centre]
        was_fine = h <= fine * (1 + 1e-9)
        done = pd & was_fine & (dec < self.atol)
        flat = bad_fits >= self.max_bad_fits
        bad = (~any_fin) & (~seen_ok)  # never a finite value: nothing to go back to
        result = optx.RESULTS.where(bad, optx.RESULTS.nonfinite, optx.RESULTS.successful)
        new_state = _LatticeState(
            A=A_new,
            h=h_new,
            value=value,
            grad=grad_u,
            hessian=hess_u,
            decrement=dec,
            pd=pd,
            fine=was_fine,
            bad_fits=bad_fits,
            retreats=retreats,
            boundary=boundary,
            y_ok=y_ok,
            seen_ok=seen_ok,
            terminate=done | flat | bad | boundary,
            result=result,
        )
        return new_y, new_state, None

    def terminate(self, fn, y, args, options, state, tags):
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return y, aux, {}


@eqx.filter_jit
def _minimise_lattice(problem: _Problem, u0, scale, ys, ts, solver, max_steps, stop=False):
    def f(u, args):
        return -problem.log_target(u, ys, ts)

    options = {"scale": scale, "stop": stop}
    sol = optx.minimise(f, solver, u0, options=options, max_steps=max_steps, throw=False)
    codes = jnp.stack([sol.result == getattr(optx.RESULTS, n) for n in _result_names()])
    st = sol.state
    return dict(
        u=sol.value,
        value=-st.value,
        grad=st.grad,
        hessian=0.5 * (st.hessian + st.hessian.T),
        decrement=st.decrement,
        boundary=st.boundary,
        code=jnp.argmax(codes),
        steps=sol.stats["num_steps"],
    )
