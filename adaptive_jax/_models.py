"""Shaping filters: linear Gaussian state-space models as pure-function pytrees (eqs (2)-(3)).

Every model here describes, for measurement times t_1..t_T,

    x_0 ~ N(x0(θ), P0(θ))                                  (before the first measurement)
    x_i = Φ(θ, t_i, Δt_i) x_{i-1} + Γ(θ, t_i, Δt_i) w_i,   w_i ~ N(0, I_q)
    y_i = H(θ, t_i) x_i + χ(θ, t_i) + Ψ(θ, t_i) v_i,       v_i ~ N(0, I_r)

with Δt_i = t_i − t_{i−1} and, for the first step, Δt_1 = t_2 − t_1 (the initial state sits one
step before the first measurement). θ is a dict of named scalar parameters; a model component
refers to one of them with `Param("name")`.

Components (bias, random walk, Gauss–Markov, flicker, white noise, harmonic, polynomial)
compose by `+` into a `Sum` with a block-diagonal state, stacked noises and summed χ. Models
never switch x64 on.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

Theta = dict[str, Any]


class Param(eqx.Module):
    """A named scalar parameter, read from `theta[name]` when the model is evaluated."""

    name: str = eqx.field(static=True)

    def __check_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Param name must be a non-empty string, got {self.name!r}")


def _resolve(value, theta: Theta):
    if isinstance(value, Param):
        if theta is None or value.name not in theta:
            have = sorted(theta) if theta else []
            raise ValueError(
                f"parameter {value.name!r} is not in theta (theta has {have}); give it a grid "
                "axis or a fixed value"
            )
        return jnp.asarray(theta[value.name])
    return value


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _number(value, name: str, *, positive: bool = False, nonnegative: bool = False):
    """Convert a fixed number to a 0-d array (a Param passes through); check its value."""
    if isinstance(value, Param):
        return value
    arr = jnp.asarray(value)
    if arr.ndim != 0:
        raise ValueError(f"{name} must be a scalar or a Param, got shape {arr.shape}")
    if _is_concrete(arr):
        v = float(arr)
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
        if positive and not v > 0:
            raise ValueError(f"{name} must be > 0, got {v}")
        if nonnegative and not v >= 0:
            raise ValueError(f"{name} must be >= 0, got {v}")
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    return arr


def params_of(obj) -> set[str]:
    """Names of all `Param`s inside a model (or any pytree)."""
    leaves = jax.tree_util.tree_leaves(obj, is_leaf=lambda x: isinstance(x, Param))
    return {leaf.name for leaf in leaves if isinstance(leaf, Param)}


class LinearChi(eqx.Module):
    """χ(θ, t) = B(θ, t) g(θ): regressors B (m, p), coefficients g (p,).

    Declaring χ in this form lets the bank use the regression fast path (docs/fast_paths.md) when B
    does not depend on grid parameters.
    """

    regressors: Callable = eqx.field(static=True)
    coefficients: Callable = eqx.field(static=True)


class AbstractModel(eqx.Module):
    """A linear Gaussian shaping filter. Subclasses implement the five methods below."""

    def transition(self, theta: Theta, t, dt):
        """Φ (n, n) and Γ (n, q) for the step ending at time t of length dt."""
        raise NotImplementedError

    def observation(self, theta: Theta, t):
        """H (m, n) and Ψ (m, r) at time t."""
        raise NotImplementedError

    def chi(self, theta: Theta, t):
        """The known term χ(θ, t), shape (m,)."""
        raise NotImplementedError

    def initial(self, theta: Theta):
        """x0 (n,) and P0 (n, n)."""
        raise NotImplementedError

    def linear_chi(self):
        """`(B, g)` callables with χ(θ, t) = B(θ, t) @ g(θ), or None if χ has no such form."""
        return None

    def param_domains(self) -> dict[str, list[tuple[str, str]]]:
        """Where each grid parameter must lie: {name: [(domain, where), ...]}.

        `domain` is "> 0" or ">= 0"; `where` names the component field that reads the
        parameter (e.g. "GaussMarkov.tau"). Components declare their constrained fields in
        `_domains`; a parameter with no entry is unconstrained (user callables cannot be
        inspected and declare nothing).
        """
        out: dict[str, list[tuple[str, str]]] = {}
        for field, domain in getattr(self, "_domains", {}).items():
            value = getattr(self, field)
            if isinstance(value, Param):
                out.setdefault(value.name, []).append((domain, f"{type(self).__name__}.{field}"))
        return out

    def __add__(self, other):
        if not isinstance(other, AbstractModel):
            return NotImplemented
        return Sum(self, other)

    def dims(self, theta: Theta) -> dict[str, int]:
        """Static sizes n, q, m, r (evaluated abstractly)."""
        t = jnp.zeros(())
        (Phi, Gamma), (H, Psi), x0 = jax.eval_shape(
            lambda th: (
                self.transition(th, t, t + 1),
                self.observation(th, t),
                self.initial(th)[0],
            ),
            theta,
        )
        return {"n": Phi.shape[0], "q": Gamma.shape[1], "m": H.shape[0], "r": Psi.shape[1]}

    def check(self, theta: Theta) -> dict[str, int]:
        """Evaluate shapes abstractly and raise ValueError naming any inconsistent output."""
        t = jnp.zeros(())
        try:
            (Phi, Gamma), (H, Psi), chi, (x0, P0) = jax.eval_shape(
                lambda th: (
                    self.transition(th, t, t + 1),
                    self.observation(th, t),
                    self.chi(th, t),
                    self.initial(th),
                ),
                theta,
            )
        except (TypeError, IndexError) as err:  # shape errors surface as these from jnp
            raise ValueError(f"model could not be evaluated: {err}") from err
        n = x0.shape[0] if x0.ndim == 1 else -1
        m = H.shape[0] if H.ndim == 2 else -1
        expect = {
            "Phi": (Phi.shape, (n, n)),
            "Gamma": (Gamma.shape[:1], (n,)),
            "H": (H.shape, (m, n)),
            "Psi": (Psi.shape[:1], (m,)),
            "chi": (chi.shape, (m,)),
            "x0": (x0.shape, (n,)),
            "P0": (P0.shape, (n, n)),
        }
        for name, (got, want) in expect.items():
            if tuple(got) != tuple(want) or (name in ("Gamma", "Psi") and len(got) != 1):
                raise ValueError(f"{name} has shape {got}, expected leading shape {want}")
        if Gamma.ndim != 2 or Psi.ndim != 2:
            raise ValueError(f"Gamma and Psi must be 2-D, got {Gamma.shape} and {Psi.shape}")
        return {"n": n, "q": Gamma.shape[1], "m": m, "r": Psi.shape[1]}


# --------------------------------------------------------------------------------------------
# The generic model


def _as_matrix_or_callable(value, name: str, ndim: int):
    if value is None or callable(value):
        return value
    arr = jnp.asarray(value)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    if arr.ndim != ndim:
        raise ValueError(f"{name} must be {ndim}-D (or a callable), got shape {arr.shape}")
    if _is_concrete(arr) and not bool(jnp.all(jnp.isfinite(arr))):
        raise ValueError(f"{name} must be finite")
    return arr


def _takes_dt(f, name: str) -> bool:
    """Whether a transition callable takes the step length: `(theta, t, dt)` (True) or
    `(theta, t)` (False). Decided once, from the signature, at construction."""
    if not callable(f):
        return False
    try:
        params = list(inspect.signature(f).parameters.values())
    except (TypeError, ValueError):  # a builtin without a signature: the two-argument form
        return False
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        return True
    positional = [p for p in params if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required = [p for p in positional if p.default is p.empty]
    if len(required) > 3 or len(positional) < 2:
        raise ValueError(
            f"{name} must be a callable (theta, t) or (theta, t, dt), got one with parameters "
            f"{[p.name for p in params]}"
        )
    return len(positional) >= 3


class LinearGaussian(AbstractModel):
    """The generic shaping filter of eqs (2)-(3), built from arrays or callables.

    Phi and Gamma are each an array or a callable `(theta, t, dt) -> array` of the step that
    ends at t and has length Δt = t_i − t_{i−1} (as the built-in components get it), or
    `(theta, t) -> array` where Δt does not matter; H, Psi and chi an array or a callable
    `(theta, t) -> array`; x0 and P0 an array or a callable `theta -> array`. chi may also
    be a `LinearChi` (regression form) or None (zero). Shapes: Phi (n, n), Gamma (n, q),
    H (m, n), Psi (m, r), chi (m,), x0 (n,), P0 (n, n). Fixed arrays are checked at
    construction (shapes agree, finite, P0 symmetric positive semi-definite); callables are
    checked when first evaluated (a transition callable that takes neither two nor three
    positional arguments at construction).
    """

    Phi: Any
    Gamma: Any
    H: Any
    Psi: Any
    x0: Any
    P0: Any
    chi_: Any = None
    # whether Phi / Gamma are called with dt (their signature, read once)
    transition_dt: tuple[bool, bool] = eqx.field(static=True, default=(False, False))

    def __init__(self, Phi, Gamma, H, Psi, x0, P0, chi=None):
        self.Phi = _as_matrix_or_callable(Phi, "Phi", 2)
        self.Gamma = _as_matrix_or_callable(Gamma, "Gamma", 2)
        self.transition_dt = (_takes_dt(self.Phi, "Phi"), _takes_dt(self.Gamma, "Gamma"))
        self.H = _as_matrix_or_callable(H, "H", 2)
        self.Psi = _as_matrix_or_callable(Psi, "Psi", 2)
        self.x0 = _as_matrix_or_callable(x0, "x0", 1)
        self.P0 = _as_matrix_or_callable(P0, "P0", 2)
        self.chi_ = chi if isinstance(chi, LinearChi) else _as_matrix_or_callable(chi, "chi", 1)
        self._check_fixed()

    def _check_fixed(self):
        shapes = {
            k: getattr(self, k).shape
            for k in ("Phi", "Gamma", "H", "Psi", "x0", "P0")
            if isinstance(getattr(self, k), jax.Array)
        }
        n = src = None
        for k, idx in (("x0", 0), ("Phi", 0), ("Phi", 1), ("P0", 0), ("P0", 1), ("Gamma", 0)):
            if k in shapes:
                if n is None:
                    n, src = shapes[k][idx], k
                if shapes[k][idx] != n:
                    raise ValueError(
                        f"{k} has shape {shapes[k]}, inconsistent with state dim {n} "
                        f"(from {src} of shape {shapes[src]})"
                    )
        if n is not None and "H" in shapes and shapes["H"][1] != n:
            raise ValueError(f"H has shape {shapes['H']}, expected (m, {n})")
        if "H" in shapes and "Psi" in shapes and shapes["H"][0] != shapes["Psi"][0]:
            raise ValueError(f"Psi has shape {shapes['Psi']}, expected ({shapes['H'][0]}, r)")
        if isinstance(self.chi_, jax.Array) and "H" in shapes:
            if self.chi_.shape != (shapes["H"][0],):
                raise ValueError(f"chi has shape {self.chi_.shape}, expected ({shapes['H'][0]},)")
        if "P0" in shapes and _is_concrete(self.P0):
            _check_psd(np.asarray(self.P0), "P0")

    @staticmethod
    def _eval(value, *args):
        return value(*args) if callable(value) else value

    def transition(self, theta, t, dt):
        phi_dt, gamma_dt = self.transition_dt
        Phi = self._eval(self.Phi, theta, t, dt) if phi_dt else self._eval(self.Phi, theta, t)
        Gamma = (
            self._eval(self.Gamma, theta, t, dt) if gamma_dt else self._eval(self.Gamma, theta, t)
        )
        return jnp.asarray(Phi), jnp.asarray(Gamma)

    def observation(self, theta, t):
        return jnp.asarray(self._eval(self.H, theta, t)), jnp.asarray(
            self._eval(self.Psi, theta, t)
        )

    def chi(self, theta, t):
        if self.chi_ is None:
            H, _ = self.observation(theta, t)
            return jnp.zeros(H.shape[:1], H.dtype)
        if isinstance(self.chi_, LinearChi):
            return jnp.asarray(self.chi_.regressors(theta, t)) @ jnp.asarray(
                self.chi_.coefficients(theta)
            )
        return jnp.asarray(self._eval(self.chi_, theta, t))

    def initial(self, theta):
        return jnp.asarray(self._eval(self.x0, theta)), jnp.asarray(self._eval(self.P0, theta))

    def linear_chi(self):
        if isinstance(self.chi_, LinearChi):
            return self.chi_.regressors, self.chi_.coefficients
        if self.chi_ is None or isinstance(self.chi_, jax.Array):
            const = self.chi_

            def regressors(theta, t):
                H, _ = self.observation(theta, t)
                if const is None:
                    return jnp.zeros((H.shape[0], 0), H.dtype)
                return const[:, None]

            def coefficients(theta):
                return jnp.ones((0 if const is None else 1,))

            return regressors, coefficients
        return None


def _check_psd(P: np.ndarray, name: str):
    if P.ndim != 2 or P.shape[0] != P.shape[1]:
        raise ValueError(f"{name} must be square, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError(f"{name} must be finite")
    scale = max(float(np.max(np.abs(P))), np.finfo(P.dtype).tiny)
    if np.max(np.abs(P - P.T)) > 1e-10 * scale:
        raise ValueError(f"{name} must be symmetric")
    if P.size and float(np.min(np.linalg.eigvalsh(P))) < -1e-10 * scale:
        raise ValueError(f"{name} must be positive semi-definite")


# --------------------------------------------------------------------------------------------
# Components (scalar measurement, m = 1)


def _zeros(*shape):
    return jnp.zeros(shape)


class _Scalar(AbstractModel):
    """Shared pieces of the scalar-output components."""

    def chi(self, theta, t):
        return jnp.zeros((1,))

    def linear_chi(self):
        return (lambda theta, t: jnp.zeros((1, 0))), (lambda theta: jnp.zeros((0,)))


class _OneState(_Scalar):
    def observation(self, theta, t):
        return jnp.ones((1, 1)), _zeros(1, 0)


class RandomConstant(_OneState):
    """A random constant (bias): x_i = x_{i−1}, x_0 ~ N(mean, sigma²); y picks it up."""

    sigma: Any
    mean: Any
    _domains = {"sigma": ">= 0"}

    def __init__(self, sigma, mean=0.0):
        self.sigma = _number(sigma, "sigma", nonnegative=True)
        self.mean = _number(mean, "mean")

    def transition(self, theta, t, dt):
        return jnp.ones((1, 1)), _zeros(1, 0)

    def initial(self, theta):
        s = _resolve(self.sigma, theta)
        return jnp.reshape(_resolve(self.mean, theta), (1,)) * jnp.ones(1), jnp.reshape(
            s**2, (1, 1)
        )


class RandomWalk(_OneState):
    """Wiener process: x_i = x_{i−1} + sigma w_i (sigma is the per-sample increment SD).

    Starts at 0 unless `initial_sigma` (SD of x_0) is given.
    """

    sigma: Any
    initial_sigma: Any
    _domains = {"sigma": ">= 0", "initial_sigma": ">= 0"}

    def __init__(self, sigma, initial_sigma=0.0):
        self.sigma = _number(sigma, "sigma", nonnegative=True)
        self.initial_sigma = _number(initial_sigma, "initial_sigma", nonnegative=True)

    def transition(self, theta, t, dt):
        return jnp.ones((1, 1)), jnp.reshape(_resolve(self.sigma, theta), (1, 1))

    def initial(self, theta):
        s0 = _resolve(self.initial_sigma, theta)
        return jnp.zeros(1), jnp.reshape(s0**2, (1, 1))


class GaussMarkov(_OneState):
    """First-order Gauss–Markov process, stationary SD `sigma`, correlation time `tau`.

    Exact discretisation for the actual step: Φ = exp(−Δt/τ), Γ = σ √(1 − Φ²); x_0 ~ N(0, σ²).
    """

    sigma: Any
    tau: Any
    _domains = {"sigma": ">= 0", "tau": "> 0"}

    def __init__(self, sigma, tau):
        self.sigma = _number(sigma, "sigma", nonnegative=True)
        self.tau = _number(tau, "tau", positive=True)

    def transition(self, theta, t, dt):
        s, tau = _resolve(self.sigma, theta), _resolve(self.tau, theta)
        phi = jnp.exp(-dt / tau)
        # -expm1(-2dt/tau) = 1 - phi² without cancellation for dt << tau
        return jnp.reshape(phi, (1, 1)), jnp.reshape(
            s * jnp.sqrt(-jnp.expm1(-2 * dt / tau)), (1, 1)
        )

    def initial(self, theta):
        s = _resolve(self.sigma, theta)
        return jnp.zeros(1), jnp.reshape(s**2, (1, 1))


def flicker_weights(taus) -> np.ndarray:
    """Stationary variances per unit B² of the Gauss–Markov terms of `Flicker`: Δ_k/π, Δ_k the
    log-τ width each τ_k stands for (half the gaps to its neighbours; the end terms the full
    gap to their one neighbour), so Σ_k over the band approximates a 1/f rate spectrum."""
    lt = np.log(np.asarray(taus, dtype=float))
    gaps = np.diff(lt)
    width = np.empty(lt.shape)
    width[0], width[-1] = gaps[0], gaps[-1]
    width[1:-1] = 0.5 * (gaps[1:] + gaps[:-1])
    return width / math.pi


class Flicker(_Scalar):
    """Flicker (1/f, bias-instability) rate noise over a band, as a fixed sum of Gauss–Markov
    processes with correlation times `taus` (log-spaced; one amplitude).

    Term k has stationary variance B² Δ_k/π (`flicker_weights`), which makes the rate
    spectrum ≈ B²/(2π f) (two-sided, as in IEEE Std 952) between 1/(2π τ_max) and
    1/(2π τ_min), and the Allan deviation flat at ≈ B √(2 ln 2/π) ≈ 0.664 B for τ between a
    few τ_min and τ_max/3 (the usual reading of bias instability B from the floor of an Allan
    plot). Spacing of one term per decade keeps the floor's ripple near 1 %. State: one GM per
    τ_k (exact discretisation), x_0 stationary.
    """

    amplitude: Any
    taus: tuple = eqx.field(static=True)
    _domains = {"amplitude": ">= 0"}

    def __init__(self, amplitude, taus: Sequence[float]):
        self.amplitude = _number(amplitude, "amplitude", nonnegative=True)
        t = tuple(float(x) for x in np.asarray(taus, dtype=float).ravel())
        if len(t) < 2 or not all(math.isfinite(x) and x > 0 for x in t):
            raise ValueError(f"Flicker taus must be >= 2 finite positive times, got {taus!r}")
        if any(b <= a for a, b in zip(t, t[1:], strict=False)):
            raise ValueError(f"Flicker taus must be strictly increasing, got {taus!r}")
        self.taus = t

    def _sd(self, theta):
        w = jnp.asarray(np.sqrt(flicker_weights(self.taus)))
        return _resolve(self.amplitude, theta) * w

    def transition(self, theta, t, dt):
        tau = jnp.asarray(self.taus)
        phi = jnp.exp(-dt / tau)
        g = self._sd(theta) * jnp.sqrt(-jnp.expm1(-2 * dt / tau))
        return jnp.diag(phi), jnp.diag(g)

    def observation(self, theta, t):
        return jnp.ones((1, len(self.taus))), _zeros(1, 0)

    def initial(self, theta):
        return jnp.zeros(len(self.taus)), jnp.diag(self._sd(theta) ** 2)


class _NoState(_Scalar):
    def transition(self, theta, t, dt):
        return _zeros(0, 0), _zeros(0, 0)

    def initial(self, theta):
        return _zeros(0), _zeros(0, 0)


class WhiteNoise(_NoState):
    """White measurement noise of SD `sigma`: contributes Ψ = [[sigma]]."""

    sigma: Any
    _domains = {"sigma": ">= 0"}

    def __init__(self, sigma):
        self.sigma = _number(sigma, "sigma", nonnegative=True)

    def observation(self, theta, t):
        return _zeros(1, 0), jnp.reshape(_resolve(self.sigma, theta), (1, 1))


class Harmonic(_NoState):
    """A known harmonic signal χ(t) = amplitude · cos(omega · t + phase) (radians, rad/s).

    Linear in the regressors [cos ωt, −sin ωt] with coefficients [A cos φ, A sin φ], so a grid
    over the phase (and amplitude) takes the regression fast path.
    """

    amplitude: Any
    omega: Any
    phase: Any

    def __init__(self, amplitude, omega, phase=0.0):
        self.amplitude = _number(amplitude, "amplitude")
        self.omega = _number(omega, "omega")
        self.phase = _number(phase, "phase")

    def observation(self, theta, t):
        return _zeros(1, 0), _zeros(1, 0)

    def chi(self, theta, t):
        A, w, p = (_resolve(v, theta) for v in (self.amplitude, self.omega, self.phase))
        return jnp.reshape(A * jnp.cos(w * t + p), (1,))

    def linear_chi(self):
        def regressors(theta, t):
            w = _resolve(self.omega, theta)
            return jnp.stack([jnp.cos(w * t), -jnp.sin(w * t)])[None, :]

        def coefficients(theta):
            A, p = _resolve(self.amplitude, theta), _resolve(self.phase, theta)
            return jnp.stack([A * jnp.cos(p), A * jnp.sin(p)])

        return regressors, coefficients


class Polynomial(_NoState):
    """A known polynomial trend χ(t) = Σ_k c_k t^k (coefficients may be Params)."""

    coefficients: tuple

    def __init__(self, coefficients: Sequence):
        if len(coefficients) == 0:
            raise ValueError("coefficients must not be empty")
        self.coefficients = tuple(
            _number(c, f"coefficients[{k}]") for k, c in enumerate(coefficients)
        )

    def observation(self, theta, t):
        return _zeros(1, 0), _zeros(1, 0)

    def chi(self, theta, t):
        B, g = self.linear_chi()
        return B(theta, t) @ g(theta)

    def linear_chi(self):
        k = len(self.coefficients)

        def regressors(theta, t):
            return (jnp.asarray(t) ** jnp.arange(k))[None, :].astype(jnp.result_type(t, float))

        def coefficients(theta):
            return jnp.stack([jnp.asarray(_resolve(c, theta)) for c in self.coefficients])

        return regressors, coefficients


# --------------------------------------------------------------------------------------------
# Composition


def _block_diag(mats):
    """Block-diagonal matrix, built by concatenation (fuses better than scattered updates)."""
    dtype = jnp.result_type(*mats) if mats else jnp.result_type(float)
    cols = [a.shape[1] for a in mats]
    rows = []
    for i, a in enumerate(mats):
        if a.shape[0] == 0:
            continue
        parts = [
            a.astype(dtype) if j == i else jnp.zeros((a.shape[0], c), dtype)
            for j, c in enumerate(cols)
        ]
        rows.append(jnp.concatenate(parts, 1))
    if not rows:
        return jnp.zeros((0, sum(cols)), dtype)
    return jnp.concatenate(rows, 0)


class Sum(AbstractModel):
    """Sum of components: block-diagonal state (in argument order), stacked noises, summed χ.

    y = Σ_c (H_c x_c + χ_c + Ψ_c v_c); all components must share the measurement dimension m.
    """

    components: tuple

    def __init__(self, *components):
        flat = []
        for c in components:
            if not isinstance(c, AbstractModel):
                raise ValueError(f"Sum takes models, got {type(c).__name__}")
            flat.extend(c.components if isinstance(c, Sum) else [c])
        if not flat:
            raise ValueError("Sum needs at least one component")
        self.components = tuple(flat)

    def transition(self, theta, t, dt):
        parts = [c.transition(theta, t, dt) for c in self.components]
        return _block_diag([p[0] for p in parts]), _block_diag([p[1] for p in parts])

    def observation(self, theta, t):
        parts = [c.observation(theta, t) for c in self.components]
        ms = {p[0].shape[0] for p in parts}
        if len(ms) != 1:
            raise ValueError(f"components of a Sum must share the measurement dim, got {ms}")
        return jnp.concatenate([p[0] for p in parts], 1), jnp.concatenate([p[1] for p in parts], 1)

    def chi(self, theta, t):
        return sum(c.chi(theta, t) for c in self.components)

    def initial(self, theta):
        parts = [c.initial(theta) for c in self.components]
        return jnp.concatenate([p[0] for p in parts]), _block_diag([p[1] for p in parts])

    def param_domains(self):
        out: dict[str, list[tuple[str, str]]] = {}
        for c in self.components:
            for name, entries in c.param_domains().items():
                out.setdefault(name, []).extend(entries)
        return out

    def linear_chi(self):
        parts = [c.linear_chi() for c in self.components]
        if any(p is None for p in parts):
            return None

        def regressors(theta, t):
            return jnp.concatenate([B(theta, t) for B, _ in parts], 1)

        def coefficients(theta):
            return jnp.concatenate([g(theta) for _, g in parts])

        return regressors, coefficients
