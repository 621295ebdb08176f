"""The ``eco-jax`` command line: demo, refine, convert, sweep, study, closed-loop, tune, figures.

Only this module prints or shows progress. It sets ``jax_enable_x64`` for float64 runs.
"""

import argparse
import sys
import time

import numpy as np

from .policies import cli as policies_cli
from .trajectory import DEFAULT_DT


def _setup_jax(dtype: str) -> None:
    """x64 as asked, and jax's persistent compilation cache for the CLI
    (``runtime.use_compilation_cache``: $ECO_JAX_CACHE, default ~/.cache/eco_jax/xla, "0" for
    none): a second run of a command loads its compiled programs instead of compiling them."""
    import jax

    from . import runtime

    jax.config.update("jax_enable_x64", dtype == "float64")
    runtime.use_compilation_cache()


TURNS = ("paper", "scaled", "none")  # cost.TURNS (not imported: the parser loads no jax)


def _variant_options(p, guard: bool = True) -> None:
    """--turn (the objective's turn-penalty variant) and --guard (refine's do-no-harm guard)."""
    p.add_argument(
        "--turn",
        choices=TURNS,
        default="paper",
        help="turn penalty: paper (published), scaled (implied yaw-rate hinge), none",
    )
    if guard:
        p.add_argument(
            "--guard",
            choices=("deficit",),
            default=None,
            help="revert plans whose kinematic deficit ECO raised (status harmful)",
        )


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
    kw = dict(dt=args.dt, dtype=args.dtype, turn=args.turn, guard=args.guard)
    t0 = time.perf_counter()
    res = refine(plans, hist_b, mask_b, **kw)
    t1 = time.perf_counter()
    res = refine(plans, hist_b, mask_b, **kw)
    t2 = time.perf_counter()
    count = int(np.prod(res.objective.shape))
    print("eco-jax demo: bundled nuScenes sample (CC BY-NC-SA 4.0), emulated policy plans")
    print(f"  plans refined        {count}  ({w} windows x {s} samples, N={args.n}, K={args.k})")
    print(f"  median iterations    {np.median(res.iterations):.0f}")
    print(f"  converged            {np.mean(res.converged) * 100:.1f} %")
    print(f"  turn penalty         {args.turn}" + (f", guard {args.guard}" if args.guard else ""))
    if args.guard:
        from .refine import HARMFUL

        print(f"  harmful (reverted)   {int(np.sum(res.status == HARMFUL))}")
    print(f"  objective before     median {np.median(res.initial_objective):.3f}")
    print(f"  objective after      median {np.median(res.objective):.3f}")
    print(f"  wall time            {t1 - t0:.2f} s first call (with compile), {t2 - t1:.3f} s warm")
    print(f"                       {(t2 - t1) / count * 1e6:.0f} us per plan warm")
    from .metrics import summary

    fut_b = np.broadcast_to(fut[:, None], plans.shape)
    m = summary(
        plans, res.plan, hist_b, mask_b, fut_b, args.dt, limits="paper", com_limits="hugsim"
    )
    print("  metrics (before -> after ECO):")
    print(
        f"  kinematic deficit    {m['deficit_before']:.3f} -> {m['deficit_after']:.3f}"
        "  (paper limits)"
    )
    print(f"  HUGSIM COM rate      {m['com_before']:.3f} -> {m['com_after']:.3f}  (hugsim limits)")
    print(
        f"  ADE / FDE            {m['ade_before']:.3f} / {m['fde_before']:.3f} m -> "
        f"{m['ade_after']:.3f} / {m['fde_after']:.3f} m"
    )
    print(f"  paired dADE / dFDE   {m['dade']:+.3f} m / {m['dfde']:+.3f} m")
    idx = " ".join(f"{i:>5d}" for i in range(args.n))
    print(f"  violation rate by waypoint index   {idx}")
    print(
        "    before                           " + " ".join(f"{v:5.2f}" for v in m["profile_before"])
    )
    print(
        "    after                            " + " ".join(f"{v:5.2f}" for v in m["profile_after"])
    )
    return 0


def _add_demo(sub) -> None:
    p = sub.add_parser("demo", help="refine the bundled sample's emulated plans")
    p.add_argument("--samples", type=int, default=4, help="emulated plans per window")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, default=6, help="plan waypoints N")
    p.add_argument("--k", type=int, default=2, help="history poses K")
    p.add_argument("--dt", type=float, default=DEFAULT_DT, help="waypoint period, s")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    _variant_options(p)
    p.set_defaults(func=cmd_demo)


def _parse_weights(text: str):
    from .cost import Weights

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"--weights takes w_s,w_c,w_d (3 numbers), got {text!r}")
    return Weights(*values)


def _parse_shard(text: str) -> tuple[int, int] | None:
    """``--shard I/N`` as (I, N); None for 0/1 (one shard: the unsharded run)."""
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        i, n = -1, 0
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard takes I/N with 0 <= I < N, got {text!r}")
    return None if n == 1 else (i, n)


def cmd_refine(args) -> int:
    """Refine a plan dataset IN into the output directory OUT (chunked, resumable)."""
    from . import runtime

    threads = None if args.cpu_threads == 0 else args.cpu_threads
    if args.workers < 1 or args.cpu_threads < 0:
        print(
            f"eco-jax refine: error: --workers must be >= 1 and --cpu-threads >= 0, got "
            f"{args.workers} and {args.cpu_threads}",
            file=sys.stderr,
        )
        return 2
    # this process's own pool (a no-op when jax already runs here, as under a Python caller)
    pool_set = runtime.set_cpu_threads(threads, strict=False)
    _setup_jax(args.dtype)
    import jax
    from tqdm import tqdm

    from . import stream
    from .data import io

    options = stream.RefineOptions(
        config=_refine_config(args), chunk_size=args.chunk_size, n=args.n, dt=args.dt
    )
    devices = jax.local_devices()[: args.devices] if args.devices else jax.local_devices()
    if args.workers > 1:
        devices = None  # each worker refines on its one device
    try:
        span = stream.shard_span(io.PlanSource(args.input).num_rows, args.chunk_size, args.shard)
    except ValueError as e:
        print(f"eco-jax refine: error: {e}", file=sys.stderr)
        return 2
    bar = tqdm(total=span.stop - span.start, unit="plan", unit_scale=True, smoothing=0.1,
               disable=args.quiet)  # fmt: skip
    on_part = _progress(bar)
    try:
        summary = stream.run(
            args.input, args.output, options, devices=devices, on_part=on_part,
            workers=args.workers, worker_threads=threads, shard=args.shard,
        )  # fmt: skip
    except (ValueError, io.OutputLocked) as e:
        return _dataset_error("refine", bar, e)
    bar.close()
    _print_refine_summary(args, summary, threads, pool_set, devices, span)
    return 0


def _dataset_error(command: str, bar, error: Exception) -> int:
    """Close `bar`, print `error`; the exit status: 3 when another run holds the output, else 2."""
    from .data import io

    bar.close()
    print(f"eco-jax {command}: error: {error}", file=sys.stderr)
    return 3 if isinstance(error, io.OutputLocked) else 2


def _progress(bar):
    """``on_part`` for ``stream.run``: advance `bar`, count resumed parts."""
    resumed = [0]

    def on_part(index, rows, was_done):
        if was_done:
            resumed[0] += 1
            bar.set_postfix(resumed_parts=resumed[0], refresh=False)
        bar.update(rows)

    return on_part


def _print_refine_summary(args, summary, threads, pool_set: bool, devices, span) -> None:
    if args.shard is None:
        print(f"eco-jax refine: {summary.rows} rows -> {args.output} ({summary.parts} parts)")
    else:
        i, n = args.shard
        first, last = span.parts.start, span.parts.stop - 1
        share = f"parts {first}-{last}" if len(span.parts) else "no parts"
        print(
            f"eco-jax refine: shard {i}/{n}: {summary.rows} rows -> {args.output} ({share}, "
            f"{summary.parts} parts)"
        )
        state = (
            "complete: _summary.json written"
            if summary.complete
            else (
                "incomplete: other shards' parts are missing (the last shard writes _summary.json)"
            )
        )
        print(f"  output               {state}")
    pool = "XLA default" if threads is None else f"{threads} thread" + "s" * (threads > 1)
    if args.workers > 1:
        print(f"  workers              {args.workers} processes, CPU pool {pool} each")
    else:
        own = pool if pool_set else f"XLA's, set before this command ({pool} not applied)"
        print(f"  devices              {len(devices)}, CPU pool {own}")
    print(f"  resumed parts        {summary.parts_resumed}")
    print(f"  status               {summary.status}")
    print(f"  bad rows             {summary.bad_rows} {summary.bad_reasons}")
    if args.guard:
        print(f"  harmful (reverted)   {summary.harmful_rows}")
    print(
        f"  wall time            {summary.seconds:.1f} s, {summary.refined_per_second:.0f} plans/s"
    )


def _add_refine(sub) -> None:
    p = sub.add_parser("refine", help="refine a recorded plan dataset (chunked, resumable)")
    p.add_argument(
        "input", help="dataset: .npz, .parquet, or a directory of .parquet files (or a URI)"
    )
    p.add_argument("output", help="output directory of part-*.parquet files (or a URI)")
    p.add_argument("--chunk-size", type=int, default=4096, help="rows per chunk and output part")
    p.add_argument("--weights", type=_parse_weights, default="3,8,0.05", help="w_s,w_c,w_d")
    p.add_argument("--start", choices=("history", "first_waypoint"), default="history")
    p.add_argument("--end", choices=("pinned", "free"), default="pinned")
    p.add_argument("--dt", type=float, default=None, help="s, for inputs with no dt column")
    p.add_argument("--solver", choices=("lm", "lbfgs"), default="lm", help="refine backend")
    p.add_argument("--limits", choices=("paper", "hugsim", "navsim"), default="paper")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--n", type=int, default=None, help="expected N for a ragged plan column")
    p.add_argument("--devices", type=int, default=0, help="local devices to shard over (0: all)")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes refining parts side by side (one per core is fastest; default 1)",
    )
    p.add_argument(
        "--cpu-threads",
        type=int,
        default=1,
        help="XLA CPU thread pool of each process (default 1, measured fastest; 0: XLA's own)",
    )
    p.add_argument(
        "--shard",
        type=_parse_shard,
        default=None,
        metavar="I/N",
        help="refine only shard I of N (contiguous whole parts); the N shards, into one OUT or "
        "joined by `eco-jax merge`, give the unsharded output byte for byte",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _variant_options(p)
    p.set_defaults(func=cmd_refine)


def cmd_merge(args) -> int:
    """Join the shard outputs OUT... of one `eco-jax refine --shard I/N` run into --into."""
    from tqdm import tqdm

    from . import stream
    from .data import io

    bar = tqdm(unit="part", disable=args.quiet)
    try:
        summary = stream.merge(args.outputs, args.into, on_part=lambda i, rows, done: bar.update())
    except (ValueError, io.OutputLocked) as e:
        return _dataset_error("merge", bar, e)
    bar.close()
    copied = summary.parts - summary.parts_resumed
    print(
        f"eco-jax merge: {len(args.outputs)} outputs -> {args.into}: {summary.rows} rows, "
        f"{summary.parts} parts ({copied} copied, {summary.parts_resumed} already there)"
    )
    print(f"  status               {summary.status}")
    print(f"  bad rows             {summary.bad_rows} {summary.bad_reasons}")
    print(f"  wall time            {summary.seconds:.1f} s")
    return 0


def _add_merge(sub) -> None:
    p = sub.add_parser("merge", help="join the shard outputs of one refine into one output")
    p.add_argument("outputs", nargs="+", help="the shards' output directories (or URIs)")
    p.add_argument("--into", required=True, help="the merged output directory (or URI)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_merge)


def cmd_convert(args) -> int:
    """Convert pose logs into a plan dataset with emulated plans."""
    from .data import dataset, io

    logs = io.load_sample() if not args.logs else [io.load_log(p) for p in args.logs]
    ds = dataset.dataset_from_logs(
        logs, seed=args.seed, num_samples=args.samples, n=args.n, k=args.k, dt=args.dt,
        stride=args.stride,
    )  # fmt: skip
    if args.repeat > 1:
        ds = dataset.concat([ds] * args.repeat)
    files = io.write(
        args.output, ds, rows_per_file=args.rows_per_file, row_group_size=args.row_group_size
    )
    print(f"eco-jax convert: {ds.num_rows} rows from {len(logs)} logs -> {len(files)} files")
    return 0


def _add_convert(sub) -> None:
    p = sub.add_parser("convert", help="pose logs -> plan dataset with emulated plans")
    p.add_argument("output", help="x.npz, x.parquet, or a directory")
    p.add_argument("logs", nargs="*", help="log .npz files (default: the bundled sample)")
    p.add_argument("--samples", type=int, default=4, help="emulated plans per window")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, default=6)
    p.add_argument("--k", type=int, default=2)
    p.add_argument("--dt", type=float, default=DEFAULT_DT)
    p.add_argument("--stride", type=float, default=DEFAULT_DT, help="s between windows")
    p.add_argument("--repeat", type=int, default=1, help="tile the rows (benchmarks)")
    p.add_argument("--rows-per-file", type=int, default=None)
    p.add_argument("--row-group-size", type=int, default=None)
    p.set_defaults(func=cmd_convert)


def _pick(csv: str, table: dict, what: str) -> dict | None:
    """The entries of `table` named in the comma-separated `csv`, or None (after one line on
    stderr) if a name is unknown."""
    names = [n.strip() for n in csv.split(",") if n.strip()]
    unknown = [n for n in names if n not in table]
    if unknown:
        print(f"eco-jax closed-loop: unknown {what}(s) {unknown}", file=sys.stderr)
        return None
    return {n: table[n] for n in names}


def cmd_closed_loop(args) -> int:
    """Log-replay closed loop: raw plans and ECO's variants; optionally the controller burden."""
    _setup_jax(args.dtype)
    from . import closed_loop
    from .data import io

    logs = io.load_logs(args.logs, "nuscenes_*.npz") if args.logs else io.load_sample()
    profiles = _pick(args.profiles, closed_loop.PROFILES, "profile")
    names = args.variants or ",".join(closed_loop.DEFAULT_VARIANTS)
    variants = _pick(names, closed_loop.LOOP_VARIANTS, "variant")
    if profiles is None or variants is None:
        return 2
    policy = None
    if args.plans != "emulated":  # a learned policy drives: one plan per step, no noise profile
        policy = _loop_policy(args.plans)
        if policy is None:
            return 2
        profiles = {args.plans: 1.0}
    eco = _refine_config(args).replace(dt=closed_loop.PLAN_DT)
    config = closed_loop.LoopConfig(max_steps=args.steps, eco=eco, policy=policy)
    moving = closed_loop.moving_logs(logs)
    print(
        f"eco-jax closed-loop: {len(moving)} of {len(logs)} logs (routes >= "
        f"{closed_loop.MIN_ROUTE:.0f} m), {args.seeds} seeds, profiles {list(profiles)}, "
        f"variants {list(variants)}"
    )
    t0 = time.perf_counter()
    rows = closed_loop.run_closed_loop_table(
        logs,
        seeds=tuple(range(args.seed, args.seed + args.seeds)),
        profiles=profiles,
        weights=args.weights,
        config=config,
        variants=variants,
    )
    print(closed_loop.format_table(rows))
    print(f"  wall time            {time.perf_counter() - t0:.1f} s (with compile)")
    if args.burden:
        rep = closed_loop.burden_replay(logs, seed=args.seed, samples=args.samples, eco=eco)
        print(closed_loop.format_burden(rep))
    return 0


def _loop_policy(name: str):
    """The closed-loop hook of a learned policy named by --plans, or None (error printed)."""
    from .policies import checkpoint, loop, plans

    try:
        base, steps = plans.parse_name(name)
        return loop.closed_loop_policy(checkpoint.load_policy(base), steps=steps)
    except (ValueError, FileNotFoundError) as e:
        print(f"eco-jax closed-loop: --plans: {e}", file=sys.stderr)
        return None


def _add_closed_loop(sub) -> None:
    p = sub.add_parser("closed-loop", help="log-replay closed loop, with and without ECO")
    p.add_argument("--logs", default=None, help="nuscenes_*.npz directory (default: sample)")
    p.add_argument("--seeds", type=int, default=3, help="emulator seeds (episodes per scene)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--profiles", default="low,default,high", help="emulator noise profiles")
    p.add_argument("--steps", type=int, default=80, help="max control steps of 0.25 s")
    p.add_argument("--weights", type=_parse_weights, default="3,8,0.05", help="w_s,w_c,w_d")
    p.add_argument(
        "--variants",
        default=None,
        help="table rows (default closed_loop.DEFAULT_VARIANTS: raw, eco:<preset> for every "
        "config.PRESETS entry, paper+guard, autoware_qp, autoware_qp_pinned); also paper, "
        "scaled, none, eco (= --turn / --guard)",
    )
    p.add_argument("--burden", action="store_true", help="also run the controller-burden replay")
    p.add_argument("--samples", type=int, default=4, help="emulated plans per window (burden)")
    p.add_argument(
        "--plans",
        default="emulated",
        help="who drives: emulated (the emulator's noise profiles) or a learned policy "
        "(mlp, mlp_small, flow, flow_small, flow@STEPS, or a checkpoint .npz); --profiles "
        "is then ignored",
    )
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    _variant_options(p)
    p.set_defaults(func=cmd_closed_loop)


def cmd_tune(args) -> int:
    """Fit ECO's weights on the HD-proxy by gradient (optax Adam); compare with a grid."""
    _setup_jax("float64")
    from .data import io
    from .tune import run_tune

    logs = io.load_logs(args.logs, "nuscenes_*.npz") if args.logs else io.load_sample()
    held_out = args.held_out or [logs[-1].name]
    _, table = run_tune(
        logs,
        held_out=held_out,
        seed=args.seed,
        num_samples=args.samples,
        stride=args.stride,
        steps=args.steps,
        learning_rate=args.lr,
        grid_size=args.grid,
        config=_refine_config(args),
    )
    print(table)
    return 0


def _add_tune(sub) -> None:
    p = sub.add_parser("tune", help="fit (w_s, w_c, w_d) on the differentiable HD-proxy")
    p.add_argument("--logs", default=None, help="nuScenes .npz directory (default: sample)")
    p.add_argument("--held-out", nargs="*", default=None, help="held-out log names (default: last)")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--lr", type=float, default=0.1, help="Adam learning rate, log-weight units")
    p.add_argument("--grid", type=int, default=3, help="grid has GRID^2 cells")
    p.add_argument("--samples", type=int, default=1, help="emulated plans per window")
    p.add_argument("--stride", type=float, default=1.0, help="seconds between windows")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dt", type=float, default=DEFAULT_DT)
    _variant_options(p, guard=False)
    p.set_defaults(func=cmd_tune)


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None


def _study_options(p) -> None:
    p.add_argument("--logs", default=None, help="directory of log .npz files (default: bundled)")
    p.add_argument("--pattern", default="nuscenes_*.npz", help="log file pattern in --logs")
    p.add_argument("--profile", default="vavam_like", help="emulate.PROFILES name")
    p.add_argument("--samples", type=int, default=8, help="emulated plans per window")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-windows", type=int, default=None, help="keep the first windows only")
    p.add_argument("--n", type=int, default=6, help="plan waypoints N")
    p.add_argument("--k", type=int, default=2, help="history poses K")
    p.add_argument(
        "--dt", type=float, default=DEFAULT_DT, help="waypoint period = window stride, s"
    )
    p.add_argument("--limits", choices=("paper", "hugsim", "navsim"), default="paper")
    p.add_argument("--solver", choices=("lm", "lbfgs"), default="lm")
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    _variant_options(p)
    policies_cli.add_plans_option(p)


def _study_setup(args):
    _setup_jax(args.dtype)
    from . import studies
    from .data import io

    config = studies.StudyConfig(
        n=args.n,
        k=args.k,
        stride=args.dt,
        samples=args.samples,
        seed=args.seed,
        profile=args.profile,
        max_windows=args.max_windows,
        eco=_refine_config(args),
    )
    logs = io.load_logs(args.logs, args.pattern) if args.logs else io.load_sample()
    return studies, config, studies.study_inputs(logs, config)


def _print_study(studies, result, inputs, seconds: float, plans: str = "emulated") -> None:
    w, s = len(inputs.future), result.config["samples"]
    source = (
        f"emulated samples (profile {result.config['profile']}, emulation)"
        if plans == "emulated"
        else f"samples of the learned policy {plans}"
    )
    print(f"eco-jax {result.name}: {w} real-log windows x {s} {source}, {seconds:.1f} s")
    print(studies.format_table(result))


def cmd_sweep(args) -> int:
    """ECO over a weights grid (default: ``studies.default_grid``, 30 cells) in one batched call."""
    studies, config, inputs = _study_setup(args)
    grid = None
    if args.ws or args.wc or args.wd:
        p = studies.PAPER_WEIGHTS
        grid = studies.product_grid(args.ws or [p.w_s], args.wc or [p.w_c], args.wd or [p.w_d])
    t0 = time.perf_counter()
    plans = policies_cli.study_plans(args, "sweep", inputs, config)
    result = studies.weight_sweep(inputs, config, grid, plans=plans)
    _print_study(studies, result, inputs, time.perf_counter() - t0, args.plans)
    return 0


def _add_sweep(sub) -> None:
    p = sub.add_parser("sweep", help="weight sweep of ECO on real-log windows (emulated plans)")
    _study_options(p)
    p.add_argument("--ws", type=_floats, default=None, help="w_s values (full-factorial grid)")
    p.add_argument("--wc", type=_floats, default=None, help="w_c values")
    p.add_argument("--wd", type=_floats, default=None, help="w_d values")
    p.set_defaults(func=cmd_sweep)


STUDIES = ("samples", "boundary", "operators", "law", "envelope")


def cmd_envelope(args) -> int:
    """The validity envelope: perfect arcs, noisy arcs and the logs' recorded futures, refined
    by every variant; prints the table, optionally draws the heat map."""
    import dataclasses

    _setup_jax(args.dtype)
    from . import studies
    from .data import io

    if args.figure:  # before the study: a missing extra should not cost the run
        try:
            from .plotting import envelope_figure
        except ImportError as e:
            print(
                "eco-jax study envelope --figure needs matplotlib: "
                f"pip install 'eco-jax[notebooks]' ({e})",
                file=sys.stderr,
            )
            return 2
    config = studies.EnvelopeConfig.quick() if args.quick else studies.EnvelopeConfig()
    changes = dict(seed=args.seed, eco=_refine_config(args))
    if args.max_windows is not None:
        changes["max_windows"] = args.max_windows
    config = dataclasses.replace(config, **changes)
    logs = io.load_logs(args.logs, args.pattern) if args.logs else io.load_sample()
    t0 = time.perf_counter()
    result = studies.envelope(logs, config)
    seconds = time.perf_counter() - t0
    a = result.arrays
    counts = {st: int(np.sum(a["set"] == st)) for st in ("arc", "noisy", "recorded")}
    print(
        f"eco-jax envelope: {counts['arc']} feasible perfect arcs, {counts['noisy']} noisy arcs "
        f"(emulated: {', '.join(config.profiles)}), {counts['recorded']} recorded futures of "
        f"{len(logs)} logs; variants {', '.join(a['variants'])}; {seconds:.1f} s"
    )
    print(studies.format_table(result))
    if args.figure:
        envelope_figure(result).savefig(args.figure, dpi=100)
        print(f"  figure               {args.figure}")
    return 0


def cmd_study(args) -> int:
    """Run one of the paper's studies and print its table."""
    if args.study == "envelope":
        return cmd_envelope(args)
    studies, config, inputs = _study_setup(args)
    fn = {
        "samples": studies.multi_sample,
        "boundary": studies.boundary_ablation,
        "operators": studies.operator_ladder,
        "law": studies.deficit_law,
    }[args.study]
    t0 = time.perf_counter()
    result = fn(inputs, config, plans=policies_cli.study_plans(args, args.study, inputs, config))
    _print_study(studies, result, inputs, time.perf_counter() - t0, args.plans)
    return 0


def _add_study(sub) -> None:
    p = sub.add_parser("study", help="the paper's studies and the validity envelope (real logs)")
    p.add_argument("study", choices=STUDIES)
    _study_options(p)
    p.add_argument("--quick", action="store_true", help="envelope: the smoke-test grid")
    p.add_argument("--figure", default=None, help="envelope: write the heat map to this PNG")
    p.set_defaults(func=cmd_study)


def cmd_figures(args) -> int:
    """Write the notebooks' figures (PNG), computed on the bundled sample, to OUTDIR."""
    _setup_jax("float64")
    try:
        from .figures import make_figures
    except ImportError as e:
        print(
            f"eco-jax figures needs matplotlib: pip install 'eco-jax[notebooks]' ({e})",
            file=sys.stderr,
        )
        return 2
    t0 = time.perf_counter()
    paths = make_figures(args.outdir, quick=args.quick)
    for p in paths:
        print(p)
    print(f"{len(paths)} figures in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0


def _add_figures(sub) -> None:
    p = sub.add_parser("figures", help="write the notebooks' figures as PNG files")
    p.add_argument("outdir", help="directory for the PNG files (created if missing)")
    p.add_argument("--quick", action="store_true", help="smaller batches (a smoke test)")
    p.set_defaults(func=cmd_figures)


def _refine_config(args):
    """The ECO options a command's arguments name, as one ``RefineConfig`` (the options a
    command has not got keep their defaults; ``--start``/``--end`` make the boundary)."""
    from .boundary import Boundary
    from .config import RefineConfig

    names = ("weights", "solver", "dtype", "turn", "guard", "limits", "dt")
    given = {name: getattr(args, name) for name in names if getattr(args, name, None) is not None}
    if getattr(args, "start", None) is not None:
        given["boundary"] = Boundary(args.start, args.end)
    return RefineConfig(**given)


def _proxy_config(args):
    """The serve alpasim options as a ``serve.alpasim.ProxyConfig``."""
    from .serve.alpasim import ProxyConfig

    return ProxyConfig(k=args.k, refine=_refine_config(args), dry_run=args.dry_run)


def cmd_serve_alpasim(args) -> int:
    """ECO between an AlpaSim runtime and its driver: a gRPC egodriver proxy (Ctrl-C stops)."""
    import logging

    _setup_jax("float64")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    try:
        from .serve import alpasim
    except ImportError as e:
        print(f"eco-jax serve alpasim: {e}", file=sys.stderr)
        return 2
    config = _proxy_config(args)
    mode = "dry run: forwarding unrefined" if config.dry_run else (
        f"refining: K={config.k}, dt={config.refine.dt} s, weights "
        f"{tuple(config.refine.weights)}, turn {config.refine.turn}, guard {config.refine.guard}"
    )  # fmt: skip
    print(f"eco-jax serve alpasim: driver {args.upstream}; {mode}")
    if not config.dry_run and args.warmup:
        print(f"  compiled the refine path in {alpasim.warm_up(config):.1f} s")

    def ready(port):
        print(f"  listening on {args.host}:{port} (point the runtime's driver endpoint here)")
        sys.stdout.flush()

    alpasim.run(
        args.upstream, port=args.port, host=args.host, config=config, max_workers=args.workers,
        ready=ready,
    )  # fmt: skip
    return 0


def _add_serve(sub) -> None:
    p = sub.add_parser("serve", help="ECO on a simulator's wire (alpasim: an egodriver proxy)")
    targets = p.add_subparsers(dest="target", required=True)
    a = targets.add_parser("alpasim", help="gRPC egodriver proxy in front of an AlpaSim driver")
    a.add_argument("--upstream", required=True, help="the driver's HOST:PORT")
    a.add_argument("--port", type=int, required=True, help="port the runtime connects to")
    a.add_argument("--host", default="0.0.0.0", help="address to listen on")
    a.add_argument("--dry-run", action="store_true", help="forward without refining (A/B runs)")
    a.add_argument("--weights", type=_parse_weights, default="3,8,0.05", help="w_s,w_c,w_d")
    a.add_argument("--k", type=int, default=2, help="history poses K")
    a.add_argument(
        "--dt", type=float, default=DEFAULT_DT, help="ECO period, s (plans are resampled)"
    )
    a.add_argument("--solver", choices=("lm", "lbfgs"), default="lm")
    a.add_argument("--workers", type=int, default=32, help="gRPC handler threads")
    a.add_argument(
        "--no-warmup", dest="warmup", action="store_false", help="skip compiling at start"
    )
    _variant_options(a)
    a.set_defaults(func=cmd_serve_alpasim)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="eco-jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_demo(sub)
    _add_refine(sub)
    _add_merge(sub)
    _add_convert(sub)
    _add_sweep(sub)
    _add_study(sub)
    _add_closed_loop(sub)
    _add_tune(sub)
    policies_cli.add_parser(sub)
    _add_figures(sub)
    _add_serve(sub)
    return parser


# Commands whose own process gets ECO's small while-loops compiled as one kernel each
# (``runtime.set_small_loop_bytes``): measured only for single-plan latency, where it helps
# (bench/loop_kernels.py; bench/results/2026-12-22-docstring-history.md), so only the server,
# which refines one plan per call, sets it; tests/test_commands.py runs every command with the
# settings it gets.
SMALL_LOOP_COMMANDS = ("serve",)


def _own_process(command: str) -> None:
    """Settings for a process that is the ``eco-jax`` program (not a Python caller's): the
    small-loop kernels for ``SMALL_LOOP_COMMANDS``. A threshold already in ``XLA_FLAGS`` is
    kept (``...byte_threshold=0`` turns it off)."""
    from . import runtime

    if command in SMALL_LOOP_COMMANDS and runtime.small_loop_bytes() is None:
        runtime.set_small_loop_bytes(runtime.SMALL_LOOP_BYTES, strict=False)


def main(argv: list[str] | None = None) -> int:
    """The ``eco-jax`` program (`argv` None: the process's arguments, and the process is the
    program's); ``main([...])`` from Python runs a command in the caller's process as it is."""
    args = build_parser().parse_args(argv)
    if argv is None:
        _own_process(args.command)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
