"""Extents of the candidate grids (`GridSpec`)."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass
class GridSpec:
    """Extents of the candidate grids (see the module docstring). The amplitude grids start at
    the record's detectability limit: the smallest amplitude whose spectrum is `kl_min` nats
    (Whittle divergence over the record's Fourier frequencies) away from white noise alone.
    GM+RW / 2GM look-alikes of the nested structures get `lookalike_mass_*` of their
    hypothesis's prior (soft pruning), or are left out with `prune=True`."""

    n_wn: int = 7
    wn_halfwidth: float | None = None  # log half-width; default max(4/√n, 0.02)
    n_rw: int = 17
    n_tau: int | None = None  # GM τ nodes; default: spacing ≤ ×2 over tau_range
    tau_range: tuple = (20.0, 0.02)  # (samples, fraction of the record)
    n_ratio: int = 5  # GM σ nodes per τ
    n_ratio2: int = 3  # σ nodes per GM of 2GM
    kl_min: float = 10.0  # detectability limit, nats over the record
    rw_span: float = 40.0  # σ_w upper / lower end
    gm_span: float = 6.0  # σ_gm upper / lower end (per τ)
    tau2_min_ratio: float = 3.5  # 2GM: τ₂ / τ₁ at least this
    # look-alikes: the GM+RW / 2GM nodes within kl_min nats of the WN+B+RW or WN+B+GM family.
    # Soft pruning (default): the look-alikes of a hypothesis hold, together, this prior mass
    # of it (GM+RW / 2GM), the other nodes the rest. None or 0: uniform priors. `prune=True`:
    # leave them out (hard pruning). Why these values: the module docstring.
    lookalike_mass_gmrw: float | None = 1e-3
    lookalike_mass_2gm: float | None = 1e-3
    prune: bool = False
    # flicker (FL): terms from fl_tau_min samples to the record length, fl_per_decade per
    # decade; its amplitude B from the detectability limit up ×fl_span, n_fl log-spaced nodes
    fl_tau_min: float = 10.0
    fl_per_decade: float = 1.0
    n_fl: int = 12
    fl_span: float = 30.0
    # FL+RW nodes within kl_min of WN+B+RW or WN+B+FL share this mass of FL+RW (as above)
    lookalike_mass_flrw: float | None = 1e-3
