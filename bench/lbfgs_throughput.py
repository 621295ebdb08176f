"""The jaxopt L-BFGS backend against scipy L-BFGS-B and the LM backend (eco_jax issue 18, part 3).

Run ``python bench/lbfgs_throughput.py`` (B = 1, 256, 4096; N = 6, 8; float64 and float32) or
``--quick`` (B = 1, 256; N = 6; float64). Plans: the real-log windows of
``bench/refine_throughput.load_plans``, kept where the plan moves (mean speed along the waypoints
above 1 m/s; nearly parked plans are a different problem, issue 18 part 1).

Solvers, each a row per (N, dtype, B):
    scipy        ``bench/_scipy_reference.py`` (L-BFGS-B, numpy objective, analytic gradient), one
                 plan at a time on the first ``--scipy-plans`` plans, in a process of its own
                 (a JAX process's idle thread pool can slow a scipy loop), float64
    lm           ``refine(solver="lm")``, the default backend
    lbfgs        ``refine(solver="lbfgs")``: the default ``LbfgsConfig`` (exact headings, an LM
                 warm start of ``warm_start`` iterations, jaxopt L-BFGS in whitened variables)
    lbfgs-cold   ``LbfgsConfig(warm_start=0, metric="quadratic")``: L-BFGS from the plan itself
                 (exact headings, whitened by Q), so the L-BFGS iterations do all the work

Columns: compile s (first call minus the warm time); us per plan (min over interleaved
repeats: the solvers of one cell alternate, so load on a shared machine hits them alike; B = 1
is the median latency of one plan per call over 20 plans); iterations median / mean / max
(L-BFGS iterations for lbfgs, LM iterations for lm); converged % (of the B plans); agree % (of
the scipy plans: objective <= scipy's (1 + rtol) + 1e-12, rtol 1e-6 in float64, 1e-4 in
float32); ratio = scipy's per-plan time / ours.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # scipy's fair single-thread setting

import argparse  # noqa: E402
import datetime  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refine_throughput import load_plans, machine, scipy_reference  # noqa: E402

import eco_jax as eco  # noqa: E402

SOLVERS = {
    "lm": "lm",
    "lbfgs": "lbfgs",
    "lbfgs-cold": eco.LbfgsConfig(warm_start=0, metric="quadratic"),
}
MIN_SPEED = 1.0  # m/s: a plan is "moving" above this mean speed along its waypoints
DT = 0.5  # s: the waypoint period of the bench's windows


def moving_plans(n: int, b: int, seed: int = 0):
    """(plans, history, mask): b moving plans of n waypoints (``load_plans``, filtered)."""
    plans, hist, mask = load_plans(n, 2 * b + 64, seed)
    p = np.concatenate([np.zeros((len(plans), 1, 2)), plans[..., :2]], axis=1)
    speed = np.sum(np.linalg.norm(np.diff(p, axis=1), axis=-1), axis=1) / (n * DT)
    keep = np.flatnonzero(speed > MIN_SPEED)
    keep = keep[np.arange(b) % len(keep)]
    return plans[keep], hist[keep], mask[keep]


def _call(plans, hist, mask, solver, dtype):
    return eco.refine(plans, hist, mask, solver=solver, dtype=dtype)


def _cell(n, dtype, b, data, ref, solvers, repeats):
    """Time every solver on one (N, dtype, B) cell, interleaved; print their rows."""
    plans, hist, mask = data
    j_ref, _, t_ref = ref
    k = len(j_ref)
    rtol = 1e-6 if dtype == "float64" else 1e-4
    rows = {}
    for name, solver in solvers.items():  # compile, and the results for the columns
        if b == 1:
            t0 = time.perf_counter()
            _call(plans[:1], hist[:1], mask[:1], solver, dtype)
            first = time.perf_counter() - t0
            res = _call(plans[:k], hist[:k], mask[:k], solver, dtype)
        else:
            t0 = time.perf_counter()
            res = _call(plans[:b], hist[:b], mask[:b], solver, dtype)
            first = time.perf_counter() - t0
        rows[name] = [res, first, []]
    m = min(20, k)
    for _ in range(repeats):
        for name, solver in solvers.items():
            if b == 1:
                lat = []
                for i in range(m):
                    t0 = time.perf_counter()
                    _call(plans[i], hist[i], mask[i], solver, dtype)
                    lat.append(time.perf_counter() - t0)
                rows[name][2].append(float(np.median(lat)))
            else:
                t0 = time.perf_counter()
                _call(plans[:b], hist[:b], mask[:b], solver, dtype)
                rows[name][2].append((time.perf_counter() - t0) / b)
    scipy_per = float(np.median(t_ref[:m])) if b == 1 else float(np.mean(t_ref))
    for name, (res, first, per) in rows.items():
        per = min(per)
        comp = max(first - (per if b == 1 else per * b), 0.0)
        kk = min(k, len(res.objective))
        agree = np.mean(res.objective[:kk] <= j_ref[:kk] * (1 + rtol) + 1e-12)
        it = np.asarray(res.iterations)
        print(
            f"| {name} | {'1 (latency)' if b == 1 else b} | {n} | {dtype} | {comp:.1f} "
            f"| {per * 1e6:.1f} | {np.median(it):.0f}/{np.mean(it):.1f}/{it.max()} "
            f"| {np.mean(res.converged) * 100:.1f}% | {agree * 100:.1f}% "
            f"| {scipy_per / per:.0f} |",
            flush=True,
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="B in {1, 256}, N = 6, float64")
    p.add_argument("--sizes", type=int, nargs="*", default=[1, 256, 4096])
    p.add_argument("--ns", type=int, nargs="*", default=[6, 8])
    p.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    p.add_argument("--solvers", nargs="*", default=list(SOLVERS), choices=list(SOLVERS))
    p.add_argument("--scipy-plans", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    if args.quick:
        args.sizes, args.ns, args.dtypes, args.scipy_plans = [1, 256], [6], ["float64"], 20
    solvers = {s: SOLVERS[s] for s in args.solvers}
    print(f"# eco_jax L-BFGS backend throughput, {datetime.date.today()}")
    print(f"# machine: {machine()}")
    print(f"# lbfgs = {eco.LbfgsConfig()}")
    print(
        f"# moving real-log plans (mean speed > {MIN_SPEED} m/s); scipy L-BFGS-B in its own "
        f"process on the first {args.scipy_plans} plans; ratio = scipy / ours"
    )
    print(
        "| solver | B | N | dtype | compile s | us/plan | iters med/mean/max | converged | agree "
        "| ratio |"
    )
    print("|" + "---|" * 10)
    bmax = max(args.sizes)
    for n in args.ns:
        data = moving_plans(n, bmax)
        k = min(args.scipy_plans, bmax)
        p, h, m = data
        ref = scipy_reference(p[:k], h[:k], m[:k])  # in a process of its own (no JAX there)
        j_ref, it_ref, t_ref = ref
        print(
            f"| scipy | - | {n} | float64 | - | {np.mean(t_ref) * 1e6:.0f} "
            f"| {np.median(it_ref):.0f}/{np.mean(it_ref):.1f}/{it_ref.max()} | - | - | 1 |",
            flush=True,
        )
        for dtype in args.dtypes:
            for b in args.sizes:
                repeats = args.repeats if b <= 4096 else 1
                _cell(n, dtype, b, data, ref, solvers, repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
