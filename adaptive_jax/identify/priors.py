"""The continuous priors a candidate grid stands for, and the soft pruning's factor."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._grid import Hypothesis, outer_cell_edges
from .components import components_in


class LookalikeDensity(eqx.Module):
    """The soft pruning as a continuous prior factor (`grid_prior(h, lookalike)`): θ → log of
    the factor by which a structure's log-uniform prior density is lowered where its spectrum
    lies within `kl_min` nats (Whittle, binned Fourier frequencies) of a member of a nested
    smaller family, and raised elsewhere, so that the look-alike region holds `mass` of the
    prior, as the look-alike nodes do on the grid, and the density stays normalised. The
    region's edge is smoothed over `width` nats of divergence, s(θ) = logistic((kl_min −
    min KL)/width), so the optimiser of the refined posterior sees a slope, not a cliff: the
    log factor is rest + s (look − rest), log-linear in s so that the edge stays at `kl_min`
    (a factor linear in s would keep e^rest far into the region, to about kl_min −
    width·(rest − look)). The two levels are the grid's (`lookalike_density`): look − rest =
    log(mass / A) − log((1 − mass) / (1 − A)), A the region's share of the log-uniform
    prior, and rest normalises the density."""

    families: tuple  # arrays (F, B): binned spectra of the nested families' members
    om: jnp.ndarray  # (B,) binned angular frequencies (rad per sample)
    wts: jnp.ndarray  # (B,) Fourier frequencies per bin
    fl_unit: jnp.ndarray | None  # (B,) FL's spectrum per unit B², when the structure has FL
    log_look: jnp.ndarray  # log factor deep inside the look-alike region
    log_rest: jnp.ndarray  # log factor far from it
    q_var: float = eqx.field(static=True)
    rate_hz: float = eqx.field(static=True)
    kl_min: float = eqx.field(static=True)
    width: float = eqx.field(static=True, default=1.0)
    family_wlogp: tuple | None = None  # per family (F,): Σ_b w_b log p_b of its members

    def spectrum(self, theta):
        """(B,) per-sample spectral density of the structure at θ (jnp: differentiable): the
        components' whose parameters θ holds, + the fixed white `q_var`."""
        om = self.om
        s = jnp.full(om.shape, self.q_var)
        for c in components_in(theta):
            s = s + c.spectrum(theta, self.rate_hz, om, jnp, fl_unit=self.fl_unit)
        return s

    def min_kl(self, theta):
        """min over the nested families' members p of KL(p ‖ structure at θ), nats: Σ_b w_b
        (p_b/q_b − 1 − log p_b + log q_b) as p·(w/q) − Σw − Σ_b w_b log p_b + Σ_b w_b log q_b,
        a matrix-vector product with the members' log sums precomputed (`family_wlogp`)."""
        q = self.spectrum(theta)
        wq = self.wts / q
        c = jnp.sum(self.wts * jnp.log(q)) - jnp.sum(self.wts)
        wlogp = self.family_wlogp
        if wlogp is None:
            wlogp = tuple(jnp.log(f) @ self.wts for f in self.families)
        out = jnp.inf
        for fam, lp in zip(self.families, wlogp, strict=True):
            out = jnp.minimum(out, jnp.min(fam @ wq - lp) + c)
        return out

    def share_of(self, min_kl):
        """s in [0, 1] at a divergence `min_kl`: how far inside the region (smoothed edge)."""
        return jax.nn.sigmoid((self.kl_min - min_kl) / self.width)

    def share(self, theta):
        """s(θ) in [0, 1]: how far θ is inside the look-alike region (smoothed edge)."""
        return self.share_of(self.min_kl(theta))

    def __call__(self, theta):
        return self.log_rest + self.share(theta) * (self.log_look - self.log_rest)


@eqx.filter_jit
def _draw_statistics(base, dens, th):
    """At the prior draws θ: inside the support, min KL to the families, the region's share.
    One compiled program (op-by-op evaluation compiled some 70 small programs per density)."""
    mk = jax.lax.map(dens.min_kl, th, batch_size=512)
    return jnp.isfinite(jax.vmap(base)(th)), mk, dens.share_of(mk)


def lookalike_density(
    h: Hypothesis, mass: float, families, om, wts, q_var, rate_hz, kl_min, fl_unit=None,
    n_draws: int = 32768, seed: int = 0,
) -> LookalikeDensity:  # fmt: skip
    """The `LookalikeDensity` of candidate `h`, its look-alikes (of the nested `families`'
    binned spectra) holding `mass` of its prior. The expectations under `grid_prior(h)` that
    set its two levels are taken over about `n_draws` draws of that prior, stratified: as many
    in each node's cell (cells of equal prior mass tiling the support), seeded, so the
    density is reproducible."""
    if not 0 < mass < 1:
        raise ValueError(f"need 0 < mass < 1, got {mass}")
    dens = LookalikeDensity(
        families=tuple(jnp.asarray(f) for f in families),
        om=jnp.asarray(om),
        wts=jnp.asarray(wts),
        fl_unit=None if fl_unit is None else jnp.asarray(fl_unit),
        log_look=jnp.asarray(0.0),
        log_rest=jnp.asarray(0.0),
        q_var=float(q_var),
        rate_hz=float(rate_hz),
        kl_min=float(kl_min),
        family_wlogp=tuple(jnp.asarray(np.log(np.asarray(f)) @ np.asarray(wts)) for f in families),
    )
    base = grid_prior(h)
    rng = np.random.default_rng(seed)
    nodes = {k: np.log(np.asarray(v, dtype=float)) for k, v in h.nodes().items()}
    reps = max(1, -(-n_draws // h.num_nodes))
    # stratified: `reps` points in every node's cell. Each parameter is uniform in log θ on
    # [lo, hi] (σ_gm's depending on its τ) cut in equal cells with the nodes at their middles:
    # a node's relative position in its cell is jittered, then mapped onto [lo, hi] at the
    # point's own (jittered) τ, so the strata tile the support with equal prior mass.
    U, order = {}, sorted(nodes, key=lambda k: base.tau_of[k] is not None)
    for k in order:
        v = np.repeat(nodes[k], reps)
        tk = base.tau_of[k]
        if tk is None:
            lo, hi = float(base.lo[k]), float(base.hi[k])
            lo0, hi0 = lo, hi
        else:
            lt = np.asarray(base.log_tau[k])
            lo0 = np.interp(np.repeat(nodes[tk], reps), lt, np.asarray(base.lo[k]))
            hi0 = np.interp(np.repeat(nodes[tk], reps), lt, np.asarray(base.hi[k]))
            lo = np.interp(U[tk], lt, np.asarray(base.lo[k]))
            hi = np.interp(U[tk], lt, np.asarray(base.hi[k]))
        one = np.unique(nodes[k] if tk is None else nodes[k][nodes[tk] == nodes[tk][0]])
        cells = one.size  # equal cells, one per node, tile [lo, hi]
        pos = (v - lo0) / (hi0 - lo0) + (rng.uniform(size=v.size) - 0.5) / cells
        U[k] = lo + pos * (hi - lo)
    th = {k: jnp.asarray(np.exp(U[k])) for k in nodes}
    # the points are draws of the prior itself: equal weights (0 where one falls outside the
    # support). For 2GM the cells tile its τ pairs' cells (τ₂ ≥ 3.5 τ₁), not the whole
    # τ₂ > τ₁ support: pairs closer than that are a single GM's look-alikes, of ~0 factor.
    inside, mk, s = (np.asarray(v) for v in _draw_statistics(base, dens, th))
    w = inside.astype(float)
    w = w / np.sum(w)
    a = float(np.sum(w * (mk < dens.kl_min)))
    if not 0 < a < 1:
        raise ValueError(f"{h.name}: the look-alike region holds {a:g} of the prior")
    d = math.log(mass / a) - math.log1p(-mass) + math.log1p(-a)  # look − rest
    rest = -math.log(float(np.sum(w * np.exp(s * d))))  # E[factor] = 1
    return eqx.tree_at(
        lambda x: (x.log_look, x.log_rest),
        dens,
        (jnp.asarray(rest + d), jnp.asarray(rest)),
    )


class GridPrior(eqx.Module):
    """The continuous prior a candidate grid stands for (`grid_prior`): log-uniform on every
    parameter over its nodes' span widened by half a node step at each end, the GM σ span
    depending on its τ (the per-τ σ nodes' span, interpolated linearly in log τ), and τ₂ > τ₁
    for 2GM. θ → log pdf in θ (−∞ outside the support). The look-alike masses of the soft
    pruning are not in it: it is the structure's prior for its parameters once it is the one
    decided, where the posterior lies on its main nodes."""

    lo: dict  # name -> log lower edge (scalar, or per τ node)
    hi: dict
    log_tau: dict  # name -> log τ nodes its edges refer to (σ_gm*), else a dummy
    tau_of: dict = eqx.field(static=True)  # name -> its τ parameter's name, or None
    ordered: tuple = eqx.field(static=True)  # (τ₁, τ₂) name pairs with τ₂ > τ₁
    lookalike: LookalikeDensity | None = None  # the soft pruning's factor, when asked

    def _log_uniform(self, theta):
        """(log pdf of the log-uniform part, inside the support)."""
        out = jnp.zeros(())
        inside = jnp.asarray(True)
        for k in self.lo:
            x = jnp.log(theta[k])
            lo, hi = self.lo[k], self.hi[k]
            if self.tau_of[k] is not None:
                lt = jnp.log(theta[self.tau_of[k]])
                lo = jnp.interp(lt, self.log_tau[k], lo)
                hi = jnp.interp(lt, self.log_tau[k], hi)
            inside = inside & (x >= lo) & (x <= hi)
            out = out - x - jnp.log(hi - lo)
        for a, b in self.ordered:
            inside = inside & (theta[b] > theta[a])
        return out, inside

    def support(self, theta):
        """Whether θ lies in the support (without the look-alike factor's cost)."""
        return self._log_uniform(theta)[1]

    def __call__(self, theta):
        out, inside = self._log_uniform(theta)
        if self.lookalike is not None:
            out = out + self.lookalike(theta)
        return jnp.where(inside, out, -jnp.inf)


def _log_span(values) -> tuple:
    """log of the outer cell edges of log-spaced nodes (`refine`'s cells; ±5 % for one node)."""
    xs = np.unique(np.asarray(values, dtype=float))
    lo, hi = outer_cell_edges(xs) if xs.size > 1 else (xs[0] / 1.05, xs[0] * 1.05)
    return math.log(lo), math.log(hi)


def grid_prior(h: Hypothesis, lookalike: LookalikeDensity | None = None) -> GridPrior:
    """The `GridPrior` of a candidate hypothesis (from its node list); with `lookalike` (from
    `candidate_hypotheses(..., lookalikes=)`) the soft pruning's factor is in it, so that the
    look-alikes of a nested structure hold the same small mass as on the grid."""
    nodes = {k: np.asarray(v, dtype=float) for k, v in h.nodes().items()}
    if any(np.any(v <= 0) for v in nodes.values()):
        raise ValueError(f"{h.name}: grid_prior needs positive parameters")
    lo, hi, log_tau, tau_of = {}, {}, {}, {}
    for k, v in nodes.items():
        tk = "tau_gm" + k[len("sigma_gm") :] if k.startswith("sigma_gm") else None
        if tk is not None and tk in nodes:
            taus = np.unique(nodes[tk])
            e = np.array([_log_span(v[nodes[tk] == t]) for t in taus])
            lo[k], hi[k] = jnp.asarray(e[:, 0]), jnp.asarray(e[:, 1])
            log_tau[k], tau_of[k] = jnp.asarray(np.log(taus)), tk
        else:
            a, b = _log_span(v)
            lo[k], hi[k], log_tau[k], tau_of[k] = jnp.asarray(a), jnp.asarray(b), jnp.zeros(1), None
    ordered = (("tau_gm", "tau_gm2"),) if "tau_gm2" in nodes else ()
    return GridPrior(lo, hi, log_tau, tau_of, ordered, lookalike)
