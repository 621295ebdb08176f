"""Autoware's QP trajectory smoother, the peer a user in industry would put after a policy.

Autoware ships it behind its learned (diffusion) planner: ``autoware_trajectory_optimizer``'s
``TrajectoryQPSmoother`` (autoware_universe, ``planning/autoware_trajectory_optimizer/docs/
qp_smoother.md``, Apache-2.0). Written here from that document's formulation and defaults.

Notation (one plan x0_0 .. x0_{N-1} at period dt, current pose h_0 = 0)

    q = (h_0, x0_0 .. x0_{N-1}) positions, resampled linearly at tau = ``time_step`` (0.1 s):
        F = N r + 1 points p0_0 .. p0_{F-1}, r = dt / tau (an integer), p0_{r (i + 1)} = x0_i
    v_j = |p0_{j+1} - p0_j| / tau (the last point: its previous segment's)  input speed, m/s
    w_j = w_min + (w_max - w_min) sigmoid(k (v_j - v_th))   per-point fidelity (velocity-based)
          or ``weight_fidelity`` everywhere when ``velocity_based`` is off
    J(p) = (w_smooth / tau^2) sum_{j=1}^{F-2} |p_{j+1} - 2 p_j + p_{j-1}|^2
           + sum_j w_j |p_j - p0_j|^2
    fixed: the first ``fixed_start`` points (default 3: h_0 and the next two 0.1 s samples) and
           the last ``fixed_end`` (0, "end free", Autoware's default; 1, "end pinned")

Defaults (Autoware's): w_smooth = 10, v_th = 0.3 m/s, k = 50, w_min = 0.01, w_max = 1.

Autoware solves J with OSQP (eps 1e-4, at most 100 iterations). Its only constraints fix points,
so J restricted to the free points is an unconstrained strictly convex quadratic (w_j > 0): here
it is solved exactly, for the correction d = p - p0, by a banded Cholesky factorisation of the
masked system (pentadiagonal: one pass over the F points per plan, plain HLO, no LAPACK call);
the right-hand side c D^T D p0 is formed from differences of p0, which vanish inside each linear
segment, so float32 loses no digits to the positions' magnitude.
``tests/test_qp_smoother.py`` checks it against OSQP itself and an independent scipy solve.

Output, as Autoware's post-processing: positions are the smoothed points at the plan's instants
p_{r (i + 1)}; headings are the azimuth of the next 0.1 s segment (the last point: of its
previous segment). Autoware leaves a plan whose path is shorter than 0.5 m untouched, and so
does this (a standing plan comes back bit for bit). Under ECO's boundary conditions, as the other
operators (``operators``): h_0 is the first fixed point; with ``fixed_end >= 1`` the endpoint's
position comes back bit for bit and its heading is recomputed like every other (Autoware's
post-processing: the fixed points' orientations too come from the tangent); the executed
history is not used (Autoware's
``TrajectoryExtender``, which would add it, is off by default and runs after the smoother).
Two departures, both where Autoware's output is undefined: a segment shorter than
``MIN_TANGENT`` keeps the input heading (Autoware takes atan2(0, 0) = 0), and a plan with a
non-finite value comes back unchanged (OSQP would fail, and Autoware keeps the input then).
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax, nn

from ._types import Array, Float
from .trajectory import DEFAULT_DT, wrap

MIN_PATH = 0.5  # m: a shorter path is left as it is (Autoware's min_path_length_m)
MIN_TANGENT = 1e-3  # m per 0.1 s segment: below it the input heading is kept


@dataclasses.dataclass(frozen=True)
class AutowareQPConfig:
    """Autoware's ``trajectory_qp_smoother.*`` parameters (their defaults), checked at
    construction. Hashable: pass it as a static argument.

    Attributes:
        weight_smoothness: w_smooth (dimensionless; the term is divided by tau^2).
        weight_fidelity: the uniform fidelity weight when ``velocity_based`` is off.
        velocity_based: Autoware's ``use_velocity_based_fidelity``.
        velocity_threshold: v_th, m/s.
        sigmoid_sharpness: k, s/m.
        min_fidelity: w_min.
        max_fidelity: w_max.
        fixed_start: points fixed at the start of the resampled trajectory (h_0 first), >= 1.
        fixed_end: points fixed at its end: 0 (end free) or more (1: end pinned).
        time_step: tau, s: the resampling step; the plan's period must be a multiple of it.
    """

    weight_smoothness: float = 10.0
    weight_fidelity: float = 1.0
    velocity_based: bool = True
    velocity_threshold: float = 0.3
    sigmoid_sharpness: float = 50.0
    min_fidelity: float = 0.01
    max_fidelity: float = 1.0
    fixed_start: int = 3
    fixed_end: int = 0
    time_step: float = 0.1

    def __post_init__(self):
        for name in ("weight_smoothness", "weight_fidelity", "min_fidelity", "max_fidelity"):
            if not getattr(self, name) > 0:
                raise ValueError(f"AutowareQPConfig.{name} must be > 0, got {getattr(self, name)}")
        if not self.time_step > 0:
            raise ValueError(f"AutowareQPConfig.time_step must be > 0 s, got {self.time_step}")
        if int(self.fixed_start) < 1 or int(self.fixed_end) < 0:
            raise ValueError(
                "AutowareQPConfig needs fixed_start >= 1 (h_0) and fixed_end >= 0, got "
                f"{self.fixed_start} and {self.fixed_end}"
            )

    @property
    def pinned(self) -> bool:
        """Whether the endpoint is fixed (``fixed_end >= 1``)."""
        return self.fixed_end >= 1


END_FREE = AutowareQPConfig()  # Autoware's defaults
END_PINNED = AutowareQPConfig(fixed_end=1)
PEERS = {"autoware_qp": END_FREE, "autoware_qp_pinned": END_PINNED}  # the studies' rows


def substeps(dt: float, time_step: float) -> int:
    """r = dt / tau, checked to be a whole number >= 1."""
    r = round(dt / time_step)
    if r < 1 or abs(r * time_step - dt) > 1e-9 * max(dt, 1.0):
        raise ValueError(
            f"the plan period dt = {dt} s must be a whole multiple of AutowareQPConfig.time_step "
            f"= {time_step} s"
        )
    return r


def resample(plan_xy: Float[Array, "N 2"], r: int) -> Float[Array, "F 2"]:
    """(h_0, plan) positions linearly resampled r times finer: F = N r + 1 points."""
    q = jnp.concatenate([jnp.zeros((1, 2), plan_xy.dtype), plan_xy], axis=0)
    frac = jnp.arange(r, dtype=plan_xy.dtype) / r
    seg = q[:-1, None, :] + frac[None, :, None] * (q[1:] - q[:-1])[:, None, :]
    return jnp.concatenate([seg.reshape(-1, 2), q[-1:]], axis=0)


def fidelity_weights(p0: Float[Array, "F 2"], config: AutowareQPConfig) -> Float[Array, "F"]:
    """w_j from the input speed of each resampled point (module docstring)."""
    step = jnp.linalg.norm(jnp.diff(p0, axis=0), axis=-1)
    speed = jnp.concatenate([step, step[-1:]]) / config.time_step
    if not config.velocity_based:
        return jnp.full(speed.shape, config.weight_fidelity, p0.dtype)
    sig = nn.sigmoid(config.sigmoid_sharpness * (speed - config.velocity_threshold))
    return config.min_fidelity + (config.max_fidelity - config.min_fidelity) * sig


def _second_difference(p: Float[Array, "F 2"]) -> Float[Array, "F-2 2"]:
    """(D p)_j = p_{j+2} - 2 p_{j+1} + p_j, from differences (zero inside a linear segment)."""
    step = jnp.diff(p, axis=0)
    return step[1:] - step[:-1]


def _second_difference_t(r: Float[Array, "F-2 2"]) -> Float[Array, "F 2"]:
    """D^T r."""
    pad = jnp.zeros((2,) + r.shape[1:], r.dtype)
    return (
        jnp.concatenate([r, pad])
        - 2.0 * jnp.concatenate([pad[:1], r, pad[:1]])
        + jnp.concatenate([pad, r])
    )


def free_points(f: int, config: AutowareQPConfig) -> Array:
    """(F,) bool: the points the QP moves."""
    j = jnp.arange(f)
    return (j >= config.fixed_start) & (j < f - config.fixed_end)


class Bands(NamedTuple):
    """A symmetric pentadiagonal matrix by its bands: a0[j] = A[j, j], a1[j] = A[j, j+1],
    a2[j] = A[j, j+2] (a1, a2 zero-padded to length F)."""

    a0: Array
    a1: Array
    a2: Array


def system(p0: Float[Array, "F 2"], config: AutowareQPConfig) -> Bands:
    """The masked system of the correction: c D^T D + diag(w) on the free points, identity on
    the fixed ones (no coupling between the two), c = w_smooth / tau^2."""
    f = p0.shape[0]
    c = config.weight_smoothness / config.time_step**2
    j = jnp.arange(f)
    last = f - 1
    lap0 = jnp.where((j == 0) | (j == last), 1.0, jnp.where((j == 1) | (j == last - 1), 5.0, 6.0))
    lap1 = jnp.where((j == 0) | (j == last - 1), -2.0, -4.0) * (j < last)
    lap2 = 1.0 * (j < last - 1)
    free = free_points(f, config).astype(p0.dtype)
    nxt = lambda k: jnp.concatenate([free[k:], jnp.zeros((k,), free.dtype)])  # noqa: E731
    a0 = free * (c * lap0 + fidelity_weights(p0, config)) + (1.0 - free)
    return Bands(a0.astype(p0.dtype), (c * lap1 * free * nxt(1)).astype(p0.dtype),
                 (c * lap2 * free * nxt(2)).astype(p0.dtype))  # fmt: skip


def banded_solve(bands: Bands, b: Float[Array, "F k"]) -> Float[Array, "F k"]:
    """x with A x = b for a symmetric positive definite pentadiagonal A: banded Cholesky
    A = L L^T and the two substitutions, each one pass over the F rows (O(F) per plan)."""
    zero = jnp.zeros((), b.dtype)

    def forward(carry, row):  # L's row j from its two predecessors, then y_j
        (l0p, l1p, y1), (l0pp, y2) = carry
        a0, a1m, a2m, bj = row  # A[j, j], A[j-1, j], A[j-2, j], b_j
        l2 = a2m / l0pp
        l1 = (a1m - l2 * l1p) / l0p
        l0 = jnp.sqrt(a0 - l1**2 - l2**2)
        y = (bj - l1 * y1 - l2 * y2) / l0
        return ((l0, l1, y), (l0p, y1)), (l0, l1, l2, y)

    a1m = jnp.concatenate([jnp.zeros((1,), b.dtype), bands.a1[:-1]])
    a2m = jnp.concatenate([jnp.zeros((2,), b.dtype), bands.a2[:-2]])
    one, yz = jnp.ones((), b.dtype), jnp.zeros(b.shape[1:], b.dtype)
    init = ((one, zero, yz), (one, yz))
    _, (l0, l1, l2, y) = lax.scan(forward, init, (bands.a0, a1m, a2m, b))

    def backward(carry, row):  # x_j = (y_j - L[j+1, j] x_{j+1} - L[j+2, j] x_{j+2}) / L[j, j]
        x1, x2 = carry
        l0j, l1n, l2n, yj = row
        x = (yj - l1n * x1 - l2n * x2) / l0j
        return (x, x1), x

    l1n = jnp.concatenate([l1[1:], jnp.zeros((1,), b.dtype)])
    l2n = jnp.concatenate([l2[2:], jnp.zeros((2,), b.dtype)])
    _, x = lax.scan(backward, (yz, yz), (l0, l1n, l2n, y), reverse=True)
    return x


def smooth_points(p0: Float[Array, "F 2"], config: AutowareQPConfig) -> Float[Array, "F 2"]:
    """argmin J with the fixed points held (exact; solved for the correction p - p0)."""
    c = config.weight_smoothness / config.time_step**2
    free = free_points(p0.shape[0], config).astype(p0.dtype)
    rhs = -c * free[:, None] * _second_difference_t(_second_difference(p0))
    return p0 + banded_solve(system(p0, config), rhs)


def _headings(p: Float[Array, "F 2"], rows: Array, fallback: Float[Array, "n"]):
    """Azimuth of the segment after each of `rows` (the last point's: before it)."""
    nxt = jnp.concatenate([p[1:] - p[:-1], p[-1:] - p[-2:-1]], axis=0)[rows]
    moving = jnp.linalg.norm(nxt, axis=-1) > MIN_TANGENT
    safe = jnp.where(moving[:, None], nxt, jnp.ones_like(nxt))
    return jnp.where(moving, jnp.arctan2(safe[:, 1], safe[:, 0]), fallback)


def autoware_qp(
    plan: Float[Array, "N 3"],
    history: Float[Array, "K 3"] | None = None,
    history_mask: Array | None = None,
    *,
    config: AutowareQPConfig = END_FREE,
    dt: float = DEFAULT_DT,
) -> Float[Array, "N 3"]:
    """Autoware's QP smoother applied to one plan (vmap for batches).

    Args:
        plan: (N, 3) plan poses, ego frame, metres / radians.
        history: (K, 3) executed poses or None: accepted for the operators' common signature,
            not used (module docstring).
        history_mask: (K,) bool or None: likewise.
        config: the smoother's parameters (``END_FREE``, Autoware's defaults, or
            ``END_PINNED``).
        dt: the plan's waypoint period, s (a whole multiple of ``config.time_step``).

    Returns:
        (N, 3) smoothed plan: positions of the smoothed path at the plan's instants, headings
        of its tangent; the input itself where the path is shorter than 0.5 m or not finite.
    """
    del history, history_mask
    plan = jnp.asarray(plan)
    r = substeps(dt, config.time_step)
    p0 = resample(plan[:, :2], r)
    p = smooth_points(p0, config)
    rows = r * jnp.arange(1, plan.shape[0] + 1)
    out = jnp.concatenate([p[rows], wrap(_headings(p, rows, plan[:, 2]))[:, None]], axis=1)
    if config.pinned:  # the fixed end point's position bit for bit; its heading is Autoware's
        out = out.at[-1, :2].set(plan[-1, :2])
    length = jnp.sum(jnp.linalg.norm(jnp.diff(p0, axis=0), axis=-1))
    keep = (length < MIN_PATH) | ~jnp.all(jnp.isfinite(out)) | ~jnp.all(jnp.isfinite(plan))
    return jnp.where(keep, plan, out)


@functools.partial(jax.jit, static_argnames=("config", "dt"))
def smooth(
    plans: Float[Array, "*batch N 3"],
    *,
    config: AutowareQPConfig = END_FREE,
    dt: float = DEFAULT_DT,
) -> Float[Array, "*batch N 3"]:
    """``autoware_qp`` over any leading batch shape, in one compiled call."""
    plans = jnp.asarray(plans)
    flat = plans.reshape((-1,) + plans.shape[-2:])
    out = jax.vmap(lambda p: autoware_qp(p, config=config, dt=dt))(flat)
    return out.reshape(plans.shape)
