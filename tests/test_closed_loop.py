"""closed_loop: route projection, plan scores on hand-built scenes, history buffer, real runs."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eco_jax import closed_loop as cl
from eco_jax import emulate, history_from_log, qp_smoother, refine
from eco_jax.config import PRESETS
from eco_jax.cost import Weights
from eco_jax.data.io import Log

from . import helpers

SPEED = 8.0  # m/s of the synthetic straight log


def _straight_log(agents=()):
    """10 s at 10 Hz driving along +x at SPEED; agents = (x, y, theta, vx, vy, length, width)."""
    t = np.arange(101) * 0.1
    ego = np.stack([SPEED * t, 0 * t, 0 * t], -1)
    ap, av, asz = [], [], []
    for x, y, th, vx, vy, ln, wd in agents:
        ap.append(np.stack([x + vx * t, y + vy * t, th + 0 * t], -1))
        av.append(np.ones_like(t, bool))
        asz.append([ln, wd])
    a = len(agents)
    ap = np.asarray(ap).reshape(a, len(t), 3)
    av = np.asarray(av, bool).reshape(a, len(t))
    return Log("straight", t, ego, np.ones_like(t, bool), ap, av, np.asarray(asz).reshape(a, 2), {})


def _scene(agents=()):
    return cl.Scene(*(jnp.asarray(a) for a in cl.scene_from_log(_straight_log(agents))))


def test_scene_padding():
    log = _straight_log([(20.0, 3.0, 0.0, 0.0, 0.0, 4.0, 2.0)])
    sc = cl.scene_from_log(log, length=120, agents=3)
    assert sc.times.shape == (120,) and sc.agent_pose.shape == (3, 120, 3)
    assert np.all(np.diff(sc.times) > 0)
    np.testing.assert_array_equal(sc.ego[101:], np.repeat(log.ego_pose[-1:], 19, 0))
    assert not sc.agent_valid[1:].any() and sc.agent_valid[0].all()
    np.testing.assert_allclose(sc.route_s[100], SPEED * 10.0)
    np.testing.assert_allclose(sc.agent_vel[0], 0.0, atol=1e-9)


def test_project_on_straight_route():
    sc = _scene()
    proj = jax.jit(cl._project)
    tau, off = proj(sc, jnp.array([20.0, 1.5]), 2.0)  # 20 m along, 1.5 m to the left
    np.testing.assert_allclose([tau, off], [20.0 / SPEED, 1.5], atol=1e-9)
    tau, off = proj(sc, jnp.array([41.0, -3.0]), 5.0)
    np.testing.assert_allclose([tau, off], [41.0 / SPEED, 3.0], atol=1e-9)


@pytest.mark.parametrize(
    "agent, nc, ttc",
    [
        (None, 1.0, 1.0),
        ((12.0, 0.0, 0.0, 0.0, 0.0, 4.0, 1.8), 0.0, 0.0),  # parked on waypoint 2 (t = 1.5 s)
        # parked 6 m past the last waypoint: only the 1 s constant-velocity look-ahead reaches it
        ((30.0, 0.0, 0.0, 0.0, 0.0, 4.0, 1.8), 1.0, 0.0),
        ((8.0, 5.0, 0.0, 0.0, 0.0, 4.0, 1.8), 1.0, 1.0),  # parked 5 m to the side
        # oncoming at 8 m/s: 14 m apart at the last waypoint (3 s), 2 m of overlap at 3 s + 1 s;
        # an agent frozen at its 3 s pose would be missed (6 m gap), so its velocity is used
        ((62.0, 0.0, np.pi, -8.0, 0.0, 4.0, 1.8), 1.0, 0.0),
    ],
)
def test_plan_scores_hand_built(agent, nc, ttc):
    sc = _scene([] if agent is None else [agent])
    plan = jnp.asarray(helpers.arc(6, speed=SPEED, yaw_rate=0.0))  # waypoints at 4, 8, .. 24 m
    scores = jax.jit(cl._plan_scores, static_argnums=4)(
        plan, jnp.zeros(3), 0.0, sc, cl.LoopConfig()
    )
    np.testing.assert_allclose(scores, [nc, ttc, 1.0])


def test_history_buffer_matches_history_from_log(x64):
    # the loop keeps executed poses in a fixed buffer whose future rows hold the current pose;
    # history_from_log on it must give the executed poses 0.5 s and 1 s ago in the current frame
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal([2.0, 0.1, 0.02], 0.1, (9, 3)), axis=0)
    times = 0.25 * np.arange(9)
    hist = jax.jit(lambda b, t: history_from_log(times, b, t, K=2, dt=0.5))
    for j in (0, 1, 3, 6):
        buf = poses.copy()
        buf[j + 1 :] = poses[j]
        got, mask = hist(jnp.asarray(buf), times[j])
        np.testing.assert_array_equal(mask, [j >= 4, j >= 2])
        for row, back in ((0, 4), (1, 2)):
            if j >= back:
                d = poses[j - back] - poses[j]
                c, s_ = np.cos(poses[j, 2]), np.sin(poses[j, 2])
                want = [c * d[0] + s_ * d[1], -s_ * d[0] + c * d[1], d[2]]
                np.testing.assert_allclose(got[row], want, atol=1e-12)


def test_format_table():
    row = {f: 0.5 for f in ("score", "rc", "nc", "ttc", "com")}
    row.update({f + "_std": 0.1 for f in ("score", "rc", "nc", "ttc", "com")})
    row.update(profile="default", variant="paper+guard", eco=True, collisions=0, off_route=1)
    row.update(wall_s=2.0, ade=1.25, ade_std=0.125)
    for seg in cl.SEGMENTS:
        row.update({f"{seg}_{f}": 0.25 for f in ("score", "nc", "ttc", "com")})
        row[f"{seg}_steps"] = 7
    qp = dict(row, variant="autoware_qp_pinned", ade=0.75)
    text = cl.format_table([row, qp])
    assert "HD-score" in text and "default" in text and "drivable" in text
    assert "paper+guard" in text and "turn step" in text and "str. COM" in text
    lines = text.splitlines()
    assert "ADE m" in lines[0] and "1.250 +/-0.125" in lines[2] and "0.750 +/-0.125" in lines[3]
    assert lines[3].split()[:2] == ["default", "autoware_qp_pinned"]  # the long name fits


def test_loop_variants_have_every_preset_and_both_qp_forms():
    base = cl.LoopConfig()
    for name, preset in PRESETS.items():
        assert f"eco:{name}" in cl.DEFAULT_VARIANTS
        cfg = cl.with_changes(base, cl.LOOP_VARIANTS[f"eco:{name}"])
        assert cfg.use_eco and cfg.smoother == "eco"
        assert cfg.eco == preset.replace(dt=cl.PLAN_DT, dtype=base.eco.dtype)
    for name in qp_smoother.PEERS:
        assert name in cl.DEFAULT_VARIANTS
        cfg = cl.with_changes(base, cl.LOOP_VARIANTS[name])
        assert cfg.use_eco and cfg.smoother == name
    # an ECO row after a QP one: the smoother is reset, the loop's own ECO options kept
    qp = dataclasses.replace(
        base, use_eco=True, smoother="autoware_qp", eco=base.eco.replace(turn="none")
    )
    cfg = cl.with_changes(qp, cl.LOOP_VARIANTS["paper+guard"])
    assert cfg.smoother == "eco" and (cfg.eco.turn, cfg.eco.guard) == ("paper", "deficit")
    assert cl.with_changes(qp, cl.LOOP_VARIANTS["eco"]).eco.turn == "none"
    with pytest.raises(ValueError, match="smoother"):
        cl.LoopConfig(smoother="osqp")


@pytest.mark.slow
def test_smoothers_are_the_plan_eco_and_autoware_qp(x64):
    plan = jnp.asarray(helpers.random_walk(6, seed=1, step=4.0, jitter=1.0))
    hist = jnp.asarray([[-8.0, 0.3, 0.0], [-4.0, 0.1, 0.0]])
    mask = jnp.asarray([True, True])
    w = Weights(w_s=2.0)
    raw = cl._smoother(cl.LoopConfig(), w)(plan, hist, mask)
    np.testing.assert_array_equal(raw, plan)
    for name, qp in qp_smoother.PEERS.items():
        got = cl._smoother(cl.LoopConfig(use_eco=True, smoother=name), w)(plan, hist, mask)
        np.testing.assert_array_equal(got, qp_smoother.autoware_qp(plan, config=qp, dt=0.5))
        assert not np.allclose(got, plan)
    got = cl._smoother(cl.LoopConfig(use_eco=True), w)(plan, hist, mask)
    want = refine(plan[None], hist[None], mask[None], weights=w).poses[0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


def _noisy_policy(key, pose, t_now, buf_t, poses, scene):
    """A policy hook whose plan depends only on its key: SPEED along the ego's x axis, seeded
    noise on every coordinate."""
    del pose, t_now, buf_t, poses, scene
    i = jnp.arange(1, 7, dtype=jnp.float64)
    straight = jnp.stack([SPEED * 0.5 * i, 0.0 * i, 0.0 * i], -1)
    return straight + jax.random.normal(key, (6, 3)) * jnp.asarray([[0.6, 0.5, 0.1]])


def _route_future_ade(plans, poses):
    """numpy: mean over steps of the plans' ADE to the straight log's route future, seen from
    each executed pose (route time = x / SPEED on this route)."""
    out = []
    for plan, (x, y, th) in zip(plans, poses, strict=True):
        ahead = SPEED * (x / SPEED + 0.5 * np.arange(1, 7))  # route points (ahead, 0)
        dx, dy = ahead - x, -y
        ego = np.stack([np.cos(th) * dx + np.sin(th) * dy, -np.sin(th) * dx + np.cos(th) * dy], -1)
        out.append(np.linalg.norm(np.asarray(plan)[:, :2] - ego, axis=-1).mean())
    return float(np.mean(out))


@pytest.mark.slow
def test_autoware_qp_in_the_loop(x64):
    """The QP rows share one compiled program with raw and ECO; a QP episode is deterministic,
    differs from raw, ECO and the pinned form, and is the loop of a policy that smooths its own
    plans with ``qp_smoother.autoware_qp``; its ADE is recomputed from the executed poses."""
    steps = 6
    cfg = cl.LoopConfig(max_steps=steps, policy=_noisy_policy)
    names = ("raw", "paper", "autoware_qp", "autoware_qp_pinned")
    ((fn, members),) = cl._programs(cfg, {v: cl.LOOP_VARIANTS[v] for v in names}, None)
    assert [v for v, _ in members] == list(names)
    sc = _scene()
    scenes = cl.Scene(*(a[None] for a in sc))
    keys = jax.vmap(jax.random.key)(jnp.arange(2))
    profile = emulate.EmulatorProfile()

    def run(i):
        return cl.Episode(*(np.asarray(a)[0] for a in fn(scenes, keys, profile, jnp.asarray(i))))

    eps = {v: run(i) for i, v in enumerate(names)}
    qp = eps["autoware_qp"]
    for f, a in zip(cl.Episode._fields, run(2), strict=True):
        np.testing.assert_array_equal(a, getattr(qp, f), err_msg=f)
    for other in ("raw", "paper", "autoware_qp_pinned"):
        assert np.abs(qp.poses - eps[other].poses).max() > 1e-3, other
        assert np.all(qp.ade != eps[other].ade), other
    assert np.all(qp.steps == steps)

    def smoothing_policy(*args):
        return qp_smoother.autoware_qp(_noisy_policy(*args), config=qp_smoother.END_FREE, dt=0.5)

    own = dataclasses.replace(cfg, policy=smoothing_policy)
    ref = jax.jit(jax.vmap(lambda k: cl.run_episode(sc, k, profile, Weights(), own)))(keys)
    for f in ("poses", "score", "com", "ade"):
        np.testing.assert_allclose(np.asarray(getattr(ref, f)), getattr(qp, f), rtol=0, atol=1e-9)
    for s, key in enumerate(keys):
        plans = [smoothing_policy(jax.random.fold_in(key, j), *[None] * 5) for j in range(steps)]
        want = _route_future_ade(plans, qp.poses[s, :steps])
        np.testing.assert_allclose(qp.ade[s], want, rtol=1e-9)
        raw = [_noisy_policy(jax.random.fold_in(key, j), *[None] * 5) for j in range(steps)]
        want = _route_future_ade(raw, eps["raw"].poses[s, :steps])
        np.testing.assert_allclose(eps["raw"].ade[s], want, rtol=1e-9)


def test_is_turning_is_a_heading_threshold():
    f = np.zeros((3, 6, 3))
    f[1, 3, 2] = cl.TURN_HEADING  # inclusive bound
    f[2, :, 2] = -0.5 * cl.TURN_HEADING + np.array([0, 0, 0, 0, 0, 2 * np.pi])  # wrapped
    np.testing.assert_array_equal(cl.is_turning(f), [False, True, False])


def test_segment_means_pool_steps_over_scenes_and_seeds():
    seg = np.zeros((2, 3, 2, 5))  # (scenes, seeds, turning / straight, fields)
    seg[0, :, 0] = [1.0, 2.0, 2.0, 1.0, 2.0]  # 2 turning steps of score 0.5 per seed
    seg[1, :, 1] = [3.0, 4.0, 4.0, 0.0, 4.0]  # 4 straight steps of score 0.75 per seed
    out = cl._segment_means(seg)
    assert out["turning_steps"] == 6 and out["straight_steps"] == 12
    assert out["turning_score"] == pytest.approx(0.5) and out["straight_score"] == 0.75
    assert out["turning_com"] == 0.5 and out["straight_com"] == 0.0
    assert out["turning_score_std"] == 0.0


@functools.cache
def _perfect_fn():
    cfg = cl.LoopConfig(perfect=True)
    return jax.jit(
        lambda s: cl.run_episode(s, jax.random.key(0), emulate.EmulatorProfile(), Weights(), cfg)
    )


@pytest.mark.slow
def test_perfect_policy_completes_real_scene(x64):
    # a noise-free policy (the logged route itself) on a real nuScenes scene with 23 agents
    (log,) = helpers.real_logs("nuscenes_scene-0061.npz")
    sc = cl.Scene(*(jnp.asarray(a) for a in cl.scene_from_log(log)))
    ep = _perfect_fn()(sc)
    assert bool(ep.completed) and not bool(ep.collided) and not bool(ep.off_route)
    np.testing.assert_allclose([ep.rc, ep.com, ep.nc, ep.ttc, ep.score], 1.0)
    assert float(ep.ade) == 0.0  # the plan is the route future itself
    # the executed path stays on the logged route
    played = np.asarray(ep.poses)[: int(ep.steps) + 1, :2]
    route = np.asarray(log.ego_pose)[:, :2]
    dist = np.min(np.linalg.norm(played[:, None] - route[None], axis=-1), axis=1)
    assert dist.max() < 1.0
    # turning / straight segments split the steps; their sums are the episode's
    seg = np.asarray(ep.segments)
    assert seg[:, 4].sum() == int(ep.steps) and seg[0, 4] > 0 and seg[1, 4] > 0
    np.testing.assert_allclose(seg[:, 1:4].sum(0) / int(ep.steps), [ep.nc, ep.ttc, ep.com])
    # recount: the logged route at the step times (the perfect policy stays on it, tau ~ t)
    t = cl.CONTROL_PERIOD * np.arange(int(ep.steps))
    theta = np.unwrap(np.asarray(log.ego_pose)[:, 2])
    ahead = [np.interp(tj + 0.5 * np.arange(1, 7), log.times, theta) for tj in t]
    now = np.interp(t, log.times, theta)
    turning = np.abs(np.asarray(ahead) - now[:, None]).max(-1) >= cl.TURN_HEADING
    assert abs(int(turning.sum()) - int(seg[0, 4])) <= 2
