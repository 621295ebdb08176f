"""ECO inside the driver's process: a carla-driver-interface ``BaseDriver`` around another one.

    carla-driver-interface serve --mode alpasim --port 6789 \\
        --policy eco_jax.serve.driver:from_spec --policy-arg policy=my_policy.driver:MyPolicy

Hooks (the servicer calls them; each is the inner driver's, with the same arguments)

    on_session_start              the inner's first (an exception from it rejects the session, as
                                  unwrapped), then a session state for ``session.uuid`` (an
                                  ``AlpasimAdapter``)
    on_egomotion                  the session's executed poses not yet seen
                                  (``session.ego_trajectory``, local -> rig_est) into its adapter
                                  in time order, a non-finite one skipped; then the inner's
    on_frame, on_route, on_ground_truth
                                  the inner's, nothing else
    drive                         the inner's ``DriveResult``: its ``trajectory_in_rig`` and every
                                  ``sampled_trajectories_in_rig`` refined (below), the rest as made
    on_session_close              the inner's, then the session state freed
    name, map_dir, map_format, frame_history_length
                                  the inner's (read and written through)

Frames. A plan is in the rig frame at now: pose P_m at t_m, relative to A, the newest executed
pose (``local -> rig_est``). The servicer sends the runtime L = (A at now, A P_m for each
t_m > now) in the local frame, and the proxy (``serve.alpasim``) refines that L. EcoDriver
refines the same L with the same ``AlpasimAdapter.refine`` (ECO grid, history, endpoint pinned,
correction mapped back onto the inner's t_m) and returns each refined local pose L*_m to the rig
as A^-1 L*_m, so the runtime receives A (A^-1 L*_m) = L*_m, what the proxy sends for the same
answer of the driver (to rounding; its inputs arrive in float32, these in float64):

    t_m <= now                    the inner's pose object (the servicer drops it)
    now < t_m < tau_N             A^-1 L*_m: yaw-only in the local frame, z as the inner's
    t_m >= tau_N                  the inner's pose object: the endpoint is the inner's, bit for bit

Pass-through: the inner's ``DriveResult`` object itself when no trajectory was refined, else a
copy in which each trajectory ECO could not refine is the inner's object: ``dry_run``; a
session this driver did not see start; no egomotion yet; no pose after now; a non-finite pose;
timestamps not increasing; N < 3; a plan ECO leaves within 1 um of the inner's (a reverted solve,
the guard); any exception inside ECO. Each reason is logged once per session; ECO never raises
into the servicer. The inner driver's own exceptions are its own: they reach the servicer, and
so the runtime, as they would unwrapped.

Threads: the servicer calls hooks on its handler pool. The session table sits behind one lock;
each session's state (its adapter, its logged reasons) behind that session's one lock, taken
before the servicer's ``SessionState.lock`` (held only to read the executed poses), so sessions
refine in parallel and one session's calls are serialised.
"""

import dataclasses
import functools
import logging
import math
import threading
from collections import Counter
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

try:
    from carla_driver_interface.driver import BaseDriver, DriveContext, DriveResult, SessionState
    from carla_driver_interface.geometry import (
        Pose,
        Rotation,  # the class its Pose is built on
    )
    from carla_driver_interface.geometry import Trajectory as RigTrajectory
    from carla_driver_interface.policies import load_policy
except ImportError as e:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        f"eco_jax.serve.driver needs the alpasim extra: pip install -e '.[alpasim]' ({e})"
    ) from e

from ..adapters.alpasim import US, Trajectory
from ..config import PRESETS, UNSET, merged
from ..cost import Weights
from .alpasim import UNCHANGED, PassThrough, ProxyConfig, Session, warm_up

logger = logging.getLogger(__name__)


# -- frames (numpy, vectorised: the servicer's Pose algebra, one plan at a time) ---------------


def _left_product(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The (4, 4) matrix of b -> q b for q = (x, y, z, w) (Hamilton product, b applied first, as
    scipy's ``Rotation`` product and ``Pose.__matmul__`` compose), quaternions (x, y, z, w)."""
    return np.array([[w, -z, y, x], [z, w, -x, y], [-y, x, w, z], [-x, -y, -z, w]])


def _rotation_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The (3, 3) rotation matrix of the unit quaternion (x, y, z, w)."""
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


_WXYZ = [3, 0, 1, 2]  # (x, y, z, w) -> (w, x, y, z)


class _Anchor(NamedTuple):
    """The newest executed pose A (local -> rig_est), as the frame changes use it."""

    position: np.ndarray  # (3,) m, local frame
    quat_wxyz: np.ndarray  # (4,) its unit quaternion (w, x, y, z)
    rotation: np.ndarray  # (3, 3) its rotation matrix
    to_local: np.ndarray  # (4, 4) q (x, y, z, w) -> q_A q as (w, x, y, z)
    to_rig: np.ndarray  # (4, 4) q (w, x, y, z) -> q_A^-1 q as (x, y, z, w)

    @classmethod
    def of(cls, pose: Pose) -> "_Anchor":
        x, y, z, w = pose.quat_xyzw.tolist()  # unit (``Pose`` normalises it)
        return cls(
            pose.position, np.array([w, x, y, z]), _rotation_matrix(x, y, z, w),
            _left_product(x, y, z, w)[_WXYZ],  # its rows to (w, x, y, z)
            _left_product(-x, -y, -z, w)[:, _WXYZ],  # its columns read (w, x, y, z)
        )  # fmt: skip


def _rebuilt_pose(position: np.ndarray, quat_xyzw: np.ndarray, state: dict) -> Pose:
    """A ``Pose`` set up as unpickling sets one up (its fields assigned, no constructor), its
    rotation a copy of `state` with this unit quaternion (x, y, z, w). ``Pose(...)`` costs
    ~35 us of scipy per pose on the 2-core VM, over 1 ms for a plan of 30 (twice ECO's solve at
    B = 1); this ~2 us."""
    rotation = Rotation.__new__(Rotation)
    rotation.__dict__.update(state, _quat=quat_xyzw[None, :])
    pose = object.__new__(Pose)
    pose.__dict__.update(position=position, quat_xyzw=quat_xyzw, rotation=rotation)
    return pose


@functools.cache
def _rotation_state() -> dict | None:
    """The attributes of one scipy ``Rotation`` less its quaternion, or None when a pose rebuilt
    with them is not the constructed one (another scipy: ``Pose()`` then)."""
    p, q = np.array([1.0, -2.0, 0.5]), np.array([0.1, -0.2, 0.3, 0.9])
    q = q / np.linalg.norm(q)
    probe = Pose.from_xyz_yaw(3.0, -1.0, 0.2, 0.7)
    try:
        state = {k: v for k, v in vars(Rotation.from_quat(q)).items() if k != "_quat"}
        fast, ref = _rebuilt_pose(p, q, state), Pose(p, q)
        same = (
            np.allclose(fast.quat_xyzw, ref.quat_xyzw, rtol=0, atol=1e-15)
            and np.allclose(fast.rotation.as_quat(), ref.rotation.as_quat(), rtol=0, atol=1e-15)
            and np.allclose((probe @ fast).as_matrix(), (probe @ ref).as_matrix(), atol=1e-12)
            and np.allclose((fast @ probe).as_matrix(), (ref @ probe).as_matrix(), atol=1e-12)
        )
    except Exception:
        return None
    return state if same else None


def _poses(positions: np.ndarray, quats_xyzw: np.ndarray) -> list[Pose]:
    """One ``Pose`` per row of (M, 3) positions and (M, 4) unit quaternions (x, y, z, w)."""
    state = _rotation_state()
    if state is None:
        return [Pose(p, q) for p, q in zip(positions, quats_xyzw)]
    return [_rebuilt_pose(p, q, state) for p, q in zip(positions, quats_xyzw)]


# -- one plan ---------------------------------------------------------------------------------


class _Local(NamedTuple):
    """The servicer's L for a plan (module docstring), and where its rows come from."""

    plan: Trajectory  # the adapter's type: (now, then each pose after now), local frame
    after: list  # indices into the rig plan of rows 1.. of `plan`


def _local_plan(plan: RigTrajectory, anchor: _Anchor, now_us: int) -> _Local:
    """The plan as the servicer sends it (module docstring), for the adapter.

    Plain Python on the short lists (30-odd poses), numpy on the arrays: each small numpy call
    costs a few microseconds on the 2-core VM.

    Raises:
        PassThrough: the plan has no pose after now, a non-finite one, or timestamps not
            increasing after now.
    """
    ts = plan.timestamps_us
    after = [i for i, t in enumerate(ts) if t > now_us]
    if not after:
        raise PassThrough("no pose after time_now_us")
    kept = [plan.poses[i] for i in after]
    pos = np.array([p.position for p in kept], float)
    quat = np.array([p.quat_xyzw for p in kept], float)
    if not math.isfinite(pos.sum() + quat.sum()):  # a NaN or an infinity anywhere
        raise PassThrough("non-finite pose")
    kept_ts = [now_us, *(ts[i] for i in after)]
    if any(b <= a for a, b in zip(kept_ts[1:], kept_ts[2:])):
        raise PassThrough("timestamps not increasing")
    local = Trajectory(
        timestamps_us=np.array(kept_ts, np.int64),
        positions=np.concatenate([anchor.position[None, :], pos @ anchor.rotation.T]),
        quaternions=np.concatenate([anchor.quat_wxyz[None, :], quat @ anchor.to_local.T]),
    )
    local.positions[1:] += anchor.position
    return _Local(local, after)


def _refined_plan(adapter, plan: RigTrajectory, anchor: _Anchor, now_us: int) -> RigTrajectory:
    """The inner's rig-frame `plan` with its poses in (now, tau_N) refined (module docstring).

    Raises:
        PassThrough: ECO cannot refine it, or leaves it as it is.
    """
    local, after = _local_plan(plan, anchor, now_us)
    ts = local.timestamps_us
    n = adapter.waypoints(ts[-1], now_us)
    if n < 3:
        raise PassThrough(f"fewer than 3 ECO waypoints of {adapter.dt} s before the last pose")
    out = adapter.refine(local, now_us)  # rows as `local`: now, then each pose after now
    end = 1 + int(np.searchsorted(ts[1:], now_us + round(n * adapter.dt / US)))  # rows < tau_N
    moved = np.abs(out.positions[1:end, :2] - local.positions[1:end, :2]).max(initial=0.0)
    if not moved > UNCHANGED:  # NaN too
        raise PassThrough("ECO left the plan unchanged")
    rig_pos = (out.positions[1:end] - anchor.position) @ anchor.rotation
    rig_q = out.quaternions[1:end] @ anchor.to_rig.T
    rig_q /= np.linalg.norm(rig_q, axis=-1, keepdims=True)
    poses = list(plan.poses)
    for i, pose in zip(after, _poses(rig_pos, rig_q)):
        poses[i] = pose
    return RigTrajectory(list(plan.timestamps_us), poses)


# -- the driver -------------------------------------------------------------------------------


class _Inner:
    """An attribute of the driver read from, and written to, its inner driver."""

    def __set_name__(self, owner, name: str) -> None:
        self._name = name

    def __get__(self, obj, objtype=None):
        return self if obj is None else getattr(obj.inner, self._name)

    def __set__(self, obj, value) -> None:
        setattr(obj.inner, self._name, value)


class EcoDriver(BaseDriver):
    """A ``BaseDriver`` whose plans are another driver's, refined by ECO (module docstring).

    Serve it as any driver (``carla_driver_interface.server.run_server`` / ``serving``, or
    ``inprocess.in_process_channel``), or name ``from_spec`` to ``carla-driver-interface serve``.

    Args:
        inner: the driver whose plans are refined; every hook and attribute is its.
        config: what to do with the plans, as for the proxy (``serve.alpasim.ProxyConfig``: the
            history length ``k``, the ECO options ``refine``, ``dry_run``).

    Raises:
        TypeError: `inner` is not a ``BaseDriver``.
        ValueError: `config` makes no adapter (a dtype other than float64 or float32).
    """

    name = _Inner()
    map_dir = _Inner()
    map_format = _Inner()
    frame_history_length = _Inner()

    def __init__(self, inner: BaseDriver, config: ProxyConfig = ProxyConfig()):
        if not isinstance(inner, BaseDriver):
            raise TypeError(f"inner must be a BaseDriver, got {type(inner).__name__}")
        config.adapter()  # what each session will build, checked now rather than per session
        self.inner = inner
        self.config = config
        self._lock = threading.Lock()  # the session table and the counters
        self._sessions: dict[str, Session] = {}
        self._counts: Counter = Counter()

    # -- hooks -----------------------------------------------------------------------------

    def on_session_start(self, session: SessionState) -> None:
        self.inner.on_session_start(session)
        if not self.config.dry_run:
            with self._lock:
                self._sessions[session.uuid] = Session(self.config.adapter())

    def on_session_close(self, session: SessionState) -> None:
        try:
            self.inner.on_session_close(session)
        finally:
            with self._lock:
                self._sessions.pop(session.uuid, None)

    def on_frame(self, session: SessionState, frame) -> None:
        self.inner.on_frame(session, frame)

    def on_egomotion(self, session: SessionState, new_poses: RigTrajectory) -> None:
        state = self._session(session.uuid)
        if state is not None:
            with state.lock:
                try:
                    self._submit_egomotion(state, session)
                except Exception as e:  # never raise into the servicer
                    state.note(logger, "driver", session.uuid, type(e).__name__, None, e)
        self.inner.on_egomotion(session, new_poses)

    def on_route(self, session: SessionState) -> None:
        self.inner.on_route(session)

    def on_ground_truth(self, session: SessionState) -> None:
        self.inner.on_ground_truth(session)

    def drive(self, ctx: DriveContext) -> DriveResult:
        result = self.inner.drive(ctx)
        if self.config.dry_run:
            return result
        try:
            return self._refined(ctx, result)
        except Exception as e:  # never raise into the servicer (a result that is no DriveResult)
            self._count(f"passed: {type(e).__name__}")
            state = self._session(ctx.session.uuid)
            if state is not None:
                with state.lock:
                    state.note(logger, "driver", ctx.session.uuid, type(e).__name__, None, e)
            return result

    # -- public ------------------------------------------------------------------------------

    def stats(self) -> dict:
        """Counters: sessions open, trajectories refined, passed through (by reason)."""
        with self._lock:
            counts = dict(self._counts)
            counts["sessions"] = len(self._sessions)
        return counts

    # -- ECO -----------------------------------------------------------------------------------

    def _session(self, uuid: str) -> "Session | None":
        with self._lock:
            return self._sessions.get(uuid)

    def _submit_egomotion(self, state: Session, session: SessionState) -> None:
        """Feed the adapter the executed poses after the last one it has (state.lock held)."""
        with session.lock:
            ego = session.ego_trajectory
            i = len(ego.timestamps_us)
            while i > 0 and (state.last_us is None or ego.timestamps_us[i - 1] > state.last_us):
                i -= 1
            new = list(zip(ego.timestamps_us[i:], ego.poses[i:]))
        for t, pose in new:
            q = pose.quat_xyzw
            if not (np.isfinite(pose.position).all() and np.isfinite(q).all()):
                state.note(logger, "driver", session.uuid, "non-finite egomotion pose skipped")
                continue
            state.adapter.submit_egomotion(t, pose.position, (q[3], q[0], q[1], q[2]))
            state.last_us = int(t)

    def _refined(self, ctx: DriveContext, result: DriveResult) -> DriveResult:
        """`result` with each trajectory ECO can refine refined (module docstring)."""
        uuid = ctx.session.uuid
        state = self._session(uuid)
        if state is None:
            self._count("passed: session not started through the driver")
            return result
        plans = [result.trajectory_in_rig, *result.sampled_trajectories_in_rig]
        out, changed = list(plans), False
        with state.lock:
            self._submit_egomotion(state, ctx.session)
            with ctx.session.lock:  # the anchor the servicer converts the plans with
                newest = ctx.session.latest_pose()
            anchor = None if newest is None else _Anchor.of(newest)
            for i, plan in enumerate(plans):
                try:
                    if anchor is None:
                        raise PassThrough("no egomotion before drive")
                    out[i] = _refined_plan(state.adapter, plan, anchor, int(ctx.time_now_us))
                except Exception as e:  # PassThrough or a failure inside ECO
                    reason = str(e) if isinstance(e, PassThrough) else type(e).__name__
                    self._count(f"passed: {reason}")
                    state.note(logger, "driver", uuid, reason, None if i == 0 else i, e)
                    continue
                changed = True
                self._count("refined")
        if not changed:
            return result
        return dataclasses.replace(
            result, trajectory_in_rig=out[0], sampled_trajectories_in_rig=out[1:]
        )

    def _count(self, key: str) -> None:
        with self._lock:
            self._counts[key] += 1


# -- from a spec (carla-driver-interface serve --policy eco_jax.serve.driver:from_spec) -------


def _weights(weights) -> Weights:
    """``"w_s,w_c,w_d"`` or three numbers as ``Weights``."""
    values = weights.split(",") if isinstance(weights, str) else weights
    try:
        floats = [float(v) for v in values]
    except (TypeError, ValueError):
        floats = []
    if len(floats) != 3:
        raise ValueError(f"weights takes w_s,w_c,w_d (3 numbers), got {weights!r}")
    return Weights(*floats)


def from_spec(
    *,
    policy: str | None = None,
    policy_args: dict | None = None,
    cruise_speed_mps: float | None = None,
    preset: str = "paper",
    k: int = 2,
    dt: float = UNSET,
    weights: "str | Sequence[float]" = UNSET,
    solver: str = UNSET,
    dtype: str = UNSET,
    turn: str = UNSET,
    deviation: str = UNSET,
    guard: str | None = UNSET,
    limits: str = UNSET,
    dry_run: bool = False,
    warmup: bool = True,
) -> EcoDriver:
    """An ``EcoDriver`` around the policy `policy` names: what ``carla-driver-interface serve
    --policy eco_jax.serve.driver:from_spec`` builds, each argument a ``--policy-arg KEY=VALUE``
    (VALUE read as JSON when it parses: ``k=3``, ``dry_run=true``, ``guard=null``).

    Args:
        policy: the inner policy, as ``carla-driver-interface serve --policy`` takes it: a name
            of its registry (``route_follower``) or ``package.module:Class`` (or a factory).
        policy_args: keyword arguments for the inner policy (a JSON object).
        cruise_speed_mps: the CLI's ``--cruise-speed``, handed to the inner policy (m/s).
        preset: the ECO options to start from, a name of ``config.PRESETS`` ("paper",
            "scaled", "adaptive"); the arguments below override its fields.
        k: history poses K at the ECO period.
        dt: the ECO period, seconds (plans are resampled to it).
        weights: ECO weights, ``"w_s,w_c,w_d"`` or three numbers.
        solver: "lm" or "lbfgs".
        dtype: "float64" or "float32".
        turn: the turn-penalty variant ("paper", "scaled", "none").
        deviation: "fixed" or "adaptive".
        guard: None or "deficit".
        limits: the guard's limits preset ("paper", "hugsim", "navsim").
        dry_run: hand every plan on unrefined (A/B runs).
        warmup: compile the refine path before serving (``serve.alpasim.warm_up``), so no
            runtime deadline pays for it; it also freezes the heap out of the collector's
            reach, as the proxy's process does.

    Returns:
        The driver, ready to serve.

    Raises:
        ValueError: an option out of its choices, or a policy that cannot be built (the CLI
            reports it as a usage error).
    """
    if policy is None:
        raise ValueError(
            "eco_jax.serve.driver:from_spec needs the inner policy: "
            "--policy-arg policy=package.module:Class"
        )
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {preset!r}")
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    if policy_args is not None and not isinstance(policy_args, dict):
        raise ValueError(f"policy_args must be a JSON object, got {policy_args!r}")
    args = dict(policy_args or {})
    if cruise_speed_mps is not None:
        args["cruise_speed_mps"] = cruise_speed_mps
    refine = merged(
        PRESETS[preset], dt=dt, weights=UNSET if weights is UNSET else _weights(weights),
        solver=solver, dtype=dtype, turn=turn, deviation=deviation, guard=guard, limits=limits,
    )  # fmt: skip
    config = ProxyConfig(k=k, refine=refine, dry_run=bool(dry_run))
    driver = EcoDriver(load_policy(policy, **args), config)
    if warmup and not config.dry_run:
        logger.info("eco-jax driver: compiled the refine path in %.1f s", warm_up(config))
    logger.info(
        "eco-jax driver: %s around %r: K=%d, dt=%s s, weights %s, turn %s, guard %s",
        "dry run" if config.dry_run else "refining", policy, k, refine.dt,
        tuple(float(w) for w in refine.weights), refine.turn, refine.guard,
    )  # fmt: skip
    return driver


__all__ = ["EcoDriver", "from_spec"]
