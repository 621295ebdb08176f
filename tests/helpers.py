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
# conftest's fast-compile XLA flags (``--xla_cpu_use_fusion_emitters=false``), "" under
# ``--xla-opt full``. Bit-for-bit equalities between two differently built programs hold for
# XLA's default CPU emitters, which users run; with the legacy emitter they can differ by an
# ulp. Such tests are marked ``exact_arithmetic`` and run again under ``--xla-opt full`` (.ci/run).
SUITE_XLA_FLAGS = os.environ.get("ECO_JAX_TEST_XLA_FLAGS", "")
DEFAULT_EMITTERS = "--xla_cpu_use_fusion_emitters=false" not in SUITE_XLA_FLAGS


def user_env(cache) -> dict:
    """The environment a user's process gets: this one without the suite's jax / XLA settings
    (``JAX_*``, ``XLA_*``, ``NPROC``, ``ECO_JAX_TEST*``), the CLI's cache in `cache`."""
    drop = ("JAX_", "XLA_", "NPROC", "ECO_JAX_TEST")
    env = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    env["ECO_JAX_CACHE"] = str(cache)
    return env


def assert_same_arithmetic(actual, desired):
    """Bit for bit under XLA's default CPU emitters; to a few ulps under the suite's legacy one."""
    if DEFAULT_EMITTERS:
        np.testing.assert_array_equal(actual, desired)
    else:
        np.testing.assert_allclose(actual, desired, rtol=1e-13, atol=1e-15)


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


ARC_SPEEDS = (2.0, 3.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0, 35.0)  # m/s
ARC_LAT_ACCELS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5)  # m/s^2


def arc_grid(n=6, k=2, dt=0.5, speeds=ARC_SPEEDS, lat_accels=ARC_LAT_ACCELS, max_yaw_rate=0.95):
    """Perfect constant-speed arcs with a consistent history (eco_jax issue 16): every
    (speed, lateral acceleration) pair whose yaw rate a / v is feasible (<= `max_yaw_rate`),
    passing through the current pose (0, 0, 0) with headings on the tangent.

    Returns:
        (plans (G, N, 3), history (G, K, 3), meta (G, 2) = (speed m/s, lat accel m/s^2)).
    """
    plans, hist, meta = [], [], []
    for v in speeds:
        for a in lat_accels:
            w = a / v
            if w > max_yaw_rate:
                continue
            plans.append(_arc_poses(v, w, dt * np.arange(1, n + 1)))
            hist.append(_arc_poses(v, w, dt * np.arange(-k, 0)))
            meta.append((v, a))
    return np.array(plans), np.array(hist), np.array(meta)


def _arc_poses(speed, yaw_rate, t):
    if yaw_rate == 0:
        return np.stack([speed * t, 0 * t, 0 * t], axis=-1)
    r = speed / yaw_rate
    return np.stack([r * np.sin(yaw_rate * t), r * (1 - np.cos(yaw_rate * t)), yaw_rate * t], -1)


def not_real(like, *, mask: bool = False) -> dict:
    """Versions of the array `like` that are not real numeric arrays (eco_jax issue 15), by case
    name: each must raise a ValueError naming the argument. With `mask`, bool is allowed, so the
    "bool" case is left out."""
    x = np.asarray(like)
    with_none = x.astype(object)
    with_none.flat[0] = None
    listed = x.tolist()
    listed_none = x.astype(object)
    listed_none.flat[-1] = None
    cases = {
        "object_none": with_none,
        "object_numbers": x.astype(object),
        "strings": x.astype(str),
        "complex": x + 0j,
        "bool": x.astype(bool),
        "list_with_none": listed_none.tolist(),
    }
    if x.ndim >= 2 and x.shape[-2] >= 2:  # rows of equal length to make unequal
        row = listed
        for _ in range(x.ndim - 2):
            row = row[-1]
        row[-1] = row[-1][:-1]  # the last innermost row one value short: a ragged nested list
        cases["ragged_list"] = listed
    if mask:
        del cases["bool"]
    return cases


NOT_REAL_SCALARS = {"string": "0.5", "none": None, "complex": 0.5j}  # for dt and other scalars


def not_real_params(*, scalars: tuple = ("dt",), **arrays: dict) -> list:
    """``pytest.param(name, value, id=name-case)`` for each argument's ``not_real`` cases, plus
    ``NOT_REAL_SCALARS`` for each scalar argument named in `scalars`."""
    import pytest

    cases = {**arrays, **{s: NOT_REAL_SCALARS for s in scalars}}
    return [
        pytest.param(name, value, id=f"{name}-{case}")
        for name, values in cases.items()
        for case, value in values.items()
    ]
