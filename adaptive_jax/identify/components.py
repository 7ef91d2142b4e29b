"""Error components of a static sensor's record, and structures built from them.

One `ErrorComponent` per component: its grid parameters, its shaping filter (`_models`), its
per-sample spectral density, its exact Allan variance and its usual units. A structure is a
tuple of components (`Structure`), parsed once from its display form ``"WN+B+GM+RW"``; a new
component is one new class registered in `COMPONENT_TYPES`.

Per-sample quantities refer to the rate f the bank runs at. Spectral densities S(ω) are per
sample (variance = (1/2π)∫S dω over ω ∈ [−π, π]); Allan variances at m samples (τ = m/f).
"""

from __future__ import annotations

import math

import numpy as np

from .._models import (
    Flicker as FlickerModel,
)
from .._models import (
    GaussMarkov as GaussMarkovModel,
)
from .._models import (
    Param,
    RandomConstant,
    flicker_weights,
)
from .._models import RandomWalk as RandomWalkModel
from .._models import WhiteNoise as WhiteNoiseModel
from .units import DEG_S_TO_DEG_H, arw_from_sigma, rrw_from_sigma


def gm_avar(sigma, tau, rate_hz, m):
    """Exact Allan variance of a sampled stationary GM (AR(1)) process at m samples."""
    phi = math.exp(-1.0 / (rate_hz * tau))
    out = np.empty(m.shape)
    for i, mi in enumerate(m):
        mi = int(mi)
        if mi <= 2000:  # direct sum over the autocovariance (no cancellation)
            k = np.arange(1, 2 * mi)
            a = np.where(k <= mi, 2 * mi - 3 * k, -(2 * mi - k)).astype(float)
            r = phi**k
            out[i] = (2 * mi + 2 * np.sum(a * r)) / (2.0 * mi * mi)
        else:
            om = -math.expm1(-1.0 / (rate_hz * tau))  # 1 − φ
            pm = -math.expm1(-mi / (rate_hz * tau))  # 1 − φ^m
            var_mean = (mi * (1 + phi) / om - 2 * phi * pm / om**2) / mi**2
            cov = phi * pm**2 / om**2 / mi**2
            out[i] = var_mean - cov
    return sigma**2 * out


def gm_spectrum(sigma, tau, rate_hz, om, xp=np):
    """Per-sample spectral density of a sampled GM: σ²(1 − φ²)/(1 − 2φ cos ω + φ²), φ =
    exp(−1/(f τ)). Works with numpy or jax.numpy (`xp`) and broadcasts its arguments."""
    phi = xp.exp(-1.0 / (rate_hz * tau))
    return sigma * sigma * (1 - phi * phi) / (1 - 2 * phi * xp.cos(om) + phi * phi)


class ErrorComponent:
    """One error component. Subclasses set `code` (the structure-string name), `params` (its
    grid parameters, in order), `order` (its place in the shaping filter's state: bias, random
    walk, GMs, flicker, white), and implement `model`, `spectrum`, `avar` and `units`.

    `context` of `model`, `spectrum` and `avar`: `bias_sigma` (the bias prior's SD) and
    `flicker_taus` (the FL terms' correlation times, s), where a component needs them."""

    code: str = ""
    params: tuple = ()
    order: int = 0
    label: str = ""

    def model(self, bias_sigma: float = 1.0, flicker_taus=None):
        """The component's shaping filter, grid parameters as `Param`s."""
        raise NotImplementedError

    def spectrum(self, theta, rate_hz: float, om, xp=np, flicker_taus=None, fl_unit=None):
        """Per-sample spectral density at angular frequencies `om` (rad per sample) for the
        parameters in `theta` (arrays broadcast against `om`); None for a component with no
        spectrum at ω ≠ 0 (the bias)."""
        raise NotImplementedError

    def avar(self, theta, rate_hz: float, m, flicker_taus=None):
        """Exact Allan variance at m samples (float array) of the sampled process."""
        raise NotImplementedError

    def units(self, name: str, value: float, rate_hz: float) -> tuple:
        """(name, value) of one of its per-sample parameters in the usual units."""
        raise NotImplementedError

    def __repr__(self):
        return type(self).__name__ + "()"

    def __eq__(self, other):
        return type(self) is type(other) and self.params == other.params

    def __hash__(self):
        return hash((type(self).__name__, self.params))


class WhiteNoise(ErrorComponent):
    """``WN`` white rate noise (angle random walk), per-sample SD σ_wn; ARW N = σ/√f
    [deg/√s] = 60 σ/√f [deg/√h]; S = σ², AVAR σ²/m."""

    code, params, order, label = "WN", ("sigma_wn",), 4, "WN"

    def model(self, bias_sigma=1.0, flicker_taus=None):
        return WhiteNoiseModel(Param("sigma_wn"))

    def spectrum(self, theta, rate_hz, om, xp=np, flicker_taus=None, fl_unit=None):
        return theta["sigma_wn"] ** 2 + 0.0 * om

    def avar(self, theta, rate_hz, m, flicker_taus=None):
        return theta["sigma_wn"] ** 2 / m

    def units(self, name, value, rate_hz):
        return "arw_deg_sqrt_h", float(arw_from_sigma(value, rate_hz))


class Bias(ErrorComponent):
    """``B`` random constant (turn-on bias), diffuse prior N(0, s_b²): no grid parameter, no
    spectrum at ω ≠ 0, no Allan variance."""

    code, params, order, label = "B", (), 0, "B"

    def model(self, bias_sigma=1.0, flicker_taus=None):
        return RandomConstant(bias_sigma)

    def spectrum(self, theta, rate_hz, om, xp=np, flicker_taus=None, fl_unit=None):
        return None

    def avar(self, theta, rate_hz, m, flicker_taus=None):
        return 0.0 * m


class RandomWalk(ErrorComponent):
    """``RW`` Wiener rate (rate random walk), per-sample increment SD σ_rw; RRW K = σ_w √f
    [deg/s/√s] = 216000 σ_w √f [deg/h/√h]; S = σ_w²/(4 sin²(ω/2)), AVAR σ_w²(2m² + 1)/(6m)."""

    code, params, order, label = "RW", ("sigma_rw",), 1, "RW"

    def model(self, bias_sigma=1.0, flicker_taus=None):
        return RandomWalkModel(Param("sigma_rw"))

    def spectrum(self, theta, rate_hz, om, xp=np, flicker_taus=None, fl_unit=None):
        return theta["sigma_rw"] ** 2 / (4 * xp.sin(om / 2) ** 2)

    def avar(self, theta, rate_hz, m, flicker_taus=None):
        return theta["sigma_rw"] ** 2 * (2 * m * m + 1) / (6 * m)

    def units(self, name, value, rate_hz):
        return "rrw_deg_h_sqrt_h", float(rrw_from_sigma(value, rate_hz))


class GaussMarkov(ErrorComponent):
    """``GM`` first-order Gauss–Markov (bias-instability surrogate): stationary SD σ_gm [deg/s]
    (×3600 → deg/h), correlation time τ_gm [s]. `suffix` names a further one ("2": σ_gm2,
    τ_gm2, the second GM of ``2GM``)."""

    code, order = "GM", 2

    def __init__(self, suffix: str = ""):
        self.suffix = suffix
        self.params = ("sigma_gm" + suffix, "tau_gm" + suffix)
        self.label = "GM" + suffix

    def __repr__(self):
        return f"GaussMarkov({self.suffix!r})"

    def model(self, bias_sigma=1.0, flicker_taus=None):
        return GaussMarkovModel(Param(self.params[0]), Param(self.params[1]))

    def spectrum(self, theta, rate_hz, om, xp=np, flicker_taus=None, fl_unit=None):
        s, t = self.params
        return gm_spectrum(theta[s], theta[t], rate_hz, om, xp)

    def avar(self, theta, rate_hz, m, flicker_taus=None):
        s, t = self.params
        return gm_avar(theta[s], theta[t], rate_hz, np.asarray(m, dtype=np.int64))

    def units(self, name, value, rate_hz):
        if name.startswith("tau_gm"):
            return name + "_s", float(value)
        return name + "_deg_h", float(value) * DEG_S_TO_DEG_H


class Flicker(ErrorComponent):
    """``FL`` flicker (1/f) rate noise, bias instability B [deg/s] (×3600 → deg/h): a fixed
    sum of GM terms (correlation times `flicker_taus`, `flicker_band`) with stationary
    variances B² Δ/π (`flicker_weights`)."""

    code, params, order, label = "FL", ("b_fl",), 3, "FL"

    @staticmethod
    def _taus(flicker_taus):
        if not flicker_taus:
            raise ValueError("a structure with FL needs its flicker_taus (see flicker_band)")
        return tuple(flicker_taus)

    def model(self, bias_sigma=1.0, flicker_taus=None):
        return FlickerModel(Param("b_fl"), self._taus(flicker_taus))

    def unit_spectrum(self, rate_hz, om, flicker_taus, xp=np):
        """The spectrum per unit B² (the sum of the GM terms' at weights Δ/π)."""
        taus = self._taus(flicker_taus)
        return sum(
            gm_spectrum(math.sqrt(w), t, rate_hz, om, xp)
            for w, t in zip(flicker_weights(taus), taus, strict=True)
        )

    def spectrum(self, theta, rate_hz, om, xp=np, flicker_taus=None, fl_unit=None):
        unit = fl_unit if fl_unit is not None else self.unit_spectrum(rate_hz, om, flicker_taus, xp)
        return theta["b_fl"] ** 2 * unit

    def avar(self, theta, rate_hz, m, flicker_taus=None):
        taus = self._taus(flicker_taus)
        mm = np.asarray(m, dtype=np.int64)
        return sum(
            gm_avar(theta["b_fl"] * math.sqrt(w), t, rate_hz, mm)
            for w, t in zip(flicker_weights(taus), taus, strict=True)
        )

    def units(self, name, value, rate_hz):
        return "bias_instability_deg_h", float(value) * DEG_S_TO_DEG_H


# code in a structure string -> the components it stands for ("2GM": two GMs)
COMPONENT_TYPES = {
    "WN": (WhiteNoise(),),
    "B": (Bias(),),
    "RW": (RandomWalk(),),
    "GM": (GaussMarkov(),),
    "2GM": (GaussMarkov(), GaussMarkov("2")),
    "FL": (Flicker(),),
}
COMPONENTS = tuple(COMPONENT_TYPES)


class Structure(tuple):
    """A candidate error structure: a tuple of `ErrorComponent`s with its display name (the
    '+'-joined codes as given, e.g. "WN+B+2GM"). `parse_structure` builds it."""

    name: str
    codes: tuple

    def __new__(cls, name: str, codes: tuple, components: tuple):
        self = super().__new__(cls, components)
        self.name, self.codes = name, codes
        return self

    def __getnewargs__(self):
        return (self.name, self.codes, tuple(self))

    def __str__(self):
        return self.name

    def has(self, kind: type) -> bool:
        """Whether one of its components is a `kind` (an `ErrorComponent` subclass)."""
        return any(isinstance(c, kind) for c in self)

    @property
    def params(self) -> tuple:
        """Grid parameter names, in order: WN, RW, GM(s), FL (`structure_params`)."""
        by_place = sorted(self, key=lambda c: (_PARAM_PLACE[type(c)], c.params))
        return tuple(p for c in by_place for p in c.params)

    @property
    def gm_count(self) -> int:
        return sum(isinstance(c, GaussMarkov) for c in self)


_PARAM_PLACE = {WhiteNoise: 0, Bias: 0, RandomWalk: 1, GaussMarkov: 2, Flicker: 3}


def parse_structure(structure) -> Structure:
    """A structure from its display form ("WN+B+GM+RW"; case and spaces are free), or the
    `Structure` itself. `ValueError` naming the structure for an unknown or repeated
    component, or GM together with 2GM."""
    if isinstance(structure, Structure):
        return structure
    if not isinstance(structure, str):
        raise ValueError(f"a structure is a string such as 'WN+B+GM', got {structure!r}")
    parts = tuple(p.strip().upper() for p in structure.split("+") if p.strip())
    bad = [p for p in parts if p not in COMPONENT_TYPES]
    if bad or not parts:
        raise ValueError(
            f"unknown component(s) {bad} in structure {structure!r}; components are "
            f"{list(COMPONENTS)} joined by '+'"
        )
    if len(set(parts)) != len(parts):
        raise ValueError(f"structure {structure!r} repeats a component")
    if "GM" in parts and "2GM" in parts:
        raise ValueError("use '2GM' alone for two Gauss-Markov terms")
    comps = tuple(c for p in parts for c in COMPONENT_TYPES[p])
    return Structure(structure, parts, comps)


def structure_params(structure) -> tuple:
    """Grid parameter names of a structure, in order."""
    return parse_structure(structure).params


def error_model(
    structure, bias_sigma: float = 1.0, quantisation_sd: float = 0.0, flicker_taus=None
):
    """The shaping filter of a structure. State order: bias, random walk, GM(s), flicker terms
    (`flicker_taus`, s: needed with FL)."""
    st = parse_structure(structure)
    parts = [
        c.model(bias_sigma, flicker_taus) for c in sorted(st, key=lambda c: (c.order, c.params))
    ]
    if quantisation_sd > 0:
        parts.append(WhiteNoiseModel(quantisation_sd))
    model = parts[0]
    for p in parts[1:]:
        model = model + p
    return model


def component_of(param: str) -> ErrorComponent | None:
    """The component that owns a grid parameter name (None: none does)."""
    for comps in COMPONENT_TYPES.values():
        for c in comps:
            if param in c.params:
                return c
    return None


def components_in(names) -> tuple:
    """The components whose grid parameters all appear in `names` (a θ dict's keys), in
    parameter order (WN, RW, GM, GM2, FL)."""
    names = set(names)
    out = [c for comps in COMPONENT_TYPES.values() for c in comps if c.params]
    out = [c for c in dict.fromkeys(out) if all(p in names for p in c.params)]
    return tuple(sorted(out, key=lambda c: (_PARAM_PLACE[type(c)], c.params)))


def to_physical(theta: dict, rate_hz: float) -> dict:
    """Per-sample parameters at `rate_hz` → the usual units (keys gain their unit suffix;
    names no component owns pass through)."""
    out = {}
    for k, v in theta.items():
        c = component_of(k)
        if c is None:
            out[k] = float(v)
        else:
            name, val = c.units(k, v, rate_hz)
            out[name] = val
    return out
