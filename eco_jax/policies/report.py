"""The held-out report: each learned policy on the evaluation scenes, raw and after each method.

Notation (W windows of the evaluation scenes' recording vehicle, S plans each)

    ADE / FDE      mean over plans of ``metrics.ade`` / ``fde`` against the recorded future (m)
    minADE         mean over windows of the best of the S samples' ADE (m)
    deficit        mean ``metrics.deficit`` (limits "paper", studies' history K)
    COM            mean ``metrics.hugsim_comfort`` (limits "hugsim")
    collision      fraction of plans with a waypoint whose ego box (4.0 x 1.8 m) overlaps a
                   logged agent of its frame (``metrics.waypoint_collisions``)
    ms/plan        warm milliseconds per plan of the method's call (``studies.timing``)
Methods (``studies.peers.side_by_side``): "raw" (the policy's plans), "eco" (``refine`` with
the report's options: by default the paper's weights, history + pinned end, LM), one
"eco:<name>" row per ``config.PRESETS`` entry (``studies.peers``), and Autoware's QP smoother
end free / end pinned (``qp_smoother.PEERS``). A "recorded" policy scores the recorded futures
themselves (the floor of every column, and how far each method moves a plan that is already
right).
"""

import math
from typing import NamedTuple

import jax
import numpy as np

from .. import metrics
from ..config import DEFAULT, RefineConfig
from ..data.logs import windows_from_log
from .features import is_eval_log
from .plans import LOG_TIME_OFFSET, plans_for

COLUMNS = (
    "policy", "method", "ade_m", "fde_m", "min_ade_m", "deficit", "com", "collision",
    "ms_per_plan",
)  # fmt: skip
SCORES = ("ade", "fde", "min_ade", "deficit", "com", "collision", "ms_per_plan")  # score()'s
RAW = "raw"  # the method name of the policy's own plans


class EvalInputs(NamedTuple):
    """Evaluation windows, the fields of ``studies.StudyInputs`` plus agent boxes (numpy).

    Attributes:
        history: (W, K, 3) executed poses, oldest first.
        history_mask: (W, K) bool.
        future: (W, N, 3) recorded futures.
        origin: (W, 3) world pose of each window's ego frame.
        t_now: (W,) s, shifted by log index x LOG_TIME_OFFSET.
        boxes: (W, N, A, 5) agent boxes per waypoint frame.
        boxes_valid: (W, N, A) bool.
    """

    history: np.ndarray
    history_mask: np.ndarray
    future: np.ndarray
    origin: np.ndarray
    t_now: np.ndarray
    boxes: np.ndarray
    boxes_valid: np.ndarray


def eval_inputs(logs, *, k: int, n: int, dt: float, max_windows: int | None = None) -> EvalInputs:
    """Windows (stride dt) of the logs, which must all be evaluation scenes.

    Raises:
        ValueError: a log is not an evaluation scene (it may have been trained on).
    """
    bad = [log.name for log in logs if not is_eval_log(log.name)]
    if bad:
        raise ValueError(f"logs: not evaluation scenes (seen in training): {bad}")
    parts = []
    with jax.enable_x64(True):
        for j, log in enumerate(logs):
            w = windows_from_log(log.times, log.ego_pose, K=k, N=n, dt=dt, stride=dt)
            ab = metrics.agent_boxes_from_log(log, w.t_now, w.origin, n=n, dt=dt)
            t = np.asarray(w.t_now, float) + j * LOG_TIME_OFFSET
            parts.append([w.history, w.history_mask, w.future, w.origin, t, ab.boxes, ab.valid])
    a = max(np.shape(p[5])[2] for p in parts)
    for p in parts:  # pad agents to a common A (absent agents never collide)
        extra = a - np.shape(p[5])[2]
        p[5] = np.pad(np.asarray(p[5]), ((0, 0), (0, 0), (0, extra), (0, 0)))
        p[6] = np.pad(np.asarray(p[6]), ((0, 0), (0, 0), (0, extra)))
    cat = [np.concatenate([np.asarray(p[i]) for p in parts]) for i in range(7)]
    if max_windows is not None:
        cat = [c[:max_windows] for c in cat]
    return EvalInputs(*cat)


def _scores(p, inputs: EvalInputs, h, m, dt: float) -> dict:
    """The Notation's columns of (W, S, N, 3) plans `p` (floats)."""
    g = inputs.future[:, None]
    ade = np.asarray(metrics.ade(p, g))
    hit = metrics.waypoint_collisions(p, inputs.boxes[:, None], inputs.boxes_valid[:, None])
    return {
        "ade": float(ade.mean()),
        "fde": float(np.mean(metrics.fde(p, g))),
        "min_ade": float(ade.min(axis=1).mean()),
        "deficit": float(np.mean(metrics.deficit(p, h, m, dt, "paper"))),
        "com": float(np.mean(metrics.hugsim_comfort(p, "hugsim", dt))),
        "collision": float(np.mean(np.any(np.asarray(hit), axis=-1))),
    }


def score(
    plans, inputs: EvalInputs, *, eco: RefineConfig = DEFAULT, methods: dict | None = None
) -> dict:
    """The report's columns (module Notation) for (W, S, N, 3) plans, raw and after each method.

    Args:
        plans: (W, S, N, 3) plans of the windows of `inputs`.
        inputs: ``eval_inputs``.
        eco: the "eco" method's options; its ``dt`` is the windows' period.
        methods: name -> ``RefineConfig`` or ``qp_smoother.AutowareQPConfig`` (default
            ``studies.peers.side_by_side(eco, dt=eco.dt)``).

    Returns:
        Floats ``SCORES`` for the raw plans ("ade", "fde", ...; "ms_per_plan" NaN) and with a
        "_NAME" suffix for each method ("ade_eco", "ade_eco:paper", "ms_per_plan_autoware_qp",
        ...); "smoothed":
        {name: (W, S, N, 3)} each method's plans; "refined": the "eco" method's (if any).
    """
    from ..studies import peers

    dt = eco.dt
    methods = peers.side_by_side(eco, dt=dt) if methods is None else methods
    plans = np.asarray(plans, np.float64)
    w, s = plans.shape[:2]
    h = np.broadcast_to(inputs.history[:, None], (w, s) + inputs.history.shape[1:])
    m = np.broadcast_to(inputs.history_mask[:, None], (w, s) + inputs.history_mask.shape[1:])
    with jax.enable_x64(True):
        out = dict(_scores(plans, inputs, h, m, dt), ms_per_plan=math.nan)
        smoothed = {}
        for name, method in methods.items():
            run = peers.apply(method, plans, h, m, dt=dt)
            smoothed[name] = np.asarray(run.poses)
            cols = dict(_scores(smoothed[name], inputs, h, m, dt), ms_per_plan=run.ms_per_plan)
            out.update({f"{c}_{name}": v for c, v in cols.items()})
    out["smoothed"] = smoothed
    if "eco" in smoothed:
        out["refined"] = smoothed["eco"]
    return out


def report_rows(policy: str, scored: dict, methods) -> list[tuple]:
    """Rows in ``COLUMNS`` order of one policy's ``score``: "raw", then each of `methods`."""
    rows = [(policy, RAW) + tuple(scored[c] for c in SCORES)]
    rows += [(policy, name) + tuple(scored[f"{c}_{name}"] for c in SCORES) for name in methods]
    return rows


def heldout_report(
    logs,
    names,
    *,
    key,
    samples: int,
    k: int = 2,
    n: int = 6,
    eco: RefineConfig = DEFAULT,
    methods: dict | None = None,
):
    """Every named policy (``plans.plans_for`` names) and the recorded futures, scored raw and
    after each method.

    Args:
        logs: the evaluation scenes' logs (``data.io.load_sample()``).
        names: policy names, e.g. ``plans.LAW_ARMS``.
        key: ``jax.random.key`` of the policies' sampling.
        samples: S plans per window.
        k: history poses K of the windows.
        n: plan waypoints N of the windows.
        eco: the ECO options of the "eco" method; its ``dt`` is the windows' period.
        methods: as ``score``'s (default: "eco", "eco:<preset>", the two QP forms).

    Returns:
        (rows, plans): rows as tuples in COLUMNS order, per policy ("recorded" first) one per
        method ("raw" first); plans {name: (W, S, N, 3)} the policies' raw plans.
    """
    from ..studies import peers

    dt = eco.dt
    methods = peers.side_by_side(eco, dt=dt) if methods is None else methods
    inputs = eval_inputs(logs, k=k, n=n, dt=dt)
    rec = score(inputs.future[:, None], inputs, eco=eco, methods=methods)
    rows, plans = report_rows("recorded", rec, methods), {}
    for name in names:
        p = plans_for(inputs, name, logs=logs, key=key, samples=samples, dt=dt)
        plans[name] = p
        rows += report_rows(name, score(p, inputs, eco=eco, methods=methods), methods)
    return rows, plans


def format_report(rows: list[tuple]) -> str:
    """Plain-text table of ``heldout_report`` rows."""
    wp = max([10] + [len(str(r[0])) + 2 for r in rows])
    wm = max([8] + [len(str(r[1])) + 2 for r in rows])
    head = f"{'policy':<{wp}}{'method':<{wm}}" + "".join(f"{c:>12}" for c in COLUMNS[2:])
    lines = [head, "-" * len(head)]
    for r in rows:
        cells = "".join("           -" if math.isnan(v) else f"{v:>12.3f}" for v in r[2:])
        lines.append(f"{r[0]:<{wp}}{r[1]:<{wm}}{cells}")
    lines.append(
        "ade_m / fde_m / min_ade_m: to the recorded future (m); deficit: kinematic deficit "
        "(paper limits); com: HUGSIM comfort;"
    )
    lines.append(
        "collision: share of plans hitting a logged agent; ms_per_plan: warm time of the "
        "method's call per plan (- for the policy's own plans)."
    )
    return "\n".join(lines)
