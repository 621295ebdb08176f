"""The only module that touches files: recorded driving logs and the bundled sample.

A log file is one ``.npz`` per scene (schema in ``data/sample/ATTRIBUTION.md`` and the shared
``SOURCES.md``): ``t`` (T,), ``ego_pose`` (T, 3), ``ego_valid`` (T,), optionally ``agent_pose``
(A, T, 3), ``agent_valid`` (A, T), ``agent_size`` (A, 2), ``keyframe`` (T,), ``meta`` (JSON).
"""

import json
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np

SAMPLE_SCENES = ("scene-0061", "scene-0103", "scene-0655", "scene-0916")


class Log(NamedTuple):
    """One recorded log, world frame (numpy arrays; agents empty for ego-only logs)."""

    name: str
    times: np.ndarray  # (T,) s
    ego_pose: np.ndarray  # (T, 3) m, m, rad
    ego_valid: np.ndarray  # (T,) bool
    agent_pose: np.ndarray  # (A, T, 3)
    agent_valid: np.ndarray  # (A, T) bool
    agent_size: np.ndarray  # (A, 2) length, width, m
    meta: dict


def load_log(path: str | Path) -> Log:
    """Read one log ``.npz``; raise ValueError naming the missing or malformed key."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as d:
        for key in ("t", "ego_pose"):
            if key not in d.files:
                raise ValueError(f"{path}: missing key {key!r} (have {sorted(d.files)})")
        t = np.asarray(d["t"], float)
        ego = np.asarray(d["ego_pose"], float)
        if t.ndim != 1 or ego.shape != (t.shape[0], 3):
            raise ValueError(
                f"{path}: 't' must be (T,) and 'ego_pose' (T, 3), got {t.shape}, {ego.shape}"
            )
        T = t.shape[0]
        valid = np.asarray(d["ego_valid"], bool) if "ego_valid" in d.files else np.ones(T, bool)
        if "agent_pose" in d.files:
            ap = np.asarray(d["agent_pose"], float)
            av = np.asarray(d["agent_valid"], bool)
            asz = np.asarray(d["agent_size"], float)
        else:
            ap, av, asz = np.zeros((0, T, 3)), np.zeros((0, T), bool), np.zeros((0, 2))
        meta = json.loads(str(d["meta"])) if "meta" in d.files else {}
    return Log(path.stem, t, ego, valid, ap, av, asz, meta)


def sample_paths() -> list[Path]:
    """Paths of the bundled nuScenes sample logs (CC BY-NC-SA 4.0, see ATTRIBUTION.md)."""
    root = resources.files("eco_jax.data") / "sample"
    return [Path(str(root / f"nuscenes_{s}.npz")) for s in SAMPLE_SCENES]


def load_sample() -> list[Log]:
    """Load the bundled nuScenes sample logs."""
    return [load_log(p) for p in sample_paths()]


def load_logs(directory: str | Path, pattern: str = "*.npz") -> list[Log]:
    """Load every log in a directory (sorted by name)."""
    paths = sorted(Path(directory).glob(pattern))
    if not paths:
        raise ValueError(f"no log files matching {pattern!r} in {directory}")
    return [load_log(p) for p in paths]
