"""AlpaSim driver adapter: world-frame timestamped poses in, ECO-refined timestamped poses out.

Notation

    AlpaSim pose     (t_us, p, q): absolute time in microseconds, position p = (x, y, z) in the
                     simulator's local world frame (metres), orientation q = (w, x, y, z)
    yaw(q)           atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))
    egomotion        the ego poses the simulator submitted, (t_j, X_j, Y_j, yaw_j)
    now              the request time; o = ego pose at now (egomotion interpolated)
    plan             the driver's poses P(t_m), m = 0 .. M-1; those with t_m < now are history
                     poses and are dropped
    ECO grid         tau_i = now + (i + 1) dt, i = 0 .. N-1, N = floor((t_last - now) / dt)
    refine           x0_i = to_ego(P(tau_i), o) (plan interpolated on the grid);
                     x* = refine(x0, history_from_log(egomotion, now, K, dt))
    back             delta(t) = x*(t) - x0(t) piecewise linear on (now, tau_0 .. tau_{N-1}) with
                     delta(now) = 0 and delta held after tau_{N-1}; each kept waypoint becomes
                     from_ego(to_ego(P(t_m), o) + delta(t_m), o) at its own t_m, z kept
    output           the pose at now (o, first) then the kept waypoints; yaw-only quaternions
                     (cos(yaw / 2), 0, 0, sin(yaw / 2))
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..boundary import Boundary
from ..config import UNSET, RefineConfig, merged
from ..cost import Weights
from ..data.logs import history_at, interpolate_poses
from ..frames import from_ego, to_ego
from ..metrics.deficit import Limits
from ..refine import batch_program, precision
from ..trajectory import wrap
from ._pad import pad_log

US = 1e-6  # s per microsecond


class Trajectory(NamedTuple):
    """Timestamped poses in AlpaSim's convention (numpy arrays, M poses).

    Attributes:
        timestamps_us: (M,) int64 absolute times, microseconds, increasing.
        positions: (M, 3) x, y, z, metres, local world frame.
        quaternions: (M, 4) orientation (w, x, y, z).
    """

    timestamps_us: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Yaw (rad, CCW about +z) of (..., 4) quaternions (w, x, y, z)."""
    q = np.asarray(q, float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_from_yaw(yaw: np.ndarray) -> np.ndarray:
    """Yaw-only (..., 4) quaternions (cos(yaw / 2), 0, 0, sin(yaw / 2))."""
    yaw = np.asarray(yaw, float)
    zero = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), zero, zero, np.sin(yaw / 2)], axis=-1)


def _ground(traj: Trajectory) -> np.ndarray:
    return np.concatenate(
        [np.asarray(traj.positions, float)[:, :2], yaw_from_quaternion(traj.quaternions)[:, None]],
        axis=-1,
    )


class AlpasimAdapter:
    """Refine an AlpaSim driver's trajectories with ECO, using the submitted egomotion as history.

    Feed every egomotion pose with ``submit_egomotion`` (in time order), then call ``refine`` on
    each driver trajectory.
    """

    def __init__(
        self,
        *,
        k: int = 2,
        config: RefineConfig | None = None,
        keep_s: float = 5.0,
        dt: float = UNSET,
        weights: Weights = UNSET,
        boundary: Boundary = UNSET,
        solver=UNSET,
        dtype: str = UNSET,
        turn: str = UNSET,
        guard: str | None = UNSET,
    ):
        """Configure the adapter.

        Args:
            k: history poses K.
            config: the ECO options (``RefineConfig``); its ``dt`` is the ECO period, seconds
                (plans are resampled to it); a plan the guard reverts is the upstream plan,
                unchanged. ``dtype`` must be "float64" or "float32".
            keep_s: seconds of egomotion kept beyond what the history needs.
            dt: overrides ``config.dt`` (each of these shortcuts as in ``refine``).
            weights: overrides ``config.weights``.
            boundary: overrides ``config.boundary``.
            solver: overrides ``config.solver``.
            dtype: overrides ``config.dtype``.
            turn: overrides ``config.turn``.
            guard: overrides ``config.guard``.
        """
        config = merged(
            config, dt=dt, weights=weights, boundary=boundary, solver=solver, dtype=dtype,
            turn=turn, guard=guard,
        )  # fmt: skip
        if config.dtype not in ("float64", "float32"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {config.dtype!r}")
        self.config = config
        self.k, self.dt, self.keep_s = int(k), float(config.dt), float(keep_s)
        self.dtype = config.dtype
        f = np.dtype(config.dtype)
        self._weights = Weights(*(np.asarray(w, f) for w in config.weights))
        self._limits = Limits(*(np.asarray(v, f) for v in config.limits))
        self._t: list[int] = []
        self._q: list[np.ndarray] = []

    def submit_egomotion(self, timestamp_us: int, position, quaternion) -> None:
        """Record one executed ego pose (world frame); times must increase."""
        t = int(timestamp_us)
        if self._t and t <= self._t[-1]:
            raise ValueError(f"egomotion timestamp {t} us is not after {self._t[-1]} us")
        p = np.asarray(position, float)
        self._t.append(t)
        self._q.append(np.array([p[0], p[1], float(yaw_from_quaternion(quaternion))]))
        horizon = t - int((self.k * self.dt + self.keep_s) / US)
        while len(self._t) > 2 and self._t[1] <= horizon:
            self._t.pop(0)
            self._q.pop(0)

    def _log(self, now_us: int) -> tuple[np.ndarray, np.ndarray]:
        """The kept egomotion, seconds relative to `now_us`, padded (``_pad``)."""
        if not self._t:
            raise ValueError("no egomotion submitted before refine")
        times = (np.asarray(self._t, np.int64) - now_us) * US  # seconds relative to now
        if times[-1] < -1e-6 or times[0] > 1e-6:
            raise ValueError(
                f"now = {now_us} us lies outside the egomotion [{self._t[0]}, {self._t[-1]}] us"
            )
        return pad_log(times, np.stack(self._q))  # a few buffer shapes, compiled once each

    def waypoints(self, last_us: int, now_us: int) -> int:
        """N, the ECO waypoints tau_i = now + i dt (i = 1 .. N) at or before `last_us`, the
        plan's last timestamp (module Notation); ``refine`` leaves a plan with N < 3 as it is."""
        return int(np.floor((int(last_us) - int(now_us)) * US / self.dt + 1e-6))

    def refine(self, plan: Trajectory, now_us: int) -> Trajectory:
        """Refine a driver trajectory at time `now_us` (see the module Notation).

        One compiled call does everything after the input checks (``_step``: the pose at now,
        the history, the frame change, the resampling, ECO, the way back), so a call costs one
        dispatch. The egomotion buffer and the plan are padded to power-of-two lengths
        (``_pad``: no value changes), so it compiles once per (buffer size, padded plan
        length, ECO horizon): a handful over an episode, all of them in ``serve.warm_up``.

        Args:
            plan: the driver's poses, world frame, increasing microsecond timestamps.
            now_us: the request time, microseconds (inside the submitted egomotion).

        Returns:
            Trajectory: first the pose at `now_us`, then every input pose with t > now, each at
            its own timestamp; yaw-only quaternions; z as given. With fewer than 3 ECO waypoints
            in the horizon the kept poses are returned unrefined.
        """
        ts = np.asarray(plan.timestamps_us, np.int64)
        if ts.ndim != 1 or len(ts) < 1 or np.any(np.diff(ts) <= 0):
            raise ValueError(f"plan.timestamps_us must be increasing (M,), got {ts}")
        now_us = int(now_us)
        times, poses = self._log(now_us)
        keep = ts > now_us
        rel = (ts - now_us) * US  # s
        world = _ground(plan)
        if not (np.isfinite(world).all() and np.isfinite(plan.positions).all()):
            raise ValueError("plan poses must be finite")
        z = np.asarray(plan.positions, float)[:, 2]
        n = self.waypoints(ts[-1], now_us)
        fixed = dict(k=self.k, dt=self.dt, n=n, **self.config.statics)
        m = len(ts)
        rel_p, world_p = pad_log(rel, world)  # M padded too: one compile per horizon, any M
        with precision(self.dtype):
            f = np.dtype(self.dtype)
            origin, out_world = _step(
                times.astype(f), poses.astype(f), rel_p.astype(f), world_p.astype(f),
                self._weights, self._limits, **fixed,
            )  # fmt: skip
            origin = np.asarray(origin, float)
            out_world = np.asarray(out_world, float)[:m][keep]
        z_now = np.interp(0.0, rel, z) if len(z) > 1 else z[0]
        return Trajectory(
            timestamps_us=np.concatenate([[now_us], ts[keep]]).astype(np.int64),
            positions=np.concatenate(
                [
                    np.array([[origin[0], origin[1], z_now]]),
                    np.concatenate([out_world[:, :2], z[keep, None]], axis=-1),
                ]
            ),
            quaternions=quaternion_from_yaw(np.concatenate([[origin[2]], out_world[:, 2]])),
        )


@functools.partial(
    jax.jit, static_argnames=("k", "dt", "n", "boundary", "config", "turn", "deviation", "guard")
)
def _step(
    times, poses, rel, world, weights, limits, *, k, dt, n, boundary, config, turn, deviation,
    guard,
):  # fmt: skip
    """One AlpaSim refinement (module Notation), all in one compiled program.

    Args:
        times: (T,) seconds relative to now, of the egomotion.
        poses: (T, 3) world poses of the egomotion.
        rel: (M,) seconds relative to now, of the driver's plan.
        world: (M, 3) world poses of the driver's plan.
        weights: ECO weights (scalars).
        limits: the guard's limits (scalars).
        k: history poses (static).
        dt: ECO period, seconds (static).
        n: ECO waypoints (static; n < 3 leaves the plan as it is).
        boundary: the boundary conditions (static).
        config: the solver's config (static).
        turn: the turn-penalty variant (static).
        deviation: how w_d is set, "fixed" or "adaptive" (static).
        guard: the do-no-harm guard, or None (static).

    Returns:
        origin (3,), the ego pose at now; (M, 3) the plan's poses, refined, world frame.
    """
    origin = interpolate_poses(times, poses, jnp.zeros(1, times.dtype))[0][0]
    ego = to_ego(world, origin)  # the plan in the ego frame at now
    if n < 3:
        return origin, from_ego(ego, origin)
    hist, mask = history_at(times, poses, jnp.zeros((), times.dtype), k, dt)
    grid = dt * jnp.arange(1, n + 1, dtype=times.dtype)
    x0 = interpolate_poses(rel, ego, grid)[0]
    x0 = x0.at[:, 2].set(wrap(x0[:, 2]))
    dt_ = jnp.asarray(dt, times.dtype)
    res = batch_program(
        x0[None], hist[None], mask[None], weights, dt_, limits, boundary, config, turn, guard,
        deviation=deviation,
    )  # fmt: skip
    delta = res.poses[0] - x0
    delta = delta.at[:, 2].set(wrap(delta[:, 2]))
    knots = jnp.concatenate([jnp.zeros(1, grid.dtype), grid])
    delta = jnp.concatenate([jnp.zeros((1, 3), delta.dtype), delta])
    shift = jnp.stack([jnp.interp(rel, knots, delta[:, c]) for c in range(3)], -1)
    shift = jnp.where((rel > 0)[:, None], shift, 0.0)
    return origin, from_ego(ego + shift, origin)
