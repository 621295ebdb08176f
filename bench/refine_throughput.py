"""Throughput of batched eco.refine against the paper's per-plan scipy L-BFGS-B loop.

Run ``python bench/refine_throughput.py`` (full table) or ``--quick`` (CI smoke, < 1 minute on an
idle 2-core machine). Plans: (history, future) windows cut from the real logs in
../shared/data/driving_logs (nuScenes, KITTI, comma2k19; the bundled nuScenes sample if that folder
is absent), with emulated policy sampling noise (``eco_jax.emulate``), tiled to B.

Columns: compile time (first call minus a warm call), warm wall time per plan (median of repeats),
plans/s, median / max iterations, scipy L-BFGS-B per-plan time (independent numpy objective with
an analytic gradient, ``bench/_scipy_reference.py``, one plan at a time, OpenBLAS pinned to one
thread; timed on the first ``--scipy-plans`` plans and extrapolated per plan), the ratio, and the
objective agreement on those plans: the fraction with eco objective <= scipy's + rtol |scipy's|
(rtol 1e-6 in float64, 1e-4 in float32, the float32 tolerance of the solvers). The B = 1 row is
the closed-loop latency: one plan per call, the median of 3 passes over the first 20 plans after
one warm-up pass, against the median scipy time of the same 20 plans; the row after it times
the same calls through ``eco.Refiner`` (compiled once for one plan, no per-call option checks;
its compile column is the construction, which compiles). Every row is run for each
turn-penalty variant of ``--turns`` (default "paper" and "scaled", eco_jax issue 16), each
against scipy on the same variant of the objective.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # scipy's fair single-thread setting

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _roofline  # noqa: E402
import _scipy_reference  # noqa: E402
from _host import cpu_model  # noqa: E402

import eco_jax as eco  # noqa: E402
from eco_jax import emulate  # noqa: E402
from eco_jax.data import io  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT.parent / "shared" / "data" / "driving_logs"


def load_plans(n: int, b: int, seed: int = 0):
    """(plans, history, mask) numpy arrays with b plans of n waypoints from real logs."""
    logs = io.load_logs(LOGS) if LOGS.is_dir() else io.load_sample()
    hs, ms, fs = [], [], []
    for log in logs:
        w = eco.windows_from_log(log.times, log.ego_pose, K=2, N=n, dt=0.5, stride=0.5)
        hs.append(np.asarray(w.history))
        ms.append(np.asarray(w.history_mask))
        fs.append(np.asarray(w.future))
    h, m, f = np.concatenate(hs), np.concatenate(ms), np.concatenate(fs)
    samples = -(-b // len(f))
    plans = np.asarray(emulate.emulate_batch(jax.random.key(seed), f, samples, dt=0.5))
    plans = plans.transpose(1, 0, 2, 3).reshape(-1, n, 3)  # sample-major: mixes scenes early
    idx = np.arange(b)
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(plans))[:b] if len(plans) >= b else idx % len(plans)
    return plans[perm], h[perm % len(f)], m[perm % len(f)]


def time_refine(plans, hist, mask, solver, dtype, repeats, turn="paper"):
    t0 = time.perf_counter()
    res = eco.refine(plans, hist, mask, solver=solver, dtype=dtype, turn=turn)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = eco.refine(plans, hist, mask, solver=solver, dtype=dtype, turn=turn)
        times.append(time.perf_counter() - t0)
    warm = float(np.median(times))
    return res, max(first - warm, 0.0), warm


def _latency(call, plans, hist, mask, m):
    """Median seconds of `call(plan, history, mask)` on one plan: a warm-up pass over the first
    `m` plans, then 3 timed passes."""
    lat = []
    for r in range(4):
        for i in range(m):
            t0 = time.perf_counter()
            call(plans[i], hist[i], mask[i])
            if r:
                lat.append(time.perf_counter() - t0)
    return float(np.median(lat))


def _row(turn, b, n, dtype, plans, hist, mask, k, ref, solver, label=None):
    """Time one (turn, B, N, dtype) cell and print its table row (first column `label`)."""
    label = turn if label is None else label
    j_ref, t_ref, scipy_ms = ref
    rtol = 1e-6 if dtype == "float64" else 1e-4
    if b == 1:  # warm latency: one plan per call, the closed-loop use
        _, comp, _ = time_refine(plans[:1], hist[:1], mask[:1], solver, dtype, 1, turn)
        m = min(20, k)
        warm = _latency(
            lambda p, h, q: eco.refine(p, h, q, solver=solver, dtype=dtype, turn=turn),
            plans, hist, mask, m,
        )  # fmt: skip
        ref_one = float(np.median(t_ref[:m]))
        res = eco.refine(plans[:k], hist[:k], mask[:k], solver=solver, dtype=dtype, turn=turn)
        agree = np.mean(res.objective <= j_ref + rtol * np.abs(j_ref))
        print(
            f"| {label} | 1 (latency) | {n} | {dtype} | {comp:.1f} | {warm * 1e6:.0f} "
            f"| {1 / warm:.0f} | {np.median(res.iterations):.0f}/"
            f"{res.iterations.max()} | {ref_one * 1e3:.2f} | {ref_one / warm:.1f} "
            f"| {agree * 100:.1f}% |",
            flush=True,
        )
        # the same plans through eco.Refiner (compiled once for one unbatched plan: the entry
        # point of the adapters and the gRPC proxy); same program, so the same iterations
        t0 = time.perf_counter()
        one = eco.Refiner(plans.shape[-2], hist.shape[-2], batch=(), d=plans.shape[-1],
                          solver=solver, dtype=dtype, turn=turn)  # fmt: skip
        comp_r = time.perf_counter() - t0
        warm_r = _latency(one, plans, hist, mask, m)
        print(
            f"| {label}, `eco.Refiner` | 1 (latency) | {n} | {dtype} | {comp_r:.1f} "
            f"| {warm_r * 1e6:.0f} | {1 / warm_r:.0f} | (same) | {ref_one * 1e3:.2f} "
            f"| {ref_one / warm_r:.1f} | (same) |",
            flush=True,
        )
        return warm, res.iterations
    repeats = 3 if b <= 4096 else 1
    res, comp, warm = time_refine(plans[:b], hist[:b], mask[:b], solver, dtype, repeats, turn)
    per = warm / b
    kk = min(k, b)
    obj = res.objective[:kk]
    agree = np.mean(obj <= j_ref[:kk] + rtol * np.abs(j_ref[:kk]))
    print(
        f"| {label} | {b} | {n} | {dtype} | {comp:.1f} | {per * 1e6:.1f} "
        f"| {1 / per:.0f} | {np.median(res.iterations):.0f}/{res.iterations.max()} "
        f"| {scipy_ms:.2f} | {scipy_ms * 1e-3 / per:.0f} | {agree * 100:.1f}% |",
        flush=True,
    )
    return per, res.iterations


def scipy_reference(plans, hist, mask, turn="paper", own_process=True):
    """scipy L-BFGS-B plan by plan: (J, iterations, seconds per plan).

    With `own_process` the loop runs in a fresh Python process that never imports JAX (a JAX
    process's idle thread pool can slow a scipy loop that runs after it); otherwise here.
    """
    if not own_process:
        return _scipy_reference.solve_all(plans, hist, mask, turn)
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, plans=plans, hist=hist, mask=mask)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        script = Path(__file__).with_name("_scipy_reference.py")
        subprocess.run([sys.executable, str(script), src, dst, turn], check=True, env=env)
        with np.load(dst) as d:
            return d["j"], d["it"], d["t"]


def moving(plans, hist, mask, dt=0.5, speed=1.0):
    """(B,) True for a moving plan: the policy's mean speed over the plan > `speed` m/s."""
    return np.linalg.norm(plans[:, -1, :2], axis=-1) / (plans.shape[1] * dt) > speed


def machine() -> str:
    model = cpu_model()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    from eco_jax import runtime

    pool = runtime.cpu_threads()
    return (
        f"{os.cpu_count()} cores, {model}, {platform.python_version()}, jax {jax.__version__}, "
        f"device {jax.devices()[0].platform}, XLA CPU pool "
        f"{'of the CPU count' if pool is None else pool}, load average {load:.1f} at start"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help="CI smoke: B in {1, 256}, N = 6, float64",
    )
    p.add_argument("--solver", default="lm", help="'lm' (default backend) or 'lbfgs'")
    p.add_argument("--sizes", type=int, nargs="*", default=[1, 64, 1024, 4096, 16384])
    p.add_argument("--ns", type=int, nargs="*", default=[6, 8])
    p.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    p.add_argument("--scipy-plans", type=int, default=100)
    p.add_argument("--turns", nargs="*", default=["paper", "scaled"], help="turn variants")
    p.add_argument(
        "--no-split",
        dest="split",
        action="store_false",
        help="skip the moving / parked rows",
    )
    p.add_argument(
        "--cpu-threads",
        type=int,
        default=None,
        help="XLA CPU pool size of this process (eco_jax.runtime; default: XLA's own)",
    )
    args = p.parse_args(argv)
    if args.cpu_threads is not None:
        from eco_jax import runtime

        runtime.set_cpu_threads(args.cpu_threads)  # before the first jax computation
    if args.quick:
        args.sizes, args.ns, args.dtypes, args.scipy_plans = [1, 256], [6], ["float64"], 20
    jax.config.update("jax_enable_x64", True)
    print(f"# eco_jax refine throughput, solver={args.solver}, {datetime.date.today()}")
    print(f"# machine: {machine()}")
    print(
        "# scipy: L-BFGS-B, numpy objective + analytic gradient, one plan at a time, on the first"
        f" {args.scipy_plans} plans of each N (per-plan time extrapolated); ratio = scipy / eco"
    )
    head = (
        "| turn | B | N | dtype | compile s | us/plan | plans/s | iters med/max | scipy ms/plan "
        "| ratio | agree |"
    )
    print(head)
    print("|" + "---|" * 11)
    peaks = {d: _roofline.peak_gflops(d) for d in args.dtypes}
    for n in args.ns:
        plans, hist, mask = load_plans(n, max(args.sizes))
        k = min(args.scipy_plans, len(plans))
        refs = {}
        for turn in args.turns:
            j_ref, it_ref, t_ref = scipy_reference(plans[:k], hist[:k], mask[:k], turn)
            scipy_ms = float(np.mean(t_ref)) * 1e3
            refs[turn] = j_ref, t_ref, scipy_ms
            print(
                f"| {turn} | scipy | {n} | float64 | - | {scipy_ms * 1e3:.0f} "
                f"| {1e3 / scipy_ms:.0f} | {np.median(it_ref):.0f}/{it_ref.max()} "
                f"| {scipy_ms:.2f} | 1 | - |",
                flush=True,
            )
        t_here = scipy_reference(plans[:k], hist[:k], mask[:k], args.turns[0], own_process=False)
        print(
            f"# scipy timed in its own process (the rows): {refs[args.turns[0]][2]:.2f} ms/plan; "
            f"the same plans in this JAX process: {np.mean(t_here[2]) * 1e3:.2f} ms/plan",
            flush=True,
        )
        flops_iter = {
            d: _roofline.flops_per_iteration(plans[0], hist[0], mask[0], d) for d in args.dtypes
        }
        rb = max([b for b in args.sizes if b <= 4096] or [max(args.sizes)])
        # the variants of one (dtype, B) run back to back: on a shared machine only ratios
        # measured close together mean anything
        for dtype in args.dtypes:
            for b in args.sizes:
                for turn in args.turns:
                    per, iters = _row(
                        turn, b, n, dtype, plans, hist, mask, k, refs[turn], args.solver
                    )
                    if b == rb and turn == args.turns[0]:
                        print(
                            _roofline.roofline_line(
                                per * 1e6, iters, n, peaks[dtype], flops_iter[dtype]
                            )
                            + f" [{dtype}, B = {b}, N = {n}]",
                            flush=True,
                        )
        if args.split and rb > 1:
            _moving_rows(n, rb, k, args)
    return 0


def _moving_rows(n, b, k, args):
    """The paper-objective ratio at B = `b`, float64, for moving and for nearly parked plans."""
    plans, hist, mask = load_plans(n, 4 * b, seed=1)
    is_moving = moving(plans, hist, mask)
    for label, keep in (("moving", is_moving), ("parked", ~is_moving)):
        p, h, m = plans[keep][:b], hist[keep][:b], mask[keep][:b]
        kk = min(k, len(p))
        j_ref, _, t_ref = scipy_reference(p[:kk], h[:kk], m[:kk], "paper")
        ref = j_ref, t_ref, float(np.mean(t_ref)) * 1e3
        print(f"# {label} plans (mean plan speed {'>' if label == 'moving' else '<='} 1 m/s):")
        _row("paper", len(p), n, "float64", p, h, m, kk, ref, args.solver, f"paper, {label}")

    return 0


if __name__ == "__main__":
    sys.exit(main())
