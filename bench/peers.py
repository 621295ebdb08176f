"""ECO's presets against Autoware's QP smoother, side by side on the same real-log plans.

Run ``python bench/peers.py`` (held-out logs and the training logs, every plan kind) or
``--quick`` (CI smoke, held-out logs, few windows, < 2 minutes). ``--ablation`` adds the
alternatives measured and dropped on the training logs: fixed deviation weights and other gains
of the adaptive rule (computed here per plan, independently of ``cost.adaptive_weights``).

Split: the held-out logs are the learned policies' evaluation scenes
(``policies.features.is_eval_log``: the four bundled nuScenes scenes); the training logs are the
rest of ../shared/data/driving_logs (KITTI-00, the comma2k19 highway segment, six nuScenes
scenes). The adaptive rule's constants were chosen on the training logs only.

Plan kinds, all cut from each log's windows (K = 2, N = 6, dt = 0.5 s, stride 0.5 s), 4 per
window: the emulated policy profiles (``emulate.PROFILES``: vavam_like, uniad_like,
regression_like), i.i.d. noise (0.3 m on each coordinate, headings from the chords), a one-waypoint
spike (a 1 m Gaussian kick on one random free waypoint), and the recorded futures themselves
(already good: a post-processor should leave them). Feasible arcs (``studies.envelope.arc_poses``,
2-30 m/s, those without a deficit) are the second do-no-harm set.

Columns: deficit ("paper" limits, with history), ADE to the recorded future (for the recorded
futures and the arcs: how far the method moved a good plan), HUGSIM COM, worse (the fraction of
plans whose deficit rose), the same deficit and ADE on the windows at >= 15 m/s (highway), and
warm ms per plan (second call over the set's batch).
"""

import argparse
import platform
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import eco_jax as eco  # noqa: E402
from eco_jax import emulate, metrics, qp_smoother  # noqa: E402
from eco_jax.config import PRESETS, RefineConfig  # noqa: E402
from eco_jax.data import io  # noqa: E402
from eco_jax.policies.features import is_eval_log  # noqa: E402
from eco_jax.studies import paper  # noqa: E402
from eco_jax.studies.envelope import arc_poses  # noqa: E402
from eco_jax.studies.timing import warm_ms_per_plan  # noqa: E402
from eco_jax.trajectory import headings_from_positions, wrap  # noqa: E402

DT = 0.5
N = 6
SAMPLES = 4
HIGHWAY = 15.0  # m/s: mean speed of the recorded future from which a window counts as highway
LOGS = Path(__file__).resolve().parents[2] / "shared" / "data" / "driving_logs"


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def split_inputs(split: str, max_windows: int | None):
    logs = io.load_logs(LOGS) if LOGS.is_dir() else io.load_sample()
    logs = [g for g in logs if is_eval_log(g.name) == (split == "held-out")]
    if not logs:
        raise SystemExit(f"no {split} logs: the training logs are in {LOGS}")
    cfg = paper.StudyConfig(n=N, max_windows=max_windows)
    return paper.study_inputs(logs, cfg), [g.name for g in logs]


def _with_headings(pos):
    return jnp.concatenate([pos, headings_from_positions(pos)[..., None]], -1)


def plan_kinds(future) -> dict:
    """name -> (W, S, N, 3) plans around the recorded futures (module docstring)."""
    fut = jnp.asarray(future)
    w = fut.shape[0]
    out = {
        p: emulate.emulate_batch(jax.random.key(1), fut, SAMPLES, emulate.PROFILES[p], dt=DT)
        for p in ("vavam_like", "uniad_like", "regression_like")
    }
    noise = 0.3 * jax.random.normal(jax.random.key(2), (w, SAMPLES, N, 2), fut.dtype)
    out["iid_0.3m"] = _with_headings(fut[:, None, :, :2] + noise)
    k1, k2 = jax.random.split(jax.random.key(3))
    which = jax.nn.one_hot(jax.random.randint(k1, (w, SAMPLES), 0, N - 1), N)[..., None]
    kick = jax.random.normal(k2, (w, SAMPLES, 1, 2), fut.dtype)
    out["spike_1m"] = _with_headings(fut[:, None, :, :2] + which * kick)
    out["recorded"] = fut[:, None]
    return out


def methods() -> dict:
    """name -> callable(flat plans, history, mask) -> flat poses."""
    out = {"raw": None}
    for name, cfg in qp_smoother.PEERS.items():
        out[name] = lambda x, h, m, c=cfg: qp_smoother.smooth(x, config=c, dt=DT)
    for name, cfg in PRESETS.items():
        out["eco:" + name] = lambda x, h, m, c=cfg: eco.refine(x, h, m, config=c).poses
    return out


def adaptive_by_hand(gain: float, base: RefineConfig):
    """The adaptive rule computed here per plan (gain kappa), solved with fixed weights."""

    def run(x, h, m):
        x, h, m = np.asarray(x), np.asarray(h), np.asarray(m)
        z = np.concatenate([np.where(m[..., None], h, np.nan), np.zeros_like(x[:, :1]), x], 1)
        d2 = z[:, 2:, :2] - 2 * z[:, 1:-1, :2] + z[:, :-2, :2]
        th = np.diff(np.asarray(wrap(np.diff(z[..., 2], axis=1))), axis=1)
        rough = np.nanmean(np.sum(d2**2, -1) + np.asarray(wrap(th)) ** 2, -1)
        w_s, w_c, w_d = base.weights
        wd = np.clip(w_s * gain / np.maximum(rough - 0.05, 1e-12), w_d, 10 * w_s)
        weights = eco.Weights(np.full_like(wd, w_s), np.full_like(wd, w_c), wd)
        return eco.refine(x, h, m, config=base, weights=weights).poses

    return run


def ablation_methods() -> dict:
    out = {"raw": None}
    for name, cfg in qp_smoother.PEERS.items():
        out[name] = lambda x, h, m, c=cfg: qp_smoother.smooth(x, config=c, dt=DT)
    scaled = RefineConfig(turn="scaled", guard="deficit")
    for wd in (0.05, 0.3, 1.0, 3.0):
        cfg = scaled.replace(weights=(3.0, 8.0, wd))
        out[f"fixed w_d={wd}"] = lambda x, h, m, c=cfg: eco.refine(x, h, m, config=c).poses
    for gain in (1 / 10, 1 / 6, 0.3, 0.5):
        out[f"adaptive kappa={gain:.3g}"] = adaptive_by_hand(gain, scaled)
    return out


def scores(x, x0, h, m, truth) -> dict:
    return {
        "deficit": np.asarray(metrics.deficit(x, h, m, DT, "paper")),
        "base": np.asarray(metrics.deficit(x0, h, m, DT, "paper")),
        "ade": np.asarray(metrics.ade(x[..., :2], truth[..., :2])),
        "com": np.asarray(metrics.hugsim_comfort(x, "hugsim", DT)),
    }


def timed(fn, x, h, m):
    if fn is None:
        return x, float("nan")
    return warm_ms_per_plan(fn, x, h, m, plans=len(x))


def kind_rows(kind, plans, inputs, fns) -> list:
    s = plans.shape[1]
    rep = lambda a: jnp.repeat(jnp.asarray(a), s, 0)  # noqa: E731
    h, m, fut = rep(inputs.history), rep(inputs.history_mask), rep(inputs.future)
    speed = np.repeat(np.linalg.norm(inputs.future[:, -1, :2], axis=-1) / (N * DT), s)
    fast = speed >= HIGHWAY
    x0 = plans.reshape(-1, N, 3)
    rows = []
    for name, fn in fns.items():
        x, ms = timed(fn, x0, h, m)
        sc = scores(x, x0, h, m, fut)
        hw = (sc["ade"][fast].mean(), sc["deficit"][fast].mean()) if fast.any() else (np.nan,) * 2
        worse = np.mean(sc["deficit"] > sc["base"] + 1e-12)
        rows.append((kind, name, sc["deficit"].mean(), sc["ade"].mean(), sc["com"].mean(), worse,
                     *hw, ms))  # fmt: skip
    return rows


def arc_rows(fns) -> list:
    sp, la, lo = np.meshgrid([2.0, 5.0, 10.0, 15.0, 20.0, 30.0], [0.0, 1.0, 2.0, 3.0],
                             [-2.0, 0.0, 1.5], indexing="ij")  # fmt: skip
    plan, hist = (jnp.asarray(a) for a in arc_poses(sp.ravel(), la.ravel(), lo.ravel(), N, 2, DT))
    mask = jnp.ones(hist.shape[:2], bool)
    ok = np.asarray(metrics.deficit(plan, hist, mask, DT, "paper")) == 0
    plan, hist, mask = plan[ok], hist[ok], mask[ok]
    rows = []
    for name, fn in fns.items():
        x, ms = timed(fn, plan, hist, mask)
        sc = scores(x, plan, hist, mask, plan)
        fast = np.asarray(sp.ravel()[ok] >= HIGHWAY)
        worse = np.mean(sc["deficit"] > sc["base"] + 1e-12)
        rows.append(("feasible_arcs", name, sc["deficit"].mean(), sc["ade"].mean(),
                     sc["com"].mean(), worse, sc["ade"][fast].mean(), sc["deficit"][fast].mean(),
                     ms))  # fmt: skip
    return rows


def print_table(title: str, rows: list) -> None:
    print(f"\n### {title}\n")
    print("| plans | method | deficit | ADE m | COM | worse | highway ADE m | highway deficit "
          "| ms/plan |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {100 * r[2]:.2f} % | {r[3]:.4f} | {r[4]:.3f} | "
              f"{100 * r[5]:.1f} % | {r[6]:.3f} | {100 * r[7]:.2f} % | {r[8]:.3f} |")  # fmt: skip


def run_split(split: str, fns: dict, max_windows: int | None, arcs: bool) -> None:
    inputs, names = split_inputs(split, max_windows)
    rows = arc_rows(fns) if arcs else []
    for kind, plans in plan_kinds(inputs.future).items():
        rows += kind_rows(kind, plans, inputs, fns)
    title = f"{split} logs ({', '.join(names)}): {len(inputs.future)} windows x {SAMPLES}"
    print_table(title, rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="held-out logs, 8 windows per log")
    ap.add_argument("--ablation", action="store_true", help="add the dropped alternatives")
    args = ap.parse_args(argv)
    print(f"# ECO presets vs Autoware's QP smoother ({cpu_name()}, jax {jax.__version__})")
    if args.quick:
        run_split("held-out", methods(), 8, arcs=True)
        return 0
    run_split("held-out", methods(), None, arcs=True)
    run_split("training", methods(), None, arcs=False)
    if args.ablation:
        run_split("training", ablation_methods(), None, arcs=False)
    return 0


if __name__ == "__main__":
    sys.exit(main())
