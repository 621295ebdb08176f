"""ECO on XLA's CPU thread pool of the machine's size against a pool of one thread, and two
one-thread workers side by side (bench/RESULTS.md, issue 18).

Run ``python bench/cpu_threads.py`` (``--rounds 2``, ``--b 4096``, ``--ns 6 8``, ``--dtypes
float64 float32``; ``--quick``: one round, N = 6, float64, B = 1024, a CI smoke). Every cell
runs in a process of its own, because the pool is sized once, when jax's CPU backend starts
(``eco_jax.runtime``):

- "xla default": the pool XLA sizes from the CPUs the process may use (2 threads here);
- "1 thread": ``NPROC=1`` in the environment (``runtime.set_cpu_threads(1)``);
- "2 workers": two "1 thread" processes refining their own B plans at the same time (what
  ``eco-jax refine --workers 2`` does with the parts of a dataset); the row's us/plan is the
  wall time of the timed calls of both over the plans of both, the machine's throughput;
- "1 thread, loop kernels": "1 thread" with ECO's small while-loops compiled as one kernel each
  (``runtime.set_small_loop_bytes(runtime.SMALL_LOOP_BYTES)``, what the ``eco-jax`` commands
  do); the other rows run with XLA's default threshold, whatever ``XLA_FLAGS`` says.

Real-log plans (``refine_throughput.load_plans``), ``--solver`` lm (default) or lbfgs. Columns:
us per plan at B (median of 5 warm calls), the same on the moving plans of the batch (mean speed
> 1 m/s, ``refine_throughput.moving``), the B = 1 latency of ``eco.Refiner`` (median over 3
passes of 20 plans), CPU time over wall time of the B calls, converged fraction and the
objective summed over the batch (equal in every row: the pool does not change the arithmetic),
and the ratio to scipy's L-BFGS-B (``refine_throughput.scipy_reference``, in a process of its
own, on the first 100 plans, and on the first 100 moving plans for the moving column). The
cells of a round alternate, and each round reverses the order, so that a drift in the machine's
load reaches every configuration alike.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCIPY_PLANS = 100
CONFIGS = ("xla default", "1 thread", "2 workers", "1 thread, loop kernels")


def cell(n: int, dtype: str, b: int, barrier: str | None, solver: str = "lm") -> dict:
    """One cell in this process (its pool is whatever the environment says)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    sys.path.insert(0, str(HERE))
    import refine_throughput as rt

    import eco_jax as eco

    plans, hist, mask = rt.load_plans(n, b, seed=1)
    p, h, m = plans.astype(dtype), hist.astype(dtype), mask

    def call(p, h, m):
        out = eco.refine(p, h, m, dtype=dtype, solver=solver)
        np.asarray(out.plan)
        return out

    res = call(p, h, m)  # compile
    mv = rt.moving(plans, hist, mask)
    pm, hm, mm = (a[mv] for a in (p, h, m))
    call(pm, hm, mm)
    if barrier is not None:  # two workers: start the timed calls together
        Path(f"{barrier}.{os.getpid()}").touch()
        while len(list(Path(barrier).parent.glob(Path(barrier).name + ".*"))) < 2:
            time.sleep(0.01)
    c0, w0, times = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter(), []
    for _ in range(5):
        t0 = time.perf_counter()
        res = call(p, h, m)
        times.append(time.perf_counter() - t0)
    wall = time.perf_counter() - w0
    c1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    tm = []
    for _ in range(3):
        t0 = time.perf_counter()
        call(pm, hm, mm)
        tm.append(time.perf_counter() - t0)
    refiner = eco.Refiner(n, batch=(), dtype=dtype, solver=solver)
    lat = rt._latency(lambda a, b_, c: refiner(a, b_, c), p, h, m, 20)
    return {
        "us": 1e6 * float(np.median(times)) / b, "wall": wall, "calls": len(times),
        "us_moving": 1e6 * float(np.median(tm)) / len(pm), "moving": int(len(pm)),
        "lat": 1e3 * lat, "cpu": cpu / wall, "conv": float(np.mean(res.converged)),
        "obj": float(np.sum(res.objective)),
    }  # fmt: skip


def _child(n, dtype, b, threads, barrier=None, solver="lm", loops=False):
    from eco_jax import runtime

    env = runtime.worker_env(threads, loop_bytes=runtime.SMALL_LOOP_BYTES if loops else None)
    args = [sys.executable, __file__, "--cell", str(n), dtype, str(b), "--solver", solver]
    if barrier:
        args += ["--barrier", barrier]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, text=True)


def _result(proc) -> dict:
    out, _ = proc.communicate()
    if proc.returncode:
        raise RuntimeError(f"bench cell failed ({proc.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def run_config(config: str, n: int, dtype: str, b: int, solver: str = "lm") -> dict:
    if config != "2 workers":
        threads = None if config == "xla default" else 1
        loops = config.endswith("loop kernels")
        return _result(_child(n, dtype, b, threads, solver=solver, loops=loops))
    with tempfile.TemporaryDirectory() as tmp:
        barrier = str(Path(tmp) / "ready")
        procs = [_child(n, dtype, b, 1, barrier, solver) for _ in range(2)]
        a, c = (_result(p) for p in procs)
    wall = max(a["wall"], c["wall"])  # both timed sections, started together
    return {
        "us": 1e6 * wall / (2 * a["calls"] * b), "us_moving": None, "moving": a["moving"],
        "lat": None, "cpu": a["cpu"] + c["cpu"], "conv": a["conv"], "obj": a["obj"],
        "per_worker": (a["us"], c["us"]),
    }  # fmt: skip


def scipy_ms(n: int) -> tuple[float, float]:
    """scipy's ms per plan on the first 100 plans and on the first 100 moving plans."""
    import numpy as np

    sys.path.insert(0, str(HERE))
    import refine_throughput as rt

    plans, hist, mask = rt.load_plans(n, 4096, seed=1)
    mv = rt.moving(plans, hist, mask)
    k = SCIPY_PLANS
    _, _, t_all = rt.scipy_reference(plans[:k], hist[:k], mask[:k])
    _, _, t_mv = rt.scipy_reference(plans[mv][:k], hist[mv][:k], mask[mv][:k])
    return 1e3 * float(np.mean(t_all)), 1e3 * float(np.mean(t_mv))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--b", type=int, default=4096, help="plans per call")
    p.add_argument("--ns", type=int, nargs="*", default=[6, 8])
    p.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    p.add_argument("--quick", action="store_true", help="CI smoke: 1 round, N = 6, f64, B 1024")
    p.add_argument("--cell", nargs=3, metavar=("N", "DTYPE", "B"), help=argparse.SUPPRESS)
    p.add_argument("--barrier", help=argparse.SUPPRESS)
    p.add_argument("--solver", default="lm", help="refine backend: lm (default) or lbfgs")
    args = p.parse_args()
    if args.cell:  # a child: one cell, as JSON on the last line
        n, dtype, b = int(args.cell[0]), args.cell[1], int(args.cell[2])
        print(json.dumps(cell(n, dtype, b, args.barrier, args.solver)))
        return 0
    if args.quick:
        args.rounds, args.ns, args.dtypes, args.b = 1, [6], ["float64"], 1024
    sys.path.insert(0, str(HERE))
    from refine_throughput import machine

    print(f"# XLA CPU thread pool, solver {args.solver}, B = {args.b}: {machine()}")
    print(
        f"| round | N | dtype | pool | us/plan B = {args.b} | ratio | us/plan moving | ratio "
        "moving | B = 1 Refiner ms | CPU / wall | converged | objective sum |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.ns:
        ms_all, ms_mv = scipy_ms(n)
        print(f"# N = {n}: scipy L-BFGS-B {ms_all:.2f} ms/plan, {ms_mv:.2f} on moving plans")
        for dtype in args.dtypes:
            for r in range(args.rounds):
                order = CONFIGS if r % 2 == 0 else CONFIGS[::-1]
                for config in order:
                    c = run_config(config, n, dtype, args.b, args.solver)
                    mv = "-" if c["us_moving"] is None else f"{c['us_moving']:.2f}"
                    rmv = "-" if c["us_moving"] is None else f"{1e3 * ms_mv / c['us_moving']:.0f}"
                    lat = "-" if c["lat"] is None else f"{c['lat']:.3f}"
                    extra = ""
                    if "per_worker" in c:
                        extra = " (each worker {:.2f} / {:.2f})".format(*c["per_worker"])
                    print(
                        f"| {r + 1} | {n} | {dtype} | {config}{extra} | {c['us']:.2f} | "
                        f"{1e3 * ms_all / c['us']:.0f} | {mv} | {rmv} | {lat} | {c['cpu']:.2f} | "
                        f"{c['conv']:.4f} | {c['obj']:.10g} |",
                        flush=True,
                    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
