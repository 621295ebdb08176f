"""Tests for qp_smoother (Autoware's QP trajectory smoother) against independent references.

Every reference is written here from the documented formulation (autoware_universe,
``planning/autoware_trajectory_optimizer/docs/qp_smoother.md``), never from the module: the
(h_0, plan) positions resampled with ``np.interp``, the sigmoid fidelity weights in numpy, and J

    J(p) = (w_smooth / tau^2) sum_j |p_{j+1} - 2 p_j + p_{j-1}|^2 + sum_j w_j |p_j - p0_j|^2

in Autoware's OSQP form (``prepare_osqp_matrices``: minimise 1/2 x^T P x + q^T x over
x = (x_0, y_0, x_1, y_1, ...), P = ((w_smooth / tau^2) D^T D + diag(w)) (x) I_2, q = -w p0, the
fixed points as equality rows l = A x = u), solved by OSQP itself (the solver Autoware runs) and
by a dense scipy solve of its KKT system, and checked through the gradient of J (``jax.grad``).
The plans are cut from the real logs (``helpers.real_windows``): the recorded futures, noisy
emulated plans (``emulate.PROFILES["vavam_like"]``), slow plans (the emulated ones under 1 m/s,
mostly around the recorded stops) and the recorded standing windows themselves.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.linalg
import scipy.sparse as sp

from eco_jax import emulate
from eco_jax import qp_smoother as qs

from . import helpers

DT = 0.5  # s, the plans' period
TAU = 0.1  # s, Autoware's time_step_s
R = 5  # 0.1 s samples per plan period
CONFIGS = {"end_free": qs.END_FREE, "end_pinned": qs.END_PINNED}
# OSQP at Autoware's settings (trajectory_qp_smoother: eps_abs = eps_rel = 1e-4, max_iter 100;
# autoware_osqp_interface: alpha 1.6, eps_prim_inf = eps_dual_inf = 1e-4, warm start, polishing
# on), measured against the closed form (osqp 1.1.3, 2026-12-22): every solve ends "solved"
# after 50 iterations. On the plans below the largest position difference is 5.8e-6 m (N = 8,
# end free; 99th percentile 1.7e-6 m); on 12 000 vavam_like plans from every shared log (N = 6
# and 8, end free and pinned) 4.7e-5 m, 99.9th percentile 6.7e-6 m. All of it comes from the
# polishing step (a delta-regularised KKT solve with 3 refinement steps), largest on slow plans:
# the unpolished ADMM iterate is within 1e-9 m. Tight OSQP (eps 1e-10, unpolished) is within
# 2.3e-10 m; tight but polished it keeps the polishing's 1e-6 m, so the tight check is unpolished.
AUTOWARE_OSQP = dict(
    eps_abs=1e-4,
    eps_rel=1e-4,
    max_iter=100,
    polishing=True,
    alpha=1.6,
    eps_prim_inf=1e-4,
    eps_dual_inf=1e-4,
    warm_starting=True,
)
AUTOWARE_OSQP_TOL = 1e-4  # m, every plan
AUTOWARE_OSQP_P99 = 1e-5  # m, the 99th percentile over a batch
TIGHT_OSQP = dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=200_000, polishing=False)
# float32 against float64 on the same plans (measured 2026-12-22, N = 8): 1.4e-2 m on slow plans,
# whose 1 % fidelity weight makes the masked system's condition number about 1e6; 6.1e-3 m on
# moving ones, where the right-hand side lap @ p0 (a fourth difference of positions up to 100 m,
# times w_smooth / tau^2 = 1000) loses float32's digits to cancellation.
F32_POS_TOL = 2.5e-2  # m, every plan
F32_HEADING_TOL = 1e-3  # rad, plans moving >= 1 m/s at every waypoint (measured 2.9e-4)


# --- plans from the real logs -------------------------------------------------------------


def _path_length(plans):
    q = np.concatenate([np.zeros(plans.shape[:-2] + (1, 2)), plans[..., :2]], axis=-2)
    return np.linalg.norm(np.diff(q, axis=-2), axis=-1).sum(-1)


@functools.cache
def _logs():
    """(recorded, emulated) (W, 8, 3) futures and (W, 2, 8, 3) vavam_like plans, float64."""
    _, _, f = helpers.real_windows(8)  # N = 6 plans: the first 6 rows (the same windows)
    key = jax.random.key(0)
    em = emulate.emulate_batch(key, f, 2, emulate.PROFILES["vavam_like"], dt=DT)
    return np.asarray(f, np.float64), np.asarray(em, np.float64)


@functools.cache
def _groups(n):
    """Plans with n waypoints by kind: recorded, emulated, slow (path >= 0.5 m, mean speed
    < 1 m/s), standing (recorded, path < 0.5 m: Autoware leaves them as they are)."""
    f, em = _logs()
    f, em = f[:, :n], em[:, :, :n].reshape(-1, n, 3)
    lf, le = _path_length(f), _path_length(em)
    slow_speed = n * DT  # m: a mean speed of 1 m/s over the plan
    moving_em = le >= slow_speed
    return {
        "recorded": f[lf >= 0.5],
        "emulated": em[moving_em],
        "slow": em[(le >= 0.5) & ~moving_em],
        "standing": f[lf < 0.5],
    }


def _moving(n, per_kind=None):
    """Recorded, emulated and slow plans (every path >= 0.5 m), `per_kind` of each."""
    g = _groups(n)
    return np.concatenate([g[k][:per_kind] for k in ("recorded", "emulated", "slow")])


@functools.cache
def _closed_form(n, name):
    """qp_smoother.smooth on every moving plan of n waypoints (float64)."""
    return np.asarray(qs.smooth(jnp.asarray(_moving(n)), config=CONFIGS[name], dt=DT))


# --- the independent reference ------------------------------------------------------------


def _resample(plan):
    """(F, 2) positions of (h_0, plan) at 0.1 s, by np.interp in time."""
    t = DT * np.arange(plan.shape[0] + 1)
    q = np.vstack([np.zeros(2), plan[:, :2]])
    tq = TAU * np.arange(plan.shape[0] * R + 1)
    return np.stack([np.interp(tq, t, q[:, 0]), np.interp(tq, t, q[:, 1])], axis=-1)


def _weights(p0, *, v_th=0.3, k=50.0, w_min=0.01, w_max=1.0):
    """Velocity-based fidelity weights: speed of the next 0.1 s segment (the last: previous)."""
    step = np.hypot(*np.diff(p0, axis=0).T) / TAU
    v = np.append(step, step[-1])
    return w_min + (w_max - w_min) / (1.0 + np.exp(-k * (v - v_th)))


def _fixed(f, config):
    return np.r_[np.arange(config.fixed_start), np.arange(f - config.fixed_end, f)]


@functools.cache
def _smoothing_upper(f):
    """Upper triangle of (w_smooth / tau^2) D^T D (x) I_2 (CSC, sorted; w_smooth = 10) and the
    index in its ``data`` of each diagonal entry (the last of each column)."""
    d = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(f - 2, f))
    upper = sp.triu(sp.kron((10.0 / TAU**2) * (d.T @ d), sp.eye(2)), format="csc")
    upper.sort_indices()
    return upper, upper.indptr[1:] - 1


@functools.cache
def _constraints(f, config):
    """A (one row per fixed coordinate) and the fixed coordinates' indices into x."""
    cols = (2 * _fixed(f, config)[:, None] + np.arange(2)).ravel()
    a = sp.csc_matrix((np.ones(cols.size), (np.arange(cols.size), cols)), shape=(cols.size, 2 * f))
    return a, cols


def _qp(p0, w, config):
    """Autoware's OSQP data (P upper triangle, q, A, l, u), sparse, x = (x_0, y_0, x_1, ...)."""
    upper, diag = _smoothing_upper(p0.shape[0])
    data = upper.data.copy()
    data[diag] += np.repeat(w, 2)  # + diag(w) (x) I_2
    p = sp.csc_matrix((data, upper.indices, upper.indptr), shape=upper.shape)
    a, cols = _constraints(p0.shape[0], config)
    b = p0.ravel()[cols]
    return p, -np.repeat(w, 2) * p0.ravel(), a, b, b


def _osqp(plan, config, settings):
    """(F, 2) OSQP solution and its info, on the QP built here."""
    p0 = _resample(plan)
    solver = osqp.OSQP()
    solver.setup(*_qp(p0, _weights(p0), config), verbose=False, **settings)
    res = solver.solve(raise_error=False)
    return res.x.reshape(-1, 2), res.info


def _kkt(plan, config):
    """(F, 2) minimiser of J with the fixed points held: dense KKT system, scipy.linalg.solve."""
    p0 = _resample(plan)
    upper, q, a, b, _ = _qp(p0, _weights(p0), config)
    h = upper.toarray()
    h = h + np.triu(h, 1).T
    a = a.toarray()
    m = np.block([[h, a.T], [a, np.zeros((a.shape[0], a.shape[0]))]])
    x = scipy.linalg.solve(m, np.concatenate([-q, b]), assume_a="sym")
    return x[: h.shape[0]].reshape(-1, 2)


def _output(points, plan, config):
    """Autoware's post-processing at the plan's instants: positions, and the azimuth of the
    next 0.1 s segment (the last point: its previous; fixed points too), the input heading
    below 1 mm; a pinned end keeps the input's position exactly."""
    rows = R * np.arange(1, plan.shape[0] + 1)
    seg = np.diff(points, axis=0)
    seg = np.vstack([seg, seg[-1:]])[rows]
    heading = np.where(
        np.hypot(*seg.T) > qs.MIN_TANGENT, np.arctan2(seg[:, 1], seg[:, 0]), plan[:, 2]
    )
    out = np.column_stack([points[rows], heading])
    if config.fixed_end:
        out[-1, :2] = plan[-1, :2]
    return out


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# --- references ---------------------------------------------------------------------------


@pytest.mark.parametrize("n", [6, 8])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_equals_tight_osqp(x64, name, n):
    plans, out = _moving(n), _closed_form(n, name)
    idx = np.random.default_rng(n).permutation(len(plans))[:60]
    for i in idx:
        x, info = _osqp(plans[i], CONFIGS[name], TIGHT_OSQP)
        assert info.status_val == osqp.SolverStatus.OSQP_SOLVED
        np.testing.assert_allclose(out[i, :, :2], x[R::R], rtol=0, atol=1e-6)
        fixed = _fixed(x.shape[0], CONFIGS[name])
        np.testing.assert_allclose(x[fixed], _resample(plans[i])[fixed], rtol=0, atol=1e-9)


@pytest.mark.parametrize("n", [6, 8])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_within_tolerance_of_osqp_at_autowares_settings(x64, name, n):
    plans, out = _moving(n), _closed_form(n, name)
    err = []
    for plan, o in zip(plans, out, strict=True):
        x, info = _osqp(plan, CONFIGS[name], AUTOWARE_OSQP)
        assert info.status_val == osqp.SolverStatus.OSQP_SOLVED  # else Autoware keeps the input
        err.append(np.abs(o[:, :2] - x[R::R]).max())
    assert max(err) <= AUTOWARE_OSQP_TOL
    assert np.percentile(err, 99) <= AUTOWARE_OSQP_P99


@pytest.mark.parametrize("n", [6, 8])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_equals_dense_kkt_solve(x64, name, n):
    """Positions and headings, the whole output, against scipy's KKT solve."""
    plans, out = _moving(n), _closed_form(n, name)
    for plan, o in zip(plans[::3], out[::3], strict=True):
        ref = _output(_kkt(plan, CONFIGS[name]), plan, CONFIGS[name])
        np.testing.assert_allclose(o[:, :2], ref[:, :2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(_wrap(o[:, 2] - ref[:, 2]), 0.0, atol=1e-7)


def _objective(p, p0, w):
    d2 = p[2:] - 2.0 * p[1:-1] + p[:-2]
    return 10.0 / TAU**2 * jnp.sum(d2**2) + jnp.sum(w[:, None] * (p - p0) ** 2)


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_gradient_of_j_vanishes_at_the_free_points(x64, name):
    config = CONFIGS[name]
    plans = _moving(6, per_kind=8)
    p0 = np.stack([_resample(p) for p in plans])
    w = np.stack([_weights(p) for p in p0])
    p = jax.jit(jax.vmap(lambda q: qs.smooth_points(q, config)))(p0)
    grad = jax.vmap(jax.grad(_objective))
    g, g0 = np.asarray(grad(p, p0, w)), np.asarray(grad(jnp.asarray(p0), p0, w))
    free = np.ones(p0.shape[1], bool)
    free[_fixed(p0.shape[1], config)] = False
    scale = np.abs(g0[:, free]).max()
    assert scale > 1.0  # the input is not already optimal
    assert np.abs(g[:, free]).max() <= 1e-10 * scale
    np.testing.assert_array_equal(np.asarray(p)[:, ~free], p0[:, ~free])


# --- invariants and boundary conditions ---------------------------------------------------


@pytest.mark.parametrize("angle", [0.7, -2.0, np.pi / 2])
def test_rotation_about_the_origin_rotates_the_output(x64, angle):
    plans = _moving(6, per_kind=10)
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])

    def turn(p):
        return np.concatenate([p[..., :2] @ rot.T, p[..., 2:] + angle], axis=-1)

    out = np.asarray(qs.smooth(jnp.asarray(plans), dt=DT))
    out_rot = np.asarray(qs.smooth(jnp.asarray(turn(plans)), dt=DT))
    want = turn(out)
    np.testing.assert_allclose(out_rot[..., :2], want[..., :2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(_wrap(out_rot[..., 2] - want[..., 2]), 0.0, atol=1e-9)
    assert np.abs(out[..., :2] - plans[..., :2]).max() > 0.1  # the smoother did something


def test_pinned_endpoint_position_comes_back_bit_for_bit_and_a_free_one_moves():
    """END_PINNED: the last position exactly, its heading Autoware's tangent (the previous
    0.1 s segment's, as every fixed point's; test_equals_dense_kkt_solve checks its value)."""
    plans = jnp.asarray(_moving(8))
    pinned = np.asarray(qs.smooth(plans, config=qs.END_PINNED, dt=DT))
    free = np.asarray(qs.smooth(plans, config=qs.END_FREE, dt=DT))
    plans = np.asarray(plans)
    np.testing.assert_array_equal(pinned[:, -1, :2], plans[:, -1, :2])
    moved = np.linalg.norm(free[:, -1, :2] - plans[:, -1, :2], axis=-1)
    assert np.all(moved > 0.0) and np.median(moved) > 0.01  # m
    assert np.abs(pinned[:, :-1, :2] - plans[:, :-1, :2]).max() > 0.1  # only the end is held
    for out in (pinned, free):  # the last heading: the tangent, not the input's (but < 1 mm)
        assert np.mean(out[:, -1, 2] != plans[:, -1, 2]) > 0.9


def test_a_path_shorter_than_half_a_metre_comes_back_bit_for_bit():
    g = _groups(6)
    standing, moving = g["standing"], g["recorded"][:8]
    assert len(standing) >= 10  # the logs' stops

    def scaled(length):  # the recorded paths shrunk to `length` metres, headings kept
        s = length / _path_length(moving)
        return np.concatenate([moving[..., :2] * s[:, None, None], moving[..., 2:]], axis=-1)

    plans = np.asarray(jnp.asarray(np.concatenate([standing, scaled(0.45), scaled(0.55)])))
    out = np.asarray(qs.smooth(jnp.asarray(plans), dt=DT))
    kept = len(standing) + len(moving)
    np.testing.assert_array_equal(out[:kept], plans[:kept])
    assert np.all(np.any(out[kept:] != plans[kept:], axis=(1, 2)))  # 0.55 m: smoothed


def test_a_plan_with_nan_comes_back_unchanged_and_leaves_the_others_alone():
    clean = np.asarray(jnp.asarray(_moving(6, per_kind=4)))
    bad = clean.copy()
    bad[1, 3, 0] = np.nan
    bad[5, 0, 2] = np.nan  # a heading only
    out = np.asarray(qs.smooth(jnp.asarray(bad), dt=DT))
    ref = np.asarray(qs.smooth(jnp.asarray(clean), dt=DT))
    np.testing.assert_array_equal(out[[1, 5]], bad[[1, 5]])  # NaN where it was, nowhere else
    others = np.setdiff1d(np.arange(len(bad)), [1, 5])
    np.testing.assert_array_equal(out[others], ref[others])
    assert np.isfinite(out[others]).all() and np.any(ref[1] != clean[1])


# --- dtype, weights, configuration, batching ----------------------------------------------


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_float32_agrees_with_float64(x64, name):
    plans = _moving(8)
    o64 = _closed_form(8, name)
    o32 = np.asarray(qs.smooth(jnp.asarray(plans, jnp.float32), config=CONFIGS[name], dt=DT))
    assert o32.dtype == np.float32
    np.testing.assert_allclose(o32[..., :2], o64[..., :2], rtol=0, atol=F32_POS_TOL)
    step = np.linalg.norm(np.diff(plans[..., :2], axis=-2, prepend=0.0), axis=-1)
    fast = step.min(-1) >= DT  # >= 1 m/s at every waypoint
    assert fast.sum() >= 100
    dh = _wrap(o32[fast, :, 2] - o64[fast, :, 2])
    np.testing.assert_allclose(dh, 0.0, atol=F32_HEADING_TOL)


def test_velocity_based_weights():
    speeds = np.array([0.0, 0.1, 0.3, 0.5, 3.0, 30.0])  # m/s
    p0 = np.zeros((speeds.size, 11, 2))
    p0[..., 0] = speeds[:, None] * TAU * np.arange(11)  # straight, constant speed
    p0 = jnp.asarray(p0)
    w = np.asarray(jax.vmap(lambda p: qs.fidelity_weights(p, qs.END_FREE))(p0))
    ref = 0.01 + 0.99 / (1.0 + np.exp(-50.0 * (speeds - 0.3)))
    np.testing.assert_allclose(w, np.broadcast_to(ref[:, None], w.shape), rtol=1e-5)
    np.testing.assert_allclose(w[0], 0.01, rtol=1e-4)  # standing: 0.01 (+ 3e-7)
    np.testing.assert_allclose(w[2], 0.505, rtol=1e-5)  # the threshold: half way
    np.testing.assert_allclose(w[-2:], 1.0, rtol=1e-6)  # >> 0.3 m/s
    flat = qs.AutowareQPConfig(velocity_based=False, weight_fidelity=2.5)
    np.testing.assert_array_equal(np.asarray(qs.fidelity_weights(p0[0], flat)), 2.5)


def test_fidelity_weights_on_real_plans_match_numpy(x64):
    p0 = np.stack([_resample(p) for p in _moving(8, per_kind=20)])
    w = jax.vmap(lambda p: qs.fidelity_weights(p, qs.END_FREE))(jnp.asarray(p0))
    np.testing.assert_allclose(w, np.stack([_weights(p) for p in p0]), rtol=1e-12)


@pytest.mark.parametrize(
    "field, value",
    [
        ("weight_smoothness", 0.0),
        ("weight_smoothness", -1.0),
        ("weight_fidelity", 0.0),
        ("min_fidelity", -0.01),
        ("max_fidelity", 0.0),
        ("weight_smoothness", float("nan")),
        ("time_step", 0.0),
        ("fixed_start", 0),
        ("fixed_end", -1),
    ],
)
def test_bad_config_raises_naming_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        qs.AutowareQPConfig(**{field: value})


@pytest.mark.parametrize("dt", [0.25, 0.05, 0.55])
def test_dt_not_a_multiple_of_the_time_step_raises(dt):
    plan = jnp.asarray(helpers.arc())
    with pytest.raises(ValueError, match="time_step"):
        qs.autoware_qp(plan, dt=dt)
    with pytest.raises(ValueError, match="time_step"):
        qs.smooth(plan[None], dt=dt)


def test_whole_multiples_of_the_time_step_are_accepted():
    assert [qs.substeps(dt, 0.1) for dt in (0.1, 0.2, 0.3, 0.5, 1.0)] == [1, 2, 3, 5, 10]


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_smooth_of_a_batch_equals_a_loop_of_autoware_qp(name):
    config = CONFIGS[name]
    f, em = _logs()
    plans = jnp.asarray(em[:4, :, :6])  # (W, S, N, 3)
    out = np.asarray(qs.smooth(plans, config=config, dt=DT))
    assert out.shape == plans.shape and out.dtype == plans.dtype
    one = jax.jit(functools.partial(qs.autoware_qp, config=config, dt=DT))
    loop = np.stack([np.stack([np.asarray(one(p)) for p in row]) for row in plans])
    # float32: the batched and the one-plan programs round differently, and the masked system
    # amplifies it (measured 9e-5 on these plans); float64: a few ulps
    tol = 1e-12 if out.dtype == np.float64 else 1e-3
    np.testing.assert_allclose(out, loop, rtol=0, atol=tol)
    assert np.abs(out - np.asarray(plans)).max() > 0.01
