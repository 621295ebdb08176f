"""LM step control: the default (``GaussNewtonConfig.damping_shrink`` 0.1, ``damping_grow`` 8,
``hybrid_rho`` 0.999) against the same damping with the old Newton switch (0.75), and against
Nielsen's 1/3 and 2 with 0.75 (the constants before), side by side in one process
(bench/RESULTS.md, issue 18).

Run ``python bench/damping.py`` (``--b 4096 --ns 6 8 --dtypes float64 float32 --rounds 3``;
``--quick``: B = 512, N = 6, float64, one round, the CI smoke). One process on one XLA thread
(``eco_jax.runtime.set_cpu_threads(1)``, the fastest pool on 2 cores); every configuration is
compiled first, then timed in alternating order (each round reverses it), so a drift in the
machine's load reaches all alike. Real-log plans (``refine_throughput.load_plans``, seed 1, the
plans of ``bench/cpu_threads.py``). Columns: mean / 90th percentile / largest LM iteration count,
converged fraction, the plans whose objective differs from the default's by more than 1e-6
relative (worse / better), us per plan (median of the warm calls of every round) and its ratio
to the default's.
"""

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
CONFIGS = {
    "default (0.1, 8, 0.999)": {},
    "(0.1, 8, 0.75)": {"hybrid_rho": 0.75},
    "Nielsen (1/3, 2, 0.75)": {"damping_shrink": 1 / 3, "damping_grow": 2.0, "hybrid_rho": 0.75},
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--b", type=int, default=4096, help="plans per call")
    p.add_argument("--ns", type=int, nargs="*", default=[6, 8])
    p.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--quick", action="store_true", help="CI smoke: B = 512, N = 6, f64, 1 round")
    args = p.parse_args(argv)
    if args.quick:
        args.b, args.ns, args.dtypes, args.rounds = 512, [6], ["float64"], 1

    from eco_jax import runtime

    runtime.set_cpu_threads(1, strict=False)  # a no-op if this process already started jax
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    sys.path.insert(0, str(HERE))
    import refine_throughput as rt

    import eco_jax as eco
    from eco_jax.solvers import GaussNewtonConfig

    print(f"# LM step control, B = {args.b}: {rt.machine()}")
    print(
        "| N | dtype | least shrink, nu after a step, Newton above rho | mean it | p90 | max "
        "| converged | worse / better than default by 1e-6 | us/plan | / default |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    cfgs = {k: GaussNewtonConfig(**v) for k, v in CONFIGS.items()}
    for n in args.ns:
        plans, hist, mask = rt.load_plans(n, args.b, seed=1)
        for dtype in args.dtypes:
            p_, h_ = plans.astype(dtype), hist.astype(dtype)

            def call(cfg, p_=p_, h_=h_, dtype=dtype):
                out = eco.refine(p_, h_, mask, dtype=dtype, solver=cfg)
                np.asarray(out.plan)
                return out

            res = {k: call(c) for k, c in cfgs.items()}  # compile and warm
            times = {k: [] for k in cfgs}
            order = list(cfgs)
            for r in range(args.rounds):
                for k in order if r % 2 == 0 else order[::-1]:
                    for _ in range(3):
                        t0 = time.perf_counter()
                        call(cfgs[k])
                        times[k].append(time.perf_counter() - t0)
            us = {k: 1e6 * float(np.median(v)) / args.b for k, v in times.items()}
            first = next(iter(res))
            ref = np.asarray(res[first].objective, np.float64)
            for k, out in res.items():
                obj = np.asarray(out.objective, np.float64)
                rel = (obj - ref) / (1.0 + np.abs(ref))
                it = np.asarray(out.iterations)
                print(
                    f"| {n} | {dtype} | {k} | {it.mean():.2f} | {np.percentile(it, 90):.0f} | "
                    f"{it.max()} | {np.mean(out.converged):.4f} | {np.sum(rel > 1e-6)} / "
                    f"{np.sum(rel < -1e-6)} | {us[k]:.2f} | {us[k] / us[first]:.2f} |",
                    flush=True,
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
