"""Learned plans for the studies' windows: ``plans_for(inputs, name, ...)`` (W, S, N, 3).

Names: a shipped policy (``checkpoint.SHIPPED``: "mlp", "mlp_small", "flow", "flow_small"), or
a checkpoint path; a flow policy takes its Euler step count after "@" ("flow@5"). ``LAW_ARMS``
lists the deficit-law arms: each family at each of ``models.SAMPLER_STEPS``.

The studies' windows (``studies.StudyInputs``) come from logs concatenated in order, log j's
clock shifted by j LOG_TIME_OFFSET; the features of a window are recomputed from log j at its
local time, so the policies see their own K_F-pose history and the agents, whatever the
studies' K.
"""

import numpy as np

from .checkpoint import load_policy
from .features import state_features
from .fit import Policy, predict
from .models import SAMPLER_STEPS

LOG_TIME_OFFSET = 1e6  # s: as ``studies.paper`` separates the logs' clocks
LAW_ARMS = ("mlp", "mlp_small") + tuple(
    f"{name}@{s}" for name in ("flow", "flow_small") for s in SAMPLER_STEPS
)


def parse_name(name: str) -> tuple[str, int | None]:
    """ "flow@5" -> ("flow", 5); "mlp" -> ("mlp", None).

    Raises:
        ValueError: the step count after "@" is not an integer >= 1.
    """
    base, sep, steps = str(name).partition("@")
    if not sep:
        return base, None
    if not steps.isdigit() or int(steps) < 1:
        raise ValueError(f"name: steps after '@' must be an integer >= 1, got {name!r}")
    return base, int(steps)


def window_logs(t_now) -> tuple[np.ndarray, np.ndarray]:
    """(W,) log index j and local log time of each study window from its shifted time."""
    t_now = np.asarray(t_now, float)
    j = np.floor(t_now / LOG_TIME_OFFSET).astype(int)
    return j, t_now - j * LOG_TIME_OFFSET


def policy_features(policy: Policy, logs, t_now, origin) -> np.ndarray:
    """(W, F) features of study windows (shifted times `t_now`, origins (W, 3)) from `logs`.

    Raises:
        ValueError: a window points at a log index outside `logs`.
    """
    j, local = window_logs(t_now)
    origin = np.asarray(origin, float)
    if len(j) and (j.min() < 0 or j.max() >= len(logs)):
        raise ValueError(f"logs: windows refer to log {j.max()} but {len(logs)} logs were given")
    cfg = policy.config
    out = np.zeros((len(j), policy.norm.feat_mean.shape[0]))
    for i in np.unique(j):
        rows = np.flatnonzero(j == i)
        out[rows] = state_features(
            logs[i], local[rows], origin[rows], k=cfg.k, a=cfg.agents, dt=cfg.dt
        )
    return out


def plans_for(inputs, name: str, *, logs, key, samples: int, dt: float | None = None) -> np.ndarray:
    """Plans of a learned policy at the studies' windows, shaped like the emulator's.

    Args:
        inputs: ``studies.StudyInputs`` (uses ``t_now``, ``origin``, ``future``), cut from `logs`
            by ``studies.study_inputs(logs, config)``.
        name: a shipped policy name or checkpoint path, "@steps" for a flow ("flow@5").
        logs: the same sequence of ``data.io.Log`` the inputs were cut from (agents, history).
        key: a ``jax.random.key`` (the flow's noise).
        samples: S plans per window (an MLP's S plans are identical).
        dt: the windows' period, seconds; None skips the check.

    Returns:
        (W, S, N, 3) float64 plans in each window's ego frame.

    Raises:
        ValueError: N or dt of the policy differ from the windows', or "@steps" on an MLP.
    """
    base, steps = parse_name(name)
    policy = load_policy(base)
    cfg = policy.config
    n = np.shape(inputs.future)[1]
    if cfg.n != n:
        raise ValueError(f"inputs: windows have N = {n}, policy {name!r} plans N = {cfg.n}")
    if dt is not None and abs(float(dt) - cfg.dt) > 1e-9:
        raise ValueError(f"dt: windows at {dt} s, policy {name!r} plans at {cfg.dt} s")
    if steps is not None and cfg.family != "flow":
        raise ValueError(f"name: {name!r}: '@steps' is only for flow policies")
    feats = policy_features(policy, logs, inputs.t_now, inputs.origin)
    plans = predict(policy, feats, key, samples=samples, steps=steps)
    return np.asarray(plans, np.float64)
