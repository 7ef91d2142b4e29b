"""A three-sensor bank (m = 3: Λ factored by Cholesky per node, two noise inputs, gaps in some
components, a χ bias on the grid) against the brute-force loop of independent numpy filters on
every structure, in float64 and float32."""

import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from test_bank import compare_to_reference

import adaptive_jax as aj


def _three_sensor_problem():
    """Two states, three sensors, two noise inputs; grid over the process noise q (enters the
    covariance) and a bias b on sensors 2 and 3 (χ, linear in b); gaps in some components."""

    def Gamma(theta, t, dt):
        q, r = theta["q"], jnp.sqrt(dt)
        return jnp.stack([jnp.stack([q * r, 0.0 * r]), jnp.stack([0.3 * q, 0.2 * r])])

    def regressors(theta, t):
        return jnp.stack([jnp.zeros_like(t), jnp.ones_like(t), 0.5 * jnp.cos(t)])[:, None]

    model = aj.LinearGaussian(
        Phi=lambda theta, t, dt: jnp.array([[1.0, 0.0], [0.0, 0.95]]) + dt * jnp.eye(2, k=1),
        Gamma=Gamma,
        H=jnp.array([[1.0, 0.0], [0.5, 1.0], [1.0, -1.0]]),
        Psi=jnp.array([[0.3, 0.0, 0.0], [0.1, 0.2, 0.0], [0.0, 0.05, 0.4]]),
        x0=jnp.zeros(2),
        P0=jnp.diag(jnp.array([1.0, 0.5])),
        chi=aj.LinearChi(regressors, lambda theta: jnp.reshape(theta["b"], (1,))),
    )
    axes = {"q": aj.log_axis(0.05, 0.5, 4), "b": jnp.linspace(-1.0, 1.0, 5)}
    rng = np.random.default_rng(3)
    ts = np.cumsum(rng.uniform(0.05, 0.15, 60))
    mats = ref.sample_model(model, {"q": jnp.asarray(0.2), "b": jnp.asarray(0.4)}, ts)
    x = rng.standard_normal(2) * np.sqrt(np.diag(mats["P0"]))
    ys = []
    for i in range(len(ts)):
        x = mats["Phi"][i] @ x + mats["Gamma"][i] @ rng.standard_normal(2)
        ys.append(mats["H"][i] @ x + mats["chi"][i] + mats["Psi"][i] @ rng.standard_normal(3))
    ys = np.array(ys)
    ys[5, 1] = ys[17, :2] = ys[30, :] = np.nan
    return model, axes, ys, ts


@pytest.fixture(scope="module")
def three_sensors():
    model, axes, ys, ts = _three_sensor_problem()
    want = ref.bank_reference([dict(model=model, nodes=_product(axes), shape=(4, 5))], ys, ts)
    return model, axes, ys, ts, want


def _product(axes):
    q, b = np.meshgrid(np.asarray(axes["q"]), np.asarray(axes["b"]), indexing="ij")
    return {"q": q.reshape(-1), "b": b.reshape(-1)}


@pytest.mark.parametrize("structure", ["auto", "shared", "general"])
def test_three_sensor_bank_with_gaps_against_the_loop_filters(three_sensors, structure):
    model, axes, ys, ts, want = three_sensors
    hyp = aj.Hypothesis(model, axes)
    r = aj.run_bank([hyp], ys, ts, structure=structure, save_every=7, save_nodes=True)
    idx = np.asarray(r.saved_steps)
    compare_to_reference(r, want, idx)


def test_three_sensor_bank_float32(three_sensors):
    """The general path (every node its own 3×3 Λ factored entry by entry) in float32."""
    model, axes, ys, ts, want = three_sensors
    hyp = aj.Hypothesis(model, axes)
    r = aj.run_bank([hyp], jnp.asarray(ys, jnp.float32), jnp.asarray(ts, jnp.float32),
                    structure="general", save_every=60)  # fmt: skip
    assert r.log_evidence.dtype == jnp.float32
    logZ = float(want["log_evidence"][-1, 0])
    assert abs(float(r.log_evidence[-1, 0]) - logZ) < 1e-4 * max(1.0, abs(logZ))
    np.testing.assert_allclose(r.theta_mean[0]["q"][-1], want["hyps"][0]["theta_mean"]["q"][-1],
                               rtol=1e-4)  # fmt: skip
