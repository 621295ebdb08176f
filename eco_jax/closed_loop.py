"""Log-replay closed loop on real scenes, HUGSIM-style scoring, and the controller-burden replay.

Notation (one episode; world frame; control period h = 0.25 s, plan period dt = 0.5 s, N waypoints)

    s_j = (x, y, theta, v, delta)      simulated ego state at t_j = t_0 + j h (the bicycle)
    route                              the logged ego path from t_0 to the log's end
    tau_j                              route time of the point of the route nearest to s_j
                                       (searched within ``SEARCH_WINDOW`` of tau_{j-1} + h)
    route future  r_i = q_log(tau_j + (i + 1) dt) in the ego frame of s_j, i = 0 .. N-1
    plan          x = emulate(r) (noise of a generative policy) or r itself (perfect policy)
                  optionally smoothed: x <- ECO(x, history of the *executed* poses via
                  history_from_log), or x <- Autoware's QP smoother (``qp_smoother``, no history)
    control       u = iLQR(x, v_j, delta_j).inputs[0];  s_{j+1} = bicycle(s_j, u, h), delta clipped
    agents        replay their logged tracks (nearest 10 Hz frame)

Per-step plan score, as HUGSIM scores each step's plan

    NC   = 0 if the ego box at any waypoint overlaps an agent box of that waypoint's frame, else 1
    TTC  = 0 if, for tau in {0.5, 1.0} s, any waypoint's ego box moved by its velocity * tau
           overlaps an agent box moved by the agent's logged velocity * tau, else 1
    COM  = ``metrics.hugsim_comfort`` of the plan (HUGSIM's limits)
    score_j = NC (5 TTC + 2 COM) / 7
    ADE_j   = mean_i |x_i - r_i| (m): the plan the ego follows against the route future
HUGSIM also multiplies by DAC (drivable-area compliance); no map is available in these logs, so
DAC is taken as 1 and the score is an upper bound of HUGSIM's on the same plans.
Episode: RC = route completion (arc length reached / route length, 1 once >= 90%);
HD-score = RC * mean_j score_j over the steps played; ADE = mean_j ADE_j. The episode ends on a
collision of the simulated ego box with a logged agent, on being > 10 m from the route, on
completion, or when the log runs out. A step is on a turning segment when the logged route
turns within the plan horizon: max_i |wrap(theta(r_i) - theta(q_log(tau_j)))| >=
``TURN_HEADING`` (``is_turning``, the rule of ``studies.envelope``); the sums of turning and
straight steps are kept apart (``segments``).

Sources: HUGSIM's closed-loop benchmark (iLQR tracker, 0.25 s control, NC / TTC / COM,
HD-score); nuPlan's iLQR via ``control.ilqr``.
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import emulate, qp_smoother
from ._types import Array, Bool, Float
from .config import PRESETS, RefineConfig
from .control import bicycle, burden, ilqr
from .cost import Weights
from .data.io import Log
from .data.logs import history_from_log, interpolate_poses, windows_from_log
from .frames import from_ego, to_ego
from .metrics import openloop
from .metrics.collision import EGO_LENGTH, EGO_WIDTH, boxes_overlap
from .metrics.hugsim import hugsim_comfort
from .refine import refine
from .trajectory import DEFAULT_DT, wrap

CONTROL_PERIOD = 0.25  # s: HUGSIM's control step
PLAN_DT = DEFAULT_DT  # s: the plan period (and the tracker's discretisation)
TTC_HORIZONS = (0.5, 1.0)  # s: constant-velocity look-ahead of the TTC check
OFF_ROUTE = 10.0  # m: the episode ends beyond this distance from the route
COMPLETE = 0.9  # fraction of the route that counts as complete
MIN_ROUTE = 10.0  # m: scenes whose logged route is shorter are skipped by the table (parked)
SEARCH_WINDOW = 2.0  # s: route-projection search around the expected route time
STATE_STEP = 0.1  # s: log sampling used to estimate a logged speed and steering angle
TURN_HEADING = 0.2  # rad: a future turns when its heading leaves +-0.2 rad of the current one
SMOOTHERS = ("eco", *qp_smoother.PEERS)  # LoopConfig.smoother: ECO, or an Autoware QP form
LOOP_VARIANTS = {  # table rows: name -> LoopConfig changes (``with_changes``)
    "raw": {"use_eco": False},
    "paper": {"use_eco": True, "smoother": "eco", "turn": "paper", "guard": None},
    "scaled": {"use_eco": True, "smoother": "eco", "turn": "scaled", "guard": None},
    "none": {"use_eco": True, "smoother": "eco", "turn": "none", "guard": None},
    "paper+guard": {"use_eco": True, "smoother": "eco", "turn": "paper", "guard": "deficit"},
    "eco": {"use_eco": True, "smoother": "eco"},  # ECO with the LoopConfig's own options
    # "eco:<name>": ECO under ``config.PRESETS[name]``, its own weights (``studies.peers``)
    **{f"eco:{name}": {"use_eco": True, "smoother": "eco", "preset": name} for name in PRESETS},
    # Autoware's QP smoother in ECO's place (``qp_smoother.PEERS``: end free, end pinned)
    **{name: {"use_eco": True, "smoother": name} for name in qp_smoother.PEERS},
}
# the table's default rows: raw, every preset, the guard, the QP forms
DEFAULT_VARIANTS = (
    "raw", *(f"eco:{name}" for name in PRESETS), "paper+guard", *qp_smoother.PEERS,
)  # fmt: skip
# variant keys that change only the smoother (such variants share one compiled program)
SMOOTHER_KEYS = frozenset({"use_eco", "smoother", "preset"}) | {
    f.name for f in dataclasses.fields(RefineConfig)
}
SEGMENTS = ("turning", "straight")  # rows of Episode.segments
PROFILES = {  # emulator noise profiles of the table: scale factors of EmulatorProfile()
    "low": 0.5,
    "default": 1.0,
    "high": 2.0,
}


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static closed-loop settings (changing them recompiles)."""

    n: int = 6  # plan waypoints
    k: int = 2  # ECO history poses
    use_eco: bool = False  # smooth every plan with `smoother`
    # "eco": ``refine`` with `eco`; a ``qp_smoother.PEERS`` name: Autoware's QP smoother
    smoother: str = "eco"
    perfect: bool = False  # True: the plan is the route future itself (no emulator noise)
    max_steps: int = 80  # 20 s of control at 0.25 s
    ego_length: float = EGO_LENGTH  # m
    ego_width: float = EGO_WIDTH  # m
    tracker: ilqr.IlqrConfig = ilqr.IlqrConfig()
    # the ECO options of ``use_eco`` (its weights are ``run_episode``'s argument; dt PLAN_DT)
    eco: RefineConfig = RefineConfig(dt=PLAN_DT)
    # plan source hook: plan_fn(key, pose, t_now, buf_t, poses, scene) -> (N, 3) ego-frame plan
    # (``policies.loop.closed_loop_policy``); None: the emulator (or the route, ``perfect``)
    policy: object = None

    def __post_init__(self):
        if self.smoother not in SMOOTHERS:
            raise ValueError(f"LoopConfig.smoother: one of {SMOOTHERS}, got {self.smoother!r}")


class Scene(NamedTuple):
    """One log as padded arrays (a pytree, so scenes stack and vmap).

    Attributes:
        times: (T,) s, increasing; padded frames continue at the log's rate.
        ego: (T, 3) logged ego poses (padded with the last one).
        t_end: () s, last real log time.
        agent_pose: (A, T, 3) world agent poses (padded with the last frame).
        agent_vel: (A, T, 2) m/s, world agent velocities.
        agent_valid: (A, T) bool, True where the agent is present.
        agent_size: (A, 2) length, width, m (padded agents are never valid).
        route_s: (T,) m, arc length of the logged route from its start.
    """

    times: Float[Array, "T"]
    ego: Float[Array, "T 3"]
    t_end: Float[Array, ""]
    agent_pose: Float[Array, "A T 3"]
    agent_vel: Float[Array, "A T 2"]
    agent_valid: Bool[Array, "A T"]
    agent_size: Float[Array, "A 2"]
    route_s: Float[Array, "T"]


class Episode(NamedTuple):
    """Per-episode results (leading batch dims under vmap).

    Attributes:
        score: HD-style score RC * mean step score.
        rc: route completion in [0, 1] (1 once >= 90%).
        nc: mean NC over the steps played.
        ttc: mean TTC over the steps played.
        com: mean COM over the steps played.
        ade: m, mean over the steps played of the followed plan's ADE to the route future.
        steps: steps played.
        collided: True when the episode ended on a collision.
        off_route: True when it ended more than ``OFF_ROUTE`` from the route.
        completed: True when it ended on completing the route.
        poses: (max_steps + 1, 3) executed world poses (frozen after the end).
        segments: (2, 5) sums over the steps played on turning / straight segments (rows,
            ``SEGMENTS``) of (step score, NC, TTC, COM, 1); the last column counts the steps.
    """

    score: Array
    rc: Array
    nc: Array
    ttc: Array
    com: Array
    ade: Array
    steps: Array
    collided: Array
    off_route: Array
    completed: Array
    poses: Array
    segments: Array


def is_turning(future: Float[Array, "*batch N 3"]) -> Bool[Array, "*batch"]:
    """True where a future (ego frame, current heading 0) turns: max_i |wrap(theta_i)| >=
    ``TURN_HEADING``."""
    theta = wrap(jnp.asarray(future)[..., 2])
    return jnp.max(jnp.abs(theta), axis=-1) >= TURN_HEADING


def scene_from_log(log: Log, length: int | None = None, agents: int | None = None) -> Scene:
    """Pad a log to `length` frames and `agents` agents (numpy; last frame repeated)."""
    t = np.asarray(log.times, float)
    T, A = len(t), log.agent_pose.shape[0]
    length, agents = length or T, agents or A
    rate = float(np.median(np.diff(t)))
    times = np.concatenate([t, t[-1] + rate * np.arange(1, length - T + 1)])
    pad_t = lambda a: np.concatenate([a, np.repeat(a[..., -1:, :], length - T, axis=-2)], -2)  # noqa: E731
    ego = pad_t(np.asarray(log.ego_pose, float))
    ap = np.zeros((agents, length, 3))
    av = np.zeros((agents, length), bool)
    asz = np.ones((agents, 2))
    vel = np.zeros((agents, length, 2))
    if A:
        ap[:A] = pad_t(np.asarray(log.agent_pose, float))
        valid = np.asarray(log.agent_valid, bool)
        av[:A] = np.concatenate([valid, np.repeat(valid[:, -1:], length - T, 1)], 1)
        asz[:A] = log.agent_size
        g = np.gradient(np.asarray(log.agent_pose, float)[..., :2], t, axis=1)
        g = np.where(valid[..., None], g, 0.0)
        vel[:A] = pad_t(g)
    seg = np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=-1)
    route_s = np.concatenate([[0.0], np.cumsum(seg)])
    return Scene(times, ego, np.asarray(t[-1]), ap, vel, av, asz, route_s)


def stack_scenes(logs: list[Log]) -> Scene:
    """Pad every log to the longest one and stack them: a Scene with a leading scene axis."""
    length = max(len(g.times) for g in logs)
    agents = max(1, max(g.agent_pose.shape[0] for g in logs))
    scenes = [scene_from_log(g, length, agents) for g in logs]
    return Scene(*(np.stack(f) for f in zip(*scenes, strict=True)))


def logged_state(
    times: Float[Array, "T"],
    poses: Float[Array, "T 3"],
    t: Float[Array, ""],
    max_steer: float = ilqr.IlqrParams().max_steer,
):
    """Logged (x, y, theta, v, delta) at time t: speed and steering from 0.1 s differences."""
    q, _ = interpolate_poses(times, poses, t + STATE_STEP * jnp.arange(3, dtype=poses.dtype))
    s = bicycle.inverse(q, STATE_STEP).states[0]
    return s.at[4].set(jnp.clip(s[4], -max_steer, max_steer))


def _route_at(scene: Scene, tau):
    tau = jnp.minimum(tau, scene.t_end)
    q, _ = interpolate_poses(scene.times, scene.ego, jnp.atleast_1d(tau))
    return q


def _project(scene: Scene, p, tau_guess):
    """Route time of the point of the route nearest to p, near tau_guess (segment projection)."""
    a, b = scene.ego[:-1, :2], scene.ego[1:, :2]
    d = b - a
    len2 = jnp.sum(d**2, -1)
    u = jnp.clip(jnp.sum((p[None, :] - a) * d, -1) / jnp.maximum(len2, 1e-12), 0.0, 1.0)
    dist = jnp.linalg.norm(a + u[:, None] * d - p[None, :], axis=-1)
    t0, t1 = scene.times[:-1], scene.times[1:]
    near = (jnp.abs(t0 - tau_guess) <= SEARCH_WINDOW) & (t0 < scene.t_end)
    j = jnp.argmin(jnp.where(near, dist, jnp.inf))
    return t0[j] + u[j] * (t1[j] - t0[j]), dist[j]


def _agents_at(scene: Scene, t: Float[Array, "N"]):
    """World agent boxes (N, A, 5), velocities (N, A, 2), valid (N, A) at the nearest frames."""
    idx = jnp.argmin(jnp.abs(scene.times[None, :] - t[:, None]), axis=-1)
    pose = jnp.moveaxis(scene.agent_pose[:, idx], 0, 1)
    vel = jnp.moveaxis(scene.agent_vel[:, idx], 0, 1)
    valid = jnp.moveaxis(scene.agent_valid[:, idx], 0, 1)
    size = jnp.broadcast_to(scene.agent_size[None], pose.shape[:2] + (2,))
    return jnp.concatenate([pose, size], -1), vel, valid


def _plan_scores(plan, origin, t_now, scene: Scene, config: LoopConfig):
    """NC, TTC, COM of one ego-frame plan (N, 3) issued at world pose `origin` and time t_now."""
    n = plan.shape[0]
    t = t_now + PLAN_DT * jnp.arange(1, n + 1, dtype=plan.dtype)
    boxes, vel, valid = _agents_at(scene, t)
    world = from_ego(plan, origin)
    size = jnp.asarray([config.ego_length, config.ego_width], plan.dtype)
    ego = jnp.concatenate([world, jnp.broadcast_to(size, (n, 2))], -1)
    prev = jnp.concatenate([origin[None, :2], world[:-1, :2]], 0)
    ego_v = (world[:, :2] - prev) / PLAN_DT  # (N, 2) world velocity of each waypoint

    def hits(shift):
        e = ego.at[:, :2].add(shift * ego_v)
        a = boxes.at[..., :2].add(shift * vel)
        return jnp.any(boxes_overlap(e[:, None, :], a) & valid)

    nc = 1.0 - hits(0.0).astype(plan.dtype)
    ttc_hit = jnp.any(jnp.stack([hits(h) for h in TTC_HORIZONS]))
    ttc = 1.0 - ttc_hit.astype(plan.dtype)
    com = hugsim_comfort(plan, "hugsim", PLAN_DT)
    return nc, ttc, com


class _Carry(NamedTuple):
    """``run_episode``'s scan carry."""

    state: Float[Array, "5"]  # bicycle state (x, y, yaw, v, steer)
    tau: Float[Array, ""]  # s, log time of the route point the ego is at
    poses: Float[Array, "S 3"]  # executed poses on the control grid (the ECO history)
    done: Bool[Array, ""]
    sums: Float[Array, "5"]  # sums of step score, nc, ttc, com, and the step count
    ends: Bool[Array, "3"]  # collided, off route, completed
    progress: Float[Array, ""]  # route fraction reached
    segments: Float[Array, "2 5"]  # ``sums`` split by SEGMENTS
    ade: Float[Array, ""]  # m, sum of the steps' plan ADE to the route future


class _Route(NamedTuple):
    """What every step of one episode reads about its route (fixed per episode)."""

    buf_t: Float[Array, "S"]  # s, control grid
    s_start: Float[Array, ""]  # m, route arc length at the start
    s_total: Float[Array, ""]  # m, route length left at the start


def _smoother(config: LoopConfig, weights: Weights):
    """The loop's smoother, ``smooth(plan (N, 3), history (K, 3), mask (K,)) -> (N, 3)``: the
    plan itself (not ``config.use_eco``), ECO with the executed history, or Autoware's QP."""
    if not config.use_eco:
        return lambda plan, hist, mask: plan
    if config.smoother != "eco":
        qp = qp_smoother.PEERS[config.smoother]
        return lambda plan, hist, mask: qp_smoother.autoware_qp(plan, config=qp, dt=PLAN_DT)

    def eco(plan, hist, mask):
        res = refine(plan[None], hist[None], mask[None], config=config.eco, weights=weights)
        return res.poses[0].astype(plan.dtype)

    return eco


def _plan(scene, key, profile, smooth, config, route: _Route, c: _Carry, j):
    """The plan the ego follows at step j: the policy's, the route's, or the emulator's, then
    `smooth`'s (``_smoother``); also the route future (ego frame) and whether it turns."""
    dtype = scene.ego.dtype
    t_now, pose = route.buf_t[j], c.state[:3]
    ahead = _route_at(scene, c.tau + PLAN_DT * jnp.arange(1, config.n + 1, dtype=dtype))
    future = to_ego(ahead, pose)
    turning = is_turning(to_ego(ahead, _route_at(scene, c.tau)[0]))
    if config.policy is not None:
        plan = config.policy(jax.random.fold_in(key, j), pose, t_now, route.buf_t, c.poses, scene)
    elif config.perfect:
        plan = future
    else:
        plan = emulate.emulate_plans(jax.random.fold_in(key, j), future, 1, profile, dt=PLAN_DT)[0]
    hist, mask = history_from_log(route.buf_t, c.poses, t_now, K=config.k, dt=PLAN_DT)
    return smooth(plan, hist, mask), future, turning


def _drive(scene, plan, config, route: _Route, c: _Carry, j):
    """Track `plan` for one control period: the next state, route time, and the step's ends
    (collided, off route, completed, timeout) and route progress."""
    dtype = scene.ego.dtype
    h, t_now = CONTROL_PERIOD, route.buf_t[j]
    res = ilqr.track(plan, c.state[3], c.state[4], dt=PLAN_DT, config=config.tracker)
    nxt = bicycle.step(c.state, res.inputs[0], h)
    max_steer = ilqr.IlqrParams().max_steer
    nxt = nxt.at[4].set(jnp.clip(nxt[4], -max_steer, max_steer))
    tau_n, off = _project(scene, nxt[:2], c.tau + h)
    tau_n = jnp.maximum(tau_n, c.tau)  # progress never goes back
    boxes, _, valid = _agents_at(scene, jnp.atleast_1d(t_now + h))
    me = jnp.concatenate([nxt[:3], jnp.asarray([config.ego_length, config.ego_width], dtype)])
    collided = jnp.any(boxes_overlap(me[None, None], boxes) & valid)
    progress = (jnp.interp(tau_n, scene.times, scene.route_s) - route.s_start) / jnp.maximum(
        route.s_total, 1e-9
    )
    completed = (progress >= COMPLETE) | (route.s_total < 1e-3)
    timeout = t_now + h >= scene.t_end - 1e-6
    return nxt, tau_n, collided, off > OFF_ROUTE, completed, timeout, progress


def _step(scene, key, profile, smooth, config, route: _Route, c: _Carry, j) -> _Carry:
    """One control step of ``run_episode``: plan, score the plan, drive, accumulate."""
    dtype = scene.ego.dtype
    plan, future, turning = _plan(scene, key, profile, smooth, config, route, c, j)
    ade = openloop.ade(plan[:, :2], future[:, :2])
    nc, ttc, com = _plan_scores(plan, c.state[:3], route.buf_t[j], scene, config)
    nxt, tau_n, collided, off_route, completed, timeout, progress = _drive(
        scene, plan, config, route, c, j
    )
    live = ~c.done
    w = live.astype(dtype)
    step_score = nc * (5.0 * ttc + 2.0 * com) / 7.0
    step = jnp.stack([step_score, nc, ttc, com, jnp.ones_like(nc)])
    seg = jnp.stack([turning, ~turning]).astype(dtype)[:, None] * step[None]
    state = jnp.where(live, nxt, c.state)
    later = (jnp.arange(config.max_steps + 1) > j)[:, None] & live
    return _Carry(
        state=state,
        tau=jnp.where(live, tau_n, c.tau),
        poses=jnp.where(later, jnp.broadcast_to(state[:3], c.poses.shape), c.poses),
        done=c.done | collided | off_route | completed | timeout,
        sums=c.sums + w * step,
        ends=jnp.where(live, jnp.stack([collided, off_route, completed]), c.ends),
        progress=jnp.where(live, progress, c.progress),
        segments=c.segments + w * seg,
        ade=c.ade + w * ade,
    )


def _episode(c: _Carry) -> Episode:
    count = jnp.maximum(c.sums[4], 1.0)
    completed = c.ends[2]
    rc = jnp.where(completed, 1.0, jnp.clip(c.progress, 0.0, 1.0))
    return Episode(
        score=rc * c.sums[0] / count,
        rc=rc,
        nc=c.sums[1] / count,
        ttc=c.sums[2] / count,
        com=c.sums[3] / count,
        ade=c.ade / count,
        steps=c.sums[4].astype(jnp.int32),
        collided=c.ends[0],
        off_route=c.ends[1],
        completed=completed,
        poses=c.poses,
        segments=c.segments,
    )


def run_episode(
    scene: Scene,
    key: Array,
    profile: emulate.EmulatorProfile,
    weights: Weights,
    config: LoopConfig,
    t_start: float = 0.0,
) -> Episode:
    """Play one closed-loop episode on one (padded) scene; jit/vmap-able (see Notation).

    Args:
        scene: a padded log (``scene_from_log``).
        key: ``jax.random.key`` of the emulated policy.
        profile: the emulator's noise (ignored when ``config.perfect``).
        weights: ECO weights (used when ``config.use_eco`` and ``config.smoother`` is "eco",
            in place of ``config.eco``'s).
        config: static settings.
        t_start: s, log time of the first step.

    Returns:
        Episode.
    """
    return _run(scene, key, profile, _smoother(config, weights), config, t_start)


def _run(scene, key, profile, smooth, config: LoopConfig, t_start) -> Episode:
    """``run_episode`` with the smoother given as a function (``_smoother``)."""
    dtype = scene.ego.dtype
    steps = config.max_steps
    buf_t = t_start + CONTROL_PERIOD * jnp.arange(steps + 1, dtype=dtype)
    s0 = logged_state(scene.times, scene.ego, jnp.asarray(t_start, dtype))
    tau0, _ = _project(scene, s0[:2], t_start)
    s_start = jnp.interp(tau0, scene.times, scene.route_s)
    s_total = jnp.interp(scene.t_end, scene.times, scene.route_s) - s_start
    route = _Route(buf_t, s_start, s_total)
    carry = _Carry(
        s0, tau0, jnp.broadcast_to(s0[:3], (steps + 1, 3)), jnp.asarray(False),
        jnp.zeros(5, dtype), jnp.zeros(3, bool), jnp.zeros((), dtype), jnp.zeros((2, 5), dtype),
        jnp.zeros((), dtype),
    )  # fmt: skip

    def body(c, j):
        return _step(scene, key, profile, smooth, config, route, c, j), None

    final, _ = jax.lax.scan(body, carry, jnp.arange(steps))
    return _episode(final)


def with_changes(config: LoopConfig, changes: dict) -> LoopConfig:
    """`config` with a ``LOOP_VARIANTS`` entry applied: "preset" names a ``config.PRESETS``
    entry that replaces ``config.eco`` (at its dt, dtype and limits: ``studies.peers.at_study``);
    keys naming a ``RefineConfig`` field ("turn", "guard", ...) then change ``config.eco``, the
    others ``LoopConfig``'s own fields."""
    from .studies.peers import at_study  # studies import this module

    changes = dict(changes)
    base = config.eco
    if "preset" in changes:
        base = at_study(PRESETS[changes.pop("preset")], base)
    eco_fields = {f.name for f in dataclasses.fields(RefineConfig)}
    eco = {k: v for k, v in changes.items() if k in eco_fields}
    own = {k: v for k, v in changes.items() if k not in eco_fields}
    return dataclasses.replace(config, **own, eco=base.replace(**eco))


def _episode_fn(config: LoopConfig, smoothers: tuple):
    """fn(scenes, keys, profile, which) -> Episode (scenes, seeds): the loop of `config` with
    ``smoothers[which]`` (a switch on data: one compile serves every smoother)."""

    def one(scene, key, profile, which):
        def smooth(plan, hist, mask):
            return jax.lax.switch(which, smoothers, plan, hist, mask)

        return _run(scene, key, profile, smooth, config, 0.0)

    # scenes x seeds in one call: vmap over seeds inside, scenes outside
    inner = jax.vmap(one, in_axes=(None, 0, None, None))
    return jax.jit(jax.vmap(inner, in_axes=(0, None, None, None)))


def _programs(config: LoopConfig, variants: dict, weights: Weights | None) -> list:
    """The table's compiled programs: [(fn, [(variant, its LoopConfig)])]. The variants that
    change only the smoother (``SMOOTHER_KEYS``) share one program (``_episode_fn``); any
    other gets its own."""
    shared, alone, smoother = [], [], {}
    for variant, changes in variants.items():
        cfg = with_changes(config, changes)
        own = weights is None or "preset" in changes  # a preset keeps its own weights
        smoother[variant] = _smoother(cfg, cfg.eco.weights if own else weights)
        (shared if set(changes) <= SMOOTHER_KEYS else alone).append((variant, cfg))
    groups = ([(config, shared)] if shared else []) + [(cfg, [(v, cfg)]) for v, cfg in alone]
    return [
        (_episode_fn(common, tuple(smoother[v] for v, _ in members)), members)
        for common, members in groups
    ]


def scaled_profile(scale: float) -> emulate.EmulatorProfile:
    """EmulatorProfile() with every noise magnitude multiplied by `scale` (shape fields kept)."""
    p = emulate.EmulatorProfile()
    return p._replace(
        lon_std=p.lon_std * scale,
        lat_std=p.lat_std * scale,
        lon_jitter=p.lon_jitter * scale,
        lat_jitter=p.lat_jitter * scale,
        heading_std=p.heading_std * scale,
    )


def moving_logs(logs: list[Log], min_route: float = MIN_ROUTE) -> list[Log]:
    """The logs whose ego route is at least `min_route` metres long (parked scenes dropped)."""
    out = []
    for g in logs:
        length = np.sum(np.linalg.norm(np.diff(np.asarray(g.ego_pose)[:, :2], axis=0), axis=-1))
        if length >= min_route:
            out.append(g)
    return out


def run_closed_loop_table(
    logs: list[Log],
    *,
    seeds: tuple[int, ...] = (0, 1, 2),
    profiles: dict[str, float] | None = None,
    weights: Weights | None = None,
    config: LoopConfig = LoopConfig(),
    variants: dict[str, dict] | None = None,
) -> list[dict]:
    """Closed loop on every moving log, per variant (raw plans, ECO's variants, Autoware's QP
    smoother) and profile.

    All scenes and seeds of one (variant, profile) cell run in one jitted, vmapped call. The
    variants that change only the smoother compile once together (the smoother is a switch on
    data, ``_programs``); the profile is data.

    Args:
        logs: loaded logs with agents (e.g. ``data.io.load_logs(dir, "nuscenes_*.npz")``);
            logs with a route shorter than ``MIN_ROUTE`` are skipped.
        seeds: emulator seeds; each seed is one episode per scene.
        profiles: name -> noise scale of ``EmulatorProfile()`` (default ``PROFILES``).
        weights: ECO weights of the ECO rows that are not a preset (None: ``config.eco``'s); a
            preset row ("eco:<name>") refines with its preset's own weights.
        config: closed-loop settings; each variant replaces some of its fields.
        variants: name -> field changes (``with_changes``) (default: the ``DEFAULT_VARIANTS`` of
            ``LOOP_VARIANTS``: raw, "eco:<name>" for every ``config.PRESETS`` entry,
            paper+guard, the two QP forms); "eco" keeps `config.eco`'s options.

    Returns:
        One dict per (profile, variant) with the mean and std over seeds of the per-seed means
        over scenes of score, rc, nc, ttc, com and ade (m); per segment ("turning",
        "straight") the mean per step over every step played there (score, nc, ttc, com; std
        over seeds) and the step count; plus counts, collisions and wall time.
    """
    import time

    profiles = PROFILES if profiles is None else profiles
    variants = {v: LOOP_VARIANTS[v] for v in DEFAULT_VARIANTS} if variants is None else variants
    logs = moving_logs(logs)
    scenes = stack_scenes(logs)
    scenes = Scene(*(jnp.asarray(a) for a in scenes))
    keys = jax.vmap(jax.random.key)(jnp.asarray(seeds))
    rows = []
    for fn, members in _programs(config, variants, weights):
        for which, (variant, cfg) in enumerate(members):
            for name, scale in profiles.items():
                t0 = time.perf_counter()
                ep = fn(scenes, keys, scaled_profile(scale), jnp.asarray(which, jnp.int32))
                ep = Episode(*(np.asarray(a) for a in ep))
                row = {"profile": name, "scale": scale, "variant": variant}
                row.update(_table_row(ep, cfg), wall_s=time.perf_counter() - t0)
                rows.append(row)
    order = list(variants)
    rows.sort(key=lambda r: (list(profiles).index(r["profile"]), order.index(r["variant"])))
    return rows


def _table_row(ep: Episode, cfg: LoopConfig) -> dict:
    """A table row's fields from one cell's (scenes, seeds) episodes."""
    eco = cfg.use_eco and cfg.smoother == "eco"
    row = {"eco": eco, "smoother": cfg.smoother if cfg.use_eco else ""}
    row.update(turn=cfg.eco.turn if eco else "", guard=cfg.eco.guard if eco else "")
    row.update(scenes=ep.score.shape[0], seeds=ep.score.shape[1])
    for f in ("score", "rc", "nc", "ttc", "com", "ade"):
        per_seed = getattr(ep, f).mean(axis=0)  # (seeds,) mean over scenes
        row[f] = float(per_seed.mean())
        row[f + "_std"] = float(per_seed.std())
    row.update(_segment_means(ep.segments))
    row["collisions"] = int(ep.collided.sum())
    row["off_route"] = int(ep.off_route.sum())
    row["completed"] = float(ep.completed.mean())
    return row


def _segment_means(segments: np.ndarray) -> dict:
    """Per-step means on turning / straight steps from (scenes, seeds, 2, 5) segment sums."""
    out = {}
    per_seed = segments.sum(axis=0)  # (seeds, 2, 5)
    pooled = per_seed.sum(axis=0)  # (2, 5)
    for i, seg in enumerate(SEGMENTS):
        count = pooled[i, 4]
        out[f"{seg}_steps"] = int(count)
        seed_means = per_seed[:, i, :4] / np.maximum(per_seed[:, i, 4:5], 1.0)
        for j, f in enumerate(("score", "nc", "ttc", "com")):
            out[f"{seg}_{f}"] = float(pooled[i, j] / max(count, 1.0))
            out[f"{seg}_{f}_std"] = float(seed_means[:, j].std())
    return out


def format_table(rows: list[dict]) -> str:
    """Plain-text table of ``run_closed_loop_table`` rows (mean +/- std over seeds)."""
    wp = max([9] + [len(str(r["profile"])) + 2 for r in rows])  # a policy name can be long
    wv = max([13] + [len(str(r["variant"])) + 2 for r in rows])
    head = f"{'profile':<{wp}}{'variant':<{wv}}{'HD-score':>16}{'RC':>16}{'NC':>16}{'TTC':>16}"
    head += f"{'COM':>16}{'ADE m':>16}{'turn step':>11}{'turn COM':>10}{'n':>6}{'str. step':>11}"
    head += f"{'str. COM':>10}{'n':>6}{'coll':>6}{'off':>5}{'wall s':>8}"
    lines = [head, "-" * len(head)]
    for r in rows:
        cells = "".join(
            f"{r[f]:>9.3f} +/-{r[f + '_std']:.3f}"
            for f in ("score", "rc", "nc", "ttc", "com", "ade")
        )
        segs = "".join(
            f"{r[seg + '_score']:>11.3f}{r[seg + '_com']:>10.3f}{r[seg + '_steps']:>6d}"
            for seg in SEGMENTS
        )
        lines.append(
            f"{r['profile']:<{wp}}{r['variant']:<{wv}}{cells}{segs}"
            f"{r['collisions']:>6}{r['off_route']:>5}{r['wall_s']:>8.1f}"
        )
    lines.append(
        "HD-score = RC * mean_t NC (5 TTC + 2 COM) / 7; no drivable-area term (no map in the logs)."
    )
    lines.append(
        "turn / str. step: mean step score NC (5 TTC + 2 COM) / 7 over the steps played on turning"
        f" / straight segments (route heading leaves +-{TURN_HEADING:g} rad within the plan"
        " horizon); n: those steps."
    )
    lines.append(
        "ADE m: mean over steps of the followed plan's ADE to the logged route's future (m)."
    )
    return "\n".join(lines)


class BurdenReplay(NamedTuple):
    """Controller burdens of emulated plans and of each method's smoothing of them, paired on
    real windows (numpy, P plans).

    Attributes:
        base: ``control.burden.Burden`` of the emulated plans, (P,) fields.
        methods: name -> ``Burden`` of that method's plans ("eco": ECO with the replay's
            options, "eco:<preset>", the QP forms: ``studies.peers.side_by_side``).
        speed: (P,) m/s, the logged speed of each pair's state.
        ade: name -> (P,) m, ADE to the recorded future of the base plans ("base") and of each
            method's.
        ms_per_plan: name -> warm ms per plan of each method (``studies.timing``).
        plans: name -> (P, N, 3) the plans tracked ("base" and each method's).
        future: (P, N, 3) the recorded future of each plan's window.
    """

    base: burden.Burden
    methods: dict
    speed: np.ndarray
    ade: dict
    ms_per_plan: dict
    plans: dict
    future: np.ndarray

    @property
    def eco(self) -> burden.Burden:
        """The "eco" method's burdens (ECO with the replay's ``eco`` options)."""
        return self.methods["eco"]


def _replay_windows(logs: list[Log], *, n: int, k: int, stride: float):
    """(history, mask, future, logged state) of every window of every log (numpy)."""
    hist, mask, fut, state = [], [], [], []
    for g in logs:
        w = windows_from_log(g.times, g.ego_pose, K=k, N=n, dt=PLAN_DT, stride=stride)
        times, poses = jnp.asarray(g.times), jnp.asarray(g.ego_pose)
        state.append(np.asarray(jax.vmap(lambda t: logged_state(times, poses, t))(w.t_now)))  # noqa: B023
        hist.append(np.asarray(w.history))
        mask.append(np.asarray(w.history_mask))
        fut.append(np.asarray(w.future))
    return tuple(np.concatenate(a) for a in (hist, mask, fut, state))


def burden_replay(
    logs: list[Log],
    *,
    seed: int = 0,
    samples: int = 4,
    scale: float = 1.0,
    n: int = 6,
    k: int = 2,
    stride: float = PLAN_DT,
    control_period: float = CONTROL_PERIOD,
    eco: RefineConfig = RefineConfig(dt=PLAN_DT),
    methods: dict | None = None,
) -> BurdenReplay:
    """The paper's controller-burden replay on real windows with emulated plans.

    Every window of every log (``windows_from_log``, period ``PLAN_DT``) gets `samples` emulated
    plans; each is smoothed by every method (ECO with the window's logged history, Autoware's
    QP smoother), and all are tracked from the logged state (``logged_state``) by HUGSIM's iLQR.

    Args:
        logs: loaded logs.
        seed: emulator seed.
        samples: emulated plans per window.
        scale: emulator noise scale (``scaled_profile``).
        n: plan waypoints N.
        k: history poses K.
        stride: seconds between windows.
        control_period: how long the first input is held, seconds.
        eco: the ECO options of the "eco" method (their ``dt`` must be ``PLAN_DT``).
        methods: name -> ``RefineConfig`` or ``qp_smoother.AutowareQPConfig`` (default
            ``studies.peers.side_by_side(eco)``: "eco", "eco:<preset>", the two QP forms).

    Returns:
        BurdenReplay with P = windows x samples plans.
    """
    from .studies import peers

    hist, mask, fut, state = _replay_windows(logs, n=n, k=k, stride=stride)
    plans = emulate.emulate_batch(
        jax.random.key(seed), jnp.asarray(fut), samples, scaled_profile(scale), dt=PLAN_DT
    )
    plans = np.asarray(plans).reshape(-1, n, 3)
    rep = lambda a: np.repeat(a, samples, axis=0)  # noqa: E731
    hist, mask, state, fut = rep(hist), rep(mask), rep(state), rep(fut)
    methods = peers.side_by_side(eco, dt=PLAN_DT) if methods is None else methods
    dtype = jnp.asarray(state).dtype
    v, d = jnp.asarray(state[:, 3], dtype), jnp.asarray(state[:, 4], dtype)
    track = jax.jit(
        jax.vmap(
            functools.partial(burden.controller_burden, dt=PLAN_DT, control_period=control_period)
        )
    )

    def to_np(p):
        return burden.Burden(*(np.asarray(a) for a in track(jnp.asarray(p, dtype), v, d)))

    tracked, burdens, ms = {"base": plans}, {}, {}
    for name, method in methods.items():
        run = peers.apply(method, plans, hist, mask, dt=PLAN_DT)
        tracked[name], ms[name] = np.asarray(run.poses), run.ms_per_plan
        burdens[name] = to_np(tracked[name])
    ade = {name: np.asarray(openloop.ade(p, fut)) for name, p in tracked.items()}
    speed = np.asarray(state[:, 3])
    return BurdenReplay(to_np(plans), burdens, speed, ade, ms, tracked, fut)


def format_burden(rep: BurdenReplay) -> str:
    """Plain-text tables of a ``burden_replay``: every method against the base plans, on all
    windows and on the moving ones (> 1 m/s)."""
    head = f"{'method':<20}{'tracker cost':>13}{'change':>9}{'lower':>7}{'steer sat.':>11}"
    head += f"{'1st-input m':>12}{'waypoint m':>11}{'ADE m':>8}{'ms/plan':>9}"
    lines = []
    for label, keep in (
        ("all windows", np.ones(rep.speed.shape, bool)),
        ("moving > 1 m/s", rep.speed > 1.0),
    ):
        base = burden.Burden(*(a[keep] for a in rep.base))
        lines += [f"controller burden, {label}: {int(keep.sum())} plans", head, "-" * len(head)]
        lines.append(_burden_line("base", burden.summarize(base, base), "base", rep, keep))
        for name, b in rep.methods.items():
            s = burden.summarize(base, burden.Burden(*(a[keep] for a in b)))
            lines.append(_burden_line(name, s, "eco", rep, keep))
    lines.append(
        "tracker cost: iLQR objective; change / lower: mean against the base plans, share of "
        "plans it lowers; steer sat.: share of inputs at the steer-rate limit;"
    )
    lines.append(
        f"1st-input m: error after {CONTROL_PERIOD:g} s; waypoint m: the input held "
        f"{PLAN_DT:g} s vs waypoint 0; ADE m: to the recorded future; ms/plan: warm."
    )
    return "\n".join(lines)


def _burden_line(name: str, s: dict, side: str, rep: BurdenReplay, keep) -> str:
    """A row of ``format_burden``; `side` ("base" or "eco") picks a side of ``summarize``."""
    change = "" if side == "base" else f"{s['cost_change'] * 100:+.1f}%"
    lower = "" if side == "base" else f"{s['cost_lower_fraction'] * 100:.0f}%"
    ms = rep.ms_per_plan.get(name)
    return (
        f"{name:<20}{s['cost_' + side]:>13.2f}{change:>9}{lower:>7}"
        f"{s['saturation_' + side] * 100:>10.1f}%{s['first_error_' + side]:>12.3f}"
        f"{s['waypoint_error_' + side]:>11.3f}{float(np.mean(rep.ade[name][keep])):>8.3f}"
        f"{'-' if ms is None else f'{ms:.3f}':>9}"
    )
