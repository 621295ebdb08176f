"""control.burden: the burden measures against numpy, hand cases, and ECO on real windows."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax.control import bicycle, burden, ilqr

from . import helpers

DT = 0.5
N = 6
B = 4
L = bicycle.WHEELBASE
P = ilqr.IlqrParams()


@functools.cache
def _fn():
    def one(p, v, d):
        res = ilqr.track(p, v, d, dt=DT)
        return res, burden.burden_from_result(res, p, dt=DT)

    return jax.jit(jax.vmap(one))


@pytest.fixture(scope="module", autouse=True)
def _compiled():
    """Compile the shared function once, outside the tests' own timings."""
    _run([helpers.arc(N)] * B, [8.0] * B, [0.0] * B)


def _run(plans, speeds, steers):
    res, b = _fn()(jnp.asarray(np.stack(plans)), jnp.asarray(speeds), jnp.asarray(steers))
    return ilqr.IlqrResult(*map(np.asarray, res)), burden.Burden(*map(np.asarray, b))


def _np_hold(state, u, t):
    x, y, th, v, d = state
    return np.array([x + v * np.cos(th) * t, y + v * np.sin(th) * t])


def test_straight_plan_has_no_burden():
    plans = [helpers.arc(N, speed=v, yaw_rate=0.0) for v in (4.0, 8.0, 12.0, 16.0)]
    _, b = _run(plans, [4.0, 8.0, 12.0, 16.0], [0.0] * 4)
    np.testing.assert_allclose(b.cost, 0.0, atol=1e-8)
    np.testing.assert_array_equal(b.saturation, 0.0)
    np.testing.assert_allclose(b.first_error, 0.0, atol=1e-6)
    np.testing.assert_allclose(b.waypoint_error, 0.0, atol=1e-6)


def test_measures_match_numpy():
    plans = [helpers.random_walk(N, seed=s, step=4.0, jitter=1.5) for s in range(B - 1)]
    plans.append(
        np.stack([[3, 1, 0.6], [4, 4, 1.4], [3, 7, 2.2], [0, 8, 3], [-3, 8, 3.1], [-6, 8, 3.1]])
    )
    speeds, steers = np.array([8.0, 6.0, 9.0, 8.0]), np.array([0.0, 0.1, -0.1, 0.0])
    res, b = _run(plans, speeds, steers)
    for i in range(B):
        sat = np.mean(np.abs(res.inputs[i, :, 1]) >= P.max_steer_rate - 1e-6)
        np.testing.assert_allclose(b.saturation[i], sat)
        s0 = np.array([0.0, 0.0, 0.0, speeds[i], steers[i]])
        # plan at 0.25 s: halfway between the current pose and waypoint 0
        target = 0.5 * plans[i][0, :2]
        got = _np_hold(s0, res.inputs[i, 0], 0.25)
        np.testing.assert_allclose(
            b.first_error[i], np.linalg.norm(got - target), rtol=1e-5, atol=1e-6
        )
        got = _np_hold(s0, res.inputs[i, 0], DT)
        np.testing.assert_allclose(
            b.waypoint_error[i], np.linalg.norm(got - plans[i][0, :2]), rtol=1e-5, atol=1e-6
        )
        np.testing.assert_allclose(b.cost[i], res.cost[i])
    assert b.saturation[3] > 0  # the sharp turn saturates the steering rate


def test_summarize_hand_computed():
    base = burden.Burden(
        np.array([10.0, 20.0]), np.array([0.5, 0.0]), np.array([0.4, 0.2]), np.array([1.0, 1.0])
    )
    eco = burden.Burden(
        np.array([8.0, 22.0]), np.array([0.0, 0.0]), np.array([0.2, 0.2]), np.array([0.5, 0.5])
    )
    s = burden.summarize(base, eco)
    assert s["pairs"] == 2
    np.testing.assert_allclose(
        [s["cost_base"], s["cost_eco"], s["cost_change"], s["cost_lower_fraction"]],
        [15.0, 15.0, 0.0, 0.5],
    )
    np.testing.assert_allclose([s["saturation_base"], s["saturation_eco"]], [0.25, 0.0])
    np.testing.assert_allclose([s["first_error_base"], s["first_error_eco"]], [0.3, 0.2])


@pytest.mark.slow
def test_eco_lowers_tracking_cost_on_real_windows(x64):
    # emulated plans on real nuScenes windows: ECO's plans cost the tracker less on average
    from eco_jax import refine

    plans, hist, mask, fut = helpers.real_plans(limit=32, seed=3)
    moving = np.linalg.norm(fut[:, 0, :2], axis=-1) / DT > 2.0
    plans, hist, mask, fut = plans[moving], hist[moving], mask[moving], fut[moving]
    eco = refine(plans, hist, mask).poses
    v = np.linalg.norm(fut[:, 0, :2], axis=-1) / DT
    fn = jax.jit(jax.vmap(lambda p, s: burden.controller_burden(p, s, 0.0, dt=DT)))
    base_b = fn(jnp.asarray(plans), jnp.asarray(v))
    eco_b = fn(jnp.asarray(eco), jnp.asarray(v))
    s = burden.summarize(base_b, eco_b)
    assert s["pairs"] >= 10
    assert s["cost_eco"] < s["cost_base"]
    assert s["cost_lower_fraction"] > 0.5


@pytest.mark.slow
def test_burden_replay_pairs_on_a_real_log(x64):
    """The replay pairs every window x sample for every method ("eco", the presets, the QP
    forms); ECO plans are easier to track on moving windows; the QP rows are Autoware's
    smoother on the same plans; ADE is recomputed from the plans and the recorded futures."""
    import eco_jax as eco
    from eco_jax import closed_loop, qp_smoother
    from eco_jax.config import PRESETS

    log = helpers.real_logs()[0]
    rep = closed_loop.burden_replay([log], seed=0, samples=2, stride=2.0)
    windows = eco.windows_from_log(log.times, log.ego_pose, K=2, N=6, dt=0.5, stride=2.0)
    pairs = 2 * len(windows.t_now)
    assert list(rep.methods) == ["eco", *(f"eco:{p}" for p in PRESETS), *qp_smoother.PEERS]
    assert rep.eco is rep.methods["eco"]
    assert rep.speed.shape == (pairs,) and rep.future.shape == (pairs, N, 3)
    np.testing.assert_array_equal(rep.future[::2], np.asarray(windows.future))
    for b in (rep.base, *rep.methods.values()):
        for field in b:
            assert field.shape == (pairs,) and np.all(np.isfinite(field))
        assert np.all((b.saturation >= 0) & (b.saturation <= 1))
    for name in rep.methods:
        assert np.isfinite(rep.ms_per_plan[name]) and rep.ms_per_plan[name] > 0, name
    for name, p in rep.plans.items():  # ADE to the recorded future, in numpy
        err = np.linalg.norm(p[..., :2] - rep.future[..., :2], axis=-1).mean(-1)
        np.testing.assert_allclose(rep.ade[name], err, rtol=1e-12, atol=1e-12)
    base = rep.plans["base"]
    for name, qp in qp_smoother.PEERS.items():
        want = np.asarray(qp_smoother.smooth(base, config=qp, dt=DT))
        np.testing.assert_array_equal(rep.plans[name], want)
        assert np.abs(want - base).max() > 1e-3, name
    # the QP rows' burdens are those of its plans, tracked here from the same logged states
    times, poses = jnp.asarray(log.times), jnp.asarray(log.ego_pose)
    state = np.asarray(jax.vmap(lambda t: closed_loop.logged_state(times, poses, t))(windows.t_now))
    state = np.repeat(state, 2, axis=0)
    track = jax.jit(jax.vmap(lambda p, v, d: burden.controller_burden(p, v, d, dt=DT)))
    for name in ("autoware_qp_pinned", "eco"):
        got = track(
            jnp.asarray(rep.plans[name]), jnp.asarray(state[:, 3]), jnp.asarray(state[:, 4])
        )
        for a, b in zip(got, rep.methods[name], strict=True):
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-9, atol=1e-12)
    moving = rep.speed > 1.0
    assert moving.sum() >= 4
    # the paper's claim, on real windows: ECO lowers the tracker's objective for most pairs
    assert np.mean(rep.eco.cost[moving] < rep.base.cost[moving]) > 0.6
    assert np.mean(rep.eco.cost[moving]) < np.mean(rep.base.cost[moving])
    text = closed_loop.format_burden(rep)
    for name in ("base", *rep.methods):
        assert sum(ln.split()[:1] == [name] for ln in text.splitlines()) == 2, name
    assert "ADE m" in text and "ms/plan" in text
