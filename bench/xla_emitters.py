"""Compile time against run time for XLA's two CPU emitters (bench/RESULTS.md, issue 18).

Run ``python bench/xla_emitters.py`` (``--solvers lm lbfgs``, ``--b 4096``). Each (solver,
emitter) cell runs in a process of its own, since ``XLA_FLAGS`` is read once, when jax's CPU
backend starts: "default" is XLA's MLIR fusion emitters, "legacy" is
``--xla_cpu_use_fusion_emitters=false`` (the elemental emitter; the test suite's choice). The
optimised build, float64, N = 6 real-log plans (``refine_throughput.load_plans``). Columns: compile
(first call minus a warm call) at B and at B = 1, us per plan at B (median of 3 warm calls), the
B = 1 latency of ``eco.refine`` and of ``eco.Refiner`` (median over 3 passes of 20 plans), the
converged fraction and the objective summed over the batch (equal rows: the same solutions).
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

LEGACY = "--xla_cpu_use_fusion_emitters=false"
HERE = Path(__file__).resolve().parent


def cell(solver: str, b: int) -> dict:
    """One (solver, emitter) cell, in this process (the emitter is whatever XLA_FLAGS says)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    sys.path.insert(0, str(HERE))
    import refine_throughput as rt

    import eco_jax as eco

    plans, hist, mask = rt.load_plans(6, b, seed=1)
    res, comp, warm = rt.time_refine(plans, hist, mask, solver, "float64", 3)
    _, comp1, _ = rt.time_refine(plans[:1], hist[:1], mask[:1], solver, "float64", 1)
    m = min(20, b)

    def one(p, h, q):
        return eco.refine(p, h, q, solver=solver, dtype="float64")

    lat = rt._latency(one, plans, hist, mask, m)
    refiner = eco.Refiner(6, batch=(), solver=solver, dtype="float64")
    lat_r = rt._latency(lambda p, h, q: refiner(p, h, q), plans, hist, mask, m)
    return {
        "compile": comp, "compile1": comp1, "us": 1e6 * warm / b, "lat": 1e3 * lat,
        "lat_r": 1e3 * lat_r, "conv": float(np.mean(res.converged)),
        "obj": float(np.sum(res.objective)),
    }  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--solvers", nargs="*", default=["lm", "lbfgs"])
    p.add_argument("--b", type=int, default=4096, help="batch size of the throughput column")
    p.add_argument("--cell", nargs=2, metavar=("SOLVER", "B"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.cell:  # a child: one cell, as JSON on the last line
        print(json.dumps(cell(args.cell[0], int(args.cell[1]))))
        return 0
    sys.path.insert(0, str(HERE))
    from refine_throughput import machine

    print(f"# XLA CPU emitters, optimised build, float64, N = 6: {machine()}")
    print(f"| solver | emitter | compile B = {args.b} s | compile B = 1 s | us/plan B = {args.b} "
          "| B = 1 refine ms | B = 1 Refiner ms | converged | objective sum |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    name = LEGACY.split("=")[0]
    base = [f for f in os.environ.get("XLA_FLAGS", "").split() if f.split("=")[0] != name]
    for solver in args.solvers:
        for emitter, flags in (("default", base), ("legacy", base + [LEGACY])):
            env = dict(os.environ, XLA_FLAGS=" ".join(flags))
            env.pop("JAX_DISABLE_MOST_OPTIMIZATIONS", None)  # the optimised build
            out = subprocess.run(
                [sys.executable, __file__, "--cell", solver, str(args.b)],
                env=env, capture_output=True, text=True, check=True,
            )  # fmt: skip
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(
                f"| {solver} | {emitter} | {r['compile']:.1f} | {r['compile1']:.1f} | "
                f"{r['us']:.2f} | {r['lat']:.3f} | {r['lat_r']:.3f} | {r['conv']:.4f} | "
                f"{r['obj']:.10g} |"
            )
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
