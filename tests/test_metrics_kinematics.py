"""Tests for metrics.kinematics: hand-computed cases, a numpy loop reference, invariances."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax.metrics import kinematics

from .helpers import arc, not_real, not_real_params, random_walk

KIN = jax.jit(kinematics)  # one compiled program per shape (eager dispatch is slower here)

DT = 0.5
FIELDS = ("speed", "yaw_rate", "lat_accel", "lon_accel", "yaw_accel", "jerk", "jerk_magnitude")
ORDER = {"speed": 1, "yaw_rate": 1, "lat_accel": 1, "lon_accel": 2, "yaw_accel": 2, "jerk": 3,
         "jerk_magnitude": 3}  # fmt: skip


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def reference(q, dt, valid=None):
    """Independent loop implementation of the issue's definitions (index = latest pose)."""
    q = np.asarray(q, float)
    L = len(q)
    valid = np.ones(L, bool) if valid is None else np.asarray(valid)
    out = {f: np.zeros(L) for f in FIELDS}
    ok = {k: np.zeros(L, bool) for k in (1, 2, 3)}
    for i in range(L):
        for k in (1, 2, 3):
            ok[k][i] = i >= k and all(valid[i - j] for j in range(k + 1))
    for i in range(L):
        if ok[1][i]:
            out["speed"][i] = np.hypot(*(q[i, :2] - q[i - 1, :2])) / dt
            out["yaw_rate"][i] = _wrap(q[i, 2] - q[i - 1, 2]) / dt
            out["lat_accel"][i] = out["speed"][i] * out["yaw_rate"][i]
    acc_mag = np.zeros(L)
    for i in range(L):
        if ok[2][i]:
            out["lon_accel"][i] = (out["speed"][i] - out["speed"][i - 1]) / dt
            out["yaw_accel"][i] = (out["yaw_rate"][i] - out["yaw_rate"][i - 1]) / dt
            acc_mag[i] = np.hypot(out["lon_accel"][i], out["lat_accel"][i])
    for i in range(L):
        if ok[3][i]:
            out["jerk"][i] = (out["lon_accel"][i] - out["lon_accel"][i - 1]) / dt
            out["jerk_magnitude"][i] = (acc_mag[i] - acc_mag[i - 1]) / dt
    return out, ok


def _with_origin(plan):
    return np.concatenate([np.zeros((1, 3)), plan], axis=0)


def test_straight_constant_speed(x64):
    q = _with_origin(arc(6, speed=7.0, yaw_rate=0.0))
    k = KIN(q, DT)
    np.testing.assert_allclose(k.speed[1:], 7.0, rtol=1e-12)
    assert k.speed[0] == 0 and not k.valid_1[0]
    for f in ("yaw_rate", "lat_accel", "lon_accel", "yaw_accel", "jerk", "jerk_magnitude"):
        np.testing.assert_allclose(getattr(k, f), 0.0, atol=1e-12)
    np.testing.assert_array_equal(k.valid_2, np.arange(7) >= 2)
    np.testing.assert_array_equal(k.valid_3, np.arange(7) >= 3)


def test_constant_acceleration_hand_computed(x64):
    # x(t) = 5 t + 0.5 * 1.0 t^2 at t = 0, 0.5, ..., 3: chord speeds 5.25, 5.75, ... exactly
    t = DT * np.arange(7)
    q = np.stack([5 * t + 0.5 * t**2, 0 * t, 0 * t], -1)
    k = KIN(q, DT)
    np.testing.assert_allclose(k.speed[1:], 5.0 + t[1:] - 0.25, rtol=1e-12)
    np.testing.assert_allclose(k.lon_accel[2:], 1.0, rtol=1e-12)
    np.testing.assert_allclose(k.jerk[3:], 0.0, atol=1e-12)
    np.testing.assert_allclose(k.jerk_magnitude[3:], 0.0, atol=1e-12)
    assert k.lon_accel[1] == 0 and k.jerk[2] == 0  # not yet defined at those indices


def test_steady_turn_hand_computed(x64):
    w, v = 0.3, 8.0
    q = _with_origin(arc(6, speed=v, yaw_rate=w))
    k = KIN(q, DT)
    chord_speed = 2 * (v / w) * np.sin(w * DT / 2) / DT  # 7.9925 m/s
    np.testing.assert_allclose(k.speed[1:], chord_speed, rtol=1e-12)
    np.testing.assert_allclose(k.yaw_rate[1:], w, rtol=1e-12)
    np.testing.assert_allclose(k.lat_accel[1:], chord_speed * w, rtol=1e-12)
    np.testing.assert_allclose(k.yaw_accel[2:], 0.0, atol=1e-12)


def test_heading_difference_is_wrapped(x64):
    q = np.array([[0, 0, 3.1], [1, 0, -3.1], [2, 0, 3.1]])
    k = KIN(q, DT)
    np.testing.assert_allclose(k.yaw_rate[1:], np.array([2 * np.pi - 6.2, 6.2 - 2 * np.pi]) / DT)


@pytest.mark.parametrize("seed", range(4))
def test_matches_numpy_reference_with_mask(seed, x64):
    rng = np.random.default_rng(seed)
    q = _with_origin(random_walk(9, seed=seed, jitter=1.5))
    q[:, 2] += rng.uniform(-3, 3, len(q))  # headings all over the circle
    valid = rng.random(len(q)) > 0.25
    q[~valid] = 1e3 * rng.standard_normal((np.sum(~valid), 3))  # garbage in missing rows
    k = KIN(q, DT, valid)
    ref, ok = reference(q, DT, valid)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(k, f), ref[f], rtol=1e-9, atol=1e-9, err_msg=f)
    for order in (1, 2, 3):
        np.testing.assert_array_equal(getattr(k, f"valid_{order}"), ok[order])


def test_batched_jit_and_dtype(dtype):
    qs = np.stack([_with_origin(random_walk(6, seed=s)) for s in range(6)]).reshape(2, 3, 7, 3)
    qs = jnp.asarray(qs, dtype)
    k = jax.jit(kinematics)(qs, DT)
    assert all(getattr(k, f).shape == (2, 3, 7) and getattr(k, f).dtype == qs.dtype for f in FIELDS)
    one = KIN(qs[1, 2], DT)
    tol = 1e-5 if dtype == "float32" else 1e-12
    for f in FIELDS:
        np.testing.assert_allclose(getattr(k, f)[1, 2], getattr(one, f), rtol=tol, atol=tol)


def test_rigid_motion_invariance(x64):
    q = _with_origin(random_walk(8, seed=3))
    a, t = 1.1, np.array([12.0, -4.0])
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = np.concatenate([q[:, :2] @ rot.T + t, q[:, 2:] + a], axis=-1)
    k0, k1 = KIN(q, DT), KIN(moved, DT)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(k1, f), getattr(k0, f), atol=1e-9, err_msg=f)


def test_gradient_finite_on_repeated_pose():
    q = jnp.asarray(_with_origin(arc(5, speed=0.0, yaw_rate=0.0)))  # parked: zero-length steps

    def total(q):
        k = KIN(q, DT)
        return sum(jnp.sum(getattr(k, f) ** 2) for f in FIELDS)

    assert bool(jnp.all(jnp.isfinite(jax.jit(jax.grad(total))(q))))


def test_order_table_matches_masks():
    k = KIN(_with_origin(random_walk(6)), DT)
    for f, order in ORDER.items():
        first = int(np.argmax(np.asarray(getattr(k, f"valid_{order}"))))
        assert first == order, f


# not a real numeric array (eco_jax issue 15): ValueError naming the argument
_POSES = np.cumsum(np.full((7, 3), 0.1), axis=0)
_NOT_REAL = not_real_params(poses=not_real(_POSES), valid=not_real(np.ones(7, bool), mask=True))


@pytest.mark.parametrize("name,value", _NOT_REAL)
def test_not_a_real_numeric_array_raises_naming_the_argument(name, value):
    args = {"poses": _POSES, "dt": DT, "valid": None, name: value}
    with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
        kinematics(args["poses"], args["dt"], args["valid"])


def test_kinematics_still_traces_under_jit():
    k = jax.jit(lambda p: kinematics(p, DT))(jnp.asarray(_POSES))
    np.testing.assert_allclose(k.speed, kinematics(_POSES, DT).speed)
