"""Autoware's QP smoother (``eco_jax.qp_smoother``) against OSQP run as Autoware runs it, beside
``eco.refine``.

Run ``python bench/qp_smoother.py`` (full table) or ``--quick`` (CI smoke, B in {1, 64}, fewer
OSQP plans, under a minute on an idle 2-core machine). Plans: (history, future) windows cut from
the real logs in ../shared/data/driving_logs (nuScenes, KITTI, comma2k19; the bundled nuScenes
sample if that folder is absent), with emulated policy noise (``emulate.PROFILES["vavam_like"]``),
N = 6 at 0.5 s, tiled to B, float64.

Rows, all in one run on the same plans:

- ``qp_smoother.smooth`` (END_FREE, Autoware's defaults): first call (trace, compile and run:
  each B is a new shape), then the warm time per plan, the median of repeated calls; at B = 1,
  one plan per call (the closed-loop use), the median over 20 plans of 3 passes after a warm-up.
- OSQP as Autoware runs it (``TrajectoryQPSmoother::solve_qp_problem``): a new solver per plan,
  setup + solve timed, at Autoware's settings (eps_abs = eps_rel = 1e-4, max_iter 100,
  polishing on; ``autoware_osqp_interface``: alpha 1.6, eps_prim_inf = eps_dual_inf = 1e-4, warm
  start) on the same resampled points and fidelity weights. P, q and A (Autoware's
  ``prepare_osqp_matrices``, sparse here) are built before the clock starts. The loop runs in a
  fresh Python process that never imports JAX (a JAX process's idle thread pool can slow a
  single-threaded loop), one plan at a time, and times the first ``--osqp-plans`` plans.
  Plans whose path is shorter than 0.5 m are left out (Autoware skips them, and the closed
  form returns them as they are). Its iterations and status are reported, and the largest
  position difference from the closed form, at the plan's instants and over every 0.1 s point
  (Autoware keeps the input plan when the status is not "solved"; the count of those is
  printed).
- ``eco.refine`` with the default config at the same B: first call, then warm (the second call);
  B = 1 as for smooth.
"""

import argparse
import datetime
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # the OSQP loop's fair single-thread setting

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _host import cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT.parent / "shared" / "data" / "driving_logs"
DT = 0.5  # s, the plans' period
# Autoware's OSQP settings: trajectory_qp_smoother.param.yaml (eps, max_iter) and
# autoware_osqp_interface's constructor (alpha, infeasibility tolerances, warm start, polishing)
AUTOWARE_OSQP = dict(
    eps_abs=1e-4,
    eps_rel=1e-4,
    max_iter=100,
    polishing=True,
    alpha=1.6,
    eps_prim_inf=1e-4,
    eps_dual_inf=1e-4,
    warm_starting=True,
    verbose=False,
)
LATENCY_PLANS = 20  # B = 1: plans per pass


# --- the OSQP side (its own process: numpy, scipy and osqp only) ---------------------------


def osqp_data(p0, w, *, w_smooth, tau, fixed_start, fixed_end):
    """Autoware's QP for one plan: (P upper triangle, q, A, l, u), x = (x_0, y_0, x_1, ...).

    minimise 1/2 x^T P x + q^T x, P = ((w_smooth / tau^2) D^T D + diag(w)) (x) I_2, q = -w p0,
    the first `fixed_start` and last `fixed_end` points held by equality rows."""
    import scipy.sparse as sp

    f = p0.shape[0]
    d = sp.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(f - 2, f))
    hess = (w_smooth / tau**2) * (d.T @ d) + sp.diags(w)
    p = sp.triu(sp.kron(hess, sp.eye(2)), format="csc")
    fixed = np.r_[np.arange(fixed_start), np.arange(f - fixed_end, f)]
    cols = (2 * fixed[:, None] + np.arange(2)).ravel()
    a = sp.csc_matrix((np.ones(cols.size), (np.arange(cols.size), cols)), shape=(cols.size, 2 * f))
    b = p0.ravel()[cols]
    return p, -np.repeat(w, 2) * p0.ravel(), a, b, b


def osqp_worker(src: str, dst: str) -> int:
    """Solve every plan of `src` as Autoware does; write x, iterations, status, seconds."""
    import osqp

    with np.load(src) as f:
        p0, w, cfg = f["p0"], f["w"], {k: float(f[k]) for k in ("w_smooth", "tau")}
        fixed = {k: int(f[k]) for k in ("fixed_start", "fixed_end")}
    data = [osqp_data(p, ww, **cfg, **fixed) for p, ww in zip(p0, w, strict=True)]
    xs, its, status, secs = [], [], [], []
    for qp in data:
        t0 = time.perf_counter()
        solver = osqp.OSQP()
        solver.setup(*qp, **AUTOWARE_OSQP)
        t1 = time.perf_counter()
        res = solver.solve(raise_error=False)
        secs.append((time.perf_counter() - t0, t1 - t0))
        xs.append(res.x.reshape(-1, 2))
        its.append(res.info.iter)
        status.append(res.info.status_val)
    solved = int(osqp.SolverStatus.OSQP_SOLVED)
    np.savez(dst, x=np.stack(xs), it=np.array(its), status=np.array(status), t=np.array(secs),
             solved=solved)  # fmt: skip
    return 0


def run_osqp(p0, w, config):
    """``osqp_worker`` in a fresh process: (x (P, F, 2), iterations, status, (P, 2) seconds
    (setup + solve, setup), the "solved" status value)."""
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(src, p0=p0, w=w, w_smooth=config.weight_smoothness, tau=config.time_step,
                 fixed_start=config.fixed_start, fixed_end=config.fixed_end)  # fmt: skip
        env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_"))}
        cmd = [sys.executable, __file__, "--osqp-worker", str(src), str(dst)]
        subprocess.run(cmd, check=True, env=env)
        with np.load(dst) as d:
            return d["x"], d["it"], d["status"], d["t"], int(d["solved"])


# --- the JAX side --------------------------------------------------------------------------


def load_plans(n: int, b: int, seed: int = 0):
    """(plans, history, mask) numpy arrays: b vavam_like plans of n waypoints from real logs."""
    import jax

    import eco_jax as eco
    from eco_jax import emulate
    from eco_jax.data import io

    logs = io.load_logs(LOGS) if LOGS.is_dir() else io.load_sample()
    hs, ms, fs = [], [], []
    for log in logs:
        w = eco.windows_from_log(log.times, log.ego_pose, K=2, N=n, dt=DT, stride=DT)
        hs.append(np.asarray(w.history))
        ms.append(np.asarray(w.history_mask))
        fs.append(np.asarray(w.future))
    h, m, f = np.concatenate(hs), np.concatenate(ms), np.concatenate(fs)
    samples = -(-b // len(f))
    profile = emulate.PROFILES["vavam_like"]
    plans = np.asarray(emulate.emulate_batch(jax.random.key(seed), f, samples, profile, dt=DT))
    plans = plans.transpose(1, 0, 2, 3).reshape(-1, n, 3)  # sample-major: mixes scenes early
    perm = np.random.default_rng(seed).permutation(len(plans))[:b]
    return plans[perm], h[perm % len(f)], m[perm % len(f)]


def _block(out):
    import jax

    return jax.block_until_ready(out)


def time_batch(call, args, b, repeats):
    """(first call s, warm s per plan, output): `call(*args)` on the first b plans."""
    sub = [a[:b] for a in args]
    t0 = time.perf_counter()
    out = _block(call(*sub))
    first = time.perf_counter() - t0
    if b == 1:
        lat = []
        for r in range(4):  # a warm-up pass, then 3 timed passes over LATENCY_PLANS plans
            for i in range(min(LATENCY_PLANS, len(args[0]))):
                one = [a[i : i + 1] for a in args]
                t0 = time.perf_counter()
                _block(call(*one))
                if r:
                    lat.append(time.perf_counter() - t0)
        return first, float(np.median(lat)), out
    warm = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(call(*sub))
        warm.append(time.perf_counter() - t0)
    return first, float(np.median(warm)) / b, out


def machine() -> str:
    import jax

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{os.cpu_count()} cores, {cpu_model()}, {platform.python_version()}, jax "
        f"{jax.__version__}, device {jax.devices()[0].platform}, load average {load:.1f} at start"
    )


def _row(method, b, n, first, per, extra="-"):
    b_col = "1 (latency)" if b == 1 else b
    first_col = "-" if first is None else f"{first:.2f}"
    print(
        f"| {method} | {b_col} | {n} | float64 | {first_col} | {per * 1e6:.1f} "
        f"| {1 / per:.0f} | {extra} |",
        flush=True,
    )


def osqp_rows(plans, k, n):
    """The OSQP row and its agreement with the closed form, on the first k plans whose path is
    at least ``MIN_PATH`` long (Autoware skips the others, and so does the closed form)."""
    import jax

    from eco_jax import qp_smoother as qs

    config = qs.END_FREE
    r = qs.substeps(DT, config.time_step)
    p0 = np.asarray(jax.jit(jax.vmap(lambda p: qs.resample(p[:, :2], r)))(plans))
    moving = np.linalg.norm(np.diff(p0, axis=1), axis=-1).sum(-1) >= qs.MIN_PATH
    plans, p0 = plans[moving][:k], p0[moving][:k]
    w = jax.vmap(lambda q: qs.fidelity_weights(q, config))(p0)
    points = jax.jit(jax.vmap(lambda q: qs.smooth_points(q, config)))(p0)
    closed = np.asarray(qs.smooth(plans, config=config, dt=DT))
    x, it, status, times, solved = run_osqp(p0, np.asarray(w), config)
    secs, setup = times[:, 0], times[:, 1]
    ok = status == solved
    at_plan = np.abs(x[:, r::r] - closed[..., :2]).max()
    every = np.abs(x - np.asarray(points)).max()
    k = len(plans)
    _row(f"OSQP per plan, Autoware's settings ({k} plans)", "1 (per plan)", n, None,
         float(np.median(secs)), f"iterations {np.median(it):.0f}/{it.max()}; setup "
         f"{np.median(setup) * 1e6:.0f} us of it (median)")  # fmt: skip
    print(
        f"# OSQP at Autoware's settings vs the closed form, max |position difference|: "
        f"{at_plan:.1e} m at the plan's instants, {every:.1e} m over every 0.1 s point; "
        f"{ok.sum()}/{k} solved ({k - ok.sum()} where Autoware would keep the input); OSQP "
        f"setup + solve mean {np.mean(secs) * 1e6:.0f} us, max {secs.max() * 1e6:.0f} us; "
        f"{np.mean(~moving) * 100:.1f}% of the plans are shorter than {qs.MIN_PATH} m (left "
        "as they are by both)",
        flush=True,
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="CI smoke: B in {1, 64}, 100 OSQP plans")
    p.add_argument("--sizes", type=int, nargs="*", default=[1, 64, 4096])
    p.add_argument("--n", type=int, default=6, help="waypoints per plan")
    p.add_argument("--osqp-plans", type=int, default=1000)
    p.add_argument("--osqp-worker", nargs=2, metavar=("IN", "OUT"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.osqp_worker:
        return osqp_worker(*args.osqp_worker)
    if args.quick:
        args.sizes, args.osqp_plans = [1, 64], 100
    import jax

    jax.config.update("jax_enable_x64", True)
    import eco_jax as eco
    from eco_jax import qp_smoother as qs

    print(f"# eco_jax qp_smoother vs OSQP vs refine, {datetime.date.today()}")
    print(f"# machine: {machine()}")
    print("| method | B | N | dtype | first call s | warm us/plan | plans/s | notes |")
    print("|" + "---|" * 8)
    plans, hist, mask = load_plans(args.n, max(max(args.sizes), 2 * args.osqp_plans))
    n = args.n

    def smooth(pl):
        return qs.smooth(pl, config=qs.END_FREE, dt=DT)

    def refine(pl, h, m):
        return eco.refine(pl, h, m)

    for b in args.sizes:
        first, per, _ = time_batch(smooth, (plans,), b, 5)
        _row("`qp_smoother.smooth`", b, n, first, per)
    osqp_rows(plans, args.osqp_plans, n)
    for b in args.sizes:
        first, per, res = time_batch(refine, (plans, hist, mask), b, 3 if b <= 4096 else 1)
        _row("`eco.refine` (default config)", b, n, first, per,
             f"converged {np.mean(res.converged) * 100:.1f}%")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
