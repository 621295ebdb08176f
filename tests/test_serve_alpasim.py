"""The AlpaSim egodriver middleware (serve/alpasim.py) over real gRPC on 127.0.0.1.

The runtime is carla-driver-interface's ``testing.FakeLoop`` (or raw stubs), the driver a
``BaseDriver`` written here (the lane centre plus seeded, temporally correlated noise), served by
the package's ``server.serving`` in alpasim mode; the proxy sits in the middle. Every server
binds port 0 (a free port) and is stopped by the test that started it.
"""

import contextlib
import threading
import time
from concurrent import futures

import numpy as np
import pytest

grpc = pytest.importorskip("grpc")
pytest.importorskip("carla_driver_interface")

from carla_driver_interface.contract import CONTRACT_REVISION, negotiate  # noqa: E402
from carla_driver_interface.driver import BaseDriver, DriveResult  # noqa: E402
from carla_driver_interface.geometry import Pose  # noqa: E402
from carla_driver_interface.geometry import Trajectory as RigTrajectory  # noqa: E402
from carla_driver_interface.protocol import (  # noqa: E402
    EgodriverServiceStub,
    channel_options,
    common_pb2,
    egodriver_pb2,
)
from carla_driver_interface.server import serving as driver_serving  # noqa: E402
from carla_driver_interface.testing import FakeCamera, FakeLoop  # noqa: E402

import eco_jax as eco  # noqa: E402
from eco_jax.adapters.alpasim import AlpasimAdapter, Trajectory, yaw_from_quaternion  # noqa: E402
from eco_jax.metrics import deficit  # noqa: E402
from eco_jax.serve import alpasim as alpasim_serve  # noqa: E402
from eco_jax.serve.alpasim import DRIVE, ProxyConfig, serving  # noqa: E402

STEP_US = 100_000  # FakeLoop's 0.1 s step
STEPS = 16  # drive calls per FakeLoop session (1.6 s: the history is full from 1 s on)
CAMERA = FakeCamera(width=32, height=18)  # rendering a full-size frame per step costs ~10 ms
FAIL_SEED, SLOW_SEED = 666, 777  # sessions on which the test driver raises / stalls

# ---------------------------------------------------------------- the driver


class LaneNoise(BaseDriver):
    """The lane centre (y = 0 of FakeLoop's road) at 8 m/s, plus AR(1) noise growing with the
    horizon; 0.1 s poses to 3 s, one sampled alternative. Seeded by (session seed, drive count)."""

    name = "lane_noise"
    SPEED, SIGMA, RHO, HORIZON = 8.0, 0.3, 0.7, 30  # m/s, m, per step, steps of 0.1 s

    def _plan(self, pose: Pose, rng, now_us: int) -> RigTrajectory:
        t = 0.1 * np.arange(1, self.HORIZON + 1)
        w = rng.standard_normal((self.HORIZON, 2))
        e = np.zeros_like(w)
        for i in range(self.HORIZON):
            e[i] = (self.RHO * e[i - 1] if i else 0.0) + np.sqrt(1 - self.RHO**2) * w[i]
        e *= self.SIGMA * (t / t[-1])[:, None]
        x0, y0 = pose.position[:2]
        x, y = x0 + self.SPEED * t + e[:, 0], y0 * np.exp(-t / 1.5) + e[:, 1]
        yaw = np.arctan2(np.diff(np.r_[y0, y]), np.diff(np.r_[x0, x]))
        inv, plan = pose.inverse(), RigTrajectory.empty()
        for i in range(self.HORIZON):
            plan.append(now_us + (i + 1) * STEP_US, inv @ Pose.from_xyz_yaw(x[i], y[i], 0, yaw[i]))
        return plan

    def drive(self, ctx):
        s = ctx.session
        if s.seed == FAIL_SEED:
            raise RuntimeError("the policy crashed")
        if s.seed == SLOW_SEED:
            time.sleep(1.0)
        pose = s.latest_pose() or Pose.identity()
        rng = np.random.default_rng([s.seed, s.drive_count])
        main, alt = self._plan(pose, rng, ctx.time_now_us), self._plan(pose, rng, ctx.time_now_us)
        return DriveResult(trajectory_in_rig=main, sampled_trajectories_in_rig=[alt])


class Recorder(grpc.UnaryUnaryClientInterceptor):
    """Keeps every (method, request, response) a channel carries (thread-safe)."""

    def __init__(self):
        self.calls, self._lock = [], threading.Lock()

    def intercept_unary_unary(self, continuation, details, request):
        out = continuation(details, request)
        if out.exception() is None:
            with self._lock:
                self.calls.append((details.method, request, out.result()))
        return out

    def drives(self):
        """[(DriveRequest, DriveResponse, raw response or None)] in call order."""
        out = []
        for method, req, resp in self.calls:
            if method == DRIVE:
                raw = resp if isinstance(resp, bytes) else None
                if isinstance(req, bytes):
                    req = egodriver_pb2.DriveRequest.FromString(req)
                if raw is not None:
                    resp = egodriver_pb2.DriveResponse.FromString(raw)
                out.append((req, resp, raw))
        return out


@pytest.fixture(scope="module")
def driver():
    """The test driver on a free port; yields its port."""
    with driver_serving(LaneNoise(), port=0, host="127.0.0.1", mode="alpasim") as port:
        yield port


def _channel(port: int, recorder: Recorder | None = None):
    ch = grpc.insecure_channel(f"127.0.0.1:{port}", options=channel_options())
    return grpc.intercept_channel(ch, recorder) if recorder is not None else ch


@pytest.fixture
def proxied(driver):
    """A proxy in front of the driver; yields a function config -> (proxy, port, upstream rec)."""
    with contextlib.ExitStack() as stack:

        def make(config=ProxyConfig()):
            rec = Recorder()
            proxy, port = stack.enter_context(serving(_channel(driver, rec), config=config))
            return proxy, port, rec

        yield make


# ---------------------------------------------------------------- the wire contract

# NVlabs/alpasim src/grpc/alpasim_grpc/v0/egodriver.proto (read at commit 273b643), written out
# by hand: message full name -> {field: (number, message type full name or "")}.
ALPASIM_EGODRIVER = {
    "egodriver.Route": {"timestamp_us": (2, ""), "waypoints": (1, "common.Vec3")},
    "egodriver.GroundTruth": {"timestamp_us": (2, ""), "trajectory": (1, "common.Trajectory")},
    "egodriver.DriveSessionRequest": {
        "session_uuid": (1, ""),
        "random_seed": (2, ""),
        "debug_info": (4, "egodriver.DriveSessionRequest.DebugInfo"),
        "rollout_spec": (5, "egodriver.DriveSessionRequest.RolloutSpec"),
    },
    "egodriver.DriveSessionRequest.RolloutSpec": {
        "vehicle": (1, "egodriver.DriveSessionRequest.RolloutSpec.VehicleDefinition")
    },
    "egodriver.DriveSessionRequest.RolloutSpec.VehicleDefinition": {
        "available_cameras": (3, "nre.grpc.protos.sensorsim.AvailableCamerasReturn.AvailableCamera")
    },
    "egodriver.DriveSessionRequest.DebugInfo": {"scene_id": (1, "")},
    "egodriver.DriveSessionCloseRequest": {"session_uuid": (1, "")},
    "egodriver.RolloutCameraImage": {
        "session_uuid": (1, ""),
        "camera_image": (3, "egodriver.RolloutCameraImage.CameraImage"),
    },
    "egodriver.RolloutCameraImage.CameraImage": {
        "frame_start_us": (2, ""),
        "frame_end_us": (3, ""),
        "image_bytes": (4, ""),
        "logical_id": (5, ""),
    },
    "egodriver.RolloutEgoTrajectory": {
        "session_uuid": (1, ""),
        "trajectory": (3, "common.Trajectory"),
        "dynamic_states": (5, "common.DynamicState"),
    },
    "egodriver.RouteRequest": {"session_uuid": (1, ""), "route": (3, "egodriver.Route")},
    "egodriver.GroundTruthRequest": {
        "session_uuid": (1, ""),
        "ground_truth": (2, "egodriver.GroundTruth"),
    },
    "egodriver.DriveRequest": {
        "session_uuid": (1, ""),
        "time_now_us": (3, ""),
        "time_query_us": (4, ""),
        "renderer_data": (5, ""),
    },
    "egodriver.DriveRequest.RolloutDriveRequest": {
        "time_now_us": (1, ""),
        "time_query_us": (2, ""),
    },
    "egodriver.DriveResponse": {
        "trajectory": (2, "common.Trajectory"),
        "debug_info": (3, "egodriver.DriveResponse.DebugInfo"),
    },
    "egodriver.DriveResponse.DebugInfo": {
        "unstructured_debug_info": (1, ""),
        "sampled_trajectories": (2, "common.Trajectory"),
    },
}
# rpc name -> (request, response) full names, in the proto's order
ALPASIM_RPCS = {
    "start_session": ("egodriver.DriveSessionRequest", "common.SessionRequestStatus"),
    "close_session": ("egodriver.DriveSessionCloseRequest", "common.Empty"),
    "submit_image_observation": ("egodriver.RolloutCameraImage", "common.Empty"),
    "submit_egomotion_observation": ("egodriver.RolloutEgoTrajectory", "common.Empty"),
    "submit_route": ("egodriver.RouteRequest", "common.Empty"),
    "submit_recording_ground_truth": ("egodriver.GroundTruthRequest", "common.Empty"),
    "drive": ("egodriver.DriveRequest", "egodriver.DriveResponse"),
    "get_version": ("common.Empty", "common.VersionId"),
    "shut_down": ("common.Empty", "common.Empty"),
}
# what the package vendors beyond that revision: a later alpasim field (the runtime ignores it
# when absent) and the missing shut_down, which the proxy forwards as an unknown method
PACKAGE_ONLY_FIELDS = {"egodriver.DriveResponse": {"terminate_session": 4}}
PACKAGE_MISSING_RPCS = {"shut_down"}


def _messages(desc):
    yield desc
    for nested in desc.nested_types:
        yield from _messages(nested)


def test_package_contract_matches_alpasim_egodriver_proto():
    fd = egodriver_pb2.DESCRIPTOR
    assert fd.package == "egodriver" and fd.name == "alpasim_grpc/v0/egodriver.proto"
    got = {m.full_name: m for top in fd.message_types_by_name.values() for m in _messages(top)}
    assert set(got) == set(ALPASIM_EGODRIVER)
    for name, fields in ALPASIM_EGODRIVER.items():
        have = {
            f.name: (f.number, f.message_type.full_name if f.message_type else "")
            for f in got[name].fields
        }
        extra = {f: have.pop(f)[0] for f in list(have) if f not in fields}
        assert have == fields, name
        assert extra == PACKAGE_ONLY_FIELDS.get(name, {}), name
    service = fd.services_by_name["EgodriverService"]
    assert service.full_name == "egodriver.EgodriverService"
    rpcs = {m.name: (m.input_type.full_name, m.output_type.full_name) for m in service.methods}
    assert set(ALPASIM_RPCS) - set(rpcs) == PACKAGE_MISSING_RPCS
    assert rpcs == {k: v for k, v in ALPASIM_RPCS.items() if k not in PACKAGE_MISSING_RPCS}
    assert not any(m.client_streaming or m.server_streaming for m in service.methods)
    # the common messages the proxy reads and writes, pinned as the package has them (alpasim's
    # common.proto was not in the index this test was written from; egodriver's references to
    # common.* above are checked by full name)
    numbers = lambda m: {f.name: f.number for f in m.DESCRIPTOR.fields}  # noqa: E731
    assert numbers(common_pb2.Trajectory) == {"poses": 1}
    assert numbers(common_pb2.PoseAtTime) == {"pose": 1, "timestamp_us": 2}
    assert numbers(common_pb2.Pose) == {"vec": 1, "quat": 2}
    assert numbers(common_pb2.Quat) == {"w": 1, "x": 2, "y": 3, "z": 4}
    assert numbers(common_pb2.Vec3) == {"x": 1, "y": 2, "z": 3}


# ---------------------------------------------------------------- generic forwarding


class Echo(grpc.GenericRpcHandler):
    """An upstream with methods the proxy does not know: echo.Echo/{unary,stream,fail}.

    unary answers the request plus what it saw (metadata, time remaining) in trailing metadata;
    stream answers each request twice; fail aborts with the code named in the request."""

    def service(self, details):
        name = details.method.rsplit("/", 1)[-1]
        if details.method.startswith("/echo.Echo/") and name == "unary":
            return grpc.unary_unary_rpc_method_handler(self._unary)
        if details.method.startswith("/echo.Echo/") and name == "stream":
            return grpc.stream_stream_rpc_method_handler(self._stream)
        if details.method.startswith("/echo.Echo/") and name == "fail":
            return grpc.unary_unary_rpc_method_handler(self._fail)
        return None

    def _unary(self, request, context):
        seen = {m.key: m.value for m in context.invocation_metadata()}
        context.send_initial_metadata((("up-initial", "hello"),))
        context.set_trailing_metadata(
            (
                ("up-key", seen.get("my-key", "")),
                ("up-remaining", f"{context.time_remaining():.3f}"),
                ("up-bin", seen.get("my-bin", b"")),
            )
        )
        return b"echo:" + request

    def _stream(self, requests, context):
        for r in requests:
            yield r
            yield r[::-1]

    def _fail(self, request, context):
        context.set_trailing_metadata((("why", "asked"),))
        context.abort(getattr(grpc.StatusCode, request.decode()), f"failed as asked: {request}")


# allowance per hop for gRPC rounding a timeout up: gRPC core encodes a 1-10 s timeout in units of
# 10 ms, rounded up (Timeout::FromMillis, DivideRoundingUp(millis, 10)), after the deadline's own
# rounding to whole milliseconds
GRPC_TIMEOUT_ROUNDING_S = 0.011


@pytest.fixture(scope="module")
def echo_proxy():
    server = grpc.server(futures.ThreadPoolExecutor(4), handlers=[Echo()])
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with serving(f"127.0.0.1:{port}") as (_, proxy_port):
            yield grpc.insecure_channel(f"127.0.0.1:{proxy_port}")
    finally:
        server.stop(0)


def test_unknown_methods_forwarded_with_metadata_deadline_and_status(echo_proxy):
    unary = echo_proxy.unary_unary("/echo.Echo/unary")
    resp, call = unary.with_call(
        b"ping", metadata=(("my-key", "v1"), ("my-bin", b"\x00\xff")), timeout=5.0
    )
    assert resp == b"echo:ping"
    assert dict(call.initial_metadata())["up-initial"] == "hello"
    trailing = dict(call.trailing_metadata())
    assert trailing["up-key"] == "v1" and trailing["up-bin"] == b"\x00\xff"
    # the deadline travelled upstream. gRPC rounds the timeout up on each of the two hops
    # (GRPC_TIMEOUT_ROUNDING_S), so the driver can see a little more than the 5 s: 5.001 s and
    # 5.009 s in fresh-venv runs of the suite; without the deadline it would see ~9e18 s
    assert 3.0 < float(trailing["up-remaining"]) <= 5.0 + 2 * GRPC_TIMEOUT_ROUNDING_S
    stream = echo_proxy.stream_stream("/echo.Echo/stream")
    assert list(stream(iter([b"ab", b"cd"]), timeout=5.0)) == [b"ab", b"ba", b"cd", b"dc"]
    fail = echo_proxy.unary_unary("/echo.Echo/fail")
    for code in ("FAILED_PRECONDITION", "RESOURCE_EXHAUSTED", "UNAVAILABLE"):
        with pytest.raises(grpc.RpcError) as err:
            fail(code.encode(), timeout=5.0)
        assert err.value.code() == getattr(grpc.StatusCode, code)
        assert err.value.details() == f"failed as asked: {code.encode()}"
        assert dict(err.value.trailing_metadata())["why"] == "asked"
    for method in ("/echo.Echo/missing", "/nowhere.Service/call"):  # as the upstream answers
        with pytest.raises(grpc.RpcError) as err:
            echo_proxy.unary_unary(method)(b"", timeout=5.0)
        assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED


def test_egodriver_rpcs_the_driver_lacks_and_version_metadata(proxied):
    _, port, _ = proxied()
    ch = _channel(port)
    # alpasim's shut_down: the package's driver does not implement it, the proxy says so as it does
    with pytest.raises(grpc.RpcError) as err:
        ch.unary_unary("/egodriver.EgodriverService/shut_down")(b"", timeout=5.0)
    assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED
    # get_version's initial metadata (the contract revision) reaches the runtime
    version, revision = negotiate(EgodriverServiceStub(ch), timeout=5.0)
    assert revision == CONTRACT_REVISION and version.version_id.startswith("lane_noise")


# ---------------------------------------------------------------- ECO through the proxy


def _numpy_trajectory(traj) -> Trajectory:
    ts = np.array([p.timestamp_us for p in traj.poses], np.int64)
    pos = np.array([(p.pose.vec.x, p.pose.vec.y, p.pose.vec.z) for p in traj.poses])
    quat = np.array(
        [(p.pose.quat.w, p.pose.quat.x, p.pose.quat.y, p.pose.quat.z) for p in traj.poses]
    )
    return Trajectory(ts, pos, quat)


def _grid(traj: Trajectory, now_us: int, origin: np.ndarray, n: int = 6, dt: float = 0.5):
    """The plan on the 0.5 s grid after now, in the ego frame of `origin` (numpy reference)."""
    rel = (traj.timestamps_us - now_us) * 1e-6
    yaw = np.unwrap(yaw_from_quaternion(traj.quaternions))
    g = dt * np.arange(1, n + 1)
    x, y = np.interp(g, rel, traj.positions[:, 0]), np.interp(g, rel, traj.positions[:, 1])
    th = np.interp(g, rel, yaw)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = x - origin[0], y - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, th - origin[2]], -1)


def _ego_log(result):
    t = np.array(result.ego.timestamps_us, np.int64)
    q = np.array([(p.position[0], p.position[1], p.yaw) for p in result.ego.poses])
    return t, q


def _history(t_us, q, now_us, k=2, dt=0.5):
    """(K, 3) executed poses at now - k dt .. now - dt in the ego frame at now, and the mask."""
    rel = (t_us - now_us) * 1e-6
    o = q[rel == 0][0]
    at = -dt * np.arange(k, 0, -1)
    mask = at >= rel[0] - 1e-9
    x, y = np.interp(at, rel, q[:, 0]), np.interp(at, rel, q[:, 1])
    th = np.interp(at, rel, np.unwrap(q[:, 2]))
    c, s = np.cos(o[2]), np.sin(o[2])
    h = np.stack([c * (x - o[0]) + s * (y - o[1]), -s * (x - o[0]) + c * (y - o[1]), th - o[2]], -1)
    return np.where(mask[:, None], h, 0.0), mask, o


def _replay(result, upstream, runtime):
    """Check one FakeLoop session against an offline adapter; return (deficit driver, proxy)."""
    t_us, q = _ego_log(result)
    offline = AlpasimAdapter()
    d_driver, d_proxy = [], []
    assert len(upstream) == len(runtime) == result.steps
    for j, ((req, drv, _), (_, got, _)) in enumerate(zip(upstream, runtime, strict=True)):
        now = int(req.time_now_us)
        assert now == t_us[j]
        offline.submit_egomotion(
            now, [q[j, 0], q[j, 1], 0.0], [np.cos(q[j, 2] / 2), 0, 0, np.sin(q[j, 2] / 2)]
        )
        hist, mask, origin = _history(t_us[: j + 1], q[: j + 1], now)
        mine_all = [drv.trajectory, *drv.debug_info.sampled_trajectories]
        theirs_all = [got.trajectory, *got.debug_info.sampled_trajectories]
        for a, b in zip(mine_all, theirs_all, strict=True):
            # the endpoint is the driver's, bit for bit; timestamps are the driver's own
            assert b.poses[-1] == a.poses[-1]
            assert [p.timestamp_us for p in b.poses] == [p.timestamp_us for p in a.poses]
            mine, theirs = _numpy_trajectory(a), _numpy_trajectory(b)
            # the refinement is the adapter's with this session's egomotion only
            want = offline.refine(mine, now)
            np.testing.assert_allclose(theirs.positions[1:-1], want.positions[1:-1], atol=1e-6)
            d_driver.append(float(deficit(_grid(mine, now, origin), hist, mask, 0.5)))
            d_proxy.append(float(deficit(_grid(theirs, now, origin), hist, mask, 0.5)))
    return np.mean(d_driver), np.mean(d_proxy)


@pytest.mark.slow
def test_fakeloop_through_the_proxy_two_concurrent_sessions(proxied):
    proxy, port, upstream = proxied()
    runtime = Recorder()
    results = {}

    def run(seed, offset):
        with FakeLoop(
            _channel(port, runtime),
            [CAMERA],
            initial_speed_mps=8.0,
            initial_lateral_offset_m=offset,
        ) as loop:
            results[seed] = loop.run(STEPS, seed=seed)

    threads = [threading.Thread(target=run, args=a) for a in ((1, 1.2), (2, -0.8))]
    [t.start() for t in threads]
    [t.join(120) for t in threads]
    assert sorted(results) == [1, 2] and all(r.steps == STEPS for r in results.values())
    stats = proxy.stats()
    assert stats["refined"] == 2 * STEPS * 2 and stats["sessions"] == 0  # closed sessions freed
    # split the recordings by session (each FakeLoop run is one session)
    by_session = {}
    for rec, key in ((upstream, 0), (runtime, 1)):
        for req, resp, raw in rec.drives():
            by_session.setdefault(req.session_uuid, ([], []))[key].append((req, resp, raw))
    assert len(by_session) == 2
    deficits = []
    for up, rt in by_session.values():
        # the session's FakeLoop run: the one whose start pose the driver's first plan leads with
        first = up[0][1].trajectory.poses[0].pose.vec.y
        result = min(results.values(), key=lambda r: abs(r.ego.poses[0].position[1] - first))
        deficits.append(_replay(result, up, rt))
    before, after = np.mean(deficits, axis=0)
    print(f"deficit through the proxy: driver {before:.3f} -> proxy {after:.3f}")
    assert before > 0.05 and after < 0.5 * before


def _start(stub, uuid, seed):
    stub.start_session(
        egodriver_pb2.DriveSessionRequest(session_uuid=uuid, random_seed=seed), timeout=30
    )


def _egomotion(stub, uuid, poses_us):
    msg = egodriver_pb2.RolloutEgoTrajectory(session_uuid=uuid)
    for t_us, pose in poses_us:
        msg.trajectory.poses.append(pose.to_proto_at_time(t_us))
    stub.submit_egomotion_observation(msg, timeout=30)


def _drive(stub, uuid, now_us):
    return stub.drive(
        egodriver_pb2.DriveRequest(
            session_uuid=uuid, time_now_us=now_us, time_query_us=now_us + STEP_US
        ),
        timeout=60,
    )


@pytest.mark.slow
def test_the_executed_past_changes_the_refinement(proxied):
    proxy, port, upstream = proxied()
    stub = EgodriverServiceStub(_channel(port))
    now = 15 * STEP_US
    t = np.arange(16) * 0.1
    pasts = {  # both end at (12, 0) heading 0 at now: straight at 8 m/s, or swerving in slowly
        "straight": [(12 - 8 * (1.5 - s), 0.0, 0.0) for s in t],
        "swerve": [(12 - 5 * (1.5 - s), 0.6 * (1.5 - s) ** 2, -1.2 * (1.5 - s) / 5) for s in t],
    }
    out = {}
    for name, past in pasts.items():
        _start(stub, name, seed=7)
        _egomotion(
            stub,
            name,
            [(round(s * 1e6), Pose.from_xyz_yaw(x, y, 0, th)) for s, (x, y, th) in zip(t, past)],
        )
        out[name] = _drive(stub, name, now)
    drv = [resp.trajectory for _, resp, _ in upstream.drives()]
    np.testing.assert_allclose(  # the same plan from the driver
        _numpy_trajectory(drv[0]).positions, _numpy_trajectory(drv[1]).positions, atol=1e-12
    )
    a, b = (_numpy_trajectory(out[k].trajectory) for k in pasts)
    assert np.abs(a.positions - b.positions).max() > 1e-2
    for name, past in pasts.items():  # each is the adapter's with its own past
        ad = AlpasimAdapter()
        for s, (x, y, th) in zip(t, past):
            ad.submit_egomotion(round(s * 1e6), [x, y, 0], [np.cos(th / 2), 0, 0, np.sin(th / 2)])
        want = ad.refine(_numpy_trajectory(drv[0]), now)
        got = _numpy_trajectory(out[name].trajectory)
        np.testing.assert_allclose(got.positions[1:-1], want.positions[1:-1], atol=1e-6)
    for name in pasts:
        stub.close_session(egodriver_pb2.DriveSessionCloseRequest(session_uuid=name), timeout=5)
    assert proxy.stats()["sessions"] == 0


def _raw(port, method):
    return _channel(port).unary_unary(f"/egodriver.EgodriverService/{method}")


def _session_bytes(uuid, seed):
    return egodriver_pb2.DriveSessionRequest(
        session_uuid=uuid, random_seed=seed
    ).SerializeToString()


def _ego_bytes(uuid, n=12):
    msg = egodriver_pb2.RolloutEgoTrajectory(session_uuid=uuid)
    for j in range(n):
        msg.trajectory.poses.append(
            Pose.from_xyz_yaw(0.8 * j, 0, 0, 0).to_proto_at_time(j * STEP_US)
        )
    return msg.SerializeToString()


def _drive_bytes(uuid, now_us):
    return egodriver_pb2.DriveRequest(session_uuid=uuid, time_now_us=now_us).SerializeToString()


def test_dry_run_and_unknown_sessions_return_the_driver_bytes(proxied, driver):
    for dry_run in (True, False):
        proxy, port, upstream = proxied(ProxyConfig(dry_run=dry_run))
        uuid = f"s-{dry_run}"
        if dry_run:  # started through the proxy, but --dry-run
            _raw(port, "start_session")(_session_bytes(uuid, 3), timeout=5)
        else:  # started at the driver directly: the proxy never saw it start
            _raw(driver, "start_session")(_session_bytes(uuid, 3), timeout=5)
        _raw(port, "submit_egomotion_observation")(_ego_bytes(uuid), timeout=5)
        got = _raw(port, "drive")(_drive_bytes(uuid, 11 * STEP_US), timeout=60)
        ((_, _, raw),) = upstream.drives()
        assert got == raw  # byte for byte
        assert proxy.stats().get("refined", 0) == 0
        _raw(port, "close_session")(
            egodriver_pb2.DriveSessionCloseRequest(session_uuid=uuid).SerializeToString(), timeout=5
        )


def test_upstream_errors_reach_the_runtime_with_their_code(proxied):
    proxy, port, _ = proxied()
    stub = EgodriverServiceStub(_channel(port))
    _start(stub, "boom", seed=FAIL_SEED)
    with pytest.raises(grpc.RpcError) as err:  # a second start: the driver's ALREADY_EXISTS
        _start(stub, "boom", seed=FAIL_SEED)
    assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS
    assert proxy.stats()["sessions"] == 1
    with pytest.raises(grpc.RpcError) as err:  # the policy raising: the servicer's UNKNOWN
        _drive(stub, "boom", 0)
    assert err.value.code() == grpc.StatusCode.UNKNOWN and "crashed" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:  # a session the driver does not know
        _drive(stub, "nobody", 0)
    assert err.value.code() == grpc.StatusCode.NOT_FOUND
    _start(stub, "slow", seed=SLOW_SEED)
    with pytest.raises(grpc.RpcError) as err:  # the runtime's deadline, enforced upstream too
        stub.drive(egodriver_pb2.DriveRequest(session_uuid="slow"), timeout=0.3)
    assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    for uuid in ("boom", "slow"):
        stub.close_session(egodriver_pb2.DriveSessionCloseRequest(session_uuid=uuid), timeout=5)
    assert proxy.stats()["sessions"] == 0


def test_unrefinable_answers_pass_through_unchanged(proxied, caplog):
    """A plan before the first egomotion (empty): the driver's bytes, the reason logged once."""
    proxy, port, upstream = proxied()
    uuid = "short"
    _raw(port, "start_session")(_session_bytes(uuid, 5), timeout=5)
    with caplog.at_level("INFO", logger="eco_jax.serve.alpasim"):
        for _ in range(2):
            got = _raw(port, "drive")(_drive_bytes(uuid, 0), timeout=60)
            assert got == upstream.drives()[-1][2]
    stats = proxy.stats()
    assert stats.get("refined", 0) == 0 and stats["passed: fewer than 2 poses"] == 2
    assert sum("fewer than 2 poses" in r.getMessage() for r in caplog.records) == 1
    _raw(port, "close_session")(
        egodriver_pb2.DriveSessionCloseRequest(session_uuid=uuid).SerializeToString(), timeout=5
    )


def _trajectory_proto(rel_s, xy, now_us):
    traj = common_pb2.Trajectory()
    for r, (x, y) in zip(rel_s, xy):
        traj.poses.append(Pose.from_xyz_yaw(x, y, 0, 0).to_proto_at_time(now_us + round(r * 1e6)))
    return traj


def test_trajectories_eco_cannot_refine_are_named():
    """Each reason the proxy passes a trajectory through (no refine runs, nothing compiles)."""
    ad = AlpasimAdapter()
    for j in range(11):
        ad.submit_egomotion(j * STEP_US, [0.8 * j, 0, 0], [1, 0, 0, 0])
    now = 10 * STEP_US
    rel = np.round(np.arange(0, 3.01, 0.1), 6)
    xy = np.stack([8 + 8 * rel, 0 * rel], -1)
    cases = {
        "non-finite pose": (rel, np.where(rel[:, None] == 1.0, np.nan, xy), now),
        "timestamps not increasing": (rel[::-1], xy, now),
        "fewer than 3 ECO waypoints": (rel[:12], xy[:12], now),
        "fewer than 2 poses": (rel[:1], xy[:1], now),
    }
    for reason, (r, p, t) in cases.items():
        with pytest.raises(alpasim_serve.PassThrough, match=reason):
            alpasim_serve._refined_trajectory(ad, _trajectory_proto(r, p, t), t)
    with pytest.raises(ValueError, match="outside the egomotion"):  # passed through, by type
        later = 30 * STEP_US
        alpasim_serve._refined_trajectory(ad, _trajectory_proto(rel, xy, later), later)


def test_refined_poses_are_written_in_place(x64, monkeypatch):
    """The refined trajectory is built without a standalone message per pose: each one is an
    upb arena, and protobuf's Python runtime calls malloc_trim(0) every 10,000 arena frees (5-60
    ms inside a drive call in a process with jax's heap; bench/RESULTS.md). The poses written in
    place are the adapter's refined poses."""
    ad = AlpasimAdapter()
    for j in range(11):
        ad.submit_egomotion(j * STEP_US, [0.8 * j, 0.02 * j * j, 0], [1, 0, 0, 0])
    now = 10 * STEP_US
    rel = np.round(np.arange(0, 3.01, 0.1), 6)
    rng = np.random.default_rng(3)
    xy = np.stack([8 + 8 * rel, 0.3 * rng.standard_normal(rel.size)], -1)
    traj = _trajectory_proto(rel, xy, now)
    expected = ad.refine(_numpy_trajectory(traj), now)

    def standalone(*args, **kwargs):
        raise AssertionError("a standalone pose message was built")

    for name in ("Pose", "PoseAtTime", "Vec3", "Quat"):
        monkeypatch.setattr(common_pb2, name, standalone)
    out = alpasim_serve._refined_trajectory(ad, traj, now)
    monkeypatch.undo()
    got = _numpy_trajectory(out)
    inner = (expected.timestamps_us > now) & (expected.timestamps_us < now + 3_000_000)
    rows = np.isin(got.timestamps_us, expected.timestamps_us[inner])
    assert rows.sum() == inner.sum() > 20
    f32 = np.float32  # the wire's Vec3 and Quat fields are 32-bit floats
    np.testing.assert_array_equal(got.positions[rows, :2], f32(expected.positions[inner, :2]))
    np.testing.assert_array_equal(got.quaternions[rows], f32(expected.quaternions[inner]))
    assert np.abs(got.positions[rows, :2] - xy[1:-1]).max() > 1e-3  # ECO moved them


def test_cli_serve_alpasim_options():
    from eco_jax import cli

    args = cli.build_parser().parse_args(
        [
            "serve",
            "alpasim",
            "--upstream",
            "127.0.0.1:6790",
            "--port",
            "6789",
            "--dry-run",
            "--turn",
            "scaled",
            "--guard",
            "deficit",
            "--weights",
            "1,2,0.1",
        ]
    )
    config = cli._proxy_config(args)
    assert args.upstream == "127.0.0.1:6790" and args.port == 6789
    assert config == ProxyConfig(
        refine=eco.RefineConfig(
            weights=cli._parse_weights("1,2,0.1"), turn="scaled", guard="deficit"
        ),
        dry_run=True,
    )
    assert (
        cli._proxy_config(
            cli.build_parser().parse_args(["serve", "alpasim", "--upstream", "h:1", "--port", "2"])
        )
        == ProxyConfig()
    )


def test_warm_up_leaves_the_heap_frozen(x64):
    """``warm_up`` compiles the refine path, then freezes every object alive, so that a full
    garbage collection during a ``drive`` call no longer scans jax's and grpc's objects."""
    import gc

    gc.unfreeze()
    try:
        assert alpasim_serve.warm_up(ProxyConfig(), horizons_s=(3.0,)) > 0
        assert gc.get_freeze_count() > 10_000
    finally:
        gc.unfreeze()
