"""The shared log-space weight arithmetic against scipy and closed forms, float64 and float32."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp as scipy_lse
from scipy.special import softmax

from adaptive_jax._numerics import logsumexp, normalise_log_weights
from adaptive_jax._result import Result, first_failure, hypothesis_index

RNG = np.random.default_rng(0)
# spread over 1500 nats: exp() of the raw values overflows in float64, the shifted form does not
A = np.concatenate([RNG.normal(0, 3, 40) + 700, RNG.normal(0, 3, 40) - 800, [-np.inf]])


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_logsumexp_and_weights_equal_scipy(dtype):
    a = jnp.asarray(A, dtype)
    ref = np.asarray(a, np.float64)  # the reference sees the same (rounded) inputs
    rtol = 1e-13 if dtype == jnp.float64 else 1e-6
    # a weight exp(a − ln Z) inherits the absolute rounding of ln Z (~700 here): float32 ulp
    # at 700 is 6e-5, so the weights are good to ~1e-4 relative there
    wtol = 1e-11 if dtype == jnp.float64 else 2e-4
    got = logsumexp(a)
    assert got.dtype == dtype
    np.testing.assert_allclose(got, scipy_lse(ref), rtol=rtol)
    two = np.stack([ref, ref[::-1]])
    np.testing.assert_allclose(
        logsumexp(jnp.asarray(two, dtype), axis=1), scipy_lse(two, 1), rtol=rtol
    )
    mu, log_z = normalise_log_weights(a)
    np.testing.assert_allclose(mu, softmax(ref), rtol=wtol, atol=1e-30)
    np.testing.assert_allclose(jnp.sum(mu), 1.0, rtol=wtol)
    np.testing.assert_allclose(log_z, scipy_lse(ref), rtol=rtol)
    # d/da log Σ exp a = softmax(a): the shift held out of differentiation changes nothing
    np.testing.assert_allclose(jax.grad(logsumexp)(a), softmax(ref), rtol=wtol, atol=1e-30)


def test_every_term_minus_inf_is_minus_inf_not_nan():
    a = jnp.full(5, -jnp.inf)
    assert logsumexp(a) == -jnp.inf
    g = jax.grad(logsumexp)(a)
    assert np.all(np.isfinite(g)) and np.all(g == 0)
    mu, log_z = normalise_log_weights(a)
    assert log_z == -jnp.inf and np.all(np.isnan(mu))
    mu0, _ = normalise_log_weights(a, fill=0.0)
    assert np.all(mu0 == 0)
    # under jit and vmap too (one row all −inf, one finite)
    rows = jnp.stack([a, jnp.zeros(5)])
    out = jax.jit(jax.vmap(logsumexp))(rows)
    np.testing.assert_allclose(out, [-np.inf, np.log(5.0)])


def test_result_codes_and_hypothesis_lookup():
    codes = jax.vmap(
        lambda x: first_failure((x > 1, Result.nonfinite), (x > 0, Result.undetermined))
    )(jnp.array([2.0, 0.5, -1.0]))
    assert list(np.asarray(codes == Result.nonfinite)) == [True, False, False]
    assert list(np.asarray(codes == Result.undetermined)) == [False, True, False]
    assert list(np.asarray(codes == Result.successful)) == [False, False, True]
    names = ("wiener", "markov")
    assert hypothesis_index(names, "markov") == 1 == hypothesis_index(names, -1)
    assert hypothesis_index(names, np.int64(0)) == 0
    for bad, msg in (("gm", "no hypothesis 'gm'"), (2, "out of range"), (True, "name or int")):
        with pytest.raises(KeyError, match=msg):
            hypothesis_index(names, bad)
