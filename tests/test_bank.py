"""The filter bank (run_bank, streaming API) against brute-force numpy references.

The references (tests/reference.py) run one independent textbook loop filter per (hypothesis,
node) and do the weights, eq. (7) θ-moments, eq. (8) mixture state moments and hypothesis
probabilities in numpy with log-sum-exp. Compile time dominates, so a few problems are built
lazily (functools.cache) and shared by many tests with the same shapes.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import adaptive_jax as aj

P = aj.Param
RTOL = 1e-9
TWO_PI = 2 * math.pi


def close(actual, desired, rtol=RTOL, rel_atol=1e-12):
    """assert_allclose with an absolute tolerance relative to the scale of `desired`."""
    actual = np.asarray(actual, dtype=float)
    desired = np.asarray(desired, dtype=float)
    scale = float(np.max(np.abs(desired))) if desired.size else 1.0
    np.testing.assert_allclose(actual, desired, rtol=rtol, atol=rel_atol * max(scale, 1.0))


def compare_to_reference(r, R, idx=slice(None), rtol=RTOL):
    """Every output of a BankResult against `ref.bank_reference` at steps idx."""
    close(r.probabilities, R["probabilities"][idx], rtol, 1e-13)
    close(r.log_evidence, R["log_evidence"][idx], rtol)
    for k, Rh in enumerate(R["hyps"]):
        for name in Rh["theta_mean"]:
            close(r.theta_mean[k][name], Rh["theta_mean"][name][idx], rtol, 1e-12)
            close(r.theta_sd[k][name], Rh["theta_sd"][name][idx], rtol, 1e-12)
        close(r.theta_cov[k], Rh["theta_cov"][idx], rtol, 1e-12)
        for name, m in Rh["marginals"].items():
            close(r.marginals[k][name], m[idx], rtol, 1e-13)
        close(r.x_mean[k], Rh["x_mean"][idx], rtol, 1e-10)
        close(r.x_cov[k], Rh["x_cov"][idx], rtol, 1e-10)
        if r.log_weights[k] is not None:
            close(r.log_weights[k], Rh["log_weights"][idx], rtol, 1e-12)


def compare_results(a, b, rtol=RTOL, idx=slice(None)):
    """Two BankResults agree in every output (b optionally at steps idx)."""
    close(a.probabilities, b.probabilities[idx], rtol, 1e-13)
    close(a.log_evidence, b.log_evidence[idx], rtol)
    for k in range(len(a.names)):
        for name in a.theta_mean[k]:
            close(a.theta_mean[k][name], b.theta_mean[k][name][idx], rtol, 1e-12)
            close(a.theta_sd[k][name], b.theta_sd[k][name][idx], rtol, 1e-12)
        close(a.theta_cov[k], b.theta_cov[k][idx], rtol, 1e-12)
        for name in a.marginals[k]:
            close(a.marginals[k][name], b.marginals[k][name][idx], rtol, 1e-13)
        close(a.x_mean[k], b.x_mean[k][idx], rtol, 1e-10)
        close(a.x_cov[k], b.x_cov[k][idx], rtol, 1e-10)
        if a.log_weights[k] is not None:
            close(a.log_weights[k], b.log_weights[k][idx], rtol, 1e-12)


class CompileCounter:
    """Counts XLA backend compilations (jax.monitoring events) inside a `with` block."""

    EVENT = "/jax/core/compile/backend_compile_duration"

    def __init__(self):
        self.count = 0

    def _listen(self, event, duration, **kwargs):
        if event == self.EVENT:
            self.count += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)


# --------------------------------------------------------------------------------------------
# Problem 1: two hypotheses of different structure, circular phase axis, NaN gaps
#   h1 ("rw"): Harmonic(A, ω, K) + RandomConstant + RandomWalk(sw) + WhiteNoise
#   h2 ("gm"): Harmonic(A, ω, K) + RandomConstant + GaussMarkov(s, tau) + WhiteNoise

A_SIG, OMEGA, SD_BIAS, SD_V = 0.2, 0.7, 0.5, 0.4
MAIN_T = 60
MAIN_PRIOR_PROBS = (0.4, 0.6)


def main_axes(shift=0.0):
    return (
        {"K": aj.circular_axis(12, offset=shift), "sw": aj.log_axis(0.02 + shift, 0.2, 3)},
        {
            "K": aj.circular_axis(12, offset=shift),
            "s": aj.log_axis(0.1, 0.5 + shift, 2),
            "tau": aj.log_axis(2.0, 10.0 + shift, 2),
        },
    )


@functools.cache
def main_models():
    harm = aj.Harmonic(A_SIG, OMEGA, P("K"))
    h1 = harm + aj.RandomConstant(SD_BIAS) + aj.RandomWalk(P("sw")) + aj.WhiteNoise(SD_V)
    h2 = harm + aj.RandomConstant(SD_BIAS) + aj.GaussMarkov(P("s"), P("tau")) + aj.WhiteNoise(SD_V)
    return h1, h2


def main_data(seed=1):
    rng = np.random.default_rng(seed)
    ts = 0.5 * np.arange(MAIN_T) + 0.3  # t_1 ≠ 0: no symmetric (ill-defined) circular mean
    ys = (
        A_SIG * np.cos(OMEGA * ts + 2.0)
        + 0.3
        + np.cumsum(0.08 * rng.normal(size=MAIN_T))
        + SD_V * rng.normal(size=MAIN_T)
    )
    ys[10:14] = np.nan
    ys[40] = np.nan
    return ys, ts


def random_log_prior(shape, seed):
    lp = np.random.default_rng(seed).normal(size=shape)
    return lp - ref.logsumexp(lp)


@functools.cache
def main_problem():
    h1, h2 = main_models()
    ax1, ax2 = main_axes()
    lp2 = random_log_prior((12, 2, 2), 7)
    hyps = [aj.Hypothesis(h1, ax1, name="rw"), aj.Hypothesis(h2, ax2, prior=lp2, name="gm")]
    specs = [
        dict(model=h1, nodes=ref.product_nodes(ax1), periods={"K": TWO_PI}, shape=(12, 3)),
        dict(
            model=h2,
            nodes=ref.product_nodes(ax2),
            log_prior=lp2,
            periods={"K": TWO_PI},
            shape=(12, 2, 2),
        ),
    ]
    return hyps, specs


@functools.cache
def main_reference():
    _, specs = main_problem()
    ys, ts = main_data()
    return ref.bank_reference(specs, ys, ts, prior_probs=MAIN_PRIOR_PROBS)


@functools.cache
def run_main(structure):
    hyps, _ = main_problem()
    ys, ts = main_data()
    return aj.run_bank(
        hyps, ys, ts, prior_probs=MAIN_PRIOR_PROBS, structure=structure, save_nodes=True
    )


@pytest.mark.parametrize("structure", ["auto", "shared", "general"])
def test_bank_matches_brute_force_reference(structure):
    r = run_main(structure)
    kinds = tuple(p.kind for p in r.state.plans)
    if structure == "auto":
        assert kinds == ("regression", "regression")
    else:
        assert kinds == ("shared", "shared")
    plans = r.state.plans
    if structure == "general":
        assert [(p.Mc, p.Mm) for p in plans] == [(36, 1), (48, 1)]
    else:  # phase K on the mean side; sw, (s, tau) on the covariance side
        assert [(p.Mc, p.Mm) for p in plans] == [(3, 12), (4, 12)]
    R = main_reference()
    assert r.probabilities.shape == (MAIN_T, 2)
    assert [x.shape for x in r.x_mean] == [(MAIN_T, 2), (MAIN_T, 2)]
    np.testing.assert_array_equal(r.saved_steps, np.arange(MAIN_T))
    compare_to_reference(r, R)
    # the test is not vacuous: both hypotheses alive, the phase posterior neither flat nor a point
    assert 0.2 < float(r.probabilities[-1, 0]) < 0.8
    assert 0.1 < float(r.theta_sd[0]["K"][-1]) < 1.0
    # circular mean and wrapped SD, written out here from the node weights
    w = np.exp(np.asarray(r.log_weights[0][-1]))
    K = ref.product_nodes(main_axes()[0])["K"]
    mean = math.atan2(w @ np.sin(K), w @ np.cos(K))
    dev = (K - mean + math.pi) % TWO_PI - math.pi
    close(r.theta_mean[0]["K"][-1], mean)
    close(r.theta_sd[0]["K"][-1], math.sqrt(w @ dev**2))
    by_name = r["gm"]
    close(by_name["probability"], r.probabilities[:, 1])
    close(by_name["x_cov"], r.x_cov[1])
    with pytest.raises(KeyError, match="nope"):
        r["nope"]


@pytest.mark.parametrize("fast", ["auto", "shared"])
def test_fast_paths_equal_general_path(fast):
    compare_results(run_main(fast), run_main("general"))


def test_all_nan_record_gives_the_prior():
    h1, h2 = main_models()
    ax1, ax2 = main_axes()
    lp1, lp2 = random_log_prior((12, 3), 3), random_log_prior((12, 2, 2), 4)
    hyps = [aj.Hypothesis(h1, ax1, lp1, name="rw"), aj.Hypothesis(h2, ax2, lp2, name="gm")]
    _, ts = main_data()
    ys = np.full(MAIN_T, np.nan)
    r = aj.run_bank(hyps, ys, ts, prior_probs=MAIN_PRIOR_PROBS, save_nodes=True)
    close(r.probabilities, np.broadcast_to(MAIN_PRIOR_PROBS, (MAIN_T, 2)), 1e-12, 1e-15)
    np.testing.assert_allclose(r.log_evidence, 0.0, atol=1e-12)  # prior normalised to ~eps
    assert int(r.decision) == -1 and int(r.decision_step) == -1
    for k, (ax, lp) in enumerate([(ax1, lp1), (ax2, lp2)]):
        nodes = ref.product_nodes(ax)
        means, sds, cov = ref.posterior_moments(np.exp(lp.reshape(-1)), nodes, {"K": TWO_PI})
        for name in nodes:
            close(r.theta_mean[k][name], np.full(MAIN_T, means[name]), 1e-12, 1e-13)
            close(r.theta_sd[k][name], np.full(MAIN_T, sds[name]), 1e-12, 1e-13)
        close(r.theta_cov[k], np.broadcast_to(cov, (MAIN_T,) + cov.shape), 1e-12, 1e-13)
        close(r.log_weights[k], np.broadcast_to(lp.reshape(-1), (MAIN_T, lp.size)), 1e-12)
        assert np.all(np.isfinite(r.x_cov[k]))
    specs = [
        dict(model=h1, nodes=ref.product_nodes(ax1), log_prior=lp1, periods={"K": TWO_PI}),
        dict(model=h2, nodes=ref.product_nodes(ax2), log_prior=lp2, periods={"K": TWO_PI}),
    ]
    compare_to_reference(r, ref.bank_reference(specs, ys, ts, prior_probs=MAIN_PRIOR_PROBS))


def test_new_grid_and_data_do_not_recompile():
    run_main("auto")  # compiled for these shapes
    hyps_shapes, _ = main_problem()
    h1, h2 = main_models()
    ax1, ax2 = main_axes(shift=0.05)
    lp2 = random_log_prior((12, 2, 2), 11)
    hyps = [aj.Hypothesis(h1, ax1, name="rw"), aj.Hypothesis(h2, ax2, prior=lp2, name="gm")]
    ys, ts = main_data(seed=5)
    with CompileCounter() as counter:
        r = aj.run_bank(hyps, ys, ts + 0.1, prior_probs=(0.5, 0.5), save_nodes=True)
        jax.block_until_ready(r.probabilities)
    assert counter.count == 0
    assert not np.allclose(r.probabilities, run_main("auto").probabilities)
    with CompileCounter() as counter:  # the counter does see compilations
        jax.jit(lambda x: x * 1.2345 + 0.5)(np.ones(3))
    assert counter.count == 1


# --------------------------------------------------------------------------------------------
# One node: the bank is one Kalman filter


def test_one_node_bank_equals_kalman_filter():
    h1, _ = main_models()
    ys, ts = main_data()
    theta = {"K": 1.3, "sw": 0.05}
    log_pdf = -0.7
    hyp = aj.Hypothesis(h1, {"K": [1.3], "sw": [0.05]}, prior=lambda th: log_pdf)
    r = aj.run_bank([hyp], ys, ts)
    assert r.state.plans[0].kind == "regression"  # mean = xd − X g, log L from running sums
    f = aj.kalman_filter(h1, theta, ys, ts)
    close(r.log_evidence[-1, 0], f.log_likelihood + log_pdf)
    close(r.x_mean[0], f.means, RTOL, 1e-10)
    close(r.x_cov[0], f.covariances, RTOL, 1e-10)
    np.testing.assert_array_equal(r.probabilities, 1.0)
    close(r.theta_mean[0]["K"], np.full(MAIN_T, 1.3))
    np.testing.assert_array_equal(r.theta_sd[0]["sw"], 0.0)
    e, S = np.asarray(f.innovations)[:, 0], np.asarray(f.innovation_covariances)[:, 0, 0]
    terms = np.where(np.isnan(ys), 0.0, -0.5 * (e**2 / S + np.log(S) + math.log(2 * math.pi)))
    close(r.log_evidence[:, 0], np.cumsum(terms) + log_pdf)  # the evidence at every step


# --------------------------------------------------------------------------------------------
# A model whose automatic choice is "shared": the frequency is a grid parameter, so the
# regressors [cos ωt, −sin ωt] depend on the grid and the regression path does not apply.


@functools.cache
def omega_problem():
    model = aj.Harmonic(A_SIG * 3, P("w"), P("K")) + aj.RandomConstant(SD_BIAS)
    model = model + aj.WhiteNoise(SD_V)
    axes = {"w": aj.linear_axis(0.6, 0.8, 3), "K": aj.circular_axis(5)}
    return aj.Hypothesis(model, axes, name="omega")


def test_auto_picks_shared_when_regressors_depend_on_grid():
    hyp = omega_problem()
    ys, ts = main_data()
    r = aj.run_bank([hyp], ys, ts, save_nodes=True)
    plan = r.state.plans[0]
    assert plan.kind == "shared" and (plan.Mc, plan.Mm) == (1, 15)
    g = aj.run_bank([hyp], ys, ts, save_nodes=True, structure="general")
    assert (g.state.plans[0].Mc, g.state.plans[0].Mm) == (15, 1)
    compare_results(r, g)  # (the general path itself is checked against the reference above)


# --------------------------------------------------------------------------------------------
# Problem 2 (streaming, chunks, save_every, vmap, float32): a harmonic + random walk hypothesis
# (regression path) against a Gauss–Markov one without the harmonic (shared path).

SIMPLE_T = 120


@functools.cache
def simple_problem():
    hA = aj.Harmonic(0.5, 0.9, P("K")) + aj.RandomWalk(P("sw"), 1.0) + aj.WhiteNoise(0.3)
    hB = aj.GaussMarkov(P("s"), 4.0) + aj.WhiteNoise(0.3)
    return [
        aj.Hypothesis(hA, {"K": aj.circular_axis(6), "sw": aj.log_axis(0.03, 0.3, 2)}, name="A"),
        aj.Hypothesis(hB, {"s": aj.log_axis(0.2, 1.0, 3)}, name="B"),
    ]


def simple_data(seed=0):
    rng = np.random.default_rng(seed)
    ts = 3.0 + 0.25 * np.arange(SIMPLE_T)
    ys = (
        0.5 * np.cos(0.9 * ts + 1.0)
        - 0.4
        + np.cumsum(0.05 * rng.normal(size=SIMPLE_T))
        + 0.3 * rng.normal(size=SIMPLE_T)
    )
    ys[[5, 50, 51, 90]] = np.nan
    return ys, ts


@functools.cache
def run_simple():
    ys, ts = simple_data()
    return aj.run_bank(simple_problem(), ys, ts)


def first_crossing(probs, threshold=0.99, steps=None):
    probs = np.asarray(probs)
    steps = np.arange(len(probs)) if steps is None else np.asarray(steps)
    hit = np.nonzero(probs.max(1) > threshold)[0]
    if not hit.size:
        return -1, -1
    return int(np.argmax(probs[hit[0]])), int(steps[hit[0]])


def test_streaming_equals_batch():
    hyps = simple_problem()
    ys, ts = simple_data()
    r = run_simple()
    assert [p.kind for p in r.state.plans] == ["regression", "shared"]
    state = aj.bank_init(hyps, t0=ts[0] - (ts[1] - ts[0]))
    summary = eqx.filter_jit(aj.bank_summary)
    out = []
    n = 60  # a causal prefix is enough (the decision falls inside it)
    for y, t in zip(ys[:n], ts[:n], strict=True):
        state = aj.bank_update(state, y, t)
        s = summary(state)
        h = s.hypotheses
        out.append(
            (
                s.probabilities,
                s.log_evidence,
                h[0].theta_mean["K"],
                h[0].theta_sd["sw"],
                h[1].theta_mean["s"],
                h[0].x_mean,
                h[1].x_cov,
            )
        )
    probs, logZ, K, sd_sw, s_mean, x0, P1 = (np.stack(a) for a in zip(*out, strict=True))
    close(probs, r.probabilities[:n], RTOL, 1e-13)
    close(logZ, r.log_evidence[:n])
    close(K, r.theta_mean[0]["K"][:n])
    close(sd_sw, r.theta_sd[0]["sw"][:n])
    close(s_mean, r.theta_mean[1]["s"][:n])
    close(x0, r.x_mean[0][:n], RTOL, 1e-10)
    close(P1, r.x_cov[1][:n], RTOL, 1e-10)
    decision = first_crossing(r.probabilities)
    assert decision[1] < n
    assert decision[1] > 0  # a decision happens inside the record
    assert (int(r.decision), int(r.decision_step)) == decision
    assert (int(state.decision), int(state.decision_step)) == decision
    assert int(state.step) == n


def test_chunked_run_equals_unchunked():
    ys, ts = simple_data()
    r1 = run_simple()
    r = aj.run_bank(simple_problem(), ys, ts, save_every=10, chunk_size=40)
    steps = np.arange(9, SIMPLE_T, 10)
    np.testing.assert_array_equal(r.saved_steps, steps)
    compare_results(r, r1, idx=steps)
    assert (int(r.decision), int(r.decision_step)) == first_crossing(
        r1.probabilities[steps], steps=steps
    )


def test_save_every_saves_the_right_steps():
    ys, ts = simple_data()
    r1 = run_simple()
    r = aj.run_bank(simple_problem(), ys, ts, save_every=7)  # 120 = 17 * 7 + 1
    steps = np.append(np.arange(6, SIMPLE_T, 7), SIMPLE_T - 1)
    np.testing.assert_array_equal(r.saved_steps, steps)
    assert r.probabilities.shape == (18, 2) and r.theta_cov[0].shape == (18, 2, 2)
    compare_results(r, r1, idx=steps)
    assert (int(r.decision), int(r.decision_step)) == first_crossing(
        r1.probabilities[steps], steps=steps
    )
    with pytest.raises(ValueError, match="chunk_size"):
        aj.run_bank(simple_problem(), ys, ts, save_every=7, chunk_size=10)
    with pytest.raises(ValueError, match="save_every"):
        aj.run_bank(simple_problem(), ys, ts, save_every=0)


def test_vmap_over_records_equals_loop():
    hyps = simple_problem()
    _, ts = simple_data()
    batch = np.stack([simple_data(seed)[0] for seed in (10, 11)])

    def outputs(y):
        r = aj.run_bank(hyps, y, ts)
        return r.log_evidence, r.probabilities, r.theta_mean[0]["K"], r.x_mean[1]

    got = jax.vmap(outputs)(batch)
    for i, y in enumerate(batch):
        for a, b in zip(got, outputs(y), strict=True):
            close(a[i], b, RTOL, 1e-12)


def test_float32_data_runs_the_bank_in_float32():
    ys, ts = simple_data()
    r64 = run_simple()
    r32 = aj.run_bank(simple_problem(), ys.astype(np.float32), ts.astype(np.float32))
    assert r32.probabilities.dtype == jnp.float32
    assert r32.x_cov[0].dtype == jnp.float32 and r32.theta_mean[1]["s"].dtype == jnp.float32
    leaves = jax.tree.leaves((r32.probabilities, r32.log_evidence, r32.theta_mean, r32.theta_sd))
    leaves += jax.tree.leaves((r32.x_mean, r32.x_cov, r32.theta_cov))
    assert all(bool(jnp.all(jnp.isfinite(a))) for a in leaves)
    # float32 eps ≈ 6e-8: the log-evidence (|log Z| ≈ 60 after 120 steps) accumulates rounding
    # ~ sqrt(T)·eps·Σ|terms| plus the error of float32 time stamps (ωt up to 30 rad, ±2e-6 rad);
    # observed 5e-7 relative on log Z, 2e-6 on probabilities and the s-mean, 4e-7 on states.
    # The bounds below leave a margin of 25-200x over that.
    logZ64 = np.asarray(r64.log_evidence)
    assert np.all(np.abs(np.asarray(r32.log_evidence) - logZ64) <= 1e-4 * (1 + np.abs(logZ64)))
    np.testing.assert_allclose(r32.probabilities, r64.probabilities, atol=1e-4)
    np.testing.assert_allclose(r32.theta_mean[1]["s"], r64.theta_mean[1]["s"], rtol=1e-4)
    np.testing.assert_allclose(r32.theta_mean[0]["K"], r64.theta_mean[0]["K"], atol=1e-5)
    np.testing.assert_allclose(r32.x_mean[0], r64.x_mean[0], atol=1e-5)
    np.testing.assert_allclose(r32.x_cov[0], r64.x_cov[0], rtol=1e-4, atol=1e-6)
    assert (int(r32.decision), int(r32.decision_step)) == (
        int(r64.decision),
        int(r64.decision_step),
    )


# --------------------------------------------------------------------------------------------
# Two scalar-noise hypotheses: the probability floor, and log-likelihoods of order -1e6


@functools.cache
def noise_model():
    return aj.RandomConstant(0.3) + aj.WhiteNoise(P("s"))


def test_probability_floor_keeps_the_loser_alive_and_lets_it_recover():
    model = noise_model()
    hyps = [
        aj.Hypothesis(model, {"s": [1.0]}, name="quiet"),
        aj.Hypothesis(model, {"s": [3.0]}, name="loud"),
    ]
    T, floor = 160, 1e-3
    rng = np.random.default_rng(2)
    ts = np.arange(T, dtype=float)
    ys = np.concatenate([rng.normal(size=T // 2), 3.0 * rng.normal(size=T // 2)])
    r = aj.run_bank(hyps, ys, ts, floor=floor)
    probs = np.asarray(r.probabilities)
    assert probs.min() >= floor * (1 - 1e-12)
    # reference: one loop filter per hypothesis; p_i ∝ q_{i−1} · p(y_i | Y_{i−1}, h), and q_i the
    # nearest point to p_i with every entry >= floor (floored entries at the floor, rest scaled)
    mats = ref.sample_model_batch(model, {"s": np.array([1.0, 3.0])}, ts)
    lls = np.stack([ref.loop_filter_path(m, ys[:, None])[0] for m in mats], -1)  # (T, 2)
    incr = np.diff(np.vstack([np.zeros(2), lls]), axis=0)
    q = np.array([0.5, 0.5])
    want = []
    for step in incr:
        p = q * np.exp(step - step.max())
        p /= p.sum()
        low = p < floor
        q = np.where(low, floor, p * (1 - low.sum() * floor) / p[~low].sum())
        want.append(q)
    want = np.array(want)
    close(probs, want, RTOL, 1e-13)
    free = np.exp(lls - ref.logsumexp(lls, axis=1)[:, None])  # no floor
    assert free[:, 1].min() < 1e-9  # without the floor "loud" falls far below it ...
    assert probs[T // 2 - 1, 1] == pytest.approx(floor, rel=1e-6)  # ... with it, it sits on it
    recover_floor = np.argmax(probs[:, 1] > 0.5)
    recover_free = np.argmax(free[:, 1] > 0.5)
    assert T // 2 <= recover_floor < recover_free  # and comes back sooner
    assert probs[-1, 1] > 0.99
    np.testing.assert_allclose(probs.sum(1), 1.0, rtol=1e-12)
    with pytest.raises(ValueError, match="threshold"):
        aj.bank_init(hyps, floor=floor, threshold=1 - floor / 2)
    with pytest.raises(ValueError, match="floor"):
        aj.bank_init(hyps, floor=0.5)


def test_log_likelihoods_of_minus_a_million_do_not_underflow():
    model = noise_model()
    base = aj.log_axis(0.01, 0.02, 3)
    axes = [{"s": base}, {"s": base * (1 + 2e-7)}]  # evidences differ by O(1) nats out of 1e6
    hyps = [aj.Hypothesis(model, ax, name=f"h{i}") for i, ax in enumerate(axes)]
    T = 200
    rng = np.random.default_rng(8)
    ts = np.arange(T, dtype=float)
    ys = 3.0 * rng.normal(size=T)
    r = aj.run_bank(hyps, ys, ts, save_every=20, save_nodes=True)
    steps = np.asarray(r.saved_steps)
    R = ref.bank_reference(
        [dict(model=model, nodes=ax, shape=(3,)) for ax in axes], ys, ts, prior_probs=None
    )
    logZ = np.asarray(r.log_evidence)
    assert logZ[-1].max() < -1e6
    for leaf in jax.tree.leaves(
        (r.probabilities, r.theta_mean, r.theta_sd, r.x_cov, r.log_weights)
    ):
        assert np.all(np.isfinite(leaf))
    close(logZ, R["log_evidence"][steps])
    # the evidence difference is resolved to ~1e-8 nats (float64 sums of 1e6-sized terms)
    close(logZ[:, 0] - logZ[:, 1], np.diff(-R["log_evidence"][steps], axis=1)[:, 0], 0, 1e-6)
    close(r.probabilities, R["probabilities"][steps], 1e-6, 1e-9)
    assert 0.05 < float(r.probabilities[-1, 0]) < 0.95
    for k in range(2):
        close(r.log_weights[k], R["hyps"][k]["log_weights"][steps], 1e-9)
        close(r.theta_mean[k]["s"], R["hyps"][k]["theta_mean"]["s"][steps], 1e-9)
        close(r.x_mean[k], R["hyps"][k]["x_mean"][steps], 1e-9, 1e-10)


# --------------------------------------------------------------------------------------------
# Convergence to the exact posterior (quadrature of the dense joint Gaussian likelihood)


def padded(hyp, size):
    """The hypothesis' nodes and callable-prior weights as an explicit list of `size` nodes.

    The extra nodes repeat the first one with prior weight 0 (log −inf), so that grids of every
    refinement level share one compiled bank; a zero-weight node must change nothing.
    """
    nodes = {k: np.asarray(v) for k, v in hyp.nodes().items()}
    M = hyp.num_nodes
    vals = {k: np.concatenate([v, np.full(size - M, v[0])]) for k, v in nodes.items()}
    lp = np.concatenate([np.asarray(hyp.log_prior), np.full(size - M, -np.inf)])
    return aj.Hypothesis(hyp.model, aj.Nodes(vals), prior=lp - ref.logsumexp(lp)), lp


def converge(model, axes_by_level, prior, ys, ts):
    """Per refinement level: (log-evidence, {name: (mean, sd)}) of the bank's final posterior."""
    size = max(int(np.prod([len(a) for a in ax.values()])) for ax in axes_by_level)
    out = []
    for axes in axes_by_level:
        hyp, lp = padded(aj.Hypothesis(model, axes, prior=prior), size)
        r = aj.run_bank([hyp], ys, ts, save_every=len(ts))
        logZ = float(r.log_evidence[-1, 0]) + float(ref.logsumexp(lp))  # undo the renormalising
        out.append(
            (logZ, {k: (float(r.theta_mean[0][k][-1]), float(r.theta_sd[0][k][-1])) for k in axes})
        )
    return out


def test_1d_grid_converges_to_quadrature():
    model = aj.RandomConstant(1.0) + aj.WhiteNoise(P("sigma"))
    T = 40
    rng = np.random.default_rng(3)
    ts = np.arange(T, dtype=float)
    ys = 0.5 + 0.8 * rng.normal(size=T)
    lo, hi = 0.3, 3.0
    L = math.log(hi / lo)  # log-uniform prior p(σ) = 1 / (σ L) on [lo, hi]
    logZ, mean, sd = ref.white_sigma_quadrature(model, ys, ts, lo, hi, 4000)

    def prior(th):
        return -jnp.log(th["sigma"]) - math.log(L)

    levels = converge(
        model, [{"sigma": ref.log_midpoints(lo, hi, M)} for M in (8, 16, 32)], prior, ys, ts
    )
    errors = np.array(
        [
            (abs(m["sigma"][0] - mean) / sd, abs(m["sigma"][1] - sd) / sd, abs(z - logZ))
            for z, m in levels
        ]
    )
    assert np.all(np.diff(errors, axis=0) < 0), errors
    # finest: moments spectrally accurate; the log-evidence is off by the cell-weight bias
    # 2 sinh(du/2)/du − 1 ≈ du²/24 = 2.2e-4 (a normalised pdf × geometric cell width)
    assert errors[-1, 0] < 1e-8 and errors[-1, 1] < 1e-8, errors
    assert errors[-1, 2] < 5e-4, errors


def test_2d_grid_converges_to_quadrature():
    sv = 0.3
    model = aj.GaussMarkov(P("s"), P("tau")) + aj.WhiteNoise(sv)
    T = 40
    rng = np.random.default_rng(4)
    ts = np.arange(T, dtype=float)
    x, xs = 0.8 * rng.normal(), []  # data: a Gauss–Markov path (s = 0.8, τ = 4) plus noise
    for _ in range(T):
        x = math.exp(-1 / 4) * x + 0.8 * math.sqrt(1 - math.exp(-1 / 2)) * rng.normal()
        xs.append(x)
    ys = np.array(xs) + sv * rng.normal(size=T)
    (slo, shi), (tlo, thi) = (0.3, 2.0), (1.0, 20.0)
    Ls, Lt = math.log(shi / slo), math.log(thi / tlo)
    Ns, Nt = 400, 64
    S, TAU = ref.log_midpoints(slo, shi, Ns), ref.log_midpoints(tlo, thi, Nt)
    # dense joint Gaussian per τ at s = 1; Σ_y(s, τ) = s² (Σ_y(1, τ) − σ_v² I) + σ_v² I
    thetas = {"s": np.append(np.ones(Nt), S[100]), "tau": np.append(TAU, TAU[30])}
    mats = ref.sample_model_batch(model, thetas, ts)
    ll = np.empty((Ns, Nt))
    for j, m in enumerate(mats[:Nt]):
        _, _, my, Syy = ref.joint_moments(m)
        lam, V = np.linalg.eigh(Syy - sv**2 * np.eye(T))
        z = V.T @ (ys - my)
        v = S[:, None] ** 2 * lam[None, :] + sv**2
        ll[:, j] = -0.5 * (np.sum(z**2 / v, 1) + np.sum(np.log(v), 1) + T * math.log(2 * math.pi))
    assert ll[100, 30] == pytest.approx(ref.dense_loglik(mats[Nt], ys), rel=1e-12)
    logw = ll - math.log(Ns * Nt)
    logZ = float(ref.logsumexp(logw))
    w = np.exp(logw - logZ)
    exact = {}
    for name, grid in (("s", S[:, None]), ("tau", TAU[None, :])):
        mean = float(np.sum(w * grid))
        exact[name] = (mean, math.sqrt(np.sum(w * (grid - mean) ** 2)))

    def prior(th):
        return -jnp.log(th["s"]) - jnp.log(th["tau"]) - math.log(Ls * Lt)

    axes = [
        {"s": ref.log_midpoints(slo, shi, M), "tau": ref.log_midpoints(tlo, thi, M)}
        for M in (4, 8, 16)
    ]
    errors = []
    for z, moments in converge(model, axes, prior, ys, ts):
        e = [abs(z - logZ)]
        for name, (mean, sd) in exact.items():
            e += [abs(moments[name][0] - mean) / sd, abs(moments[name][1] - sd) / sd]
        errors.append(e)
    errors = np.array(errors)
    assert np.all(np.diff(errors, axis=0) < 0), errors
    # the τ posterior reaches the prior's edge, so the midpoint rule converges as O(M⁻²)
    assert np.all(errors[-1] < 0.02), errors


# --------------------------------------------------------------------------------------------
# Derivatives


def test_gradients_match_central_differences():
    model = simple_problem()[0].model  # harmonic phase (regression path) + random walk sw
    T = 40
    ys, ts = (a[:T] for a in simple_data())
    base_K = np.asarray(aj.circular_axis(4))
    base_sw = aj.log_axis(0.03, 0.2, 2)

    def final_log_evidence(y, shift):
        axes = {"K": base_K + shift[0], "sw": base_sw * jnp.exp(shift[1])}
        hyp = aj.Hypothesis(model, axes, circular={"K": TWO_PI})
        return aj.run_bank([hyp], y, ts, save_every=T).log_evidence[-1, 0]

    shift0 = jnp.array([0.1, -0.2])
    gy, gs = jax.grad(final_log_evidence, argnums=(0, 1))(jnp.asarray(ys), shift0)
    gy, gs = np.asarray(gy), np.asarray(gs)
    assert np.all(np.isfinite(gy)) and np.all(np.isfinite(gs))
    missing = np.isnan(ys)
    np.testing.assert_array_equal(gy[missing], 0.0)
    h = 1e-5
    direction = np.where(missing, 0.0, np.random.default_rng(6).normal(size=T))
    fd = (
        final_log_evidence(np.where(missing, np.nan, ys + h * direction), shift0)
        - final_log_evidence(np.where(missing, np.nan, ys - h * direction), shift0)
    ) / (2 * h)
    assert float(gy[~missing] @ direction[~missing]) == pytest.approx(float(fd), rel=1e-6)
    for i in range(2):
        e = np.eye(2)[i] * h
        fd = (final_log_evidence(ys, shift0 + e) - final_log_evidence(ys, shift0 - e)) / (2 * h)
        assert gs[i] == pytest.approx(float(fd), rel=1e-6, abs=1e-8)


# --------------------------------------------------------------------------------------------
# Bad input to the bank


def test_bad_bank_input_raises_value_error_naming_it():
    hyps = simple_problem()
    ys, ts = simple_data()
    with pytest.raises(ValueError, match="ys"):
        aj.run_bank(hyps, np.stack([ys, ys], 1), ts)
    with pytest.raises(ValueError, match="ys"):
        aj.run_bank(hyps, ys[None, None], ts)
    with pytest.raises(ValueError, match="ts"):
        aj.run_bank(hyps, ys, ts[:-1])
    with pytest.raises(ValueError, match="structure"):
        aj.run_bank(hyps, ys, ts, structure="fast")
    with pytest.raises(ValueError, match="prior_probs"):
        aj.run_bank(hyps, ys, ts, prior_probs=(0.5, 0.6))
    with pytest.raises(ValueError, match="prior_probs"):
        aj.run_bank(hyps, ys, ts, prior_probs=(1.0,))
    with pytest.raises(ValueError, match="hypotheses"):
        aj.run_bank([], ys, ts)
    with pytest.raises(ValueError, match=r"hypotheses\[1\]"):
        aj.run_bank([hyps[0], "B"], ys, ts)
    with pytest.raises(ValueError, match="distinct"):
        aj.run_bank([hyps[0], hyps[0]], ys, ts)
    state = aj.bank_init(hyps)
    with pytest.raises(ValueError, match="y must have shape"):
        aj.bank_update(state, np.zeros(2), 1.0)


def test_run_bank_refuses_refine_naming_the_refine_layer():
    """Refinement sits above the bank: `run_bank(refine=...)` is refused, whatever the value,
    with the replacement named; any other unknown keyword is refused by its name."""
    hyps = simple_problem()
    ys, ts = simple_data()
    for value in (True, {"num_nodes": 8}, None):
        with pytest.raises(TypeError, match=r"refine=.*adaptive_jax\.run_refined"):
            aj.run_bank(hyps, ys, ts, refine=value)
    with pytest.raises(TypeError, match="save_evry"):
        aj.run_bank(hyps, ys, ts, save_evry=2)
    assert "refinement" not in {f.name for f in dataclasses.fields(aj.BankResult)}


def test_structure_enum_and_its_strings_give_the_same_plans():
    """`structure` takes a `Structure` or its value; the plan's kind is a `BankPath`."""
    from adaptive_jax.bank import BankPath, Structure

    hyps = simple_problem()
    for s in Structure:
        a = aj.bank_init(hyps, structure=s).plans
        b = aj.bank_init(hyps, structure=s.value).plans
        assert [(p.kind, p.Mc, p.Mm) for p in a] == [(p.kind, p.Mc, p.Mm) for p in b]
        assert all(isinstance(p.kind, BankPath) for p in a)
    kinds = [p.kind for p in aj.bank_init(hyps, structure=Structure.AUTO).plans]
    assert kinds == [BankPath.REGRESSION, BankPath.SHARED]
    assert [p.Mc for p in aj.bank_init(hyps, structure=Structure.GENERAL).plans] == [12, 3]
    with pytest.raises(ValueError, match="structure must be"):
        aj.bank_init(hyps, structure=3)


def test_generic_model_with_callables_on_a_grid():
    def gamma(theta, t):
        return jnp.reshape(theta["q"], (1, 1))

    model = aj.LinearGaussian(
        Phi=0.9 * jnp.eye(1),
        Gamma=gamma,
        H=jnp.ones((1, 1)),
        Psi=0.5 * jnp.eye(1),
        x0=jnp.zeros(1),
        P0=jnp.eye(1),
    )
    axes = {"q": aj.log_axis(0.1, 1.0, 4)}
    hyp = aj.Hypothesis(model, axes)
    ys, ts = main_data()
    r = aj.run_bank([hyp], ys, ts)
    compare_to_reference(r, ref.bank_reference([dict(model=model, nodes=axes)], ys, ts))
