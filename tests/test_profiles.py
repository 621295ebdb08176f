"""Tests for emulate.PROFILES: the calibration (measured deficit on the bundled nuScenes windows)
and the ordering of the sampler-steps variants, with an independent numpy deficit reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax import emulate
from eco_jax.data import io
from eco_jax.data.logs import windows_from_log

DT = 0.5
# calibrated base deficits (docs/profiles.md; "paper" limits, K = 2, N = 6, 8 samples, key(0))
TARGETS = {"vavam_like": 0.44, "uniad_like": 0.16, "regression_like": 0.03}


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def numpy_deficit(plans, history, mask):
    """Independent per-waypoint test at the paper's limits (yaw rate, yaw accel, accel, jerk)."""
    w, s, n = plans.shape[:3]
    seq = np.concatenate(
        [
            np.broadcast_to(history[:, None], (w, s) + history.shape[1:]),
            np.zeros((w, s, 1, 3)),
            plans,
        ],
        axis=2,
    )
    ok = np.concatenate(
        [np.broadcast_to(mask[:, None], (w, s, mask.shape[1])), np.ones((w, s, 1 + n), bool)], 2
    )
    v = np.linalg.norm(np.diff(seq[..., :2], axis=2), axis=-1) / DT
    yr = _wrap(np.diff(seq[..., 2], axis=2)) / DT
    ok1 = ok[..., 1:] & ok[..., :-1]
    a, ya = np.diff(v, axis=2) / DT, np.diff(yr, axis=2) / DT
    ok2 = ok1[..., 1:] & ok1[..., :-1]
    j = np.diff(a, axis=2) / DT
    ok3 = ok2[..., 1:] & ok2[..., :-1]
    bad = (ok1 & (np.abs(yr) > 0.95))[..., -n:]
    bad |= (ok2 & ((np.abs(ya) > 1.93) | (a < -4.05) | (a > 4.89)))[..., -n:]
    bad |= (ok3 & (np.abs(j) > 8.37))[..., -n:]
    return bad.mean()


@pytest.fixture(scope="module")
def windows():
    hs, ms, fs = [], [], []
    with jax.enable_x64(True):
        for log in io.load_sample():
            w = windows_from_log(log.times, log.ego_pose, K=2, N=6, dt=DT, stride=0.5)
            hs.append(np.asarray(w.history))
            ms.append(np.asarray(w.history_mask))
            fs.append(np.asarray(w.future))
    return np.concatenate(hs), np.concatenate(ms), np.concatenate(fs)


def _deficit(name, windows, seed=0):
    h, m, f = windows
    with jax.enable_x64(True):
        plans = emulate.emulate_batch(
            jax.random.key(seed), jnp.asarray(f), 8, emulate.PROFILES[name], dt=DT
        )
        return numpy_deficit(np.asarray(plans), h, m)


def test_profiles_are_emulator_profiles_and_defaults_are_untouched():
    assert emulate.EmulatorProfile() == emulate.EmulatorProfile(
        0.6, 0.4, 0.35, 0.25, 0.05, 1.5, 0.15, 5.0
    )
    assert {"vavam_like", "uniad_like", "regression_like"} <= set(emulate.PROFILES)
    assert {f"steps_{k}" for k in (2, 5, 10, 20)} <= set(emulate.PROFILES)
    for prof in emulate.PROFILES.values():
        assert isinstance(prof, emulate.EmulatorProfile)
    assert emulate.PROFILES["steps_10"] == emulate.PROFILES["vavam_like"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(TARGETS))
def test_calibrated_base_deficit(name, windows):
    measured = _deficit(name, windows)
    assert abs(measured - TARGETS[name]) < 0.01, measured
    other_seed = _deficit(name, windows, seed=1)  # calibration is not a one-seed accident
    assert abs(other_seed - TARGETS[name]) < 0.03 + 0.1 * TARGETS[name], other_seed


@pytest.mark.slow
def test_fewer_sampler_steps_more_deficit(windows):
    d = [_deficit(f"steps_{k}", windows) for k in (2, 5, 10, 20)]
    assert d[0] > d[1] > d[2] > d[3], d
    assert d[3] > TARGETS["uniad_like"]
