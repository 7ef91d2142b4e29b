"""The filter bank: hypotheses × θ-nodes, log-sum-exp weights, eqs (5)-(8), decisions.

Modules, in the order of the data flow:

- `plans`: the static plan of each hypothesis (covariance and mean axes, `Structure`,
  `BankPath`) and its numbers in the (Mc, Mm) node layout;
- `step`: one time step per kernel (one covariance half for both), node log-likelihoods;
- `summary`: per-hypothesis posteriors at one step (eqs (7)-(8));
- `stream`: the bank state, `bank_init` / `bank_update` / `bank_summary`, floor and decision;
- `run`: `run_bank` / `continue_bank` over a record, `BankResult`;
- `estimates`: the most probable hypothesis' estimates and the model average;
- `smooth`: fixed-interval and fixed-lag smoothing on the bank's own steps.
"""

from .estimates import SharedEstimates as SharedEstimates
from .estimates import shared_estimates as shared_estimates
from .plans import BankPath as BankPath
from .plans import NodeArrays as NodeArrays
from .plans import Plan as Plan
from .plans import Structure as Structure
from .plans import make_plans as make_plans
from .plans import to_grid_order as to_grid_order
from .run import BankResult as BankResult
from .run import continue_bank as continue_bank
from .run import record_dtype as record_dtype
from .run import run_bank as run_bank
from .run import saved_indices as saved_indices
from .smooth import LagState as LagState
from .smooth import SmoothResult as SmoothResult
from .smooth import lag_init as lag_init
from .smooth import lag_smooth as lag_smooth
from .smooth import lag_update as lag_update
from .smooth import smooth_bank as smooth_bank
from .step import cov_matrices as cov_matrices
from .step import node_loglik as node_loglik
from .step import step_one as step_one
from .stream import BankState as BankState
from .stream import BankSummary as BankSummary
from .stream import bank_init as bank_init
from .stream import bank_summary as bank_summary
from .stream import bank_update as bank_update
from .summary import HypothesisSummary as HypothesisSummary
