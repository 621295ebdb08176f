"""ECO inside the driver's process (serve/driver.py): ``EcoDriver`` around another ``BaseDriver``.

Over the real wire: the wrapped driver is served by carla-driver-interface's own
``server.serving`` (alpasim mode) on 127.0.0.1, port 0, and driven by its ``testing.FakeLoop``
as the runtime; every server is stopped by the test that started it. The reference for each
answer is the inner driver unwrapped: the runtime's recorded calls are replayed into an
in-process servicer of the inner driver alone (``inprocess.in_process_channel``), which so
answers exactly the inputs the wrapped one had. The inner drivers replay plans cut from real
logs (``helpers.real_logs``, ``windows_from_log``), with or without seeded noise.
"""

import contextlib
import functools
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

grpc = pytest.importorskip("grpc")
pytest.importorskip("carla_driver_interface")

from carla_driver_interface.driver import (  # noqa: E402
    BaseDriver,
    DriveContext,
    DriveResult,
    SessionState,
)
from carla_driver_interface.geometry import Pose  # noqa: E402
from carla_driver_interface.geometry import Trajectory as RigTrajectory  # noqa: E402
from carla_driver_interface.inprocess import in_process_channel  # noqa: E402
from carla_driver_interface.policies import RouteFollowerPolicy  # noqa: E402
from carla_driver_interface.protocol import EgodriverServiceStub  # noqa: E402
from carla_driver_interface.server import serving  # noqa: E402
from carla_driver_interface.service import _rig_plan_to_local  # noqa: E402
from carla_driver_interface.testing import FakeLoop  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import eco_jax as eco  # noqa: E402
from eco_jax.adapters.alpasim import AlpasimAdapter, Trajectory  # noqa: E402
from eco_jax.config import PRESETS  # noqa: E402
from eco_jax.cost import Weights  # noqa: E402
from eco_jax.data.logs import windows_from_log  # noqa: E402
from eco_jax.metrics import deficit  # noqa: E402
from eco_jax.refine import precision  # noqa: E402
from eco_jax.serve import driver as driver_mod  # noqa: E402
from eco_jax.serve.alpasim import ProxyConfig  # noqa: E402
from eco_jax.serve.driver import EcoDriver, from_spec  # noqa: E402
from tests import helpers  # noqa: E402
from tests.test_serve_alpasim import (  # noqa: E402
    CAMERA,
    Recorder,
    _channel,
    _grid,
    _history,
    _numpy_trajectory,
)

ROOT = Path(__file__).resolve().parents[1]
STEP_US = 100_000  # FakeLoop's 0.1 s step
STEPS = 16  # drive calls per session (1.6 s: the K = 2 history is full from 1 s on)
REPLAYED_LOG = "nuscenes_scene-0061"  # 19 s of real driving, in the bundled sample too
FAR = 1e-3  # m: a refined pose moved at least this far from the inner driver's somewhere
WIRE_ATOL = 2e-5  # m: the wire's float32 at ~50 m (4e-6) on both the plan and the answer

# ---------------------------------------------------------------- the inner drivers


@functools.cache
def _recorded_futures() -> np.ndarray:
    """(W, 30, 3): the recorded 3 s future at 0.1 s of each window of a real log, windows 0.1 s
    apart, each in its own ego frame (x forward, y left: the rig frame), float64."""
    (log,) = (log for log in helpers.real_logs() if log.name == REPLAYED_LOG)
    with precision("float64"):
        w = windows_from_log(log.times, log.ego_pose, K=2, N=30, dt=0.1, stride=0.1)
    return np.asarray(w.future, np.float64)


class LogReplay(BaseDriver):
    """Real driving, replayed: drive j of a session plans the recorded 3 s future (0.1 s poses)
    of window 5 seed + j of a real log, in the rig
    frame, plus AR(1) noise of `sigma` m growing with the horizon (headings then along the noisy
    chords); `samples` more plans, with their own noise, as the sampled trajectories. Seeded by
    (session seed, drive count): the same inputs give the same plans, bit for bit."""

    name = "log_replay"
    RHO = 0.7  # AR(1) correlation per 0.1 s step

    def __init__(self, sigma: float = 0.3, samples: int = 1, horizon: int = 30):
        self.sigma, self.samples, self.horizon = float(sigma), int(samples), int(horizon)

    def _poses(self, future: np.ndarray, rng) -> np.ndarray:
        """(horizon, 3) x, y, yaw: the future plus noise."""
        n = self.horizon
        x = future[:n].copy()
        if self.sigma > 0:
            w, e = rng.standard_normal((n, 2)), np.zeros((n, 2))
            for i in range(n):
                e[i] = (self.RHO * e[i - 1] if i else 0.0) + np.sqrt(1 - self.RHO**2) * w[i]
            x[:, :2] += self.sigma * e * (np.arange(1, n + 1) / n)[:, None]
            d = np.diff(np.concatenate([[[0.0, 0.0]], x[:, :2]]), axis=0)
            x[:, 2] = np.arctan2(d[:, 1], d[:, 0])
        return x

    def drive(self, ctx: DriveContext) -> DriveResult:
        s = ctx.session
        futures = _recorded_futures()
        future = futures[(5 * s.seed + s.drive_count) % len(futures)]
        rng = np.random.default_rng([s.seed, s.drive_count])
        plans = []
        for _ in range(1 + self.samples):
            plan = RigTrajectory.empty()
            for i, (x, y, yaw) in enumerate(self._poses(future, rng)):
                plan.append(ctx.time_now_us + (i + 1) * STEP_US, Pose.from_xyz_yaw(x, y, 0, yaw))
            plans.append(plan)
        return DriveResult(trajectory_in_rig=plans[0], sampled_trajectories_in_rig=plans[1:])


def _faulty(plan: RigTrajectory, kind: str, now_us: int) -> RigTrajectory:
    """`plan` made into one ECO must pass through: too short, non-finite, or disordered."""
    ts, poses = list(plan.timestamps_us), list(plan.poses)
    if kind == "short":  # 0.9 s: one ECO waypoint of 0.5 s, fewer than 3
        return RigTrajectory(ts[:9], poses[:9])
    if kind == "nan":
        poses[7] = Pose(np.array([np.nan, 0.0, 0.0]), poses[7].quat_xyzw)
        return RigTrajectory(ts, poses)
    assert kind == "disordered"
    ts[5], ts[6] = ts[6], ts[5]
    return RigTrajectory(ts, poses)


class Faulty(LogReplay):
    """A ``LogReplay`` whose main plan is made faulty (``_faulty``) on the sessions whose seed
    names a kind (``KINDS``); its sampled plan stays good, so ECO is seen at work beside it."""

    KINDS = {11: "short", 12: "nan", 13: "disordered"}

    def drive(self, ctx):
        result = super().drive(ctx)
        kind = self.KINDS.get(ctx.session.seed)
        if kind is not None:
            result.trajectory_in_rig = _faulty(result.trajectory_in_rig, kind, ctx.time_now_us)
        return result


# ---------------------------------------------------------------- the runtime and its records


def _fakeloop(port_or_channel, runs, recorder, steps=STEPS):
    """Run FakeLoop sessions of `steps` drives side by side, one thread each: `runs` = [(seed,
    lateral offset m, heading rad)]; the runtime's channel records every call. Returns {seed:
    LoopResult}."""
    results, errors = {}, []

    def run(seed, offset, heading):
        own = isinstance(port_or_channel, int)
        raw = _channel(port_or_channel) if own else port_or_channel
        try:
            loop = FakeLoop(
                grpc.intercept_channel(raw, recorder), [CAMERA], initial_speed_mps=8.0,
                initial_lateral_offset_m=offset, initial_heading_rad=heading,
            )  # fmt: skip
            results[seed] = loop.run(steps, seed=seed)
        except Exception as e:  # reported below, in the test's thread
            errors.append(e)
        finally:
            if own:
                raw.close()

    threads = [threading.Thread(target=run, args=r) for r in runs]
    [t.start() for t in threads]
    [t.join(120) for t in threads]
    assert not errors, errors
    assert sorted(results) == sorted(r[0] for r in runs)
    return results


def _sessions(recorder) -> dict:
    """The recorded calls by session: {uuid: {"calls": [...], "drives": [(req, resp)], "ego":
    [(t_us, position (3,), quaternion (w, x, y, z))]}}, each in call order."""
    out = {}
    for method, req, resp in recorder.calls:
        uuid = getattr(req, "session_uuid", None)
        if not uuid or not method.startswith("/egodriver.EgodriverService/"):
            continue
        s = out.setdefault(uuid, {"calls": [], "drives": [], "ego": []})
        s["calls"].append((method, req))
        if method.endswith("/drive"):
            s["drives"].append((req, resp))
        elif method.endswith("/submit_egomotion_observation"):
            for p in req.trajectory.poses:
                v, q = p.pose.vec, p.pose.quat
                s["ego"].append((int(p.timestamp_us), (v.x, v.y, v.z), (q.w, q.x, q.y, q.z)))
    return out


def _reference(inner: BaseDriver, sessions: dict) -> dict:
    """The unwrapped inner driver's answers to the same calls: each session's recorded calls
    replayed in order into an in-process servicer of `inner` alone. {(uuid, now): response}."""
    out = {}
    with in_process_channel(inner, mode="alpasim") as channel:
        stub = EgodriverServiceStub(channel)
        for uuid, s in sessions.items():
            for method, req in s["calls"]:
                response = getattr(stub, method.rsplit("/", 1)[-1])(req, timeout=30)
                if method.endswith("/drive"):
                    out[uuid, int(req.time_now_us)] = response
    return out


def _adapter(ego, config=None) -> AlpasimAdapter:
    """An adapter fed one session's executed poses (the first of each timestamp, as the
    servicer keeps them)."""
    ad, last = AlpasimAdapter(config=config), None
    for t, p, q in ego:
        if last is None or t > last:
            ad.submit_egomotion(t, p, q)
            last = t
    return ad


def _pairs(ref, got):
    """(inner's, wrapped) trajectories of one drive: the main one, then each sampled one."""
    mine = [ref.trajectory, *ref.debug_info.sampled_trajectories]
    theirs = [got.trajectory, *got.debug_info.sampled_trajectories]
    assert len(mine) == len(theirs)
    return list(zip(mine, theirs))


def _inner_rows(traj: Trajectory, now_us: int, dt: float = 0.5) -> np.ndarray:
    """Rows of `traj` strictly inside (now, tau_N): the ones ECO moves."""
    rel = (traj.timestamps_us - now_us) * 1e-6
    n = int(np.floor(rel[-1] / dt + 1e-6))
    return (rel > 0) & (rel < n * dt - 1e-9)


def _check_session(s, reference, uuid, config=None) -> tuple[float, float, int]:
    """Every drive of one session: the wrapped answer is the inner's, its poses strictly inside
    (now, tau_N) refined as an adapter fed this session's egomotion alone refines the inner's;
    returns the mean deficit (inner, wrapped) on the ECO grid and the trajectories refined."""
    d_in, d_out, refined = [], [], 0
    t_all = np.array([e[0] for e in s["ego"]], np.int64)
    for req, got in s["drives"]:
        now = int(req.time_now_us)
        ad = _adapter([e for e in s["ego"] if e[0] <= now], config)
        known = t_all <= now
        q = np.array([(*e[1][:2], 2 * np.arctan2(e[2][3], e[2][0])) for e in s["ego"]])[known]
        hist, mask, origin = _history(t_all[known], q, now)
        for a, b in _pairs(reference[uuid, now], got):
            assert [p.timestamp_us for p in b.poses] == [p.timestamp_us for p in a.poses]
            mine, theirs = _numpy_trajectory(a), _numpy_trajectory(b)
            rows = _inner_rows(mine, now)
            assert rows.sum() >= 20 and not rows[0] and not rows[-1]
            for pa, pb, inside in zip(a.poses, b.poses, rows):
                if not inside:  # the pose at now and those from tau_N on: bit for bit
                    assert pa == pb
            want = ad.refine(mine, now)
            np.testing.assert_allclose(
                theirs.positions[rows], want.positions[rows], rtol=0, atol=WIRE_ATOL
            )
            moved = np.abs(theirs.positions[rows, :2] - mine.positions[rows, :2]).max()
            refined += moved > FAR
            d_in.append(float(deficit(_grid(mine, now, origin), hist, mask, 0.5)))
            d_out.append(float(deficit(_grid(theirs, now, origin), hist, mask, 0.5)))
    return float(np.mean(d_in)), float(np.mean(d_out)), refined


# ---------------------------------------------------------------- over the wire: a jerky driver

JERKY_RUNS = ((1, 1.2, 0.6), (2, -0.8, -0.4))  # (seed, lateral offset m, heading rad)


@pytest.fixture(scope="module")
def jerky():
    """Two concurrent FakeLoop sessions through a served ``EcoDriver(LogReplay())``; yields
    (driver, recorded sessions, the unwrapped inner's answers)."""
    wrapped, recorder = EcoDriver(LogReplay()), Recorder()
    with serving(wrapped, port=0, host="127.0.0.1", mode="alpasim") as port:
        _fakeloop(port, JERKY_RUNS, recorder)
    sessions = _sessions(recorder)
    yield wrapped, sessions, _reference(LogReplay(), sessions)


@pytest.mark.slow
def test_wire_endpoints_are_the_inner_drivers_bit_for_bit(jerky):
    wrapped, sessions, reference = jerky
    assert len(sessions) == 2 and wrapped.stats()["sessions"] == 0  # closed sessions freed
    for uuid, s in sessions.items():
        assert len(s["drives"]) == STEPS
        for req, got in s["drives"]:
            for a, b in _pairs(reference[uuid, int(req.time_now_us)], got):
                assert b.poses[0] == a.poses[0] and b.poses[-1] == a.poses[-1]
                assert b != a  # and the rest refined


@pytest.mark.slow
def test_wire_two_concurrent_sessions_each_refined_with_its_own_past(jerky):
    """Each answer is what an adapter fed that session's executed poses alone makes of the
    inner's plan (the proxy's refinement), converted rig -> local -> rig exactly; the other
    session's past would give another refinement, so a shared state would show."""
    wrapped, sessions, reference = jerky
    (ua, sa), (ub, sb) = sessions.items()
    results = {u: _check_session(s, reference, u) for u, s in sessions.items()}
    trajectories = 2 * STEPS * 2  # sessions x drives x (1 + 1 sampled)
    assert wrapped.stats()["refined"] == trajectories
    assert sum(r[2] for r in results.values()) == trajectories
    req, _ = sa["drives"][-1]
    now = int(req.time_now_us)
    plan = _numpy_trajectory(reference[ua, now].trajectory)
    rows = _inner_rows(plan, now)
    own = _adapter([e for e in sa["ego"] if e[0] <= now]).refine(plan, now)
    other = _adapter([e for e in sb["ego"] if e[0] <= now]).refine(plan, now)
    assert np.abs(own.positions[rows] - other.positions[rows]).max() > 1e-2


@pytest.mark.slow
def test_wire_deficit_below_the_jerky_drivers(jerky):
    _, sessions, reference = jerky
    d = np.array([_check_session(s, reference, u)[:2] for u, s in sessions.items()])
    before, after = d.mean(axis=0)
    print(f"deficit in the driver's process: inner {before:.3f} -> EcoDriver {after:.3f}")
    assert before > 0.05 and after < 0.5 * before


def _roughness(traj: Trajectory, now_us: int, origin, hist, mask) -> float:
    """S on the ECO grid: the squared second differences of history, now and plan (m^2)."""
    plan = _grid(traj, now_us, origin)[:, :2]
    z = np.concatenate([hist[mask, :2], np.zeros((1, 2)), plan])
    return float(np.sum((z[2:] - 2 * z[1:-1] + z[:-2]) ** 2))


@pytest.mark.slow
def test_wire_well_behaved_driver_not_harmed():
    """Real driving replayed without noise: no waypoint ECO makes infeasible, no plan made
    rougher, none moved by as much as a metre (the published weights straighten a real plan by
    0.1-0.7 m here; docs/envelope.md), the endpoints the driver's."""
    wrapped, recorder = EcoDriver(LogReplay(sigma=0.0, samples=0)), Recorder()
    with serving(wrapped, port=0, host="127.0.0.1", mode="alpasim") as port:
        _fakeloop(port, ((3, 0.0, 0.0),), recorder)
    sessions = _sessions(recorder)
    reference = _reference(LogReplay(sigma=0.0, samples=0), sessions)
    ((uuid, s),) = sessions.items()
    before, after, refined = _check_session(s, reference, uuid)
    assert refined == STEPS and after <= before
    t_all = np.array([e[0] for e in s["ego"]], np.int64)
    q = np.array([(*e[1][:2], 2 * np.arctan2(e[2][3], e[2][0])) for e in s["ego"]])
    moved, rough = [], []
    for req, got in s["drives"]:
        now = int(req.time_now_us)
        hist, mask, origin = _history(t_all[t_all <= now], q[t_all <= now], now)
        mine = _numpy_trajectory(reference[uuid, now].trajectory)
        theirs = _numpy_trajectory(got.trajectory)
        moved.append(np.abs(theirs.positions - mine.positions).max())
        rough.append([_roughness(x, now, origin, hist, mask) for x in (mine, theirs)])
    rough = np.array(rough)
    print(f"well-behaved: deficit {before:.3f} -> {after:.3f}, moved <= {max(moved):.2f} m")
    assert np.all(rough[:, 1] <= rough[:, 0] + 1e-9) and max(moved) < 1.0


@pytest.mark.slow
def test_wire_plans_eco_cannot_refine_are_the_inner_drivers(caplog):
    """A main plan too short for 3 ECO waypoints, with a NaN, or with timestamps out of order:
    the runtime gets the inner driver's trajectory, bytes and all, beside its refined sample;
    each reason logged once per session."""
    wrapped, recorder = EcoDriver(Faulty()), Recorder()
    runs, steps = tuple((seed, 0.5, 0.2) for seed in Faulty.KINDS), 8
    with caplog.at_level("INFO", logger="eco_jax.serve.driver"):
        with serving(wrapped, port=0, host="127.0.0.1", mode="alpasim") as port:
            _fakeloop(port, runs, recorder, steps)
    sessions = _sessions(recorder)
    reference = _reference(Faulty(), sessions)
    for uuid, s in sessions.items():
        for req, got in s["drives"]:
            ((main_in, main_out), (alt_in, alt_out)) = _pairs(
                reference[uuid, int(req.time_now_us)], got
            )
            assert main_out.SerializeToString() == main_in.SerializeToString()
            assert alt_out != alt_in and alt_out.poses[-1] == alt_in.poses[-1]
    stats = wrapped.stats()
    reasons = ("fewer than 3 ECO waypoints", "non-finite pose", "timestamps not increasing")
    for reason in reasons:
        key = next(k for k in stats if reason in k)
        assert stats[key] == steps
        logged = [r for r in caplog.records if reason in r.getMessage()]
        assert len(logged) == 1
    assert stats["refined"] == 3 * steps


class Fixed(BaseDriver):
    """Answers the plan it was given, always (in a new ``DriveResult``)."""

    name = "fixed"

    def __init__(self, plan: RigTrajectory):
        self.plan = plan

    def drive(self, ctx):
        return DriveResult(trajectory_in_rig=self.plan)


def _straight_plan(now_us: int) -> RigTrajectory:
    """3 s at 8 m/s, 0.1 s poses, with a wobble."""
    plan = RigTrajectory.empty()
    for i in range(1, 31):
        plan.append(now_us + i * STEP_US, Pose.from_xyz_yaw(0.8 * i, 0.1 * (-1) ** i, 0, 0))
    return plan


def test_ecos_own_failures_pass_through_and_the_inners_propagate(monkeypatch, caplog):
    """An exception inside ECO: the inner's result object itself, logged once per session; an
    exception of the inner driver's own: raised as it would be unwrapped."""
    inner = Fixed(_straight_plan(11 * STEP_US))
    wrapped, session = EcoDriver(inner), _session_state("boom", seed=4)
    wrapped.on_session_start(session)
    for j in range(12):
        session.ego_trajectory.append(j * STEP_US, Pose.from_xyz_yaw(0.8 * j, 0, 0, 0))
    ctx = DriveContext(session, 11 * STEP_US, 12 * STEP_US, None)
    results = []

    def recording(ctx):
        results.append(Fixed.drive(inner, ctx))
        return results[-1]

    monkeypatch.setattr(inner, "drive", recording)

    def failing(self, plan, now_us):
        raise RuntimeError("solver exploded")

    monkeypatch.setattr(AlpasimAdapter, "refine", failing)
    with caplog.at_level("INFO", logger="eco_jax.serve.driver"):
        for _ in range(3):
            assert wrapped.drive(ctx) is results[-1]
    assert sum("solver exploded" in r.getMessage() for r in caplog.records) == 1
    assert wrapped.stats()["passed: RuntimeError"] == 3

    def crashing(ctx):
        raise ValueError("the policy crashed")

    monkeypatch.setattr(inner, "drive", crashing)
    with pytest.raises(ValueError, match="the policy crashed"):
        wrapped.drive(ctx)


# ---------------------------------------------------------------- the frames, in process


def _session_state(uuid: str, seed: int = 0) -> SessionState:
    return SessionState(uuid=uuid, seed=seed, scene_id="", cameras={})


@pytest.mark.slow
def test_rig_plan_refined_as_the_proxy_refines_its_local_plan(x64):
    """An ego tilted (pitch, roll), turned (yaw 2.5 rad) and far from the origin: the runtime's
    view of the wrapped plan (the servicer's conversion, scipy's Pose algebra) is, to rounding,
    the adapter's refinement of the runtime's view of the inner plan; poses at or after tau_N
    are the inner's objects."""
    rng = np.random.default_rng(5)
    t = 0.1 * np.arange(1, 31)
    x, y = 8 * t + 0.3 * rng.standard_normal(30) * t / 3, 0.3 * rng.standard_normal(30) * t / 3
    yaw = np.arctan2(np.diff(np.r_[0, y]), np.diff(np.r_[0, x]))
    now = 11 * STEP_US
    plan = RigTrajectory.empty()
    plan.append(now, Pose.identity())  # a pose at now: kept, and dropped by the servicer
    for i in range(30):
        plan.append(now + (i + 1) * STEP_US, Pose.from_xyz_yaw(x[i], y[i], 0.02 * i, yaw[i]))
    wrapped, session = EcoDriver(Fixed(plan)), _session_state("tilted")
    wrapped.on_session_start(session)
    ad, yaw0 = AlpasimAdapter(), 2.5
    for j in range(12):  # the history size (16, padded) and plan size the wire tests compile
        euler = [yaw0 + 0.01 * j, 0.05, 0.03]
        p = [1000 + 0.8 * j * np.cos(yaw0), -500 + 0.8 * j * np.sin(yaw0), 3.0]
        pose = Pose.from_rotation(p, Rotation.from_euler("ZYX", euler))
        session.ego_trajectory.append(j * STEP_US, pose)
        q = pose.quat_xyzw
        ad.submit_egomotion(j * STEP_US, pose.position, (q[3], q[0], q[1], q[2]))
    wrapped.on_egomotion(session, RigTrajectory.empty())
    out = wrapped.drive(DriveContext(session, now, now + STEP_US, None))
    anchor = session.latest_pose()
    local_in = _rig_plan_to_local(plan, anchor, now)
    local_out = _rig_plan_to_local(out.trajectory_in_rig, anchor, now)
    quat = np.array([np.r_[p.quat_xyzw[3], p.quat_xyzw[:3]] for p in local_in.poses])
    want = ad.refine(Trajectory(np.array(local_in.timestamps_us), local_in.positions, quat), now)
    rows = _inner_rows(want, now)
    np.testing.assert_allclose(local_out.positions, want.positions, rtol=0, atol=1e-9)
    got_yaw = np.array([p.yaw for p in local_out.poses])
    want_yaw = 2 * np.arctan2(want.quaternions[:, 3], want.quaternions[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (got_yaw - want_yaw)))[rows], 0, atol=1e-9)
    assert np.abs(local_out.positions - local_in.positions)[rows, :2].max() > 0.05
    for a, b, inside in zip(plan.poses[1:], out.trajectory_in_rig.poses[1:], rows[1:]):
        assert (a is b) != inside
    assert out.trajectory_in_rig.poses[0] is plan.poses[0]
    assert out.trajectory_in_rig.timestamps_us == plan.timestamps_us


def test_rebuilt_poses_are_the_constructed_ones():
    """The refined poses skip ``Pose()``'s scipy construction; on this scipy they are built
    so, and they compose as constructed poses do."""
    assert driver_mod._rotation_state() is not None
    rng = np.random.default_rng(0)
    q = rng.standard_normal((5, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    p = rng.standard_normal((5, 3))
    probe = Pose.from_xyz_yaw(1.0, 2.0, 0.5, -0.3)
    for got, pi, qi in zip(driver_mod._poses(p, q), p, q):
        ref = Pose(pi, qi)
        assert isinstance(got, Pose)
        np.testing.assert_allclose(got.rotation_matrix, ref.rotation_matrix, atol=1e-14)
        np.testing.assert_allclose((probe @ got).as_matrix(), (probe @ ref).as_matrix(), atol=1e-13)
        np.testing.assert_allclose(got.inverse().as_matrix(), ref.inverse().as_matrix(), atol=1e-13)


# ---------------------------------------------------------------- hooks, attributes, options


class Probe(BaseDriver):
    """Records every hook call it gets."""

    name = "probe"
    map_dir = "/maps"
    map_format = "opendrive"
    frame_history_length = 4

    def __init__(self):
        self.calls = []

    def on_session_start(self, session):
        self.calls.append(("on_session_start", session))
        if session.seed == 99:
            raise RuntimeError("wrong cameras")

    def on_session_close(self, session):
        self.calls.append(("on_session_close", session))

    def on_frame(self, session, frame):
        self.calls.append(("on_frame", session, frame))

    def on_egomotion(self, session, new_poses):
        self.calls.append(("on_egomotion", session, new_poses))

    def on_route(self, session):
        self.calls.append(("on_route", session))

    def on_ground_truth(self, session):
        self.calls.append(("on_ground_truth", session))

    def drive(self, ctx):
        self.calls.append(("drive", ctx))
        return DriveResult(trajectory_in_rig=RigTrajectory.empty())


def test_every_hook_and_attribute_is_the_inner_drivers():
    inner = Probe()
    wrapped = EcoDriver(inner)
    assert (wrapped.name, wrapped.map_dir, wrapped.map_format) == ("probe", "/maps", "opendrive")
    assert wrapped.frame_history_length == 4
    wrapped.frame_history_length = 7  # written through
    assert inner.frame_history_length == 7 and wrapped.frame_history_length == 7
    s, frame, poses = _session_state("a"), object(), RigTrajectory.empty()
    wrapped.on_session_start(s)
    wrapped.on_frame(s, frame)
    wrapped.on_egomotion(s, poses)
    wrapped.on_route(s)
    wrapped.on_ground_truth(s)
    ctx = DriveContext(s, 0, STEP_US, None)
    result = wrapped.drive(ctx)
    assert wrapped.stats() == {"sessions": 1, "passed: no egomotion before drive": 1}
    wrapped.on_session_close(s)
    assert inner.calls == [
        ("on_session_start", s), ("on_frame", s, frame), ("on_egomotion", s, poses),
        ("on_route", s), ("on_ground_truth", s), ("drive", ctx), ("on_session_close", s),
    ]  # fmt: skip
    assert result.trajectory_in_rig.timestamps_us == [] and wrapped.stats()["sessions"] == 0
    with pytest.raises(RuntimeError, match="wrong cameras"):  # the servicer rejects the session
        wrapped.on_session_start(_session_state("b", seed=99))
    assert wrapped.stats()["sessions"] == 0
    with pytest.raises(TypeError, match="BaseDriver"):
        EcoDriver(object())


def test_from_spec_builds_the_named_policy_with_the_eco_options():
    d = from_spec(
        policy="route_follower", cruise_speed_mps=6.5, preset="adaptive", k=3, turn="paper",
        weights="1,2,0.1", guard=None, dry_run=True, warmup=False,
    )  # fmt: skip
    assert isinstance(d.inner, RouteFollowerPolicy) and d.inner.cruise_speed_mps == 6.5
    want = PRESETS["adaptive"].replace(turn="paper", weights=Weights(1.0, 2.0, 0.1), guard=None)
    assert d.config == ProxyConfig(k=3, refine=want, dry_run=True)
    d = from_spec(
        policy="tests.test_serve_driver:LogReplay", policy_args={"sigma": 0.0}, warmup=False
    )
    assert isinstance(d.inner, LogReplay) and d.inner.sigma == 0.0 and d.config == ProxyConfig()
    for bad, match in (
        ({}, "needs the inner policy"),
        ({"policy": "route_follower", "preset": "fast"}, "preset"),
        ({"policy": "route_follower", "k": 0}, "k must be"),
        ({"policy": "route_follower", "weights": "1,2"}, "w_s,w_c,w_d"),
        ({"policy": "route_follower", "turn": "sharp"}, "turn"),
        ({"policy": "route_follower", "policy_args": [1]}, "JSON object"),
        ({"policy": "route_follower", "dtype": None}, "dtype must be"),
        ({"policy": "nowhere.module:Driver"}, "cannot load policy"),
    ):
        with pytest.raises(ValueError, match=match):
            from_spec(warmup=False, **bad)


def test_dry_run_returns_the_inner_result_untouched():
    plan = _straight_plan(0)
    wrapped, s = EcoDriver(Fixed(plan), ProxyConfig(dry_run=True)), _session_state("dry")
    wrapped.on_session_start(s)
    s.ego_trajectory.append(0, Pose.identity())
    result = wrapped.drive(DriveContext(s, 0, STEP_US, None))
    assert wrapped.stats() == {"sessions": 0} and result.trajectory_in_rig is plan


# ---------------------------------------------------------------- in process, and the CLI


@pytest.mark.slow
def test_in_process_channel():
    """The same driver through ``inprocess.in_process_channel``: no socket, same answers."""
    wrapped, recorder = EcoDriver(LogReplay()), Recorder()
    with in_process_channel(wrapped, mode="alpasim") as channel:
        _fakeloop(channel, ((5, 1.0, 0.3),), recorder)
    sessions = _sessions(recorder)
    reference = _reference(LogReplay(), sessions)
    ((uuid, s),) = sessions.items()
    before, after, refined = _check_session(s, reference, uuid)
    assert refined == 2 * STEPS and after < before


CLI_START_S = 90  # s: to the "serving" line (imports of jax and eco_jax, no warm-up)


def _cli_command() -> list[str]:
    """The CLI as a user runs it: the venv's script (the module when there is none)."""
    exe = Path(sys.executable).with_name("carla-driver-interface")
    found = str(exe) if exe.exists() else shutil.which("carla-driver-interface")
    base = [found] if found else [sys.executable, "-m", "carla_driver_interface.cli"]
    return base + [
        "serve", "--mode", "alpasim", "--host", "127.0.0.1", "--port", "0",
        "--cruise-speed", "7", "--policy", "eco_jax.serve.driver:from_spec",
        "--policy-arg", "policy=route_follower", "--policy-arg", 'policy_args={"horizon_s": 3}',
        "--policy-arg", "weights=1,8,0.5", "--policy-arg", "warmup=false",
    ]  # fmt: skip


@contextlib.contextmanager
def _cli_server():
    """``carla-driver-interface serve`` with the wrapper, as a subprocess; yields its port."""
    proc = subprocess.Popen(
        _cli_command(), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    lines: queue.Queue = queue.Queue()
    log: list[str] = []

    def pump():
        for line in proc.stderr:
            log.append(line)
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    try:
        port = None
        while port is None:
            try:
                line = lines.get(timeout=CLI_START_S)
            except queue.Empty:
                pytest.fail(f"no 'serving' line in {CLI_START_S} s:\n{''.join(log)}")
            match = re.search(r"serving on 127\.0\.0\.1:(\d+)", line)
            port = int(match.group(1)) if match else None
            assert proc.poll() is None, "".join(log)
        yield port, log
    finally:
        proc.send_signal(signal.SIGTERM)  # run_server stops cleanly on it
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        proc.stderr.close()


@pytest.mark.slow
def test_cli_serve_with_the_wrapper_spec():
    """The documented command, run: ``carla-driver-interface serve --policy
    eco_jax.serve.driver:from_spec --policy-arg policy=route_follower ...`` with the CLI's
    ``--cruise-speed``, the inner policy's arguments and ECO weights: the inner policy is the
    one named, built with its arguments and the speed, and its plans are refined with the
    weights given. (The inner's 3 s horizon gives the programs the other tests compiled, which
    the subprocess reads from the run's compilation cache.)"""
    recorder = Recorder()
    with _cli_server() as (port, log):
        _fakeloop(port, ((6, 1.5, 0.0),), recorder)
    sessions = _sessions(recorder)
    ((uuid, s),) = sessions.items()
    reference = _reference(RouteFollowerPolicy(cruise_speed_mps=7.0, horizon_s=3.0), sessions)
    weights = eco.RefineConfig(weights=Weights(1.0, 8.0, 0.5))
    _, _, refined = _check_session(s, reference, uuid, config=weights)
    print(f"carla-driver-interface serve with the wrapper: {refined} of {STEPS} plans refined")
    assert refined == STEPS, "".join(log)
    req, got = s["drives"][-1]
    now = int(req.time_now_us)
    plan = _numpy_trajectory(reference[uuid, now].trajectory)
    rows = _inner_rows(plan, now)
    default = _adapter([e for e in s["ego"] if e[0] <= now]).refine(plan, now)
    theirs = _numpy_trajectory(got.trajectory)
    assert np.abs(theirs.positions[rows] - default.positions[rows]).max() > 10 * WIRE_ATOL
