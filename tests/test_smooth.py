"""Smoothing: per-node RTS moments against the dense joint Gaussian posterior of the stacked
state sequence, mixtures against brute-force mixtures, every path against the general one,
the fixed-lag smoother against the fixed-interval one, transformations, float32, and the
calibration of the smoothed SDs over Monte Carlo runs."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import adaptive_jax as aj
from adaptive_jax.bank.smooth import _psd_ginv

P = aj.Param
RTOL = 1e-9


def rel_err(a, b):
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


# --------------------------------------------------------------------------------------------
# Problems


def _phi_b(theta, t):  # time-varying coupling
    return jnp.array([[0.95, 0.1 * jnp.sin(t), 0.0], [0.0, 0.8, 0.0], [0.0, 0.0, 1.0]])


def _gamma_b(theta, t):
    return jnp.array([[theta["q"]], [0.5 * theta["q"]], [0.0]]) * jnp.array([[1.0, 0.0]]) + (
        jnp.array([[0.0, 0.0], [0.0, 0.3], [0.0, 0.0]])
    )


def _h_b(theta, t):
    return jnp.array([[1.0, jnp.cos(0.3 * t), 0.5]])


@functools.cache
def mixed_problem():
    """Three hypotheses with state dims 2, 3, 2: a regression-path one (Harmonic heading on a
    circular axis, Wiener drift on a log axis), a time-varying 3-state model whose third state
    is a constant with zero prior variance (P_{i|i−1} singular along an axis), and a model
    whose Φ copies one state into the other (P_{i|i−1} singular along a non-axis direction)."""
    hA = aj.Harmonic(0.5, 0.9, P("K")) + aj.RandomConstant(0.5) + aj.RandomWalk(P("sw"))
    hA = hA + aj.WhiteNoise(0.3)
    hB = aj.LinearGaussian(
        Phi=_phi_b,
        Gamma=_gamma_b,
        H=_h_b,
        Psi=0.4 * jnp.eye(1),
        x0=jnp.array([0.1, -0.2, 0.3]),
        P0=jnp.diag(jnp.array([1.0, 0.5, 0.0])),
    )
    hC = aj.LinearGaussian(
        Phi=jnp.array([[1.0, 0.0], [1.0, 0.0]]),
        Gamma=lambda th, t: jnp.reshape(jnp.stack([th["s"], th["s"]]), (2, 1)),
        H=jnp.array([[1.0, 0.5]]),
        Psi=0.4 * jnp.eye(1),
        x0=jnp.zeros(2),
        P0=jnp.diag(jnp.array([0.3, 0.0])),
    )
    axA = {"K": aj.circular_axis(4), "sw": aj.log_axis(0.03, 0.3, 2)}
    axB = {"q": aj.log_axis(0.1, 0.5, 2)}
    axC = {"s": aj.log_axis(0.05, 0.4, 3)}
    lpA = np.random.default_rng(3).normal(size=8)
    lpA = lpA - ref.logsumexp(lpA)
    hyps = [
        aj.Hypothesis(hA, axA, prior=lpA, name="A"),
        aj.Hypothesis(hB, axB, name="B"),
        aj.Hypothesis(hC, axC, name="C"),
    ]
    specs = [
        dict(model=hA, nodes=ref.product_nodes(axA), log_prior=lpA),
        dict(model=hB, nodes=ref.product_nodes(axB)),
        dict(model=hC, nodes=ref.product_nodes(axC)),
    ]
    return hyps, specs


def mixed_data(T=24, seed=0):
    rng = np.random.default_rng(seed)
    ts = 1.0 + np.cumsum(0.2 + 0.3 * rng.uniform(size=T))  # irregular: time-varying Φ, Q
    ys = (
        0.5 * np.cos(0.9 * ts + 1.0)
        - 0.4
        + np.cumsum(0.1 * rng.normal(size=T))
        + 0.3 * rng.normal(size=T)
    )
    ys[[i for i in (3, 9, 10, 17) if i < T]] = np.nan
    return ys, ts


PRIOR3 = (0.5, 0.3, 0.2)


@functools.cache
def mixed_reference():
    _, specs = mixed_problem()
    ys, ts = mixed_data()
    return ref.smoothing_mixture_reference(specs, ys, ts, prior_probs=PRIOR3)


@functools.cache
def smooth_mixed(structure, which=(0, 1, 2)):
    hyps, _ = mixed_problem()
    ys, ts = mixed_data()
    pp = np.array(PRIOR3)[list(which)]
    return aj.smooth_bank(
        [hyps[k] for k in which],
        ys,
        ts,
        prior_probs=pp / pp.sum(),
        structure=structure,
        save_nodes=True,
        chunk_size=100 if structure == "general" else 5,
    )


@pytest.mark.parametrize("structure", ["general", "shared", "auto"])
def test_nodes_and_mixtures_equal_dense_posterior(structure):
    """general: one chunk; shared and auto: 5 chunks (checkpoints, a padded last chunk).
    B and C have one covariance axis each, so their plans are the same under every structure:
    "shared" runs A alone (the shared kernel with 4 mean nodes per covariance node)."""
    which = (0,) if structure == "shared" else (0, 1, 2)
    r = smooth_mixed(structure, which)
    R = mixed_reference()
    np.testing.assert_array_equal(r.steps, np.arange(24))
    assert int(r.nonfinite) == 0
    if structure != "shared":
        assert r.mean is None and r.cov is None  # state dims 2, 3, 2: no overall mixture
        assert rel_err(r.probabilities, R["probabilities"]) < RTOL
    for i, k in enumerate(which):
        Rk = R["hyps"][k]
        # node means / covs: (T, M, n) here, (M, T, n) in the reference
        assert rel_err(np.swapaxes(r.node_means[i], 0, 1), Rk["node_means"]) < RTOL, k
        assert rel_err(np.swapaxes(r.node_covs[i], 0, 1), Rk["node_covs"]) < RTOL, k
        assert rel_err(r.x_mean[i], Rk["x_mean"]) < RTOL, k
        assert rel_err(r.x_cov[i], Rk["x_cov"]) < RTOL, k
    hyps, _ = mixed_problem()
    plan = aj.bank_init(hyps[0], structure=structure).plans[0]
    expect = {"general": ("shared", 8, 1), "shared": ("shared", 2, 4), "auto": ("regression", 2, 4)}
    assert (plan.kind, plan.Mc, plan.Mm) == expect[structure]


def test_loop_and_dense_references_agree():
    """The two independent references (loop RTS with a pseudo-inverse gain, dense joint
    Gaussian) agree, singular P_{i|i−1} included."""
    _, specs = mixed_problem()
    ys, ts = mixed_data()
    for spec in specs[1:]:
        mats = ref.sample_model_batch(spec["model"], spec["nodes"], ts)[0]
        _, m1, P1 = ref.loop_smoother(mats, ys[:, None])
        m2, P2 = ref.dense_smoother(mats, ys)
        assert rel_err(m1, m2) < 1e-9 and rel_err(P1, P2) < 1e-9


def test_psd_ginv_is_a_generalised_inverse_of_singular_matrices():
    rng = np.random.default_rng(0)
    mats = []
    for rank in (0, 1, 2, 3, 4):
        B = rng.normal(size=(4, rank))
        mats.append(B @ B.T)
    mats.append(np.diag([2.0, 0.0, 1e-3, 0.0]))
    A = np.stack(mats, -1)  # (4, 4, batch), batch-last
    G = np.asarray(jax.jit(_psd_ginv)(jnp.asarray(A)))
    assert np.all(np.isfinite(G))
    for b in range(A.shape[-1]):
        a, g = A[..., b], G[..., b]
        assert np.max(np.abs(a @ g @ a - a)) < 1e-12 * max(np.max(np.abs(a)), 1.0), b
        # on the range of A it acts as the pseudo-inverse: the gain of any C A = PΦᵀ
        v = a @ rng.normal(size=4)
        assert np.allclose(a @ g @ v, v, atol=1e-10)
    # the gradient through dropped pivots is finite
    jac = jax.jit(jax.grad(lambda x: jnp.sum(_psd_ginv(x))))(jnp.asarray(A))
    assert np.all(np.isfinite(np.asarray(jac)))


# --------------------------------------------------------------------------------------------
# The overall mixture and the fixed-lag smoother


@functools.cache
def equal_dims_problem():
    harm = aj.Harmonic(0.5, 0.9, P("K"))
    hA = harm + aj.RandomConstant(0.5) + aj.RandomWalk(P("sw")) + aj.WhiteNoise(0.3)
    hD = harm + aj.RandomConstant(0.5) + aj.GaussMarkov(P("s"), 3.0) + aj.WhiteNoise(0.3)
    axA = {"K": aj.circular_axis(4), "sw": aj.log_axis(0.03, 0.3, 2)}
    axD = {"K": aj.circular_axis(4), "s": aj.log_axis(0.1, 0.5, 2)}
    hyps = [aj.Hypothesis(hA, axA, name="rw"), aj.Hypothesis(hD, axD, name="gm")]
    specs = [
        dict(model=hA, nodes=ref.product_nodes(axA)),
        dict(model=hD, nodes=ref.product_nodes(axD)),
    ]
    return hyps, specs


def test_overall_mixture_and_fixed_lag_equal_fixed_interval():
    hyps, specs = equal_dims_problem()
    ys, ts = mixed_data(T=26, seed=4)
    T = 20
    R = ref.smoothing_mixture_reference(specs, ys[:T], ts[:T])
    r = aj.smooth_bank(hyps, ys[:T], ts[:T], chunk_size=6)
    assert rel_err(r.probabilities, R["probabilities"]) < RTOL
    assert rel_err(r.mean, R["mean"]) < RTOL
    assert rel_err(r.cov, R["cov"]) < RTOL
    assert rel_err(r["gm"]["x_cov"], R["hyps"][1]["x_cov"]) < RTOL
    assert r[1]["x_cov"] is r["gm"]["x_cov"] and r.result == aj.Result.successful

    st = aj.lag_init(aj.bank_init(hyps), lag=T - 1)  # window = the whole 20-step record
    for i, (y, t) in enumerate(zip(ys, ts, strict=True)):
        st = aj.lag_update(st, y, t)
        if i == 11:  # part-filled window: the fixed-interval smoother of the record so far
            part = aj.lag_smooth(st)
            np.testing.assert_array_equal(part.steps, [-1] * 8 + list(range(12)))
            R12 = ref.smoothing_mixture_reference(specs, ys[:12], ts[:12])
            assert rel_err(part.mean[8:], R12["mean"]) < RTOL
            assert rel_err(part.cov[8:], R12["cov"]) < RTOL
        if i == T - 1:  # lag + 1 = record length: equal to smooth_bank at every step
            full = aj.lag_smooth(st)
            np.testing.assert_array_equal(full.steps, np.arange(T))
            assert rel_err(full.mean, r.mean) < 1e-12
            assert rel_err(full.cov, r.cov) < 1e-12
            assert rel_err(full.x_cov[0], r.x_cov[0]) < 1e-12
            assert rel_err(full.probabilities, r.probabilities) < 1e-12
    # after 26 steps the ring has wrapped: x̂_{i−L..i | i} for i = 25
    L = aj.lag_smooth(st)
    np.testing.assert_array_equal(L.steps, np.arange(6, 26))
    R26 = ref.smoothing_mixture_reference(specs, ys, ts)
    assert rel_err(L.mean, R26["mean"][6:]) < RTOL
    assert rel_err(L.cov, R26["cov"][6:]) < RTOL
    f = ref.bank_reference(specs, ys, ts)  # the newest row is the filtered estimate
    assert rel_err(L.x_mean[1][-1], f["hyps"][1]["x_mean"][-1]) < 1e-9
    assert rel_err(L.x_cov[1][-1], f["hyps"][1]["x_cov"][-1]) < 1e-9


# --------------------------------------------------------------------------------------------
# Transformations and float32


@functools.cache
def tiny():
    """One regression-path hypothesis, 3 × 2 nodes, 12 steps (no gaps: finite differences)."""
    hyps, _ = equal_dims_problem()
    hyp = aj.Hypothesis(hyps[0].model, {"K": aj.circular_axis(3), "sw": [0.05, 0.2]})
    ys, ts = mixed_data(T=12, seed=5)
    return hyp, np.nan_to_num(ys), ts


@functools.cache
def smooth_tiny(dtype=np.float64, save_every=1, chunk_size=4):
    hyp, ys, ts = tiny()
    return aj.smooth_bank(
        [hyp], ys.astype(dtype), ts.astype(dtype), save_every=save_every, chunk_size=chunk_size
    )


def test_save_every_and_chunks_pick_the_same_moments():
    full = smooth_tiny()
    r = smooth_tiny(save_every=5, chunk_size=5)  # saved 4, 9 and the last, 11
    np.testing.assert_array_equal(r.steps, [4, 9, 11])
    assert rel_err(r.mean, full.mean[r.steps]) < 1e-12
    assert rel_err(r.cov, full.cov[r.steps]) < 1e-12
    hyp, ys, ts = tiny()
    R = ref.smoothing_mixture_reference(
        [
            dict(
                model=hyp.model,
                nodes=ref.product_nodes(dict(zip(hyp.names, hyp.axis_values, strict=True))),
            )
        ],
        ys,
        ts,
    )
    assert rel_err(full.mean, R["mean"]) < RTOL
    assert rel_err(full.cov, R["cov"]) < RTOL


def test_jit_vmap_and_grad():
    hyp, ys, ts = tiny()

    def smoothed_sum(y):
        r = aj.smooth_bank([hyp], y, ts, chunk_size=4)
        return jnp.sum(r.mean[:, 0] + r.mean[:, 1]) + jnp.sum(r.cov)

    eager = smoothed_sum(jnp.asarray(ys))
    r = smooth_tiny()
    assert float(eager) == pytest.approx(float(jnp.sum(r.mean) + jnp.sum(r.cov)), rel=1e-14)
    # jit and grad in one compiled function
    val, g = jax.jit(jax.value_and_grad(smoothed_sum))(jnp.asarray(ys))
    assert abs(float(val) - float(eager)) < 1e-12 * abs(float(eager))
    h = 1e-6
    for i in (0, 5, 11):
        e = np.zeros_like(ys)
        e[i] = h
        fd = float(smoothed_sum(jnp.asarray(ys + e))) - float(smoothed_sum(jnp.asarray(ys - e)))
        fd = fd / (2 * h)
        assert abs(float(g[i]) - fd) < 1e-6 * max(1.0, abs(fd)), (i, float(g[i]), fd)
    Y = np.stack([ys, ys[::-1]])
    batched = jax.vmap(smoothed_sum)(jnp.asarray(Y))
    assert np.allclose(batched, [smoothed_sum(jnp.asarray(y)) for y in Y], rtol=1e-12)


def test_float32_record_smooths_in_float32():
    r64 = smooth_tiny()
    r32 = smooth_tiny(np.float32)
    assert r32.mean.dtype == jnp.float32 and r32.x_cov[0].dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(r32.cov)))
    assert rel_err(r32.mean, r64.mean) < 1e-4
    assert rel_err(r32.cov, r64.cov) < 1e-4


def test_non_finite_moments_are_counted():
    hyp, ys, ts = tiny()
    bad = np.array(ts, dtype=float)
    bad[6] = np.nan  # a NaN time: NaN Δt, NaN transition matrices
    with pytest.raises(ValueError, match="ts"):  # concrete: refused before anything runs
        aj.smooth_bank([hyp], ys, bad, chunk_size=4)
    # traced (inside jit nothing can be refused by value): the failure is counted
    r = jax.jit(lambda y, t: aj.smooth_bank([hyp], y, t, chunk_size=4))(ys, jnp.asarray(bad))
    assert int(r.nonfinite) > 0 and r.result == aj.Result.nonfinite
    assert int(smooth_tiny().nonfinite) == 0


def test_bad_smoothing_input_raises_value_error_naming_it():
    hyps, _ = equal_dims_problem()
    ys, ts = mixed_data(T=20, seed=4)
    with pytest.raises(ValueError, match="save_every"):
        aj.smooth_bank(hyps, ys, ts, save_every=0)
    with pytest.raises(ValueError, match="chunk_size"):
        aj.smooth_bank(hyps, ys, ts, save_every=3, chunk_size=4)
    with pytest.raises(ValueError, match="ys must have shape"):
        aj.smooth_bank(hyps, np.zeros((20, 2)), ts)
    with pytest.raises(ValueError, match="lag"):
        aj.lag_init(aj.bank_init(hyps), lag=-1)
    with pytest.raises(ValueError, match="state"):
        aj.lag_init(hyps, lag=2)


# --------------------------------------------------------------------------------------------
# Calibration of the smoothed SDs on the north-finding drift d + ξ


def drift_calibration(cfg, runs, seed, times):
    """Normalised errors z = (d + ξ − est) / SD of the smoothed drift at `times` (steps), over
    `runs` Monte Carlo records; returns z (runs, len(times))."""
    from adaptive_jax.apps import north_finding as nf

    hyps = cfg.hypotheses_list()
    ts = cfg.times()

    def one(key):
        _, xs, ys = nf.simulate_run(cfg, key)
        r = aj.smooth_bank(hyps, ys, ts)
        k = cfg.true_index
        est = r.x_mean[k][:, 0] + r.x_mean[k][:, 1]
        C = r.x_cov[k]
        sd = jnp.sqrt(C[:, 0, 0] + C[:, 1, 1] + 2 * C[:, 0, 1])
        truth = xs[:, 0] + xs[:, 1]
        return ((truth - est) / sd)[times]

    keys = jax.vmap(lambda r: jax.random.fold_in(jax.random.PRNGKey(seed), r))(jnp.arange(runs))
    return np.asarray(jax.jit(jax.vmap(one))(keys))


def check_calibrated(z):
    """E z² = 1 for a calibrated SD: the per-run mean of z² over the chosen times is averaged
    over runs, with its tolerance from the Monte Carlo standard error (3 SE)."""
    per_run = np.mean(z**2, axis=1)
    mean = per_run.mean()
    se = per_run.std(ddof=1) / math.sqrt(len(per_run))
    assert abs(mean - 1.0) < 3 * se, (mean, se)
    # and the RMSE / SD ratio itself: its delta-method interval
    ratio = math.sqrt(mean)
    assert abs(ratio - 1.0) < 3 * se / 2, (ratio, se)


def test_smoothed_drift_sd_is_calibrated_small():
    from adaptive_jax.apps import north_finding as nf

    cfg = nf.NorthFinding(
        duration_s=20.0, hypotheses="wiener", n_heading=36, n_sigma_w=6, save_every_s=20.0
    )
    T = cfg.num_steps
    z = drift_calibration(cfg, runs=48, seed=1, times=np.array([0, T // 4, T // 2, T - 1]))
    check_calibrated(z)


@pytest.mark.slow
def test_smoothed_drift_sd_is_calibrated_paper_bank():
    from adaptive_jax.apps import north_finding as nf

    cfg = nf.NorthFinding()  # the paper's bank, both hypotheses, T = 3e4
    T = cfg.num_steps
    times = np.linspace(0, T - 1, 7).astype(int)
    z = np.concatenate([drift_calibration(cfg, 8, seed=s, times=times) for s in range(12)])
    check_calibrated(z)
