"""Simulator adapters (adapters/hugsim.py, adapters/alpasim.py): frame and timing contracts."""

import numpy as np
import pytest

import eco_jax as eco
from eco_jax.adapters import (
    AlpasimAdapter,
    HugsimAdapter,
    Trajectory,
    ground_pose,
    quaternion_from_yaw,
    yaw_from_quaternion,
)

# ---------------------------------------------------------------- HUGSIM


def _hugsim_info(X, Y, yaw, t):
    """HUGSIM info for a ground pose (X, Y, yaw): ego_pos = (-Y, 0, X), ego_rot = (0, -yaw, 0)."""
    return {
        "ego_pos": np.array([-Y, 0.0, X]),
        "ego_rot": np.array([0.0, -yaw, 0.0]),
        "timestamp": t,
    }


def test_ground_pose_inverts_the_info_convention():
    rng = np.random.default_rng(0)
    for X, Y, yaw in rng.normal(size=(5, 3)):
        np.testing.assert_allclose(ground_pose(_hugsim_info(X, Y, yaw, 0.0)), [X, Y, yaw])
    # heading -ego_rot[1] = 0.3 rad CCW: forward in OpenCV world (sin ry, cos ry) is CCW of +z_w
    info = {"ego_pos": [0, 0, 0], "ego_rot": [0, -0.3, 0]}
    assert ground_pose(info)[2] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="ego_pos"):
        ground_pose({"ego_pos": [0, 0], "ego_rot": [0, 0, 0]})


@pytest.mark.slow
def test_hugsim_history_kept_across_steps_and_bounded():
    ad = HugsimAdapter(k=2, dt=0.5)
    heading = 0.7  # a straight drive at 4 m/s along a rotated world axis
    for j in range(14):
        t = 0.25 * j
        ad.observe(_hugsim_info(4 * t * np.cos(heading), 4 * t * np.sin(heading), heading, t))
        hist, mask = ad.history()
        np.testing.assert_array_equal(mask, [t >= 1.0 - 1e-9, t >= 0.5 - 1e-9])
        want = np.array([[-4.0, 0, 0], [-2.0, 0, 0]])
        np.testing.assert_allclose(hist[mask], want[mask], atol=1e-9)
        assert len(ad._times) <= 2 * 2 + 2  # only what the history needs
    with pytest.raises(ValueError, match="not after"):
        ad.observe(_hugsim_info(0, 0, 0, 1.0))
    ad.reset()
    assert not ad.history()[1].any()


@pytest.mark.slow
def test_hugsim_refine_contract():
    ad = HugsimAdapter()
    # straight history and a straight plan at the same speed: a fixed point of ECO
    straight = np.stack([np.zeros(6), 2.5 * np.arange(1, 7)], -1)  # x right, y forward
    for t in (0.0, 0.5, 1.0):
        out = ad.refine(straight, _hugsim_info(5 * t, 0.0, 0.0, t))
    assert out.shape == (6, 2)
    np.testing.assert_allclose(out, straight, atol=1e-8)
    # a wiggly plan: endpoint bit-exact, result = refine in the ECO frame with the log's history
    wiggle = straight + np.array([[0.0, 0], [0.8, 0.3], [-0.6, -0.2], [0.7, 0.1], [0.2, 0], [0, 0]])
    out = ad.refine(wiggle, _hugsim_info(7.5, 0.0, 0.0, 1.5))
    np.testing.assert_array_equal(out[-1], wiggle[-1])
    ego = np.stack([wiggle[:, 1], -wiggle[:, 0]], -1)  # x forward = y_h, y left = -x_h
    hist = np.array([[-5.0, 0, 0], [-2.5, 0, 0]])
    ref = eco.refine(ego[None], hist[None], np.ones((1, 2), bool))
    np.testing.assert_allclose(out, np.stack([-ref.plan[0, :, 1], ref.plan[0, :, 0]], -1))
    assert np.abs(out - wiggle).max() > 0.05  # it did smooth
    # the executed history matters: same plan, a turning past, another answer
    other = HugsimAdapter()
    for t, yaw in ((0.5, -0.3), (1.0, -0.15), (1.5, 0.0)):
        other.observe(_hugsim_info(5 * t, 0.2 * (1.5 - t) ** 2, yaw, t))
    hist2, mask2 = other.history()
    out2 = np.asarray(eco.frames.to_hugsim(eco.refine(ego[None], hist2[None], mask2[None]).plan[0]))
    assert np.abs(out2 - out).max() > 1e-3


# ---------------------------------------------------------------- AlpaSim

T0 = 1_700_000_000_000_000  # us, an absolute epoch time
ORIGIN = np.array([120.0, -40.0, 0.9])  # the world offset and rotation of the scene


def _world(local: np.ndarray) -> np.ndarray:
    return np.asarray(eco.frames.from_ego(local, ORIGIN))


def _arc(t, v=6.0, w=0.15):
    """(x, y, yaw) at times t (s) of a constant-speed arc through the origin (local frame)."""
    w = w if abs(w) > 1e-12 else 1e-12
    return np.stack([v / w * np.sin(w * t), v / w * (1 - np.cos(w * t)), w * t], -1)


def _adapter(v=6.0, w=0.15, now_s=2.0):
    ad = AlpasimAdapter()
    for t in np.arange(0.0, now_s + 1e-9, 0.1):
        q = _world(_arc(np.array([t - now_s]), v, w))[0]
        ad.submit_egomotion(T0 + round(t * 1e6), [q[0], q[1], 1.5], quaternion_from_yaw(q[2]))
    return ad


def _plan(v=6.0, w=0.15, now_s=2.0, noise=0.0):
    """The driver's trajectory: two history poses, one at now, then 0.1 s steps to now + 3.05 s."""
    rel = np.concatenate([[-0.2, -0.1, 0.0], np.arange(0.1, 3.0, 0.1), [3.05]])
    local = _arc(rel, v, w)
    bump = noise * np.sin(np.pi * np.clip(rel, 0, 3.05) / 3.05)
    local = local + np.stack([0 * bump, bump, 0.3 * bump], -1)
    world = _world(local)
    z = 1.5 + 0.01 * rel
    return Trajectory(
        timestamps_us=T0 + np.round((now_s + rel) * 1e6).astype(np.int64),
        positions=np.concatenate([world[:, :2], z[:, None]], -1),
        quaternions=quaternion_from_yaw(world[:, 2]),
    )


def test_quaternion_yaw_round_trip():
    yaw = np.linspace(-3.1, 3.1, 13)
    q = quaternion_from_yaw(yaw)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)
    np.testing.assert_allclose(yaw_from_quaternion(q), yaw, atol=1e-12)
    # a pitched quaternion still gives its yaw (rotation z then y: yaw 0.4, pitch 0.2)
    cz, sz, cy, sy = np.cos(0.2), np.sin(0.2), np.cos(0.1), np.sin(0.1)
    q = np.array([cz * cy, -sz * sy, cz * sy, sz * cy])
    assert yaw_from_quaternion(q) == pytest.approx(0.4)


@pytest.mark.slow
def test_alpasim_contracts():
    now = T0 + 2_000_000
    plan = _plan(noise=0.6)
    ad = _adapter()
    out = ad.refine(plan, now)
    # first returned pose at now, then the input's own timestamps after now, history dropped
    assert out.timestamps_us[0] == now
    np.testing.assert_array_equal(
        out.timestamps_us[1:], plan.timestamps_us[plan.timestamps_us > now]
    )
    # the pose at now is the executed ego pose
    ego_now = _world(np.zeros((1, 3)))[0]
    np.testing.assert_allclose(out.positions[0, :2], ego_now[:2], atol=1e-9)
    # yaw-only unit quaternions, z kept
    assert (out.quaternions[:, 1:3] == 0).all()
    np.testing.assert_allclose(np.linalg.norm(out.quaternions, axis=-1), 1.0)
    np.testing.assert_allclose(out.positions[1:, 2], plan.positions[plan.timestamps_us > now, 2])
    # the endpoint does not move, the middle does
    np.testing.assert_allclose(out.positions[-1], plan.positions[-1], atol=1e-9)
    assert yaw_from_quaternion(out.quaternions[-1]) == pytest.approx(
        yaw_from_quaternion(plan.quaternions[-1]), abs=1e-9
    )
    moved = np.linalg.norm(out.positions[1:, :2] - plan.positions[3:, :2], axis=-1)
    assert moved.max() > 0.05
    # the smoothing follows the executed history: a different past, a different answer
    other = AlpasimAdapter()
    for t in np.arange(0.0, 2.0 + 1e-9, 0.1):  # straight past at 6 m/s ending at the same pose
        q = _world(_arc(np.array([t - 2.0]), 6.0, 0.0))[0]
        other.submit_egomotion(T0 + round(t * 1e6), [q[0], q[1], 1.5], quaternion_from_yaw(q[2]))
    out2 = other.refine(plan, now)
    assert np.abs(out2.positions - out.positions).max() > 1e-3
    np.testing.assert_allclose(out2.positions[-1], plan.positions[-1], atol=1e-9)


@pytest.mark.slow
def test_alpasim_consistent_plan_is_a_fixed_point():
    now = T0 + 2_000_000
    plan = _plan(w=0.0)  # straight at constant speed, continuing a straight past
    out = _adapter(w=0.0).refine(plan, now)
    keep = plan.timestamps_us >= now
    np.testing.assert_allclose(out.positions, plan.positions[keep], atol=1e-7)
    with pytest.raises(ValueError, match="outside the egomotion"):
        _adapter(w=0.0).refine(plan, now + 10_000_000)


def test_pad_log_leaves_the_history_unchanged_and_bounds_compiles(x64):
    """Padding the egomotion buffer changes no history value (real nuScenes log) and keeps the
    adapter's compiled step to a few egomotion buffer shapes over a long episode."""
    from eco_jax.adapters._pad import pad_log

    from . import helpers

    log = helpers.real_logs()[0]
    for t_len in (1, 2, 5, 8, 9, 20):
        times, poses = log.times[:t_len], log.ego_pose[:t_len]
        pt, pp = pad_log(times, poses)
        assert len(pt) >= 8 and len(pt) & (len(pt) - 1) == 0 and np.all(np.diff(pt) > 0)
        for t_now in np.linspace(times[0], times[-1], 4):
            a = eco.history_from_log(times, poses, t_now, K=2, dt=0.5)
            b = eco.history_from_log(pt, pp, t_now, K=2, dt=0.5)
            np.testing.assert_array_equal(np.asarray(a[1]), np.asarray(b[1]))
            np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-12)
    ad = AlpasimAdapter()
    shapes = set()
    for j in range(200):  # 20 s of 10 Hz egomotion: buffer lengths 1 .. its bound
        ad.submit_egomotion(10**15 + j * 100_000, [j * 0.5, 0.0, 1.5], quaternion_from_yaw(0.0))
        shapes.add(ad._log(10**15 + j * 100_000)[0].shape)  # the compiled step's log shape
    assert len(shapes) <= 4, shapes
