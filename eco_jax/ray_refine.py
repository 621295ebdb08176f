"""The same refine on many machines: Ray Data over the CLI's parts (optional extra ``ray``).

Notation

    part c       input rows [c C, min((c + 1) C, R)), C = ``chunk_size``: the CLI's part c
    pipeline     from_items(c = 0 .. P-1) .map_batches(RefinePart, batch_size=1) .write_parquet(OUT)
    RefinePart   one actor per worker, one compile per actor; per part: ``io.PlanSource.read_rows``
                 -> ``io.table_to_dataset`` -> ``stream.refine_rows`` -> ``io.output_columns``
                 (exactly what ``eco-jax refine`` does per part)

Each actor reads its parts itself with the CLI's reader, so every output row equals the CLI's bit
for bit and the parts are the CLI's parts. Row order is the part order, kept by
``DataContext.execution_options.preserve_order`` (Ray writes one file per part, in order, under
its own names). ``ray.data.read_parquet`` is not used: in Ray 2.61 its Parquet reader bin-packs
files and row groups into read tasks out of file order once the input exceeds one bin (128 MiB),
and ``preserve_order`` only keeps the order of those tasks. The source must be a path every worker
can read (a shared file system on a cluster). Resuming a killed job is Ray's concern (rerun it).

Scheduling. The refine actors take 1 logical CPU each (``num_workers`` of them, at most the
cluster's CPUs); the write tasks take none. Ray Data starts the actor pool before any task, so a
pool holding every CPU left the write tasks (and ``read_parquet``'s one-CPU ``ListFiles`` task,
whose CPUs cannot be set) unschedulable: the dataset waited forever (ray-project/ray#44687).

Inside a user's own pipeline (``docs/ray.md``)

    ray.data.read_parquet(IN).map_batches(RefineBatch, fn_constructor_kwargs={"config": options},
                                          batch_size=C, batch_format="pyarrow", ...)
    refine_batch(batch, options)   a batch's rows plus ``OUTPUT_COLUMNS``, in the batch's format
    RefineBatch(options)           the same as a callable class: one compile per actor, whose
                                   process it sets up as ``RefinePart`` does (x64, CPU pool)

A batch of B rows is refined in pieces of C = ``chunk_size`` rows, each padded to C as the CLI
pads a part (``stream.refine_rows``), so every piece runs the CLI's compiled program. A row's
outputs do not depend on the other rows of its piece nor on its place there (the solver works
on each plan alone: one column of the batched LM), so they equal the CLI's bit for bit at the
same C, whatever batches Ray hands over (``tests/test_ray.py``); a different C is a different
program and differs by round-off (``docs/ray.md``). One exception: a ragged plan column (a
variable-size list) takes N from ``options.n``, else from the batch's most common length,
where the CLI takes its first part's.

Formats. A ``pyarrow.Table`` is refined as the CLI refines a part: the output is the table
with the CLI's output columns, types included. A numpy batch (``dict[str, np.ndarray]``, Ray's
default) carries a fixed-size-list column as an object array of nested object arrays (what
``pyarrow``'s ``to_numpy`` gives, None for a null row) or, from a tensor column, as one
(B, N, D) array; it is turned back into the plan format (a column whose rows all have one
shape is read as the fixed-size list it came from) and the output columns are returned as
Ray's numpy view of the CLI's output (a tensor plan column: ``refined_plan`` as (B, N, D)).
A ``pandas.DataFrame`` gets the output columns as Arrow-backed columns.
"""

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from . import runtime, stream
from .config import RefineConfig
from .data import io
from .data.dataset import OUTPUT_COLUMNS, PLAN_COLUMNS, PlanDataset, plan_length


class RefinePart:
    """A Ray Data callable class: refine whole parts given their indices (one compile per actor)."""

    def __init__(
        self,
        source: str,
        options: stream.RefineOptions,
        n: int,
        x64: bool = True,
        threads: int | None = 1,
    ) -> None:
        import jax

        # one logical CPU per actor, so one XLA CPU thread (``runtime``: the fastest on 2 cores);
        # a no-op in a worker process whose jax already runs
        runtime.set_cpu_threads(threads, strict=False)
        jax.config.update("jax_enable_x64", x64)  # a fresh worker process: the caller's choice
        self.options, self.n = options, n
        self.source = io.PlanSource(source)

    def refine_part(self, c: int):
        """Part c's Arrow table: its input rows plus ``OUTPUT_COLUMNS`` (as ``stream.run``)."""
        size = self.options.chunk_size
        table = self.source.read_rows(c * size, min((c + 1) * size, self.source.num_rows))
        ds = io.table_to_dataset(table, default_dt=self.options.dt)
        cols = stream.refine_rows(ds, self.options, n=self.n)
        nulls = table.column("plan").is_null().to_numpy(zero_copy_only=False)
        return io.output_columns(table, cols, nulls)

    def __call__(self, batch):
        """A batch of part indices (column ``part``) -> those parts' rows, in order."""
        import pyarrow as pa

        parts = np.asarray(batch["part"])
        return pa.concat_tables([self.refine_part(int(c)) for c in parts])


def refine_with_ray(
    source: str | Path,
    out_dir: str | Path,
    options: stream.RefineOptions = stream.RefineOptions(),
    *,
    num_workers: int = 2,
):
    """Refine a plan dataset with Ray Data (``ray.init`` first, or it starts a local one).

    The output rows are ``eco-jax refine``'s (``stream.run``), in the same order.

    Args:
        source: a .parquet file or a directory of them (or an .npz), readable by every worker.
        out_dir: the output directory (Ray's file names, one file per part, in row order).
        options: as for ``eco-jax refine``; ``chunk_size`` is the part size.
        num_workers: refine actors (each takes 1 logical CPU; at most the cluster's CPUs).

    Returns:
        The output directory.

    Raises:
        ValueError: ``num_workers`` or ``chunk_size`` below 1.
        ImportError: ray is not installed (the ``ray`` extra).
    """
    try:
        import ray
    except ImportError as e:
        raise ImportError(
            f"eco_jax.ray_refine.refine_with_ray needs the ray extra: pip install -e '.[ray]' ({e})"
        ) from None

    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    _, parts, n = stream.open_parts(source, options)
    if not ray.is_initialized():
        ray.init()
    cpus = int(ray.cluster_resources().get("CPU", 0))
    workers = max(1, min(num_workers, parts, cpus))
    ctx = ray.data.DataContext.get_current()
    preserve_order = ctx.execution_options.preserve_order
    ctx.execution_options.preserve_order = True  # captured by the Dataset below
    try:
        data = ray.data.from_items([{"part": i} for i in range(parts)], override_num_blocks=parts)
        data = data.map_batches(
            RefinePart,
            fn_constructor_kwargs={
                "source": str(source),
                "options": options,
                "n": n,
                "x64": options.config.dtype == "float64",
            },
            batch_size=1,
            batch_format="pyarrow",
            compute=ray.data.ActorPoolStrategy(size=workers),
            num_cpus=1,
        )
        data.write_parquet(str(out_dir), ray_remote_args={"num_cpus": 0})
    finally:
        ctx.execution_options.preserve_order = preserve_order
    return Path(out_dir)


# --------------------------------------------------------------------------------------------
# ECO inside a user's own pipeline: one batch at a time

_NESTED = {"plan": 2, "history": 2, "history_mask": 1}  # list depth of the columns refine reads
_READ = ("plan", "dt", "history", "history_mask")  # the columns ``refine_rows`` uses


def _options(config: "stream.RefineOptions | RefineConfig") -> stream.RefineOptions:
    if isinstance(config, RefineConfig):
        return stream.RefineOptions(config=config)
    if not isinstance(config, stream.RefineOptions):
        raise TypeError(
            f"config must be a stream.RefineOptions or a RefineConfig, got {type(config).__name__}"
        )
    if config.chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1, got {config.chunk_size}")
    return config


def _rows(ds: PlanDataset, start: int, stop: int) -> PlanDataset:
    """Rows [start, stop) of a dataset."""
    cut = {name: getattr(ds, name) for name in PLAN_COLUMNS}
    cut = {name: None if a is None else a[start:stop] for name, a in cut.items()}
    return ds._replace(**cut, ids={k: v[start:stop] for k, v in ds.ids.items()})


def _no_rows(ds: PlanDataset, options: stream.RefineOptions) -> dict[str, np.ndarray]:
    """``refine_rows``' output columns for an empty batch (Ray hands over empty blocks)."""
    ragged = ds.plan.dtype == object
    empty = np.zeros(0)
    return {
        "refined_plan": np.empty(0, object) if ragged else ds.plan.astype(options.config.dtype),
        "objective_before": empty,
        "objective_after": empty,
        "iterations": np.zeros(0, np.int32),
        "converged": np.zeros(0, bool),
        "status": np.zeros(0, str),
        "bad_reason": np.zeros(0, str),
        "deficit_before": empty,
        "deficit_after": empty,
    }


def _check_inputs(names) -> None:
    for name in OUTPUT_COLUMNS:  # as io.output_columns, before any refine
        if name in names:
            raise ValueError(f"column {name!r}: the input already has refine's output column")


def _refine_table(table, options: stream.RefineOptions):
    """An Arrow table of the plan format -> the table plus ``OUTPUT_COLUMNS`` (the CLI's part
    path, in pieces of ``chunk_size`` rows)."""
    _check_inputs(table.column_names)
    ds = io.table_to_dataset(table, default_dt=options.dt)
    n = plan_length(ds) if options.n is None else options.n
    b, c = ds.num_rows, options.chunk_size
    pieces = [stream.refine_rows(_rows(ds, lo, lo + c), options, n=n) for lo in range(0, b, c)]
    cols = _no_rows(ds, options)  # an empty batch
    if pieces:
        cols = {name: np.concatenate([p[name] for p in pieces]) for name in OUTPUT_COLUMNS}
    nulls = table.column("plan").is_null().to_numpy(zero_copy_only=False)
    return io.output_columns(table, cols, nulls), cols


def _pylist(x):
    """Nested numpy object arrays (pyarrow's ``to_numpy`` of a list column) -> Python lists."""
    if x is None:
        return None
    if isinstance(x, np.ndarray) and x.dtype != object:
        return x.tolist()
    if isinstance(x, (np.ndarray, list, tuple)):
        return [_pylist(v) for v in x]
    return x.item() if isinstance(x, np.generic) else x


def _leaf_dtype(values: np.ndarray, default):
    """The dtype of the first numeric leaf array in an object column (`default` if none)."""
    for row in values:
        while isinstance(row, (np.ndarray, list, tuple)) and len(row):
            if isinstance(row, np.ndarray) and row.dtype != object:
                return row.dtype
            row = next((v for v in row if v is not None), None)
    return np.dtype(default)


def _numpy_column(values, name: str):
    """One column of a numpy batch -> the Arrow array of the plan format (``data.io``)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    depth = _NESTED.get(name, 0)
    values = values if isinstance(values, np.ndarray) else np.asarray(values)
    if depth == 0:
        return pa.array(values)
    if values.dtype != object:  # a tensor column: (B, *sizes)
        arr = pa.array(np.ascontiguousarray(values).reshape(-1))
        for size in reversed(values.shape[1:]):
            arr = pa.FixedSizeListArray.from_arrays(arr, size)
        return arr
    leaf = pa.from_numpy_dtype(_leaf_dtype(values, bool if name == "history_mask" else float))
    typ = leaf
    for _ in range(depth):
        typ = pa.list_(typ)
    arr = pa.array([_pylist(r) for r in values], type=typ)
    sizes, level = [], arr
    for _ in range(depth):  # one length per level: the fixed-size list the rows came from
        lengths = pc.unique(pc.list_value_length(level).drop_null()).to_pylist()
        if len(lengths) != 1:
            return arr  # ragged (or no row at all): a variable-size list column
        sizes.append(lengths[0])
        level = level.flatten()
    fixed = leaf
    for size in reversed(sizes):
        fixed = pa.list_(fixed, size)
    return arr.cast(fixed)


def _plan_table(columns: dict):
    """The Arrow table of the columns refine reads. An empty batch keeps only plan and dt: an
    empty object column has no shape to read a fixed-size list by (nor needs one)."""
    import pyarrow as pa

    if len(columns["plan"]) == 0:
        columns = {name: a for name, a in columns.items() if name in ("plan", "dt")}
    return pa.table(columns)


def _refine_numpy(batch: Mapping, options: stream.RefineOptions) -> dict:
    _check_inputs(list(batch))
    if "plan" not in batch:
        raise ValueError(f"column 'plan': missing (have {list(batch)})")
    names = [name for name in _READ if name in batch]
    table = _plan_table({name: _numpy_column(batch[name], name) for name in names})
    out, cols = _refine_table(table, options)
    result = dict(batch)
    for name in OUTPUT_COLUMNS:
        result[name] = out.column(name).to_numpy(zero_copy_only=False)
    if np.asarray(batch["plan"]).dtype != object:  # a tensor plan column: a tensor out
        result["refined_plan"] = cols["refined_plan"]
    return result


def _refine_pandas(batch, options: stream.RefineOptions):
    import pandas as pd
    import pyarrow as pa

    _check_inputs(batch.columns)
    columns = {}
    for name in (name for name in _READ if name in batch.columns):
        series = batch[name]
        if isinstance(series.dtype, pd.ArrowDtype):  # Ray's pandas batches: Arrow types kept
            columns[name] = pa.array(series)
        else:
            columns[name] = _numpy_column(series.to_numpy(), name)
    if "plan" not in columns:
        raise ValueError(f"column 'plan': missing (have {list(batch.columns)})")
    out, _ = _refine_table(_plan_table(columns), options)
    result = batch.copy(deep=False)
    for name in OUTPUT_COLUMNS:
        col = out.column(name).to_pandas(types_mapper=pd.ArrowDtype)
        result[name] = col.set_axis(batch.index)
    return result


def refine_batch(batch, config: "stream.RefineOptions | RefineConfig" = stream.RefineOptions()):
    """Refine one batch of plan rows; return its rows plus the CLI's output columns.

    A function for ``ray.data.Dataset.map_batches`` (any ``batch_format``): a row's outputs are
    those ``eco-jax refine`` (``stream.run``) gives it at the same ``chunk_size``, bit for bit,
    whatever batch it sits in (module docstring); bad and null rows get the CLI's status
    ("bad_row"), reason and pass-through. Under Ray, ``RefineBatch`` (actors) compiles once per
    actor and sets the actor's jax up; this function compiles once per worker process.

    Args:
        batch: rows of the plan format (``docs/dataset_format.md``; a ``dt`` column, or
            ``options.dt``): a ``pyarrow.Table``, a ``dict[str, np.ndarray]`` (Ray's numpy
            batches) or a ``pandas.DataFrame``. Columns other than plan, dt, history and
            history_mask are passed through untouched.
        config: a ``stream.RefineOptions`` (as for ``eco-jax refine``; its ``chunk_size`` C is
            the padded piece size, so keep the CLI's C to get its bits), or a ``RefineConfig``
            (with the default options).

    Returns:
        The batch in its own format with ``data.dataset.OUTPUT_COLUMNS`` appended, in row order:
        for a table, the CLI's Arrow columns; for a numpy batch, those columns' numpy view
        (``pyarrow``'s ``to_numpy``, as Ray gives them; ``refined_plan`` as (B, N, D) where the
        plan column is a tensor); for a DataFrame, Arrow-backed columns.

    Raises:
        ValueError: a schema error (naming the column), an input that already has an output
            column, or ``chunk_size`` below 1.
        TypeError: a batch or config of another type.
    """
    import pyarrow as pa

    options = _options(config)
    if isinstance(batch, pa.Table):
        return _refine_table(batch, options)[0]
    if isinstance(batch, Mapping):
        return _refine_numpy(batch, options)
    try:
        import pandas as pd
    except ImportError:  # pragma: no cover - pandas comes with ray[data]
        pd = None
    if pd is not None and isinstance(batch, pd.DataFrame):
        return _refine_pandas(batch, options)
    raise TypeError(
        "batch must be a pyarrow.Table, a dict of numpy arrays or a pandas.DataFrame, "
        f"got {type(batch).__name__}"
    )


class RefineBatch:
    """``refine_batch`` as a Ray Data callable class (one compile per actor).

    Made in the actor's own process, it sets that process up as ``RefinePart`` does: XLA's CPU
    pool to `threads` (one logical CPU per actor: one thread) and ``jax_enable_x64`` to the
    config's dtype. So make it in a Ray actor (``map_batches(RefineBatch, ...)``), not in a
    process whose jax settings matter.

    Args:
        config: as for ``refine_batch``.
        threads: the actor's XLA CPU pool (None: XLA's own choice; a no-op once jax runs there).
    """

    def __init__(
        self,
        config: "stream.RefineOptions | RefineConfig" = stream.RefineOptions(),
        *,
        threads: int | None = 1,
    ) -> None:
        import jax

        self.options = _options(config)
        runtime.set_cpu_threads(threads, strict=False)
        jax.config.update("jax_enable_x64", self.options.config.dtype == "float64")

    def __call__(self, batch):
        """``refine_batch(batch, config)``."""
        return refine_batch(batch, self.options)
