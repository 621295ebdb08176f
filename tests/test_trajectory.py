import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax import trajectory


def test_wrap_range_and_identity(x64):
    a = np.linspace(-20, 20, 1001)
    w = np.asarray(trajectory.wrap(a))
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert float(trajectory.wrap(np.pi)) == pytest.approx(-np.pi)


def test_headings_hand_computed():
    p = np.array([[1.0, 0.0], [1.0, 1.0], [1.0 + 1e-4, 1.0], [0.0, 1.0], [0.0, 1.0]])
    th = np.asarray(trajectory.headings_from_positions(p))
    # first segment from the origin along +x; then +y; tiny segment inherits +y; then -x; zero
    # segment inherits -x
    np.testing.assert_allclose(th, [0.0, np.pi / 2, np.pi / 2, np.pi, np.pi], atol=1e-12)


def test_headings_first_short_segment_is_zero_and_batched():
    p = np.array([[[0.0, 0.0], [0.0, 0.0], [0.0, 2.0]], [[0.0, 1.0], [1.0, 1.0], [2.0, 1.0]]])
    th = np.asarray(trajectory.headings_from_positions(p))
    np.testing.assert_allclose(th, [[0.0, 0.0, np.pi / 2], [np.pi / 2, 0.0, 0.0]], atol=1e-12)


def test_headings_gradient_finite_on_zero_segments():
    p = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    g = jax.grad(lambda q: jnp.sum(trajectory.headings_from_positions(q)))(p)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_as_poses():
    p = np.array([[1.0, 0.0], [2.0, 1.0], [3.0, 1.0]])
    q = np.asarray(trajectory.as_poses(p))
    assert q.shape == (3, 3)
    np.testing.assert_allclose(q[:, 2], [0.0, np.pi / 4, 0.0], atol=1e-12)
    poses = np.ones((2, 4, 3))
    assert trajectory.as_poses(poses) is not None
    np.testing.assert_array_equal(np.asarray(trajectory.as_poses(poses)), poses)
