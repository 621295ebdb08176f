"""Baseline trajectory operators of the ECO paper's Fig. 6, under ECO's boundary conditions.

Notation (one plan x0_0 .. x0_{N-1}, history h_-K .. h_-1 with mask m, current pose h_0 = 0)

    z = (h_-K .. h_-1, h_0, x0_0 .. x0_{N-1}),  M = K + 1 + N rows, row r at time (r - K - 1) dt
    anchored rows   the history rows that exist and h_0: never moved, used as data or constraints
    pinned row      the endpoint x_{N-1} = x0_{N-1}, returned bit for bit
    free rows       x_0 .. x_{N-2}: what each operator changes

Headings are smoothed in the unwrapped sequence theta_r = theta_0 + sum wrap(theta_r - theta_{r-1})
(filters) or taken from the operator's own model (spline tangent, bicycle state, ensemble circular
mean); every output heading is wrapped to [-pi, pi).

Operators (each a pure jnp function of one plan; vmap for batches):

    ``smoothing_spline``   least-squares cubic smoothing spline, s = N (FITPACK's smoothing norm)
    ``savgol``             Savitzky-Golay, window 5, order 2 (scipy's ``mode="interp"`` edges)
    ``moving_average``     3-point centred moving average
    ``bicycle_fit``        constrained kinematic-bicycle fit (box-limited accel / steering rate)
    ``temporal_ensemble``  exponentially weighted ensemble of overlapping consecutive plans
    ``autoware_qp``        Autoware's QP trajectory smoother (``qp_smoother``: end free or pinned)

Spline. FITPACK (``scipy.interpolate.UnivariateSpline``, ``make_splrep``) minimises the smoothing
norm eta = sum_j (jump of g''' at interior knot j)^2 subject to sum_r w_r^2 (y_r - g(t_r))^2 <= s,
adding knots until the constraint can be met; when the least-squares cubic polynomial already
meets it, FITPACK returns that polynomial. Knot selection is a data-dependent loop that does not
batch, so here the knot set is fixed to every sample time (the set FITPACK grows towards) and the
multiplier is found by bisection in log space: g = argmin sum_free (y - g)^2 + lam eta subject to
g = y at the anchored and pinned rows, with the largest lam (up to ``SPLINE_LAM_MAX``, the cubic
polynomial limit) whose residual is <= s. Whenever FITPACK stops at the polynomial, the two agree
(tested against ``UnivariateSpline``); otherwise the residual equals s exactly (tested against an
independent scipy ``BSpline`` + SLSQP solve of the same problem). x and y share one lam
(a parametric curve, as ``splprep``: the residual is summed over both), headings are the spline's
tangent direction. No scipy on the hot path.

Bicycle. The kinematic bicycle of Kong et al. (2015), in its rear-axle form (``control.bicycle``,
the plant of the nuPlan / HUGSIM tracker): state (x, y, theta, v, delta), inputs (a, phi). The
inputs u_0 .. u_{N-1} and the initial (v, delta) are fitted by Levenberg-Marquardt so that the
rollout from h_0 matches the plan; box limits hold exactly through u = mid + half tanh(r).

References:
    P. Dierckx, "An algorithm for smoothing, differentiation and integration of experimental data
        using spline functions", J. Comput. Appl. Math. 1 (1975) (FITPACK's smoothing criterion).
    A. Savitzky, M. J. E. Golay, "Smoothing and differentiation of data by simplified least
        squares procedures", Anal. Chem. 36 (1964).
    J. Kong, M. Pfeiffer, G. Schildbach, F. Borrelli, "Kinematic and dynamic vehicle models for
        autonomous driving control design", IEEE IV 2015.
    T. Z. Zhao et al., "Learning fine-grained bimanual manipulation with low-cost hardware" (ACT,
        temporal ensembling), RSS 2023.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _linalg
from ._types import Array, Bool, Float
from .control import bicycle
from .frames import from_ego, to_ego
from .qp_smoother import AutowareQPConfig, autoware_qp  # noqa: F401  (the industry peer)
from .trajectory import wrap

SAVGOL_WINDOW = 5  # samples
SAVGOL_ORDER = 2  # polynomial order
MA_WINDOW = 3  # samples
SPLINE_LAM_MIN = 1e-8  # smoothing-norm multiplier at the interpolating end (dimensionless)
SPLINE_LAM_MAX = 1e14  # at the cubic-polynomial end
SPLINE_BISECTIONS = 60  # bisection steps in log(lam)
MIN_TANGENT = 0.05  # m per step: below this the spline tangent gives no heading (input kept)
ENSEMBLE_DECAY = 0.5  # 1 / plan age in steps: weight exp(-decay * age), ACT-style
BICYCLE_ITERATIONS = 30  # Levenberg-Marquardt steps
BICYCLE_HEADING_WEIGHT = 2.0  # m / rad: heading residual scale
BICYCLE_END_WEIGHT = 10.0  # endpoint position residual weight (dimensionless)
BICYCLE_SMOOTH_WEIGHT = 0.3  # weight on input changes per step (s)
BICYCLE_INIT_WEIGHT = 3.0  # weight tying (v, delta) at h_0 to the history's estimate (s, m/rad)


class BicycleLimits(NamedTuple):
    """Box limits of the bicycle fit (a pytree).

    Attributes:
        min_accel: lower bound on a, m/s^2 (the paper's braking limit).
        max_accel: upper bound on a, m/s^2 (the paper's limit).
        max_steer_rate: bound on |phi|, rad/s (the HUGSIM / nuPlan tracker's).
        max_steer: bound on |delta| at h_0, rad (the tracker's).
        max_speed: bound on v at h_0, m/s (v in [0, max_speed]).
    """

    min_accel: float = -4.05  # m/s^2
    max_accel: float = 4.89  # m/s^2
    max_steer_rate: float = 0.4  # rad/s
    max_steer: float = jnp.pi / 3.0  # rad
    max_speed: float = 40.0  # m/s


def _sequence(plan, history, history_mask):
    """z (M, 3) with unwrapped headings, its validity (M,), and the anchored rows (M,)."""
    plan = jnp.asarray(plan)
    n = plan.shape[0]
    if history is None:
        history = jnp.zeros((0, 3), plan.dtype)
    history = jnp.asarray(history, plan.dtype)
    k = history.shape[0]
    hmask = jnp.ones((k,), bool) if history_mask is None else jnp.asarray(history_mask, bool)
    hist = jnp.where(hmask[:, None], history, jnp.zeros_like(history))
    z = jnp.concatenate([hist, jnp.zeros((1, 3), plan.dtype), plan], axis=0)
    valid = jnp.concatenate([hmask, jnp.ones((1 + n,), bool)])
    dth = wrap(jnp.diff(z[:, 2]))
    theta = jnp.concatenate([z[:1, 2], z[0, 2] + jnp.cumsum(dth)])
    z = jnp.concatenate([z[:, :2], theta[:, None]], axis=1)
    anchored = jnp.concatenate([hmask, jnp.ones((1,), bool), jnp.zeros((n,), bool)])
    return z, valid, anchored


def _finish(plan, x_free):
    """Rows 0..N-2 from the operator (headings wrapped), endpoint from the input bit for bit."""
    plan = jnp.asarray(plan)
    x_free = jnp.concatenate([x_free[:, :2], wrap(x_free[:, 2:])], axis=1)
    return jnp.concatenate([x_free, plan[-1:]], axis=0)


def local_polynomial(
    z: Float[Array, "M C"], valid: Bool[Array, "M"], rows: Array, *, window: int, order: int
) -> Float[Array, "R C"]:
    """Weighted local polynomial fit evaluated at `rows` (Savitzky-Golay in general form).

    At row r the window of `window` samples is centred on r and shifted to stay inside
    [first valid row, M - 1]; invalid samples get weight 0. With every sample valid this is
    ``scipy.signal.savgol_filter(z, window, order, mode="interp", axis=0)``.

    Args:
        z: (M, C) samples at unit spacing.
        valid: (M,) True where a sample exists.
        rows: (R,) int rows to evaluate.
        window: odd window length, samples (static).
        order: polynomial order < window (static).

    Returns:
        (R, C) smoothed values.
    """
    m = z.shape[0]
    first = jnp.argmax(valid)
    half = window // 2

    def one(r):
        start = jnp.clip(r - half, first, m - window)
        idx = start + jnp.arange(window)
        t = (idx - r).astype(z.dtype)
        w = valid[idx].astype(z.dtype)
        v = t[:, None] ** jnp.arange(order + 1, dtype=z.dtype)[None, :]
        a = v.T @ (w[:, None] * v)
        b = v.T @ (w[:, None] * z[idx])
        return _linalg.solve(a, b)[0]

    return jax.vmap(one)(rows)


def savgol(
    plan: Float[Array, "N 3"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Bool[Array, "K"] | None = None,
) -> Float[Array, "N 3"]:
    """Savitzky-Golay filter (window 5, order 2) of the extended trajectory, plan rows only.

    The filter runs over z = (history, h_0, plan), so x_0 is smoothed with the executed poses as
    neighbours; anchored rows are not returned (never moved) and the endpoint is pinned. Near
    the end the window is shifted inside the data (scipy's ``mode="interp"``).

    Args:
        plan: (N, 3) plan poses (x, y, theta), ego frame, metres / radians; N + 1 >= 5.
        history: (K, 3) executed poses, oldest first, or None.
        history_mask: (K,) bool, False where a history pose is missing; None = all exist.

    Returns:
        (N, 3) smoothed plan, endpoint equal to the input's.
    """
    z, valid, _ = _sequence(plan, history, history_mask)
    n = plan.shape[0]
    rows = z.shape[0] - n + jnp.arange(n - 1)
    out = local_polynomial(z, valid, rows, window=SAVGOL_WINDOW, order=SAVGOL_ORDER)
    return _finish(plan, out)


def moving_average(
    plan: Float[Array, "N 3"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Bool[Array, "K"] | None = None,
) -> Float[Array, "N 3"]:
    """3-point centred moving average of the extended trajectory, plan rows only.

    x_i <- (z_{r-1} + z_r + z_{r+1}) / 3 at the row r of x_i, for x_0 .. x_{N-2} (x_0's left
    neighbour is h_0, which always exists); the endpoint is pinned.

    Args:
        plan: (N, 3) plan poses, ego frame.
        history: (K, 3) executed poses or None.
        history_mask: (K,) bool or None.

    Returns:
        (N, 3) smoothed plan.
    """
    z, valid, _ = _sequence(plan, history, history_mask)
    n = plan.shape[0]
    rows = z.shape[0] - n + jnp.arange(n - 1)
    out = local_polynomial(z, valid, rows, window=MA_WINDOW, order=0)
    return _finish(plan, out)


def _uniform_bspline_matrices(m: int) -> tuple[np.ndarray, ...]:
    """Cardinal cubic B-splines on knots 0..M-1 (coefficients c_-1 .. c_M, M + 2 of them).

    Returns numpy float64 (built at trace time, M is static): values at the sites (M, M+2),
    first derivatives (M, M+2), third-derivative jumps at the interior knots 1 .. M-2
    (M-2, M+2; the fourth difference of the coefficients), an orthonormal basis of the cubic
    polynomials (the jumps' null space, (M+2, 4)) and of its complement (M+2, M-2).
    """
    val = np.zeros((m, m + 2))
    der = np.zeros((m, m + 2))
    for r in range(m):
        val[r, r : r + 3] = (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0)
        der[r, r], der[r, r + 2] = -0.5, 0.5
    jump = np.zeros((m - 2, m + 2))
    for j in range(1, m - 1):
        jump[j - 1, j - 1 : j + 4] = (1.0, -4.0, 6.0, -4.0, 1.0)
    _, _, vt = np.linalg.svd(jump)
    return val, der, jump, vt[m - 2 :].T, vt[: m - 2].T


class SplineFit(NamedTuple):
    """A fitted smoothing spline (positions), for diagnostics and tests.

    Attributes:
        coef: (M + 2, 2) cardinal B-spline coefficients c_-1 .. c_M of x(t) and y(t), t in steps.
        lam: multiplier of the smoothing norm.
        residual: sum over free rows of |p - g|^2, m^2.
    """

    coef: Float[Array, "M+2 2"]
    lam: Float[Array, ""]
    residual: Float[Array, ""]


def _spline_solve(mats, y, data_w, constrained, mu):
    """argmin sum data_w (y - B c)^2 + |J c|^2 / mu  s.t. (B c)_r = y_r where constrained.

    Solved in the split c = N a + sqrt(mu) R beta (N: cubics, R: their complement), which stays
    well conditioned as mu -> 0 (the cubic-polynomial limit).
    """
    val, _, jump, null, comp = (jnp.asarray(a, y.dtype) for a in mats)
    s = jnp.sqrt(mu)
    basis = jnp.concatenate([null, s * comp], axis=1)  # c = basis @ (a, beta)
    g = val @ basis
    jr = jnp.concatenate([jnp.zeros((jump.shape[0], 4), y.dtype), jump @ comp], axis=1)
    h = 2.0 * (g.T @ (data_w[:, None] * g) + jr.T @ jr)
    a = jnp.where(constrained[:, None], g, 0.0)
    kkt = jnp.block([[h, a.T], [a, jnp.diag(jnp.where(constrained, 0.0, 1.0))]])
    rhs = jnp.concatenate(
        [2.0 * g.T @ (data_w[:, None] * y), jnp.where(constrained[:, None], y, 0.0)]
    )
    coef = basis @ _linalg.solve(kkt, rhs)[: basis.shape[1]]
    res = jnp.sum(data_w[:, None] * (val @ coef - y) ** 2)
    return coef, res


def spline_fit(
    z: Float[Array, "M 2"], data_w: Float[Array, "M"], constrained: Bool[Array, "M"], s
) -> SplineFit:
    """Fit the smoothing spline with residual <= s (see the module docstring).

    Args:
        z: (M, 2) positions at unit-spaced times (steps).
        data_w: (M,) weight of each row in the residual (1 free, 0 otherwise).
        constrained: (M,) rows the spline must pass through.
        s: smoothing factor, m^2.

    Returns:
        SplineFit.
    """
    mats = _uniform_bspline_matrices(z.shape[0])
    # u = log(mu) = -log(lam); the residual grows as mu falls
    lo = jnp.log(jnp.asarray(1.0 / SPLINE_LAM_MAX, z.dtype))
    hi = jnp.log(jnp.asarray(1.0 / SPLINE_LAM_MIN, z.dtype))

    def resid(u):
        return _spline_solve(mats, z, data_w, constrained, jnp.exp(u))[1]

    def body(_, bounds):
        a, b = bounds
        mid = 0.5 * (a + b)
        ok = resid(mid) <= s
        return jnp.where(ok, a, mid), jnp.where(ok, mid, b)

    _, b = lax.fori_loop(0, SPLINE_BISECTIONS, body, (lo, hi))
    u = jnp.where(resid(lo) <= s, lo, b)
    coef, res = _spline_solve(mats, z, data_w, constrained, jnp.exp(u))
    return SplineFit(coef=coef, lam=jnp.exp(-u), residual=res)


def smoothing_spline(
    plan: Float[Array, "N 3"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Bool[Array, "K"] | None = None,
    *,
    s: float | None = None,
) -> Float[Array, "N 3"]:
    """Least-squares cubic smoothing spline through the anchors, residual s = N (default).

    The spline of x(t) and y(t) passes through the existing history poses, h_0 and the endpoint,
    and fits x0_0 .. x0_{N-2} with sum |p_i - g(t_i)|^2 <= s (see the module docstring for the
    relation to FITPACK); headings are the spline's tangent directions (the input heading where
    the spline barely moves).

    Args:
        plan: (N, 3) plan poses, ego frame, metres / radians.
        history: (K, 3) executed poses or None.
        history_mask: (K,) bool or None.
        s: smoothing factor, m^2 (None: N, the paper's setting).

    Returns:
        (N, 3) smoothed plan, endpoint equal to the input's.
    """
    plan = jnp.asarray(plan)
    n = plan.shape[0]
    z, valid, anchored = _sequence(plan, history, history_mask)
    m = z.shape[0]
    free = jnp.zeros((m,), bool).at[m - n : m - 1].set(True)
    constrained = anchored | (jnp.arange(m) == m - 1)
    s = float(n) if s is None else s
    fit = spline_fit(z[:, :2], free.astype(z.dtype), constrained, s)
    val, der = (jnp.asarray(a, z.dtype) for a in _uniform_bspline_matrices(m)[:2])
    pos = (val @ fit.coef)[m - n : m - 1]
    tan = (der @ fit.coef)[m - n : m - 1]
    speed_sq = jnp.sum(tan**2, axis=-1)
    moving = speed_sq > MIN_TANGENT**2
    safe = jnp.where(moving[:, None], tan, jnp.ones_like(tan))
    theta = jnp.where(moving, jnp.arctan2(safe[:, 1], safe[:, 0]), plan[:-1, 2])
    return _finish(plan, jnp.concatenate([pos, theta[:, None]], axis=1))


def _box(raw, lo, hi):
    return 0.5 * (hi + lo) + 0.5 * (hi - lo) * jnp.tanh(raw)


def _unbox(value, lo, hi):
    t = (2.0 * value - (hi + lo)) / (hi - lo)
    return jnp.arctanh(jnp.clip(t, -0.99, 0.99))


class BicycleFit(NamedTuple):
    """Fitted bicycle inputs and their rollout (``bicycle_rollout``).

    Attributes:
        states: (N + 1, 5) rollout from h_0 (row 0), states at x_0 .. x_{N-1} after it.
        inputs: (N, 2) accelerations (m/s^2) and steering rates (rad/s), within the box limits.
    """

    states: Float[Array, "N+1 5"]
    inputs: Float[Array, "N 2"]


def _bicycle_decode(params, limits: BicycleLimits, n: int):
    v0 = _box(params[0], 0.0, limits.max_speed)
    d0 = _box(params[1], -limits.max_steer, limits.max_steer)
    acc = _box(params[2 : 2 + n], limits.min_accel, limits.max_accel)
    rate = _box(params[2 + n :], -limits.max_steer_rate, limits.max_steer_rate)
    return v0, d0, jnp.stack([acc, rate], axis=-1)


class _Rollout(NamedTuple):
    """The decoded fit parameters and their rollout from h_0 (``_bicycle_states``)."""

    states: Float[Array, "N+1 5"]
    v0: Float[Array, ""]  # m/s at h_0
    d0: Float[Array, ""]  # rad at h_0
    inputs: Float[Array, "N 2"]


def _bicycle_states(params, limits: BicycleLimits, n: int, dt, dtype) -> _Rollout:
    """The rollout from h_0 of the decoded parameters."""
    v0, d0, u = _bicycle_decode(params, limits, n)
    s0 = jnp.stack([jnp.zeros((), dtype), jnp.zeros((), dtype), jnp.zeros((), dtype), v0, d0])
    return _Rollout(bicycle.rollout(s0, u, dt), v0, d0, u)


class _HistoryState(NamedTuple):
    """(v, delta) at h_0 estimated from the history (``_history_state``), and which exist."""

    v: Float[Array, ""]  # m/s
    delta: Float[Array, ""]  # rad
    has_v: Bool[Array, ""]
    has_d: Bool[Array, ""]


def _history_state(history, history_mask, dt) -> _HistoryState:
    """(v, delta) at h_0 estimated from h_-1 -> h_0 (and h_-2), and whether each exists."""
    k = history.shape[0]
    zero = jnp.zeros((), history.dtype)
    if k == 0:
        return _HistoryState(zero, zero, jnp.zeros((), bool), jnp.zeros((), bool))
    h1 = history[-1]
    d = -h1[:2]
    v = (d[0] * jnp.cos(h1[2]) + d[1] * jnp.sin(h1[2])) / dt
    yaw_rate = wrap(-h1[2]) / dt
    moving = jnp.abs(v) > bicycle.MIN_SPEED
    safe_v = jnp.where(moving, v, jnp.ones_like(v))
    delta = jnp.where(moving, jnp.arctan(bicycle.WHEELBASE * yaw_rate / safe_v), zero)
    has = history_mask[-1]
    return _HistoryState(v, delta, has, has & moving)


def _bicycle_start(plan, start: _HistoryState, limits: BicycleLimits, dt):
    """The raw parameters of the warm start: (v, delta) at h_0 from the history where it has
    them, else the speed of the plan's first step and no steering; inputs zero (mid-box for the
    rates)."""
    n, dtype = plan.shape[0], plan.dtype
    v_plan = jnp.linalg.norm(plan[0, :2]) / dt
    v_init = jnp.where(start.has_v, start.v, v_plan)
    d_init = jnp.where(start.has_d, start.delta, 0.0)
    return jnp.concatenate(
        [
            _unbox(v_init, 0.0, limits.max_speed)[None],
            _unbox(d_init, -limits.max_steer, limits.max_steer)[None],
            jnp.full((n,), _unbox(jnp.zeros((), dtype), limits.min_accel, limits.max_accel)),
            jnp.zeros((n,), dtype),
        ]
    )


def _bicycle_residual(params, *, plan, start: _HistoryState, limits: BicycleLimits, dt):
    """The fit's residuals: positions and headings of x_0 .. x_{N-2}, the weighted endpoint,
    the input changes, and the prior tying (v, delta) at h_0 to the history's estimate."""
    states, v0, d0, u = _bicycle_states(params, limits, plan.shape[0], dt, plan.dtype)
    p = states[1:, :2]
    th = states[1:, 2]
    r_pos = (p[:-1] - plan[:-1, :2]).ravel()
    r_head = BICYCLE_HEADING_WEIGHT * wrap(th[:-1] - plan[:-1, 2])
    r_end = BICYCLE_END_WEIGHT * (p[-1] - plan[-1, :2])
    r_smooth = BICYCLE_SMOOTH_WEIGHT * dt * jnp.diff(u, axis=0).ravel()
    r_init = BICYCLE_INIT_WEIGHT * jnp.stack(
        [
            jnp.where(start.has_v, v0 - start.v, 0.0) * dt,
            jnp.where(start.has_d, d0 - start.delta, 0.0),
        ]
    )
    return jnp.concatenate([r_pos, r_head, r_end, r_smooth, r_init])


def _bicycle_lm_step(residual, _, carry):
    """One Levenberg-Marquardt step on `residual` from carry (params, damping): taken only where
    it lowers the sum of squares; the damping shrinks after a taken step and grows after a miss."""
    params, damping = carry
    r = residual(params)
    jac = jax.jacfwd(residual)(params)
    g = jac.T @ r
    h = jac.T @ jac
    step = -_linalg.solve(h + damping * jnp.diag(jnp.diag(h) + 1e-9), g)
    new = params + step
    better = jnp.sum(residual(new) ** 2) < jnp.sum(r**2)
    params = jnp.where(better, new, params)
    damping = jnp.where(better, damping * 0.3, damping * 4.0)
    return params, jnp.clip(damping, 1e-9, 1e9)


def bicycle_fit(
    plan: Float[Array, "N 3"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Bool[Array, "K"] | None = None,
    limits: BicycleLimits = BicycleLimits(),
    *,
    dt: float,
) -> Float[Array, "N 3"]:
    """Constrained kinematic-bicycle fit: box-limited inputs whose rollout matches the plan.

    From h_0 = (0, 0, 0) with an initial (v, delta) tied to the history's last step (when it
    exists), fit N inputs (a_i, phi_i) within ``limits`` by Levenberg-Marquardt on the residuals
    (positions and headings of x_0 .. x_{N-2}, the endpoint position weighted by
    ``BICYCLE_END_WEIGHT``, input changes, the initial-state prior). The returned rows
    0 .. N-2 are the rollout's poses; the endpoint is pinned to the input's.

    Args:
        plan: (N, 3) plan poses, ego frame, metres / radians.
        history: (K, 3) executed poses, oldest first, or None.
        history_mask: (K,) bool or None.
        limits: box limits of the inputs and of the initial state.
        dt: waypoint period, seconds (one input per waypoint).

    Returns:
        (N, 3) plan of the fitted rollout, endpoint equal to the input's.
    """
    fit = bicycle_rollout(plan, history, history_mask, limits, dt=dt)
    return _finish(plan, fit.states[1:-1, :3])


def bicycle_rollout(
    plan: Float[Array, "N 3"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Bool[Array, "K"] | None = None,
    limits: BicycleLimits = BicycleLimits(),
    *,
    dt: float,
) -> BicycleFit:
    """The fit of ``bicycle_fit``, returned as its inputs and full rollout."""
    plan = jnp.asarray(plan)
    n, dtype = plan.shape[0], plan.dtype
    if history is None:
        history = jnp.zeros((0, 3), dtype)
    history = jnp.asarray(history, dtype)
    hmask = (
        jnp.ones((history.shape[0],), bool)
        if history_mask is None
        else jnp.asarray(history_mask, bool)
    )
    limits = BicycleLimits(*(jnp.asarray(v, dtype) for v in limits))
    start = _history_state(history, hmask, dt)
    raw0 = _bicycle_start(plan, start, limits, dt)
    residual = functools.partial(_bicycle_residual, plan=plan, start=start, limits=limits, dt=dt)
    step = functools.partial(_bicycle_lm_step, residual)
    params, _ = lax.fori_loop(0, BICYCLE_ITERATIONS, step, (raw0, jnp.asarray(1e-2, dtype)))
    fit = _bicycle_states(params, limits, n, dt, dtype)
    return BicycleFit(states=fit.states, inputs=fit.inputs)


def overlapping_plans(
    plans: Float[Array, "W N 3"],
    origins: Float[Array, "W 3"],
    t_now: Float[Array, "W"],
    *,
    depth: int,
    dt: float,
) -> tuple[Float[Array, "W J N 3"], Bool[Array, "W J"]]:
    """Stack, for each window, its own plan and the J - 1 previous plans in its ego frame.

    Entry [w, j] is the plan issued j steps (j dt seconds) before window w, expressed in window
    w's ego frame, and valid only where that window exists (same log, exactly j dt earlier).

    Args:
        plans: (W, N, 3) plans of consecutive windows of one log (each in its own ego frame).
        origins: (W, 3) world pose of each window's ego frame.
        t_now: (W,) window times, seconds, increasing.
        depth: J, plans per stack (static).
        dt: waypoint period = window spacing, seconds.

    Returns:
        stacks (W, J, N, 3) and valid (W, J).
    """
    w = plans.shape[0]
    world = jax.vmap(from_ego)(plans, origins)  # (W, N, 3)
    idx = jnp.arange(w)[:, None] - jnp.arange(depth)[None, :]  # (W, J)
    src = jnp.clip(idx, 0, w - 1)
    gap = t_now[:, None] - t_now[src]
    valid = (idx >= 0) & (jnp.abs(gap - dt * jnp.arange(depth)[None, :]) < 1e-3 * dt)
    stacks = jax.vmap(lambda ws, o: to_ego(ws, o))(world[src], origins)
    stacks = stacks.at[:, 0].set(plans)  # the current plan exactly (no frame round trip)
    return stacks, valid


def temporal_ensemble(
    stack: Float[Array, "J N 3"],
    valid: Bool[Array, "J"],
    *,
    decay: float = ENSEMBLE_DECAY,
) -> Float[Array, "N 3"]:
    """Exponentially weighted ensemble of overlapping plans (ACT's temporal ensembling).

    Plan j of the stack was issued j steps ago, in the current ego frame; its waypoint i + j is
    meant for the same time as the current plan's waypoint i. Waypoint i of the result is the
    weighted mean over the plans that cover it, weight exp(-decay j) (newest heaviest); headings
    by circular mean. The endpoint is covered only by the current plan, so it stays pinned;
    history rows are not touched; x_0 is averaged like the others.

    Args:
        stack: (J, N, 3) the current plan (j = 0) and the previous ones, current ego frame.
        valid: (J,) True where plan j exists (``valid[0]`` should be True).
        decay: 1 / steps, weight exp(-decay j).

    Returns:
        (N, 3) ensembled plan.
    """
    j, n = stack.shape[0], stack.shape[1]
    i = jnp.arange(n)[None, :]
    jj = jnp.arange(j)[:, None]
    src = jnp.clip(i + jj, 0, n - 1)  # (J, N): waypoint of plan j meant for current index i
    cover = valid[:, None] & (i + jj <= n - 1)
    wts = jnp.where(cover, jnp.exp(-decay * jj.astype(stack.dtype)), 0.0)
    pts = jnp.take_along_axis(stack, src[:, :, None], axis=1)  # (J, N, 3)
    total = jnp.sum(wts, axis=0)
    pos = jnp.sum(wts[:, :, None] * pts[:, :, :2], axis=0) / total[:, None]
    sin = jnp.sum(wts * jnp.sin(pts[:, :, 2]), axis=0)
    cos = jnp.sum(wts * jnp.cos(pts[:, :, 2]), axis=0)
    out = jnp.concatenate([pos, jnp.arctan2(sin, cos)[:, None]], axis=1)
    return _finish(stack[0], out[:-1])
