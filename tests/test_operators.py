"""Tests for operators: scipy references (savgol, FITPACK, BSpline + SLSQP), bicycle round
trips, temporal ensembling on recorded futures, and one contract table over every operator."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.interpolate
import scipy.optimize
import scipy.signal

from eco_jax import operators as ops
from eco_jax.control import bicycle
from eco_jax.data.logs import windows_from_log

from . import helpers

DT = 0.5


def _bike(plan, history, mask):
    return ops.bicycle_fit(plan, history, mask, dt=DT)


OPERATORS = {
    "smoothing_spline": ops.smoothing_spline,
    "savgol": ops.savgol,
    "moving_average": ops.moving_average,
    "bicycle_fit": _bike,
}


@functools.cache
def _jitted(name):
    return jax.jit(jax.vmap(OPERATORS[name]))


def _z(plan, history):
    """Numpy extended trajectory with headings unwrapped (the filters' input)."""
    z = np.concatenate([history, np.zeros((1, 3)), plan]).astype(float)
    z[:, 2] = np.unwrap(z[:, 2])
    return z


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _real(count=12, seed=0):
    plans, h, m, f = helpers.real_plans(limit=200, seed=seed)
    full = m.all(axis=1)
    return plans[full][:count], h[full][:count], m[full][:count], f[full][:count]


@pytest.mark.slow
def test_savgol_matches_scipy_interp_mode():
    plans, h, m, _ = _real()
    out = np.asarray(_jitted("savgol")(plans, h, m))
    for p, hh, o in zip(plans, h, out, strict=True):
        ref = scipy.signal.savgol_filter(_z(p, hh), 5, 2, mode="interp", axis=0)[3:-1]
        np.testing.assert_allclose(o[:-1, :2], ref[:, :2], atol=1e-10)
        np.testing.assert_allclose(_wrap(o[:-1, 2] - ref[:, 2]), 0.0, atol=1e-10)


@pytest.mark.slow
def test_savgol_partial_history_is_savgol_of_the_existing_rows():
    plans, h, _, _ = _real(4)
    mask = np.array([False, True])
    for p, hh in zip(plans, h, strict=True):
        out = np.asarray(ops.savgol(p, hh, mask))
        ref = scipy.signal.savgol_filter(_z(p, hh)[1:], 5, 2, mode="interp", axis=0)[2:-1]
        np.testing.assert_allclose(out[:-1, :2], ref[:, :2], atol=1e-10)


def test_savgol_reproduces_quadratics():
    t = np.arange(-2, 7) * DT
    q = np.stack([3 * t + 0.4 * t**2, 0.2 * t**2 - 0.1 * t, 0.05 * t**2], -1)
    out = np.asarray(ops.savgol(q[3:], q[:2], None))
    np.testing.assert_allclose(out, q[3:], atol=1e-10)


def test_moving_average_matches_uniform_filter():
    plans, h, m, _ = _real()
    out = np.asarray(_jitted("moving_average")(plans, h, m))
    for p, hh, o in zip(plans, h, out, strict=True):
        z = _z(p, hh)
        ref = np.stack([np.convolve(z[:, c], np.ones(3) / 3, mode="valid") for c in range(3)], -1)
        np.testing.assert_allclose(o[:-1, :2], ref[2:, :2], atol=1e-12)
        np.testing.assert_allclose(_wrap(o[:-1, 2] - ref[2:, 2]), 0.0, atol=1e-12)


SPLINE_ONE = jax.jit(lambda p: ops.smoothing_spline(p, None, None))


def test_spline_equals_fitpack_when_fitpack_stops_at_the_polynomial():
    plans, _, _, _ = _real(8)
    checked = 0
    for p in plans:
        out = np.asarray(SPLINE_ONE(p))
        t = np.arange(7.0)
        z = np.concatenate([np.zeros((1, 3)), p])
        w = np.ones(7)
        w[[0, -1]] = 1e6  # anchors h_0 and the endpoint: (almost) interpolated by FITPACK
        fits = [scipy.interpolate.UnivariateSpline(t, z[:, c], w=w, k=3, s=6.0) for c in (0, 1)]
        if any(len(f.get_knots()) != 2 for f in fits):  # FITPACK added knots: not comparable
            continue
        if sum(f.get_residual() for f in fits) > 6.0:  # joint residual: our lam is not the limit
            continue
        # FITPACK weights the anchors (1e6), it does not interpolate them: 1e-4 m agreement
        for c, f in enumerate(fits):
            np.testing.assert_allclose(out[:-1, c], f(t[1:-1]), atol=1e-4)
        tangent = np.stack([f.derivative()(t[1:-1]) for f in fits], -1)
        moving = np.linalg.norm(tangent, axis=-1) > ops.MIN_TANGENT  # else the input heading
        expect = np.where(moving, np.arctan2(tangent[:, 1], tangent[:, 0]), p[:-1, 2])
        np.testing.assert_allclose(_wrap(out[:-1, 2] - expect), 0.0, atol=1e-4)
        # exact reference: least-squares cubic through the anchors (numpy KKT)
        v = np.vander(t, 4)
        a = v[[0, -1]]
        kkt = np.block([[2 * v[1:-1].T @ v[1:-1], a.T], [a, np.zeros((2, 2))]])
        for c in (0, 1):
            rhs = np.concatenate([2 * v[1:-1].T @ z[1:-1, c], z[[0, -1], c]])
            coef = np.linalg.solve(kkt, rhs)[:4]
            np.testing.assert_allclose(out[:-1, c], v[1:-1] @ coef, atol=1e-6)
        checked += 1
    assert checked >= 4


def _reference_spline(z, free, constrained, s):
    """Independent solve: scipy BSpline basis and jumps, numpy KKT, brentq on the residual."""
    m = len(z)
    knots = np.arange(-3.0, m + 3.0)  # cardinal cubic B-splines c_-1 .. c_M
    sites = np.arange(m, dtype=float)
    design = scipy.interpolate.BSpline.design_matrix(sites, knots, 3).toarray()
    ncoef = design.shape[1]
    jumps = np.zeros((m - 2, ncoef))
    for j in range(ncoef):
        d3 = scipy.interpolate.BSpline(knots, np.eye(ncoef)[j], 3).derivative(3)
        jumps[:, j] = d3(sites[1:-1] + 0.5) - d3(sites[1:-1] - 0.5)

    cons = design[constrained]
    nc = len(cons)

    def solve(lam):  # min sum_free |B c - z|^2 + lam |J c|^2  s.t.  B c = z on constrained rows
        h = design[free].T @ design[free] + lam * jumps.T @ jumps
        kkt = np.block([[h, cons.T], [cons, np.zeros((nc, nc))]])
        rhs = np.concatenate([design[free].T @ z[free], z[constrained]])
        c = np.linalg.lstsq(kkt, rhs, rcond=None)[0][:ncoef]
        return c, np.sum((design[free] @ c - z[free]) ** 2)

    log_lam = scipy.optimize.brentq(lambda u: solve(np.exp(u))[1] - s, -20.0, 20.0, xtol=1e-12)
    return design @ solve(np.exp(log_lam))[0]


@pytest.mark.slow
@pytest.mark.parametrize("frac", [0.1, 0.5])
def test_spline_with_residual_at_s_matches_an_independent_scipy_solve(frac):
    plans, h, m, _ = _real(3, seed=1)
    for p, hh in zip(plans, h, strict=True):
        z = _z(p, hh)[:, :2]
        mm = len(z)
        free = np.zeros(mm, bool)
        free[3:-1] = True
        constrained = ~free
        args = (jnp.asarray(z), jnp.asarray(free, float), jnp.asarray(constrained))
        s = frac * float(ops.spline_fit(*args, np.inf).residual)  # below the cubic's residual
        fit = ops.spline_fit(*args, s)
        assert float(fit.lam) < ops.SPLINE_LAM_MAX  # the residual constraint is active
        np.testing.assert_allclose(float(fit.residual), s, rtol=1e-6)
        out = np.asarray(ops.smoothing_spline(p, hh, None, s=s))
        ref = _reference_spline(z, free, constrained, s)
        np.testing.assert_allclose(out[:-1, :2], ref[3:-1], atol=2e-4)
        np.testing.assert_allclose(out[-1], p[-1])


@pytest.mark.slow
def test_spline_residual_never_exceeds_s_and_anchors_hold():
    plans, h, m, _ = _real(12, seed=2)
    fits = jax.vmap(
        lambda p, hh: ops.spline_fit(
            jnp.asarray(_z_j(p, hh)[:, :2]), FREE.astype(p.dtype), ~FREE, 6.0
        )
    )(jnp.asarray(plans), jnp.asarray(h))
    assert np.all(np.asarray(fits.residual) <= 6.0 * (1 + 1e-9))
    val = scipy.interpolate.BSpline.design_matrix(
        np.arange(9.0), np.arange(-3.0, 12.0), 3
    ).toarray()
    for coef, p, hh in zip(np.asarray(fits.coef), plans, h, strict=True):
        g = val @ coef
        np.testing.assert_allclose(g[~FREE], _z(p, hh)[~FREE, :2], atol=1e-8)


FREE = np.array([False, False, False, True, True, True, True, True, False])


def _z_j(p, hh):
    return jnp.concatenate([hh, jnp.zeros((1, 3), p.dtype), p])


@pytest.mark.slow
def test_bicycle_recovers_a_feasible_rollout():
    s0 = jnp.array([0.0, 0.0, 0.0, 7.0, 0.03])
    u = jnp.tile(jnp.array([[0.6, 0.08]]), (6, 1))
    states = bicycle.rollout(s0, u, DT)
    plan = states[1:, :3]
    fit = ops.bicycle_rollout(plan, None, None, dt=DT)
    np.testing.assert_allclose(np.asarray(fit.states[1:, :2]), np.asarray(plan[:, :2]), atol=2e-3)
    np.testing.assert_allclose(np.asarray(fit.inputs), np.asarray(u), atol=2e-2)


@pytest.mark.slow
def test_bicycle_inputs_respect_the_box_and_the_rollout_is_the_plant():
    plans, h, m, _ = helpers.real_plans(limit=16, seed=3)
    lim = ops.BicycleLimits(min_accel=-2.0, max_accel=1.0, max_steer_rate=0.2)
    fit = jax.jit(jax.vmap(lambda p, hh, mm: ops.bicycle_rollout(p, hh, mm, lim, dt=DT)))(
        plans, h, m
    )
    a, phi = np.asarray(fit.inputs[..., 0]), np.asarray(fit.inputs[..., 1])
    assert a.min() >= -2.0 and a.max() <= 1.0 and np.abs(phi).max() <= 0.2
    # the returned states are the plant's rollout of the returned inputs (independent stepping)
    for st, uu in zip(np.asarray(fit.states), np.asarray(fit.inputs), strict=True):
        x = st[0].copy()
        for k in range(len(uu)):
            v, d = x[3], x[4]
            x = np.array(
                [
                    x[0] + v * np.cos(x[2]) * DT,
                    x[1] + v * np.sin(x[2]) * DT,
                    _wrap(x[2] + v * np.tan(d) / bicycle.WHEELBASE * DT),
                    v + uu[k, 0] * DT,
                    d + uu[k, 1] * DT,
                ]
            )
            np.testing.assert_allclose(x[:2], st[k + 1, :2], atol=1e-8)


def _log_windows(stride=DT):
    log = helpers.real_logs()[0]
    w = windows_from_log(log.times, log.ego_pose, K=2, N=6, dt=DT, stride=stride)
    return (np.asarray(w.future), np.asarray(w.origin), np.asarray(w.t_now))


@pytest.mark.slow
def test_ensemble_of_recorded_futures_is_the_recorded_future():
    fut, origin, t_now = _log_windows()
    stacks, valid = ops.overlapping_plans(fut, origin, t_now, depth=4, dt=DT)
    assert stacks.shape == (len(fut), 4, 6, 3) and valid.shape == (len(fut), 4)
    assert not bool(valid[0, 1:].any()) and bool(valid[5:].all())
    out = np.asarray(jax.vmap(ops.temporal_ensemble)(stacks, valid))
    # consecutive recorded futures agree on overlapping times (up to interpolation of the log)
    np.testing.assert_allclose(out[..., :2], fut[..., :2], atol=1e-6)


@pytest.mark.slow
def test_ensemble_weights_by_hand_and_gaps_invalidate():
    rng = np.random.default_rng(0)
    stack = rng.normal(size=(2, 6, 3))
    out = np.asarray(ops.temporal_ensemble(jnp.asarray(stack), jnp.array([True, True]), decay=1.0))
    w1 = np.exp(-1.0)
    np.testing.assert_allclose(
        out[:-1, :2], (stack[0, :-1, :2] + w1 * stack[1, 1:, :2]) / (1 + w1), atol=1e-12
    )
    np.testing.assert_array_equal(out[-1], stack[0, -1])
    alone = ops.temporal_ensemble(jnp.asarray(stack), jnp.array([True, False]))
    np.testing.assert_allclose(np.asarray(alone)[:, :2], stack[0, :, :2], atol=1e-12)
    fut, origin, t_now = _log_windows()
    t_gap = t_now.copy()
    t_gap[10:] += 0.1  # window 10 is not exactly one step after window 9
    _, valid = ops.overlapping_plans(fut, origin, t_gap, depth=3, dt=DT)
    assert not bool(valid[10, 1]) and not bool(valid[11, 2]) and bool(valid[11, 1])


SLOW_OPERATORS = [
    pytest.param(n, marks=pytest.mark.slow) if n in ("bicycle_fit", "smoothing_spline") else n
    for n in sorted(OPERATORS)
]


@pytest.mark.parametrize("name", SLOW_OPERATORS)
def test_operator_contract(name):
    plans, h, m, _ = helpers.real_plans(limit=6, seed=4)
    m = m.copy()
    m[0] = [False, True]
    m[1] = [False, False]
    out = _jitted(name)(plans, h, m)
    assert out.shape == plans.shape and out.dtype == plans.dtype
    assert np.isfinite(np.asarray(out)).all()
    np.testing.assert_array_equal(np.asarray(out[:, -1]), plans[:, -1])  # endpoint pinned
    one = jax.jit(OPERATORS[name])(jnp.asarray(plans[2]), jnp.asarray(h[2]), jnp.asarray(m[2]))
    np.testing.assert_allclose(np.asarray(one), np.asarray(out[2]), atol=1e-6)
    assert np.all(np.abs(np.asarray(out[..., 2])) <= np.pi)


@pytest.mark.parametrize("name", SLOW_OPERATORS)
def test_straight_constant_speed_plan_is_a_fixed_point(name):
    line = helpers.arc(n=6, speed=8.0, yaw_rate=0.0, dt=DT)
    hist = np.stack([-8.0 * DT * np.array([2.0, 1.0]), np.zeros(2), np.zeros(2)], -1)
    out = np.asarray(jax.jit(OPERATORS[name])(jnp.asarray(line), jnp.asarray(hist), None))
    np.testing.assert_allclose(out, line, atol=2e-3 if name == "bicycle_fit" else 1e-9)
