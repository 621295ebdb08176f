import jax
import numpy as np

from eco_jax import emulate

from . import helpers


def _futures():
    _, _, f = helpers.real_windows()
    return f[np.linalg.norm(f[:, -1, :2], axis=-1) > 10.0]  # moving windows


def test_shapes_seed_and_determinism():
    f = _futures()[:5]
    a = np.asarray(emulate.emulate_batch(jax.random.key(0), f, 3, dt=0.5))
    b = np.asarray(emulate.emulate_batch(jax.random.key(0), f, 3, dt=0.5))
    c = np.asarray(emulate.emulate_batch(jax.random.key(1), f, 3, dt=0.5))
    assert a.shape == (5, 3, 6, 3)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.01


def test_error_peaks_mid_horizon_and_is_small_at_the_endpoint():
    f = _futures()
    plans = np.asarray(emulate.emulate_batch(jax.random.key(2), f, 16, dt=0.5))
    err = np.linalg.norm(plans[..., :2] - f[:, None, :, :2], axis=-1)  # (W, S, N)
    rms = np.sqrt(np.mean(err**2, axis=(0, 1)))
    peak = int(np.argmax(rms))
    assert 1 <= peak <= 3, rms  # middle of a 6-waypoint horizon
    assert rms[-1] < 0.4 * rms.max(), rms
    assert rms[0] < rms.max()


def test_errors_are_temporally_correlated():
    f = _futures()
    prof = emulate.EmulatorProfile(lon_jitter=0.0, lat_jitter=0.0)
    plans = np.asarray(emulate.emulate_batch(jax.random.key(3), f, 8, prof, dt=0.5))
    d = (plans[..., :2] - f[:, None, :, :2]).reshape(-1, 6, 2)
    # lag-1 correlation of the offsets is strongly positive without jitter
    corr = np.corrcoef(d[:, 2, 0], d[:, 3, 0])[0, 1]
    assert corr > 0.6, corr


def test_parked_car_gets_little_noise():
    still = np.zeros((1, 6, 3))
    moving = helpers.arc(6, speed=10.0, yaw_rate=0.0)[None]
    a = np.asarray(emulate.emulate_batch(jax.random.key(4), still, 64, dt=0.5))
    b = np.asarray(emulate.emulate_batch(jax.random.key(4), moving, 64, dt=0.5))
    assert np.abs(a[..., :2]).std() < 0.5 * np.abs(b[..., :2] - moving[:, None, :, :2]).std()
