"""Spectra and Whittle divergences: detectability limits and look-alike nodes."""

from __future__ import annotations

import math

import numpy as np

from .components import Flicker, GaussMarkov, RandomWalk, WhiteNoise, components_in


def _fourier_omegas(n: int) -> np.ndarray:
    """Fourier angular frequencies 2πk/n, k = 1 .. ⌊(n−1)/2⌋ (k = 0 is the bias's)."""
    return 2 * np.pi * np.arange(1, max(2, (n + 1) // 2)) / n


def _spectrum(comp: str, params, rate_hz: float, om) -> np.ndarray:
    """Per-sample spectral density (variance = (1/2π)∫S dω) of one component by its code:
    WN and RW take their σ, GM (σ, τ), FL (B, flicker_taus) (`ErrorComponent.spectrum`)."""
    om = np.asarray(om)
    if comp == "WN":
        return WhiteNoise().spectrum({"sigma_wn": params}, rate_hz, om)
    if comp == "RW":
        return RandomWalk().spectrum({"sigma_rw": params}, rate_hz, om)
    if comp == "FL":
        b, taus = params
        return Flicker().spectrum({"b_fl": b}, rate_hz, om, flicker_taus=taus)
    s, tau = params
    return GaussMarkov().spectrum({"sigma_gm": s, "tau_gm": tau}, rate_hz, om)


def whittle_kl(s_true, s_alt) -> float:
    """Expected log-likelihood ratio (nats) of truth vs alternative over a record, Whittle
    approximation: Σ_k (r − 1 − log r), r = S_true/S_alt at the Fourier frequencies."""
    r = np.asarray(s_true) / np.asarray(s_alt)
    return float(np.sum(r - 1 - np.log(r)))


def _kl_bins(n: int, max_bins: int = 400):
    """Fourier frequencies binned in log k (every k up to ~60, then log bins): (ω, weight)."""
    kmax = max(1, (n - 1) // 2)
    ks = np.unique(np.round(np.geomspace(1, kmax, min(kmax, max_bins))).astype(int))
    edges = np.concatenate([[0.5], 0.5 * (ks[1:] + ks[:-1]), [kmax + 0.5]])
    return 2 * np.pi * ks / n, np.diff(edges)


def _family_min_kl(q_spec, p_specs, wts, chunk=2048):
    """min over the rows of p_specs (spectra of a smaller structure's family, truths) of
    KL(p ‖ q) for each row of q_spec (nodes of the bigger structure).

    KL(p ‖ q) = Σ_b w_b (p_b/q_b − 1 − log p_b + log q_b) splits into a matrix product
    (w/q)·p plus per-row and per-member sums, so the M × F divergences cost one matrix
    product and M + F logarithms per bin, not M·F (the terms are O(1) per bin, their sum
    O(10) nats: float64 keeps ~1e-12 of it)."""
    wts = np.asarray(wts, dtype=float)
    p = np.asarray(p_specs, dtype=float)
    lp = np.log(p) @ wts  # (F,)
    tot = float(np.sum(wts))
    out = np.empty(q_spec.shape[0])
    for i in range(0, q_spec.shape[0], chunk):
        q = np.asarray(q_spec[i : i + chunk], dtype=float)
        kl = (wts / q) @ p.T - tot - lp[None, :] + (np.log(q) @ wts)[:, None]
        out[i : i + chunk] = np.min(kl, 1)
    return out


def _min_detectable(spec_of, base, wn_alts, kl_min, lo, hi):
    """Smallest amplitude a in [lo, hi] (bisection in log) with min over the white-noise nodes
    c of KL(base ‖ c² + spec_of(a)) ≥ kl_min (the component cannot hide in the white noise)."""

    def kl(a):
        sa = spec_of(a)
        return min(whittle_kl(base, c * c + sa) for c in wn_alts)

    if kl(hi) < kl_min:
        return hi
    a, b = math.log(lo), math.log(hi)
    for _ in range(40):
        m = 0.5 * (a + b)
        if kl(math.exp(m)) >= kl_min:
            b = m
        else:
            a = m
    return math.exp(b)


def node_spectra(vals: dict, rate_hz: float, om, q_var: float = 0.0, fl_unit=None) -> np.ndarray:
    """(M, F) per-sample spectral densities at angular frequencies `om` of M parameter sets
    (`vals`: {name: (M,)} of grid parameters, per sample at `rate_hz`): the sum of the
    spectra of the components whose parameters are in `vals` (FL's is B² × `fl_unit`) + a
    fixed white `q_var` (quantisation)."""
    m = len(next(iter(vals.values())))
    om = np.asarray(om)
    out = np.full((m, om.size), q_var)
    theta = {k: np.asarray(v, dtype=float)[:, None] for k, v in vals.items()}
    for c in components_in(vals):
        if isinstance(c, Flicker):
            if fl_unit is None:
                raise ValueError("spectra with FL need its unit spectrum (fl_unit)")
            out += c.spectrum(theta, rate_hz, om[None, :], fl_unit=np.asarray(fl_unit)[None, :])
        else:
            out += c.spectrum(theta, rate_hz, om[None, :])
    return out


def lookalike_nodes(node_specs, family_specs, wts, kl_min: float) -> np.ndarray:
    """(M,) bool: the nodes (rows of `node_specs`, binned spectra) within `kl_min` nats
    (Whittle, weights `wts`) of some member of any of the smaller families (`family_specs`,
    arrays of spectra): the bigger structure's look-alikes of a nested smaller one."""
    far = np.ones(node_specs.shape[0], bool)
    for fam in family_specs:
        far &= _family_min_kl(node_specs, fam, wts) >= kl_min
    return ~far


def lookalike_log_prior(look, mass: float) -> np.ndarray:
    """Node log-weights: the `look` nodes share `mass` uniformly, the others 1 − mass
    (normalised: logsumexp = 0). Needs at least one node of each kind."""
    look = np.asarray(look, bool)
    n_look, n_rest = int(look.sum()), int((~look).sum())
    if not (n_look and n_rest and 0 < mass < 1):
        raise ValueError("need look-alike and other nodes and 0 < mass < 1")
    return np.where(look, math.log(mass / n_look), math.log1p(-mass) - math.log(n_rest))
