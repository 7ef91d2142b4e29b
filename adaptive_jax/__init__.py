"""adaptive_jax: Bayesian adaptive estimation with a batched, differentiable JAX Kalman bank.

A bank of Kalman filters, one per node of a grid over the unknown parameters θ of each
hypothesised model, weighted by their likelihoods (Stepanov & Motorin, eqs (4)-(8)): the
posterior of θ, of the model structure and of the state, exact on the grid, under `jit`,
`vmap` and `grad`. The design and the maths are in the repository's docs/ (docs/README.md).

The public API, layer by layer (each layer uses only those listed before it):

models (shaping filters, eqs (2)-(3))
    AbstractModel, LinearGaussian, RandomConstant, RandomWalk, GaussMarkov, Flicker,
    WhiteNoise, Harmonic, Polynomial, Sum (also `a + b`), Param, LinearChi
one filter
    kalman_filter -> FilterResult, simulate
hypotheses and grids (eq. (4))
    Hypothesis, Nodes, CircularNodes, linear_axis, log_axis, circular_axis, dependent_params
the bank (eqs (5)-(8))
    run_bank -> BankResult (`res["name"]` or `res[k]`: one hypothesis), continue_bank, bank_init,
    bank_update, bank_summary -> BankSummary / HypothesisSummary, BankState,
    shared_estimates -> SharedEstimates
refinement (the subpackage `adaptive_jax.refinement`; `refine` here is the function)
    RefineOptions(rule=GaussHermite | Regular, solver=LatticeNewton | optx minimiser,
    fallback=LocalGrid | CoarseGrid | HostGrid); refine -> RefineReport / HypothesisRefinement
    (its RefineStatus),
    refine_schedule (schedule=Doubling() or lengths), run_refined -> RefinedBankResult,
    refine_in_jit -> Refinement / RefinedHypothesis, RefineResult (its codes)
beside the bank
    smooth_bank -> SmoothResult, lag_init, lag_update, lag_smooth, LagState;
    error_covariance -> ErrorAnalysis, with KalmanEstimator, FixedGainEstimator, LSQEstimator,
    LinearEstimator, AbstractLinearEstimator, LinearError, HeadingError,
    AbstractErrorFunction, angle_moments;
    sage_husa, covariance_matching, vb_akf -> AdaptiveKFResult
studies
    monte_carlo -> MonteCarloResult, Metrics, Quantity, load_study, load_runs,
    StudyFolderInUse, init_distributed, use_all_cpu_cores
sensor error identification
    identify_error_model -> Identification, allan_deviation, theoretical_adev,
    candidate_hypotheses, CANDIDATES
results
    Result: the code every result that can fail carries (`res.result == Result.successful`)

Least squares and the Cramér–Rao bounds of the north-finding example are in
`adaptive_jax.baselines`; the example itself (and its Monte Carlo study) in
`adaptive_jax.apps` (`north_finding`, `north_finding_mc`), with the figures (`apps.plotting`)
and the command line, `adaptive-jax` (`python -m adaptive_jax --help`; `apps.cli`).
"""

from ._version import __version__ as __version__

# grouped by layer, in data-flow order
# isort: off

# models: shaping filters as pure-function pytrees (eqs (2)-(3))
from ._models import AbstractModel as AbstractModel
from ._models import Flicker as Flicker
from ._models import GaussMarkov as GaussMarkov
from ._models import Harmonic as Harmonic
from ._models import LinearChi as LinearChi
from ._models import LinearGaussian as LinearGaussian
from ._models import Param as Param
from ._models import Polynomial as Polynomial
from ._models import RandomConstant as RandomConstant
from ._models import RandomWalk as RandomWalk
from ._models import Sum as Sum
from ._models import WhiteNoise as WhiteNoise

# one filter: Kalman recursion and simulation
from ._filter import FilterResult as FilterResult
from ._filter import kalman_filter as kalman_filter
from ._filter import simulate as simulate

# hypotheses and grids (eq. (4))
from ._grid import CircularNodes as CircularNodes
from ._grid import Hypothesis as Hypothesis
from ._grid import Nodes as Nodes
from ._grid import circular_axis as circular_axis
from ._grid import dependent_params as dependent_params
from ._grid import linear_axis as linear_axis
from ._grid import log_axis as log_axis

# the bank (eqs (5)-(8)): batch and streaming
from .bank import BankResult as BankResult
from .bank import BankState as BankState
from .bank import BankSummary as BankSummary
from .bank import HypothesisSummary as HypothesisSummary
from .bank import bank_init as bank_init
from .bank import bank_summary as bank_summary
from .bank import bank_update as bank_update
from .bank import continue_bank as continue_bank
from .bank import run_bank as run_bank
from .bank import SharedEstimates as SharedEstimates
from .bank import shared_estimates as shared_estimates

# Monte Carlo studies
from .montecarlo import Metrics as Metrics
from .montecarlo import MonteCarloResult as MonteCarloResult
from .montecarlo import Quantity as Quantity
from .montecarlo import StudyFolderInUse as StudyFolderInUse
from ._devices import init_distributed as init_distributed
from ._devices import use_all_cpu_cores as use_all_cpu_cores
from .montecarlo import load_runs as load_runs
from .montecarlo import load_study as load_study
from .montecarlo import monte_carlo as monte_carlo

# sensor error identification and Allan deviation
from .identify import CANDIDATES as CANDIDATES

# the identification function (`adaptive_jax.identify` is the subpackage that holds it)
from .identify import identify as identify_error_model  # noqa: F401
from .identify import Identification as Identification
from .identify import allan_deviation as allan_deviation
from .identify import candidate_hypotheses as candidate_hypotheses
from .identify import theoretical_adev as theoretical_adev

# gradient-based grid refinement (docs/refinement.md)
from .refinement import HypothesisRefinement as HypothesisRefinement
from .refinement import RefineReport as RefineReport
from .refinement import refine as refine
from .refinement import refine_schedule as refine_schedule
from .refinement import run_refined as run_refined
from .refinement import RefinedBankResult as RefinedBankResult
from .refinement import RefineOptions as RefineOptions
from .refinement import GaussHermite as GaussHermite
from .refinement import Regular as Regular
from .refinement import LocalGrid as LocalGrid
from .refinement import CoarseGrid as CoarseGrid
from .refinement import HostGrid as HostGrid
from .refinement import Doubling as Doubling
from .refinement import LatticeNewton as LatticeNewton
from .refinement import Refinement as Refinement
from .refinement import RefinedHypothesis as RefinedHypothesis
from .refinement import RefineResult as RefineResult
from .refinement import RefineStatus as RefineStatus
from .refinement import refine_in_jit as refine_in_jit
# isort: on

# isort: off
# the result code shared by every result that can fail
from ._result import Result as Result

# the refine layer's subpackage (`refine` above is its function)
from . import refinement as refinement

# exact error analysis of linear estimators against a truth model (covariance analysis)
from .error_analysis import AbstractErrorFunction as AbstractErrorFunction
from .error_analysis import AbstractLinearEstimator as AbstractLinearEstimator
from .error_analysis import ErrorAnalysis as ErrorAnalysis
from .error_analysis import FixedGainEstimator as FixedGainEstimator
from .error_analysis import HeadingError as HeadingError
from .error_analysis import KalmanEstimator as KalmanEstimator
from .error_analysis import LinearError as LinearError
from .error_analysis import LinearEstimator as LinearEstimator
from .error_analysis import LSQEstimator as LSQEstimator
from .error_analysis import angle_moments as angle_moments
from .error_analysis import error_covariance as error_covariance

# adaptive Kalman filter baselines (noise statistics estimated on line)
from .adaptive_kf import AdaptiveKFResult as AdaptiveKFResult
from .adaptive_kf import covariance_matching as covariance_matching
from .adaptive_kf import sage_husa as sage_husa
from .adaptive_kf import vb_akf as vb_akf

# smoothing: fixed-interval (RTS) over a record, fixed-lag in the streaming API
from .bank import LagState as LagState
from .bank import SmoothResult as SmoothResult
from .bank import lag_init as lag_init
from .bank import lag_smooth as lag_smooth
from .bank import lag_update as lag_update
from .bank import smooth_bank as smooth_bank
# isort: on
