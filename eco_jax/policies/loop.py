"""A learned policy as the plan source of the log-replay closed loop (jit-able, one state).

Notation: as ``features`` (module Notation), for the simulated ego of ``closed_loop``: the
history h_-k = executed pose at t - k dt (``data.logs.history_from_log`` on the executed-pose
buffer), the agents = the scene's logged agents at their nearest frames to t, t - dt, t - 2 dt
(present within ``features.FRAME_TOL``). ``features.state_features`` is the numpy reference
(tests check the two agree on logged states).

``closed_loop_policy(policy)`` returns ``plan_fn(key, pose, t_now, buf_t, poses, scene) -> (N, 3)``,
the hook a ``closed_loop.LoopConfig(policy=...)`` field would call in place of the emulator.
"""

import jax.numpy as jnp

from .._types import Array, Bool, Float
from ..data.logs import history_from_log
from ..frames import to_ego
from . import fit, models
from .features import AGENT_DIM, FRAME_TOL


def _history_block(history, mask, dt):
    m = mask[:, None].astype(history.dtype)
    h = jnp.concatenate([history[:, :2], jnp.cos(history[:, 2:]), jnp.sin(history[:, 2:])], axis=-1)
    speed = jnp.where(mask[-1], jnp.linalg.norm(history[-1, :2]) / dt, 0.0)
    return jnp.concatenate([(h * m).reshape(-1), mask.astype(history.dtype), speed[None]])


def agent_block(
    pose: Float[Array, "3"],
    t_now: Float[Array, ""],
    times: Float[Array, "T"],
    agent_pose: Float[Array, "A T 3"],
    agent_valid: Bool[Array, "A T"],
    agent_size: Float[Array, "A 2"],
    *,
    a: int,
    dt: float,
) -> Float[Array, "D"]:
    """The `a` nearest agents' features at one state (``features`` Notation), D = 11 a."""
    n_ag = agent_pose.shape[0]
    if n_ag < a:  # static shapes: pad with absent agents
        extra = a - n_ag
        agent_pose = jnp.concatenate([agent_pose, jnp.zeros((extra,) + agent_pose.shape[1:])])
        agent_valid = jnp.concatenate([agent_valid, jnp.zeros((extra,) + agent_valid.shape[1:])])
        agent_size = jnp.concatenate([agent_size, jnp.zeros((extra, 2))])
    agent_valid = agent_valid.astype(bool)
    ego, ok = [], []
    for lag in (0.0, dt, 2 * dt):
        t = t_now - lag
        idx = jnp.argmin(jnp.abs(times - t))
        ego.append(to_ego(agent_pose[:, idx], pose))
        ok.append(agent_valid[:, idx] & (jnp.abs(times[idx] - t) <= FRAME_TOL))
    dist = jnp.where(ok[0], jnp.linalg.norm(ego[0][:, :2], axis=-1), jnp.inf)
    order = jnp.argsort(dist, stable=True)[:a]
    p0 = ego[0][order]
    cols = [p0[:, :2], jnp.cos(p0[:, 2:]), jnp.sin(p0[:, 2:]), agent_size[order]]
    for e, o in zip(ego[1:], ok[1:], strict=True):
        cols.append(jnp.where(o[order][:, None], e[order][:, :2], p0[:, :2]))
    block = jnp.concatenate(cols + [jnp.ones((a, 1), p0.dtype)], axis=-1)
    assert block.shape == (a, AGENT_DIM)
    return jnp.where(ok[0][order][:, None], block, 0.0).reshape(-1)


def closed_loop_policy(policy: fit.Policy, *, steps: int | None = None):
    """The plan source hook of the closed loop for a learned policy (one plan per step).

    Args:
        policy: a Policy (``checkpoint.load_policy``).
        steps: the flow's Euler steps (default the policy's ``sampler_steps``).

    Returns:
        ``plan_fn(key, pose, t_now, buf_t, poses, scene) -> (N, 3)``: the plan in the ego frame
        of the simulated `pose` (3,) at time `t_now`, from the executed poses `poses` (M, 3) at
        times `buf_t` (M,) and a ``closed_loop.Scene``.
    """
    cfg = policy.config
    steps = cfg.sampler_steps if steps is None else int(steps)

    def plan_fn(key, pose, t_now, buf_t, poses, scene):
        f = features_at(policy, pose, t_now, buf_t, poses, scene)
        c = fit.normalise_features(policy.norm, f[None])
        if cfg.family == "mlp":
            y = models.mlp_apply(policy.params, c)[:, None]
        else:
            y = models.sample_flow(policy.params, c, key, samples=1, steps=steps)
        plan = y[0, 0] * policy.norm.plan_std + policy.norm.plan_mean  # (D,): same rank
        plan = plan.reshape(cfg.n, 3).astype(poses.dtype)
        theta = (plan[:, 2:] + jnp.pi) % (2 * jnp.pi) - jnp.pi
        return jnp.concatenate([plan[:, :2], theta], axis=-1)

    return plan_fn


def features_at(policy: fit.Policy, pose, t_now, buf_t, poses, scene) -> Array:
    """(F,) the features ``closed_loop_policy`` computes at one state (for checks)."""
    cfg = policy.config
    hist, mask = history_from_log(buf_t, poses, t_now, K=cfg.k, dt=cfg.dt)
    agents = agent_block(
        pose, t_now, scene.times, scene.agent_pose, scene.agent_valid, scene.agent_size,
        a=cfg.agents, dt=cfg.dt,
    )  # fmt: skip
    return jnp.concatenate([_history_block(hist, mask, cfg.dt), agents])
