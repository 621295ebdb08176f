"""Throughput of ``eco-jax refine --shard I/N`` against one run of the same dataset (issue: shards).

Run ``python bench/shard_throughput.py`` (``--rows 300000 --chunk-size 16384 --rounds 2``) or
``--quick`` (4096 rows in parts of 512, one round: a smoke test of a few seconds per command).

Plans: real-log windows (../shared/data/driving_logs, the bundled nuScenes sample if absent) with
8 emulated samples each (``data.dataset.dataset_from_logs``), tiled to ``--rows``, written as one
Parquet file in row groups of the chunk size (docs/datasets.md). Every run is the installed
program in a process of its own (``python -m eco_jax.cli refine IN OUT --chunk-size C``, one CPU
thread, the default), with a compilation cache warmed before the timings, so no row compiles:

- "one run": the unsharded command;
- "--workers 2": the unsharded command with two worker processes (the one-host parallel path);
- "N shards, one after another": ``--shard 0/N`` .. ``--shard N-1/N`` into one OUT in turn
  (what N array tasks on one slot do); the time is the sum;
- "N shards at once": the N shard commands started together into one OUT (N machines, or N
  slots of one); the time runs from the first start to the last exit.

Columns: processes running at once, command wall time (Python start-up, jax start, the cache
loads and the refine; the cost of a job), plans/s over it, the time inside ``stream.run`` (the
commands' own "wall time" line: summed, or the longest for shards at once), and whether the
output equals the one run's byte for byte (every part, ``_manifest.json``, ``_summary.json``).
The rows of a round alternate in order, and each round reverses it.
"""

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _host import cpu_model, cpu_times, shares  # noqa: E402

LOGS = HERE.parent.parent / "shared" / "data" / "driving_logs"


def make_dataset(path: Path, rows: int, chunk: int) -> None:
    """Write `rows` real-log plans (8 emulated samples per window, tiled) to `path`."""
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from eco_jax.data import dataset, io

    logs = io.load_logs(LOGS) if LOGS.is_dir() else io.load_sample()
    logs = [log for log in logs if len(log.times) > 20]
    ds = dataset.dataset_from_logs(logs, seed=0, num_samples=8, n=6, k=2, dt=0.5, stride=0.5)
    ds = dataset.concat([ds] * -(-rows // ds.num_rows))
    io.write(path, dataset.take(ds, np.arange(rows)), row_group_size=chunk)


def _refine(src: Path, out: Path, chunk: int, env: dict, *extra) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "eco_jax.cli", "refine", str(src), str(out), "--chunk-size",
           str(chunk), "--quiet", *map(str, extra)]  # fmt: skip
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen) -> float:
    """Wait for a refine command; return the seconds it reports inside ``stream.run``."""
    out, err = proc.communicate(timeout=3600)
    if proc.returncode != 0:
        raise RuntimeError(f"refine failed ({proc.returncode}):\n{err[-3000:]}")
    return float(re.search(r"wall time +([0-9.]+) s", out)[1])


def _files(d: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if not p.name.startswith(".")}


def run_config(name: str, src: Path, out: Path, chunk: int, env: dict) -> tuple[int, float, float]:
    """Run one configuration into `out`; return (processes at once, wall s, in-run s)."""
    shutil.rmtree(out, ignore_errors=True)
    n = int(name.split()[0]) if "shards" in name else 1
    t0 = time.perf_counter()
    if name == "one run":
        inner = _finish(_refine(src, out, chunk, env))
    elif name == "--workers 2":
        inner = _finish(_refine(src, out, chunk, env, "--workers", 2))
    elif name.endswith("one after another"):
        inner = sum(_finish(_refine(src, out, chunk, env, "--shard", f"{i}/{n}")) for i in range(n))
        n = 1
    else:
        procs = [_refine(src, out, chunk, env, "--shard", f"{i}/{n}") for i in range(n)]
        inner = max(_finish(p) for p in procs)
    wall = time.perf_counter() - t0
    return (2 if name == "--workers 2" else n), wall, inner


CONFIGS = (
    "one run",
    "--workers 2",
    "2 shards, one after another",
    "2 shards at once",
    "3 shards, one after another",
    "3 shards at once",
)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="4096 rows, parts of 512, one round")
    p.add_argument("--rows", type=int, default=300_000)
    p.add_argument("--chunk-size", type=int, default=16384)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--make", default=None, help=argparse.SUPPRESS)  # the dataset, in a child
    args = p.parse_args(argv)
    if args.quick:
        args.rows, args.chunk_size, args.rounds = 4096, 512, 1
    if args.make:
        make_dataset(Path(args.make), args.rows, args.chunk_size)
        return 0
    tmp = Path(tempfile.mkdtemp(prefix="eco-jax-shards-"))
    try:
        return _bench(args, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _bench(args, tmp: Path) -> int:
    src = tmp / "plans.parquet"
    subprocess.run(
        [sys.executable, __file__, "--make", str(src), "--rows", str(args.rows), "--chunk-size",
         str(args.chunk_size)], check=True,
    )  # fmt: skip
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "NPROC"))}
    env["ECO_JAX_CACHE"] = str(tmp / "xla")
    t0 = time.perf_counter()
    _finish(_refine(src, tmp / "warm", args.chunk_size, env))  # fills the compilation cache
    warm = time.perf_counter() - t0
    ref = _files(tmp / "warm")
    parts = -(-args.rows // args.chunk_size)
    print(f"# eco-jax refine --shard: {args.rows} real-log plans (N = 6, K = 2, float64), "
          f"{parts} parts of {args.chunk_size} rows, LM solver")  # fmt: skip
    print(f"# {os.cpu_count()} cores, {cpu_model()}; load average {os.getloadavg()[0]:.1f} at "
          f"start; first (compiling) run {warm:.1f} s, then a warm cache")  # fmt: skip
    results = {name: [] for name in CONFIGS}
    before = cpu_times()
    for r in range(args.rounds):
        for name in CONFIGS if r % 2 == 0 else CONFIGS[::-1]:
            out = tmp / "out"
            at_once, wall, inner = run_config(name, src, out, args.chunk_size, env)
            results[name].append((at_once, wall, inner, _files(out) == ref))
    steal, idle = shares(before, cpu_times())
    print("| run | processes at once | wall s | plans/s | in stream.run s | = one run |")
    print("|---|---|---|---|---|---|")
    for name, rows in results.items():
        walls = " / ".join(f"{w:.1f}" for _, w, _, _ in rows)
        rates = " / ".join(f"{args.rows / w:,.0f}" for _, w, _, _ in rows)
        inner = " / ".join(f"{i:.1f}" for _, _, i, _ in rows)
        same = "yes" if all(s for *_, s in rows) else "NO"
        print(f"| {name} | {rows[0][0]} | {walls} | {rates} | {inner} | {same} |")
    print(f"# steal {steal:.1f} %, idle {idle:.1f} % of all CPU time over the timed runs")
    return 0 if all(s for rows in results.values() for *_, s in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
