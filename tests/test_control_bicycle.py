"""control.bicycle: hand-computed steps, a numpy reference rollout, inverse round trips."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax.control import bicycle

L = bicycle.WHEELBASE
DT = 0.5
_step = jax.jit(bicycle.step, static_argnums=2)
_rollout = jax.jit(bicycle.rollout, static_argnums=2)
_inverse = jax.jit(bicycle.inverse, static_argnums=1)


def _np_rollout(state, actions, dt):
    """Independent numpy Euler integration of the bicycle."""
    out = [np.asarray(state, float)]
    for a, phi in actions:
        x, y, th, v, d = out[-1]
        th1 = th + v * np.tan(d) / L * dt
        th1 = (th1 + np.pi) % (2 * np.pi) - np.pi
        out.append(
            np.array(
                [x + v * np.cos(th) * dt, y + v * np.sin(th) * dt, th1, v + a * dt, d + phi * dt]
            )
        )
    return np.stack(out)


def _random_case(seed, t=8):
    rng = np.random.default_rng(seed)
    state = np.array(
        [*rng.normal(0, 5, 2), rng.uniform(-3, 3), rng.uniform(3, 12), rng.uniform(-0.3, 0.3)]
    )
    actions = np.stack([rng.uniform(-0.5, 0.5, t), rng.uniform(-0.05, 0.05, t)], axis=-1)
    return state, actions


def test_step_hand_computed():
    s = _step(jnp.array([0.0, 0.0, 0.0, 10.0, 0.0]), jnp.array([1.0, 0.1]), DT)
    np.testing.assert_allclose(s, [5.0, 0.0, 0.0, 10.5, 0.05], atol=1e-6)
    # heading pi/2, steering atan(0.27): yaw rate v tan(delta) / L = 4 * 0.27 / 2.7 = 0.4 rad/s
    s = _step(jnp.array([1.0, 2.0, np.pi / 2, 4.0, np.arctan(0.27)]), jnp.array([-2.0, 0.0]), 0.25)
    np.testing.assert_allclose(s, [1.0, 3.0, np.pi / 2 + 0.1, 3.5, np.arctan(0.27)], atol=1e-6)


@pytest.mark.parametrize("seed", range(3))
def test_rollout_matches_numpy(seed):
    state, actions = _random_case(seed)
    got = _rollout(jnp.asarray(state), jnp.asarray(actions), DT)
    assert got.shape == (9, 5)
    np.testing.assert_allclose(got, _np_rollout(state, actions, 0.5), atol=1e-4)


@pytest.mark.parametrize("seed", range(3))
def test_inverse_round_trip(seed, x64):
    state, actions = _random_case(seed)
    states = np.asarray(_rollout(jnp.asarray(state), jnp.asarray(actions), DT))
    inv = _inverse(jnp.asarray(states[:, :3]), DT)
    assert inv.states.shape == (8, 5) and inv.actions.shape == (7, 2)
    np.testing.assert_allclose(inv.states, states[:-1], atol=1e-9)
    np.testing.assert_allclose(inv.actions, actions[:-1], atol=1e-9)
    # and forward again: stepping the recovered states with the recovered actions
    again = jax.jit(jax.vmap(lambda s, u: bicycle.step(s, u, DT)))(inv.states[:-1], inv.actions)
    np.testing.assert_allclose(again, states[1:-1], atol=1e-9)


def test_inverse_rigid_motion_invariant(x64):
    state, actions = _random_case(7)
    poses = np.asarray(_rollout(jnp.asarray(state), jnp.asarray(actions), DT))[:, :3]
    c, s = np.cos(1.1), np.sin(1.1)
    moved = np.stack(
        [
            c * poses[:, 0] - s * poses[:, 1] + 3.0,
            s * poses[:, 0] + c * poses[:, 1] - 4.0,
            poses[:, 2] + 1.1,
        ],
        -1,
    )
    a, b = _inverse(jnp.asarray(poses), DT), _inverse(jnp.asarray(moved), DT)
    np.testing.assert_allclose(a.states[:, 3:], b.states[:, 3:], atol=1e-9)
    np.testing.assert_allclose(a.actions, b.actions, atol=1e-9)


def test_inverse_low_speed_guard():
    poses = jnp.zeros((5, 3)).at[:, 2].set(jnp.array([0.0, 0.1, 0.2, 0.2, 0.2]))
    inv = _inverse(poses, DT)
    np.testing.assert_array_equal(inv.states[:, 3:], 0.0)  # parked: v = 0, delta = 0, not NaN
    g = jax.jit(jax.grad(lambda p: jnp.sum(bicycle.inverse(p, DT).states)))(poses)
    assert np.isfinite(np.asarray(g)).all()


def test_contract_jit_vmap_dtype():
    state, actions = _random_case(1)
    s, a = jnp.asarray(state, jnp.float32), jnp.asarray(actions, jnp.float32)
    out = _rollout(s, a, DT)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(_np_rollout(state, actions, DT), out, atol=1e-3)
    batched = jax.jit(jax.vmap(lambda s_, a_: bicycle.rollout(s_, a_, DT)))(
        jnp.stack([s, s]), jnp.stack([a, a])
    )
    np.testing.assert_allclose(batched[1], out, rtol=1e-6)
