"""Tests for metrics.collision: SAT vs shapely, touching boxes, waypoint collisions, log boxes."""

import functools

import jax
import numpy as np
import pytest
import shapely

from eco_jax.metrics import (
    agent_boxes_from_log,
    box_corners,
    boxes_overlap,
    waypoint_collisions,
)

from . import helpers

OVERLAP = jax.jit(boxes_overlap)


def _polygon(b):
    x, y, th, length, width = b
    u, n = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
    c = np.array([x, y])
    pts = [
        c + sl * length / 2 * u + sw * width / 2 * n
        for sl, sw in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    return shapely.Polygon(pts)


def test_box_corners_hand_computed(x64):
    c = np.asarray(box_corners(np.array([1.0, 2.0, np.pi / 2, 4.0, 2.0])))
    # heading +y: front is +y, left is -x
    np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)
    assert _polygon([1.0, 2.0, np.pi / 2, 4.0, 2.0]).area == pytest.approx(8.0)
    assert shapely.Polygon(c).exterior.is_ccw


def test_sat_matches_shapely_on_random_boxes():
    rng = np.random.default_rng(0)
    m = 600
    a = np.column_stack(
        [rng.uniform(-4, 4, (m, 2)), rng.uniform(-np.pi, np.pi, m), rng.uniform(0.5, 5, (m, 2))]
    )
    b = np.column_stack(
        [rng.uniform(-4, 4, (m, 2)), rng.uniform(-np.pi, np.pi, m), rng.uniform(0.5, 5, (m, 2))]
    )
    got = np.asarray(OVERLAP(a, b))
    pa, pb = [_polygon(x) for x in a], [_polygon(x) for x in b]
    ref = np.array([p.intersects(q) for p, q in zip(pa, pb, strict=True)])
    # leave out near-touching pairs, where rounding decides (measure zero)
    gap = np.array([p.distance(q) for p, q in zip(pa, pb, strict=True)])
    depth = np.array([p.intersection(q).area for p, q in zip(pa, pb, strict=True)])
    clear = (gap > 1e-9) | (depth > 1e-9)
    assert clear.mean() > 0.99 and 0.2 < ref.mean() < 0.8
    np.testing.assert_array_equal(got[clear], ref[clear])
    # symmetric, batched over leading dims, and broadcasting
    np.testing.assert_array_equal(np.asarray(OVERLAP(b, a)), got)
    np.testing.assert_array_equal(
        np.asarray(OVERLAP(a.reshape(20, 30, 5), b.reshape(20, 30, 5))).ravel(), got
    )
    one = np.asarray(OVERLAP(a[:1], b))
    np.testing.assert_array_equal(one, [_polygon(a[0]).intersects(q) for q in pb])


def test_touching_boxes_overlap_like_shapely_intersects():
    a = np.array([0.0, 0.0, 0.0, 2.0, 2.0])
    cases = {
        "shared edge": [2.0, 0.0, 0.0, 2.0, 2.0],
        "shared corner": [2.0, 2.0, 0.0, 2.0, 2.0],
        "gap 2^-20 m": [2.0 + 2.0**-20, 0.0, 0.0, 2.0, 2.0],
        "contained": [0.0, 0.0, 0.3, 0.5, 0.5],
    }
    for name, b in cases.items():
        ref = _polygon(a).intersects(_polygon(b))
        assert bool(OVERLAP(a, np.array(b))) == ref, name
    assert bool(OVERLAP(a, np.array(cases["shared edge"])))
    assert not bool(OVERLAP(a, np.array(cases["gap 2^-20 m"])))


def test_waypoint_collisions_hand_computed():
    plan = helpers.arc(6, speed=6.0, yaw_rate=0.0)  # x = 3, 6, ..., 18 m along +x
    agents = np.zeros((6, 2, 5))
    agents[:, 0] = [9.0, 1.5, 0.0, 4.0, 1.8]  # parked beside waypoint 2, lateral gap 1.5 m
    agents[:, 1] = [100.0, 0.0, 0.0, 4.0, 1.8]  # far away
    valid = np.ones((6, 2), bool)
    wc = jax.jit(waypoint_collisions)
    # x extent of ego at x_i: [x_i - 2, x_i + 2]; agent spans [7, 11]: waypoints at 6, 9, 12 hit
    np.testing.assert_array_equal(wc(plan, agents, valid), [0, 1, 1, 1, 0, 0])
    # a narrower ego (half width 0.5 + 0.9 < 1.5) misses it
    np.testing.assert_array_equal(wc(plan, agents, valid, 4.0, 1.0), np.zeros(6, bool))
    # HUGSIM's 3.0 m ego: [x_i - 1.5, x_i + 1.5] meets [7, 11] for x_i = 6, 9, 12
    np.testing.assert_array_equal(wc(plan, agents, valid, 3.0, 1.6), [0, 1, 1, 1, 0, 0])
    valid[:, 0] = False
    np.testing.assert_array_equal(wc(plan, agents, valid), np.zeros(6, bool))
    # batched: (W, S, N, 3) plans against (W, 1, N, A, 5) boxes
    plans = np.broadcast_to(plan, (2, 3, 6, 3))
    boxes = np.broadcast_to(agents, (2, 1, 6, 2, 5))
    got = wc(plans, boxes, np.ones((2, 1, 6, 2), bool))
    assert got.shape == (2, 3, 6) and np.asarray(got)[1, 2].tolist() == [0, 1, 1, 1, 0, 0]
    np.testing.assert_array_equal(wc(plan[:, :2], agents, np.ones((6, 2), bool)), got[0, 0])


@functools.cache
def _log_and_windows():
    from eco_jax import windows_from_log

    log = next(lg for lg in helpers.real_logs() if lg.agent_pose.shape[0] > 0)
    w = windows_from_log(log.times, log.ego_pose, K=2, N=6, dt=0.5, stride=2.0)
    return log, w


@pytest.mark.slow
def test_agent_boxes_from_log_match_numpy():
    log, w = _log_and_windows()
    # include a window whose horizon runs past the log end
    t_now = np.concatenate([np.asarray(w.t_now), [log.times[-1] - 1.2]])
    origin = np.concatenate([np.asarray(w.origin), log.ego_pose[-13:-12]])
    ab = agent_boxes_from_log(log, t_now, origin, n=6, dt=0.5)
    W, A = len(t_now), log.agent_pose.shape[0]
    assert ab.boxes.shape == (W, 6, A, 5) and ab.valid.shape == (W, 6, A)
    for k in (0, W // 2, W - 1):
        for i in range(6):
            t = t_now[k] + 0.5 * (i + 1)
            j = len(log.times) - 1 if t >= log.times[-1] else int(np.argmin(np.abs(log.times - t)))
            o = origin[k]
            c, s = np.cos(o[2]), np.sin(o[2])
            d = log.agent_pose[:, j, :2] - o[:2]
            ego_xy = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
            ok = log.agent_valid[:, j]
            np.testing.assert_allclose(np.asarray(ab.boxes[k, i, :, :2])[ok], ego_xy[ok], atol=1e-6)
            dth = np.asarray(ab.boxes[k, i, :, 2]) - (log.agent_pose[:, j, 2] - o[2])
            np.testing.assert_allclose(np.cos(dth[ok]), 1.0, atol=1e-9)
            np.testing.assert_allclose(ab.boxes[k, i, :, 3:], log.agent_size)
            np.testing.assert_array_equal(ab.valid[k, i], ok)
    # the recorded ego future rarely overlaps the recorded agents
    hits = np.asarray(waypoint_collisions(np.asarray(w.future), ab.boxes[:-1], ab.valid[:-1]))
    assert hits.mean() < 0.05


# not a real numeric array (eco_jax issue 15): ValueError naming the argument
_POSES = np.cumsum(np.full((6, 3), 0.5), axis=0)
_AGENTS = np.tile([[10.0, 3.0, 0.0, 4.5, 2.0]], (6, 1, 1))  # (N, A = 1, 5)
_VALID = np.ones((6, 1), bool)


@pytest.mark.parametrize(
    "name,value",
    helpers.not_real_params(
        poses=helpers.not_real(_POSES),
        agent_boxes=helpers.not_real(_AGENTS),
        agent_valid=helpers.not_real(_VALID, mask=True),
        scalars=("ego_length", "ego_width"),
    ),
)
def test_not_a_real_numeric_array_raises_naming_the_argument(name, value):
    args = {"poses": _POSES, "agent_boxes": _AGENTS, "agent_valid": _VALID, name: value}
    args.setdefault("ego_length", 4.0)
    args.setdefault("ego_width", 1.8)
    with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
        waypoint_collisions(**args)


@pytest.mark.parametrize("case,value", helpers.not_real(_AGENTS[0]).items())
def test_box_functions_name_their_argument(case, value):
    with pytest.raises(ValueError, match="^boxes must be a real numeric"):
        box_corners(value)
    with pytest.raises(ValueError, match="^a must be a real numeric"):
        boxes_overlap(value, _AGENTS[0])
    with pytest.raises(ValueError, match="^b must be a real numeric"):
        boxes_overlap(_AGENTS[0], value)


def test_agent_boxes_from_log_names_the_log_array():
    log = helpers.real_logs()[0]
    bad = log._replace(agent_pose=log.agent_pose.astype(str))
    with pytest.raises(ValueError, match="^agent_pose must be a real numeric"):
        agent_boxes_from_log(bad, np.zeros(1), np.zeros((1, 3)), n=6, dt=0.5)
