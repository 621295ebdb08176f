"""The ``eco-jax`` command line: ``demo`` (and the commands other modules add below).

Only this module prints or shows progress. It sets ``jax_enable_x64`` for float64 runs.
"""

import argparse
import sys
import time

import numpy as np


def _setup_jax(dtype: str) -> None:
    import jax

    jax.config.update("jax_enable_x64", dtype == "float64")


def _demo_data(samples: int, seed: int, n: int, k: int, dt: float):
    import jax

    from . import emulate
    from .data import io
    from .data.logs import windows_from_log

    hist, mask, fut = [], [], []
    for log in io.load_sample():
        w = windows_from_log(log.times, log.ego_pose, K=k, N=n, dt=dt, stride=0.5)
        hist.append(np.asarray(w.history))
        mask.append(np.asarray(w.history_mask))
        fut.append(np.asarray(w.future))
    hist, mask, fut = np.concatenate(hist), np.concatenate(mask), np.concatenate(fut)
    plans = np.asarray(emulate.emulate_batch(jax.random.key(seed), fut, samples, dt=dt))
    return plans, hist, mask, fut


def cmd_demo(args) -> int:
    """Refine the bundled real-log sample's emulated plans and print a summary."""
    _setup_jax(args.dtype)
    from .refine import refine

    plans, hist, mask, fut = _demo_data(args.samples, args.seed, args.n, args.k, args.dt)
    w, s = plans.shape[:2]
    hist_b = np.broadcast_to(hist[:, None], (w, s) + hist.shape[1:])
    mask_b = np.broadcast_to(mask[:, None], (w, s) + mask.shape[1:])
    t0 = time.perf_counter()
    res = refine(plans, hist_b, mask_b, dt=args.dt, dtype=args.dtype)
    t1 = time.perf_counter()
    res = refine(plans, hist_b, mask_b, dt=args.dt, dtype=args.dtype)
    t2 = time.perf_counter()
    count = int(np.prod(res.objective.shape))
    print("eco-jax demo: bundled nuScenes sample (CC BY-NC-SA 4.0), emulated policy plans")
    print(f"  plans refined        {count}  ({w} windows x {s} samples, N={args.n}, K={args.k})")
    print(f"  median iterations    {np.median(res.iterations):.0f}")
    print(f"  converged            {np.mean(res.converged) * 100:.1f} %")
    print(f"  objective before     median {np.median(res.initial_objective):.3f}")
    print(f"  objective after      median {np.median(res.objective):.3f}")
    print(f"  wall time            {t1 - t0:.2f} s first call (with compile), {t2 - t1:.3f} s warm")
    print(f"                       {(t2 - t1) / count * 1e6:.0f} us per plan warm")
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="refine the bundled sample's emulated plans")
    p.add_argument("--samples", type=int, default=4, help="emulated plans per window")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, default=6, help="plan waypoints N")
    p.add_argument("--k", type=int, default=2, help="history poses K")
    p.add_argument("--dt", type=float, default=0.5, help="waypoint period, s")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.set_defaults(func=cmd_demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="eco-jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
