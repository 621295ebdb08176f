"""What the PyTorch bridge (``eco_jax.torch.refine``) costs beside ``eco.refine`` on numpy.

Run ``python bench/torch_bridge.py`` (B in {1, 64, 512}) or ``--quick`` (CI smoke, B in {1, 64}).
Plans: windows cut from the real logs in ../shared/data/driving_logs (the bundled nuScenes
sample if that folder is absent) with emulated policy noise (``emulate.PROFILES["vavam_like"]``),
N = 6 at 0.5 s, tiled to B, float64, default config.

Rows per B, in one run on the same plans, each the median of repeated warm calls (ms per call):

- ``eco.refine`` on numpy arrays (the reference);
- ``eco_torch.refine`` without grad (CPU tensors in and out through DLPack, refine's buckets);
- ``eco_torch.refine`` with ``requires_grad`` plans: forward (``jax.vjp`` of refine's program),
  and forward + ``backward()`` of a sum of the refined plan;
- the first call of the grad path at this B (its own compile: the vjp program is per shape).
"""

import argparse
import datetime
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _host import cpu_model  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LOGS = ROOT.parent / "shared" / "data" / "driving_logs"
DT = 0.5


def _plans(b: int):
    import jax

    from eco_jax import emulate, windows_from_log
    from eco_jax.data import io

    logs = io.load_logs(LOGS, "nuscenes_*.npz") if LOGS.is_dir() else io.load_sample()
    hs, ms, fs = [], [], []
    for log in logs:
        w = windows_from_log(log.times, log.ego_pose, K=2, N=6, dt=DT, stride=DT)
        hs.append(np.asarray(w.history))
        ms.append(np.asarray(w.history_mask))
        fs.append(np.asarray(w.future))
    h, m, f = (np.concatenate(a) for a in (hs, ms, fs))
    idx = np.arange(b) % len(f)
    p = emulate.emulate_batch(jax.random.key(0), f[idx], 1, emulate.PROFILES["vavam_like"], dt=DT)
    return np.asarray(p)[:, 0].astype(np.float64), h[idx], m[idx]


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def _row(b: int, repeats: int) -> dict:
    import torch

    import eco_jax as eco
    from eco_jax import torch as eco_torch

    p, h, m = _plans(b)
    tp, th, tm = torch.tensor(p), torch.tensor(h), torch.tensor(m)
    row = {"B": b, "numpy": _median_ms(lambda: eco.refine(p, h, m), repeats)}
    with torch.no_grad():
        row["torch"] = _median_ms(lambda: eco_torch.refine(tp, th, tm), repeats)

    def forward():
        return eco_torch.refine(tp.clone().requires_grad_(), th, tm)

    t = time.perf_counter()
    forward().plan.sum().backward()
    row["grad_first_s"] = time.perf_counter() - t
    row["grad_fwd"] = _median_ms(forward, repeats)
    row["grad_fwd_bwd"] = _median_ms(lambda: forward().plan.sum().backward(), repeats)
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CI smoke: B in {1, 64}, fewer repeats")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    sizes, repeats = ((1, 64), 5) if args.quick else ((1, 64, 512), 20)
    print(
        f"# eco_jax.torch bridge, {datetime.date.today()}, {cpu_model()}, "
        f"Python {platform.python_version()}, jax {jax.__version__}, torch {_torch_version()}"
    )
    print(
        "| B | eco.refine numpy ms | torch no-grad ms | torch grad fwd ms | fwd + bwd ms "
        "| grad first call s |"
    )
    print("|---|---|---|---|---|---|")
    for b in sizes:
        r = _row(b, repeats)
        print(
            f"| {b} | {r['numpy']:.2f} | {r['torch']:.2f} | {r['grad_fwd']:.2f} "
            f"| {r['grad_fwd_bwd']:.2f} | {r['grad_first_s']:.1f} |"
        )
    return 0


def _torch_version() -> str:
    import torch

    return torch.__version__


if __name__ == "__main__":
    sys.exit(main())
