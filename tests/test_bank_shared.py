"""Runs that share their missing-data pattern (`observed=`), and float32 over long records.

With `observed` given, the bank's covariance side and the regressor columns' recursions do not
depend on the data, so a vmapped batch computes them once: checked on the traced program (no
batched covariance in the scan carry) and for equality with the per-run path, whose results
are checked against independent loop filters in test_bank.py. The float32 tests run records
long enough (2e4 steps) that uncompensated accumulation drifts by nats.
"""

from __future__ import annotations

import dataclasses
import functools

import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
import pytest

import adaptive_jax as aj
from adaptive_jax.baselines import running_lsq

P = aj.Param
DT, OMEGA, AMP, SV = 0.01, 0.6283185307179586, 0.0021, 0.002


def hypotheses(nK=6, nS=2):
    sig = aj.Harmonic(AMP, OMEGA, P("K")) + aj.RandomConstant(0.03)
    return [
        aj.Hypothesis(
            sig + aj.RandomWalk(P("sw")) + aj.WhiteNoise(SV),
            {"K": aj.circular_axis(nK), "sw": aj.log_axis(3e-5, 3e-4, nS)},
            name="wiener",
        ),
        aj.Hypothesis(
            sig + aj.GaussMarkov(P("ms"), 1.0) + aj.WhiteNoise(SV),
            {"K": aj.circular_axis(nK), "ms": aj.log_axis(1e-3, 1e-2, nS)},
            name="markov",
        ),
    ]


def records(T, R, seed=0):
    rng = np.random.default_rng(seed)
    ts = DT * np.arange(1, T + 1)
    K = rng.uniform(-np.pi, np.pi, (R, 1))
    drift = np.cumsum(1e-4 * rng.normal(size=(R, T)), 1)
    ys = AMP * np.cos(OMEGA * ts + K) + 0.01 + drift + SV * rng.normal(size=(R, T))
    return ys, ts


T_SHORT, R = 120, 3


@functools.cache
def batched(structure, observed):
    """jit(vmap(run_bank)) over records, `observed` as given (an unbatched closure)."""
    _, ts = records(T_SHORT, R)
    obs = observed if observed is None or observed is True else jnp.asarray(observed)

    hyps = hypotheses()[:1]

    def one(y):
        res = aj.run_bank(hyps, y, ts, save_every=60, structure=structure, observed=obs)
        return res.log_evidence, res.theta_mean[0]["K"], res.x_mean[0], res.probabilities

    return jax.jit(jax.vmap(one)), one


def scan_carry_shapes(fn, *args):
    """Shapes of every scan carry in the traced program (nested jaxprs included)."""
    shapes = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "scan":
                nc, ncarry = eqn.params["num_consts"], eqn.params["num_carry"]
                shapes.extend(v.aval.shape for v in eqn.invars[nc : nc + ncarry])
        for sub in jex.core.subjaxprs(jaxpr):
            walk(sub)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return shapes


@pytest.mark.parametrize("structure", ["auto", "shared", "general"])
def test_complete_records_share_the_covariance_side_and_equal_the_per_run_path(structure):
    ys, _ = records(T_SHORT, R)
    f_shared, one = batched(structure, True)
    f_each, _ = batched(structure, None)
    got, want = f_shared(ys), f_each(ys)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    # the covariance P (2, 2, Mc) of the Wiener hypothesis is carried once for the batch
    Mc = 2 if structure != "general" else 12
    shared = scan_carry_shapes(jax.vmap(one), ys)
    assert (2, 2, Mc) in shared and (R, 2, 2, Mc) not in shared
    _, one_each = batched(structure, None)
    assert (R, 2, 2, Mc) in scan_carry_shapes(jax.vmap(one_each), ys)


def test_shared_mask_with_gaps_equals_nan_gaps():
    ys, _ = records(T_SHORT, R, seed=1)
    mask = np.ones((T_SHORT, 1), bool)
    mask[40:90] = False
    mask[100] = False
    f_mask, _ = batched("auto", tuple(map(tuple, mask)))  # hashable for the cache
    gaps = np.where(mask[:, 0], ys, np.nan)
    got = f_mask(ys)  # values outside the mask are ignored
    want = batched("auto", None)[0](gaps)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_nan_in_data_declared_complete_is_an_error():
    ys, ts = records(T_SHORT, 1)
    ys = ys[0].copy()
    ys[17] = np.nan
    with pytest.raises(eqx.EquinoxRuntimeError, match="observed"):
        aj.run_bank(hypotheses()[:1], ys, ts, save_every=60, observed=True)
    mask = np.ones(T_SHORT, bool)
    mask[17] = False  # declared missing: allowed, and equal to the NaN-derived pattern
    a = aj.run_bank(hypotheses()[:1], ys, ts, save_every=60, observed=jnp.asarray(mask))
    b = aj.run_bank(hypotheses()[:1], ys, ts, save_every=60)
    np.testing.assert_allclose(a.log_evidence, b.log_evidence, rtol=1e-12)
    with pytest.raises(ValueError, match="observed"):
        aj.run_bank(hypotheses()[:1], ys, ts, observed=jnp.ones(5, bool))


# --------------------------------------------------------------------------------------------
# float32 over 1e4 steps: one test per bank path (regression, shared, general)

T_LONG = 10000


@functools.cache
def long_runs(structure):
    ys, ts = records(T_LONG, 1, seed=2)
    hyps = hypotheses(nK=4, nS=2)
    hyps = hyps if structure == "auto" else hyps[:1]  # (compile time)
    out = {}
    for dt in (np.float64, np.float32):
        r = aj.run_bank(
            hyps, ys[0].astype(dt), ts.astype(dt), save_every=T_LONG, structure=structure,
            observed=True,
        )  # fmt: skip
        out[dt] = r
    return out


@pytest.mark.parametrize("structure", ["auto", "shared", "general"])
def test_float32_log_evidence_holds_over_long_records(structure):
    out = long_runs(structure)
    r32, r64 = out[np.float32], out[np.float64]
    assert r32.log_evidence.dtype == jnp.float32
    z32 = np.asarray(r32.log_evidence, float)
    z64 = np.asarray(r64.log_evidence)
    # |log Z| reaches 5e4 here; one float32 ulp of it is 0.004 nats. Measured over these 1e4
    # steps: uncompensated sums drift by 13 nats on the regression path and 0.11 on the
    # shared and general paths (their running scale); compensated ones by 0.003-0.01.
    tol = 0.25 if structure == "auto" else 0.03
    assert np.max(np.abs(z32 - z64)) < tol
    if structure == "auto":  # two hypotheses: their difference and the decision
        d32, d64 = z32[:, 0] - z32[:, 1], z64[:, 0] - z64[:, 1]
        assert np.max(np.abs(d32 - d64)) < 0.25
        np.testing.assert_allclose(r32.probabilities, r64.probabilities, atol=1e-3)
        assert int(r32.decision) == int(r64.decision)


# --------------------------------------------------------------------------------------------
# LSQ: Gram sums shared by a batch, values at requested steps


def test_running_lsq_shared_gram_and_steps_equal_the_full_path():
    ys, ts = records(3000, R, seed=3)
    at = jnp.asarray([2999, 120, 999, 437])  # any order
    full = jax.vmap(lambda y: running_lsq(y, ts, OMEGA, trend=True))(ys)
    part = jax.jit(jax.vmap(lambda y: running_lsq(y, ts, OMEGA, trend=True, observed=True, at=at)))(
        ys
    )
    for name in ("heading", "heading_sd", "amplitude", "coefficients", "residual_sd"):
        a, b = getattr(part, name), getattr(full, name)
        np.testing.assert_allclose(a, b[:, np.asarray(at)], rtol=1e-9, atol=1e-13, err_msg=name)
    with pytest.raises(eqx.EquinoxRuntimeError, match="observed"):
        running_lsq(jnp.asarray(ys[0]).at[5].set(jnp.nan), ts, OMEGA, observed=True)


def test_running_lsq_steps_float32():
    ys, ts = records(30000, 1, seed=4)
    at = jnp.arange(999, 30000, 1000)
    r64 = running_lsq(ys[0], ts, OMEGA, trend=True, observed=True, at=at)
    f32 = np.float32
    r32 = running_lsq(
        ys[0].astype(f32), ts.astype(f32), f32(OMEGA), trend=True, observed=True, at=at
    )
    assert r32.heading.dtype == jnp.float32
    np.testing.assert_allclose(r32.heading, r64.heading, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(r32.heading_sd, r64.heading_sd, rtol=1e-2)


# --------------------------------------------------------------------------------------------
# The north-finding study's run function: the baselines only when asked for


def test_north_finding_run_fn_outputs_match_its_metrics():
    # the default study only (traced, not compiled); `--baselines` runs in test_montecarlo
    baselines = False
    from adaptive_jax.apps import north_finding as nf
    from adaptive_jax.apps import north_finding_mc as nfm

    cfg = nf.NorthFinding(duration_s=2.0, n_heading=8, n_sigma_w=2, n_markov_sigma=2)
    cfg = dataclasses.replace(cfg, n_markov_tau=2)
    shapes = jax.eval_shape(nfm.run_fn(cfg, baselines=baselines), jax.random.PRNGKey(0))
    q = nfm.metrics(cfg, baselines=baselines).quantities
    fields = {f for v in q.values() for f in (v.error, v.sd)}
    assert fields <= set(shapes)
    extra = {"sage_husa", "cov_matching", "vb_akf", "kf_x0.1", "kf_x10"}
    assert (extra <= set(q)) == baselines
    assert bool(extra & set(q)) == baselines
    assert any(k.startswith("vb_akf") for k in shapes) == baselines
    assert ("baselines" in nfm.settings(cfg, 0, baselines=baselines)) == baselines
