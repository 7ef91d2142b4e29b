"""Sensor error model identification: which error structure, which parameters (static gyro).

The measurements are the sensor's own errors (a static gyro: rate output minus nothing); each
hypothesis is a candidate error structure built from the shaping-filter components, and the bank
gives the posterior probability of each structure and the posterior of its parameters.

Components and their parameters (per-sample quantities at the rate `f` the bank runs at):

- ``B``   random constant (turn-on bias): `RandomConstant`, diffuse prior N(0, s_b²) with
  s_b = 10 (|mean| + SD) of the record (shared by every structure, so it cancels in the
  probabilities); reported as the posterior mean of its state.
- ``WN``  white rate noise (angle random walk): `WhiteNoise(sigma_wn)`, σ = per-sample SD.
  ARW N = σ/√f  [deg/√s] = 60 σ/√f [deg/√h].
- ``RW``  Wiener rate (rate random walk): `RandomWalk(sigma_rw)`, σ_w = per-sample increment SD.
  RRW K = σ_w √f [deg/s/√s] = 3600·60 σ_w √f [deg/h/√h].
- ``GM``  first-order Gauss–Markov (bias-instability surrogate): `GaussMarkov(sigma_gm, tau_gm)`,
  stationary SD σ_gm [deg/s] (×3600 → deg/h), correlation time τ [s]. ``2GM`` adds a second one
  (`sigma_gm2`, `tau_gm2`, τ₂ > τ₁): two GMs spread over a decade approximate a flicker floor.
- ``FL``  flicker (1/f) rate noise, bias instability B [deg/s] (×3600 → deg/h): `Flicker`, a
  fixed sum of GM terms with one correlation time per decade from `fl_tau_min` (10) samples
  to the record length (`flicker_band`) and stationary variances B² Δ/π; its Allan deviation
  is flat at ≈ 0.664 B from a few τ_min to a third of the record (the usual reading of bias
  instability from the floor of an Allan plot), the floor the ADIS16405 records show.
- ``Q``   quantisation (LSB q): a fixed white component of variance q²/12 per raw sample (valid
  when the noise SD is well above q, checked); with it the grid parameter `sigma_wn` is the
  sensor's own white noise, without it the quantisation is inside `sigma_wn`. For a rate
  output, quantisation is white rate noise: it adds to the τ^-1/2 (ARW) part of the Allan
  deviation, not a τ^-1 term.

Structures are '+'-joined names (``"WN+B+GM+RW"``), parsed once into tuples of
`ErrorComponent`s (`parse_structure`, module `components`: one class per component with its
parameters, model, spectrum, Allan variance and units); `CANDIDATES` is the usual set.

Averaging/decimation by N (block means, `decimate`): the bank then runs at f/N. In physical
units (ARW, RRW, σ_gm, τ) the model is the same; per sample at the new rate (exact discrete
forms of the Allan variance, see `decimated_theta`): σ_wn² → σ_wn²/N − σ_w²(N²−1)/(6N)
(the block means smooth the walk's within-block part: a negative white term), σ_w → σ_w √N,
GM σ and τ and FL's B unchanged
(the block mean of a GM process is a GM process with the same τ up to O(N dt/τ), so candidate
τ grids start at ≥ 20 samples of the decimated rate), quantisation variance q²/(12N).
`choose_decimation` reads N from a long record's Allan variance (the CLI's default): the
largest N that keeps its white-noise region and puts the lowest GM τ node at that region's end.

Grid extents of `candidate_hypotheses` (n samples at rate f, record T = n/f, σ̂ the white-noise
SD read from the Allan variance at 1 and 2 samples). Nested structures (WN+B inside all,
RW inside GM+RW, GM inside 2GM) make the evidence for a smaller true structure converge only to
1/(1 + f), f the prior mass of the bigger structure's nodes that the record cannot tell from
it; so every amplitude grid starts at the record's *detectability limit*: the smallest
amplitude whose spectrum is `kl_min` (10) nats from the white noise alone, the white noise
free to take any of its nodes (Whittle divergence Σ_k (r − 1 − log r), r the spectral ratio,
over the record's Fourier frequencies 2πk/n, k ≥ 1 — k = 0 is the bias's). 10 nats keeps the
lowest node's likelihood ratio below e⁻³ in ≥ 95 % of records (its log-ratio SD ≈ √(2·KL)).

- σ_wn: σ̂ · exp(±w), w = max(4/√n, 0.02), `n_wn` (7) log-spaced nodes;
- σ_w (RW): from the detectability limit up ×`rw_span` (40), `n_rw` (17) log-spaced nodes,
  ×1.26 apart (at 1 Hz, n = 10⁴: RW's Allan deviation at T/3 is then ≈ 10× the white noise's
  there). With 9 nodes (×1.6) the grid, not the record, set σ_w's posterior SD: a simulated
  RW truth's σ_w errors were 1.2× their computed SDs; with 17 they match them;
- GM: τ ∈ [20/f, T/50] (a GM with τ < 20 samples is white to the bank; τ > T/50 puts the
  spectrum's knee below the 8th Fourier frequency, where a GM and a random walk look alike),
  log-spaced at ≤ ×2 (`n_tau` default); per τ node σ_gm from its detectability limit up
  ×`gm_span` (6), `n_ratio` (5) nodes, ×1.57 apart (explicit node list: uniform prior =
  log-uniform);
- FL: B from its detectability limit up ×`fl_span` (30), `n_fl` (12) log-spaced nodes;
- 2GM: τ₁ < τ₂ pairs from the same τ nodes with τ₂/τ₁ ≥ `tau2_min_ratio` (3.5), each GM's σ
  on the same per-τ σ nodes as GM (`n_ratio2` = 3), so a single-GM truth on a GM node has no
  closer 2GM node than its own detectability limit.

Look-alikes and soft pruning. The GM+RW, 2GM and FL+RW nodes within `kl_min` nats of the
nested WN+B+RW / WN+B+GM / WN+B+FL families (the bigger structure's look-alikes of a smaller
one; for GM+RW the RW or GM family, for 2GM the GM one, for FL+RW the RW or FL one) make a
smaller true structure saturate at 1/(1 + f) (uniform priors: GM+RW at 10⁴ samples has 2693
look-alikes of 2975 nodes, 2GM 175 of 189). By default they stay in the grid but share,
together, a small prior mass of their hypothesis — `lookalike_mass_gmrw`, `lookalike_mass_2gm`,
`lookalike_mass_flrw`, 0.001 each — the other nodes the rest; so f shrinks in proportion to that
mass, while a record whose likelihood favours a look-alike by more than log(1/mass-ratio) nats
still reaches it. `GridSpec(prune=True)` leaves them out (hard pruning). The masses are set by
the simulated nested truths (RW, GM, FL). With 3 σ_gm nodes per τ (×2.45 apart) the GM+RW mass
was a trade-off: the ADIS16405 record imu1-z fitted GM+RW only on look-alike nodes (at
τ = 20 s its GM, 30 deg/h, fell between a look-alike node at 19 deg/h and a detectable one at
47 deg/h, too strong), so it needed a mass of 0.01, at which the simulated RW truth passed 0.99
in 91 % of runs, not 95 %. With 5 nodes the detectable node at 30 deg/h fits it (GM+RW
decided at masses 0.001, 0.005 and 0.01; P = 0.995 on the default grid), and the trade-off is
gone.
`benchmarks/README.md` has the measurements.

Parameters off the grid. The parameters of the decided structure (of the most probable one when
none is decided) come from its refined, continuous posterior (`refine_parameters`):
`adaptive_jax.refine` finds the mode and Laplace covariance of p(θ | record) under the
`grid_prior` (log-uniform over the grid's extents), lays Gauss–Hermite nodes over that region
and the bank, re-run on them, gives the posterior mean and SD. Where the likelihood is narrower
than a node cell (a GM's σ and τ, and a walk beside a GM, at 10⁴ samples) the grid's posterior
sits on the nearest node and its SD is the grid's, not the record's: with simulated truths
halfway between nodes the errors were 1.3–2.3× the grid's SDs. Where the posterior presses
against the edge of the grid's extents (a τ at the bottom of its range, real records'
posteriors), there is no Laplace region inside them: the posterior is then followed on a local
midpoint grid cut to the extents (the `HostGrid()` fallback, status "truncated").
`identify(..., refine=False)` reports the grid's.

Evidences off the grid. A coarse grid underestimates a structure's evidence where its
posterior is narrower than a cell: by 3 nats for GM+RW and 9 for 2GM (five parameters) on the
ADIS16405 record imu4-z, whose grid evidences leave it undecided, a single GM most probable,
whose Allan deviation misses the record's floor. `refined_log_evidence` takes each close
candidate's evidence on its refined nodes instead, under `grid_prior` with the soft pruning
carried over as a continuous factor (`LookalikeDensity`: the prior lowered where the spectrum
is within `kl_min` of the nested family, so that region holds the same 0.001 of the prior as
the look-alike nodes do). Without that factor the bigger structures' look-alike regions keep
their full prior mass and take the nested truths: on 10 simulated records each, the GM truth
was decided in 0 (2GM took up to 0.58) and the RW truth in 0 (GM+RW), against 10 and 10 with
it. `identify(evidence="auto")` (the default) keeps the grid's decision where it has one, and
refines the evidences of an undecided record: the grid decides most records at a fraction of
the cost, and its decisions stand, so the simulated identification rates measured on the
grid's probabilities are what "auto" gives, or less than it (an undecided run may be decided
by the refined evidences). `evidence="refined"` refines every record. Where none is decided,
the identified model (`model_adev`) is the posterior's model average, Σ_h P_h AVAR_h: where a
single GM and GM+RW share the probability, the most probable one alone is a coin toss.

Flicker. WN+B+FL and WN+B+FL+RW (`FLICKER`) are built on request (`structures`,
``--hypotheses``), not by default. With WN+B+FL in the set 7 of the 18 ADIS16405 records are
called flicker (the floor the data README describes), but the simulated GM truth falls from
100 % to 72 % of runs above 0.99 at 10⁴ s (a weak GM and a weak flicker share the band where
either shows above the white noise), and the FL truth itself reaches 91 %. With WN+B+FL+RW too
(measured on the 3-node σ_gm grid), it and WN+B+GM+RW cannot be told apart on 10⁴ samples when
the random walk is strong (the walk hides the flicker's long-τ part, where FL and a GM differ):
FL+RW and GM+RW truths 34 % and 51 %. `benchmarks/README.md` has the measurements.

With these limits a grid sized for a record of T is sized for T: at a fraction of the record
the lowest nodes are not yet detectable and the nesting shows again (the study reports
probability vs time). Records shorter than 40 samples have no τ range (GM, 2GM left out).
A structure whose grid cannot be built (record too short for its τ range) is left out, with a
note. Node priors are uniform on these (log-)grids, structures equally probable a priori.

Modules (each imports only those above it): `units`, `components`, `records`, `spec`,
`allan`, `decimation`, `files`, `spectra`, `priors`, `grids`, `evidence`, `result`, `core`
(`identify`). Its figure and the `adaptive-jax identify` command live with the applications
(`adaptive_jax.apps.identify_figure`, `adaptive_jax.apps.identify_cli`).
"""

from .allan import _gm_avar as _gm_avar
from .allan import allan_deviation as allan_deviation
from .allan import default_taus as default_taus
from .allan import theoretical_adev as theoretical_adev
from .components import COMPONENT_TYPES as COMPONENT_TYPES
from .components import COMPONENTS as COMPONENTS
from .components import Bias as Bias
from .components import ErrorComponent as ErrorComponent
from .components import Flicker as Flicker
from .components import GaussMarkov as GaussMarkov
from .components import RandomWalk as RandomWalk
from .components import Structure as Structure
from .components import WhiteNoise as WhiteNoise
from .components import component_of as component_of
from .components import components_in as components_in
from .components import error_model as error_model
from .components import gm_avar as gm_avar
from .components import gm_spectrum as gm_spectrum
from .components import parse_structure as parse_structure
from .components import structure_params as structure_params
from .components import to_physical as to_physical
from .core import even_chunks as even_chunks
from .core import identify as identify
from .decimation import DecimationChoice as DecimationChoice
from .decimation import choose_decimation as choose_decimation
from .evidence import ParameterRefinement as ParameterRefinement
from .evidence import refine_parameters as refine_parameters
from .evidence import refined_log_evidence as refined_log_evidence
from .files import data_folder as data_folder
from .files import load_record as load_record
from .grids import CANDIDATES as CANDIDATES
from .grids import FLICKER as FLICKER
from .grids import candidate_hypotheses as candidate_hypotheses
from .grids import flicker_band as flicker_band
from .grids import white_sd_estimate as white_sd_estimate
from .priors import GridPrior as GridPrior
from .priors import LookalikeDensity as LookalikeDensity
from .priors import grid_prior as grid_prior
from .priors import lookalike_density as lookalike_density
from .records import as_real_record as as_real_record
from .records import check_quantisation as check_quantisation
from .records import check_rate as check_rate
from .records import decimate as decimate
from .result import Identification as Identification
from .result import final_decision as final_decision
from .result import flicker_taus_of as flicker_taus_of
from .result import model_adev as model_adev
from .result import raw_theta as raw_theta
from .spec import GridSpec as GridSpec
from .spectra import _family_min_kl as _family_min_kl
from .spectra import _fourier_omegas as _fourier_omegas
from .spectra import _kl_bins as _kl_bins
from .spectra import _min_detectable as _min_detectable
from .spectra import _spectrum as _spectrum
from .spectra import lookalike_log_prior as lookalike_log_prior
from .spectra import lookalike_nodes as lookalike_nodes
from .spectra import node_spectra as node_spectra
from .spectra import whittle_kl as whittle_kl
from .units import DEG_S_TO_DEG_H as DEG_S_TO_DEG_H
from .units import SQRT_S_PER_SQRT_H as SQRT_S_PER_SQRT_H
from .units import arw_from_sigma as arw_from_sigma
from .units import decimated_theta as decimated_theta
from .units import quantisation_variance as quantisation_variance
from .units import rrw_from_sigma as rrw_from_sigma
from .units import sigma_from_arw as sigma_from_arw
from .units import sigma_from_rrw as sigma_from_rrw
