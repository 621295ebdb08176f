"""Gradients of eco.refine(...).poses by implicit differentiation, against finite differences.

The refined plan x*(theta) is a function of theta = (log weights, input plan, history) through
the optimality condition grad_x f(x*, theta) = 0. Both backends differentiate that condition
(jaxopt ``implicit_diff`` for L-BFGS, ``lax.custom_root`` for LM); the iterations are never
differentiated. References here:
- central finite differences of the *solved* plan (float64, solver tolerance 1e-11 so that solve
  noise, ~1e-10 / h, stays far below the 1e-4 tolerance; every solve behind a difference must
  report convergence, or the difference measures the stopping point, not the derivative),
  compared column by column, skipping the
  (plan, column) pairs whose turn-penalty active set differs between theta - h, theta, theta + h
  (the gate is recomputed here in numpy, independently of ``cost``);
- exact identities: scale invariance of the argmin in the weights (Euler's relation
  sum_k dx*/d log w_k = 0), the pinned endpoint passing straight through (identity Jacobian, zero
  w.r.t. everything else), missing history rows getting exactly zero gradient, and the batch
  Jacobian being block diagonal with blocks equal to the one-plan Jacobians.

At a gate switch x*(theta) is continuous but only piecewise smooth: the excess |c_i| - c0 enters
squared, so C is C^1 and the implicit gradient is the one-sided derivative of the active set found
at the solution (a gate exactly at the threshold counts as closed). A switch of the 0.1 m
segment-length gate makes J itself jump, and x* may jump with it: no derivative exists there.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eco_jax as eco

from . import helpers

C0, L0 = 0.5, 0.1  # m^2, m: the turn-penalty threshold and minimum segment (ECO, Sec. III)
RTOL = 1e-4
H_REL = 1e-4  # finite-difference step: relative for log-weights, metres / radians for poses
W0 = np.log([3.0, 8.0, 0.05])


def _backends():
    """Solver configs of every backend refine accepts, tight enough for finite differences."""
    out = [pytest.param(eco.LbfgsConfig(tol=1e-11, maxiter=2000), id="lbfgs")]
    try:
        from eco_jax.refine import _solver_config
        from eco_jax.solvers import gauss_newton

        # tol 1e-10 (1 + f). Before the LM precision test existed, a tighter 1e-12 stalled at
        # the cap on perturbed plans 1e-8 m off the optimum, which read as a 6e-3 "gradient gap"
        cfg = gauss_newton.GaussNewtonConfig(tol=1e-10, maxiter=500)
        _solver_config(cfg)  # raises until refine routes the LM backend
        out.append(pytest.param(cfg, id="lm"))
    except (ImportError, ValueError, TypeError):
        pass
    return out


BACKENDS = _backends()


@pytest.fixture(scope="module")
def data():
    """8 real-log windows (nuScenes) with emulated plans; one has a partial history and one an
    active turn gate at the optimum."""
    with jax.enable_x64(True):
        plans, hist, mask, _ = helpers.real_plans(limit=8, seed=0)
        return jnp.asarray(plans), jnp.asarray(hist), jnp.asarray(mask)


@jax.jit(static_argnames="solver")
def _solve(log_w, plans, hist, mask, solver):
    w = eco.Weights(*jnp.exp(log_w))
    res = eco.refine(plans, hist, mask, weights=w, solver=solver)
    return res.poses, res.converged


def _poses(log_w, plans, hist, mask, solver):
    """Refined poses; asserts every plan converged when called on concrete arrays (the FD
    evaluations), since a stalled solve makes a difference quotient meaningless."""
    poses, converged = _solve(log_w, plans, hist, mask, solver)
    if not isinstance(converged, jax.core.Tracer):
        assert np.all(converged), f"solve did not converge for plans {np.argwhere(~converged)}"
    return poses


@pytest.fixture(scope="module", params=BACKENDS)
def case(request, data):
    """(solver, data, Jacobians of refine(...).poses w.r.t. (log w, plans, history)), one
    reverse-mode ``jax.jacrev`` per backend, shared by the tests below."""
    solver = request.param
    plans, hist, mask = data
    with jax.enable_x64(True):
        jac = jax.jacrev(_poses, argnums=(0, 1, 2))(jnp.asarray(W0), plans, hist, mask, solver)
        return solver, data, tuple(np.asarray(j) for j in jac)


def _gates(poses, hist, mask):
    """Numpy turn-penalty gate of each plan: (B, M-2) bool, M = K + 1 + N (independent of cost)."""
    poses, hist, mask = (np.asarray(a) for a in (poses, hist, mask))
    b = poses.shape[0]
    z = np.concatenate([hist[..., :2], np.zeros((b, 1, 2)), poses[..., :2]], axis=1)
    ok = np.concatenate([mask, np.ones((b, 1 + poses.shape[1]), bool)], axis=1)
    a, c = z[:, 1:-1] - z[:, :-2], z[:, 2:] - z[:, 1:-1]
    cross = a[..., 0] * c[..., 1] - a[..., 1] * c[..., 0]
    exists = ok[:, :-2] & ok[:, 1:-1] & ok[:, 2:]
    long = (np.hypot(*np.moveaxis(a, -1, 0)) > L0) & (np.hypot(*np.moveaxis(c, -1, 0)) > L0)
    return exists & long & (np.abs(cross) > C0)


def _check_columns(jac_cols, fd_cols, same_gate, rtol=RTOL):
    """Compare (B, C, N*3) columns where the gate is unchanged: the error of each column is at
    most RTOL times the plan's whole Jacobian (Frobenius) norm, and RTOL times the column's own
    norm for columns above 1% of it. Returns how many (plan, column) pairs were checked."""
    err = np.linalg.norm(jac_cols - fd_cols, axis=-1)
    col = np.linalg.norm(fd_cols, axis=-1)
    whole = np.linalg.norm(fd_cols, axis=(1, 2))[:, None]
    bad = same_gate & ((err > rtol * whole) | ((col > 1e-2 * whole) & (err > rtol * col)))
    assert not bad.any(), (
        f"implicit vs FD mismatch at (plan, column) {np.argwhere(bad)[:5].tolist()}: "
        f"err {err[bad][:5]}, column norm {col[bad][:5]}"
    )
    return int(same_gate.sum())


def _central(fp, fm, h):
    """Central difference of poses; heading differences wrapped, since a heading may land on
    another 2 pi branch between the two solves (the objective is invariant to that)."""
    diff = np.array(fp - fm)
    diff[..., 2] = (diff[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return diff / (2 * h)


def _fd_columns(f, x, gate_of, h):
    """Central differences of f (B, N, 3) w.r.t. every entry of x (B, ...), one entry of all plans
    at a time (plans are independent). Returns (B, C, N*3) columns and (B, C) same-gate flags."""
    b = x.shape[0]
    flat = x.reshape(b, -1)
    g0 = gate_of(f(x))
    cols, same = [], []
    for j in range(flat.shape[1]):
        e = jnp.zeros_like(flat).at[:, j].set(h).reshape(x.shape)
        fp, fm = f(x + e), f(x - e)
        cols.append(_central(fp, fm, h).reshape(b, -1))
        gp, gm = gate_of(fp), gate_of(fm)
        same.append(np.all((gp == g0) & (gm == g0), axis=-1))
    return np.stack(cols, axis=1), np.stack(same, axis=1)


def _diag_blocks(jac, b):
    """(B, N, 3, B, ...) batch Jacobian -> (B, N, 3, ...) per-plan blocks."""
    return np.stack([jac[i, :, :, i] for i in range(b)])


@pytest.mark.slow
def test_weight_gradient_matches_fd(x64, case):
    solver, (plans, hist, mask), (d_w, _, _) = case
    b = plans.shape[0]
    jac_cols = np.moveaxis(d_w.reshape(b, -1, 3), -1, 1)  # (B, 3, N*3)
    f = lambda lw: _poses(lw, plans, hist, mask, solver)  # noqa: E731
    log_w = jnp.asarray(W0)
    g0 = _gates(f(log_w), hist, mask)
    cols, same = [], []
    for k in range(3):
        e = H_REL * jnp.eye(3)[k]
        fp, fm = f(log_w + e), f(log_w - e)
        cols.append(_central(fp, fm, H_REL).reshape(b, -1))
        same.append(np.all((_gates(fp, hist, mask) == g0) & (_gates(fm, hist, mask) == g0), -1))
    fd, same = np.stack(cols, axis=1), np.stack(same, axis=1)
    assert _check_columns(jac_cols, fd, same, RTOL) >= 0.9 * same.size
    # w_c matters only where a turn gate is active at the optimum: exactly zero elsewhere
    active = g0.any(axis=-1)
    assert active.any() and not active.all()
    np.testing.assert_array_equal(jac_cols[~active, 1], 0.0)


@pytest.mark.slow
def test_plan_gradient_matches_fd(x64, case):
    solver, (plans, hist, mask), (_, d_p, _) = case
    b, n = plans.shape[:2]
    diag = _diag_blocks(d_p, b)  # (B, N, 3, N, 3)
    jac_cols = np.moveaxis(diag.reshape(b, n * 3, n * 3), -1, 1)
    f = lambda p: _poses(jnp.asarray(W0), p, hist, mask, solver)  # noqa: E731
    fd, same = _fd_columns(f, plans, lambda q: _gates(q, hist, mask), H_REL)
    assert _check_columns(jac_cols, fd, same, RTOL) >= 0.9 * same.size


@pytest.mark.slow
def test_history_gradient_matches_fd(x64, case):
    solver, (plans, hist, mask), (_, _, d_h) = case
    b, n, k = plans.shape[0], plans.shape[1], hist.shape[1]
    diag = _diag_blocks(d_h, b)  # (B, N, 3, K, 3)
    jac_cols = np.moveaxis(diag.reshape(b, n * 3, k * 3), -1, 1)
    f = lambda h: _poses(jnp.asarray(W0), plans, h, mask, solver)  # noqa: E731
    fd, same = _fd_columns(f, hist, lambda q: _gates(q, hist, mask), H_REL)
    present = np.repeat(np.asarray(mask), 3, axis=1)  # FD of a missing row is 0 as well
    assert _check_columns(jac_cols, fd, same & present, RTOL) >= 0.8 * same.size
    # a missing history pose never influences the plan: exactly zero gradient
    missing = np.argwhere(~np.asarray(mask))
    assert len(missing)
    for i, row in missing:
        np.testing.assert_array_equal(diag[i, :, :, row], 0.0)


@pytest.mark.slow
def test_weight_gradient_is_scale_invariant(x64, case):
    """argmin is unchanged by w -> lambda w, so sum_k d x* / d log w_k = 0 (Euler)."""
    _, _, (d_w, _, _) = case
    np.testing.assert_allclose(d_w.sum(axis=-1), 0.0, atol=1e-6 * np.abs(d_w).max())


@pytest.mark.slow
def test_pinned_endpoint_passes_straight_through(x64, case):
    """d endpoint_out / d endpoint_in = I; zero w.r.t. other rows, the history and the weights."""
    _, (plans, _, _), (d_w, d_p, d_h) = case
    b = plans.shape[0]
    end_p = d_p[:, -1].copy()  # (B, 3, B, N, 3)
    for i in range(b):
        np.testing.assert_array_equal(end_p[i, :, i, -1], np.eye(3))
        end_p[i, :, i, -1] = 0.0
    np.testing.assert_array_equal(end_p, 0.0)
    np.testing.assert_array_equal(d_w[:, -1], 0.0)
    np.testing.assert_array_equal(d_h[:, -1], 0.0)


@pytest.mark.slow
def test_batched_jacobian_is_block_diagonal(x64, case):
    """Plans of a batch are independent problems: every cross-plan block is exactly zero."""
    _, (plans, _, _), (_, d_p, d_h) = case
    b = plans.shape[0]
    for i in range(b):
        for j in range(b):
            if i != j:
                np.testing.assert_array_equal(d_p[i, :, :, j], 0.0)
                np.testing.assert_array_equal(d_h[i, :, :, j], 0.0)


@pytest.mark.slow
def test_position_plan_endpoint_and_fd(x64, data):
    """(N, 2) plans: headings derived from positions; the endpoint position is the input's, and
    the Jacobian w.r.t. positions matches finite differences."""
    plans, hist, mask = data
    plans, hist, mask = plans[:3, :, :2], hist[:3], mask[:3]
    solver = eco.LbfgsConfig(tol=1e-11, maxiter=2000)
    f = lambda p: _poses(jnp.asarray(W0), p, hist, mask, solver)  # noqa: E731
    jac = np.asarray(jax.jacrev(f)(plans))  # (B, N, 3, B, N, 2)
    b, n = plans.shape[:2]
    diag = _diag_blocks(jac, b)  # (B, N, 3, N, 2)
    for i in range(b):
        np.testing.assert_array_equal(diag[i, -1, :2, -1], np.eye(2))
        np.testing.assert_array_equal(diag[i, -1, :2, :-1], 0.0)
    jac_cols = np.moveaxis(diag.reshape(b, n * 3, n * 2), -1, 1)
    fd, same = _fd_columns(f, plans, lambda q: _gates(q, hist, mask), H_REL)
    assert _check_columns(jac_cols, fd, same, RTOL) >= 0.9 * same.size
