"""Test zoo: real-log windows with emulated plans, and small synthetic curves (seeded)."""

import functools
import os
from pathlib import Path

import jax
import numpy as np

from eco_jax import emulate, windows_from_log
from eco_jax.data import io

ROOT = Path(__file__).resolve().parents[1]
SHARED_LOGS = Path(os.environ.get("ECO_JAX_LOGS", ROOT.parent / "shared" / "data" / "driving_logs"))


def real_logs(pattern: str = "nuscenes_*.npz") -> list[io.Log]:
    """The shared real logs (falls back to the bundled nuScenes sample if shared/ is absent)."""
    if SHARED_LOGS.is_dir():
        return io.load_logs(SHARED_LOGS, pattern)
    return io.load_sample()


@functools.cache
def real_windows(
    n: int = 6, k: int = 2, stride: float = 1.0, pattern: str = "nuscenes_*.npz", dt: float = 0.5
):
    """Windows from every matching real log: (history, history_mask, future) numpy arrays."""
    hs, ms, fs = [], [], []
    for log in real_logs(pattern):
        w = windows_from_log(log.times, log.ego_pose, K=k, N=n, dt=dt, stride=stride)
        hs.append(np.asarray(w.history))
        ms.append(np.asarray(w.history_mask))
        fs.append(np.asarray(w.future))
    return np.concatenate(hs), np.concatenate(ms), np.concatenate(fs)


def real_plans(
    n: int = 6,
    k: int = 2,
    stride: float = 1.0,
    seed: int = 0,
    limit: int | None = None,
    pattern: str = "nuscenes_*.npz",
):
    """(plans, history, history_mask, future) with one emulated plan per real-log window."""
    h, m, f = real_windows(n, k, stride, pattern)
    if limit is not None:
        idx = np.random.default_rng(seed).permutation(len(f))[:limit]
        h, m, f = h[idx], m[idx], f[idx]
    plans = emulate.emulate_batch(jax.random.key(seed), f, 1, dt=0.5)[:, 0]
    return np.asarray(plans), h, m, f


def arc(n=6, speed=8.0, yaw_rate=0.3, dt=0.5):
    """Constant-speed, constant-yaw-rate plan (N, 3) starting at the origin."""
    t = dt * np.arange(1, n + 1)
    if abs(yaw_rate) < 1e-12:
        return np.stack([speed * t, 0 * t, 0 * t], axis=-1)
    r = speed / yaw_rate
    th = yaw_rate * t
    return np.stack([r * np.sin(th), r * (1 - np.cos(th)), th], axis=-1)


def random_walk(n=6, seed=0, step=3.0, jitter=0.8):
    """A rough forward-moving random walk (N, 3) with chord headings."""
    rng = np.random.default_rng(seed)
    steps = np.stack([step + jitter * rng.standard_normal(n), jitter * rng.standard_normal(n)], -1)
    p = np.cumsum(steps, axis=0)
    prev = np.concatenate([[[0.0, 0.0]], p[:-1]])
    th = np.arctan2(p[:, 1] - prev[:, 1], p[:, 0] - prev[:, 0]) + 0.05 * rng.standard_normal(n)
    return np.concatenate([p, th[:, None]], axis=-1)
