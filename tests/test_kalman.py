"""kalman_filter against independent numpy references (loop filter, dense joint Gaussian)."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import reference as ref

import adaptive_jax as aj

RTOL = 1e-9


def _at(theta, name, t):
    return theta[name][jnp.round(t).astype(jnp.int32)]


# Module-level callables (the same static functions for every case, so jit caches by shape); the
# per-step matrices travel in theta as arrays, indexed by the integer-valued time t.
def _Phi(theta, t):
    return _at(theta, "Phi", t)


def _Gamma(theta, t):
    return _at(theta, "Gamma", t) * theta["g"]


def _H(theta, t):
    return _at(theta, "H", t)


def _Psi(theta, t):
    return _at(theta, "Psi", t)


def _chi(theta, t):
    return _at(theta, "chi", t)


def _x0(theta):
    return theta["x0"] * theta["c"]


def _P0(theta):
    return theta["P0"]


TV_MODEL = aj.LinearGaussian(Phi=_Phi, Gamma=_Gamma, H=_H, Psi=_Psi, x0=_x0, P0=_P0, chi=_chi)


def make_model(rng, n, m, T, q=None, r=None):
    """A random time-varying LinearGaussian (callables of (theta, t)) and its numpy matrices."""
    arrs = ref.random_model_arrays(rng, n, m, q=q, r=r, T=T)
    theta = {"g": 0.8, "c": 1.3, **{k: jnp.asarray(v) for k, v in arrs.items()}}
    mats = dict(
        Phi=list(arrs["Phi"]),
        Gamma=list(arrs["Gamma"] * theta["g"]),
        H=list(arrs["H"]),
        Psi=list(arrs["Psi"]),
        chi=list(arrs["chi"]),
        x0=arrs["x0"] * theta["c"],
        P0=arrs["P0"],
    )
    ts = np.arange(T, dtype=float)
    return TV_MODEL, theta, mats, ts


def draw(rng, mats):
    """One exact draw of y_1:T from the numpy matrices."""
    n = mats["x0"].shape[0]
    L = np.linalg.cholesky(mats["P0"] + 1e-300 * np.eye(n))
    x = mats["x0"] + L @ rng.normal(size=n)
    ys = []
    for Phi, Gamma, H, Psi, chi in zip(
        mats["Phi"], mats["Gamma"], mats["H"], mats["Psi"], mats["chi"], strict=True
    ):
        x = Phi @ x + Gamma @ rng.normal(size=Gamma.shape[1])
        ys.append(H @ x + chi + Psi @ rng.normal(size=Psi.shape[1]))
    return np.array(ys)


def punch_gaps(rng, ys, whole_steps=3, frac=0.25):
    ys = ys.copy()
    T, m = ys.shape
    ys[rng.random((T, m)) < frac] = np.nan
    ys[rng.choice(T, whole_steps, replace=False)] = np.nan
    ys[0] = np.nan  # first step missing entirely
    return ys


def _close(a, b, rtol=RTOL, scale=None):
    a, b = np.asarray(a), np.asarray(b)
    atol = rtol * (np.max(np.abs(b)) if scale is None else scale)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=atol)


CASES = [(1, 1, None, None), (2, 1, 1, 1), (3, 2, 2, 3), (5, 3, 3, 3)]


@pytest.mark.parametrize("gaps", [False, True], ids=["full", "gaps"])
@pytest.mark.parametrize("n,m,q,r", CASES)
def test_matches_loop_filter_and_dense_gaussian(n, m, q, r, gaps):
    rng = np.random.default_rng(100 * n + 10 * m + gaps)
    T = 30
    model, theta, mats, ts = make_model(rng, n, m, T, q, r)
    ys = draw(rng, mats)
    if gaps:
        ys = punch_gaps(rng, ys)
    ll_ref, means_ref, covs_ref = ref.loop_filter(mats, ys)
    ll_dense = ref.dense_loglik(mats, ys)
    np.testing.assert_allclose(ll_ref, ll_dense, rtol=RTOL)  # the two references agree
    for square_root in (False, True):
        res = aj.kalman_filter(
            model, theta, jnp.asarray(ys), jnp.asarray(ts), square_root=square_root
        )
        np.testing.assert_allclose(float(res.log_likelihood), ll_dense, rtol=RTOL)
        _close(res.means, means_ref)
        _close(res.covariances, covs_ref)
        assert res.means.shape == (T, n) and res.covariances.shape == (T, n, n)
        assert res.innovations.shape == (T, m)
        assert res.innovation_covariances.shape == (T, m, m)


def test_all_missing_record_has_zero_loglik_and_pure_prediction():
    rng = np.random.default_rng(7)
    model, theta, mats, ts = make_model(rng, 3, 2, 10)
    ys = np.full((10, 2), np.nan)
    res = aj.kalman_filter(model, theta, ys, ts)
    mx, Px, _, _ = ref.joint_moments(mats)
    assert float(res.log_likelihood) == 0.0
    _close(res.means, mx)
    _close(res.covariances, Px)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_square_root_matches_joseph(seed):
    rng = np.random.default_rng(seed)
    n, m, q, r = CASES[seed + 1]  # shapes shared with the test above (jit cache hits)
    model, theta, mats, ts = make_model(rng, n, m, 30, q, r)
    ys = punch_gaps(rng, draw(rng, mats))
    a = aj.kalman_filter(model, theta, ys, ts)
    b = aj.kalman_filter(model, theta, ys, ts, square_root=True)
    np.testing.assert_allclose(float(a.log_likelihood), float(b.log_likelihood), rtol=RTOL)
    for name in (
        "means",
        "covariances",
        "predicted_means",
        "predicted_covariances",
        "innovations",
        "innovation_covariances",
    ):
        _close(getattr(b, name), getattr(a, name))


def test_singular_initial_covariance_both_paths():
    """P0 singular (a random walk starting at 0): both paths equal the reference."""
    model = aj.RandomConstant(0.5) + aj.RandomWalk(0.1) + aj.WhiteNoise(0.2)
    rng = np.random.default_rng(3)
    ts = np.arange(50.0)
    ys = rng.normal(size=50)
    mats = {
        "Phi": [np.eye(2)] * 50,
        "Gamma": [np.array([[0.0], [0.1]])] * 50,
        "H": [np.ones((1, 2))] * 50,
        "Psi": [np.array([[0.2]])] * 50,
        "chi": [np.zeros(1)] * 50,
        "x0": np.zeros(2),
        "P0": np.diag([0.25, 0.0]),
    }
    ll = ref.dense_loglik(mats, ys[:, None])
    for sr in (False, True):
        np.testing.assert_allclose(
            float(aj.kalman_filter(model, {}, ys, ts, square_root=sr).log_likelihood), ll, rtol=RTOL
        )


def _gyro32(T):
    """Gyro model (bias 0.03 + random walk 1e-4 + white noise 0.002) as explicit float32 arrays."""
    f = np.float32
    model = aj.LinearGaussian(
        Phi=np.eye(2, dtype=f),
        Gamma=np.array([[0.0], [1e-4]], f),
        H=np.ones((1, 2), f),
        Psi=np.array([[0.002]], f),
        x0=np.zeros(2, f),
        P0=np.diag([0.03**2, 0.0]).astype(f),
    )
    rng = np.random.default_rng(0)
    ys = (0.01 + np.cumsum(1e-4 * rng.normal(size=T)) + 0.002 * rng.normal(size=T)).astype(f)
    return model, ys, np.arange(T, dtype=f)


def test_float32_square_root_long_badly_conditioned():
    T = 100_000
    model, ys, ts = _gyro32(T)
    res = aj.kalman_filter(model, {}, jnp.asarray(ys), jnp.asarray(ts), square_root=True)
    assert res.covariances.dtype == jnp.float32
    assert res.log_likelihood.dtype == jnp.float32
    covs = np.asarray(res.covariances, dtype=np.float64)
    assert np.all(np.isfinite(covs)) and np.all(np.isfinite(np.asarray(res.means)))
    assert np.isfinite(float(res.log_likelihood))
    np.testing.assert_array_equal(covs, np.swapaxes(covs, -1, -2))
    eig = np.linalg.eigvalsh(covs[:: T // 1000])
    assert np.all(eig >= -1e-6 * np.max(np.abs(covs), axis=(1, 2))[:: T // 1000, None])
    # the total (bias + drift) variance stays positive and near its float64 value
    tail = 2000
    mats = {
        "Phi": [np.eye(2)] * tail,
        "Gamma": [np.array([[0.0], [1e-4]])] * tail,
        "H": [np.ones((1, 2))] * tail,
        "Psi": [np.array([[0.002]])] * tail,
        "chi": [np.zeros(1)] * tail,
        "x0": np.zeros(2),
        "P0": np.diag([0.03**2, 0.0]),
    }
    ll64, _, covs64 = ref.loop_filter(mats, ys[:tail, None].astype(float))
    np.testing.assert_allclose(
        covs[:tail].sum(axis=(1, 2)), covs64.sum(axis=(1, 2)), rtol=2e-2, atol=1e-12
    )
    res_tail = aj.kalman_filter(model, {}, ys[:tail], ts[:tail], square_root=True)
    np.testing.assert_allclose(float(res_tail.log_likelihood), ll64, rtol=1e-4)


def test_float32_square_root_near_singular_two_state():
    """Two nearly collinear states (a constant observed through almost-equal rows)."""
    f = np.float32
    model = aj.LinearGaussian(
        Phi=np.array([[1.0, 1.0], [0.0, 1.0]], f),
        Gamma=np.array([[0.0], [1e-5]], f),
        H=np.array([[1.0, 0.0]], f),
        Psi=np.array([[1e-3]], f),
        x0=np.zeros(2, f),
        P0=np.diag([1.0, 1.0]).astype(f),
    )
    T = 20_000
    rng = np.random.default_rng(1)
    ys = (0.5 + 0.01 * np.arange(T) + 1e-3 * rng.normal(size=T)).astype(f)
    res = aj.kalman_filter(model, {}, ys, np.arange(T, dtype=f), square_root=True)
    covs = np.asarray(res.covariances, dtype=np.float64)
    assert np.all(np.isfinite(covs)) and np.isfinite(float(res.log_likelihood))
    assert np.all(np.diagonal(covs, axis1=1, axis2=2) >= 0)
    eig = np.linalg.eigvalsh(covs)
    assert np.all(eig >= -1e-6 * np.max(np.abs(covs), axis=(1, 2))[:, None])


def test_nan_in_ys_of_wrong_shape_raises():
    model = aj.RandomWalk(0.1) + aj.WhiteNoise(0.2)
    with pytest.raises(ValueError, match="ys"):
        aj.kalman_filter(model, {}, jnp.zeros((10, 2)), jnp.arange(10.0))
    with pytest.raises(ValueError, match="ys"):
        aj.kalman_filter(model, {}, jnp.zeros((10, 1, 1)), jnp.arange(10.0))
    with pytest.raises(ValueError, match="ys"):
        aj.kalman_filter(model, {}, jnp.zeros((0,)), jnp.arange(0.0))
    with pytest.raises(ValueError, match="ts"):
        aj.kalman_filter(model, {}, jnp.zeros(10), jnp.arange(9.0))


# --------------------------------------------------------------------------------------------
# Autodiff, vmap, jit

GRAD_MODEL = (
    aj.RandomWalk(aj.Param("s"), initial_sigma=0.2)
    + aj.GaussMarkov(0.5, aj.Param("tau"))
    + aj.Harmonic(1.0, 0.3, aj.Param("phase"))
    + aj.WhiteNoise(aj.Param("r"))
)
THETA = {"s": 0.1, "tau": 3.0, "phase": 0.4, "r": 0.3}
T_AD = 40
TS_AD = 0.5 * np.arange(T_AD)


def grad_model_mats(theta, ts):
    """GRAD_MODEL's matrices written out in numpy (uniform steps)."""
    dt = ts[1] - ts[0]
    phi = np.exp(-dt / theta["tau"])
    T = len(ts)
    return dict(
        Phi=[np.diag([1.0, phi])] * T,
        Gamma=[np.diag([theta["s"], 0.5 * np.sqrt(1 - phi**2)])] * T,
        H=[np.ones((1, 2))] * T,
        Psi=[np.array([[theta["r"]]])] * T,
        chi=[np.array([np.cos(0.3 * t + theta["phase"])]) for t in ts],
        x0=np.zeros(2),
        P0=np.diag([0.04, 0.25]),
    )


def _records():
    _, ys = aj.simulate(GRAD_MODEL, THETA, jr.key(5), jnp.asarray(TS_AD))
    ys = np.asarray(ys)[:, 0].copy()
    ys[[4, 17]] = np.nan
    return ys


def _ll(theta, ys, square_root=False):
    return aj.kalman_filter(GRAD_MODEL, theta, ys, TS_AD, square_root=square_root).log_likelihood


def _fd(f, theta, direction, h):
    up = {k: v + h * direction[k] for k, v in theta.items()}
    dn = {k: v - h * direction[k] for k, v in theta.items()}
    return (f(up) - f(dn)) / (2 * h)


def test_reference_agrees_for_grad_model():
    ys = _records()
    ll = ref.dense_loglik(grad_model_mats(THETA, TS_AD), ys[:, None])
    np.testing.assert_allclose(float(_ll(THETA, ys)), ll, rtol=RTOL)


@pytest.mark.parametrize("square_root", [False, True])
def test_grad_theta_matches_finite_differences(square_root):
    ys = _records()
    g = jax.grad(lambda th: _ll(th, ys, square_root))(THETA)

    def ref_ll(th):
        return ref.dense_loglik(grad_model_mats(th, TS_AD), ys[:, None])

    for k in THETA:
        e = {j: float(j == k) for j in THETA}
        fd = _fd(ref_ll, THETA, e, 1e-5 * THETA[k])
        np.testing.assert_allclose(float(g[k]), fd, rtol=1e-6, atol=1e-6, err_msg=k)
    if square_root:
        return
    # jvp along a random direction
    rng = np.random.default_rng(0)
    v = {k: float(rng.normal()) for k in THETA}
    _, tangent = jax.jvp(lambda th: _ll(th, ys, square_root), (THETA,), (v,))
    np.testing.assert_allclose(float(tangent), _fd(ref_ll, THETA, v, 1e-6), rtol=1e-6)
    np.testing.assert_allclose(float(tangent), sum(float(g[k]) * v[k] for k in THETA), rtol=1e-9)


def test_grad_ys_matches_dense_gaussian():
    """d/dy log N(y; mu, Sigma) = -Sigma^-1 (y - mu) on observed entries, 0 on missing ones."""
    ys = _records()
    g = np.asarray(jax.grad(lambda y: _ll(THETA, y))(jnp.asarray(ys)))
    _, _, my, Syy = ref.joint_moments(grad_model_mats(THETA, TS_AD))
    obs = ~np.isnan(ys)
    want = np.zeros_like(ys)
    want[obs] = -np.linalg.solve(Syy[np.ix_(obs, obs)], ys[obs] - my[obs])
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, want, rtol=1e-8, atol=1e-10)


def test_vmap_over_theta_and_ys_equals_loop():
    ys = _records()
    B = 4
    thetas = {
        "s": jnp.linspace(0.05, 0.2, B),
        "tau": jnp.linspace(1.0, 6.0, B),
        "phase": jnp.linspace(-1.0, 1.0, B),
        "r": jnp.linspace(0.2, 0.5, B),
    }
    batched = jax.vmap(lambda th: _ll(th, ys))(thetas)
    for b in range(B):
        th = {k: float(v[b]) for k, v in thetas.items()}
        np.testing.assert_allclose(float(batched[b]), float(_ll(th, ys)), rtol=1e-12)
        want = ref.dense_loglik(grad_model_mats(th, TS_AD), ys[:, None])
        np.testing.assert_allclose(float(batched[b]), want, rtol=RTOL)
    # vmap over records (NaN gaps differ per record)
    yss = np.stack([ys + 0.1 * b for b in range(B)])
    yss[1, 7] = np.nan
    yss[2, :5] = np.nan
    res = jax.vmap(lambda y: aj.kalman_filter(GRAD_MODEL, THETA, y, TS_AD))(jnp.asarray(yss))
    for b in range(B):
        one = aj.kalman_filter(GRAD_MODEL, THETA, yss[b], TS_AD)
        np.testing.assert_allclose(float(res.log_likelihood[b]), float(one.log_likelihood), 1e-12)
        np.testing.assert_allclose(res.means[b], one.means, rtol=1e-12, atol=1e-14)
        want = ref.dense_loglik(grad_model_mats(THETA, TS_AD), yss[b][:, None])
        np.testing.assert_allclose(float(res.log_likelihood[b]), want, rtol=RTOL)


def test_jit_equals_eager():
    """Eager dispatch compiles every primitive, so this is one small array model, T = 4."""
    model = aj.LinearGaussian(
        Phi=np.array([[1.0, 0.5], [0.0, 0.9]]),
        Gamma=np.array([[0.1], [0.2]]),
        H=np.array([[1.0, 0.0]]),
        Psi=np.array([[0.3]]),
        x0=np.zeros(2),
        P0=np.eye(2),
        chi=np.array([0.1]),
    )
    ys = np.array([0.3, np.nan, -0.2, 0.5])
    ts = np.arange(4.0)
    jitted = aj.kalman_filter(model, {}, ys, ts)
    with jax.disable_jit():
        eager = aj.kalman_filter(model, {}, ys, ts)
    np.testing.assert_allclose(float(eager.log_likelihood), float(jitted.log_likelihood), 1e-12)
    np.testing.assert_allclose(eager.means, jitted.means, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(eager.covariances, jitted.covariances, rtol=1e-12, atol=1e-14)
