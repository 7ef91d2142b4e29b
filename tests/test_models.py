"""Models: composition, exact discretisation, simulate's moments, input validation."""

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest
import reference as ref
import scipy.linalg

import adaptive_jax as aj

# --------------------------------------------------------------------------------------------
# Composition equals the same model handwritten as one LinearGaussian

A, W, PH = 0.7, 0.4, 0.3  # harmonic
S_RC, MEAN_RC, S_RW, S_RW0, S_GM, TAU, S_WN = 0.5, 0.2, 0.05, 0.1, 0.3, 5.0, 0.2
DT = 0.5


def composed(phase=PH):
    return (
        aj.Harmonic(A, W, phase)
        + aj.RandomConstant(S_RC, MEAN_RC)
        + aj.RandomWalk(S_RW, initial_sigma=S_RW0)
        + aj.GaussMarkov(S_GM, TAU)
        + aj.WhiteNoise(S_WN)
    )


def handwritten_numpy():
    phi = np.exp(-DT / TAU)
    return dict(
        Phi=np.diag([1.0, 1.0, phi]),
        Gamma=np.array([[0.0, 0.0], [S_RW, 0.0], [0.0, S_GM * np.sqrt(1 - phi**2)]]),
        H=np.ones((1, 3)),
        Psi=np.array([[S_WN]]),
        x0=np.array([MEAN_RC, 0.0, 0.0]),
        P0=np.diag([S_RC**2, S_RW0**2, S_GM**2]),
    )


def handwritten():
    d = handwritten_numpy()
    return aj.LinearGaussian(
        Phi=d["Phi"],
        Gamma=d["Gamma"],
        H=d["H"],
        Psi=d["Psi"],
        x0=d["x0"],
        P0=d["P0"],
        chi=_hand_chi,
    )


def _hand_chi(theta, t):
    return jnp.reshape(A * jnp.cos(W * t + PH), (1,))


def test_sum_flattens_and_orders_components():
    model = composed()
    assert isinstance(model, aj.Sum)
    assert [type(c).__name__ for c in model.components] == [
        "Harmonic",
        "RandomConstant",
        "RandomWalk",
        "GaussMarkov",
        "WhiteNoise",
    ]
    assert model.dims({}) == {"n": 3, "q": 2, "m": 1, "r": 1}
    assert model.check({}) == {"n": 3, "q": 2, "m": 1, "r": 1}


def test_composition_matrices_equal_handwritten():
    model, hand = composed(), handwritten_numpy()
    for t in (0.0, 1.5, 7.25):
        Phi, Gamma = model.transition({}, jnp.asarray(t), jnp.asarray(DT))
        H, Psi = model.observation({}, t)
        np.testing.assert_allclose(Phi, hand["Phi"], rtol=1e-14)
        np.testing.assert_allclose(Gamma, hand["Gamma"], rtol=1e-14)
        np.testing.assert_allclose(H, hand["H"])
        np.testing.assert_allclose(Psi, hand["Psi"])
        np.testing.assert_allclose(model.chi({}, t), [A * np.cos(W * t + PH)], rtol=1e-14)
        B, g = model.linear_chi()
        np.testing.assert_allclose(B({}, t) @ g({}), [A * np.cos(W * t + PH)], rtol=1e-14)
    x0, P0 = model.initial({})
    np.testing.assert_allclose(x0, hand["x0"])
    np.testing.assert_allclose(P0, hand["P0"], rtol=1e-14)


def test_composition_loglik_equals_handwritten_and_dense():
    T = 60
    ts = DT * np.arange(T) + 1.0
    rng = np.random.default_rng(0)
    ys = (MEAN_RC + A * np.cos(W * ts + PH) + 0.3 * rng.normal(size=T))[:, None]
    ys[[3, 10, 11]] = np.nan
    hand = handwritten_numpy()
    mats = {k: [hand[k]] * T for k in ("Phi", "Gamma", "H", "Psi")}
    mats.update(x0=hand["x0"], P0=hand["P0"], chi=[np.array([A * np.cos(W * t + PH)]) for t in ts])
    ll_dense = ref.dense_loglik(mats, ys)
    ll_sum = aj.kalman_filter(composed(), {}, ys, ts).log_likelihood
    np.testing.assert_allclose(float(ll_sum), ll_dense, rtol=1e-9)
    ll_hand = aj.kalman_filter(handwritten(), {}, ys, ts).log_likelihood
    np.testing.assert_allclose(float(ll_hand), ll_dense, rtol=1e-9)


def test_polynomial_chi_and_params():
    model = aj.Polynomial([1.0, aj.Param("b"), 0.5]) + aj.WhiteNoise(1.0)
    t = 3.0
    np.testing.assert_allclose(model.chi({"b": -2.0}, t), [1.0 - 2.0 * t + 0.5 * t**2])


# --------------------------------------------------------------------------------------------
# GaussMarkov: exact discretisation of dx = -x/tau dt + sigma sqrt(2/tau) dW


@pytest.mark.parametrize("dt", [1e-6, 0.01, 0.7, 3.0, 40.0])
@pytest.mark.parametrize("tau", [0.5, 10.0])
def test_gauss_markov_matches_van_loan(dt, tau):
    sigma = 0.3
    F = np.array([[-1.0 / tau]])
    Qc = np.array([[2 * sigma**2 / tau]])
    # Van Loan: expm([[-F, Qc], [0, F^T]] dt) = [[., Phi^-1 Qd], [0, Phi^T]]
    M = np.block([[-F, Qc], [np.zeros((1, 1)), F.T]]) * dt
    E = scipy.linalg.expm(M)
    Phi = E[1:, 1:].T
    Qd = Phi @ E[:1, 1:]
    np.testing.assert_allclose(Phi, scipy.linalg.expm(F * dt), rtol=1e-11)
    model = aj.GaussMarkov(sigma, tau)
    Phi_m, Gamma_m = model.transition({}, jnp.asarray(0.0), jnp.asarray(dt))
    np.testing.assert_allclose(Phi_m, Phi, rtol=1e-12)
    np.testing.assert_allclose(Gamma_m @ Gamma_m.T, Qd, rtol=1e-9)
    # stationarity: the initial variance is the stationary one
    _, P0 = model.initial({})
    np.testing.assert_allclose(Phi * sigma**2 * Phi + Qd, P0, rtol=1e-9)


# --------------------------------------------------------------------------------------------
# simulate's sample moments match the exact moments


def test_simulate_moments():
    model = (
        aj.Harmonic(0.5, 1.1, 0.2)
        + aj.RandomConstant(0.4, 1.0)
        + aj.RandomWalk(aj.Param("s"), initial_sigma=0.2)
        + aj.GaussMarkov(0.6, aj.Param("tau"))
        + aj.WhiteNoise(0.3)
    )
    theta = {"s": 0.15, "tau": 2.0}
    ts = np.concatenate([[0.0], np.cumsum(np.linspace(0.2, 1.0, 24))])  # non-uniform steps
    N = 4000
    keys = jr.split(jr.key(1), N)
    xs, ys = jax.vmap(lambda k: aj.simulate(model, theta, k, jnp.asarray(ts)))(keys)
    xs, ys = np.asarray(xs), np.asarray(ys)
    assert xs.shape == (N, len(ts), 3) and ys.shape == (N, len(ts), 1)

    # exact moments, propagated in numpy from the model's matrices
    phi = np.exp(-ref.time_steps(ts) / 2.0)
    T = len(ts)
    mats = dict(
        Phi=[np.diag([1.0, 1.0, p]) for p in phi],
        Gamma=[np.array([[0, 0], [0.15, 0], [0, 0.6 * np.sqrt(1 - p**2)]]) for p in phi],
        H=[np.ones((1, 3))] * T,
        Psi=[np.array([[0.3]])] * T,
        chi=[np.array([0.5 * np.cos(1.1 * t + 0.2)]) for t in ts],
        x0=np.array([1.0, 0.0, 0.0]),
        P0=np.diag([0.16, 0.04, 0.36]),
    )
    mx, Px, my, Syy = ref.joint_moments(mats)
    Z = 5.0
    for i in (0, 7, T - 1):
        mean = xs[:, i].mean(0)
        se = np.sqrt(np.diag(Px[i]) / N)
        assert np.all(np.abs(mean - mx[i]) < Z * se), (i, mean, mx[i])
        cov = np.cov(xs[:, i].T)
        se_cov = np.sqrt((np.outer(np.diag(Px[i]), np.diag(Px[i])) + Px[i] ** 2) / N)
        assert np.all(np.abs(cov - Px[i]) < Z * se_cov), (i, cov, Px[i])
    # measurements: means at each time, covariance between a few pairs of times
    y = ys[:, :, 0]
    sd = np.sqrt(np.diag(Syy))
    assert np.all(np.abs(y.mean(0) - my) < Z * sd / np.sqrt(N))
    idx = [0, 5, 12, T - 1]
    cov = np.cov(y[:, idx].T)
    S = Syy[np.ix_(idx, idx)]
    se_cov = np.sqrt((np.outer(np.diag(S), np.diag(S)) + S**2) / N)
    assert np.all(np.abs(cov - S) < Z * se_cov)


def test_simulate_is_deterministic_in_key_and_dtype():
    model = aj.RandomWalk(0.1) + aj.WhiteNoise(0.2)
    ts = jnp.arange(10.0)
    a = aj.simulate(model, {}, jr.key(3), ts)
    b = aj.simulate(model, {}, jr.key(3), ts)
    np.testing.assert_array_equal(a[1], b[1])
    assert a[0].dtype == jnp.float64


# --------------------------------------------------------------------------------------------
# Bad inputs


def _lg(**kw):
    d = dict(
        Phi=np.eye(2),
        Gamma=np.eye(2),
        H=np.ones((1, 2)),
        Psi=np.ones((1, 1)),
        x0=np.zeros(2),
        P0=np.eye(2),
        chi=np.zeros(1),
    )
    d.update(kw)
    return aj.LinearGaussian(**d)


@pytest.mark.parametrize(
    "kw,name",
    [
        (dict(Phi=np.eye(3)), "Phi"),
        (dict(Phi=np.ones((2, 3))), "Phi"),
        (dict(Phi=np.ones((2, 2, 2))), "Phi"),
        (dict(Phi=np.array([[1.0, np.nan], [0.0, 1.0]])), "Phi"),
        (dict(Gamma=np.eye(3)), "Gamma"),
        (dict(Gamma=np.ones(2)), "Gamma"),
        (dict(H=np.ones((1, 3))), "H"),
        (dict(Psi=np.ones((2, 1))), "Psi"),
        (dict(chi=np.zeros(2)), "chi"),
        (dict(x0=np.zeros(3)), "x0"),
        (dict(x0=np.zeros((2, 1))), "x0"),
        (dict(P0=np.eye(3)), "P0"),
        (dict(P0=np.array([[1.0, 0.5], [0.0, 1.0]])), "P0"),
        (dict(P0=np.array([[1.0, 0.0], [0.0, -1.0]])), "P0"),
        (dict(P0=np.array([[1.0, 2.0], [2.0, 1.0]])), "P0"),
        (dict(P0=np.array([[1.0, 0.0], [0.0, np.inf]])), "P0"),
    ],
)
def test_linear_gaussian_bad_arrays(kw, name):
    with pytest.raises(ValueError, match=name):
        _lg(**kw)


def test_linear_gaussian_good_arrays_accepted():
    _lg()
    _lg(P0=np.zeros((2, 2)))  # singular PSD is fine


def test_linear_gaussian_bad_callable_shapes_raise_when_evaluated():
    model = _lg(Phi=lambda theta, t: jnp.eye(3))
    with pytest.raises(ValueError, match="Phi"):
        model.check({})
    with pytest.raises(ValueError, match="Phi"):
        aj.kalman_filter(model, {}, jnp.zeros(5), jnp.arange(5.0))
    model = _lg(H=lambda theta, t: jnp.ones((1, 3)))
    with pytest.raises(ValueError, match="H"):
        model.check({})


def test_linear_gaussian_transition_callables_get_dt():
    """Φ(θ, t, Δt), Γ(θ, t, Δt) written by hand equal the built-in GaussMarkov on an irregular
    time grid (its exact discretisation needs Δt); the two-argument form still works."""
    ts = jnp.asarray([0.3, 0.5, 1.4, 1.45, 3.0, 3.2])
    ys = jnp.sin(ts)[:, None]
    theta = {"tau": 0.7}
    builtin = aj.GaussMarkov(0.4, aj.Param("tau")) + aj.WhiteNoise(0.1)
    by_hand = aj.LinearGaussian(
        Phi=lambda th, t, dt: jnp.exp(-dt / th["tau"]).reshape(1, 1),
        Gamma=lambda th, t, dt: (0.4 * jnp.sqrt(-jnp.expm1(-2 * dt / th["tau"]))).reshape(1, 1),
        H=np.ones((1, 1)),
        Psi=np.full((1, 1), 0.1),
        x0=np.zeros(1),
        P0=np.full((1, 1), 0.16),
    )
    assert by_hand.transition_dt == (True, True)
    a = aj.kalman_filter(builtin, theta, ys, ts)
    b = aj.kalman_filter(by_hand, theta, ys, ts)
    np.testing.assert_allclose(b.log_likelihood, a.log_likelihood, rtol=1e-12)
    np.testing.assert_allclose(b.means, a.means, rtol=1e-12)
    with pytest.raises(ValueError, match="Phi must be a callable"):
        _lg(Phi=lambda th, t, dt, extra: jnp.eye(2))


@pytest.mark.parametrize(
    "make,name",
    [
        (lambda: aj.RandomWalk(-0.1), "sigma"),
        (lambda: aj.RandomWalk(0.1, initial_sigma=-1.0), "initial_sigma"),
        (lambda: aj.RandomConstant(np.inf), "sigma"),
        (lambda: aj.RandomConstant(1.0, mean=np.nan), "mean"),
        (lambda: aj.WhiteNoise(np.nan), "sigma"),
        (lambda: aj.WhiteNoise(-1.0), "sigma"),
        (lambda: aj.GaussMarkov(-1.0, 1.0), "sigma"),
        (lambda: aj.GaussMarkov(1.0, 0.0), "tau"),
        (lambda: aj.GaussMarkov(1.0, -2.0), "tau"),
        (lambda: aj.GaussMarkov(1.0, np.inf), "tau"),
        (lambda: aj.GaussMarkov(1.0, np.ones(2)), "tau"),
        (lambda: aj.Harmonic(1.0, np.nan), "omega"),
        (lambda: aj.Polynomial([1.0, np.inf]), "coefficients"),
        (lambda: aj.Polynomial([]), "coefficients"),
        (lambda: aj.Param(""), "Param"),
    ],
)
def test_component_bad_numbers(make, name):
    with pytest.raises(ValueError, match=name):
        make()


def test_zero_sd_is_allowed():
    aj.RandomWalk(0.0)
    aj.WhiteNoise(0.0)
    aj.GaussMarkov(0.0, 1.0)


def test_missing_param_raises_naming_it():
    model = aj.RandomWalk(aj.Param("drift_sd")) + aj.WhiteNoise(0.1)
    with pytest.raises(ValueError, match="drift_sd"):
        model.transition({}, 0.0, 1.0)
    with pytest.raises(ValueError, match="drift_sd"):
        model.transition({"other": 1.0}, 0.0, 1.0)
    with pytest.raises(ValueError, match="drift_sd"):
        aj.kalman_filter(model, {"other": 1.0}, jnp.zeros(5), jnp.arange(5.0))
    with pytest.raises(ValueError, match="drift_sd"):
        aj.simulate(model, {}, jr.key(0), jnp.arange(5.0))
    assert aj._models.params_of(model) == {"drift_sd"}


def test_sum_rejects_non_models_and_mismatched_m():
    with pytest.raises(ValueError, match="Sum"):
        aj.Sum(aj.WhiteNoise(1.0), 3.0)
    with pytest.raises(ValueError, match="Sum"):
        aj.Sum()
    two = aj.LinearGaussian(
        np.eye(1), np.eye(1), np.ones((2, 1)), np.eye(2), np.zeros(1), np.eye(1)
    )
    with pytest.raises(ValueError, match="measurement dim"):
        (two + aj.WhiteNoise(1.0)).observation({}, 0.0)


# --------------------------------------------------------------------------------------------
# Flicker: a fixed sum of Gauss–Markov terms with one amplitude


def test_flicker_matrices_and_loglik_against_numpy():
    taus = np.array([2.0, 20.0, 200.0])
    B, dt = 0.3, 0.5
    model = aj.Flicker(aj.Param("b"), taus) + aj.WhiteNoise(0.2)
    # handwritten: variances B² Δ_k/π with Δ = ln 10 for every term (geometric τ)
    var = B**2 * np.log(10.0) / np.pi * np.ones(3)
    phi = np.exp(-dt / taus)
    mats = dict(
        Phi=np.diag(phi),
        Gamma=np.diag(np.sqrt(var * (1 - phi**2))),
        H=np.ones((1, 3)),
        Psi=np.array([[0.2]]),
        x0=np.zeros(3),
        P0=np.diag(var),
    )
    Phi, Gamma = model.transition({"b": B}, jnp.asarray(0.0), jnp.asarray(dt))
    np.testing.assert_allclose(Phi, mats["Phi"], rtol=1e-12)
    np.testing.assert_allclose(Gamma @ Gamma.T, mats["Gamma"] @ mats["Gamma"].T, rtol=1e-12)
    np.testing.assert_allclose(model.initial({"b": B})[1], mats["P0"], rtol=1e-12)
    ts = np.arange(1, 41) * dt
    T = len(ts)
    ys = np.random.default_rng(0).normal(size=(T, 1))
    seq = {k: [mats[k]] * T for k in ("Phi", "Gamma", "H", "Psi")}
    seq.update(x0=mats["x0"], P0=mats["P0"], chi=[np.zeros(1)] * T)
    ll, means, _ = ref.loop_filter(seq, ys)
    got = aj.kalman_filter(model, {"b": B}, jnp.asarray(ys), jnp.asarray(ts))
    np.testing.assert_allclose(float(got.log_likelihood), ll, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(got.means), means, rtol=1e-8, atol=1e-12)


def test_flicker_spectrum_and_allan_floor():
    """Rate spectrum ≈ B²/(2π f) (two-sided, IEEE Std 952) inside the band and the Allan
    deviation floor ≈ B √(2 ln 2/π): the published flicker values, to the band's ripple."""
    from adaptive_jax import identify as idn

    taus = tuple(np.geomspace(10.0, 1e5, 5))
    B, f = 0.01, 1.0
    fr = np.geomspace(1 / (2 * np.pi * 3e4), 1 / (2 * np.pi * 30), 40)  # Hz, inside the band
    om = 2 * np.pi * fr / f
    per_sample = idn._spectrum("FL", (B, taus), f, om)  # variance = ∫ S dω/2π over (−π, π)
    two_sided_hz = per_sample / f  # variance = ∫ S_Hz dν over (−f/2, f/2)  (IEEE Std 952)
    np.testing.assert_allclose(two_sided_hz, B**2 / (2 * np.pi * fr), rtol=0.15)
    t = [100.0, 300.0, 1000.0, 3000.0]
    adev = idn.theoretical_adev("FL", {"b_fl": B}, f, t, flicker_taus=taus)
    np.testing.assert_allclose(adev, B * np.sqrt(2 * np.log(2) / np.pi), rtol=0.03)


@pytest.mark.parametrize("taus", [[1.0], [2.0, 1.0], [1.0, np.inf], [0.0, 1.0]])
def test_flicker_bad_taus(taus):
    with pytest.raises(ValueError, match="taus"):
        aj.Flicker(1.0, taus)
