"""control.ilqr: straight and constant-curvature plans, input limits, descent, numpy references.

All tests share one compiled, vmapped solver over a batch of B = 4 plans of N = 6 waypoints, so
the module compiles once (a few seconds on a loaded 2-core machine), then each test takes ms.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax.control import bicycle, ilqr

from . import helpers

DT = 0.5
N = 6
B = 4
L = bicycle.WHEELBASE
P = ilqr.IlqrParams()


@pytest.fixture(scope="module", autouse=True)
def _compiled():
    """Compile the shared solver once, outside the tests' own timings."""
    _track([helpers.arc(N)], [8.0], [0.0])


@functools.cache
def _solver():
    return jax.jit(jax.vmap(lambda p, v, d: ilqr.track(p, v, d, dt=DT)))


def _track(plans, speeds, steers):
    """Pad to B plans, run the shared compiled solver, return numpy results for the real ones."""
    plans, speeds, steers = np.asarray(plans), np.asarray(speeds, float), np.asarray(steers, float)
    k = len(plans)
    pad = lambda a: np.concatenate([a, np.repeat(a[-1:], B - k, axis=0)])  # noqa: E731
    res = _solver()(jnp.asarray(pad(plans)), jnp.asarray(pad(speeds)), jnp.asarray(pad(steers)))
    return ilqr.IlqrResult(*(np.asarray(a)[:k] for a in res))


def _np_dynamics(s, u):
    """Independent numpy step with nuPlan's clipping; returns (next state, applied input)."""
    a = np.clip(u[0], -P.max_accel, P.max_accel)
    phi = np.clip(u[1], -P.max_steer_rate, P.max_steer_rate)
    x, y, th, v, d = s
    d1 = np.clip(d + phi * DT, -P.max_steer, P.max_steer)
    th1 = (th + v * np.tan(d) / L * DT + np.pi) % (2 * np.pi) - np.pi
    nxt = np.array([x + v * np.cos(th) * DT, y + v * np.sin(th) * DT, th1, v + a * DT, d1])
    return nxt, np.array([a, (d1 - d) / DT])


def _np_cost(states, inputs, plan):
    ref = np.zeros((N + 1, 3))
    ref[1:] = plan[:, :3]
    e = states[:, :3] - ref
    e[:, 2] = (e[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return np.sum(inputs**2 * [1.0, 10.0]) + np.sum(e**2 * [1.0, 1.0, 10.0])


def _bicycle_plan(speed, delta, accel=0.0):
    """A plan the Euler bicycle drives exactly: constant steering, constant acceleration."""
    s = np.array([0.0, 0.0, 0.0, speed, delta])
    states = [s]
    for _ in range(N):
        s, _ = _np_dynamics(s, [accel, 0.0])
        states.append(s)
    return np.stack(states)[1:, :3]


def test_straight_plan_zero_steering():
    plans = [helpers.arc(N, speed=v, yaw_rate=0.0) for v in (2.0, 8.0, 15.0, 8.0)]
    res = _track(plans, [2.0, 8.0, 15.0, 5.0], [0.0] * 4)  # last one starts too slow
    np.testing.assert_array_equal(res.inputs[..., 1], 0.0)
    np.testing.assert_array_equal(res.states[..., 4], 0.0)
    np.testing.assert_allclose(res.states[..., 1], 0.0, atol=1e-12)
    assert res.inputs[3, 0, 0] > 0.5  # it accelerates towards the plan's 8 m/s
    assert np.all(res.converged)


def test_constant_curvature_steady_steering(x64):
    kappas = np.array([0.02, -0.05, 0.08, 0.0])
    speeds = np.array([5.0, 10.0, 7.0, 12.0])
    deltas = np.arctan(L * kappas)
    plans = [_bicycle_plan(v, d) for v, d in zip(speeds, deltas, strict=True)]
    res = _track(plans, speeds, deltas)
    np.testing.assert_allclose(res.states[..., 4], np.repeat(deltas[:, None], N + 1, 1), atol=1e-9)
    np.testing.assert_allclose(res.inputs, 0.0, atol=1e-9)
    np.testing.assert_allclose(res.cost, 0.0, atol=1e-12)


def test_geometric_arc_steers_near_atan_l_kappa():
    # a true circle (not the Euler polygon): mean steering within 30% of atan(L kappa)
    cases = [(8.0, 0.3), (6.0, -0.4), (10.0, 0.2), (12.0, 0.1)]
    plans = [helpers.arc(N, speed=v, yaw_rate=w) for v, w in cases]
    target = np.array([np.arctan(L * w / v) for v, w in cases])
    res = _track(plans, [v for v, _ in cases], target)
    mean = res.states[:, 1:, 4].mean(axis=1)
    np.testing.assert_allclose(mean, target, rtol=0.3)
    assert np.all(np.sign(res.states[:, 1:, 4]) == np.sign(target)[:, None])


def test_limits_respected_and_reached():
    sharp = np.stack(
        [[3, 1, 0.6], [4, 4, 1.4], [3, 7, 2.2], [0, 8, 3.0], [-3, 8, 3.1], [-6, 8, 3.1]]
    )
    stop = np.stack([[2.0 + 0.1 * i, 0.0, 0.0] for i in range(N)])  # 15 m/s -> stop in 2.5 m
    swerve = np.stack([[4.0 * (i + 1), 5.0 * (i > 0), 0.0] for i in range(N)])
    floor = helpers.arc(N, speed=1.0, yaw_rate=-1.0)  # needs |delta| = atan(2.7) > pi/3
    res = _track([sharp, stop, swerve, floor], [8.0, 15.0, 8.0, 1.0], [0.2, 0.0, -0.3, -1.04])
    eps = 8 * np.finfo(res.inputs.dtype).eps  # the applied rate is recomputed from delta
    assert np.all(np.abs(res.inputs[..., 0]) <= P.max_accel + eps)
    assert np.all(np.abs(res.inputs[..., 1]) <= P.max_steer_rate + eps)
    assert np.all(np.abs(res.states[..., 4]) <= P.max_steer + eps)
    # the limits bind (otherwise this test proves nothing)
    np.testing.assert_allclose(np.abs(res.inputs[1, 0, 0]), P.max_accel, rtol=1e-6)
    np.testing.assert_allclose(np.abs(res.inputs[0, 0, 1]), P.max_steer_rate, rtol=1e-6)
    assert np.isclose(np.abs(res.states[3, 1:, 4]), P.max_steer).any()


def test_cost_decreases_from_warm_start():
    plans = [helpers.random_walk(N, seed=s, step=4.0, jitter=1.0) for s in range(B)]
    res = _track(plans, [8.0, 6.0, 9.0, 7.0], [0.0, 0.05, -0.05, 0.1])
    assert np.all(res.cost <= res.initial_cost * (1 + 1e-6))
    assert np.all(res.cost < 0.9 * res.initial_cost)
    assert np.all(res.iterations >= 1) and np.all(
        res.iterations <= ilqr.IlqrConfig().max_iterations
    )


def test_matches_numpy_rollout_and_cost(x64):
    plans = [helpers.random_walk(N, seed=10 + s, step=3.5, jitter=1.2) for s in range(B)]
    speeds, steers = [7.0, 5.0, 8.0, 6.5], [0.0, 0.1, -0.2, 0.05]
    res = _track(plans, speeds, steers)
    for b in range(B):
        s = np.array([0.0, 0.0, 0.0, speeds[b], steers[b]])
        states = [s]
        for u in res.inputs[b]:
            s, applied = _np_dynamics(s, u)
            np.testing.assert_allclose(applied, u, atol=1e-12)  # returned inputs are feasible
            states.append(s)
        np.testing.assert_allclose(res.states[b], np.stack(states), atol=1e-9)
        np.testing.assert_allclose(
            res.cost[b], _np_cost(np.stack(states), res.inputs[b], plans[b]), rtol=1e-10
        )


@pytest.mark.slow  # compiles its own function
def test_solution_is_stationary_when_unconstrained(x64):
    # with no limit active, the converged inputs zero the gradient of J(u) = cost(rollout(u))
    cases = [(8.0, 0.3), (6.0, -0.2), (10.0, 0.05)]
    plans = [helpers.arc(N, speed=v, yaw_rate=w) for v, w in cases] + [
        helpers.random_walk(N, 3, 4.0, 0.3)
    ]
    speeds = np.array([8.0, 6.0, 10.0, 8.0])
    steers = np.array([np.arctan(L * w / v) for v, w in cases] + [0.0])
    res = _track(plans, speeds, steers)
    assert np.all(res.converged)
    for b in range(B):
        assert np.abs(res.inputs[b, :, 1]).max() < P.max_steer_rate - 1e-3
        ref = ilqr.reference_from_plan(jnp.asarray(plans[b]))
        s0 = jnp.array([0.0, 0.0, 0.0, speeds[b], steers[b]])
        J = lambda u: ilqr.tracking_cost(bicycle.rollout(s0, u, DT), u, ref)  # noqa: B023, E731
        g = np.asarray(jax.jit(jax.grad(J))(jnp.asarray(res.inputs[b])))
        assert np.abs(g).max() < 1e-4 * max(1.0, res.cost[b])


@pytest.mark.slow  # compiles its own function
def test_jacobian_matches_autodiff(x64):
    rng = np.random.default_rng(0)
    dyn = jax.jit(lambda s, u: ilqr._dynamics_and_jacobian(s, u, P, DT))
    jac_s = jax.jit(jax.jacfwd(lambda s, u: bicycle.step(s, u, DT)))
    jac_u = jax.jit(jax.jacfwd(lambda s, u: bicycle.step(s, u, DT), argnums=1))
    for _ in range(3):
        s = jnp.asarray([*rng.normal(size=3), rng.uniform(1, 10), rng.uniform(-0.5, 0.5)])
        u = jnp.asarray([rng.uniform(-1, 1), rng.uniform(-0.1, 0.1)])
        _, _, a, b = dyn(s, u)
        np.testing.assert_allclose(a, jac_s(s, u), atol=1e-12)
        np.testing.assert_allclose(b, jac_u(s, u), atol=1e-12)


def test_warm_start_speed_fit_matches_lstsq(x64):
    rng = np.random.default_rng(1)
    disp = rng.uniform(2.0, 5.0, N)
    lam = P.jerk_penalty
    got = np.asarray(jax.jit(lambda d: ilqr._fit_speed(d, DT, lam))(jnp.asarray(disp)))
    # the same regularised problem as one stacked least-squares system
    a = np.tril(np.ones((N, N))) * DT**2
    a[:, 0] = DT
    reg = np.zeros((N - 2, N))
    for i in range(N - 2):
        reg[i, i + 1], reg[i, i + 2] = -1.0, 1.0
    want = np.linalg.lstsq(
        np.vstack([a, np.sqrt(lam) * reg]), np.concatenate([disp, np.zeros(N - 2)]), rcond=None
    )[0]
    np.testing.assert_allclose(got, want, rtol=1e-8)


@pytest.mark.slow  # compiles its own function
def test_warm_start_exact_on_bicycle_plan(x64):
    plan = _bicycle_plan(6.0, np.arctan(L * 0.03), accel=1.0)
    ref = ilqr.reference_from_plan(jnp.asarray(plan))
    u = np.asarray(
        ilqr.warm_start_inputs(jnp.array([0, 0, 0, 6.0, np.arctan(L * 0.03)]), ref, P, DT)
    )
    np.testing.assert_allclose(u[:, 0], 1.0, atol=1e-6)  # constant acceleration recovered
    np.testing.assert_allclose(u[:, 1], 0.0, atol=1e-3)  # steady steering (speed-varying fit)


@pytest.mark.slow  # compiles its own function
def test_vmap_matches_single():
    plan = helpers.random_walk(N, seed=5)
    batched = _track([plan], [7.0], [0.02])
    single = jax.jit(lambda p: ilqr.track(p, 7.0, 0.02, dt=DT))(jnp.asarray(plan))
    np.testing.assert_allclose(batched.inputs[0], single.inputs, rtol=1e-5, atol=1e-6)
    assert single.inputs.dtype == jnp.asarray(plan).dtype
