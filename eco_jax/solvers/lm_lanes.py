"""Levenberg-Marquardt on batch-last lanes: ``gauss_newton.update``'s iteration, written by hand.

The per-plan backend (``gauss_newton``) forms r, J^T r and J^T J with autodiff and a dense
(3N, 3N) Cholesky per plan; vmapped over a batch that costs about 8 us per plan-iteration on a
2-core CPU (the batched ``cholesky`` and the small dense products dominate). This module runs the
same Levenberg-Marquardt iteration (same model, damping, gain ratio, working-precision stop and
stopping test; ``tests/test_lm_lanes.py`` checks the iterates against ``gauss_newton.update``) on
arrays whose LAST axis is the batch ("lanes"), so that every operation is one elementwise loop
over the lanes, and exploits the structure of ECO's Gauss-Newton system:

Notation (L lanes; z rows 0..M-1 = A anchored rows, then N plan rows j = 0..N-1)
    x        (3, N, L)  plan poses, coordinate-major (x, y, theta)
    Q        (N, N)     per lane, pentadiagonal: the Gauss-Newton Hessian of S, D and the pins
                        for ONE coordinate (S and D treat x, y and theta alike; the wrap has
                        slope 1); stored as the bands Q[j, j], Q[j, j-1], Q[j, j-2]
    H_p      (2N, 2N)   the position block, unknowns interleaved (x_0, y_0, x_1, ...):
                        Q (x) I_2 + 2 J_C^T J_C; a turn residual touches three consecutive rows,
                        so H_p is banded with lower bandwidth 5
    H_theta  = Q        the heading block; headings and positions never share a residual, so
                        H = diag(H_p, H_theta) and f = f_p(positions) + f_theta(headings)
    curvature           ``hessian="hybrid"``: the turn penalty's 2 r Hess(r) touches only the
                        off-diagonal entries of H_p's blocks (j, j-1) and (j, j-2)
    damping  (H + lam diag(scale)) d = -g, scale = diag(H) + max(diag(H)) eps + eps (as the
             per-plan backend), predicted decrease -(g.d + d.H.d / 2) with
             d.H.d = -g.d - lam sum(scale d^2) (exact in exact arithmetic: A d = -g)

Because f splits, ``solve_batch`` solves the two parts apart. The heading terms are a wrapped
linear least-squares problem with the constant Hessian Q: ``solve_headings`` takes Newton steps
with one factorisation of Q per plan (each step descends, and it is exact once the wrap branch
stops changing: 1 step for 97 % of real-log plans), from the plan's headings and from the
relaxed ones. Only the positions run Levenberg-Marquardt (``update`` with x = (2, N, L)), one
job per plan; ``update`` still runs the joint (3, N, L) problem, the form the tests compare with
``gauss_newton.update`` iterate by iterate.

The lane work queue (``solve_lanes``) keeps every lane busy: a lane whose job converged or hit
``maxiter`` writes its result and takes the next job. A lane carries (x, lam, nu, steps,
converged, exact), its problem and the residuals and gradient at x (``update_carried``): an
iteration forms the Hessian at x and evaluates the trial point, nothing else.

Measured (2-core CPU, N = 6, float64, B = 4096): about 1.3 us per position lane-iteration with
the carried linearisation (1.7 us re-linearising at x; 2.5 us for the joint problem), against
about 8 us per plan-iteration for vmap(gauss_newton.update); the headings about 2 us per plan;
15.6 us per plan in all through ``eco.refine`` (bench/RESULTS.md). XLA's CPU fusion copies long
elementwise chains into every consumer; ``_materialize`` stops that at the stage boundaries.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .. import cost
from .._types import Array, Bool, Float, Int
from ..boundary import Problem, apply_pins
from ..trajectory import triple_mask
from ._result import SolverResult, default_tol
from .gauss_newton import HYBRID_RHO, GaussNewtonConfig, start_score

BANDWIDTH = 5  # lower bandwidth of H_p: rows j and j + 2 share a residual, 2 unknowns per row
HEADING_MAXITER = 8  # Newton steps of the heading terms (4,096 real-log plans: 1 - 4)
# lanes per batch: min(LANES, max(MIN_LANES, B // 16)). Fewer lanes drain faster at the end of a
# small batch, more amortise each trip over more plans. Measured on 2 cores, N = 6, float64,
# us per plan: B = 4096 (B = 16384): 96 / 128 / 192 / 256 lanes 16.4 / 15.6 (17.5) / 15.2 (16.6)
# / 15.9 (16.4); B = 1024: 32 / 64 / 128 / 192 lanes 22.2 / 16.3-18.8 / 20.7 / 22.6; B = 256:
# 16 / 32 / 64 lanes 30.3 / 25.6 / 29.7; B = 64: 16 / 32 / 64 lanes 44.4 / 39.3 / 58.7
LANES = 192
MIN_LANES = 32


class LaneProblem(NamedTuple):
    """ECO problems, batch last (leaf shapes below end in L).

    Attributes:
        ref: (3, N, L) the policies' plans x0.
        anchor: (3, A, L) anchored poses (zeros where missing).
        anchor_valid: (A, L) bool, anchored rows that exist.
        tri: (M-2, L) 1.0 where the triple of z rows (t, t+1, t+2) exists, else 0.0.
        pinned: (N, L) bool, plan rows held at `ref`.
        w_s, w_c, w_d: (L,) ECO weights.
        offset: (L,) the objective of the terms solved apart (the headings, when ``update``
            runs on positions only), or None.
    """

    ref: Float[Array, "3 N L"]
    anchor: Float[Array, "3 A L"]
    anchor_valid: Bool[Array, "A L"]
    tri: Float[Array, "M2 L"]
    pinned: Bool[Array, "N L"]
    w_s: Float[Array, "L"]
    w_c: Float[Array, "L"]
    w_d: Float[Array, "L"]
    offset: Float[Array, "L"] | None = None


def lane_problems(problems: Problem, weights: cost.Weights) -> LaneProblem:
    """Batch-last copy of batched problems (leading dim B on every leaf) and (B,) weights."""
    valid = jnp.concatenate([problems.anchor_valid, jnp.ones(problems.pinned.shape, bool)], axis=1)
    tri = jax.vmap(triple_mask)(valid)
    dtype = problems.ref.dtype
    return LaneProblem(
        ref=jnp.transpose(problems.ref, (2, 1, 0)),
        anchor=jnp.transpose(problems.anchor, (2, 1, 0)),
        anchor_valid=problems.anchor_valid.T,
        tri=tri.T.astype(dtype),
        pinned=problems.pinned.T,
        w_s=jnp.asarray(weights.w_s, dtype),
        w_c=jnp.asarray(weights.w_c, dtype),
        w_d=jnp.asarray(weights.w_d, dtype),
    )


def _lanewise(fn):
    """Run `fn` with numpy rank promotion allowed: batch-last code broadcasts (L,) per-lane
    scalars against (..., L) rows on purpose (the tests raise on implicit promotion)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.numpy_rank_promotion("allow"):
            return fn(*args, **kwargs)

    return wrapped


def _wrap(a):
    """``trajectory.wrap`` as a - 2 pi round(a / 2 pi): the same angle in [-pi, pi] (ties at
    +-pi may land on either end), several times cheaper on the CPU than the floating mod."""
    return a - (2.0 * jnp.pi) * jnp.round(a * (0.5 / jnp.pi))


def _pad(v, before: int, after: int):
    """Zero-pad the row axis (second to last) of a (..., T, L) array."""
    widths = [(0, 0)] * v.ndim
    widths[v.ndim - 2] = (before, after)
    return jnp.pad(v, widths)


class Linearization(NamedTuple):
    """Residuals, objective and gradient at x (the Hessian bands when asked for).

    Attributes:
        resid: (R, L) every weighted residual (S, C, D, pins); f = the sum of their squares.
        value: (L,) f(x) = ``cost.solver_objective``.
        grad: (3, N, L) gradient of f.
        hess_p: (BANDWIDTH + 1, 2N, L) bands of H_p: hess_p[k, s] = H_p[s, s - k], s = 2 j + c;
            or None.
        hess_t: (3, N, L) bands of H_theta = Q: hess_t[k, j] = Q[j, j - k]; or None.
        curv: (2, N, L) the turn penalty's curvature 2 sum_t r_t Hess(r_t) (``_add_curvature``):
            q_{r-1} + q_{r-2} on block (j, j - 1) and q_{r-2} on block (j, j - 2), times the
            rotation W^T = [[0, -1], [1, 0]] and -W^T; or None.
    """

    resid: Float[Array, "R L"]
    value: Float[Array, "L"]
    grad: Float[Array, "3 N L"]
    hess_p: Float[Array, "6 n L"] | None
    hess_t: Float[Array, "3 N L"] | None
    curv: Float[Array, "2 N L"] | None = None


def _free_pairs(pinned):
    """Rows j that are free, and those where rows (j, j - 1) / (j, j - 2) both are: (N, L)."""
    free = ~pinned
    return free, free & _pad(free, 1, 0)[:-1], free & _pad(free, 2, 0)[:-2]


@_lanewise
def heading_hessian(lp: LaneProblem) -> Float[Array, "3 N L"]:
    """Q, the Hessian of S, D and the pins for one coordinate (= H_theta), as its bands
    Q[j, j], Q[j, j - 1], Q[j, j - 2]; constant in x. Plan row j is z row r = A + j."""
    n_anchor = lp.anchor.shape[1]
    free, free1, free2 = _free_pairs(lp.pinned)
    t2, t1, t0 = (_pad(lp.tri, s, 2 - s)[n_anchor:] for s in (2, 1, 0))  # tri[r - s]
    q0 = jnp.where(free, 2.0 * lp.w_s * (t2 + 4.0 * t1 + t0) + 2.0 * lp.w_d, 1.0)
    q1 = jnp.where(free1, -4.0 * lp.w_s * (t2 + t1), 0.0)
    q2 = jnp.where(free2, 2.0 * lp.w_s * t2, 0.0)
    return jnp.stack([q0, q1, q2])


@_lanewise
def heading_terms(
    theta: Float[Array, "N L"], lp: LaneProblem
) -> tuple[Float[Array, "R L"], Float[Array, "L"], Float[Array, "N L"]]:
    """The heading residuals (S's wrapped second differences, D's wrapped deviations, the pins),
    their sum of squares f_theta and its gradient 2 J^T r; J^T J = Q / 2 (``heading_hessian``)."""
    n_anchor = lp.anchor.shape[1]
    pinned = lp.pinned
    ref = lp.ref[-1]
    zt = jnp.concatenate([lp.anchor[-1], jnp.where(pinned, ref, theta)], axis=0)  # (M, L)
    sws, swd = jnp.sqrt(lp.w_s), jnp.sqrt(lp.w_d)
    r_s = (sws * lp.tri) * _wrap(zt[2:] - 2.0 * zt[1:-1] + zt[:-2])  # (M-2, L)
    r_d = swd * jnp.where(pinned, 0.0, _wrap(theta - ref))
    half = jnp.sqrt(jnp.asarray(0.5, theta.dtype))
    r_p = half * jnp.where(pinned, theta - ref, 0.0)
    resid = jnp.concatenate([r_s, r_d, r_p])
    value = jnp.sum(resid**2, axis=0)
    g_s = _pad(r_s, 2, 0) - 2.0 * _pad(r_s, 1, 1) + _pad(r_s, 0, 2)  # (M, L)
    grad = 2.0 * (sws * g_s[n_anchor:] + swd * r_d)
    return resid, value, jnp.where(pinned, 2.0 * half * r_p, grad)


@_lanewise
def linearize_positions(
    p: Float[Array, "2 N L"], lp: LaneProblem, hessian: bool = True
) -> Linearization:
    """r, f, g = 2 J^T r and (optionally) the Gauss-Newton bands H_p = 2 J^T J of the position
    terms (S's position rows, C, D's position rows, the pins) at positions p, by hand.

    Row t of S and C touches z rows t, t+1, t+2, which is what the pads below spell out. `lp`
    may hold 3 coordinates (x, y, theta) or only the 2 positions: its first two are read.
    """
    n_anchor, n = lp.anchor.shape[1], p.shape[1]
    pinned = lp.pinned
    ref = lp.ref[:2]
    xp = jnp.where(pinned, ref, p)
    z = jnp.concatenate([lp.anchor[:2], xp], axis=1)  # (2, M, L)
    sws, swc, swd = jnp.sqrt(lp.w_s), jnp.sqrt(lp.w_c), jnp.sqrt(lp.w_d)

    r_s = (sws * lp.tri) * (z[:, 2:] - 2.0 * z[:, 1:-1] + z[:, :-2])  # (2, M-2, L)

    a = z[:, 1:-1] - z[:, :-2]
    b = z[:, 2:] - z[:, 1:-1]
    cross = a[0] * b[1] - a[1] * b[0]
    excess = jnp.abs(cross) - cost.TURN_THRESHOLD
    long_a = a[0] ** 2 + a[1] ** 2 > cost.MIN_TURN_SEGMENT**2
    long_b = b[0] ** 2 + b[1] ** 2 > cost.MIN_TURN_SEGMENT**2
    gate = (lp.tri > 0) & long_a & long_b & (excess > 0)
    r_c = jnp.where(gate, swc * excess, 0.0)  # (M-2, L)

    r_d = swd * (xp - ref)  # (2, N, L), zero on pinned rows
    half = jnp.sqrt(jnp.asarray(0.5, p.dtype))
    r_p = half * jnp.where(pinned, p - ref, 0.0)
    lanes = p.shape[-1]
    resid = jnp.concatenate(
        [r_s.reshape(-1, lanes), r_c, r_d.reshape(-1, lanes), r_p.reshape(-1, lanes)]
    )
    value = jnp.sum(resid**2, axis=0)

    g_s = _pad(r_s, 2, 0) - 2.0 * _pad(r_s, 1, 1) + _pad(r_s, 0, 2)  # (2, M, L)
    sgn = jnp.where(gate, jnp.sign(cross), 0.0) * swc
    da = jnp.stack([b[1], -b[0]])  # dc/da
    db = jnp.stack([-a[1], a[0]])  # dc/db
    u0, u1, u2 = -sgn * da, sgn * (da - db), sgn * db  # dr_c[t]/dp at z rows t, t+1, t+2
    g_c = _pad(r_c * u0, 0, 2) + _pad(r_c * u1, 1, 1) + _pad(r_c * u2, 2, 0)  # (2, M, L)
    grad = 2.0 * ((sws * g_s + g_c)[:, n_anchor:] + swd * r_d)
    grad = jnp.where(pinned, 2.0 * half * r_p, grad)
    if not hessian:
        return Linearization(resid, value, grad, None, None)

    free, free1, free2 = _free_pairs(pinned)
    q0, q1, q2 = heading_hessian(lp)

    def at(u, s):  # u[:, r - s] for the plan rows r (zero outside)
        return _pad(u, s, 2 - s)[:, n_anchor:]

    def outer(p, q, s, c, c2):  # p[c] q[c2] of residual r - s
        return at(p[c : c + 1] * q[c2 : c2 + 1], s)[0]

    def blk0(c, c2):  # turn part of block (j, j)
        return 2.0 * (outer(u2, u2, 2, c, c2) + outer(u1, u1, 1, c, c2) + outer(u0, u0, 0, c, c2))

    def blk1(c, c2):  # block (j, j - 1)
        return 2.0 * (outer(u2, u1, 2, c, c2) + outer(u1, u0, 1, c, c2))

    def blk2(c, c2):  # block (j, j - 2)
        return 2.0 * outer(u2, u0, 2, c, c2)

    def inter(even, odd):  # (N, L) pair -> (2N, L), s = 2 j + c
        return jnp.stack([even, odd], axis=1).reshape((2 * n,) + even.shape[1:])

    m0, m1, m2 = free.astype(p.dtype), free1.astype(p.dtype), free2.astype(p.dtype)
    bands = [
        inter(m0 * blk0(0, 0) + q0, m0 * blk0(1, 1) + q0),
        inter(m1 * blk1(0, 1), m0 * blk0(1, 0)),
        inter(m1 * blk1(0, 0) + q1, m1 * blk1(1, 1) + q1),
        inter(m2 * blk2(0, 1), m1 * blk1(1, 0)),
        inter(m2 * blk2(0, 0) + q2, m2 * blk2(1, 1) + q2),
        inter(jnp.zeros_like(q0), m2 * blk2(1, 0)),
    ]
    # exact Hessian: 2 r_t Hess(r_t), Hess(c_t) = W on z rows (t, t+1) and (t+1, t+2), -W on
    # (t, t+2) (``gauss_newton._turn_curvature``); q_t = 2 r_t sqrt(w_c) sign(c_t) 1_t
    qt = 2.0 * r_c * sgn
    curv = jnp.stack(
        [m1 * (_pad(qt, 1, 1) + _pad(qt, 2, 0))[n_anchor:], m2 * _pad(qt, 2, 0)[n_anchor:]]
    )
    return Linearization(resid, value, grad, jnp.stack(bands), None, curv)


@_lanewise
def linearize(x: Float[Array, "3 N L"], lp: LaneProblem, hessian: bool = True) -> Linearization:
    """r, f, g = 2 J^T r and (optionally) the Gauss-Newton bands H = 2 J^T J at x, by hand.

    Same residuals as ``cost.residuals`` (S, C, D and the pin penalty; see ``cost``), as the
    position terms (``linearize_positions``) and the heading terms (``heading_terms``), which
    share no residual.
    """
    pos = linearize_positions(x[:2], lp, hessian)
    r_t, f_t, g_t = heading_terms(x[2], lp)
    return pos._replace(
        resid=jnp.concatenate([pos.resid, r_t]),
        value=pos.value + f_t,
        grad=jnp.concatenate([pos.grad, g_t[None]]),
        hess_t=heading_hessian(lp) if hessian else None,
    )


class BandFactor(NamedTuple):
    """Banded Cholesky factor A = L L^T, per lane: low[i, j] = L[i, j] (i > j), inv[i] =
    1 / L[i, i], each (L,)."""

    low: dict
    inv: list


def band_factor(bands: list) -> BandFactor:
    """Cholesky factor of a symmetric positive definite banded A per lane (unrolled).

    Args:
        bands: bands[k][i] = A[i, i - k], k = 0 .. w, each (L,) (entries with i - k < 0 are
            ignored).

    Returns:
        The factor; NaN where A is not positive definite (the caller rejects non-finite steps).
    """
    w, n = len(bands) - 1, len(bands[0])
    low = {}
    inv = [None] * n
    for i in range(n):
        for j in range(max(0, i - w), i + 1):
            s = bands[i - j][i]
            for k in range(max(0, i - w), j):
                s = s - low[i, k] * low[j, k]
            if i == j:
                inv[i] = lax.rsqrt(s)
            else:
                low[i, j] = s * inv[j]
    return BandFactor(low, inv)


def band_substitute(factor: BandFactor, rhs: list) -> list:
    """Solve L L^T d = rhs (the two triangular solves); rhs and d as n rows (L,)."""
    low, inv = factor
    n = len(rhs)
    y = [None] * n
    for i in range(n):
        s = rhs[i]
        for k in range(i):
            if (i, k) in low:
                s = s - low[i, k] * y[k]
        y[i] = s * inv[i]
    d = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            if (k, i) in low:
                s = s - low[k, i] * d[k]
        d[i] = s * inv[i]
    return d


def band_solve(bands: list, rhs: list) -> list:
    """Solve A d = rhs per lane for symmetric positive definite banded A (``band_factor`` then
    ``band_substitute``); d as n rows (L,), NaN where A is not positive definite."""
    return band_substitute(band_factor(bands), rhs)


def _rows(a) -> list:
    """The rows a[0], a[1], ... of an (n, L) array, as the banded solvers take them."""
    return [a[i] for i in range(a.shape[0])]


def heading_factor(lp: LaneProblem) -> BandFactor:
    """``band_factor`` of Q (``heading_hessian``): constant in x, one per plan."""
    return band_factor([_rows(v) for v in heading_hessian(lp)])


def _materialize(go, fn, *args):
    """fn(*args), its outputs written to memory: XLA's CPU fusion otherwise copies a long
    elementwise chain into every consumer (measured: the trial evaluation ran six times per
    iteration, 9 us per lane instead of about 2). ``lax.optimization_barrier`` is removed
    before fusion on the CPU; the branches of a conditional with a run-time predicate are not
    fused into their users. `go` must be true at run time (XLA cannot prove it)."""
    out_shape = jax.eval_shape(fn, *args)
    return lax.cond(
        go,
        lambda a: fn(*a),
        lambda a: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_shape),
        args,
    )


class LaneState(NamedTuple):
    """What a lane carries between iterations (everything else is recomputed at x)."""

    damping: Float[Array, "L"]  # lam
    nu: Float[Array, "L"]  # Nielsen's rejection multiplier
    num_steps: Int[Array, "L"]
    converged: Bool[Array, "L"]
    exact: Bool[Array, "L"] | None = None  # hessian="hybrid": the next step uses the exact Hessian


class StepInfo(NamedTuple):
    """The objective and gradient norm at the returned x (for results and stopping)."""

    value: Float[Array, "L"]
    grad_norm: Float[Array, "L"]


class Carried(NamedTuple):
    """The linearisation at a lane's x that ``update_carried`` keeps between iterations."""

    resid: Float[Array, "R L"]
    value: Float[Array, "L"]
    grad: Float[Array, "C N L"]


@_lanewise
def update(
    x: Float[Array, "C N L"], state: LaneState, lp: LaneProblem, config: GaussNewtonConfig
) -> tuple[Float[Array, "C N L"], LaneState, StepInfo]:
    """One safeguarded LM iteration per lane (``gauss_newton.update``, batch last).

    `x` holds the poses (C = 3), or only the positions (C = 2) when the headings are solved
    apart (``solve_headings``); then ``lp.offset`` is the heading objective, added to f in the
    stopping tests and in the returned value, so that both tests read as on the whole objective.
    A lane already converged (flag set, or its gradient test met at x) is returned unchanged.
    """
    return _iterate(x, state, lp, config, None)[:3]


@_lanewise
def update_carried(
    x: Float[Array, "C N L"],
    state: LaneState,
    lp: LaneProblem,
    config: GaussNewtonConfig,
    carried: Carried,
) -> tuple[Float[Array, "C N L"], LaneState, StepInfo, Carried]:
    """``update`` given the residuals, value and gradient at x (``carried``, as from
    ``linearize(x, lp, hessian=False)``): only the Hessian is formed at x, and the linearisation
    at the returned x comes back (the trial point's where the step was taken)."""
    return _iterate(x, state, lp, config, carried)


def _iterate(x, state, lp, config, carried):
    """``update`` / ``update_carried``: `carried` is None (linearise at x) or a ``Carried``."""
    if config.hessian not in ("gauss_newton", "hybrid"):
        raise ValueError("lm_lanes supports GaussNewtonConfig.hessian 'gauss_newton' or 'hybrid'")
    joint = x.shape[0] == 3
    dtype = x.dtype
    tol = default_tol(dtype) if config.tol is None else config.tol
    eps = jnp.finfo(dtype).eps
    n = x.shape[1]
    go = state.num_steps[0] >= 0  # always true, unknown to the compiler (see _materialize)
    lin_fn = linearize if joint else linearize_positions
    if carried is None:
        lin = _materialize(go, lin_fn, x, lp)
    else:  # the Hessian alone (XLA drops the rest of the linearisation)
        lin = _materialize(
            go, lambda v, p: lin_fn(v, p)._replace(resid=None, value=None, grad=None), x, lp
        )
        lin = lin._replace(resid=carried.resid, value=carried.value, grad=carried.grad)
    offset = 0.0 if joint or lp.offset is None else lp.offset
    gnorm = jnp.sqrt(jnp.sum(lin.grad**2, axis=(0, 1)))
    frozen = state.converged | (gnorm <= tol * (1.0 + lin.value + offset))

    lam = state.damping
    # Marquardt's scaling, as gauss_newton.update; diag(H_p) >= diag(Q) row by row (the turn
    # part is a sum of squares, pinned rows are 1 in both), so H_p's maximum is H's
    top = jnp.max(lin.hess_p[0], axis=0)
    scale_p = lin.hess_p[0] + top * eps + eps
    g_p = jnp.transpose(lin.grad[:2], (1, 0, 2)).reshape((2 * n, lam.shape[0]))  # s = 2 j + c

    def solve(hp, gp):
        bands = [_rows(hp[0] + lam * scale_p)] + [_rows(v) for v in hp[1:]]
        if config.hessian == "hybrid":  # the curvature where the lane is in its Newton phase
            c1, c2 = (jnp.where(state.exact, v, 0.0) for v in lin.curv)
            for j in range(n):
                bands[1][2 * j] = bands[1][2 * j] - c1[j]
                bands[3][2 * j + 1] = bands[3][2 * j + 1] + c1[j]
                bands[3][2 * j] = bands[3][2 * j] + c2[j]
                bands[5][2 * j + 1] = bands[5][2 * j + 1] - c2[j]
        return jnp.stack(band_solve(bands, _rows(-gp)))

    def solve_t(ht, gt):
        bands = [_rows(ht[0] + lam * scale_t)] + [_rows(v) for v in ht[1:]]
        return jnp.stack(band_solve(bands, _rows(-gt)))

    d_p = _materialize(go, solve, lin.hess_p, g_p)
    gd = jnp.sum(g_p * d_p, axis=0)
    dsd = jnp.sum(scale_p * d_p**2, axis=0)
    d = jnp.transpose(d_p.reshape((n, 2, -1)), (1, 0, 2))
    if joint:
        scale_t = lin.hess_t[0] + top * eps + eps
        g_t = lin.grad[2]
        d_t = _materialize(go, solve_t, lin.hess_t, g_t)
        gd = gd + jnp.sum(g_t * d_t, axis=0)
        dsd = dsd + jnp.sum(scale_t * d_t**2, axis=0)
        d = jnp.concatenate([d, d_t[None]])
    pred = -0.5 * gd + 0.5 * lam * dsd  # -(g.d + d.H.d / 2) with d.H.d = -g.d - lam d.S.d

    xt = x + d
    trial = _materialize(go, lambda v, p: lin_fn(v, p, False), xt, lp)
    dr = trial.resid - lin.resid
    actual = -jnp.sum(dr * (2.0 * lin.resid + dr), axis=0)  # f(x) - f(x + d), no cancellation
    finite = jnp.isfinite(trial.value) & jnp.isfinite(gd)
    ok = finite & (pred > 0)
    rho = jnp.where(ok, actual / jnp.where(ok, pred, 1.0), -1.0)
    noise = 16.0 * eps * (1.0 + lin.value + offset)
    flat = finite & (pred <= noise) & (lam <= 1.0)
    gnorm_t = jnp.sqrt(jnp.sum(trial.grad**2, axis=(0, 1)))
    grad_down = gnorm_t < gnorm
    by_grad = flat & grad_down & (actual >= -noise)
    accept = ((ok & (rho > config.accept)) | by_grad) & ~frozen
    shrink = jnp.where(by_grad, 1.0 / 3.0, jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3))
    damping = jnp.where(accept, lam * shrink, lam * state.nu)
    damping = jnp.clip(damping, eps, 1.0 / eps)
    nu = jnp.where(accept, 2.0, 2.0 * state.nu)

    value = jnp.where(accept, trial.value, lin.value) + offset
    gnorm_new = jnp.where(accept, gnorm_t, gnorm)
    converged = frozen | (gnorm_new <= tol * (1.0 + value)) | (flat & ~grad_down)
    exact = state.exact
    if config.hessian == "hybrid":  # Newton after a well-modelled step, Gauss-Newton after a miss
        switched = jnp.where(accept & (rho > HYBRID_RHO), True, jnp.where(accept, exact, False))
        exact = jnp.where(frozen, exact, switched)
    new = LaneState(
        damping=jnp.where(frozen, lam, damping),
        nu=jnp.where(frozen, state.nu, nu),
        num_steps=state.num_steps + jnp.where(frozen, 0, 1).astype(jnp.int32),
        converged=converged,
        exact=exact,
    )
    kept = Carried(*(jnp.where(accept, t, c) for t, c in zip(trial[:3], lin[:3], strict=True)))
    return jnp.where(accept, xt, x), new, StepInfo(value, gnorm_new), kept


class LaneResult(NamedTuple):
    """Per-job outcome of ``solve_lanes`` (batch last)."""

    x: Float[Array, "C N J"]
    value: Float[Array, "J"]
    grad_norm: Float[Array, "J"]
    num_steps: Int[Array, "J"]
    converged: Bool[Array, "J"]


def _take(tree, idx):
    return jax.tree.map(lambda a: jnp.take(a, idx, axis=-1, mode="clip"), tree)


@_lanewise
def solve_lanes(
    starts: Float[Array, "C N J"], lp: LaneProblem, config: GaussNewtonConfig, lanes: int
) -> LaneResult:
    """Run LM job by job on `lanes` lanes: job j solves problem ``lp[..., j]`` from
    ``starts[..., j]`` (C = 3 poses, or C = 2 positions with the headings solved apart).

    A lane whose job converged or hit ``maxiter`` writes its result and takes the next job. A lane
    carries its x, its ``LaneState``, its problem and the linearisation at x (``Carried``), so an
    iteration forms only the Hessian at x; a refill gathers the job's problem, start and start
    linearisation (formed for all jobs at once before the loop). Measured at B = 4096, N = 6:
    the carried linearisation took 16.6 to 15.3 us per plan; packing the gathered leaves into one
    array was slower (its transposes, or XLA fusing the gather into every consumer).

    Args:
        starts: (C, N, J) start poses, batch last.
        lp: lane problems of the J jobs.
        config: LM settings (``maxiter``, ``tol``, ``damping``, ``accept``).
        lanes: static lane count (<= J).

    Returns:
        LaneResult per job.
    """
    total = starts.shape[-1]
    dtype = starts.dtype
    lanes = max(1, min(lanes, total))
    lin_fn = linearize if starts.shape[0] == 3 else linearize_positions
    go = jnp.sum(lp.pinned) >= 0  # always true, unknown to the compiler (see _materialize)
    lin0 = _materialize(go, lambda v, p: lin_fn(v, p, False), starts, lp)
    jobs = (starts, lp, Carried(*lin0[:3]))

    def fresh(k):
        return LaneState(
            damping=jnp.full((k,), config.damping, dtype),
            nu=jnp.full((k,), 2.0, dtype),
            num_steps=jnp.zeros((k,), jnp.int32),
            converged=jnp.zeros((k,), bool),
            exact=jnp.zeros((k,), bool),
        )

    out = LaneResult(
        x=starts,
        value=jnp.zeros((total,), dtype),
        grad_norm=jnp.zeros((total,), dtype),
        num_steps=jnp.zeros((total,), jnp.int32),
        converged=jnp.zeros((total,), bool),
    )
    lane_job = jnp.arange(lanes)
    first = _take(jobs, lane_job)
    carry = (out, lane_job, first, fresh(lanes), jnp.asarray(lanes))

    def cond(c):
        return jnp.any(c[1] < total)

    def body(c):
        out, lane_job, (x, prob, lin), state, nxt = c
        live = lane_job < total
        x, state, info, lin = update_carried(x, state, prob, config, lin)
        fin = live & (state.converged | (state.num_steps >= config.maxiter))
        dest = jnp.where(fin, lane_job, total)

        def put(a, v):
            return a.at[..., dest].set(v, mode="drop")

        out = LaneResult(
            x=put(out.x, x),
            value=put(out.value, info.value),
            grad_norm=put(out.grad_norm, info.grad_norm),
            num_steps=put(out.num_steps, state.num_steps),
            converged=put(out.converged, state.converged),
        )
        new_job = nxt + jnp.cumsum(fin) - 1
        take = fin & (new_job < total)
        lane_job = jnp.where(fin, jnp.where(take, new_job, total), lane_job)
        refill = _take(jobs, new_job)
        keep = (x, prob, lin), state
        new = refill, fresh(lanes)
        (x, prob, lin), state = jax.tree.map(lambda n, k: jnp.where(take, n, k), new, keep)
        return out, lane_job, (x, prob, lin), state, nxt + jnp.sum(fin)

    return lax.while_loop(cond, body, carry)[0]


@_lanewise
def relaxed_headings(
    x0: Float[Array, "3 N L"], lp: LaneProblem, factor: BandFactor | None = None
) -> Float[Array, "N L"]:
    """``gauss_newton.relaxed_start``'s headings, batch last: the minimiser of the heading terms
    without the wrap, after unwrapping the heading path row by row (one banded solve with Q).

    Args:
        x0: (3, N, L) plans.
        lp: lane problems.
        factor: ``band_factor`` of Q (``heading_hessian``), computed here when None.

    Returns:
        (N, L) headings; the plan's own where the solve is not finite.
    """
    n_anchor, n = lp.anchor.shape[1], x0.shape[1]
    valid = [lp.anchor_valid[a] for a in range(n_anchor)] + [None] * n  # plan rows always exist
    theta = [lp.anchor[2, a] for a in range(n_anchor)] + [x0[2, j] for j in range(n)]
    first = theta[n_anchor]  # the first existing row's heading
    for i in reversed(range(n_anchor)):
        first = jnp.where(valid[i], theta[i], first)
    u, prev = [], first
    for i, t in enumerate(theta):
        step = prev + _wrap(t - prev)
        prev = step if valid[i] is None else jnp.where(valid[i], step, prev)
        u.append(prev)
    uz = jnp.stack(u)  # (M, L)
    d2 = lp.tri * (uz[2:] - 2.0 * uz[1:-1] + uz[:-2])
    g = 2.0 * lp.w_s * (_pad(d2, 2, 0) - 2.0 * _pad(d2, 1, 1) + _pad(d2, 0, 2))[n_anchor:]
    g = jnp.where(lp.pinned, 0.0, g)
    if factor is None:
        factor = heading_factor(lp)
    d = band_substitute(factor, _rows(-g))
    up = uz[n_anchor:] + jnp.stack(d)
    ok = jnp.all(jnp.isfinite(up), axis=0)
    return jnp.where(ok, up, x0[2])


@jax.custom_jvp
def _implicit(x: Float[Array, "B N 3"], problems: Problem, weights: cost.Weights):
    """The identity on the solutions x*, with the implicit function theorem's tangent."""
    return x


@_implicit.defjvp
def _implicit_jvp(primals, tangents):
    """dx* = -H^{-1} (d/dtheta grad f) dtheta per plan, H the exact Hessian of
    ``cost.solver_objective`` at x* (what ``gauss_newton.solve``'s ``custom_root`` computes)."""
    x, problems, weights = primals
    _, d_problems, d_weights = tangents

    def one(x, p, w, dp, dw):
        def grad(p, w):
            return jax.grad(cost.solver_objective)(x, p, w)

        _, rhs = jax.jvp(grad, (p, w), (dp, dw))
        h = jax.hessian(cost.solver_objective)(x, p, w).reshape(x.size, x.size)
        return (-jnp.linalg.solve(h, rhs.ravel())).reshape(x.shape)

    return x, jax.vmap(one)(x, problems, weights, d_problems, d_weights)


class HeadingResult(NamedTuple):
    """Per-lane outcome of ``solve_headings``."""

    theta: Float[Array, "N L"]
    value: Float[Array, "L"]  # f_theta, the heading terms' objective
    grad_norm: Float[Array, "L"]
    num_steps: Int[Array, "L"]
    converged: Bool[Array, "L"]


@_lanewise
def solve_headings(
    theta: Float[Array, "N L"],
    lp: LaneProblem,
    factor: BandFactor | None = None,
    tol: float | None = None,
    maxiter: int = HEADING_MAXITER,
) -> HeadingResult:
    """Minimise the heading terms f_theta from `theta`: Newton steps with the constant Q.

    Each residual is wrap(a_i . theta - c_i), and wrap(u)^2 = min_k (u - 2 pi k)^2, so f_theta
    lies below the quadratic q_k of the current wrap branch k everywhere and equals it at theta.
    The Newton step lands on q_k's minimiser, where f_theta <= q_k(new) <= q_k(theta) =
    f_theta(theta): every step descends without a line search or damping, and where the branch
    does not change the step is exact. A lane stops, converged, once its gradient test holds or
    the decrease a step predicts is below the round-off of f_theta (as the LM's working-precision
    stop); it stops unconverged where a step does not lower f_theta.

    Args:
        theta: (N, L) start headings.
        lp: lane problems.
        factor: ``band_factor`` of Q (``heading_hessian``), computed here when None.
        tol: gradient test ||g|| <= tol (1 + f_theta); ``default_tol`` when None.
        maxiter: Newton steps at most.

    Returns:
        HeadingResult per lane.
    """
    tol = default_tol(theta.dtype) if tol is None else tol
    if factor is None:
        factor = heading_factor(lp)
    _, f, g = heading_terms(theta, lp)

    eps = jnp.finfo(theta.dtype).eps

    def gtest(f, g):
        return jnp.sqrt(jnp.sum(g**2, axis=0)) <= tol * (1.0 + f)

    def body(c):
        th, f, g, steps, done, conv = c
        d = jnp.stack(band_substitute(factor, _rows(-g)))
        tn = th + d
        # working precision, as the LM's stop: the decrease the step can bring, g Q^-1 g / 2,
        # is below the round-off of f, so f cannot resolve any further progress
        flat = -0.5 * jnp.sum(g * d, axis=0) <= 16.0 * eps * (1.0 + f)
        _, fn, gn = heading_terms(tn, lp)
        take = ~done & jnp.isfinite(fn) & (fn <= f)
        th = jnp.where(take, tn, th)
        f, g = jnp.where(take, fn, f), jnp.where(take, gn, g)
        now = gtest(f, g) | (flat & jnp.isfinite(fn))
        conv = conv | (~done & now)
        done = done | ~take | now
        return th, f, g, steps + take.astype(jnp.int32), done, conv

    def cond(c):
        return jnp.any(~c[4]) & (jnp.max(c[3]) < maxiter)

    # all lanes advance together until the last is done: 1 step for almost every lane, 4 at
    # most on 4,096 real-log plans (gathering the few late lanes into a narrow loop saved about
    # 0.2 us per plan and cost 0.7 s of compile time at N = 8)
    zero = jnp.zeros(f.shape, jnp.int32)
    start = gtest(f, g)
    th, f, g, steps, _, conv = lax.while_loop(cond, body, (theta, f, g, zero, start, start))
    return HeadingResult(th, f, jnp.sqrt(jnp.sum(g**2, axis=0)), steps, conv | gtest(f, g))


@_lanewise
def solve_batch(
    x0: Float[Array, "B N 3"],
    problems: Problem,
    weights: cost.Weights,
    config: GaussNewtonConfig,
    lanes: int | None = None,
) -> SolverResult:
    """Minimise ``cost.solver_objective`` for every plan of a batch (results as
    ``vmap(gauss_newton.solve)``), on ``lanes`` batch-last lanes.

    The objective is f_p(positions) + f_theta(headings): no residual holds both. The headings
    are solved first, by ``solve_headings`` from the plan's own headings and (with
    ``config.multistart``) from its relaxed headings, keeping the lower f_theta (ties to a
    converged run, ``gauss_newton.start_score``); the positions then run one LM job per plan on
    the lanes (``solve_lanes``), with f_theta as the offset of their stopping tests. The per-plan
    LM (``gauss_newton.solve``) runs both starts through the whole problem, the positions twice.

    Args:
        x0: (B, N, 3) initial plans (the policies' plans).
        problems: batched ECO problems (leading dim B on every leaf).
        weights: ECO weights, each leaf (B,).
        config: LM settings (``hessian`` "hybrid" or "gauss_newton").
        lanes: jobs advanced together (default min(LANES, max(MIN_LANES, B // 16))).

    Returns:
        SolverResult with leading dim B; ``num_steps`` counts the position LM iterations;
        ``converged`` needs both parts converged. Differentiable (implicit function theorem,
        forward and reverse mode) with respect to `problems` and `weights` when
        ``config.implicit_diff``.
    """
    sg = lax.stop_gradient
    lanes = min(LANES, max(MIN_LANES, x0.shape[0] // 16)) if lanes is None else lanes
    lp = lane_problems(jax.tree.map(sg, problems), jax.tree.map(sg, weights))
    starts = jnp.transpose(sg(x0), (2, 1, 0))  # (3, N, B)
    tol = default_tol(starts.dtype) if config.tol is None else config.tol
    factor = heading_factor(lp)
    head = solve_headings(starts[2], lp, factor, tol)
    if config.multistart:
        relaxed = relaxed_headings(starts, lp, factor)
        other = solve_headings(relaxed, lp, factor, tol)
        pick = start_score(other.value, other.converged) < start_score(head.value, head.converged)
        head = jax.tree.map(lambda a, o: jnp.where(pick, o, a), head, other)
    lp_p = lp._replace(ref=lp.ref[:2], anchor=lp.anchor[:2], offset=head.value)
    out = solve_lanes(starts[:2], lp_p, config, lanes)
    x = jnp.transpose(jnp.concatenate([out.x, head.theta[None]]), (2, 1, 0))
    if config.implicit_diff:
        x = _implicit(x, problems, weights)
    return SolverResult(
        x=jax.vmap(apply_pins)(x, problems),
        value=out.value,
        grad_norm=jnp.sqrt(out.grad_norm**2 + head.grad_norm**2),
        num_steps=out.num_steps,
        converged=out.converged & head.converged,
    )
