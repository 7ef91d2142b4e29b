"""Adaptive Kalman filters on cases with a known answer (constant true noise statistics).

Truth: a random walk ξ (increment SD 0.05) seen in white noise of SD 0.5 (R = 0.25). The
filters start from a wrong R (×4) and, where estimated, a wrong process noise (×4 in variance);
the estimates at the end of the record must equal the truth within 3 standard errors of their
mean over runs (the runs are independent; SE = across-run SD / √runs), and the VB filter's
posterior SD must match the across-run spread.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import adaptive_jax as aj

SIGMA_W, SIGMA_V = 0.05, 0.5
R_TRUE = SIGMA_V**2
RUNS, T = 200, 2000


def truth():
    return aj.RandomWalk(SIGMA_W) + aj.WhiteNoise(SIGMA_V)


def design(q_scale=1.0):
    return aj.RandomWalk(SIGMA_W * np.sqrt(q_scale)) + aj.WhiteNoise(2 * SIGMA_V)


@pytest.fixture(scope="module")
def records():
    ts = jnp.arange(1, T + 1) * 1.0
    keys = jax.random.split(jax.random.PRNGKey(7), RUNS)
    xs, ys = jax.vmap(lambda k: aj.simulate(truth(), {}, k, ts))(keys)
    return xs, ys, ts


def within_se(values, target):
    v = np.asarray(values)
    se = v.std(ddof=1) / np.sqrt(v.size)
    assert abs(v.mean() - target) < 3 * se, (v.mean(), target, se)
    return se


def test_sage_husa_running_mean_recovers_constant_R(records):
    xs, ys, ts = records
    res = jax.jit(
        jax.vmap(lambda y: aj.sage_husa(design(), {}, y, ts, forgetting=1.0, estimate_q=False))
    )(ys)
    R_end = res.R[:, -1, 0, 0]
    se = within_se(R_end, R_TRUE)
    assert se < 0.01 * R_TRUE  # converged: a tight estimate, not a wide one that passes
    assert res.q is None and int(res.n_fixed.sum()) < RUNS  # rare early non-PD updates only
    # the state estimate is the KF at the estimated R: its error is consistent late on
    err = np.asarray(res.means[:, -500:, 0] - xs[:, -500:, 0])
    np.testing.assert_allclose(err.var(), np.mean(res.covariances[:, -500:, 0, 0]), rtol=0.05)


def test_sage_husa_with_forgetting_tracks_R(records):
    xs, ys, ts = records
    res = jax.jit(
        jax.vmap(lambda y: aj.sage_husa(design(), {}, y, ts, forgetting=0.998, estimate_q=False))
    )(ys)
    # with forgetting the estimate is a weighted mean of the last ~1/(1 − b) steps: unbiased
    # once the filter has converged, with the SD of a 500-term mean, R √(2/500) per run
    r = np.asarray(res.R[:, -1, 0, 0])
    within_se(r, R_TRUE)
    np.testing.assert_allclose(r.std(ddof=1), R_TRUE * np.sqrt(2 / 500), rtol=0.3)


def test_sage_husa_estimates_q():
    """Joint R and Q: from a process noise ×4 too large, q̂ moves to the truth's 1/4 (the
    joint Sage–Husa estimates are biased while the filter is suboptimal, so only the
    direction and the positivity are checked here: q̂ ends closer to the truth than it started)."""
    ts = jnp.arange(1, T + 1) * 1.0
    _, ys = aj.simulate(truth(), {}, jax.random.PRNGKey(11), ts)
    res = aj.sage_husa(design(4.0), {}, ys, ts, forgetting=1.0)
    q = np.asarray(res.q[:, 0])
    assert np.all(np.isfinite(q)) and np.all(q >= 0)
    assert abs(np.log(q[-1] / 0.25)) < abs(np.log(1 / 0.25))


def test_covariance_matching_recovers_R(records):
    xs, ys, ts = records
    res = jax.jit(
        jax.vmap(
            lambda y: aj.covariance_matching(design(), {}, y, ts, window=500, estimate_q=False)
        )
    )(ys)
    r = np.asarray(res.R[:, -1, 0, 0])
    within_se(r, R_TRUE)
    np.testing.assert_allclose(r.std(ddof=1), R_TRUE * np.sqrt(2 / 500), rtol=0.3)


def test_covariance_matching_Q_is_unbiased_at_the_truth(records):
    """Myers–Tapley Q from q_j = K_j e_j: cov(q_j) = P_{j|j−1} − P_j for the optimal filter, so
    at the true R and Q the window estimate of the variance scale is unbiased for 1 (from a
    wrong start it moves towards the truth only over several windows: the estimate is biased
    towards the filter's own Q while its gain is suboptimal)."""
    xs, ys, ts = records
    res = jax.jit(
        jax.vmap(lambda y: aj.covariance_matching(design(1.0), {}, y, ts, window=500, R0=R_TRUE))
    )(ys)
    within_se(res.q[:, -1, 0], 1.0)
    within_se(res.R[:, -1, 0, 0], R_TRUE)


def test_covariance_matching_window_is_a_window():
    """With window N the estimate at step i uses only steps i−N+1..i: a record whose noise
    changes halfway is tracked after N more steps."""
    ts = jnp.arange(1, 4001) * 1.0
    model = aj.RandomWalk(SIGMA_W) + aj.WhiteNoise(SIGMA_V)
    _, y1 = aj.simulate(model, {}, jax.random.PRNGKey(1), ts)
    _, y2 = aj.simulate(
        aj.RandomWalk(SIGMA_W) + aj.WhiteNoise(2 * SIGMA_V), {}, jax.random.PRNGKey(2), ts
    )
    ys = jnp.concatenate([y1[:2000], y2[2000:] - y2[1999] + y1[1999]])
    res = aj.covariance_matching(model, {}, ys, ts, window=500, estimate_q=False)
    r = np.asarray(res.R[:, 0, 0])
    se = R_TRUE * np.sqrt(2 / 500)
    assert abs(r[1999] - R_TRUE) < 4 * se
    assert abs(r[-1] - 4 * R_TRUE) < 4 * 4 * se


def test_vb_akf_recovers_R_and_its_sd_is_calibrated(records):
    xs, ys, ts = records
    # a vague prior (α0 = 0.01): its pull (β0 − α0 R)/(α0 + T/2) is 1e-5 R
    res = jax.jit(jax.vmap(lambda y: aj.vb_akf(design(), {}, y, ts, alpha0=0.01)))(ys)
    R_end = np.asarray(res.R[:, -1, 0, 0])
    within_se(R_end, R_TRUE)
    sd = np.asarray(res.R_sd[:, -1, 0])
    z = (R_end - R_TRUE) / sd
    # RMS z = 1 within its Monte Carlo interval (z² ~ χ²₁: SE of mean z² is √(2/runs))
    assert abs(np.mean(z**2) - 1) < 3 * np.sqrt(2 / RUNS)
    assert np.all(np.isinf(res.R_sd[:, 0]))  # α ≤ 2 at the start: no finite SD yet


def test_missing_measurements_are_skipped():
    ts = jnp.arange(1, 201) * 1.0
    _, ys = aj.simulate(truth(), {}, jax.random.PRNGKey(3), ts)
    ys_nan = ys.at[50:60].set(jnp.nan)
    for f in (aj.sage_husa, aj.covariance_matching, aj.vb_akf):
        res = f(design(), {}, ys_nan, ts)
        assert np.all(np.isfinite(res.means)) and np.all(np.isfinite(res.R))
        np.testing.assert_array_equal(res.R[50:60], jnp.broadcast_to(res.R[49], (10, 1, 1)))


def test_result_codes_report_corrections_and_nonfinite_values():
    """`result` is successful on clean data, `corrected` exactly when n_fixed > 0, and
    `nonfinite` when an infinite measurement poisons the state (not a silent NaN)."""
    ts = jnp.arange(1, 201) * 1.0
    _, ys = aj.simulate(truth(), {}, jax.random.PRNGKey(5), ts)
    codes = {}
    for f in (aj.sage_husa, aj.covariance_matching, aj.vb_akf):
        res = f(design(), {}, ys, ts)
        want = aj.Result.corrected if int(res.n_fixed) > 0 else aj.Result.successful
        assert res.result == want, (f.__name__, res.n_fixed)
        codes[f.__name__] = res.result
        bad = f(design(), {}, ys.at[100].set(jnp.inf), ts)
        assert not np.all(np.isfinite(bad.means))
        assert bad.result == aj.Result.nonfinite, f.__name__
    assert codes["vb_akf"] == aj.Result.successful  # VB never needs a correction


def test_float32_and_bad_options():
    """float32 against float64 over 200 steps: the length (and options) of
    `test_missing_measurements_are_skipped`, so the float64 runs reuse its compiled filters."""
    ts = jnp.arange(1, 201) * 1.0
    _, ys = aj.simulate(truth(), {}, jax.random.PRNGKey(4), ts)
    ys, ts = ys.astype(jnp.float32), ts.astype(jnp.float32)
    for f in (aj.sage_husa, aj.covariance_matching, aj.vb_akf):
        r32 = f(design(), {}, ys, ts)
        r64 = f(design(), {}, ys.astype(jnp.float64), ts.astype(jnp.float64))
        assert r32.R.dtype == jnp.float32
        np.testing.assert_allclose(r32.R[-1], r64.R[-1], rtol=1e-3)
    with pytest.raises(ValueError, match="forgetting must be in"):
        aj.sage_husa(design(), {}, ys, ts, forgetting=1.5)
    with pytest.raises(ValueError, match="window must be"):
        aj.covariance_matching(design(), {}, ys, ts, window=1)
    with pytest.raises(ValueError, match="rho must be"):
        aj.vb_akf(design(), {}, ys, ts, rho=0.0)
    with pytest.raises(ValueError, match=r"R0 must have shape \(1, 1\)"):
        aj.vb_akf(design(), {}, ys, ts, R0=jnp.eye(2))
