"""A recorded plan dataset in memory: one row per plan, and its conversion from pose logs.

Notation (row r of a dataset of B rows; schema in ``docs/dataset_format.md``)

    plan[r]          (N, D) policy plan in the ego frame at the row's current pose, D = 2 (x, y)
                     or 3 (x, y, theta); metres / radians
    dt[r]            waypoint period, seconds
    history[r]       (K, 3) executed poses h_-K .. h_-1, oldest first, same ego frame (optional)
    history_mask[r]  (K,) True where that history pose exists (optional; needs history)
    future[r]        (N, 3) recorded ground-truth future, same frame (optional)
    sample[r]        index of the plan among the samples drawn at one state (optional)
    state_id[r]      id of the state (window) the plan was drawn at (optional)
    ids[name][r]     free-form per-row ids (scene name, timestamp, ...), passed through as is
A dataset is rectangular (one N, D, K for all rows) except for a *ragged* plan column read from a
file written by another tool: ``plan`` is then an object array of (n_r, D) arrays and rows with
n_r != N are bad rows ("wrong N").
"""

import math
from typing import NamedTuple

import jax
import numpy as np

from .. import emulate
from .._types import check_real
from ..trajectory import DEFAULT_DT
from .logs import windows_from_log

FORMAT = "eco-plans/1"  # format tag written into every file
PLAN_COLUMNS = ("plan", "dt", "history", "history_mask", "future", "sample", "state_id")
OUTPUT_COLUMNS = (
    "refined_plan",
    "objective_before",
    "objective_after",
    "iterations",
    "converged",
    "status",
    "bad_reason",
    "deficit_before",
    "deficit_after",
)


class PlanDataset(NamedTuple):
    """Rows of recorded plans (numpy arrays, B rows; see the module Notation).

    Attributes:
        plan: (B, N, D) float, or (B,) object array of (n_r, D) float arrays (ragged).
        dt: (B,) float waypoint period, seconds.
        history: (B, K, 3) float or None.
        history_mask: (B, K) bool or None (None with a history means all poses exist).
        future: (B, N, 3) float or None.
        sample: (B,) int or None.
        state_id: (B,) int or None.
        ids: free-form (B,) columns by name (numbers, bools or strings).
    """

    plan: np.ndarray
    dt: np.ndarray
    history: np.ndarray | None = None
    history_mask: np.ndarray | None = None
    future: np.ndarray | None = None
    sample: np.ndarray | None = None
    state_id: np.ndarray | None = None
    ids: dict = {}

    @property
    def num_rows(self) -> int:
        return int(len(self.plan))


def check_dataset(ds: PlanDataset) -> PlanDataset:
    """Check the columns' shapes and kinds; raise ValueError naming the bad column.

    Row contents (NaN, wrong N) are not checked here: see ``row_problems``. Every array
    column must be a real numeric array (``history_mask`` bool, ``sample`` / ``state_id``
    integer), and so must each row of a ragged plan column (None for a missing row).
    """
    b = len(ds.plan)
    plan = ds.plan
    if plan.dtype != object and (plan.ndim != 3 or plan.shape[-1] not in (2, 3)):
        raise ValueError(f"column 'plan': must have shape (B, N, 2|3), got {plan.shape}")
    if plan.dtype != object or plan.ndim != 1:  # only a 1-D object column is a ragged one
        check_real(plan, "column 'plan':")
    else:
        for r, p in enumerate(plan):
            if p is not None:
                check_real(p, f"column 'plan': row {r}:")
    cols = {"dt": (ds.dt, 1), "sample": (ds.sample, 1), "state_id": (ds.state_id, 1)}
    cols.update({"history": (ds.history, 3), "history_mask": (ds.history_mask, 2)})
    cols["future"] = (ds.future, 3)
    for name, (a, ndim) in cols.items():
        if a is None:
            continue
        if a.ndim != ndim or len(a) != b:
            raise ValueError(
                f"column {name!r}: must have {ndim} dims and {b} rows (as 'plan'), got {a.shape}"
            )
        if name in ("dt", "history", "future"):
            check_real(a, f"column {name!r}:")
    if ds.dt is None:
        raise ValueError("column 'dt': missing")
    if ds.history is not None and ds.history.shape[-1] != 3:
        raise ValueError(f"column 'history': must be (B, K, 3), got {ds.history.shape}")
    if ds.history_mask is not None:
        if ds.history is None:
            raise ValueError("column 'history_mask': given without 'history'")
        if ds.history_mask.shape != ds.history.shape[:2] or ds.history_mask.dtype != bool:
            raise ValueError(
                f"column 'history_mask': must be bool of shape {ds.history.shape[:2]}, got "
                f"{ds.history_mask.dtype} {ds.history_mask.shape}"
            )
    if ds.future is not None and ds.future.shape[-1] != 3:
        raise ValueError(f"column 'future': must be (B, N, 3), got {ds.future.shape}")
    for name in ("sample", "state_id"):
        a = getattr(ds, name)
        if a is not None and not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"column {name!r}: must be integer, got {a.dtype}")
    for name, a in ds.ids.items():
        if name in PLAN_COLUMNS:
            raise ValueError(f"column {name!r}: an id column may not use a reserved name")
        if np.ndim(a) < 1 or len(a) != b:
            raise ValueError(f"column {name!r}: must have {b} rows (as 'plan'), got {np.shape(a)}")
    return ds


def plan_length(ds: PlanDataset) -> int:
    """N of a rectangular plan column, or the most common n_r of a ragged one (ties: smallest)."""
    if ds.plan.dtype != object:
        return int(ds.plan.shape[1])
    lengths = [np.shape(p)[0] if np.ndim(p) == 2 else -1 for p in ds.plan]
    values, counts = np.unique([n for n in lengths if n >= 0] or [0], return_counts=True)
    return int(values[np.argmax(counts)])


def row_problems(ds: PlanDataset, n: int | None = None) -> np.ndarray:
    """Why each row cannot be refined: '' for a good row, else a short reason naming the column.

    A row is bad when its plan has the wrong number of waypoints (!= `n`, default
    ``plan_length``), fewer than 3, or a non-finite value; when its dt is not a positive finite
    number; or when a history pose marked present is non-finite.

    Args:
        ds: the dataset.
        n: the expected plan length N.

    Returns:
        (B,) array of str.
    """
    b = ds.num_rows
    n = plan_length(ds) if n is None else n
    reasons = np.full(b, "", dtype=object)

    def flag(bad, reason):
        new = bad & (reasons == "")
        reasons[new] = reason

    if ds.plan.dtype == object:
        width = 3 if any(np.ndim(p) == 2 and np.shape(p)[1] == 3 for p in ds.plan) else 2
        shapes = [np.shape(p) for p in ds.plan]
        flag(np.array([len(s) != 2 or s[1] != width for s in shapes]), "plan: malformed waypoints")
        flag(np.array([s[0] != n for s in shapes]), f"plan: wrong N (expected {n})")
        finite = np.array([bool(np.all(np.isfinite(np.asarray(p, float)))) for p in ds.plan])
    else:
        if ds.plan.shape[1] != n:
            flag(np.ones(b, bool), f"plan: wrong N (expected {n})")
        finite = np.isfinite(ds.plan).reshape(b, math.prod(ds.plan.shape[1:])).all(axis=1)
    flag(np.full(b, n < 3), "plan: N < 3")
    flag(~finite, "plan: non-finite value")
    dt = np.asarray(ds.dt, float)
    flag(~(np.isfinite(dt) & (dt > 0)), "dt: not a positive finite number")
    if ds.history is not None:
        present = np.isfinite(ds.history).all(axis=-1)
        used = np.ones(present.shape, bool) if ds.history_mask is None else ds.history_mask
        flag((used & ~present).any(axis=1), "history: non-finite pose marked present")
    return reasons.astype(str)


def dataset_from_poses(
    times: np.ndarray,
    poses: np.ndarray,
    *,
    key: jax.Array,
    num_samples: int,
    n: int,
    k: int,
    dt: float,
    stride: float,
    scene: str = "",
    state_offset: int = 0,
    profile: emulate.EmulatorProfile = emulate.EmulatorProfile(),
) -> PlanDataset:
    """Windows of one (T, 3) world pose log, each with `num_samples` emulated plans.

    The plans are eco_jax's emulation of a generative policy's sampling noise around the recorded
    future (see ``emulate``), not a policy's output.

    Args:
        times: (T,) increasing log times, seconds.
        poses: (T, 3) world poses (x, y, theta), metres / radians.
        key: ``jax.random.key`` for the emulator.
        num_samples: S plans per window.
        n: plan length N.
        k: history length K.
        dt: waypoint period, seconds.
        stride: seconds between windows.
        scene: value of the ``scene`` id column.
        state_offset: first ``state_id``.
        profile: emulator noise magnitudes.

    Returns:
        A dataset of W * S rows ordered by window, then sample, with ids ``scene`` (str) and
        ``timestamp_us`` (int64, log time of the current pose, microseconds).
    """
    w = windows_from_log(np.asarray(times), np.asarray(poses), K=k, N=n, dt=dt, stride=stride)
    hist, mask, fut = (np.asarray(a) for a in (w.history, w.history_mask, w.future))
    count = fut.shape[0]
    if count:
        plans = np.asarray(emulate.emulate_batch(key, fut, num_samples, profile, dt=dt))
    else:
        plans = np.zeros((0, num_samples, n, 3))
    rep = lambda a: np.repeat(a, num_samples, axis=0)  # noqa: E731
    return PlanDataset(
        plan=plans.reshape(count * num_samples, n, 3).astype(float),
        dt=np.full(count * num_samples, float(dt)),
        history=rep(hist).astype(float),
        history_mask=rep(mask).astype(bool),
        future=rep(fut).astype(float),
        sample=np.tile(np.arange(num_samples, dtype=np.int64), count),
        state_id=rep(np.arange(count, dtype=np.int64) + state_offset),
        ids={
            "scene": np.full(count * num_samples, scene),
            "timestamp_us": rep(np.round(np.asarray(w.t_now) * 1e6).astype(np.int64)),
        },
    )


def dataset_from_logs(
    logs,
    *,
    seed: int,
    num_samples: int = 4,
    n: int = 6,
    k: int = 2,
    dt: float = DEFAULT_DT,
    stride: float = DEFAULT_DT,
) -> PlanDataset:
    """``dataset_from_poses`` over several logs (``data.io.Log``), concatenated in order.

    Each log gets its own key, ``jax.random.fold_in(jax.random.key(seed), i)``, and state ids
    continue across logs.
    """
    parts, offset = [], 0
    for i, log in enumerate(logs):
        key = jax.random.fold_in(jax.random.key(seed), i)
        part = dataset_from_poses(
            log.times, log.ego_pose, key=key, num_samples=num_samples, n=n, k=k, dt=dt,
            stride=stride, scene=log.name, state_offset=offset,
        )  # fmt: skip
        offset += part.num_rows // max(num_samples, 1)
        parts.append(part)
    return concat(parts)


def concat(parts: list[PlanDataset]) -> PlanDataset:
    """Concatenate datasets with the same columns, rows in order."""
    if not parts:
        raise ValueError("concat needs at least one dataset")
    first = parts[0]
    out = {}
    for name in PLAN_COLUMNS:
        vals = [getattr(p, name) for p in parts]
        out[name] = None if vals[0] is None else np.concatenate(vals)
    ids = {name: np.concatenate([p.ids[name] for p in parts]) for name in first.ids}
    return PlanDataset(**out, ids=ids)


def take(ds: PlanDataset, index: np.ndarray) -> PlanDataset:
    """Rows `index` (an integer array or a slice) of a dataset."""
    pick = lambda a: None if a is None else a[index]  # noqa: E731
    return PlanDataset(
        *(pick(getattr(ds, name)) for name in PLAN_COLUMNS),
        ids={name: a[index] for name, a in ds.ids.items()},
    )
