"""The split-entry small-matrix algebra of the bank's step kernel for small state dimensions
(`adaptive_jax._entries`) against numpy. The kernel itself is checked end to end by the
three-sensor bank (`test_multisensor.py`, two states: stepped on split entries) and the bank
tests."""

import jax.numpy as jnp
import numpy as np
import pytest

from adaptive_jax import _entries as E


def _rng_spd(rng, m, batch):
    A = rng.standard_normal((m, m) + batch)
    return np.einsum("ik...,jk...->ij...", A, A) + m * np.eye(m).reshape((m, m) + (1,) * len(batch))


@pytest.mark.parametrize("m", [1, 2, 3])
def test_spd_inverse_solve_against_numpy(m):
    rng = np.random.default_rng(m)
    S = _rng_spd(rng, m, (5,))
    B = rng.standard_normal((m, 2, 5))
    S_inv, X, logdet = E.spd_inverse_solve(E.split(jnp.asarray(S), 2), E.split(jnp.asarray(B), 2))
    Sn = np.moveaxis(S, -1, 0)
    want_inv = np.linalg.inv(Sn)
    np.testing.assert_allclose(np.moveaxis(np.asarray(E.join(S_inv, 2)), -1, 0), want_inv, 1e-12)
    want_x = np.linalg.solve(Sn, np.moveaxis(B, -1, 0))
    np.testing.assert_allclose(np.moveaxis(np.asarray(E.join(X, 2)), -1, 0), want_x, 1e-12)
    np.testing.assert_allclose(logdet, np.linalg.slogdet(Sn)[1], 1e-12)


def test_products_and_the_round_trip_against_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((3, 4, 6)), rng.standard_normal((4, 2, 6))
    v = rng.standard_normal((4, 6))
    A, Bm = E.split(jnp.asarray(a), 2), E.split(jnp.asarray(b), 2)
    np.testing.assert_allclose(E.join(E.mm(A, Bm), 2), np.einsum("ik...,kj...->ij...", a, b), 1e-13)
    np.testing.assert_allclose(E.join(E.mv(A, E.split(jnp.asarray(v), 1)), 1),
                               np.einsum("ik...,k...->i...", a, v), 1e-13)  # fmt: skip
    np.testing.assert_allclose(E.join(E.tr(A), 2), np.swapaxes(a, 0, 1))
    s = _rng_spd(rng, 3, (6,)) + rng.standard_normal((3, 3, 6))
    np.testing.assert_allclose(E.join(E.sym(E.split(jnp.asarray(s), 2)), 2),
                               0.5 * (s + np.swapaxes(s, 0, 1)), 1e-15)  # fmt: skip
    assert np.array_equal(E.join(A, 2), a)
