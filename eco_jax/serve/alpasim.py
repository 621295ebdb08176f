"""AlpaSim egodriver middleware: ECO between the runtime and a driver, on the driver's own wire.

Wire (alpasim's ``egodriver.EgodriverService``, vendored unchanged by carla-driver-interface;
its names and field numbers are checked against alpasim's proto in tests/test_serve_alpasim.py)

    runtime -> proxy -> driver    every RPC of every service, known or not, as raw bytes: the
                                  payload, the invocation metadata (less ``user-agent``, which
                                  the proxy's channel sets), the deadline (the time remaining),
                                  the driver's initial and trailing metadata, status code and
                                  details; unknown methods travel as streams, so any cardinality
                                  passes (a unary call is a stream of one message on the wire)
    start_session, answered OK    a session state for its ``session_uuid`` (an ``AlpasimAdapter``)
    submit_egomotion_observation, answered OK
                                  each pose (local -> rig_est, t in microseconds) into that
                                  adapter in time order; a pose not after the last one is skipped
                                  (the runtime resends the step boundary), a non-finite one too
    drive, answered OK            ``trajectory`` and every ``debug_info.sampled_trajectories``
                                  refined at ``time_now_us`` (below); the rest as the driver sent
    close_session                 the session state freed, whatever the driver answered

One trajectory P(t_m), refined at now (``adapters.alpasim``: ECO grid tau_i = now + i dt,
i = 1 .. N, N = floor((t_last - now) / dt), history from the executed egomotion masked at the
episode start, endpoint pinned, the correction mapped back onto the driver's own t_m):

    t_m <= now                    the driver's pose (the adapter's pose at now is inserted when
                                  the driver has none there)
    now < t_m < tau_N             the refined pose: yaw-only quaternion, z as the driver's
    t_m >= tau_N                  the driver's pose: the correction is 0 there (pinned end), so the
                                  endpoint is the driver's, bit for bit

Pass-through, the driver's bytes unchanged: ``dry_run``; a session the proxy did not see start;
an empty or one-pose trajectory, non-finite values, timestamps not increasing, now outside the
egomotion, N < 3, a plan ECO leaves within 1 um of the driver's (a reverted solve, the guard), or
any exception inside ECO. Each reason is logged once per session; the proxy never turns a good
upstream answer into an error, and an upstream error reaches the runtime as the driver sent it.

Threads: gRPC runs handlers on a pool. The session table sits behind one lock; each session's
state (its adapter, its logged reasons) behind that session's one lock, so sessions refine in
parallel and one session's calls are serialised.
"""

import contextlib
import dataclasses
import gc
import logging
import signal
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent import futures

import numpy as np

try:
    import grpc
    from carla_driver_interface.protocol import channel_options, common_pb2, egodriver_pb2
except ImportError as e:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        f"eco_jax.serve.alpasim needs the alpasim extra: pip install -e '.[alpasim]' ({e})"
    ) from e

from ..adapters.alpasim import US, AlpasimAdapter, Trajectory
from ..config import DEFAULT, RefineConfig

logger = logging.getLogger(__name__)

SERVICE = "egodriver.EgodriverService"
START = f"/{SERVICE}/start_session"
CLOSE = f"/{SERVICE}/close_session"
EGOMOTION = f"/{SERVICE}/submit_egomotion_observation"
DRIVE = f"/{SERVICE}/drive"
UNCHANGED = 1e-6  # m: a refined plan closer than this to the driver's is sent as the driver's
_NO_DEADLINE = 1e8  # s: grpc reports ~9e18 s remaining for a call without a deadline
_DROPPED_METADATA = frozenset({"user-agent"})  # set by the proxy's own channel


@dataclasses.dataclass(frozen=True)
class ProxyConfig:
    """What the proxy does with the driver's plans (static: one value per server).

    Attributes:
        k: history poses K at the ECO period.
        refine: the ECO options (``RefineConfig``); its ``dt`` is the ECO period (plans are
            resampled to it); float64 or float32.
        dry_run: forward everything unrefined (A/B runs); sessions are not even tracked.
    """

    k: int = 2
    refine: RefineConfig = DEFAULT
    dry_run: bool = False

    def adapter(self) -> AlpasimAdapter:
        """A fresh adapter for one session."""
        return AlpasimAdapter(k=self.k, config=self.refine)


class Session:
    """One rollout's state (the proxy's and ``serve.driver.EcoDriver``'s); every field behind
    ``lock``."""

    def __init__(self, adapter: AlpasimAdapter):
        self.lock = threading.Lock()
        self.adapter = adapter
        self.last_us: int | None = None  # the newest egomotion time submitted
        self.reasons: set[str] = set()

    def note(self, log: logging.Logger, who: str, uuid: str, reason: str, sample=None, error=None):
        """Log a pass-through reason the first time this session meets it (``lock`` held).

        Args:
            log: the server's logger.
            who: the server's name in the line ("proxy", "driver").
            uuid: the session's uuid.
            reason: why the trajectory went unrefined.
            sample: None for the main trajectory, i >= 1 for sampled trajectory i - 1.
            error: the exception behind it, if any (shown unless it is a ``PassThrough``).
        """
        if reason in self.reasons:
            return
        self.reasons.add(reason)
        which = "trajectory" if sample is None else f"sampled trajectory {sample - 1}"
        detail = "" if error is None or isinstance(error, PassThrough) else f" ({error})"
        log.info(
            "eco-jax %s: session %s: %s sent unrefined: %s%s (logged once per session)",
            who, uuid, which, reason, detail,
        )  # fmt: skip


class PassThrough(Exception):
    """ECO cannot refine this trajectory; the message is the reason (logged once per session;
    the proxy and ``serve.driver.EcoDriver`` raise it)."""


def _unary_methods() -> frozenset[str]:
    service = egodriver_pb2.DESCRIPTOR.services_by_name[SERVICE.split(".")[-1]]
    return frozenset(
        f"/{SERVICE}/{m.name}"
        for m in service.methods
        if not (m.client_streaming or m.server_streaming)
    )


def _metadata(context: grpc.ServicerContext) -> tuple:
    return tuple(
        (m.key, m.value) for m in context.invocation_metadata() if m.key not in _DROPPED_METADATA
    )


def _timeout(context: grpc.ServicerContext) -> float | None:
    remaining = context.time_remaining()
    return None if remaining is None or remaining > _NO_DEADLINE else max(remaining, 0.0)


def _relay_error(error: grpc.RpcError, context: grpc.ServicerContext, initial_sent: bool):
    """Answer the runtime with the driver's failure: metadata, code and details (raises)."""
    if not initial_sent:
        with contextlib.suppress(Exception):
            context.send_initial_metadata(error.initial_metadata() or ())
    with contextlib.suppress(Exception):
        context.set_trailing_metadata(error.trailing_metadata() or ())
    context.abort(error.code(), error.details() or "")


def _arrays(traj: common_pb2.Trajectory) -> Trajectory:
    poses = traj.poses
    return Trajectory(
        timestamps_us=np.fromiter((p.timestamp_us for p in poses), np.int64, len(poses)),
        positions=np.array([(p.pose.vec.x, p.pose.vec.y, p.pose.vec.z) for p in poses], float),
        quaternions=np.array(
            [(p.pose.quat.w, p.pose.quat.x, p.pose.quat.y, p.pose.quat.z) for p in poses], float
        ),
    )


def _refined_trajectory(
    adapter: AlpasimAdapter, traj: common_pb2.Trajectory, now_us: int
) -> common_pb2.Trajectory:
    """The driver's trajectory with its poses in (now, tau_N) refined (module Notation).

    Raises:
        PassThrough: ECO cannot refine it, or leaves it as it is.
    """
    if len(traj.poses) < 2:
        raise PassThrough("fewer than 2 poses")
    plan = _arrays(traj)
    if not (np.isfinite(plan.positions).all() and np.isfinite(plan.quaternions).all()):
        raise PassThrough("non-finite pose")
    ts = plan.timestamps_us
    if np.any(np.diff(ts) <= 0):
        raise PassThrough("timestamps not increasing")
    n = adapter.waypoints(ts[-1], now_us)
    if n < 3:
        raise PassThrough(f"fewer than 3 ECO waypoints of {adapter.dt} s before the last pose")
    out = adapter.refine(plan, now_us)  # (now, then every t_m > now)
    end_us = now_us + round(n * adapter.dt / US)
    inner = (ts > now_us) & (ts < end_us)
    inner_out = (out.timestamps_us > now_us) & (out.timestamps_us < end_us)
    moved = np.abs(out.positions[inner_out, :2] - plan.positions[inner, :2])
    if moved.size == 0 or not np.isfinite(moved).all() or moved.max() <= UNCHANGED:
        raise PassThrough("ECO left the plan unchanged")
    result = common_pb2.Trajectory()
    result.poses.extend(p for p in traj.poses if p.timestamp_us <= now_us)
    if not np.any(ts == now_us):
        _add_pose(result.poses, now_us, out.positions[0], out.quaternions[0])
    for j in np.flatnonzero(inner_out):
        _add_pose(result.poses, int(out.timestamps_us[j]), out.positions[j], out.quaternions[j])
    result.poses.extend(p for p in traj.poses if p.timestamp_us >= end_us)
    return result


def _add_pose(poses, t_us: int, p: np.ndarray, q: np.ndarray) -> None:
    """Append a pose to a repeated ``PoseAtTime`` field, written in place.

    In place, not from ``common_pb2.Pose(vec=Vec3(...), ...)``: every message built on its own
    gets its own upb arena, and protobuf's Python runtime calls ``malloc_trim(0)`` once every
    10,000 arena frees, a pause inside whichever ``drive`` call made the 10,000th free; in place,
    the whole refined trajectory takes one arena. ``bench/serve_latency.py`` measures the tail
    (bench/results/2026-12-22-docstring-history.md).
    """
    m = poses.add(timestamp_us=t_us)
    vec, quat = m.pose.vec, m.pose.quat
    vec.x, vec.y, vec.z = float(p[0]), float(p[1]), float(p[2])
    quat.w, quat.x, quat.y, quat.z = float(q[0]), float(q[1]), float(q[2]), float(q[3])


class EgodriverProxy(grpc.GenericRpcHandler):
    """The egodriver middleware as a gRPC handler (module docstring): add it to a server.

    Args:
        upstream: the driver, ``host:port`` or an open ``grpc.Channel`` (not closed by ``close``).
        config: what to do with the plans.
    """

    def __init__(self, upstream: "str | grpc.Channel", config: ProxyConfig = ProxyConfig()):
        self.config = config
        self._owns_channel = isinstance(upstream, str)
        self._channel = (
            grpc.insecure_channel(upstream, options=channel_options())
            if self._owns_channel
            else upstream
        )
        self._lock = threading.Lock()  # the session table and the counters
        self._sessions: dict[str, Session] = {}
        self._counts: Counter = Counter()
        self._unary_methods = _unary_methods()
        self._hooks = {START: self._on_start, EGOMOTION: self._on_egomotion, DRIVE: self._on_drive}
        self._callables: dict[str, object] = {}
        self._handlers: dict[str, grpc.RpcMethodHandler] = {}

    # -- grpc.GenericRpcHandler --------------------------------------------------------------

    def service(self, handler_call_details) -> grpc.RpcMethodHandler:
        method = handler_call_details.method
        handler = self._handlers.get(method)
        if handler is None:  # raw bytes both ways: no (de)serializer
            if method in self._unary_methods:
                handler = grpc.unary_unary_rpc_method_handler(
                    lambda request, context: self._unary(method, request, context)
                )
            else:
                handler = grpc.stream_stream_rpc_method_handler(
                    lambda requests, context: self._stream(method, requests, context)
                )
            self._handlers[method] = handler
        return handler

    # -- public ------------------------------------------------------------------------------

    def close(self) -> None:
        """Close the upstream channel if the proxy opened it; forget every session."""
        with self._lock:
            self._sessions.clear()
        if self._owns_channel:
            self._channel.close()

    def stats(self) -> dict:
        """Counters: sessions open, trajectories refined, passed through (by reason)."""
        with self._lock:
            counts = dict(self._counts)
            counts["sessions"] = len(self._sessions)
        return counts

    # -- forwarding ----------------------------------------------------------------------------

    def _unary_callable(self, method: str):
        fn = self._callables.get(method)
        if fn is None:  # raw bytes both ways: no (de)serializer
            fn = self._callables[method] = self._channel.unary_unary(method)
        return fn

    def _unary(self, method: str, request: bytes, context: grpc.ServicerContext) -> bytes:
        call = self._unary_callable(method).future(
            request, metadata=_metadata(context), timeout=_timeout(context)
        )
        context.add_callback(call.cancel)
        try:
            response = call.result()
        except grpc.RpcError as error:
            if method == CLOSE:
                self._on_close(request)
            _relay_error(error, context, initial_sent=False)
        context.send_initial_metadata(call.initial_metadata() or ())
        context.set_trailing_metadata(call.trailing_metadata() or ())
        if method == CLOSE:
            self._on_close(request)
        elif not self.config.dry_run and method in self._hooks:
            try:
                response = self._hooks[method](request, response)
            except Exception:  # never raise into the simulator
                logger.exception(
                    "eco-jax proxy: %s hook failed; the driver's answer is sent", method
                )
        return response

    def _stream(self, method: str, requests: Iterator[bytes], context: grpc.ServicerContext):
        call = self._channel.stream_stream(method)(
            requests, metadata=_metadata(context), timeout=_timeout(context)
        )
        context.add_callback(call.cancel)
        initial_sent = False
        try:
            context.send_initial_metadata(call.initial_metadata() or ())
            initial_sent = True
            yield from call
        except grpc.RpcError as error:
            _relay_error(error, context, initial_sent)
        context.set_trailing_metadata(call.trailing_metadata() or ())

    # -- session hooks (after the driver answered OK) -------------------------------------------

    def _session(self, uuid: str) -> "Session | None":
        with self._lock:
            return self._sessions.get(uuid)

    def _on_start(self, request: bytes, response: bytes) -> bytes:
        uuid = egodriver_pb2.DriveSessionRequest.FromString(request).session_uuid
        with self._lock:
            self._sessions[uuid] = Session(self.config.adapter())
        return response

    def _on_close(self, request: bytes) -> None:
        try:
            uuid = egodriver_pb2.DriveSessionCloseRequest.FromString(request).session_uuid
        except Exception:  # a payload the driver accepted but we cannot parse: nothing to free
            return
        with self._lock:
            self._sessions.pop(uuid, None)

    def _on_egomotion(self, request: bytes, response: bytes) -> bytes:
        msg = egodriver_pb2.RolloutEgoTrajectory.FromString(request)
        session = self._session(msg.session_uuid)
        if session is None:
            return response
        with session.lock:
            for p in msg.trajectory.poses:
                t = int(p.timestamp_us)
                if session.last_us is not None and t <= session.last_us:
                    continue  # the runtime resends the previous step boundary
                pos = (p.pose.vec.x, p.pose.vec.y, p.pose.vec.z)
                quat = (p.pose.quat.w, p.pose.quat.x, p.pose.quat.y, p.pose.quat.z)
                if not np.isfinite(pos + quat).all():
                    session.note(
                        logger, "proxy", msg.session_uuid, "non-finite egomotion pose skipped"
                    )
                    continue
                session.adapter.submit_egomotion(t, pos, quat)
                session.last_us = t
        return response

    def _on_drive(self, request: bytes, response: bytes) -> bytes:
        req = egodriver_pb2.DriveRequest.FromString(request)
        session = self._session(req.session_uuid)
        if session is None:
            self._count("passed: session not started through the proxy")
            return response
        answer = egodriver_pb2.DriveResponse.FromString(response)
        changed = False
        with session.lock:
            trajectories = [answer.trajectory, *answer.debug_info.sampled_trajectories]
            for i, traj in enumerate(trajectories):
                try:
                    new = _refined_trajectory(session.adapter, traj, int(req.time_now_us))
                except Exception as e:  # PassThrough or a failure inside ECO
                    reason = str(e) if isinstance(e, PassThrough) else type(e).__name__
                    self._count(f"passed: {reason}")
                    session.note(
                        logger, "proxy", req.session_uuid, reason, None if i == 0 else i, e
                    )
                    continue
                traj.CopyFrom(new)
                changed = True
                self._count("refined")
        return answer.SerializeToString() if changed else response

    def _count(self, key: str) -> None:
        with self._lock:
            self._counts[key] += 1


def build_server(
    proxy: EgodriverProxy, *, port: int = 0, host: str = "127.0.0.1", max_workers: int = 32
) -> tuple[grpc.Server, int]:
    """A server (not started) around `proxy`; returns it and the bound port (`port` 0: free)."""
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=max_workers),
        handlers=[proxy],
        options=channel_options(),
    )
    bound = server.add_insecure_port(f"{host}:{port}")
    if bound == 0:
        raise RuntimeError(f"failed to bind {host}:{port}")
    return server, bound


@contextlib.contextmanager
def serving(
    upstream: "str | grpc.Channel",
    *,
    config: ProxyConfig = ProxyConfig(),
    port: int = 0,
    host: str = "127.0.0.1",
    max_workers: int = 32,
) -> Iterator[tuple[EgodriverProxy, int]]:
    """Run the proxy for the duration of the block; yields it and its port."""
    proxy = EgodriverProxy(upstream, config)
    server, bound = build_server(proxy, port=port, host=host, max_workers=max_workers)
    server.start()
    try:
        yield proxy, bound
    finally:
        server.stop(grace=1.0).wait()
        proxy.close()


def warm_up(config: ProxyConfig, horizons_s: tuple[float, ...] = (3.0, 6.4)) -> float:
    """Compile what a first ``drive`` would (history buffers of 8 to 64 poses, the ECO grid of
    each horizon) on a synthetic straight drive, so no runtime deadline pays for it.

    Then it moves every object alive (jax, grpc, the compiled programs) out of the garbage
    collector's reach (``gc.freeze``): a full collection, which the per-call protobuf objects
    trigger now and then, would scan them all, a pause inside whichever ``drive`` call it hit
    (bench/results/2026-12-15-docstring-history.md).

    Returns:
        Seconds spent.
    """
    t0 = time.perf_counter()
    ad = config.adapter()
    step_us = 100_000  # egomotion at 10 Hz, as AlpaSim's default control step
    for j in range(70):  # 7 s: the buffer passes every padded size up to 64
        x = 5.0 * j * step_us * US
        ad.submit_egomotion(j * step_us, (x, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
        if j in (1, 7, 15, 31, 69):
            now = j * step_us
            for horizon in horizons_s:
                rel = np.arange(0, round(horizon / 0.1) + 1) * step_us
                pos = np.stack([x + 5.0 * rel * US, 0.2 * np.sin(rel * US), 0 * rel], -1)
                quat = np.tile([1.0, 0.0, 0.0, 0.0], (len(rel), 1))
                ad.refine(Trajectory(now + rel, pos, quat), now)
    gc.collect()
    gc.freeze()
    return time.perf_counter() - t0


def run(
    upstream: str,
    *,
    port: int,
    host: str = "0.0.0.0",
    config: ProxyConfig = ProxyConfig(),
    max_workers: int = 32,
    ready=None,
) -> None:
    """Serve until SIGTERM or SIGINT (Ctrl-C): the CLI's ``eco-jax serve alpasim``.

    Args:
        upstream: the driver, ``host:port``.
        port: port the runtime connects to.
        host: address to listen on.
        config: what to do with the plans.
        max_workers: gRPC handler threads.
        ready: called with the bound port once the server listens.
    """
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):  # SIGINT too: a background job ignores it
            signal.signal(sig, lambda signum, frame: stop.set())
    with serving(upstream, config=config, port=port, host=host, max_workers=max_workers) as (
        proxy,
        bound,
    ):
        if ready is not None:
            ready(bound)
        try:
            stop.wait()
        except KeyboardInterrupt:  # SIGINT before the handler was installed
            pass
        logger.info("eco-jax proxy: shutting down; %s", proxy.stats())


__all__ = ["EgodriverProxy", "ProxyConfig", "build_server", "run", "serving", "warm_up"]
