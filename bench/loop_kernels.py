"""Single-plan latency with XLA's default while-loops against ECO's small loops as one kernel each
(``runtime.set_small_loop_bytes``), side by side (bench/RESULTS.md, issue 18).

Run ``python bench/loop_kernels.py`` (``--rounds 3``, ``--ns 6 8``, ``--dtypes float64 float32``,
``--batches 1 4 64``; ``--quick``: one round, N = 6, float64, B = 1, a CI smoke). The threshold is
read once, when jax's backend starts, so every cell is a process of its own with one XLA thread
(``NPROC=1``, as the ``eco-jax`` commands and workers run); in each round the two settings
alternate and each round reverses the order, so a drift in the machine's load reaches both alike.

A cell builds an ``eco.Refiner`` for B real-log plans (``refine_throughput.load_plans``, seed 1),
calls it once on each of 20 batches, then times 10 passes over them. Columns: construction
(compile) seconds, the call's p50 / p90 / p99 in ms (per call, not per plan: B = 1 is the
closed-loop latency of issue 18's target), how many of the program's loops XLA compiled as
kernels (its ``xla_cpu_small_call`` tag), and the largest difference of the refined plans
(positions, and headings modulo 2 pi) and of the objectives against the default setting's cell
of the same round (the two compilations round differently: a few ulp). Headings are compared
modulo 2 pi because the objective only sees wrapped heading differences: on a plan that spins
in place (a parked real-log plan at N = 8 whose headings turn through a full circle) the two
compilations can return the same poses with interior headings 2 pi apart.
"""

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
CONFIGS = ("xla default", "loop kernels")
BATCHES = 20  # distinct inputs per cell
PASSES = 10


def cell(n: int, dtype: str, b: int, out: str) -> dict:
    """One cell in this process (its threshold is whatever XLA_FLAGS says)."""
    import time

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    sys.path.insert(0, str(HERE))
    import refine_throughput as rt

    import eco_jax as eco

    plans, hist, mask = rt.load_plans(n, b * BATCHES, seed=1)
    p, h = plans.astype(dtype), hist.astype(dtype)
    shape = () if b == 1 else (b,)
    args = [
        (p[i * b : (i + 1) * b].reshape(shape + p.shape[1:]),
         h[i * b : (i + 1) * b].reshape(shape + h.shape[1:]),
         mask[i * b : (i + 1) * b].reshape(shape + mask.shape[1:]))
        for i in range(BATCHES)
    ]  # fmt: skip
    t0 = time.perf_counter()
    refiner = eco.Refiner(n, batch=shape, dtype=dtype)
    compile_s = time.perf_counter() - t0
    first = [refiner(*a) for a in args]
    times = []
    for _ in range(PASSES):
        for a in args:
            t0 = time.perf_counter()
            refiner(*a)
            times.append(time.perf_counter() - t0)
    np.savez(
        out,
        plan=np.stack([r.plan for r in first]),
        objective=np.stack([r.objective for r in first]),
    )
    ms = 1e3 * np.asarray(times)
    return {
        "compile": compile_s,
        "p50": float(np.percentile(ms, 50)),
        "p90": float(np.percentile(ms, 90)),
        "p99": float(np.percentile(ms, 99)),
        "kernels": refiner._compiled.as_text().count("xla_cpu_small_call"),
        "iterations": float(np.mean([r.iterations for r in first])),
    }


def run_config(config: str, n: int, dtype: str, b: int, out: str) -> dict:
    from eco_jax import runtime

    nbytes = runtime.SMALL_LOOP_BYTES if config == "loop kernels" else None
    env = runtime.worker_env(1, loop_bytes=nbytes)
    args = [sys.executable, __file__, "--cell", str(n), dtype, str(b), out]
    res = subprocess.run(args, env=env, capture_output=True, text=True, timeout=900)
    if res.returncode:
        raise RuntimeError(f"bench cell failed ({res.returncode}): {res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--ns", type=int, nargs="*", default=[6, 8])
    p.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    p.add_argument("--batches", type=int, nargs="*", default=[1, 4, 64])
    p.add_argument("--quick", action="store_true", help="CI smoke: 1 round, N = 6, f64, B = 1")
    p.add_argument("--cell", nargs=4, metavar=("N", "DTYPE", "B", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.cell:  # a child: one cell, as JSON on the last line
        n, dtype, b, out = int(args.cell[0]), args.cell[1], int(args.cell[2]), args.cell[3]
        print(json.dumps(cell(n, dtype, b, out)))
        return 0
    if args.quick:
        args.rounds, args.ns, args.dtypes, args.batches = 1, [6], ["float64"], [1]
    import numpy as np

    sys.path.insert(0, str(HERE))
    from refine_throughput import machine

    from eco_jax import runtime

    print(f"# small while-loops as kernels ({runtime.LOOP_OPTION}={runtime.SMALL_LOOP_BYTES}")
    print(f"# against XLA's default), eco.Refiner, one XLA thread: {machine()}")
    print(
        "| round | N | dtype | B | loops | compile s | call p50 ms | p90 | p99 | loops as "
        "kernels | mean iterations | max diff plan (heading mod 2 pi) | max rel diff objective |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.ns:
            for dtype in args.dtypes:
                for b in args.batches:
                    for r in range(args.rounds):
                        order = CONFIGS if r % 2 == 0 else CONFIGS[::-1]
                        res, files = {}, {}
                        for config in order:
                            files[config] = str(Path(tmp) / f"{config.replace(' ', '_')}.npz")
                            res[config] = run_config(config, n, dtype, b, files[config])
                        ref = np.load(files["xla default"])
                        for config in order:
                            c, got = res[config], np.load(files[config])
                            diff = got["plan"] - ref["plan"]
                            diff[..., 2] = np.angle(np.exp(1j * diff[..., 2]))  # mod 2 pi
                            dp = float(np.max(np.abs(diff)))
                            scale = np.maximum(np.abs(ref["objective"]), 1e-300)
                            do = float(np.max(np.abs(got["objective"] - ref["objective"]) / scale))
                            print(
                                f"| {r + 1} | {n} | {dtype} | {b} | {config} | "
                                f"{c['compile']:.1f} | {c['p50']:.3f} | {c['p90']:.3f} | "
                                f"{c['p99']:.3f} | {c['kernels']} | {c['iterations']:.2f} | "
                                f"{dp:.1e} | {do:.1e} |",
                                flush=True,
                            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
