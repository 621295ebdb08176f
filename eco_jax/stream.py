"""Chunked, resumable refinement of a recorded plan dataset that never drops or reorders rows.

Notation

    input rows r = 0 .. R-1 (files by name, row groups, rows), chunk size C
    part c = rows [c C, min((c + 1) C, R)), written as one output file, atomically
    good row: ``data.dataset.row_problems`` says '' (finite plan of the expected N, dt > 0, ...)
    bad row: kept in place, ``status = "bad_row"``, ``bad_reason`` says why, its refined plan is
             its input plan, objectives and deficits NaN, iterations 0, converged False
Output row r = input row r (every input column untouched) + ``data.dataset.OUTPUT_COLUMNS``.
The good rows of a chunk are refined in one ``refine`` call padded to C rows (C rounded up to a
multiple of the device count), so every chunk runs the same compiled program and a resumed run
computes each part exactly as an uninterrupted one. With several devices the padded batch is
sharded along its leading axis over a one-axis ``jax.sharding.Mesh``.

    shard i of n (of the P parts, not of a device batch): parts floor(i P / n) ..
             floor((i + 1) P / n) - 1 (``shard_span``); the n shards, run anywhere in any order
             into one directory (or joined by ``merge``), write the bytes of the unsharded run
"""

import json
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import runtime
from .config import DEFAULT, RefineConfig
from .data import io
from .data.dataset import FORMAT, PlanDataset, plan_length, row_problems
from .metrics import LIMITS, violations
from .refine import HARMFUL, STATUS_NAMES, refine
from .solvers import GaussNewtonConfig, LbfgsConfig

BAD_ROW = "bad_row"  # status of a row that was not refined
MESH_AXIS = "batch"  # the mesh axis the batch is sharded over


class RefineOptions(NamedTuple):
    """What ``refine_rows`` / ``run`` do with each good row (static configuration).

    Attributes:
        config: the ECO options (``RefineConfig``); its ``dtype`` ("float64" or "float32") is
            also that of ``refined_plan``, its ``limits`` those of the deficit columns, and a
            row the guard reverts has status "harmful". Its ``dt`` is not used: each row's
            period is the input's ``dt`` column, or `dt` below.
        chunk_size: C, rows per chunk and output part.
        n: the expected plan length N for a ragged plan column (None: the most common length
            in the first chunk); a rectangular column's N is its own.
        dt: seconds, the period of every row of an input without a ``dt`` column.
    """

    config: RefineConfig = DEFAULT
    chunk_size: int = 4096
    n: int | None = None
    dt: float | None = None


class RunSummary(NamedTuple):
    """What a ``run`` did (counts over its parts, resumed parts included: the whole output, or
    one shard's share of it).

    Attributes:
        rows: output rows (the input's row count; a shard's: the rows of its parts).
        parts: output parts (a shard's: its own).
        parts_resumed: parts found complete and not recomputed.
        bad_rows: rows flagged and passed through.
        bad_reasons: count per reason.
        status: count per status name.
        harmful_rows: rows reverted by the guard (status "harmful"; 0 without a guard).
        seconds: wall time of this invocation.
        refined_per_second: rows refined by this invocation per second.
        complete: every part of the output is there (a shard's run: the other shards' too),
            so ``_summary.json`` was written.
    """

    rows: int
    parts: int
    parts_resumed: int
    bad_rows: int
    bad_reasons: dict
    status: dict
    harmful_rows: int
    seconds: float
    refined_per_second: float
    complete: bool = True


def _mesh(devices) -> Mesh | None:
    if devices is None or len(devices) <= 1:
        return None
    return Mesh(np.asarray(devices), (MESH_AXIS,))


def _put(x, mesh):
    if mesh is None:
        return x
    return jax.device_put(x, NamedSharding(mesh, PartitionSpec(MESH_AXIS)))


def _pad(a: np.ndarray, size: int, fill: np.ndarray) -> np.ndarray:
    extra = size - a.shape[0]
    if extra <= 0:
        return a
    return np.concatenate([a, np.broadcast_to(fill, (extra,) + a.shape[1:]).astype(a.dtype)])


@jax.jit
def _deficits(before, after, history, history_mask, dt, limits):
    # metrics.deficit is the mean of violations(...).any; the mean is taken here in the plan's
    # dtype (jnp.mean of a bool array is float32 even under x64)
    def one(poses):
        viol = violations(poses, history, history_mask, dt, limits).any
        return jnp.mean(viol.astype(poses.dtype), axis=-1)

    return one(before), one(after)


def _padding_plan(n: int, d: int, dtype) -> np.ndarray:
    """A straight constant-speed plan (a fixed point of ECO: it converges at once)."""
    p = np.zeros((n, d), dtype)
    p[:, 0] = np.arange(1, n + 1)
    return p


def refine_rows(
    ds: PlanDataset,
    options: RefineOptions = RefineOptions(),
    *,
    n: int | None = None,
    devices: list | None = None,
) -> dict[str, np.ndarray]:
    """Refine every good row of a dataset; return the output columns, one entry per input row.

    Args:
        ds: B rows (at most ``options.chunk_size``; more are refined in one larger call).
        options: weights, boundary, solver, dtype, limits and the padded batch size C.
        n: the expected plan length (default ``plan_length(ds)``).
        devices: devices to shard the batch over (None or one device: no sharding).

    Returns:
        ``data.dataset.OUTPUT_COLUMNS`` as numpy arrays of B entries, in row order.
    """
    b = ds.num_rows
    n = plan_length(ds) if n is None else n
    reasons = row_problems(ds, n)
    good = np.flatnonzero(reasons == "")
    ragged = ds.plan.dtype == object
    dtype = np.dtype(_dtype(options.config))
    if ragged:
        refined = np.empty(b, object)
        refined[:] = [np.asarray(p) for p in ds.plan]
        d = 3 if any(np.shape(p)[-1:] == (3,) for p in ds.plan[good]) else 2
        plans = np.stack([np.asarray(ds.plan[i], dtype) for i in good]) if good.size else None
        plans = np.zeros((0, n, d), dtype) if plans is None else plans
    else:
        refined = ds.plan.astype(dtype)
        d = ds.plan.shape[-1]
        plans = refined[good]
    out = {
        "objective_before": np.full(b, np.nan),
        "objective_after": np.full(b, np.nan),
        "iterations": np.zeros(b, np.int32),
        "converged": np.zeros(b, bool),
        "status": np.full(b, BAD_ROW, dtype=object),
        "bad_reason": reasons.astype(object),
        "deficit_before": np.full(b, np.nan),
        "deficit_after": np.full(b, np.nan),
    }
    if good.size:
        mesh = _mesh(devices)
        ndev = 1 if mesh is None else mesh.size
        size = -(-max(options.chunk_size, good.size) // ndev) * ndev
        history = mask = None
        if ds.history is not None:
            k = ds.history.shape[1]
            mask = np.ones((b, k), bool) if ds.history_mask is None else ds.history_mask
            history = np.where(mask[..., None], ds.history, 0.0).astype(dtype)
        ctx = jax.enable_x64(dtype == np.float64)
        with ctx:
            for dt in np.unique(ds.dt[good]):
                rows = good[ds.dt[good] == dt]
                sel = np.searchsorted(good, rows)
                _refine_group(
                    plans[sel], rows, history, mask, float(dt), n, d, size, mesh, options, out,
                    refined, ragged,
                )  # fmt: skip
    out["refined_plan"] = refined
    out["status"] = out["status"].astype(str)
    out["bad_reason"] = out["bad_reason"].astype(str)
    return out


def _refine_group(plans, rows, history, mask, dt, n, d, size, mesh, options, out, refined, ragged):
    dtype = plans.dtype
    p = _pad(plans, size, _padding_plan(n, d, dtype))
    h = m = None
    if history is not None:
        k = history.shape[1]
        h = _pad(history[rows], size, np.zeros((k, 3), dtype))
        m = _pad(mask[rows], size, np.ones((k,), bool))
    p_dev, h_dev, m_dev = (None if a is None else _put(jnp.asarray(a), mesh) for a in (p, h, m))
    res = refine(p_dev, h_dev, m_dev, config=options.config, dt=dt)
    limits = options.config.limits
    d0, d1 = _deficits(p_dev, res.plan, h_dev, m_dev, jnp.asarray(dt, dtype), limits)
    g = len(rows)
    new_plan = np.asarray(res.plan)[:g]
    if ragged:
        for i, r in enumerate(rows):
            refined[r] = new_plan[i]
    else:
        refined[rows] = new_plan
    out["objective_before"][rows] = np.asarray(res.initial_objective)[:g]
    out["objective_after"][rows] = np.asarray(res.objective)[:g]
    out["iterations"][rows] = np.asarray(res.iterations)[:g]
    out["converged"][rows] = np.asarray(res.converged)[:g]
    out["status"][rows] = np.asarray(STATUS_NAMES, dtype=object)[np.asarray(res.status)[:g]]
    out["deficit_before"][rows] = np.asarray(d0)[:g]
    out["deficit_after"][rows] = np.asarray(d1)[:g]


def _dtype(config: RefineConfig) -> str:
    if config.dtype not in ("float64", "float32"):
        raise ValueError(f"dtype must be 'float64' or 'float32', got {config.dtype!r}")
    return config.dtype


def _named(value, names: dict):
    """The name `value` has in `names` (a preset), else `value` itself."""
    return next((name for name, v in names.items() if v == value), value)


def _manifest(source: io.PlanSource, options: RefineOptions, n: int) -> dict:
    config = options.config
    solver = _named(config.solver, {"lm": GaussNewtonConfig(), "lbfgs": LbfgsConfig()})
    limits = _named(config.limits, LIMITS)
    return {
        "format": FORMAT,
        "input_fingerprint": source.fingerprint(),
        "input_rows": source.num_rows,
        "chunk_size": options.chunk_size,
        "weights": [float(w) for w in config.weights],
        "boundary": list(config.boundary),
        "solver": solver if isinstance(solver, str) else repr(solver),
        "dtype": _dtype(config),
        "limits": limits if isinstance(limits, str) else [float(v) for v in limits],
        "n": n,
        "dt": options.dt,
    } | _variant(config)


def _variant(config: RefineConfig) -> dict:
    """The objective variant and guard, recorded only where they differ from the defaults (so
    a manifest written before they existed still matches a default run)."""
    out = {}
    if config.turn != "paper":
        out["turn"] = config.turn
    if config.guard is not None:
        out["guard"] = config.guard
    return out


def open_parts(source: str | Path, options: RefineOptions) -> tuple[io.PlanSource, int, int]:
    """Open a dataset for refining in parts of ``options.chunk_size`` rows.

    Returns:
        (the source, the number of parts P >= 1, the plan length N: ``options.n`` or the
        first part's).

    Raises:
        ValueError: chunk_size < 1, or a schema error in the input.
    """
    if options.chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {options.chunk_size}")
    src = io.PlanSource(source)
    c = options.chunk_size
    parts = max(1, -(-src.num_rows // c))
    n = options.n
    if n is None:
        first = src.read_rows(0, min(c, src.num_rows))
        n = plan_length(io.table_to_dataset(first, default_dt=options.dt))
    return src, parts, n


class ShardSpan(NamedTuple):
    """The share of one shard: whole parts, contiguous, and the input rows they cover.

    Attributes:
        parts: the part indices, ``range(i P // n, (i + 1) P // n)``.
        start: its first input row (``parts.start * C``).
        stop: one past its last input row.
    """

    parts: range
    start: int
    stop: int


def check_shard(shard) -> tuple[int, int] | None:
    """`shard` as (i, n) with 0 <= i < n, or None for an unsharded run ((0, 1) is unsharded).

    Raises:
        ValueError: not a pair of integers with 0 <= i < n.
    """
    if shard is None:
        return None
    ok = isinstance(shard, tuple | list) and len(shard) == 2
    ok = ok and all(isinstance(v, int) and not isinstance(v, bool) for v in shard)
    if not ok or not 0 <= shard[0] < shard[1]:
        raise ValueError(f"shard must be (i, n) with integers 0 <= i < n, got {shard!r}")
    return None if shard[1] == 1 else (shard[0], shard[1])


def shard_span(rows: int, chunk_size: int, shard: tuple[int, int] | None = None) -> ShardSpan:
    """The parts and input rows shard ``(i, n)`` refines, from the row count alone.

    The P = ceil(rows / C) parts (at least one) are cut into n contiguous runs of whole parts,
    ``floor(i P / n) .. floor((i + 1) P / n) - 1`` for shard i, whose sizes differ by at most
    one part (a shard may get none when n > P). Every shard computes its share from the input's
    Parquet footers, so shards need no coordination.
    """
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    parts = max(1, -(-rows // chunk_size))
    i, n = (0, 1) if check_shard(shard) is None else shard
    share = range(i * parts // n, (i + 1) * parts // n)
    start = min(share.start * chunk_size, rows)
    return ShardSpan(share, start, min(share.stop * chunk_size, rows))


def _layout(shard: tuple[int, int] | None) -> dict:
    """What the manifest records of the shard layout: the shard count, for a sharded run."""
    return {} if shard is None else {"shards": shard[1]}


def _whole(manifest: dict) -> dict:
    """The manifest of the same run unsharded (what a complete output holds)."""
    return {k: v for k, v in manifest.items() if k != "shards"}


def _describe(manifest: dict) -> str:
    n = manifest.get("shards")
    return "unsharded" if n is None else f"{n} shards (--shard I/{n})"


def _expected_manifest(out_dir, manifest: dict, parts: int) -> dict:
    """The manifest `out_dir` must hold for this run: its own, or whatever layout made it once
    every part is there. A directory being written in another shard layout is refused."""
    old = io.read_manifest(out_dir)
    if old is None or old == manifest or _whole(old) != _whole(manifest):
        return manifest  # new, the same run, or another run (io.open_output names the keys)
    if io.part_indices(out_dir) >= set(range(parts)):
        return old  # complete: nothing is left to do, in any layout
    raise ValueError(
        f"{out_dir}: is being refined as {_describe(old)}, this run is {_describe(manifest)} "
        "(differs in ['shards']): runs of two layouts would share parts and clean up after "
        "each other; finish it in its own layout, or use another output directory"
    )


def run(
    source: str | Path,
    out_dir: str | Path,
    options: RefineOptions = RefineOptions(),
    *,
    devices: list | None = None,
    on_part: Callable[[int, int, bool], None] | None = None,
    workers: int = 1,
    worker_threads: int | None = 1,
    shard: tuple[int, int] | None = None,
) -> RunSummary:
    """Refine a dataset file or directory into a directory of output parts, resuming if asked.

    Parts already in `out_dir` (from a killed run with the same input and options, checked
    against its manifest) are kept; the others are computed, each written to a temporary file
    and renamed into place. The result is identical to an uninterrupted run, and to a run with
    any number of workers or shards. The run holds a lock on `out_dir` (on its shard of it,
    for a shard) for its lifetime: a second run on the same directory or shard raises
    ``io.OutputLocked`` at once, naming the holder, and touches nothing (``io.lock_output``).

    Workers (``workers > 1``): the parts are shared out among that many worker processes
    (``multiprocessing`` "spawn": none inherits this process's jax state), each refining whole
    parts with a CPU thread pool of ``worker_threads`` (``eco_jax.runtime``; one thread and one
    worker per core is the fastest on a 2-core CPU, bench/RESULTS.md) and writing them as the
    single process would. Each worker compiles its program once (or loads it from jax's
    persistent cache, whose settings it copies from this process). ``on_part`` is called here as
    parts finish, in the order they finish. A script that calls this with workers > 1 needs
    multiprocessing's ``if __name__ == "__main__":`` guard (spawn imports the main module).

    Shards (``shard=(i, n)``): this run refines only shard i's parts (``shard_span``); the n
    shards, run in any order on any machines into one `out_dir` (or into n directories joined
    by ``merge``), give the unsharded output byte for byte. The manifest records n; the run
    that finds every part present writes ``_summary.json`` and the unsharded manifest.

    Args:
        source: input dataset (.npz, .parquet, or a directory of .parquet files): a local
            path or a filesystem URI (``io.location``: ``file://``, ``s3://``, ...).
        out_dir: output directory (``part-%05d.parquet``, ``_manifest.json``,
            ``_summary.json``), a local path or a URI.
        options: refine options; ``chunk_size`` sets the parts.
        devices: devices to shard each chunk over (None: no sharding); only with one worker.
        on_part: called as ``on_part(index, rows, resumed)`` after each part (progress).
        workers: processes refining parts side by side (1: this process, in order).
        worker_threads: each worker's CPU pool size (None: XLA's own choice).
        shard: (i, n): refine shard i of n (None or (0, 1): every part).

    Returns:
        RunSummary over this run's parts (every part, unsharded).

    Raises:
        ValueError: a schema error in the input (naming the column), an output directory
            holding a different run or another shard layout, a bad `shard`, workers < 1,
            devices given with workers > 1, or workers > 1 on an in-process store.
        io.OutputLocked: another run holds the lock on `out_dir` (or on this shard of it).
    """
    _check_run(source, out_dir, workers, devices, worker_threads)
    shard = check_shard(shard)
    t0 = time.perf_counter()
    src, parts, n = open_parts(source, options)
    span = shard_span(src.num_rows, options.chunk_size, shard)
    manifest = json.loads(json.dumps(_manifest(src, options, n) | _layout(shard)))
    with io.lock_output(out_dir, shard):
        expected = _expected_manifest(out_dir, manifest, parts)
        done = io.open_output(out_dir, expected, parts=span.parts)
        stray = sorted(i for i in done if i >= parts)
        if stray:
            raise ValueError(f"{out_dir}: parts {stray} lie beyond the input's {parts} parts")
        todo = [i for i in span.parts if i not in done]
        for i in span.parts:
            if i in done and on_part is not None:
                start, stop = _part_bounds(i, options.chunk_size, src.num_rows)
                on_part(i, stop - start, True)
        job = _Job(source, out_dir, options, n)
        refined_rows = _refine_todo(job, src, todo, devices, workers, worker_threads, on_part)
        counts, complete = _finish(out_dir, parts, span.parts, manifest)
    summary = _run_summary(counts, len(span.parts) - len(todo), t0, refined_rows, complete)
    if summary.rows != span.stop - span.start:  # pragma: no cover - guarded by construction
        raise RuntimeError(f"{out_dir}: {summary.rows} output rows for {span.stop - span.start}")
    return summary


def _check_run(source, out_dir, workers, devices, worker_threads) -> None:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if workers > 1 and devices is not None and len(devices) > 1:
        raise ValueError("devices (sharding) needs workers=1; each worker uses one device")
    runtime.check_threads(worker_threads)
    if workers > 1:
        for where in (source, out_dir):
            if io.location(where).in_process:
                raise ValueError(f"{where}: lives in this process only; workers > 1 need a path")


class _Job(NamedTuple):
    """What every part of a run shares (handed to the worker processes)."""

    source: Any  # the input as given (a path or a URI)
    out_dir: Any  # the output directory as given
    options: RefineOptions
    n: int  # the plan length N


def _refine_todo(job, src, todo, devices, workers, threads, on_part) -> int:
    """Refine the parts `todo` (here, or on `workers` processes); return the refined rows."""
    if workers > 1 and len(todo) > 1:
        return _run_workers(job, todo, workers, threads, on_part)
    refined_rows = 0
    for i in todo:
        rows, refined = _refine_part(src, job.out_dir, job.options, job.n, i, devices)
        refined_rows += refined
        if on_part is not None:
            on_part(i, rows, False)
    return refined_rows


def _part_bounds(i: int, c: int, rows: int) -> tuple[int, int]:
    """Input rows [start, stop) of part `i` (chunk size `c`, `rows` input rows)."""
    return i * c, min((i + 1) * c, rows)


def _refine_part(src, out_dir, options, n, i, devices=None) -> tuple[int, int]:
    """Refine part `i` and write it; return (its rows, its refined rows)."""
    start, stop = _part_bounds(i, options.chunk_size, src.num_rows)
    table = src.read_rows(start, stop)
    ds = io.table_to_dataset(table, default_dt=options.dt)
    cols = refine_rows(ds, options, n=n, devices=devices)
    null_plans = table.column("plan").is_null().to_numpy(zero_copy_only=False)
    io.write_part(out_dir, i, io.output_columns(table, cols, null_plans))
    return stop - start, int(np.sum(cols["status"] != BAD_ROW))


# the jax settings a worker copies from the process that starts it (x64 is set per chunk)
_WORKER_CONFIG = (
    "jax_compilation_cache_dir",
    "jax_compilation_cache_max_size",
    "jax_persistent_cache_min_compile_time_secs",
)
_worker_sources: dict = {}  # in a worker: the opened input, by path


def _worker_init(config: dict, threads: int | None, own_cache: bool) -> None:
    """A worker's start: its CPU pool size (before its backend starts) and the jax settings;
    with `own_cache`, eco_jax's cache as the starting process has it (``runtime.
    use_compilation_cache``: its ahead-of-time executables too, which jax's cache lacks)."""
    runtime.set_cpu_threads(threads)
    for key, value in config.items():
        jax.config.update(key, value)
    if own_cache:
        runtime.use_compilation_cache(config["jax_compilation_cache_dir"])


def _worker_part(job: _Job, i: int) -> tuple[int, int]:
    src = _worker_sources.get(str(job.source))
    if src is None:
        src = _worker_sources[str(job.source)] = io.PlanSource(job.source)
    return _refine_part(src, job.out_dir, job.options, job.n, i)


def _run_workers(job: _Job, todo, workers, threads, on_part) -> int:
    """Parts `todo` on `workers` spawned processes; return the refined rows. The first error
    of a worker cancels the parts not yet started and is raised here."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    config = {k: getattr(jax.config, k) for k in _WORKER_CONFIG}
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(todo)), mp_context=multiprocessing.get_context("spawn"),
        initializer=_worker_init, initargs=(config, threads, runtime.aot_cache_dir() is not None),
    )  # fmt: skip
    refined_rows = 0
    try:
        futures = {pool.submit(_worker_part, job, i): i for i in todo}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                rows, refined = f.result()  # a worker's error is raised here
                refined_rows += refined
                if on_part is not None:
                    on_part(futures[f], rows, False)
    except BrokenProcessPool as e:
        raise RuntimeError(
            "a refine worker process died (killed, out of memory, or started from a script "
            "without the `if __name__ == '__main__':` guard that multiprocessing's spawn needs); "
            "the parts written so far are complete: rerun to resume"
        ) from e
    finally:  # after an error: the parts not yet started are dropped
        pool.shutdown(wait=True, cancel_futures=True)
    return refined_rows


class _Counts(NamedTuple):
    """Row, status and bad-reason counts over some parts of an output."""

    parts: int
    rows: int
    status: Counter
    reasons: Counter


def _count(out_dir, indices) -> _Counts:
    status, reasons, rows = Counter(), Counter(), 0
    for i in indices:
        cols = io.read_part_columns(out_dir, i, ("status", "bad_reason"))
        rows += len(cols["status"])
        status.update(str(s) for s in cols["status"])
        reasons.update(str(r) for r in cols["bad_reason"] if r)
    return _Counts(len(indices), rows, status, reasons)


def _record(c: _Counts) -> dict:
    """``_summary.json``: what the output holds, the same however it was made (no timings)."""
    return {
        "rows": c.rows,
        "parts": c.parts,
        "bad_rows": c.status.get(BAD_ROW, 0),
        "bad_reasons": dict(sorted(c.reasons.items())),
        "status": dict(sorted(c.status.items())),
        "harmful_rows": c.status.get(STATUS_NAMES[HARMFUL], 0),
    }


def _finish(out_dir, parts: int, mine: range, manifest: dict) -> tuple[_Counts, bool]:
    """This run's counts, and whether the output is complete. A complete output gets its
    ``_summary.json`` and the unsharded manifest (with every part there no shard is still at
    work on it, and a second finisher writes the same bytes)."""
    if not io.part_indices(out_dir) >= set(range(parts)):
        return _count(out_dir, mine), False
    whole = _count(out_dir, range(parts))
    io.write_summary(out_dir, _record(whole))
    if io.read_manifest(out_dir) != _whole(manifest):
        io.write_manifest(out_dir, _whole(manifest))
    return (whole if len(mine) == parts else _count(out_dir, mine)), True


def _run_summary(c: _Counts, resumed: int, t0: float, refined_rows: int, complete) -> RunSummary:
    seconds = time.perf_counter() - t0
    rec = _record(c)
    return RunSummary(
        rows=c.rows,
        parts=c.parts,
        parts_resumed=resumed,
        bad_rows=rec["bad_rows"],
        bad_reasons=rec["bad_reasons"],
        status=rec["status"],
        harmful_rows=rec["harmful_rows"],
        seconds=seconds,
        refined_per_second=refined_rows / max(seconds, 1e-9),
        complete=complete,
    )


def merge(sources, out_dir, *, on_part: Callable[[int, int, bool], None] | None = None):
    """Join the outputs of the shards of one run into one output directory.

    Every source must be a refine output directory of the same input, options and shard
    layout (the same ``_manifest.json``); together they must hold every part. Each part
    missing from `out_dir` is copied from the first source that has it (the same bytes,
    written atomically), then ``_summary.json`` and the unsharded manifest are written: the
    result is byte for byte the output of one unsharded run. `out_dir` may be new, a killed
    merge's (it resumes), or one of the sources. It is locked as ``run`` locks it.

    Args:
        sources: the shard output directories (local paths or URIs), in any order.
        out_dir: the merged output directory.
        on_part: called as ``on_part(index, rows, already_there)`` for every part.

    Returns:
        RunSummary over the merged output (``parts_resumed``: parts already in `out_dir`).

    Raises:
        ValueError: no sources, a source that is not a refine output, sources of different
            runs or layouts (naming the keys that differ), or parts none of them holds.
        io.OutputLocked: another run holds the lock on `out_dir`.
    """
    t0 = time.perf_counter()
    sources = list(sources)
    first = _source_manifests(sources)
    whole = _whole(first)
    c, rows = whole["chunk_size"], whole["input_rows"]
    parts = max(1, -(-rows // c))
    have: dict[int, Any] = {}
    for s in sources:
        for i in sorted(io.part_indices(s)):
            have.setdefault(i, s)
    there = io.part_indices(out_dir) if io.read_manifest(out_dir) in (first, whole) else set()
    missing = sorted(set(range(parts)) - set(have) - there)
    if missing:
        raise ValueError(
            f"parts {_spans(missing)} of {parts} are in none of {[str(s) for s in sources]}"
            + _owners(missing, first, parts)
        )
    with io.lock_output(out_dir):
        expected = first if io.read_manifest(out_dir) == first else whole
        copy = set(range(parts)) - io.part_indices(out_dir)
        done = io.open_output(out_dir, expected, parts=copy)
        for i in range(parts):
            if i not in done:
                io.copy_part(have[i], out_dir, i)
            if on_part is not None:
                start, stop = _part_bounds(i, c, rows)
                on_part(i, stop - start, i in done)
        counts, _ = _finish(out_dir, parts, range(parts), first)
    return _run_summary(counts, len(done), t0, 0, True)


def _source_manifests(sources) -> dict:
    """The one manifest every source holds (ValueError naming a source that differs)."""
    if not sources:
        raise ValueError("merge needs at least one refine output directory")
    manifests = []
    for s in sources:
        m = io.read_manifest(s)
        if m is None:
            raise ValueError(f"{s}: not a refine output directory (no {io.MANIFEST})")
        manifests.append(m)
    # a shard that came out complete (it held every part: the others hold none) has the
    # unsharded manifest of the same run, which fits any layout of it
    sharded = [m for m in manifests if m.get("shards") is not None]
    ref = sharded[0] if sharded else manifests[0]
    for s, m in zip(sources, manifests, strict=True):
        if _whole(m) != _whole(ref) or m.get("shards", ref.get("shards")) != ref.get("shards"):
            diff = sorted(k for k in set(m) | set(ref) if m.get(k) != ref.get(k))
            values = "; ".join(f"{k}: {ref.get(k)!r} there, {m.get(k)!r} here" for k in diff)
            raise ValueError(
                f"{s}: holds a different run or shard layout than the other sources (differs "
                f"in {diff}; {values[:400]})"
            )
    return ref


def _spans(indices: list[int]) -> str:
    """[0, 1, 2, 5] -> '0-2, 5'."""
    out, start = [], None
    for a, b in zip(indices, indices[1:] + [None]):
        start = a if start is None else start
        if b != a + 1:
            out.append(str(a) if start == a else f"{start}-{a}")
            start = None
    return ", ".join(out)


def _owners(missing: list[int], manifest: dict, parts: int) -> str:
    """Which shards the missing parts belong to (run those, then merge again)."""
    n = manifest.get("shards")
    if n is None:
        return ""
    lost = set(missing)
    owners = [f"{i}/{n}" for i in range(n) if lost & set(shard_span(parts, 1, (i, n)).parts)]
    return f": the shares of shard {', '.join(owners)}; run those, then merge again"
