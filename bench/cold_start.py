"""Cold start: what a fresh process pays for its first ``eco.refine``, beside scipy's loop.

Every cell is a fresh Python process (``subprocess``), the cells alternating between eco_jax
and the bench's scipy reference (``_scipy_reference``: L-BFGS-B one plan at a time, the
paper's solver) on the same real-log plans:

- ``cold``: ``import eco_jax`` and its first ``eco.refine(P, H, M)`` with no compilation
  cache (what a library user gets by default), every program compiled;
- ``warm``: the same with ``runtime.use_compilation_cache(DIR)`` on a directory that a
  previous process filled (the ``eco-jax`` commands' setting, a library user's opt-in);
- ``scipy``: ``import scipy.optimize`` and the per-plan loop in its own process.

The process wall time is taken by the parent around ``subprocess.run`` for both sides, import
and interpreter start included. XLA compilations are counted with jax's own monitoring events
(``/jax/core/compile/backend_compile_duration``), never by timing. Then one process makes 20
calls with batch sizes drawn from [1, 5000] (seeded): its total time and compilations; and the
``eco-jax demo`` and ``eco-jax refine`` commands end to end, cold and warm.

    python bench/cold_start.py            # the full table (about 10 minutes on 2 cores)
    python bench/cold_start.py --quick    # CI smoke: B in {1, 100}, N = 6, fewer calls
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _host import cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCIPY = Path(__file__).with_name("_scipy_reference.py")

# the eco_jax cell: import, optional cache, the first refine; JSON on stdout
ECO_CELL = """
import json, sys, time
t0 = time.perf_counter()
import numpy as np
import jax
t_jax = time.perf_counter()
import eco_jax as eco
t_eco = time.perf_counter()
from eco_jax import runtime
compiles = []
EVENT = "/jax/core/compile/backend_compile_duration"  # one per XLA compilation
jax.monitoring.register_event_duration_secs_listener(
    lambda e, d, **k: compiles.append(d) if e == EVENT else None)
src, cache, sizes = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
if cache:
    runtime.use_compilation_cache(cache)
with np.load(src) as f:
    P, H, M = f["plans"], f["hist"], f["mask"]
calls = []
for b in sizes:
    t = time.perf_counter()
    res = eco.refine(P[:b], H[:b], M[:b])
    calls.append(time.perf_counter() - t)
print(json.dumps({"import_jax": t_jax - t0, "import_eco": t_eco - t_jax, "calls": calls,
                  "compiles": len(compiles), "compile_s": sum(compiles),
                  "converged": float(np.mean(res.converged))}))
"""

JAX_ALONE = "import time; t = time.perf_counter(); import jax; print(time.perf_counter() - t)"


def _env(**extra) -> dict:
    """The user's environment: none of the test suite's or a previous bench's jax settings."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "XLA_", "NPROC"))}
    env.pop("ECO_JAX_CACHE", None)
    env.update(OPENBLAS_NUM_THREADS="1", **extra)
    return env


def eco_cell(src: Path, sizes: list[int], cache: str = "") -> dict:
    """One fresh process: import + refine calls of `sizes` plans; its wall time and JSON."""
    t = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", ECO_CELL, str(src), cache, json.dumps(sizes)],
        env=_env(),
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["wall"] = time.perf_counter() - t
    return out


def scipy_cell(src: Path, b: int, tmp: Path) -> float:
    """One fresh process: import scipy and solve the first `b` plans one at a time (wall s)."""
    with np.load(src) as f:
        part = tmp / f"scipy_{b}.npz"
        np.savez(part, plans=f["plans"][:b], hist=f["hist"][:b], mask=f["mask"][:b])
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, str(SCIPY), str(part), str(tmp / "scipy_out.npz"), "paper"],
        env=_env(),
        check=True,
        cwd=ROOT,
    )
    return time.perf_counter() - t


def cli_cell(argv: list[str], cache: str) -> float:
    """One ``eco-jax`` command end to end in a fresh process (wall s), the program's own
    settings (its small-loop kernels), the cache in `cache` ("0": none)."""
    t = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "eco_jax.cli", *argv],
        env=_env(ECO_JAX_CACHE=cache),
        check=True,
        cwd=ROOT,
        capture_output=True,
    )
    return time.perf_counter() - t


def _plans(n: int, b: int, path: Path) -> Path:
    from refine_throughput import load_plans

    plans, hist, mask = load_plans(n, b)
    np.savez(path, plans=plans, hist=hist, mask=mask)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke: B in {1, 100}, N = 6")
    ap.add_argument("--calls", type=int, default=20, help="calls in the sequence")
    args = ap.parse_args(argv)
    sizes = [1, 100] if args.quick else [1, 10, 100, 1000, 4096]
    ns = [6] if args.quick else [6, 8]
    calls = 6 if args.quick else args.calls
    load = os.getloadavg()[0]
    print(
        f"# cold start, fresh processes: {os.cpu_count()} cores, {cpu_model()}, Python "
        f"{sys.version.split()[0]}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"load average {load:.1f} at start"
    )
    jax_alone = float(
        subprocess.run(
            [sys.executable, "-c", JAX_ALONE], env=_env(), capture_output=True, text=True
        ).stdout
    )
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows, imports = [], []
        print(
            "| N | B | eco cold: process s | import eco s | first refine s | compiles "
            "| eco warm: process s | first refine s | scipy: process s | scipy / eco cold "
            "| scipy / eco warm |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for n in ns:
            src = _plans(n, max(sizes), tmp / f"plans_{n}.npz")
            for b in sizes:
                cache = str(tmp / f"xla_{n}_{b}")
                cold = eco_cell(src, [b])  # no cache: the library default
                sp = scipy_cell(src, b, tmp)
                eco_cell(src, [b], cache)  # fills the cache
                warm = eco_cell(src, [b], cache)
                imports.append(cold["import_eco"])
                rows.append((n, b, cold, warm, sp))
                print(
                    f"| {n} | {b} | {cold['wall']:.2f} | {cold['import_eco']:.2f} "
                    f"| {cold['calls'][0]:.2f} | {cold['compiles']} | {warm['wall']:.2f} "
                    f"| {warm['calls'][0]:.2f} | {sp:.2f} | {sp / cold['wall']:.2f} "
                    f"| {sp / warm['wall']:.2f} |",
                    flush=True,
                )
        print(
            f"# import jax alone {jax_alone:.2f} s; import eco_jax after it "
            f"{np.median(imports):.2f} s (median; target <= 0.15 s)"
        )
        _sequence(tmp, ns[0], calls)
        _commands(tmp)
    return 0


def _sequence(tmp: Path, n: int, calls: int) -> None:
    rng = np.random.default_rng(0)
    sizes = [int(b) for b in rng.integers(1, 5001, calls)]
    src = _plans(n, max(sizes), tmp / f"seq_{n}.npz")
    one = eco_cell(src, [max(sizes)])
    seq = eco_cell(src, sizes)
    print(f"# sequence: {calls} calls, N = {n}, float64, B drawn from [1, 5000] (seed 0): {sizes}")
    print("| process | calls | total s | compiles | XLA compile s | slowest call s |")
    print("|---|---|---|---|---|---|")
    print(
        f"| one cold call, B = {max(sizes)} | 1 | {one['wall']:.2f} | {one['compiles']} "
        f"| {one['compile_s']:.2f} | {one['calls'][0]:.2f} |"
    )
    print(
        f"| the sequence | {calls} | {seq['wall']:.2f} | {seq['compiles']} "
        f"| {seq['compile_s']:.2f} | {max(seq['calls']):.2f} |"
    )
    print(f"# sequence / one cold call: {seq['wall'] / one['wall']:.2f} (target <= 2)")


def _commands(tmp: Path) -> None:
    data = tmp / "plans.npz"
    cache = str(tmp / "xla_cli")
    subprocess.run(
        [sys.executable, "-m", "eco_jax.cli", "convert", str(data), "--samples", "2"],
        env=_env(ECO_JAX_CACHE="0"),
        check=True,
        cwd=ROOT,
        capture_output=True,
    )
    print("| command | cold s (no cache) | warm s (cache filled by the run before) |")
    print("|---|---|---|")
    out = tmp / "out"

    def run(argv, cache_dir):  # each run writes a fresh OUT (refine resumes an existing one)
        shutil.rmtree(out, ignore_errors=True)
        return cli_cell(argv, cache_dir)

    for name, argv in (
        ("eco-jax demo", ["demo"]),
        ("eco-jax refine", ["refine", str(data), str(out)]),
    ):
        cold = run(argv, "0")
        run(argv, cache)  # fills the cache
        warm = run(argv, cache)
        print(f"| `{name}` | {cold:.2f} | {warm:.2f} |", flush=True)


if __name__ == "__main__":
    sys.exit(main())
