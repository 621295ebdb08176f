"""Tests for metrics.hugsim: hand-computed plans, the <1 m rule, a numpy reference scorer."""

import jax
import numpy as np
import pytest

from eco_jax.metrics import LIMITS, Limits, hugsim_comfort, scored_poses

from .helpers import arc, not_real, not_real_params, random_walk

DT = 0.5
COM = jax.jit(hugsim_comfort, static_argnames=("limits",))


def reference_com(plan, lim, dt=DT):
    """Independent numpy scorer written from the issue's description of HUGSIM's COM."""
    p = np.asarray(plan, float)[:, :2]
    pos = np.concatenate([[[0.0, 0.0]], p[:-1]])
    head = [0.0] + [np.arctan2(*(p[j + 1] - p[j])[::-1]) for j in range(len(p) - 1)]
    head = np.array(head)
    if np.hypot(*pos[-1]) < 1.0:
        head[:] = 0.0
    if len(pos) < 4:
        return 1.0
    v = np.hypot(*np.diff(pos, axis=0).T) / dt
    w = ((np.diff(head) + np.pi) % (2 * np.pi) - np.pi) / dt
    a = np.diff(v) / dt
    ok = (
        np.all(np.abs(w) <= lim.max_yaw_rate)
        and np.all(np.abs(np.diff(w) / dt) <= lim.max_yaw_accel)
        and np.all((a >= lim.min_lon_accel) & (a <= lim.max_lon_accel))
        and np.all(np.abs(np.diff(a) / dt) <= lim.max_jerk)
    )
    return float(ok)


def _accel_plan(v0, a, n=6):
    t = DT * np.arange(1, n + 1)
    return np.stack([v0 * t + 0.5 * a * t**2, 0 * t], -1)


def test_steady_turn_hand_computed(x64):
    # 0.3 rad/s at 8 m/s: scored headings 0, 1.5 w dt, 2.5 w dt, ... -> yaw rates 0.45, 0.3, ...
    # (rad/s), yaw accels -0.3, 0, ... (rad/s^2), constant chord speed 7.9925 m/s: passes both
    w = 0.3
    plan = arc(6, speed=8.0, yaw_rate=w)
    s = np.asarray(scored_poses(plan))
    np.testing.assert_allclose(s[0], 0.0)
    np.testing.assert_allclose(s[1:, :2], plan[:-1, :2])
    np.testing.assert_allclose(s[1:, 2], w * DT * (np.arange(5) + 1.5), rtol=1e-12)
    assert float(COM(plan, "hugsim")) == 1.0
    assert float(COM(plan, "paper")) == 1.0


def test_steady_turn_artifact_of_the_scored_sequence():
    # 0.7 rad/s: first scored yaw rate 1.5 * 0.7 = 1.05 > 0.95 rad/s -> COM 0 under every preset
    plan = arc(6, speed=8.0, yaw_rate=0.7)
    for preset in LIMITS:
        assert float(COM(plan, preset)) == 0.0
    assert float(COM(plan, Limits(max_yaw_rate=1.06))) == 1.0


def test_constant_acceleration_hand_computed():
    # 1 m/s^2 from 5 m/s: speeds 5.25, 5.75, ... lon accel exactly 1, jerk 0: passes both presets
    plan = _accel_plan(5.0, 1.0)
    assert float(COM(plan, "hugsim")) == 1.0
    assert float(COM(plan, "paper")) == 1.0
    # 3 m/s^2 is within the paper's 4.89 but above HUGSIM's 2.40
    plan = _accel_plan(5.0, 3.0)
    assert float(COM(plan, "hugsim")) == 0.0
    assert float(COM(plan, "paper")) == 1.0
    # braking at -4 m/s^2 from 14 m/s passes (>= -4.05), at -4.2 fails
    assert float(COM(_accel_plan(14.0, -4.0), "hugsim")) == 1.0
    assert float(COM(_accel_plan(14.0, -4.2), "hugsim")) == 0.0


def test_last_waypoint_only_sets_a_heading():
    plan = _accel_plan(5.0, 1.0)
    bad = plan.copy()
    bad[-1] = bad[-2] + [3.0, 0.0]  # a wild jump of speed at the last waypoint: unscored
    assert float(COM(bad, "hugsim")) == 1.0
    bad[-1] = bad[-2] + [0.0, 3.0]  # ... but its chord sets phi_{N-2}: yaw rate > 0.95
    assert float(COM(bad, "hugsim")) == 0.0


def test_under_one_metre_headings_are_the_current_heading():
    zigzag = np.array([[0.1, 0.1], [0.2, -0.1], [0.3, 0.1], [0.4, -0.1], [0.5, 0.1], [0.6, -0.1]])
    assert float(COM(zigzag, "hugsim")) == 1.0  # |p_4| < 1 m: headings all 0, speeds tiny
    s = np.asarray(scored_poses(zigzag))
    np.testing.assert_array_equal(s[:, 2], 0.0)
    far = zigzag * [3.0, 1.0]  # |p_4| = 1.5 m: chord headings swing by ~0.5 rad per step
    assert np.abs(np.asarray(scored_poses(far))[1:, 2]).max() > 0.1
    assert float(COM(far, "hugsim")) == 0.0


def test_fewer_than_four_scored_poses_is_comfortable():
    wild = np.array([[10.0, 10.0], [-10.0, 5.0], [30.0, -20.0]])
    assert float(hugsim_comfort(wild)) == 1.0
    assert hugsim_comfort(np.zeros((2, 5, 3, 2))).shape == (2, 5)
    assert float(COM(np.concatenate([wild, [[0.0, 0.0]]]), "hugsim")) == 0.0  # N = 4 is scored


def test_bounds_inclusive(x64):
    plan = _accel_plan(5.0, 3.0)
    pos = np.concatenate([[[0.0, 0.0]], plan[:-1]])
    a = np.diff(np.hypot(*np.diff(pos, axis=0).T) / DT) / DT
    lim = Limits(max_lon_accel=float(a.max()))
    assert float(COM(plan, lim)) == 1.0
    assert float(COM(plan, lim._replace(max_lon_accel=np.nextafter(a.max(), 0.0)))) == 0.0


@pytest.mark.parametrize("preset", ["hugsim", "paper"])
def test_matches_numpy_reference(preset):
    rng = np.random.default_rng(0)
    plans = np.stack(
        [random_walk(6, seed=s, step=float(rng.uniform(0.2, 5)), jitter=0.3) for s in range(64)]
    )
    plans[:8] *= 0.1  # some creeping plans, under the 1 m rule
    got = np.asarray(COM(plans, preset))
    ref = np.array([reference_com(p, LIMITS[preset]) for p in plans])
    np.testing.assert_array_equal(got, ref)
    assert 0 < ref.mean() < 1, "the zoo should contain both outcomes"
    np.testing.assert_array_equal(np.asarray(COM(plans.reshape(8, 8, 6, 3), preset)).ravel(), ref)
    # positions only: the plan's own headings are ignored
    np.testing.assert_array_equal(np.asarray(COM(plans[..., :2], preset)), ref)


# not a real numeric array (eco_jax issue 15): ValueError naming the argument
_PLAN = np.cumsum(np.full((6, 2), 1.0), axis=0)


@pytest.mark.parametrize("name,value", not_real_params(plan=not_real(_PLAN)))
def test_not_a_real_numeric_array_raises_naming_the_argument(name, value):
    args = {"plan": _PLAN, "dt": DT, name: value}
    with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
        hugsim_comfort(args["plan"], "hugsim", args["dt"])
    if name == "plan":
        with pytest.raises(ValueError, match="^plan must be a real numeric"):
            scored_poses(value)


def test_jitted_comfort_still_traces():
    assert float(COM(jax.numpy.asarray(_PLAN), "hugsim")) == float(hugsim_comfort(_PLAN))
