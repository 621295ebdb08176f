import numpy as np
import pytest

import eco_jax as eco
from eco_jax import frames
from eco_jax.data import io

from . import helpers


def _log():
    # straight line along +y at 2 m/s, heading +y, 10 Hz for 10 s
    t = np.arange(0, 10.0001, 0.1)
    poses = np.stack([np.zeros_like(t) + 3.0, 2.0 * t, np.full_like(t, np.pi / 2)], -1)
    return t, poses


def test_history_hand_computed():
    t, poses = _log()
    hist, mask = eco.history_from_log(t, poses, 5.0, K=2, dt=0.5)
    # 1.0 s and 0.5 s ago the car was 2 m and 1 m behind, straight line
    np.testing.assert_allclose(np.asarray(hist), [[-2.0, 0, 0], [-1.0, 0, 0]], atol=1e-9)
    assert np.asarray(mask).all()


def test_history_before_log_start_is_masked():
    t, poses = _log()
    hist, mask = eco.history_from_log(t, poses, 0.7, K=2, dt=0.5)
    np.testing.assert_array_equal(np.asarray(mask), [False, True])
    np.testing.assert_array_equal(np.asarray(hist)[0], 0.0)


def test_history_interpolates_unwrapped_heading():
    t = np.array([0.0, 1.0, 2.0])
    poses = np.array([[0.0, 0.0, np.pi - 0.1], [0.0, 0.0, -np.pi + 0.1], [0, 0, -np.pi + 0.3]])
    hist, mask = eco.history_from_log(t, poses, 1.0, K=1, dt=0.5)
    # halfway between pi-0.1 and pi+0.1 is pi, i.e. 0.1 rad before the current heading
    assert float(hist[0, 2]) == pytest.approx(-0.1, abs=1e-9)


def test_history_errors_name_the_argument():
    t, poses = _log()
    with pytest.raises(ValueError, match="K must"):
        eco.history_from_log(t, poses, 5.0, K=-1)
    with pytest.raises(ValueError, match="poses"):
        eco.history_from_log(t, poses[:, :2], 5.0)


def test_windows_match_direct_transform_on_real_log():
    log = helpers.real_logs()[0]
    w = eco.windows_from_log(log.times, log.ego_pose, K=2, N=6, dt=0.5, stride=1.0)
    assert w.history.shape[1:] == (2, 3) and w.future.shape[1:] == (6, 3)
    assert len(w.t_now) == int(np.floor((log.times[-1] - 3.0) / 1.0)) + 1
    # the first window has no history, later ones a full one
    assert not np.asarray(w.history_mask)[0].any() and np.asarray(w.history_mask)[3:].all()
    i = 5
    t_now = float(w.t_now[i])
    j = int(np.argmin(np.abs(log.times - (t_now + 0.5 * 6))))
    if abs(log.times[j] - (t_now + 3.0)) < 1e-6:
        j0 = int(np.argmin(np.abs(log.times - t_now)))
        expected = np.asarray(frames.to_ego(log.ego_pose[j], log.ego_pose[j0]))
        np.testing.assert_allclose(np.asarray(w.future[i, -1]), expected, atol=1e-6)
    # the recorded future starts near the origin moving forward
    assert np.all(np.asarray(w.future)[:, :, 0] > -1.0)


def test_sample_ships_with_attribution():
    paths = io.sample_paths()
    assert len(paths) == 4 and all(p.exists() for p in paths)
    text = (paths[0].parent / "ATTRIBUTION.md").read_text()
    assert "CC BY-NC-SA 4.0" in text and "nuScenes by Motional" in text
    log = io.load_log(paths[0])
    assert log.agent_pose.shape[1] == log.times.shape[0]
