"""adaptive_jax: Bayesian adaptive estimation with a batched, differentiable JAX Kalman bank.

The whole public API, layer by layer (data flows from the top of this list to the bottom).
"""

__version__ = "0.1.0"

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
from ._bank import BankResult as BankResult
from ._bank import BankState as BankState
from ._bank import BankSummary as BankSummary
from ._bank import HypothesisSummary as HypothesisSummary
from ._bank import bank_init as bank_init
from ._bank import bank_summary as bank_summary
from ._bank import bank_update as bank_update
from ._bank import continue_bank as continue_bank
from ._bank import run_bank as run_bank
from ._bank import SharedEstimates as SharedEstimates
from ._bank import shared_estimates as shared_estimates

# Monte Carlo studies
from .montecarlo import Metrics as Metrics
from .montecarlo import MonteCarloResult as MonteCarloResult
from .montecarlo import Quantity as Quantity
from .montecarlo import StudyFolderInUse as StudyFolderInUse
from ._devices import init_distributed as init_distributed
from .montecarlo import load_runs as load_runs
from .montecarlo import load_study as load_study
from .montecarlo import monte_carlo as monte_carlo

# sensor error identification and Allan deviation
from .identify import CANDIDATES as CANDIDATES
from .identify import Identification as Identification
from .identify import allan_deviation as allan_deviation
from .identify import candidate_hypotheses as candidate_hypotheses
from .identify import theoretical_adev as theoretical_adev

# gradient-based grid refinement (docs/refinement.md)
from .refine import HypothesisRefinement as HypothesisRefinement
from .refine import RefineReport as RefineReport
from .refine import refine as refine
from .refine import refine_schedule as refine_schedule
from .refine import run_refined as run_refined
from .refine import Refinement as Refinement
from .refine import RefinedHypothesis as RefinedHypothesis
from .refine import RefineResult as RefineResult
from .refine import refine_in_jit as refine_in_jit
# isort: on

# isort: off
# exact error analysis of linear estimators against a truth model (covariance analysis)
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
from ._smooth import LagState as LagState
from ._smooth import SmoothResult as SmoothResult
from ._smooth import lag_init as lag_init
from ._smooth import lag_smooth as lag_smooth
from ._smooth import lag_update as lag_update
from ._smooth import smooth_bank as smooth_bank
# isort: on
