"""Transitional: the bank now lives in the `adaptive_jax.bank` subpackage.

Only the refine layer's imports still come through here (the private names it used before the
bank gave them public ones); they move to `adaptive_jax.bank` (`make_plans`, `record_dtype`,
`BankResult`, `run_bank`) and then this module goes.
"""

from .bank import BankResult as BankResult
from .bank import make_plans as _make_plans
from .bank import record_dtype as _record_dtype
from .bank import run_bank as run_bank

__all__ = ["BankResult", "_make_plans", "_record_dtype", "run_bank"]
