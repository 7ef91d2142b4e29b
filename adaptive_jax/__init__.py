"""adaptive_jax: Bayesian adaptive estimation with a batched, differentiable JAX Kalman bank."""

from ._filter import FilterResult as FilterResult
from ._filter import kalman_filter as kalman_filter
from ._filter import simulate as simulate
from ._models import AbstractModel as AbstractModel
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

__version__ = "0.1.0"
