"""Per-call latency and contracts of the simulator adapters, replayed on the real nuScenes logs.

Run ``python bench/adapter_latency.py`` (``--quick``: one scene, fewer steps). For each bundled
nuScenes scene (or ../shared's, when present) the log is replayed at 0.5 s steps: the executed
poses are the log's, the driver's plan is the logged future (N = 6 at 0.5 s for HUGSIM; 0.1 s
poses to 3 s for AlpaSim) with emulated policy noise (``eco_jax.emulate``). Each adapter is called
once per step, as a simulator client would. Columns:

- ms / call: median and 90th percentile wall time of one adapter call, the whole call (frame
  changes, resampling, history, refine, conversion back), timed on a second pass over each scene:
  the first pass compiles what the replay needs (the first call, and the AlpaSim adapter's
  egomotion buffer at each padded length it reaches, which with 8 steps fell inside the timed
  calls and put a compile in the p90);
- endpoint moved: the largest distance between the returned and the given final waypoint (ECO
  pins it: 0 up to float round-off);
- uses history: mean change of the returned plan when the executed past is replaced by a
  straight constant-speed past ending at the same pose (a smoother that ignores the history
  would show 0 here).

AlpaSim's shipped smoother is not available here, so it is not timed; the two contract columns
are the ones on which the issue says it differs (it moves the endpoint and ignores the history).
"""

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import eco_jax as eco  # noqa: E402
from eco_jax import emulate  # noqa: E402
from eco_jax.adapters import AlpasimAdapter, HugsimAdapter  # noqa: E402
from eco_jax.adapters.alpasim import Trajectory, quaternion_from_yaw  # noqa: E402
from eco_jax.data import io  # noqa: E402
from eco_jax.data.logs import interpolate_poses  # noqa: E402
from eco_jax.frames import from_ego, to_hugsim  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT.parent / "shared" / "data" / "driving_logs"
T0 = 1_700_000_000_000_000  # us: an absolute clock, as AlpaSim's


def _logs(quick: bool):
    logs = io.load_logs(LOGS, "nuscenes_*.npz") if LOGS.is_dir() else io.load_sample()
    moving = [lg for lg in logs if np.ptp(lg.ego_pose[:, 0]) + np.ptp(lg.ego_pose[:, 1]) > 20]
    return moving[:1] if quick else moving


def _world(times, poses, t):
    return np.asarray(interpolate_poses(times, poses, np.asarray(t, float))[0])


def _info(pose, t):
    """HUGSIM info for a ground pose (X, Y, yaw): ego_pos (-Y, 0, X), ego_rot (0, -yaw, 0)."""
    return {"ego_pos": [-pose[1], 0.0, pose[0]], "ego_rot": [0.0, -pose[2], 0.0], "timestamp": t}


def _stats(ts):
    ts = np.asarray(ts) * 1e3
    return float(np.median(ts)), float(np.percentile(ts, 90))


def bench_hugsim(log, key, steps):
    times, poses = log.times, log.ego_pose
    t_steps = np.arange(times[0] + 1.0, times[-1] - 3.0, 0.5)[:steps]
    ad, straight = HugsimAdapter(), HugsimAdapter()
    ts, moved, diffs = [], [], []
    for j, t in enumerate(t_steps):
        now = _world(times, poses, [t])[0]
        fut = np.asarray(eco.frames.to_ego(_world(times, poses, t + 0.5 * np.arange(1, 7)), now))
        plan = np.asarray(emulate.emulate_plans(jax.random.fold_in(key, j), fut, 1, dt=0.5))[0]
        hplan = np.asarray(to_hugsim(plan[:, :2]))
        t0 = time.perf_counter()
        out = ad.refine(hplan, _info(now, t))
        ts.append(time.perf_counter() - t0)
        moved.append(float(np.linalg.norm(out[-1] - hplan[-1])))
        # the same plan after a straight constant-speed past ending at `now`
        speed = np.linalg.norm(fut[1, :2] - fut[0, :2]) / 0.5
        straight.reset()
        for k in (2, 1):
            back = from_ego(np.array([[-speed * 0.5 * k, 0.0, 0.0]]), now)[0]
            straight.observe(_info(np.asarray(back), t - 0.5 * k))
        diffs.append(float(np.abs(straight.refine(hplan, _info(now, t)) - out).mean()))
    return ts, moved, diffs


def _trajectory(world, rel, now_us):
    z = np.full(len(rel), 1.5)
    return Trajectory(
        timestamps_us=now_us + np.round(rel * 1e6).astype(np.int64),
        positions=np.concatenate([world[:, :2], z[:, None]], -1),
        quaternions=quaternion_from_yaw(world[:, 2]),
    )


def bench_alpasim(log, key, steps):
    times, poses = log.times, log.ego_pose
    t_steps = np.arange(times[0] + 1.5, times[-1] - 3.2, 0.5)[:steps]
    rel = np.round(np.arange(-0.2, 3.0001, 0.1), 6)
    ts, moved, diffs = [], [], []
    ad, sent = AlpasimAdapter(), times[0] - 1.0
    for j, t in enumerate(t_steps):
        now_us = T0 + round(t * 1e6)
        for tt in np.arange(times[0], t + 1e-9, 0.1):  # egomotion at 10 Hz, as it happens
            if tt > sent + 1e-9:
                q = _world(times, poses, [tt])[0]
                ad.submit_egomotion(
                    T0 + round(tt * 1e6), [q[0], q[1], 1.5], quaternion_from_yaw(q[2])
                )
                sent = tt
        now = _world(times, poses, [t])[0]
        fut = np.asarray(eco.frames.to_ego(_world(times, poses, t + rel), now))
        noisy = np.array(emulate.emulate_plans(jax.random.fold_in(key, j), fut, 1, dt=0.1))[0]
        noisy[rel <= 0] = fut[rel <= 0]
        plan = _trajectory(np.asarray(from_ego(noisy, now)), rel, now_us)
        t0 = time.perf_counter()
        out = ad.refine(plan, now_us)
        ts.append(time.perf_counter() - t0)
        moved.append(float(np.linalg.norm(out.positions[-1, :2] - plan.positions[-1, :2])))
        straight = AlpasimAdapter()
        speed = np.linalg.norm(fut[-1, :2] - fut[-2, :2]) / 0.1
        for k in range(20, -1, -1):
            back = np.asarray(from_ego(np.array([[-speed * 0.1 * k, 0.0, 0.0]]), now)[0])
            straight.submit_egomotion(
                now_us - k * 100_000, [back[0], back[1], 1.5], quaternion_from_yaw(back[2])
            )
        out2 = straight.refine(plan, now_us)
        diffs.append(float(np.abs(out2.positions - out.positions).mean()))
    return ts, moved, diffs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one scene, 8 steps (CI smoke)")
    args = parser.parse_args()
    jax.config.update("jax_enable_x64", True)
    steps = 8 if args.quick else 40
    key = jax.random.key(0)
    rows = {"hugsim": ([], [], []), "alpasim": ([], [], [])}
    for log in _logs(args.quick):
        for name, fn in (("hugsim", bench_hugsim), ("alpasim", bench_alpasim)):
            fn(log, key, steps)  # untimed: compiles every shape of the replay
            ts, moved, diffs = fn(log, key, steps)
            rows[name][0].extend(ts), rows[name][1].extend(moved), rows[name][2].extend(diffs)
    print(f"# eco_jax simulator adapters, {datetime.date.today()}, {os.cpu_count()} cores, "
          f"{platform.python_version()}, jax {jax.__version__}, load average "
          f"{os.getloadavg()[0]:.1f}")  # fmt: skip
    print("| adapter | calls | ms / call median | p90 | endpoint moved max (m) | uses history "
          "(mean change, m) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, (ts, moved, diffs) in rows.items():
        med, p90 = _stats(ts)
        print(f"| {name} | {len(ts)} | {med:.2f} | {p90:.2f} | {max(moved):.1e} | "
              f"{np.mean(diffs):.3f} |")  # fmt: skip
    sys.stdout.flush()


if __name__ == "__main__":
    main()
