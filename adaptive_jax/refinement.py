"""Gradient-based grid refinement: the public module (docs/refinement.md).

`adaptive_jax.refine` is the function (the one most callers want), so the module of the same
name cannot be reached as an attribute of the package; its public names are here, under a
name that hides nothing: `adaptive_jax.refinement.run_refined`,
`adaptive_jax.refinement.refine_in_jit`, ... The implementation lives in a private module of
the refine layer.
"""

from .refine import HypothesisRefinement as HypothesisRefinement
from .refine import LatticeNewton as LatticeNewton
from .refine import RefinedHypothesis as RefinedHypothesis
from .refine import Refinement as Refinement
from .refine import RefineReport as RefineReport
from .refine import RefineResult as RefineResult

# the same public names as the implementation module, which keeps the list
from .refine import __all__ as __all__
from .refine import refine as refine
from .refine import refine_in_jit as refine_in_jit
from .refine import refine_schedule as refine_schedule
from .refine import result_codes as result_codes
from .refine import result_name as result_name
from .refine import run_refined as run_refined
