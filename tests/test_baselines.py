"""Baselines (running LSQ, Cramér–Rao bounds) against independent numpy references."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import adaptive_jax as aj  # noqa: E402
from adaptive_jax.baselines import (  # noqa: E402
    heading_bound,
    heading_bound_asymptotic,
    running_lsq,
)

D2R = np.pi / 180
# paper's settings (docs/north_finding.md), rates in rad/s
DT = 0.01
OMEGA = 36 * D2R
AMP = 15.041 / 3600 * np.cos(60 * D2R) * D2R
SIGMA_V = 0.002 * D2R
SIGMA_D = 0.03 * D2R
SIGMA_W = 1e-4 * D2R


def _record(T=3000, K=0.7, seed=0, sigma_w=SIGMA_W):
    rng = np.random.default_rng(seed)
    ts = DT * np.arange(1, T + 1)
    xi = np.cumsum(sigma_w * rng.standard_normal(T))
    ys = (
        AMP * np.cos(OMEGA * ts + K)
        + SIGMA_D * rng.standard_normal()
        + xi
        + SIGMA_V * rng.standard_normal(T)
    )
    return ys, ts


def _lsq_reference(ys, ts, omega, i, trend):
    """numpy lstsq on the first i+1 samples (NaN dropped): heading, formal SD, amplitude, β."""
    y, t = ys[: i + 1], ts[: i + 1]
    keep = ~np.isnan(y)
    y, t = y[keep], t[keep]
    cols = [np.cos(omega * t), np.sin(omega * t), np.ones_like(t)] + ([t] if trend else [])
    X = np.stack(cols, axis=1)
    beta, *_ = np.linalg.lstsq(X, y, rcond=None)
    n, p = X.shape
    s2 = np.sum((y - X @ beta) ** 2) / (n - p)
    cov = s2 * np.linalg.inv(X.T @ X)
    a, b = beta[:2]
    g = np.zeros(p)
    g[:2] = [b / (a * a + b * b), -a / (a * a + b * b)]
    return np.arctan2(-b, a), np.sqrt(g @ cov @ g), np.hypot(a, b), beta


STEPS = [120, 437, 1000, 2999]


@pytest.mark.parametrize("trend", [False, True])
def test_running_lsq_matches_lstsq_on_prefix(trend):
    ys, ts = _record()
    res = running_lsq(ys, ts, OMEGA, trend=trend)
    for i in STEPS:
        K, sd, amp, beta = _lsq_reference(ys, ts, OMEGA, i, trend)
        np.testing.assert_allclose(res.heading[i], K, rtol=1e-9)
        np.testing.assert_allclose(res.heading_sd[i], sd, rtol=1e-9)
        np.testing.assert_allclose(res.amplitude[i], amp, rtol=1e-9)
        np.testing.assert_allclose(res.coefficients[i], beta, rtol=1e-8, atol=1e-14)
    # undetermined at the start, determined afterwards
    assert np.isnan(res.heading[0]) and np.isnan(res.heading_sd[2])
    assert np.all(np.isfinite(res.heading[STEPS[0] :]))
    assert np.all((res.heading > -np.pi) & (res.heading <= np.pi) | np.isnan(res.heading))


def test_running_lsq_nan_gaps():
    ys, ts = _record(seed=1)
    ys = ys.copy()
    ys[300:700] = np.nan
    ys[1234] = np.nan
    res = running_lsq(ys, ts, OMEGA, trend=True)
    for i in (299, 500, 699, 700, 1234, 2999):
        K, sd, _, beta = _lsq_reference(ys, ts, OMEGA, i, True)
        np.testing.assert_allclose(res.heading[i], K, rtol=1e-9)
        np.testing.assert_allclose(res.heading_sd[i], sd, rtol=1e-9)
        np.testing.assert_allclose(res.coefficients[i], beta, rtol=1e-8, atol=1e-14)
    # a missing sample changes nothing
    np.testing.assert_array_equal(res.heading[300:700], res.heading[299])
    assert res.result == aj.Result.successful
    # an infinite measurement is not missing: it is reported, not blanked silently
    ys[1500] = np.inf
    assert running_lsq(ys, ts, OMEGA, trend=True).result == aj.Result.nonfinite
    # three measurements cannot determine four coefficients
    assert running_lsq(ys[:3], ts[:3], OMEGA, trend=True).result == aj.Result.undetermined


def test_running_lsq_heading_wraps():
    ts = DT * np.arange(1, 3001)
    for K in (np.pi - 1e-3, -np.pi + 1e-3, 3.0, -2.0):
        ys = AMP * np.cos(OMEGA * ts + K) + 1e-2 * SIGMA_V * np.sin(7 * ts)
        h = running_lsq(ys, ts, OMEGA, trend=False).heading[-1]
        assert -np.pi < h <= np.pi
        assert abs(np.angle(np.exp(1j * (h - K)))) < 1e-3


def test_running_lsq_float32():
    ys, ts = _record(T=30000, seed=2)
    r64 = running_lsq(ys, ts, OMEGA, trend=True)
    r32 = running_lsq(ys.astype(np.float32), ts.astype(np.float32), np.float32(OMEGA), trend=True)
    assert r32.heading.dtype == jnp.float32
    sl = slice(1000, None)  # after the first turn
    assert np.all(np.isfinite(r32.heading[sl])) and np.all(np.isfinite(r32.heading_sd[sl]))
    np.testing.assert_allclose(r32.heading[sl], r64.heading[sl], rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(r32.heading_sd[sl], r64.heading_sd[sl], rtol=1e-2)


def test_running_lsq_vmap_equals_loop():
    recs = [_record(K=K, seed=s) for s, K in enumerate((0.1, 2.0, -1.3))]
    ys = np.stack([r[0] for r in recs])
    ts = recs[0][1]
    f = jax.jit(jax.vmap(lambda y: running_lsq(y, ts, OMEGA, trend=True)))
    batched = f(ys)
    for r in range(len(recs)):
        one = running_lsq(ys[r], ts, OMEGA, trend=True)
        for name in ("heading", "heading_sd", "amplitude", "coefficients", "residual_sd"):
            got, want = getattr(batched, name), getattr(one, name)
            np.testing.assert_allclose(got[r], want, rtol=1e-8, atol=1e-14)
        assert bool((batched.result == aj.Result.successful)[r])
        assert one.result == aj.Result.successful


# --------------------------------------------------------------------------------------------
# bounds


def test_bound_white_noise_closed_form():
    T = 3000  # 30 s = 3 whole turns
    ts = DT * np.arange(1, T + 1)
    turns = np.arange(1000, T + 1, 1000)  # samples ending whole turns
    closed = np.sqrt(2 * SIGMA_V**2 / (turns * AMP**2))
    no_bias = heading_bound(ts, AMP, OMEGA, SIGMA_V, 0.0, 0.0)
    np.testing.assert_allclose(no_bias[turns - 1], closed, rtol=1e-9)
    for bias in (SIGMA_D, np.inf):
        with_bias = heading_bound(ts, AMP, OMEGA, SIGMA_V, 0.0, bias)
        np.testing.assert_allclose(with_bias[turns - 1], closed, rtol=1e-6)
    # diffuse bias: nothing is known from the first sample alone
    assert np.isinf(with_bias[0]) and np.isfinite(with_bias[1])
    # a single K: exact over whole turns as well
    one = heading_bound(ts, AMP, OMEGA, SIGMA_V, 0.0, 0.0, heading=0.4)
    np.testing.assert_allclose(one[turns - 1], closed, rtol=1e-9)
    asym = heading_bound_asymptotic(turns * DT, DT, AMP, OMEGA, SIGMA_V, 0.0)
    np.testing.assert_allclose(asym, closed, rtol=1e-12)


def test_bound_paper_settings():
    ts = DT * np.arange(1, 30001)
    bound = heading_bound(ts, AMP, OMEGA, SIGMA_V, SIGMA_W, SIGMA_D)
    durations = np.array([60.0, 120.0, 300.0])
    got = np.degrees(np.asarray(bound)[np.round(durations / DT).astype(int) - 1])
    asym = np.degrees(heading_bound_asymptotic(durations, DT, AMP, OMEGA, SIGMA_V, SIGMA_W))
    # docs/north_finding.md: about 8.1°, 5.7°, 3.6°; exact Fisher gives 8.06°, 5.69°, 3.59°
    np.testing.assert_allclose(got, [8.1, 5.7, 3.6], rtol=0.1)
    np.testing.assert_allclose(got, [8.0587, 5.6890, 3.5945], rtol=1e-3)
    np.testing.assert_allclose(asym, [8.0323, 5.6797, 3.5922], rtol=1e-3)
    np.testing.assert_allclose(got, asym, rtol=0.01)


def test_bound_float32_and_vmap():
    ts = DT * np.arange(1, 3001)
    b64 = heading_bound(ts, AMP, OMEGA, SIGMA_V, SIGMA_W, SIGMA_D)
    f32 = np.float32
    b32 = heading_bound(
        ts.astype(f32), f32(AMP), f32(OMEGA), f32(SIGMA_V), f32(SIGMA_W), f32(SIGMA_D)
    )
    assert b32.dtype == jnp.float32
    np.testing.assert_allclose(b32[100:], b64[100:], rtol=1e-3)
    sws = jnp.array([0.0, SIGMA_W, 3 * SIGMA_W])
    batched = jax.jit(jax.vmap(lambda sw: heading_bound(ts, AMP, OMEGA, SIGMA_V, sw, SIGMA_D)))(sws)
    for k, sw in enumerate(sws):
        np.testing.assert_allclose(
            batched[k], heading_bound(ts, AMP, OMEGA, SIGMA_V, float(sw), SIGMA_D), rtol=1e-12
        )
    # the default averages the variance over K in [0, π)
    Ks = np.arange(8) * np.pi / 8
    each = np.stack(
        [heading_bound(ts, AMP, OMEGA, SIGMA_V, SIGMA_W, SIGMA_D, heading=K) for K in Ks]
    )
    np.testing.assert_allclose(b64, np.sqrt(np.mean(each**2, axis=0)), rtol=1e-12)


def _dense_fisher(ts, A, omega, K, sv, sw, sd, n):
    """J = μ'ᵀ Σ⁻¹ μ' over the first n samples, Σ = σ_d² 11ᵀ + σ_w² min(i, j) + σ_v² I."""
    idx = np.arange(1, n + 1)
    Sigma = sd**2 + sw**2 * np.minimum.outer(idx, idx) + sv**2 * np.eye(n)
    dmu = -A * np.sin(omega * ts[:n] + K)
    return dmu @ np.linalg.solve(Sigma, dmu), Sigma


@pytest.mark.parametrize("sd", [0.0, 2.0, 1e3])
def test_bound_equals_dense_fisher(sd):
    """The bound at step n uses samples 1..n only: it is computed over 3000 steps (the length,
    and so the compiled bound, of the tests above) and compared on the first T = 200."""
    T = 200
    ts = np.arange(1, 3001) * 1.0
    A, omega, K, sv, sw = 1.5, 2 * np.pi / 50, 0.3, 1.0, 0.3
    bias = np.inf if sd == 1e3 else sd
    bound = np.asarray(heading_bound(ts, A, omega, sv, sw, bias, heading=K))[:T]
    ts = ts[:T]
    for n in (7, 57, 123, 200):
        J, Sigma = _dense_fisher(ts, A, omega, K, sv, sw, sd, n)
        np.testing.assert_allclose(bound[n - 1], 1 / np.sqrt(J), rtol=1e-5 if sd == 1e3 else 1e-9)
        if n == T:
            # J = E[−∂²log L/∂K²]: at y = μ(K₀) the Hessian of log L is exactly −J; check it by
            # central finite differences of the Gaussian log-likelihood
            Sinv = np.linalg.inv(Sigma)
            y = A * np.cos(omega * ts + K)

            def loglik(k, y=y, Sinv=Sinv):
                e = y - A * np.cos(omega * ts + k)
                return -0.5 * e @ Sinv @ e

            h = 1e-3
            hess = (loglik(K + h) - 2 * loglik(K) + loglik(K - h)) / h**2
            np.testing.assert_allclose(-hess, J, rtol=1e-5)


def test_signal_parameter_bound_equals_dense_fisher_under_a_markov_drift():
    """The general bound (Kalman innovations of ∂μ/∂K) against J = μ'ᵀ Σ⁻¹ μ' with the dense
    covariance of bias + stationary Gauss–Markov drift + white noise, and its refusal of a
    parameter that enters the covariance."""
    T, A, omega, K, sv, sd, sm, tau = 120, 1.5, 2 * np.pi / 50, 0.3, 1.0, 2.0, 0.8, 7.0
    ts = np.arange(1, T + 1) * 1.0
    model = (
        aj.Harmonic(A, omega, aj.Param("K"))
        + aj.RandomConstant(sd)
        + aj.GaussMarkov(sm, aj.Param("tau"))
        + aj.WhiteNoise(sv)
    )
    bound = np.asarray(aj.baselines.signal_parameter_bound(model, {"tau": tau}, "K", ts, K))
    lag = np.abs(np.subtract.outer(ts, ts))
    Sigma = sd**2 + sm**2 * np.exp(-lag / tau) + sv**2 * np.eye(T)
    dmu = -A * np.sin(omega * ts + K)
    for n in (5, 60, T):
        J = dmu[:n] @ np.linalg.solve(Sigma[:n, :n], dmu[:n])
        np.testing.assert_allclose(bound[n - 1], 1 / np.sqrt(J), rtol=1e-9)
    with pytest.raises(ValueError, match="'tau' enters"):
        aj.baselines.signal_parameter_bound(model, {"K": K}, "tau", ts, tau)
