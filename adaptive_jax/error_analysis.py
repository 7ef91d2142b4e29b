"""Exact error analysis of linear estimators against a truth model (covariance analysis).

A linear estimator carries a state s_i (k,) updated from the measurements by

    s_i = A_i s_{i−1} + B_i y_i + c_i,        s_0 given (deterministic),

and reports the estimate x̂_i = D_i s_i (k̂,) with its own computed covariance P_i. Run on
measurements of a truth model (eqs (2)-(3) at θ_true),

    x_i = Φ x_{i−1} + Γ w_i,    y_i = H x_i + χ + Ψ v_i,

the joint z_i = [x_i; s_i] is linear Gaussian:

    z_i = [[Φ, 0], [BHΦ, A]] z_{i−1} + [[Γ, 0], [BHΓ, BΨ]] [w_i; v_i] + [0; Bχ + c],

with z_0 ~ N([x0; s_0], blockdiag(P0, 0)). Its mean and covariance are propagated exactly (one
covariance recursion of dimension n + k, no Monte Carlo). An error function e = f(x, x̂, t)
— linear, e = M x − N x̂ (`LinearError`), or nonlinear and linearised at the mean — then has
the true mean

    E e_i = f(E x_i, D_i E s_i),     cov e_i = J_i cov(z_i) J_iᵀ,   J_i = [∂f/∂x, ∂f/∂x̂ D_i],

exact for a linear f (a wrong χ in the estimator gives a non-zero mean: its bias), next to the
covariance the estimator computes for itself, (∂f/∂x̂) P_i (∂f/∂x̂)ᵀ. The heading error
atan2(−b̂, â) − K (`HeadingError`, wrapped) is the angle of the exactly Gaussian (â, b̂): its
mean and mean square are exact too (`angle_moments`, the projected normal by quadrature).

Estimators: `KalmanEstimator` (a Kalman filter designed on another model or θ:
A_i = (I − K_i Hᶠ) Φᶠ, B_i = K_i, c_i = −K_i χᶠ from its own Riccati recursion),
`FixedGainEstimator`, `LSQEstimator` (running least squares on given regressors; state = the
normal-equation sums Σ Xᵀy) and `LinearEstimator` (any given (A, B, c) recursion).

`error_covariance` is an `eqx.filter_jit` function: vmap it over θ_true or over estimator
settings, differentiate it with respect to either (e.g. the sensitivity of the true error
variance to a mis-set σ in the design).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from . import _kalman as kf
from ._filter import time_steps
from ._models import AbstractModel, Theta
from ._result import Result, first_failure

__all__ = [
    "AbstractErrorFunction",
    "AbstractLinearEstimator",
    "ErrorAnalysis",
    "FixedGainEstimator",
    "HeadingError",
    "KalmanEstimator",
    "LSQEstimator",
    "LinearError",
    "LinearEstimator",
    "angle_moments",
    "error_covariance",
]


class EstimatorStep(eqx.Module):
    """One step of a linear estimator: s_i = A s_{i−1} + B y_i + c, x̂_i = D s_i."""

    A: Float[Array, "k k"]
    B: Float[Array, "k m"]
    c: Float[Array, " k"]
    D: Float[Array, "khat k"]
    P: Float[Array, "khat khat"] | None  # the estimator's own covariance of x̂_i (None: none)
    valid: Bool[Array, ""]  # False where x̂_i is undetermined (e.g. LSQ with too few rows)


class AbstractLinearEstimator(eqx.Module):
    """A linear recursion s_i = A_i s_{i−1} + B_i y_i + c_i with estimate x̂_i = D_i s_i.

    Subclasses implement `init(dtype) -> (s_0, carry_0)` and
    `step(carry, t, dt) -> (carry, EstimatorStep)`; the carry holds whatever the matrices
    depend on (a Riccati covariance, normal-equation sums, a step counter), never the data.
    """

    def init(self, dtype):
        raise NotImplementedError

    def step(self, carry, t, dt):
        raise NotImplementedError


def _arrays(theta: Theta) -> dict:
    """θ with array values (a Python float would be a static, recompiling jit argument)."""
    return {k: jnp.asarray(v) for k, v in dict(theta).items()}


def _design_matrices(model: AbstractModel, theta: Theta, t, dt, dtype):
    Phi, Gamma = model.transition(theta, t, dt)
    H, Psi = model.observation(theta, t)
    chi = model.chi(theta, t)
    return tuple(jnp.asarray(a).astype(dtype) for a in (Phi, Gamma, H, Psi, chi))


class KalmanEstimator(AbstractLinearEstimator):
    """The Kalman filter of a design model at θ_design (which may differ from the truth).

    Its own Riccati recursion (eq. (5), Joseph form) gives P_{i|i−1} = Φᶠ P_{i−1} Φᶠᵀ + ΓᶠΓᶠᵀ,
    K_i = P_{i|i−1} Hᶠᵀ (Hᶠ P_{i|i−1} Hᶠᵀ + ΨᶠΨᶠᵀ)⁻¹ and P_i; as a linear recursion
    A_i = (I − K_i Hᶠ) Φᶠ, B_i = K_i, c_i = −K_i χᶠ, D_i = I, s_0 = x0ᶠ, own covariance P_i.
    The filter's state (dimension nᶠ) need not match the truth's.
    """

    model: AbstractModel
    theta: dict

    def __init__(self, model: AbstractModel, theta: Theta):
        model.check(theta)
        self.model = model
        self.theta = _arrays(theta)

    def init(self, dtype):
        x0, P0 = self.model.initial(self.theta)
        return x0.astype(dtype), P0.astype(dtype)

    def step(self, P, t, dt):
        Phi, Gamma, H, Psi, chi = _design_matrices(self.model, self.theta, t, dt, P.dtype)
        n = P.shape[0]
        Pp = kf.symmetrize(_bmm(_bmm(Phi, P), Phi.T) + _bmm(Gamma, Gamma.T))
        R = _bmm(Psi, Psi.T)
        PHt = _bmm(Pp, H.T)
        S = kf.symmetrize(_bmm(H, PHt) + R)
        if S.shape[0] == 1:
            K = PHt / S[0, 0]
        else:
            K = jnp.linalg.solve(S, PHt.T).T
        IKH = jnp.eye(n, dtype=P.dtype) - _bmm(K, H)
        Pn = kf.symmetrize(_bmm(_bmm(IKH, Pp), IKH.T) + _bmm(_bmm(K, R), K.T))
        A = _bmm(IKH, Phi)
        c = -_bmm(K, chi[:, None])[:, 0]
        step = EstimatorStep(A, K, c, jnp.eye(n, dtype=P.dtype), Pn, jnp.array(True))
        return Pn, step


class FixedGainEstimator(AbstractLinearEstimator):
    """A filter of a design model with a fixed gain K (nᶠ, m), e.g. a steady-state gain.

    x̂_i = Φᶠ x̂_{i−1} + K (y_i − Hᶠ Φᶠ x̂_{i−1} − χᶠ): A = (I − K Hᶠ) Φᶠ, B = K, c = −K χᶠ.
    Its own covariance is what the design model implies for that gain (Joseph form):
    P_i = (I − K Hᶠ)(Φᶠ P_{i−1} Φᶠᵀ + ΓᶠΓᶠᵀ)(I − K Hᶠ)ᵀ + K ΨᶠΨᶠᵀ Kᵀ.
    """

    model: AbstractModel
    theta: dict
    gain: Float[Array, "n m"]

    def __init__(self, model: AbstractModel, theta: Theta, gain):
        dims = model.check(theta)
        gain = jnp.asarray(gain)
        if gain.shape != (dims["n"], dims["m"]):
            raise ValueError(
                f"gain must have shape (n, m) = ({dims['n']}, {dims['m']}) of the design "
                f"model, got {gain.shape}"
            )
        self.model = model
        self.theta = _arrays(theta)
        self.gain = gain

    def init(self, dtype):
        x0, P0 = self.model.initial(self.theta)
        return x0.astype(dtype), P0.astype(dtype)

    def step(self, P, t, dt):
        Phi, Gamma, H, Psi, chi = _design_matrices(self.model, self.theta, t, dt, P.dtype)
        K = self.gain.astype(P.dtype)
        Pn = kf.joseph_cov(kf.predict_cov(P, Phi, Gamma), K, H, Psi @ Psi.T)
        n = P.shape[0]
        A = (jnp.eye(n, dtype=P.dtype) - K @ H) @ Phi
        step = EstimatorStep(A, K, -K @ chi, jnp.eye(n, dtype=P.dtype), Pn, jnp.array(True))
        return Pn, step


class LSQEstimator(AbstractLinearEstimator):
    """Running least squares y_j ≈ X(t_j) β over j ≤ i, for given regressors X(t) (m, p).

    State s_i = Σ_{j≤i} X_jᵀ y_j (the normal-equation right-hand side): A = I, B = X_iᵀ, c = 0.
    The normal matrix S_i = Σ X_jᵀ X_j is deterministic (carried, not estimated); the estimate
    is β̂_i = S_i⁻¹ s_i (D_i = S_i⁻¹) and the estimator's own covariance the formal one for a
    white noise of SD `noise_sd`, σ² S_i⁻¹ (running LSQ's RSS-based s² is a nonlinear function
    of the data, so it is replaced by the nominal σ here). A step is invalid (`valid` False,
    the estimate and its error NaN) while S_i is numerically singular:
    sqrt(λ_min/λ_max) ≤ `rcond`.

    `regressors(t)` returns (m, p) (or (p,) for m = 1); a column scaling (e.g. a trend column
    (t − t_1)/(t_T − t_1)) changes β but not any function of the fit.
    """

    regressors: Callable = eqx.field(static=True)
    noise_sd: Any
    rcond: float = eqx.field(static=True)

    def __init__(self, regressors: Callable, noise_sd=1.0, *, rcond: float = 1e-6):
        if not callable(regressors):
            raise ValueError(f"regressors must be a callable t -> (m, p), got {regressors!r}")
        self.regressors = regressors
        self.noise_sd = jnp.asarray(noise_sd)
        self.rcond = float(rcond)

    def _X(self, t, dtype):
        X = jnp.asarray(self.regressors(t)).astype(dtype)
        return X[None, :] if X.ndim == 1 else X

    def init(self, dtype):
        p = jax.eval_shape(lambda: self._X(jnp.zeros((), dtype), dtype)).shape[1]
        return jnp.zeros(p, dtype), jnp.zeros((p, p), dtype)

    def step(self, S, t, dt):
        X = self._X(t, S.dtype)
        p = S.shape[0]
        S = S + X.T @ X
        lam = jnp.linalg.eigvalsh(S)
        valid = (lam[0] > 0) & (lam[0] > self.rcond**2 * lam[-1])
        Sinv = jnp.linalg.inv(jnp.where(valid, S, jnp.eye(p, dtype=S.dtype)))
        Sinv = jnp.where(valid, kf.symmetrize(Sinv), jnp.nan)
        sd2 = jnp.asarray(self.noise_sd, S.dtype) ** 2
        step = EstimatorStep(
            jnp.eye(p, dtype=S.dtype), X.T, jnp.zeros(p, S.dtype), Sinv, sd2 * Sinv, valid
        )
        return S, step


class LinearEstimator(AbstractLinearEstimator):
    """Any given recursion s_i = A_i s_{i−1} + B_i y_i + c_i, x̂_i = D_i s_i.

    A (k, k), B (k, m), c (k,), D (k̂, k) and the own covariance P (k̂, k̂) are each either
    constant or given per step with a leading axis of length T (`per_step=True`, all of
    them then). D defaults to I, c to 0; P may be None (no own covariance).
    """

    A: Any
    B: Any
    c: Any
    D: Any
    P: Any
    s0: Any
    per_step: bool = eqx.field(static=True)

    def __init__(self, A, B, c=None, s0=None, *, D=None, P=None, per_step: bool = False):
        A, B = jnp.asarray(A), jnp.asarray(B)
        lead = A.shape[:1] if per_step else ()
        nd = len(lead)
        if A.ndim != 2 + nd or A.shape[nd] != A.shape[nd + 1]:
            raise ValueError(f"A must have shape {lead + ('k', 'k')}, got {A.shape}")
        k = A.shape[nd]
        if B.ndim != 2 + nd or B.shape[: nd + 1] != lead + (k,):
            raise ValueError(f"B must have shape {lead + (k, 'm')}, got {B.shape}")
        c = jnp.zeros(lead + (k,), A.dtype) if c is None else jnp.asarray(c)
        if c.shape != lead + (k,):
            raise ValueError(f"c must have shape {lead + (k,)}, got {c.shape}")
        D = jnp.broadcast_to(jnp.eye(k, dtype=A.dtype), lead + (k, k)) if D is None else D
        D = jnp.asarray(D)
        if D.ndim != 2 + nd or D.shape[:nd] != lead or D.shape[nd + 1] != k:
            raise ValueError(f"D must have shape {lead + ('khat', k)}, got {D.shape}")
        if P is not None:
            P = jnp.asarray(P)
            kh = D.shape[nd]
            if P.shape != lead + (kh, kh):
                raise ValueError(f"P must have shape {lead + (kh, kh)}, got {P.shape}")
        s0 = jnp.zeros(k, A.dtype) if s0 is None else jnp.asarray(s0)
        if s0.shape != (k,):
            raise ValueError(f"s0 must have shape ({k},), got {s0.shape}")
        self.A, self.B, self.c, self.D, self.P, self.s0 = A, B, c, D, P, s0
        self.per_step = per_step

    def init(self, dtype):
        return self.s0.astype(dtype), jnp.zeros((), jnp.int32)

    def step(self, i, t, dt):
        def at(a):
            if a is None:
                return None
            a = a[i] if self.per_step else a
            return a.astype(jnp.result_type(t))

        step = EstimatorStep(
            at(self.A), at(self.B), at(self.c), at(self.D), at(self.P), jnp.array(True)
        )
        return i + 1, step


# --------------------------------------------------------------------------------------------
# Error functions


class AbstractErrorFunction(eqx.Module):
    """An error e = f(x, x̂, t) (p,) of the truth state x (n,) and the estimate x̂ (k̂,).

    `moments` gives E e and cov e when z = [x; s] ~ N(m, S) and x̂ = D s (the joint moments
    `error_covariance` propagates): by default f linearised at the mean, exact for a linear f;
    a subclass with exact moments of its own (`HeadingError`) overrides it."""

    def __call__(self, x, xhat, t):
        raise NotImplementedError

    def moments(self, m, S, D, t, n: int):
        mx, ms = m[:n], m[n:]
        xhat = D @ ms
        Jx, Jh = jax.jacfwd(self, argnums=(0, 1))(mx, xhat, t)
        J = jnp.concatenate([Jx, Jh @ D], 1)
        return self(mx, xhat, t), kf.symmetrize(J @ S @ J.T)


class _Callable(AbstractErrorFunction):
    """A plain callable f(x, x̂, t) as an error function (linearised moments)."""

    fn: Callable

    def __call__(self, x, xhat, t):
        return self.fn(x, xhat, t)


class LinearError(AbstractErrorFunction):
    """e = M x − N x̂ for fixed M (p, n) and N (p, k̂) (e.g. M = N = I: minus the error)."""

    M: Float[Array, "p n"]
    N: Float[Array, "p khat"]

    def __init__(self, M, N):
        self.M, self.N = jnp.atleast_2d(jnp.asarray(M)), jnp.atleast_2d(jnp.asarray(N))
        if self.M.ndim != 2 or self.N.ndim != 2 or self.M.shape[0] != self.N.shape[0]:
            raise ValueError(
                f"M and N must be (p, n) and (p, khat), got {self.M.shape} and {self.N.shape}"
            )

    def __call__(self, x, xhat, t):
        return self.M.astype(x.dtype) @ x - self.N.astype(x.dtype) @ xhat


class HeadingError(AbstractErrorFunction):
    """K̂ − K for K̂ = atan2(−b̂, â) (the LSQ heading): â = x̂[a_index], b̂ = x̂[b_index].

    Written as atan2(−b̂ cos K − â sin K, â cos K − b̂ sin K), the wrapped difference in
    (−π, π]. With `exact=True` (default) `error_covariance` reports its exact moments: u =
    R(K)[â; −b̂] is exactly Gaussian (a linear estimator of a linear Gaussian model), so the
    error is the angle of a 2-D Gaussian and `angle_moments` gives E e and E e² by quadrature
    (mean = E e, covariance = E e² − (E e)², so `rmse` = sqrt(E e²)). With `exact=False` it is
    linearised at the mean like any other nonlinear function. The estimator's own covariance
    is always the linearised one (what the estimator itself would report).
    """

    heading: Any
    a_index: int = eqx.field(static=True, default=0)
    b_index: int = eqx.field(static=True, default=1)
    exact: bool = eqx.field(static=True, default=True)

    def __call__(self, x, xhat, t):
        a, b = xhat[self.a_index], xhat[self.b_index]
        K = jnp.asarray(self.heading, xhat.dtype)
        c, s = jnp.cos(K), jnp.sin(K)
        return jnp.reshape(jnp.arctan2(-b * c - a * s, a * c - b * s), (1,))

    def moments(self, m, S, D, t, n: int):
        if not self.exact:
            return super().moments(m, S, D, t, n)
        # u = [â c − b̂ s, −b̂ c − â s] = L x̂ = L D s: exactly Gaussian, e = atan2(u₂, u₁)
        dtype = m.dtype
        K = jnp.asarray(self.heading, dtype)
        c, s_ = jnp.cos(K), jnp.sin(K)
        L = jnp.zeros((2, D.shape[0]), dtype)
        L = L.at[0, self.a_index].set(c).at[0, self.b_index].add(-s_)
        L = L.at[1, self.a_index].set(-s_).at[1, self.b_index].add(-c)
        LD = L @ D
        e1, e2, _ = angle_moments(LD @ m[n:], kf.symmetrize(LD @ S[n:, n:] @ LD.T))
        return jnp.reshape(e1, (1,)), jnp.reshape(e2 - e1**2, (1, 1))


# --------------------------------------------------------------------------------------------
# The analysis


class ErrorAnalysis(eqx.Module):
    """Output of `error_covariance` over T steps for an error function of size p."""

    mean: Float[Array, "T p"]  # E e_i: the true error mean (bias)
    covariance: Float[Array, "T p p"]  # cov e_i: the true error covariance
    estimator_covariance: Float[Array, "T p p"] | None  # what the estimator computes for e_i
    valid: Bool[Array, " T"]  # the estimate is determined and the recursion finite
    # `Result.nonfinite` if the recursion went non-finite at a step where the estimate is
    # determined, else `Result.undetermined` if the last step is undetermined, else successful
    result: Result

    @property
    def rmse(self) -> Float[Array, "T p"]:
        """sqrt(E e²) per component: sqrt(mean² + variance)."""
        return jnp.sqrt(self.mean**2 + jnp.diagonal(self.covariance, axis1=-2, axis2=-1))

    @property
    def sd(self) -> Float[Array, "T p"]:
        return jnp.sqrt(jnp.diagonal(self.covariance, axis1=-2, axis2=-1))

    @property
    def estimator_sd(self) -> Float[Array, "T p"]:
        if self.estimator_covariance is None:
            raise ValueError("this estimator computes no covariance of its own")
        return jnp.sqrt(jnp.diagonal(self.estimator_covariance, axis1=-2, axis2=-1))


def _check_shapes(truth, truth_theta, estimator, function, dtype):
    dims = truth.check(truth_theta)
    t = jnp.zeros((), dtype)
    try:
        s0, carry = jax.eval_shape(lambda: estimator.init(dtype))
        _, st = jax.eval_shape(lambda c: estimator.step(c, t, t + 1), carry)
    except (TypeError, IndexError) as err:
        raise ValueError(f"estimator could not be evaluated: {err}") from err
    k = s0.shape[0]
    if st.B.shape[1] != dims["m"]:
        raise ValueError(
            f"estimator gain B has shape {st.B.shape} (measurement dim {st.B.shape[1]}) but "
            f"the truth's H has shape ({dims['m']}, {dims['n']}) (measurement dim {dims['m']})"
        )
    if st.A.shape != (k, k) or st.D.shape[1] != k:
        raise ValueError(f"estimator A {st.A.shape} / D {st.D.shape} do not match its state ({k},)")
    khat = st.D.shape[0]
    x = jax.ShapeDtypeStruct((dims["n"],), dtype)
    xh = jax.ShapeDtypeStruct((khat,), dtype)
    if isinstance(function, LinearError) and (
        function.M.shape[1] != dims["n"] or function.N.shape[1] != khat
    ):
        raise ValueError(
            f"error function e = M x − N x̂ has M {function.M.shape} and N {function.N.shape}, "
            f"but the truth state has shape ({dims['n']},) and the estimate ({khat},)"
        )
    try:
        e = jax.eval_shape(function, x, xh, t)
    except (TypeError, IndexError, ValueError) as err:
        raise ValueError(
            f"error function does not take a truth state of shape ({dims['n']},) and an "
            f"estimate of shape ({khat},): {err}"
        ) from err
    if e.ndim != 1:
        raise ValueError(f"error function must return shape (p,), got {e.shape}")
    return dims


@eqx.filter_jit
def _bmm(a, b):
    """a @ b for small matrices as one broadcast multiply-and-sum (one XLA:CPU fusion; an
    unrolled product is many, and a dot is a library call per step)."""
    return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def _affine_prefix(mu0, Sig0, F, Q, u):
    """(μ_i, Σ_i), i = 1..T, of μ_i = F_i μ_{i−1} + u_i, Σ_i = F_i Σ_{i−1} F_iᵀ + Q_i.

    The initial moments enter as element 0 with F = 0, so each prefix composition's (Q, u)
    is the moment itself.
    """

    # Products of many small matrices as broadcast multiply-and-sum: XLA:CPU fuses these into
    # vectorised loops, where a batched dot of 5 × 5 matrices runs one small GEMM per element.
    def mm(a, b):
        return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)

    def compose(e1, e2):
        F1, Q1, u1 = e1
        F2, Q2, u2 = e2
        Q = mm(mm(F2, Q1), jnp.swapaxes(F2, -1, -2)) + Q2
        Q = 0.5 * (Q + jnp.swapaxes(Q, -1, -2))
        return mm(F2, F1), Q, jnp.sum(F2 * u1[..., None, :], axis=-1) + u2

    F = jnp.concatenate([jnp.zeros_like(F[:1]), F])
    Q = jnp.concatenate([Sig0[None], Q])
    u = jnp.concatenate([mu0[None], u])
    _, Sig, mu = jax.lax.associative_scan(compose, (F, Q, u))
    return mu[1:], Sig[1:]


def error_covariance(
    truth: AbstractModel,
    truth_theta: Theta,
    estimator: AbstractLinearEstimator,
    ts: Float[Array, " T"],
    function: AbstractErrorFunction | Callable | None = None,
    *,
    method: str = "scan",
    unroll: int = 1,
) -> ErrorAnalysis:
    """True error mean and covariance of a linear estimator run on the truth at θ_true.

    Propagates the joint mean and covariance of z_i = [x_i; s_i] exactly (module docstring)
    and returns, at every step i, E e_i, cov e_i and the estimator's own covariance of e_i for
    e = f(x, x̂, t) (`function`; default `LinearError(I, I)`, e = x − x̂, which needs an
    estimate of the truth's state dimension). A nonlinear f is linearised at the mean
    (E x_i, D_i E s_i); a linear one is exact, and so is `HeadingError` (exact=True: the
    angle moments of the Gaussian (â, b̂), `angle_moments`; mean = E e, covariance =
    E e² − (E e)²).

    Computation: the truth's matrices are evaluated for all steps at once; one `lax.scan` then
    steps the estimator's own recursion (a Kalman design's Riccati, the normal-equation sums;
    it never sees the data) and the joint mean and covariance together, with every small
    matrix product a single fused multiply-and-sum (the per-step cost on a CPU is the number
    of fused kernels, not flops). `method="parallel"` scans only the estimator's recursion and
    gets the joint moments — an affine recursion z ↦ F_i z + u_i, Σ ↦ F_i Σ F_iᵀ + Q_i once
    the estimator's matrices are known — as prefix compositions by a parallel (associative)
    scan, (F₂, Q₂, u₂) ∘ (F₁, Q₁, u₁) = (F₂F₁, F₂Q₁F₂ᵀ + Q₂, F₂u₁ + u₂): logarithmic depth for
    accelerators, about 4× slower than the sequential scan on a CPU, memory O(T (n + k)²).
    The error function and its Jacobians are then evaluated for all steps at once (vmap).

    Args:
        truth: the truth model (eqs (2)-(3)).
        truth_theta: its parameters θ_true (a dict; vmap over its values).
        estimator: an `AbstractLinearEstimator`.
        ts: measurement times (T,).
        function: the error e = f(x (n,), x̂ (k̂,), t) -> (p,): an `AbstractErrorFunction`
            (`LinearError`, `HeadingError`: its `moments` method gives E e and cov e) or any
            callable (linearised at the mean).
        method: "scan" (default) or "parallel", how the joint recursion is evaluated (both
            exact; they differ only in rounding, speed and memory).
        unroll: scan unroll factor (speed only).

    Returns:
        `ErrorAnalysis`: mean (T, p), covariance (T, p, p), estimator_covariance (T, p, p) or
        None, valid (T,) (False where the estimate is undetermined or the recursion is
        non-finite; mean and covariance are NaN there).

    Raises ValueError at trace time when the estimator's measurement dimension differs from the
    truth's, or the error function does not fit the truth state and the estimate (naming both
    shapes).
    """
    if method not in ("scan", "parallel"):
        raise ValueError(f'method must be "scan" or "parallel", got {method!r}')
    ts = jnp.asarray(ts)
    if ts.ndim != 1 or ts.shape[0] < 1:
        raise ValueError(f"ts must have shape (T,) with T >= 1, got {ts.shape}")
    ts = ts.astype(jnp.result_type(ts.dtype, float))
    dtype = ts.dtype
    n_truth = truth.check(truth_theta)["n"]
    if function is None:
        function = LinearError(jnp.eye(n_truth, dtype=dtype), jnp.eye(n_truth, dtype=dtype))
    elif not isinstance(function, AbstractErrorFunction):
        function = _Callable(function)
    dims = _check_shapes(truth, truth_theta, estimator, function, dtype)
    n = dims["n"]
    x0, P0 = truth.initial(truth_theta)
    s0, carry0 = estimator.init(dtype)
    k = s0.shape[0]
    mu0 = jnp.concatenate([x0.astype(dtype), s0])
    Sig0 = jnp.zeros((n + k, n + k), dtype).at[:n, :n].set(P0.astype(dtype))

    dts = time_steps(ts)
    T = ts.shape[0]
    # The truth's matrices for all steps at once (they depend on t and Δt only).
    Phi, Gamma, H, Psi, chi = jax.vmap(
        lambda t, dt: _design_matrices(truth, truth_theta, t, dt, dtype)
    )(ts, dts)

    def joint_terms(st, Phi, Gamma, H, Psi, chi):
        """F, Q = G Gᵀ and u of z_i = F z_{i−1} + G [w; v] + u for one step."""
        BH = _bmm(st.B, H)
        F = jnp.concatenate(
            [
                jnp.concatenate([Phi, jnp.zeros((n, k), dtype)], 1),
                jnp.concatenate([_bmm(BH, Phi), st.A], 1),
            ],
            0,
        )
        G = jnp.concatenate(
            [
                jnp.concatenate([Gamma, jnp.zeros((n, Psi.shape[1]), dtype)], 1),
                jnp.concatenate([_bmm(BH, Gamma), _bmm(st.B, Psi)], 1),
            ],
            0,
        )
        u = jnp.concatenate([jnp.zeros(n, dtype), _bmm(st.B, chi[:, None])[:, 0] + st.c])
        return F, _bmm(G, G.T), u

    if method == "parallel":
        # The estimator's own recursion (a design Riccati, normal-equation sums) is the only
        # sequential part; it does not see the data.
        def estimator_step(carry, inp):
            t, dt = inp
            return estimator.step(carry, t, dt)

        _, st = jax.lax.scan(estimator_step, carry0, (ts, dts), unroll=unroll)
        F, Q, u = jax.vmap(joint_terms)(st, Phi, Gamma, H, Psi, chi)
        mu, Sig = _affine_prefix(mu0, Sig0, F, Q, u)
        D, P, valid = st.D, st.P, st.valid
    else:

        def step(state, inp):
            mu, Sig, carry = state
            t, dt, mats = inp
            carry, st = estimator.step(carry, t, dt)
            F, Q, u = joint_terms(st, *mats)
            mu = _bmm(F, mu[:, None])[:, 0] + u
            Sig = kf.symmetrize(_bmm(_bmm(F, Sig), F.T) + Q)
            return (mu, Sig, carry), (mu, Sig, st.D, st.P, st.valid)

        _, (mu, Sig, D, P, valid) = jax.lax.scan(
            step,
            (mu0, Sig0, carry0),
            (ts, dts, (Phi, Gamma, H, Psi, chi)),
            length=T,
            unroll=unroll,
        )

    def out(m, S, t, D, P, valid):
        e, cov = function.moments(m, S, D, t, n)
        # the estimator's own covariance of e is always the linearised one (what it reports)
        Jh = jax.jacfwd(function, argnums=1)(m[:n], D @ m[n:], t)
        own = None if P is None else kf.symmetrize(Jh @ P @ Jh.T)
        ok = valid & jnp.all(jnp.isfinite(cov)) & jnp.all(jnp.isfinite(e))
        nan = jnp.asarray(jnp.nan, dtype)
        own = None if own is None else jnp.where(ok, own, nan)
        return jnp.where(ok, e, nan), jnp.where(ok, cov, nan), own, ok

    mean, cov, own, ok = jax.vmap(out)(mu, Sig, ts, D, P, valid)
    code = first_failure((jnp.any(valid & ~ok), Result.nonfinite), (~ok[-1], Result.undetermined))
    return ErrorAnalysis(mean, cov, own, ok, code)


# --------------------------------------------------------------------------------------------
# Exact moments of the angle of a 2-D Gaussian (the projected normal)

_GL_NODES = 96  # Gauss–Legendre nodes per side of the mode (on the sinh-stretched variable)


def _gauss_legendre(n):
    t, w = np.polynomial.legendre.leggauss(n)
    return (t + 1.0) / 2.0, w / 2.0  # on [0, 1]


def angle_moments(
    mean: Float[Array, " 2"], cov: Float[Array, "2 2"]
) -> tuple[Float[Array, ""], Float[Array, ""], Float[Array, ""]]:
    """Exact E φ, E φ² and the circular mean arg E e^{iφ} of φ = atan2(u₂, u₁) ∈ (−π, π] for
    u ~ N(m, C) (2-D, C positive definite).

    φ has the projected-normal density (d = (cos φ, sin φ), A = dᵀC⁻¹d, B = dᵀC⁻¹m,
    β = B/√A, the radial part integrated in closed form)

        p(φ) = [e^{−mᵀC⁻¹m/2} + √(2π) β Φ(β) e^{−(mᵀC⁻¹m − β²)/2}] / (2π A √det C),

    with mᵀC⁻¹m − β² = (d × m)² / (A det C) (no cancellation). The moments are integrals
    over (−π, π] split at the mode direction φ₀ = atan2(m₂, m₁); each side is stretched by
    φ = φ₀ ± s sinh(τ) (s the linearised angle SD, so the peak is resolved for any SD) and
    integrated by Gauss–Legendre in τ (the integrand is smooth inside each side; the kink of
    the wrapped φ² at ±π is an end point). Accurate to ~1e-9 relative for angle SDs from
    0.01° to far beyond 100° (uniform angle). Jittable, vmappable, differentiable.
    """
    m = jnp.asarray(mean)
    C = jnp.asarray(cov)
    dtype = jnp.result_type(m.dtype, C.dtype, float)
    m, C = m.astype(dtype), C.astype(dtype)
    det = C[0, 0] * C[1, 1] - C[0, 1] * C[1, 0]
    Q = jnp.stack([jnp.stack([C[1, 1], -C[0, 1]]), jnp.stack([-C[1, 0], C[0, 0]])]) / det
    phi0 = jnp.arctan2(m[1], m[0])
    r2 = m @ m
    g = jnp.stack([-m[1], m[0]]) / r2
    s_lin = jnp.sqrt(g @ C @ g)
    s = jnp.clip(s_lin, 1e-300 if dtype == jnp.float64 else 1e-30, 2.0 * jnp.pi)
    t_gl, w_gl = _gauss_legendre(_GL_NODES)
    t_gl, w_gl = jnp.asarray(t_gl, dtype), jnp.asarray(w_gl, dtype)
    mqm = m @ Q @ m
    pi = jnp.asarray(jnp.pi, dtype)

    def density(phi):
        d = jnp.stack([jnp.cos(phi), jnp.sin(phi)])
        A = jnp.einsum("i...,ij,j...->...", d, Q, d)
        B = jnp.einsum("i...,ij,j->...", d, Q, m)
        beta = B / jnp.sqrt(A)
        cross = d[0] * m[1] - d[1] * m[0]
        perp = cross**2 / (A * det)
        tail = jnp.sqrt(2 * pi) * beta * jnp.exp(jax.scipy.special.log_ndtr(beta) - perp / 2)
        return (jnp.exp(-mqm / 2) + tail) / (2 * pi * A * jnp.sqrt(det))

    def side(length, sign):
        # φ = φ₀ + sign s sinh(τ), τ ∈ [0, asinh(length / s)]
        tmax = jnp.arcsinh(length / s)
        tau = t_gl * tmax
        dphi = s * jnp.sinh(tau)
        phi = phi0 + sign * dphi
        w = w_gl * tmax * s * jnp.cosh(tau) * density(phi)
        return jnp.stack(
            [
                jnp.sum(w),
                jnp.sum(w * phi),
                jnp.sum(w * phi**2),
                jnp.sum(w * jnp.cos(phi)),
                jnp.sum(w * jnp.sin(phi)),
            ]
        )

    tot = side(pi - phi0, 1.0) + side(phi0 + pi, -1.0)
    # tot[0] is the quadrature's total probability (1 up to its error): normalise by it
    e1, e2 = tot[1] / tot[0], tot[2] / tot[0]
    return e1, e2, jnp.arctan2(tot[4], tot[3])
