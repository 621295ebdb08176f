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
it is solved exactly, for the correction d = p - p0 (small, so float32 keeps its digits), by a
Cholesky factorisation of the masked system (``eco_jax._linalg``: plain HLO, no LAPACK call).
``tests/test_autoware_qp.py`` checks it against OSQP itself and an independent scipy solve.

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

import jax
import jax.numpy as jnp
from jax import nn

from . import _linalg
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


def second_difference(f: int, dtype) -> Float[Array, "F-2 F"]:
    """D with (D p)_j = p_{j+2} - 2 p_{j+1} + p_j."""
    eye = jnp.eye(f, dtype=dtype)
    return eye[2:] - 2.0 * eye[1:-1] + eye[:-2]


def free_points(f: int, config: AutowareQPConfig) -> Array:
    """(F,) bool: the points the QP moves."""
    j = jnp.arange(f)
    return (j >= config.fixed_start) & (j < f - config.fixed_end)


def smooth_points(p0: Float[Array, "F 2"], config: AutowareQPConfig) -> Float[Array, "F 2"]:
    """argmin J with the fixed points held (exact; solved for the correction p - p0)."""
    f = p0.shape[0]
    d2 = second_difference(f, p0.dtype)
    lap = (config.weight_smoothness / config.time_step**2) * (d2.T @ d2)
    free = free_points(f, config).astype(p0.dtype)
    hess = lap + jnp.diag(fidelity_weights(p0, config))
    masked = free[:, None] * hess * free[None, :] + jnp.diag(1.0 - free)
    rhs = -free[:, None] * (lap @ p0)
    return p0 + _linalg.cho_solve(_linalg.cholesky(masked), rhs)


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
