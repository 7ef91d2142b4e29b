"""Test configuration: float64 everywhere (tests that need float32 use explicit float32 arrays)."""

import jax

jax.config.update("jax_enable_x64", True)
