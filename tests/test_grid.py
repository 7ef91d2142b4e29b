"""Hypotheses and grids: axis helpers, node order, prior weights (cell volumes), validation."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import adaptive_jax as aj

P = aj.Param


def rw_model():
    return aj.RandomConstant(1.0) + aj.RandomWalk(P("sw")) + aj.WhiteNoise(P("sv"))


def test_axis_helpers():
    np.testing.assert_allclose(aj.linear_axis(0.0, 1.0, 5), [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(aj.log_axis(1.0, 100.0, 3), [1.0, 10.0, 100.0])
    c = aj.circular_axis(4, period=360.0, offset=10.0)
    np.testing.assert_allclose(c, [10.0, 100.0, 190.0, 280.0])
    assert c.period == 360.0 and aj.circular_axis(3).period == pytest.approx(2 * math.pi)
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="num"):
            aj.linear_axis(0.0, 1.0, bad)
    with pytest.raises(ValueError, match="lo, hi > 0"):
        aj.log_axis(0.0, 1.0, 3)


def test_product_nodes_in_c_order_and_explicit_nodes():
    axes = {"sw": [0.1, 0.2, 0.3], "sv": [1.0, 2.0]}
    h = aj.Hypothesis(rw_model(), axes)
    assert h.shape == (3, 2) and h.num_nodes == 6
    want = ref.product_nodes(axes)
    for k, v in h.nodes().items():
        np.testing.assert_array_equal(v, want[k])
    np.testing.assert_allclose(h.log_prior, np.full(6, -math.log(6)))
    e = aj.Hypothesis(rw_model(), aj.Nodes({"sw": [0.1, 0.2], "sv": [1.0, 3.0]}))
    assert e.shape == (2,) and e.num_nodes == 2
    np.testing.assert_array_equal(e.nodes()["sv"], [1.0, 3.0])
    with pytest.raises(ValueError, match="Nodes"):
        aj.Nodes({"sw": [0.1, 0.2], "sv": [1.0]})


def test_node_layout_against_an_index_loop():
    """`Hypothesis.layout`: covariance-side parameters index the rows, mean-side ones the
    columns (each side in C order of its axes); back to grid order is the inverse; marginals
    are sums over every other axis. Checked entry by entry against loops over grid indices."""
    model = aj.RandomConstant(P("c")) + aj.RandomWalk(P("sw")) + aj.WhiteNoise(P("sv"))
    axes = {"c": [0.5, 2.0], "sw": [0.1, 0.2, 0.3], "sv": [1.0, 2.0, 3.0, 4.0]}
    h = aj.Hypothesis(model, axes)
    lay = h.layout({"c", "sv"})
    assert (lay.cov_axes, lay.mean_axes, lay.Mc, lay.Mm) == ((0, 2), (1,), 8, 3)
    flat = np.arange(24.0)  # value = grid (C-order) index
    want = np.zeros((8, 3))
    for ic in range(2):
        for isw in range(3):
            for iv in range(4):
                want[ic * 4 + iv, isw] = ic * 12 + isw * 4 + iv
    got = np.asarray(lay.to_layout(jnp.asarray(flat)))
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(lay.to_grid_order(jnp.asarray(got)), flat)
    np.testing.assert_array_equal(lay.to_layout(h.nodes()["sv"])[:, 0], np.tile(axes["sv"], 2))
    mu = np.random.default_rng(0).random((8, 3))
    marg = {k: np.zeros(len(v)) for k, v in axes.items()}
    for ic in range(2):
        for isw in range(3):
            for iv in range(4):
                w = mu[ic * 4 + iv, isw]
                marg["c"][ic] += w
                marg["sw"][isw] += w
                marg["sv"][iv] += w
    got = lay.marginals(jnp.asarray(mu))
    assert list(got) == ["c", "sv", "sw"]  # layout order: covariance side first
    for k in axes:
        np.testing.assert_allclose(got[k], marg[k], rtol=1e-14)
    # an explicit list is one node axis: a column when any parameter is on the covariance side
    e = aj.Hypothesis(rw_model(), aj.Nodes({"sw": [0.1, 0.2, 0.4], "sv": [1.0, 3.0, 2.0]}))
    assert (e.layout({"sv"}).Mc, e.layout({"sv"}).Mm) == (3, 1)
    assert (e.layout(set()).Mc, e.layout(set()).Mm) == (1, 3)
    assert e.layout({"sv"}).cov_axes == (0, 1) and e.layout(set()).mean_axes == (0, 1)
    assert e.layout(set()).marginals(jnp.ones((1, 3))) == {}
    np.testing.assert_array_equal(e.layout(set()).to_grid_order(jnp.arange(3.0)[None]), [0, 1, 2])


def test_callable_log_uniform_prior_on_log_axis_gives_equal_weights():
    lo, hi, M = 0.01, 1.0, 7
    h = aj.Hypothesis(
        rw_model(),
        {"sw": aj.log_axis(lo, hi, M)},
        prior=lambda th: -jnp.log(th["sw"]) - math.log(math.log(hi / lo)),  # normalised
        fixed={"sv": 1.0},
    )
    lp = np.asarray(h.log_prior)
    np.testing.assert_allclose(lp, lp[0], rtol=1e-12)
    # pdf × geometric cell width: 1/(σ log(hi/lo)) · σ (e^{du/2} − e^{−du/2}) per node
    du = math.log(hi / lo) / (M - 1)
    want = math.log(2 * math.sinh(du / 2) / math.log(hi / lo))
    np.testing.assert_allclose(lp, want, rtol=1e-12)


def test_callable_prior_weights_are_pdf_times_cell_volume():
    sw = np.array([0.1, 0.2, 0.4, 0.5])  # uneven: arithmetic midpoints, end cells mirrored
    K = aj.circular_axis(6)

    # normalised: N(0.3, 1) in sw times the von Mises density exp(cos K) / (2π I0(1)) in K
    log_norm = 0.5 * math.log(2 * math.pi) + math.log(2 * math.pi * 1.2660658777520082)

    def logpdf(th):
        return -0.5 * (th["sw"] - 0.3) ** 2 + jnp.cos(th["K"]) - log_norm

    model = aj.Harmonic(1.0, 1.0, P("K")) + aj.RandomWalk(P("sw")) + aj.WhiteNoise(0.5)
    h = aj.Hypothesis(model, {"sw": sw, "K": K}, prior=logpdf)
    edges = np.concatenate([[0.05], (sw[1:] + sw[:-1]) / 2, [0.55]])
    width = np.diff(edges)[:, None] * np.full(6, 2 * math.pi / 6)[None, :]
    nodes = ref.product_nodes({"sw": sw, "K": K})
    want = -0.5 * (nodes["sw"] - 0.3) ** 2 + np.cos(nodes["K"]) - log_norm
    want = want + np.log(width.reshape(-1))
    np.testing.assert_allclose(h.log_prior, want, rtol=1e-12)


def test_array_prior_must_normalise():
    axes = {"sw": [0.1, 0.2, 0.3], "sv": [1.0, 2.0]}
    lp = np.log(np.arange(1.0, 7.0))
    good = lp - ref.logsumexp(lp)
    h = aj.Hypothesis(rw_model(), axes, prior=good.reshape(3, 2))  # grid shape is accepted
    np.testing.assert_allclose(h.log_prior, good)
    zero = np.concatenate([[-np.inf], np.log(np.full(5, 0.2))])  # a zero-weight node is fine
    aj.Hypothesis(rw_model(), axes, prior=zero)
    with pytest.raises(ValueError, match="normalise"):
        aj.Hypothesis(rw_model(), axes, prior=lp)
    with pytest.raises(ValueError, match="normalise"):
        aj.Hypothesis(rw_model(), axes, prior=np.full(6, -np.inf))
    with pytest.raises(ValueError, match="shape"):
        aj.Hypothesis(rw_model(), axes, prior=good[:5])
    with pytest.raises(ValueError, match="NaN"):
        aj.Hypothesis(rw_model(), axes, prior=np.where(np.arange(6) == 2, np.nan, good))
    with pytest.raises(ValueError, match="scalar"):
        aj.Hypothesis(rw_model(), axes, prior=lambda th: jnp.zeros(2))


def test_bad_grids_raise_value_error_naming_the_problem():
    m = rw_model()
    with pytest.raises(ValueError, match="at least one parameter axis"):
        aj.Hypothesis(m, {})
    with pytest.raises(ValueError, match="'sw'"):
        aj.Hypothesis(m, {"sw": [], "sv": [1.0]})
    with pytest.raises(ValueError, match="'sv'.*non-empty 1-D"):
        aj.Hypothesis(m, {"sw": [0.1], "sv": [[1.0]]})
    for bad in (np.nan, np.inf):
        with pytest.raises(ValueError, match="'sw' has non-finite"):
            aj.Hypothesis(m, {"sw": [0.1, bad], "sv": [1.0]})
    with pytest.raises(ValueError, match=r"\['sv'\] have no grid axis and no value"):
        aj.Hypothesis(m, {"sw": [0.1]})
    with pytest.raises(ValueError, match=r"\['bogus'\] are not parameters"):
        aj.Hypothesis(m, {"sw": [0.1], "bogus": [1.0]}, fixed={"sv": 1.0})
    with pytest.raises(ValueError, match=r"\['sv'\] are both on the grid and fixed"):
        aj.Hypothesis(m, {"sw": [0.1], "sv": [1.0]}, fixed={"sv": 1.0})
    with pytest.raises(ValueError, match="AbstractModel"):
        aj.Hypothesis("model", {"sw": [0.1]})
    with pytest.raises(ValueError, match="distinct"):  # a callable prior needs cells
        aj.Hypothesis(m, {"sw": [0.1, 0.1], "sv": [1.0]}, prior=lambda th: 0.0)


def test_fixed_values_and_circular_declaration():
    model = aj.Harmonic(1.0, 1.0, P("K")) + aj.RandomWalk(P("sw")) + aj.WhiteNoise(0.5)
    h = aj.Hypothesis(model, {"K": np.arange(4.0) * 90.0}, fixed={"sw": 0.1}, circular={"K": 360})
    assert h.periods == (360.0,) and float(h.fixed["sw"]) == 0.1
    assert aj.Hypothesis(model, {"K": aj.circular_axis(5)}, fixed={"sw": 0.1}).periods[0] == (
        pytest.approx(2 * math.pi)
    )


def test_dependent_params_splits_covariance_and_signal_parameters():
    model = aj.Harmonic(1.0, 1.0, P("K")) + aj.GaussMarkov(P("s"), P("tau")) + aj.WhiteNoise(0.5)
    theta = {"K": 0.0, "s": 1.0, "tau": 2.0}
    t = jnp.zeros(())
    assert aj.dependent_params(lambda th, t: model.transition(th, t, t + 1), theta, t) == {
        "s",
        "tau",
    }
    assert aj.dependent_params(lambda th, t: model.chi(th, t), theta, t) == {"K"}
    assert aj.dependent_params(lambda th: model.initial(th)[1], theta) == {"s"}


def test_generic_model_callables_may_use_grid_parameters():
    def gamma(theta, t):
        return jnp.reshape(theta["q"], (1, 1))

    model = aj.LinearGaussian(
        Phi=jnp.eye(1),
        Gamma=gamma,
        H=jnp.ones((1, 1)),
        Psi=jnp.eye(1),
        x0=jnp.zeros(1),
        P0=jnp.eye(1),
    )
    assert aj.Hypothesis(model, {"q": aj.log_axis(0.1, 1.0, 3)}).num_nodes == 3
    with pytest.raises(ValueError, match=r"\['z'\] are not parameters"):
        aj.Hypothesis(model, {"q": [0.1], "z": [1.0]})
