"""Tests for metrics.deficit: presets, a numpy loop reference, masks, profiles, real logs."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax import emulate
from eco_jax.metrics import (
    LIMITS,
    Limits,
    deficit,
    limits_preset,
    mean_plan,
    violation_profile,
    violations,
)
from eco_jax.trajectory import as_poses

from . import helpers

DT = 0.5
VIOL = jax.jit(violations, static_argnames=("limits",))
DEF = jax.jit(deficit, static_argnames=("limits",))
FIELDS = ("yaw_rate", "yaw_accel", "lon_accel", "jerk", "lat_accel", "jerk_magnitude")


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def reference_violations(plan, history, mask, dt, lim):
    """Independent loop implementation of the paper's per-waypoint test (dict of (N,) bools)."""
    seq = [(h, bool(m)) for h, m in zip(history, mask, strict=True)]
    seq += [(np.zeros(3), True)] + [(x, True) for x in plan]
    L, n = len(seq), len(plan)
    q = np.array([s[0] for s in seq], float)
    ok = np.array([s[1] for s in seq])

    def has(i, k):  # poses i-k .. i all exist
        return i - k >= 0 and ok[i - k : i + 1].all()

    def v(i):
        return np.linalg.norm(q[i, :2] - q[i - 1, :2]) / dt

    def w(i):
        return _wrap(q[i, 2] - q[i - 1, 2]) / dt

    def a(i):
        return (v(i) - v(i - 1)) / dt

    def amag(i):
        return np.hypot(a(i), v(i) * w(i))

    out = {f: np.zeros(n, bool) for f in FIELDS}
    for j in range(n):
        i = L - n + j
        if has(i, 1):
            out["yaw_rate"][j] = abs(w(i)) > lim.max_yaw_rate
            out["lat_accel"][j] = abs(v(i) * w(i)) > lim.max_lat_accel
        if has(i, 2):
            out["yaw_accel"][j] = abs((w(i) - w(i - 1)) / dt) > lim.max_yaw_accel
            out["lon_accel"][j] = not (lim.min_lon_accel <= a(i) <= lim.max_lon_accel)
        if has(i, 3):
            out["jerk"][j] = abs((a(i) - a(i - 1)) / dt) > lim.max_jerk
            out["jerk_magnitude"][j] = abs((amag(i) - amag(i - 1)) / dt) > lim.max_jerk_magnitude
    out["any"] = np.any([out[f] for f in FIELDS], axis=0)
    return out


_EMULATE = jax.jit(emulate.emulate_batch, static_argnames=("num_samples", "dt"))


@functools.cache
def _all_plans():
    h, m, f = helpers.real_windows()
    p = np.asarray(_EMULATE(jax.random.key(0), f, num_samples=1, dt=DT))[:, 0]
    return p, h, m, f


def real_plans(limit: int | None = 40, seed: int = 0):
    """(plans, history, mask, future): one emulated plan per shared real-log window."""
    p, h, m, f = _all_plans()
    idx = np.random.default_rng(seed).permutation(len(f))[:limit]
    return p[idx], h[idx], m[idx], f[idx]


def test_presets():
    assert limits_preset("paper") == Limits()
    assert LIMITS["paper"].max_lon_accel == 4.89 and LIMITS["hugsim"].max_lon_accel == 2.40
    nav = LIMITS["navsim"]
    assert (nav.min_lon_accel, nav.max_lon_accel, nav.max_lat_accel) == (-4.05, 2.40, 4.89)
    assert (nav.max_jerk, nav.max_jerk_magnitude, nav.max_yaw_rate) == (4.13, 8.37, 0.95)
    assert nav.max_yaw_accel == 1.93 and np.isinf(LIMITS["paper"].max_lat_accel)
    custom = Limits(max_yaw_rate=0.5)
    assert limits_preset(custom) is custom
    with pytest.raises(ValueError, match="navsim"):
        limits_preset("nuplan")


@pytest.mark.slow
@pytest.mark.parametrize("preset", sorted(LIMITS))
def test_matches_numpy_reference_on_real_plans(preset):
    plans, hist, mask, _ = real_plans()
    mask = mask.copy()
    mask[::3, 0] = False  # some missing history poses
    got = VIOL(plans, hist, mask, DT, preset)
    lim = LIMITS[preset]
    for b in range(len(plans)):
        ref = reference_violations(plans[b], hist[b], mask[b], DT, lim)
        for f in ("any",) + FIELDS:
            np.testing.assert_array_equal(
                np.asarray(getattr(got, f)[b]), ref[f], err_msg=f"{b} {f}"
            )
    d = DEF(plans, hist, mask, DT, preset)
    np.testing.assert_allclose(d, np.mean(np.asarray(got.any), axis=-1))
    assert np.asarray(got.any).any(), "the emulated plans should violate somewhere"


def test_missing_history_never_creates_violations():
    plan = helpers.arc(6, speed=8.0, yaw_rate=0.2)
    rng = np.random.default_rng(0)
    results = []
    for _ in range(3):
        garbage = 50 * rng.standard_normal((2, 3))
        hist = np.concatenate([garbage, [[-4.0, 0.0, 0.0]]])  # h_-3, h_-2 missing, h_-1 real
        v = VIOL(plan, hist, np.array([False, False, True]), DT)
        results.append(np.asarray(v.any))
    np.testing.assert_array_equal(results[0], results[1])
    np.testing.assert_array_equal(results[0], results[2])
    # ... and equals the result with only the existing pose given
    only = VIOL(plan, np.array([[-4.0, 0.0, 0.0]]), None, DT)
    np.testing.assert_array_equal(results[0], np.asarray(only.any))
    assert not results[0].any()
    # with every history pose missing it equals the no-history result
    none = VIOL(plan, 50 * rng.standard_normal((3, 3)), np.zeros(3, bool), DT)
    np.testing.assert_array_equal(np.asarray(none.any), np.asarray(VIOL(plan, None, None, DT).any))


def test_history_is_part_of_the_sequence():
    plan = helpers.arc(6, speed=8.0, yaw_rate=0.0)  # constant 8 m/s from h_0 on
    assert not np.asarray(VIOL(plan, None, None, DT).any).any()
    # a history at 2 m/s: v(h_0) = 2, v(x_0) = 8, v(x_1..) = 8 (m/s), so
    # a(x_0) = (8 - 2) / 0.5 = 12 > 4.89, a(x_1) = 0; j(x_0) = (12 - 0) / 0.5 = 24 (a(h_0) = 0),
    # j(x_1) = (0 - 12) / 0.5 = -24: x_0 and x_1 violate, x_2 .. x_5 do not
    hist = np.array([[-2.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    v = VIOL(plan, hist, None, DT)
    np.testing.assert_array_equal(np.asarray(v.any), [True, True, False, False, False, False])
    np.testing.assert_array_equal(np.asarray(v.lon_accel), [True] + [False] * 5)
    np.testing.assert_array_equal(np.asarray(v.jerk), [True, True] + [False] * 4)


def test_position_plans_get_derived_headings():
    plans, hist, mask, _ = real_plans()
    xy = plans[..., :2]
    a = VIOL(xy, hist, mask, DT)
    b = VIOL(np.asarray(as_poses(xy)), hist, mask, DT)
    for f in ("any",) + FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))


def test_bounds_are_inclusive(x64):
    t = DT * np.arange(1, 7)
    plan = np.stack([5 * t + 1.5 * t**2, 0 * t, 0 * t], -1)  # a = 3 m/s^2 from x_0 on
    speeds = np.diff(np.concatenate([[0.0], plan[:, 0]])) / DT
    a_max = float(np.max(np.diff(speeds) / DT))  # the largest accel exactly as computed
    at = Limits(max_lon_accel=a_max)
    below = Limits(max_lon_accel=float(np.nextafter(a_max, 0.0)))
    assert not np.asarray(VIOL(plan, None, None, DT, at).lon_accel[1:]).any()
    assert np.asarray(VIOL(plan, None, None, DT, below).lon_accel[1:]).any()
    # x_0's accel needs h_-1 (absent), so it is not evaluated
    assert not bool(VIOL(plan, None, None, DT, below).lon_accel[0])
    assert float(DEF(plan, None, None, DT, "paper")) == 0.0
    assert float(DEF(plan, None, None, DT, "hugsim")) == pytest.approx(5 / 6)


def test_traced_limits_and_batch_shapes():
    plans, hist, mask, _ = real_plans()
    plans = plans[:12].reshape(3, 4, 6, 3)
    hist, mask = hist[:12].reshape(3, 4, 2, 3), mask[:12].reshape(3, 4, 2)
    f = jax.jit(lambda p, lim: deficit(p, hist, mask, DT, lim))
    grid = [0.5, 0.95, 2.0]
    got = [f(plans, Limits(max_yaw_rate=jnp.asarray(g))) for g in grid]
    assert got[0].shape == (3, 4)
    assert np.all(np.asarray(got[0]) >= np.asarray(got[1]))
    assert np.all(np.asarray(got[1]) >= np.asarray(got[2]))
    np.testing.assert_allclose(got[1], DEF(plans, hist, mask, DT, "paper"))
    np.testing.assert_allclose(got[1][2, 1], DEF(plans[2, 1], hist[2, 1], mask[2, 1], DT))
    shared = DEF(plans, hist[0, 0], mask[0, 0], DT)  # (K, 3) history shared by the batch
    np.testing.assert_allclose(shared[0, 0], got[1][0, 0])


def test_violation_profile_and_mean_plan(x64):
    rng = np.random.default_rng(0)
    v = rng.random((5, 7, 6)) > 0.6
    np.testing.assert_allclose(violation_profile(v), v.reshape(-1, 6).mean(axis=0))
    fut = real_plans(limit=4)[3]
    plans = fut[:, None] + 0.5 * rng.standard_normal((4, 8, 6, 3))  # (W, S, N, 3) samples
    m = np.asarray(jax.jit(mean_plan)(plans))
    np.testing.assert_allclose(m[..., :2], plans[..., :2].mean(axis=1))
    th = plans[..., 2]
    ref = np.arctan2(np.sin(th).mean(axis=1), np.cos(th).mean(axis=1))
    np.testing.assert_allclose(np.cos(m[..., 2] - ref), 1.0)
    np.testing.assert_allclose(mean_plan(plans[..., :2]), plans[..., :2].mean(axis=1))
    np.testing.assert_allclose(mean_plan(np.moveaxis(plans, 1, 0), axis=0), m)
    # a circular mean does not wrap across +-pi like an arithmetic one
    flip = np.zeros((2, 1, 3))
    flip[:, 0, 2] = [np.pi - 0.1, -np.pi + 0.1]
    assert abs(abs(float(mean_plan(flip)[0, 2])) - np.pi) < 1e-9


@pytest.mark.slow
def test_recorded_futures_have_lower_deficit_than_emulated_plans():
    plans, hist, mask, fut = real_plans(limit=None)
    d_rec = float(np.mean(DEF(fut, hist, mask, DT, "paper")))
    d_emu = float(np.mean(DEF(plans, hist, mask, DT, "paper")))
    # measured on the 10 shared nuScenes scenes (stride 1 s, 175 windows): 0.0019 vs 0.62
    assert d_rec < 0.03
    assert d_emu > 10 * d_rec + 0.2


# not a real numeric array (eco_jax issue 15): ValueError naming the argument
_PLAN = np.cumsum(np.full((6, 3), 0.5), axis=0)
_HIST = np.array([[-2.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
_NOT_REAL = helpers.not_real_params(
    poses=helpers.not_real(_PLAN),
    history=helpers.not_real(_HIST),
    history_mask=helpers.not_real(np.ones(2, bool), mask=True),
)


@pytest.mark.parametrize("fn", [violations, deficit])
@pytest.mark.parametrize("name,value", _NOT_REAL)
def test_not_a_real_numeric_array_raises_naming_the_argument(fn, name, value):
    args = {"poses": _PLAN, "history": _HIST, "history_mask": None, "dt": DT, name: value}
    with pytest.raises(ValueError, match=rf"^{name} must be a real numeric"):
        fn(args["poses"], args["history"], args["history_mask"], args["dt"])


@pytest.mark.parametrize("case,value", helpers.not_real(_PLAN[None]).items())
def test_mean_plan_and_profile_name_their_argument(case, value):
    with pytest.raises(ValueError, match="^plans must be a real numeric"):
        mean_plan(value)
    if case != "bool":  # the profile takes a mask
        with pytest.raises(ValueError, match="^viol_any must be a real numeric"):
            violation_profile(value)


def test_jitted_deficit_still_traces():
    d = DEF(jnp.asarray(_PLAN), jnp.asarray(_HIST), None, DT, "paper")
    assert float(d) == float(deficit(_PLAN, _HIST, None, DT))
