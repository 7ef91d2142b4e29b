"""The suite compiles the cheap way (tests/conftest.py: XLA:CPU's classic fusion emitters at
the lowest backend optimisation level). Users run XLA's defaults: the same programs compiled
with them give the same numbers — the bank's fast path and its per-node reference path, and the
traced refinement."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import adaptive_jax as aj
from adaptive_jax.apps import north_finding as nf
from adaptive_jax.refinement import result_codes, run_refined

pytestmark = pytest.mark.skipif(
    jax.default_backend() != "cpu", reason="the emitter choice is XLA:CPU's"
)
# XLA's own defaults (DebugOptions): the MLIR fusion emitters, optimisation level 3
DEFAULT = {"xla_cpu_use_fusion_emitters": True, "xla_backend_optimization_level": 3}


def test_suite_compiles_the_cheap_way():
    flags = os.environ.get("XLA_FLAGS", "")
    assert "xla_cpu_use_fusion_emitters" in flags and "xla_backend_optimization_level" in flags


def _both(fn, *args):
    """fn compiled with the suite's emitters and with XLA's default ones, evaluated at args."""
    ours = jax.jit(fn)(*args)
    default = jax.jit(fn, compiler_options=DEFAULT)(*args)
    return jax.device_get(ours), jax.device_get(default)


@pytest.mark.parametrize("structure", ["auto", "general"])
def test_bank_paths_agree_across_emitters(structure):
    cfg = nf.NorthFinding(duration_s=4.0, n_heading=12, n_sigma_w=4, n_markov_sigma=3,
                          n_markov_tau=3)  # fmt: skip
    hyps = cfg.hypotheses_list()
    _, _, ys = nf.simulate_run(cfg, jax.random.PRNGKey(3))
    ts = cfg.times()

    def fn(y):
        r = aj.run_bank(hyps, y, ts, save_every=cfg.save_stride, structure=structure)
        return r.log_evidence, r.probabilities, r.theta_mean[0]["K"], r.theta_sd[0]["K"]

    ours, default = _both(fn, ys)
    for a, b in zip(ours, default, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_traced_refinement_agrees_across_emitters():
    # one refined parameter (the smallest refinement program: the solver, the local-grid
    # fallback and the refined bank are all in it)
    model = aj.RandomConstant(1.0) + aj.WhiteNoise(aj.Param("sigma"))
    h = aj.Hypothesis(model, {"sigma": np.geomspace(0.05, 5.0, 9)}, name="WN")
    ts = jnp.arange(1.0, 301.0)
    _, y = aj.simulate(model, {"sigma": 0.7}, jax.random.PRNGKey(0), ts)

    def fn(y):
        rr = run_refined([h], y, ts, save_every=len(ts))
        o, r = rr.refinement[0], rr.bank
        return o.result._value, o.map_u, r.log_evidence[-1], r.theta_mean[0]["sigma"][-1]

    ours, default = _both(fn, y[:, 0])
    assert int(ours[0]) == int(default[0]) == result_codes()["successful"]
    for a, b in zip(ours[1:], default[1:], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)
