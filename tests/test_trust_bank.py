"""Bad input is refused by name, numerical failure is reported, diffuse priors stay right.

Each case below was a silent wrong answer, a silent NaN or an obscure crash: the bad input goes
in, and the test asserts the exact refusal (ValueError/TypeError naming the argument, the axis
and the node) or the correct result against an independent reference (closed forms, a dense
joint Gaussian in numpy). The bank problems share one set of hypotheses and record length, so
they compile once.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import adaptive_jax as aj

P = aj.Param
T = 200


# --------------------------------------------------------------------------------------------
# One problem: a Gauss–Markov record that the Gauss–Markov hypothesis wins against a random walk


def rw_model():
    return aj.RandomWalk(P("q")) + aj.WhiteNoise(0.1)


def gm_model():
    return aj.GaussMarkov(P("s"), P("tau")) + aj.WhiteNoise(0.1)


def hypotheses(tau=(2.0, 5.0, 10.0)):
    return [
        aj.Hypothesis(rw_model(), {"q": aj.log_axis(0.1, 2.0, 5)}, name="rw"),
        aj.Hypothesis(gm_model(), {"s": aj.log_axis(0.3, 3.0, 5), "tau": np.array(tau)}, name="gm"),
    ]


@functools.cache
def record():
    ts = np.arange(T, dtype=float)
    _, ys = aj.simulate(gm_model(), {"s": 1.0, "tau": 5.0}, jax.random.key(0), ts)
    ys = np.array(ys[:, 0])
    for a in (ys, ts):
        a.setflags(write=False)  # shared by every test: edit copies only
    return ys, ts


@functools.cache
def tiny():
    """A one-hypothesis, 8-sample problem, four sound nodes (cheap to compile)."""
    model = aj.RandomWalk(P("q")) + aj.WhiteNoise(P("v"))
    h = aj.Hypothesis(model, aj.Nodes({"q": [0.05, 0.1, 0.2, 0.5], "v": [0.1, 0.1, 0.1, 0.1]}))
    ys, ts = record()
    return [h], ys[:8], ts[:8]


BATCH = 16  # records per call of the traced bank: every traced case shares one compile


@functools.cache
def traced_bank():
    """run_bank under jit and vmap over (ys, ts): nothing can be refused by value there, so
    failures must be counted. Called with BATCH records at a time (one compile)."""
    hyps = hypotheses()
    return jax.jit(jax.vmap(lambda ys, ts: aj.run_bank(hyps, ys, ts, save_every=T)))


def run_traced(cases):
    """[(ys, ts), ...] (at most BATCH) through `traced_bank`; the clean record pads the batch."""
    ys0, ts0 = record()
    cases = list(cases) + [(ys0, ts0)] * (BATCH - len(cases))
    r = traced_bank()(jnp.stack([c[0] for c in cases]), jnp.stack([c[1] for c in cases]))
    return r


def test_clean_record_is_decided_for_gauss_markov_also_eagerly():
    ys, ts = record()
    r = run_traced([])
    assert np.all(np.asarray(r.probabilities[:, -1, 1]) > 0.999)
    np.testing.assert_array_equal(r.nonfinite, 0)
    assert not bool(jnp.any(r.failed))
    e = aj.run_bank(hypotheses(), ys, ts, save_every=T)  # the eager path, as the fuzz test runs
    np.testing.assert_allclose(e.probabilities, r.probabilities[0], rtol=1e-12)
    np.testing.assert_array_equal(e.nonfinite, 0)


# --------------------------------------------------------------------------------------------
# 1. Bad times


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda t: t.at[10].set(jnp.nan), r"ts must be finite, got ts\[10\] = nan"),
        (lambda t: t.at[10].set(jnp.inf), r"ts must be finite, got ts\[10\] = inf"),
        (lambda t: t.at[10].set(8.0), r"strictly increasing, got ts\[10\] = 8\.0 after ts\[9\]"),
        (lambda t: t.at[10].set(9.0), r"strictly increasing, got ts\[10\] = 9\.0 after ts\[9\]"),
    ],
)
def test_bad_times_are_refused_by_every_entry_point(edit, match):
    ys, ts = record()
    bad = edit(jnp.asarray(ts))
    with pytest.raises(ValueError, match=match):
        aj.run_bank(hypotheses(), ys, bad)
    with pytest.raises(ValueError, match=match):
        aj.kalman_filter(gm_model(), {"s": 1.0, "tau": 5.0}, ys, bad)
    with pytest.raises(ValueError, match=match):
        aj.simulate(gm_model(), {"s": 1.0, "tau": 5.0}, jax.random.key(0), bad)


def test_continue_bank_refuses_times_before_the_state():
    ys, ts = record()
    state = aj.bank_init(hypotheses(), t0=5.0)
    with pytest.raises(ValueError, match=r"ts\[0\] = 0\.0 must come after the previous time 5"):
        aj.continue_bank(state, ys, ts)
    with pytest.raises(ValueError, match="dts must be"):
        aj.continue_bank(state, ys, ts + 6.0, -np.ones(T))


def test_traced_bad_times_are_counted_not_silently_dropped():
    """Inside jit the NaN time (or a step back) cannot be refused: every Gauss–Markov node
    (Φ = exp(−NaN/τ), Γ = σ√(1 − e^{2/τ})) fails and is counted; what is left is the random
    walk, which never reads Δt, so the count is the only sign (and it is there)."""
    ys, ts = record()
    r = run_traced([(ys, ts.copy()), (ys, np.where(np.arange(T) == 10, np.nan, ts))])
    np.testing.assert_array_equal(r.nonfinite[:2, -1], [[0, 0], [0, 15]])
    back = ts.copy()
    back[10] = 8.0
    r2 = run_traced([(ys, back)])
    assert int(r2.nonfinite[0, -1, 1]) == 15
    assert bool(r.failed[1, -1]) and not bool(r.failed[0, -1])
    assert np.isnan(float(r.theta_mean[1]["tau"][1, -1]))  # NaN, not a confident number


# --------------------------------------------------------------------------------------------
# 1, 3. Grid nodes outside a component's domain, duplicates, priors, fixed names


@pytest.mark.parametrize(
    "model, grid, fixed, match",
    [
        (
            gm_model(),
            {"s": [1.0], "tau": [-1.0, 5.0]},
            None,
            r"grid axis 'tau': node -1 at index 0 is outside the domain of GaussMarkov\.tau "
            r"\(tau > 0\)",
        ),
        (gm_model(), {"s": [1.0], "tau": [0.0]}, None, r"'tau': 0 .*GaussMarkov\.tau"),
        (
            rw_model(),
            {"q": [0.1, -0.5, 0.2]},
            None,
            r"grid axis 'q': node -0.5 at index 1 .*RandomWalk\.sigma \(q >= 0\)",
        ),
        (
            aj.RandomConstant(P("b")) + aj.WhiteNoise(P("b")),
            aj.Nodes({"b": [0.5, -1.0]}),
            None,
            r"grid axis 'b': node -1 at index 1 .*RandomConstant\.sigma",
        ),
        (
            aj.Flicker(P("B"), [1.0, 10.0]) + aj.WhiteNoise(0.1),
            {"B": [-1.0]},
            None,
            r"'B'.*Flicker\.amplitude",
        ),
        (gm_model(), {"s": [1.0]}, {"tau": -2.0}, r"fixed value 'tau': -2 .*GaussMarkov\.tau"),
    ],
)
def test_nodes_outside_the_domain_are_refused(model, grid, fixed, match):
    with pytest.raises(ValueError, match=match):
        aj.Hypothesis(model, grid, fixed=fixed)


def test_tau_node_of_minus_one_cannot_flip_the_decision():
    """The issue's case: one τ = −1 node used to make the bank decide for the random walk."""
    ys, ts = record()
    with pytest.raises(ValueError, match=r"grid axis 'tau': node -1"):
        aj.run_bank(hypotheses(tau=(-1.0, 5.0, 10.0)), ys, ts)


def test_duplicate_nodes_are_refused_unless_the_copy_has_zero_weight():
    m = rw_model()
    with pytest.raises(ValueError, match=r"grid axis 'q' repeats a node: 0.5 at indices 0 and 2"):
        aj.Hypothesis(m, {"q": [0.5, 0.7, 0.5]})
    harm = aj.Harmonic(1.0, 1.0, P("K")) + m
    with pytest.raises(ValueError, match="'K' repeats a node .equal modulo the period 6.28"):
        aj.Hypothesis(harm, {"q": [0.5], "K": [0.0, 1.0, 2 * math.pi]}, circular={"K": 2 * math.pi})
    with pytest.raises(ValueError, match=r"repeats node q=0.1 at indices \[0, 2\]"):
        aj.Hypothesis(m, aj.Nodes({"q": [0.1, 0.2, 0.1]}))
    # padding an explicit list with zero-weight copies (to share compiled shapes) stays allowed
    h = aj.Hypothesis(m, aj.Nodes({"q": [0.1, 0.2, 0.1]}), prior=[math.log(0.5)] * 2 + [-np.inf])
    assert h.num_nodes == 3


def test_callable_priors_that_are_nan_inf_or_not_normalised_are_refused():
    m = rw_model()
    axis = {"q": aj.log_axis(0.1, 1.0, 4)}
    with pytest.raises(ValueError, match=r"prior returned nan at node 3 \(q=1\); 1 of 4"):
        aj.Hypothesis(m, axis, prior=lambda th: jnp.where(th["q"] > 0.5, jnp.nan, 0.0))
    with pytest.raises(ValueError, match=r"prior returned inf at node 0 \(q=0.1\)"):
        aj.Hypothesis(m, axis, prior=lambda th: jnp.where(th["q"] < 0.2, jnp.inf, 0.0))
    with pytest.raises(ValueError, match="−inf .zero density. at every node"):
        aj.Hypothesis(m, axis, prior=lambda th: -jnp.inf * th["q"])
    # log pdf 5 (a forgotten normalisation): Σ pdf × cell volume = e^5 × 1.4 ≈ 208
    with pytest.raises(ValueError, match="mass Σ pdf × cell volume = 207.7 on the grid, > 3"):
        aj.Hypothesis(m, axis, prior=lambda th: 5.0)
    # the normalised log-uniform pdf 1/(q log 10) on [0.1, 1] is accepted; its mass is the
    # quadrature over the cells, which reach half a cell beyond the end nodes
    h = aj.Hypothesis(m, axis, prior=lambda th: -jnp.log(th["q"]) - math.log(math.log(10.0)))
    du = math.log(10.0) / 3
    np.testing.assert_allclose(h.prior_mass, 4 * 2 * math.sinh(du / 2) / math.log(10.0))


def test_unknown_fixed_names_are_refused_but_user_callables_may_read_them():
    with pytest.raises(ValueError, match=r"fixed names \['qq'\] are not parameters of the model"):
        aj.Hypothesis(rw_model(), {"q": [0.1]}, fixed={"qq": 1.0})
    lg = aj.LinearGaussian(
        Phi=np.eye(1),
        Gamma=lambda th, t: jnp.reshape(th["g"], (1, 1)),
        H=np.ones((1, 1)),
        Psi=lambda th, t: jnp.reshape(th["v"], (1, 1)),
        x0=np.zeros(1),
        P0=np.eye(1),
    )
    assert aj.Hypothesis(lg, {"g": [0.1, 0.2]}, fixed={"v": 0.3}).num_nodes == 2


# --------------------------------------------------------------------------------------------
# 2. ±inf and overflow in ys


@pytest.mark.parametrize(
    "bad, dtype, match",
    [
        (np.inf, np.float64, r"ys must be finite or NaN \(missing\), got ys\[50\] = inf"),
        (-np.inf, np.float32, r"got ys\[50\] = -inf"),
        (1e200, np.float64, r"ys\[50\] = 1e\+200 overflows float64"),
        (1e20, np.float32, r"ys\[50\] = 1e\+20 overflows float32"),
    ],
)
def test_infinite_or_overflowing_measurements_are_refused(bad, dtype, match):
    ys, ts = record()
    y = ys.astype(dtype)
    y[50] = bad
    with pytest.raises(ValueError, match=match):
        aj.run_bank(hypotheses(), y, ts.astype(dtype))
    with pytest.raises(ValueError, match=match):
        aj.kalman_filter(rw_model(), {"q": 0.1}, y, ts.astype(dtype))


def test_traced_overflow_is_reported_with_nan_not_zero_plus_minus_zero():
    """One +inf or 1e200 sample inside jit: every node of both hypotheses overflows. The
    counts say so, the probabilities and θ read NaN (they read NaN and 0 ± 0 before); the
    other records of the vmapped batch are untouched."""
    ys, ts = record()
    cases = [(np.where(np.arange(T) == 50, bad, ys), ts) for bad in (np.inf, 1e200, -1e160)]
    r = run_traced(cases)
    np.testing.assert_array_equal(r.nonfinite[:3, -1], [[5, 15]] * 3)
    assert np.all(np.isnan(np.asarray(r.probabilities[:3, -1])))
    for k, name in ((0, "q"), (1, "tau")):
        assert np.all(np.isnan(np.asarray(r.theta_mean[k][name][:3, -1])))
        assert np.all(np.isnan(np.asarray(r.theta_sd[k][name][:3, -1])))
    np.testing.assert_array_equal(r.nonfinite[3:], 0)
    np.testing.assert_allclose(r.probabilities[3:], run_traced([]).probabilities[3:], rtol=1e-12)


# --------------------------------------------------------------------------------------------
# 1. A node that fails at run time is left out and counted


def test_failed_node_is_counted_and_the_rest_is_the_bank_without_it():
    """q = v = 0 gives Λ_1 = 0 (a delta likelihood): that node's log-likelihood is not finite.
    The bank's answer is exactly the bank over the other nodes, and the count says so."""
    (sound,), ys, ts = tiny()
    full = aj.Hypothesis(
        sound.model, aj.Nodes({"q": [0.0, 0.1, 0.2, 0.5], "v": [0.0, 0.1, 0.1, 0.1]})
    )
    # the same shapes (one compile): the failing node swapped for a sound one of weight 0
    lp = [-np.inf] + [-math.log(3)] * 3
    rest = aj.Hypothesis(sound.model, aj.Nodes(sound.nodes()), prior=lp)
    a = aj.run_bank([full], ys, ts, save_every=8)
    b = aj.run_bank([rest], ys, ts, save_every=8)
    np.testing.assert_array_equal(a.nonfinite, [[1]])
    np.testing.assert_array_equal(b.nonfinite, [[0]])
    # uniform priors 1/4 and 1/3: the evidences differ by log(3/4) exactly
    np.testing.assert_allclose(a.log_evidence, b.log_evidence + math.log(3 / 4), rtol=1e-12)
    for k in ("q", "v"):
        np.testing.assert_allclose(a.theta_mean[0][k], b.theta_mean[0][k], rtol=1e-12)
    np.testing.assert_allclose(a.x_mean[0], b.x_mean[0], rtol=1e-12)
    np.testing.assert_allclose(a.x_cov[0], b.x_cov[0], rtol=1e-12)
    with pytest.raises(FloatingPointError, match=r"per hypothesis, 'h0': 1 of 4"):
        aj.run_bank([full], ys, ts, save_every=8, on_nonfinite="raise")
    with pytest.raises(ValueError, match="on_nonfinite must be"):
        aj.run_bank([rest], ys, ts, on_nonfinite="ignore")
    # the streaming summary carries the same count (compiled: op by op it is slow)
    s = eqx.filter_jit(aj.bank_summary)(a.state)
    np.testing.assert_array_equal(s.nonfinite, [1])


def test_failed_nodes_are_counted_alike_on_the_regression_and_general_paths():
    """A trend coefficient c on the mean side takes the regression path; the degenerate
    covariance node (q = v = 0) takes its three mean nodes down with it, on both paths."""
    _, ys, ts = tiny()
    model = aj.Polynomial([P("c")]) + aj.RandomWalk(P("q")) + aj.WhiteNoise(P("v"))
    h = aj.Hypothesis(model, {"q": [0.0, 0.1], "v": [0.0, 0.1], "c": [-1.0, 0.0, 1.0]})
    fast = aj.run_bank([h], ys, ts, save_every=8)
    general = aj.run_bank([h], ys, ts, save_every=8, structure="general")
    assert fast.state.plans[0].kind == "regression"
    np.testing.assert_array_equal(fast.nonfinite, [[3]])
    np.testing.assert_array_equal(general.nonfinite, [[3]])
    np.testing.assert_allclose(fast.log_evidence, general.log_evidence, rtol=1e-10)
    for k in ("q", "v", "c"):
        np.testing.assert_allclose(fast.theta_mean[0][k], general.theta_mean[0][k], rtol=1e-10)
    np.testing.assert_allclose(fast.x_mean[0], general.x_mean[0], rtol=1e-10)


# --------------------------------------------------------------------------------------------
# 4. Diffuse priors: square-root and Joseph forms against closed forms, both precisions


def constant_model(sigma0, sv, dtype):
    """A random constant of prior SD sigma0 seen in white noise sv, as explicit dtype arrays."""
    return aj.LinearGaussian(
        Phi=np.eye(1, dtype=dtype),
        Gamma=np.zeros((1, 0), dtype),
        H=np.ones((1, 1), dtype),
        Psi=np.full((1, 1), sv, dtype),
        x0=np.zeros(1, dtype),
        P0=np.full((1, 1), sigma0**2, dtype),
    )


def constant_reference(y, sigma0, sv):
    """Exact log N(y; 0, sv² I + σ0² 1 1ᵀ) and the posterior mean / variance, cancellation-free:
    yᵀΣ⁻¹y = [Σ(y − ȳ)² + T ȳ² sv²/(sv² + T σ0²)] / sv²."""
    y = np.asarray(y, dtype=np.float64)
    n = y.size
    mean = y.mean()
    a = n * sigma0**2 / sv**2
    quad = (np.sum((y - mean) ** 2) + n * mean**2 / (1 + a)) / sv**2
    logdet = n * math.log(sv**2) + math.log1p(a)
    ll = -0.5 * (quad + logdet + n * math.log(2 * math.pi))
    var = 1 / (1 / sigma0**2 + n / sv**2)
    return ll, var * y.sum() / sv**2, var


@pytest.mark.parametrize(
    "dtype, sigma0, rtol",
    [(np.float32, 1e7, 2e-5), (np.float32, 1e12, 2e-5), (np.float64, 1e15, 1e-10)]
    + [(np.float64, 1e20, 1e-10), (np.float64, 10.0, 1e-10)],
)
@pytest.mark.parametrize("square_root", [True, False])
def test_diffuse_random_constant_matches_closed_form(dtype, sigma0, rtol, square_root):
    rng = np.random.default_rng(7)
    n, sv = 500, 0.1
    y = (3.0 + sv * rng.normal(size=n)).astype(dtype)
    ts = np.arange(n, dtype=dtype)
    res = aj.kalman_filter(constant_model(sigma0, sv, dtype), {}, y, ts, square_root=square_root)
    assert res.log_likelihood.dtype == dtype
    ll, mean, var = constant_reference(y, sigma0, sv)
    np.testing.assert_allclose(float(res.log_likelihood), ll, rtol=rtol)
    np.testing.assert_allclose(float(res.means[-1, 0]), mean, rtol=rtol)
    # the collapse was P = 0 from the first step on: the posterior variance must stay right
    np.testing.assert_allclose(float(res.covariances[-1, 0, 0]), var, rtol=100 * rtol)
    first = 1 / (1 / sigma0**2 + 1 / sv**2)
    np.testing.assert_allclose(float(res.covariances[0, 0, 0]), first, rtol=100 * rtol)


def bias_walk_reference(y, sd, sw, sv):
    """Dense reference for bias (prior SD sd) + random walk (increment sw, x_0 = 0) + white
    noise sv: with the bias integrated out analytically, y ~ N(0, C + sd² 1 1ᵀ), C the
    (well-conditioned) walk-plus-noise covariance, so no huge number enters a matrix."""
    y = np.asarray(y, dtype=np.float64)
    n = y.size
    i = np.arange(1, n + 1)
    C = sw**2 * np.minimum.outer(i, i) + sv**2 * np.eye(n)
    L = np.linalg.cholesky(C)
    one = np.linalg.solve(L, np.ones(n))
    z = np.linalg.solve(L, y)
    a, b = one @ one, one @ z
    resid = z - (b / a) * one  # GLS residual, computed without cancellation
    quad = resid @ resid + (b * b / a) / (1 + sd**2 * a)
    logdet = 2 * np.sum(np.log(np.diag(L))) + math.log1p(sd**2 * a)
    return -0.5 * (quad + logdet + n * math.log(2 * math.pi))


@pytest.mark.parametrize("dtype, sd", [(np.float32, 1e7), (np.float64, 1e15)])
def test_diffuse_bias_plus_random_walk_square_root(dtype, sd):
    """P0 = diag(σ_d², 0), Q = diag(0, σ_w²): singular both, the normal case for a gyro."""
    sw, sv, n = 1e-3, 0.05, 200
    model = aj.LinearGaussian(
        Phi=np.eye(2, dtype=dtype),
        Gamma=np.array([[0.0], [sw]], dtype),
        H=np.ones((1, 2), dtype),
        Psi=np.array([[sv]], dtype),
        x0=np.zeros(2, dtype),
        P0=np.diag([sd**2, 0.0]).astype(dtype),
    )
    rng = np.random.default_rng(11)
    y = (2.0 + np.cumsum(sw * rng.normal(size=n)) + sv * rng.normal(size=n)).astype(dtype)
    want = bias_walk_reference(y, sd, sw, sv)
    for sr in (True, False):
        res = aj.kalman_filter(model, {}, y, np.arange(n, dtype=dtype), square_root=sr)
        got = float(res.log_likelihood)
        np.testing.assert_allclose(got, want, rtol=1e-5 if dtype == np.float32 else 1e-10)
        assert np.all(np.linalg.eigvalsh(np.asarray(res.covariances[1:], float)) > 0)


# --------------------------------------------------------------------------------------------
# 7. simulate: float32 times under x64, 2-D times


def test_simulate_float32_times_under_x64_and_2d_times():
    theta = {"s": 1.0, "tau": 5.0}
    xs, ys = aj.simulate(gm_model(), theta, jax.random.key(1), np.arange(20, dtype=np.float32))
    assert xs.dtype == ys.dtype == jnp.float32 and ys.shape == (20, 1)
    assert np.all(np.isfinite(np.asarray(ys)))
    with pytest.raises(ValueError, match=r"ts must be a non-empty 1-D array of times \(T,\), got "):
        aj.simulate(gm_model(), theta, jax.random.key(1), np.zeros((20, 2)))
    with pytest.raises(TypeError, match="ts must be real numbers, got dtype complex"):
        aj.simulate(gm_model(), theta, jax.random.key(1), np.arange(5) + 0j)


# --------------------------------------------------------------------------------------------
# 5. Fuzz: every call either refuses by name, or returns finite, normalised output, or reports

ARGUMENT_NAMES = ("ys", "ts", "grid", "prior", "fixed", "Nodes", "dts")
FUZZ_T = T  # the record length (and grid sizes) of the module's problem: shared compiles


def _fuzz_case(rng):
    """One random call: (description, thunk). Shapes come from a few sizes to reuse compiles."""
    dtype = [np.float32, np.float64][rng.integers(2)]
    Tn = FUZZ_T
    ts = np.arange(Tn, dtype=float)
    ys = rng.normal(size=Tn)
    what = []
    kind = rng.integers(9)
    if kind == 1:  # non-finite / overflowing samples
        ys[rng.integers(Tn)] = [np.nan, np.inf, -np.inf, 1e200, 1e20][rng.integers(5)]
        what.append("bad ys")
    elif kind == 2:  # bad times
        j = rng.integers(1, Tn)
        ts[j] = [np.nan, np.inf, ts[j - 1], ts[j - 1] - 1.0][rng.integers(4)]
        what.append("bad ts")
    elif kind == 3:  # wrong shapes
        ys = [ys[:, None].repeat(2, 1), ys[:-1], ys[None], ys.reshape(2, -1)][rng.integers(4)]
        what.append(f"ys shape {ys.shape}")
    elif kind == 4:
        ts = [ts[None], ts[:-1], ts.reshape(2, -1)][rng.integers(3)]
        what.append(f"ts shape {ts.shape}")
    elif kind == 5:
        ys = ys + 1j * rng.normal(size=ys.shape)
        what.append("complex ys")
    elif kind == 6:  # gappy data (valid)
        ys[rng.random(Tn) < 0.3] = np.nan
        what.append("gaps")
    # the grid: random values (some outside the domain, duplicated or non-finite), fixed sizes
    q = np.sort(rng.uniform(0.02, 1.0, 5))
    s = np.sort(rng.uniform(0.1, 2.0, 5))
    tau = np.sort(rng.uniform(0.5, 20.0, 3))
    g = rng.integers(8)
    if g == 1:
        q[0] = [-0.1, 0.0, np.nan][rng.integers(3)]
        what.append(f"q node {q[0]}")
    elif g == 2:
        tau[0] = [-1.0, 0.0][rng.integers(2)]
        what.append(f"tau node {tau[0]}")
    elif g == 3:
        q[1] = q[0]
        what.append("duplicate q")
    prior = None
    if rng.integers(6) == 0:
        prior = [lambda th: jnp.nan * th["q"], lambda th: 10.0 + 0 * th["q"]][rng.integers(2)]
        what.append("bad prior")
    fixed = {"zz": 1.0} if rng.integers(12) == 0 else None
    if fixed:
        what.append("unknown fixed name")

    ys = ys.astype(dtype) if ys.dtype != complex else ys
    ts = ts.astype(dtype)

    def bank():
        hyps = [
            aj.Hypothesis(rw_model(), {"q": q}, prior=prior, fixed=fixed, name="rw"),
            aj.Hypothesis(gm_model(), {"s": s, "tau": tau}, name="gm"),
        ]
        return aj.run_bank(hyps, ys, ts)

    return f"{dtype.__name__} {', '.join(what) or 'clean'}", bank, ys, ts


def _refused_by_name(desc, call):
    """Run call(); True if it raised ValueError/TypeError naming an argument, else its value."""
    try:
        return call()
    except (ValueError, TypeError) as err:
        assert any(n in str(err) for n in ARGUMENT_NAMES), f"{desc}: unnamed error {err!r}"
        return True


def test_fuzz_public_entry_points():
    rng = np.random.default_rng(2024)
    refused = ran = 0
    theta = {"s": 1.0, "tau": 5.0}
    for _ in range(48):
        desc, bank, ys, ts = _fuzz_case(rng)
        # one filter and the simulator see the same data and times
        out = _refused_by_name(
            desc, lambda ys=ys, ts=ts: aj.kalman_filter(gm_model(), theta, ys, ts)
        )
        if out is not True:
            assert np.isfinite(float(out.log_likelihood)), f"{desc}: kalman_filter"
        out = _refused_by_name(
            desc, lambda ts=ts: aj.simulate(gm_model(), theta, jax.random.key(0), ts)
        )
        if out is not True:
            assert np.all(np.isfinite(np.asarray(out[1]))) and out[1].dtype == ts.dtype, desc
        r = _refused_by_name(desc, bank)
        if r is True:
            refused += 1
            continue
        ran += 1
        p = np.asarray(r.probabilities, dtype=np.float64)
        if bool(jnp.any(r.failed)):
            continue  # a reported failure (the only way NaN may come out)
        assert np.all(np.isfinite(p)), f"{desc}: NaN probabilities without a reported failure"
        np.testing.assert_allclose(p.sum(-1), 1.0, rtol=1e-5, err_msg=desc)
        for k in range(2):
            for v in r.theta_mean[k].values():
                assert np.all(np.isfinite(np.asarray(v))), desc
    assert refused >= 10 and ran >= 10  # both branches were exercised


def test_fuzz_traced_inputs_report_every_failure():
    """Inside jit nothing is refused by value: NaN probabilities only with a count > 0."""
    rng = np.random.default_rng(5)
    ys0, ts0 = record()
    cases = []
    for _ in range(BATCH):
        ys, ts = ys0.copy(), ts0.copy()
        for _ in range(rng.integers(1, 3)):
            j = rng.integers(1, T)
            if rng.integers(2):
                ys[j] = [np.nan, np.inf, -np.inf, 1e200, 1e155, -1e150][rng.integers(6)]
            else:
                ts[j] = [np.nan, np.inf, -np.inf, ts[j - 1] - 3.0, ts[j - 1]][rng.integers(5)]
        cases.append((ys, ts))
    r = run_traced(cases)
    p = np.asarray(r.probabilities[:, -1])
    failed = np.asarray(r.failed[:, -1])
    assert failed.sum() >= 4
    for b in range(BATCH):
        if not np.all(np.isfinite(p[b])):
            assert failed[b], b
        else:
            np.testing.assert_allclose(p[b].sum(), 1.0, rtol=1e-12)


def test_on_nonfinite_raise_under_jit_and_grad_with_the_default():
    hyps, ys, ts = tiny()
    fn = eqx.filter_jit(lambda y: aj.run_bank(hyps, y, ts, on_nonfinite="raise").probabilities)
    np.testing.assert_allclose(np.asarray(fn(ys)).sum(-1), 1.0, rtol=1e-12)
    with pytest.raises(Exception, match="non-finite log-likelihood at some grid nodes"):
        jax.block_until_ready(fn(jnp.asarray(ys).at[3].set(jnp.inf)))
    # masking failed nodes keeps the evidence differentiable in the data (tests/test_bank.py
    # checks these gradients against finite differences); a failed node stays out of it too
    g = jax.grad(lambda y: aj.run_bank(hyps, y, ts).log_evidence[-1, 0])(jnp.asarray(ys))
    assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
