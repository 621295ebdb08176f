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

from typing import NamedTuple

import numpy as np

from ..boundary import Boundary
from ..cost import Weights, check_turn
from ..data.logs import history_from_log, interpolate_poses
from ..frames import from_ego, to_ego
from ..refine import check_guard, refine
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
        dt: float = 0.5,
        weights: Weights = Weights(),
        boundary: Boundary = Boundary(),
        solver: str = "lm",
        dtype: str = "float64",
        turn: str = "paper",
        guard: str | None = None,
        keep_s: float = 5.0,
    ):
        """Configure the adapter.

        Args:
            k: history poses K.
            dt: the ECO period, seconds (plans are resampled to it).
            weights, boundary, solver, dtype: passed to ``refine``.
            turn, guard: passed to ``refine``: the turn-penalty variant ("paper", "scaled",
                "none") and the do-no-harm guard (None or "deficit"; a reverted plan is the
                upstream plan, unchanged).
            keep_s: seconds of egomotion kept beyond what the history needs.
        """
        self.k, self.dt, self.keep_s = int(k), float(dt), float(keep_s)
        self.weights, self.boundary, self.solver, self.dtype = weights, boundary, solver, dtype
        self.turn, self.guard = check_turn(turn), check_guard(guard)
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

    def _ego_at(self, now_us: int):
        if not self._t:
            raise ValueError("no egomotion submitted before refine")
        times = (np.asarray(self._t, np.int64) - now_us) * US  # seconds relative to now
        poses = np.stack(self._q)
        if times[-1] < -1e-6 or times[0] > 1e-6:
            raise ValueError(
                f"now = {now_us} us lies outside the egomotion [{self._t[0]}, {self._t[-1]}] us"
            )
        if len(times) == 1:
            return poses[0], np.zeros((self.k, 3)), np.zeros(self.k, bool)
        times, poses = pad_log(times, poses)  # a few buffer shapes, compiled once each
        origin = np.asarray(interpolate_poses(times, poses, np.zeros(1))[0][0])
        hist, mask = history_from_log(times, poses, 0.0, K=self.k, dt=self.dt)
        return origin, np.asarray(hist), np.asarray(mask)

    def refine(self, plan: Trajectory, now_us: int) -> Trajectory:
        """Refine a driver trajectory at time `now_us` (see the module Notation).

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
        origin, hist, mask = self._ego_at(now_us)
        keep = ts > now_us
        rel = (ts - now_us) * US  # s
        world = _ground(plan)
        z = np.asarray(plan.positions, float)[:, 2]
        ego = np.asarray(to_ego(world, origin))  # the plan in the ego frame at now
        n = int(np.floor(rel[-1] / self.dt + 1e-6))
        out_ego = ego[keep]
        if n >= 3:
            grid = self.dt * np.arange(1, n + 1)
            x0 = np.array(interpolate_poses(rel, ego, grid)[0])
            x0[:, 2] = wrap(x0[:, 2])
            res = refine(
                x0[None], hist[None], mask[None], weights=self.weights, boundary=self.boundary,
                dt=self.dt, solver=self.solver, dtype=self.dtype, turn=self.turn, guard=self.guard,
            )  # fmt: skip
            delta = np.array(res.poses[0]) - x0
            delta[:, 2] = wrap(delta[:, 2])
            knots = np.concatenate([[0.0], grid])
            delta = np.concatenate([np.zeros((1, 3)), delta])
            shift = np.stack([np.interp(rel[keep], knots, delta[:, c]) for c in range(3)], -1)
            out_ego = out_ego + shift
        out_world = np.asarray(from_ego(out_ego, origin))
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
