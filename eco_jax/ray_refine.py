"""The same refine on many machines: a Ray Data pipeline over Parquet (optional extra ``ray``).

Notation
    pipeline     read_parquet(IN) .map_batches(RefineBatch, batch_size=C) .write_parquet(OUT)
    RefineBatch  one actor per worker; per batch: ``io.table_to_dataset`` -> ``stream.refine_rows``
                 -> ``io.output_columns`` (the functions ``eco-jax refine`` uses per part)
Each batch is padded to C rows like a CLI part, so every row's output equals the CLI's bit for
bit, whatever batches Ray forms (a row's solve does not depend on the other rows of its batch).
Row order is kept with ``DataContext.execution_options.preserve_order``. Ray writes its own part
names; resuming a killed job is Ray's concern (rerun it), the CLI's resume is for one machine.
"""

from pathlib import Path

from . import stream
from .data import io


class RefineBatch:
    """A Ray Data callable class: refine one Arrow batch of plan rows (one compile per actor)."""

    def __init__(self, options: stream.RefineOptions, n: int, x64: bool = True):
        import jax

        jax.config.update("jax_enable_x64", x64)  # a fresh worker process: the caller's choice
        self.options, self.n = options, n

    def __call__(self, table):
        """Arrow table of input rows -> the same rows plus ``OUTPUT_COLUMNS``."""
        ds = io.table_to_dataset(table, default_dt=self.options.dt)
        cols = stream.refine_rows(ds, self.options, n=self.n)
        nulls = table.column("plan").is_null().to_numpy(zero_copy_only=False)
        return io.output_columns(table, cols, nulls)


def refine_with_ray(
    source: str | Path,
    out_dir: str | Path,
    options: stream.RefineOptions = stream.RefineOptions(),
    *,
    num_workers: int = 2,
):
    """Refine a Parquet dataset with Ray Data (``ray.init`` first, or it starts a local one).

    Args:
        source: a .parquet file or a directory of them.
        out_dir: the output directory (Ray's part names).
        options: as for ``eco-jax refine``; ``chunk_size`` is the Ray batch size.
        num_workers: refine actors.

    Returns:
        The output directory.
    """
    import ray

    if not ray.is_initialized():
        ray.init()
    ctx = ray.data.DataContext.get_current()
    preserve_order = ctx.execution_options.preserve_order
    src = io.PlanSource(source)
    n = options.n
    if n is None:
        first = src.read_rows(0, min(options.chunk_size, src.num_rows))
        n = stream.plan_length(io.table_to_dataset(first, default_dt=options.dt))
    ctx.execution_options.preserve_order = True  # captured by the Dataset below
    try:
        data = ray.data.read_parquet(str(source))
        data = data.map_batches(
            RefineBatch,
            fn_constructor_kwargs={"options": options, "n": n, "x64": options.dtype == "float64"},
            batch_size=options.chunk_size,
            batch_format="pyarrow",
            compute=ray.data.ActorPoolStrategy(size=num_workers),
            num_cpus=_worker_cpus(num_workers, ray.cluster_resources().get("CPU", 0.0)),
        )
        data.write_parquet(str(out_dir))
    finally:
        ctx.execution_options.preserve_order = preserve_order
    return Path(out_dir)


def _worker_cpus(num_workers: int, cluster_cpus: float) -> float:
    """Logical CPUs per refine actor: at most 1, and the pool leaves one CPU of the cluster free.

    Ray Data starts the actor pool before any task, and its ``ListFiles``, read and write tasks
    each need 1 logical CPU (``ListFiles`` takes no ``num_cpus``). A pool holding every CPU
    (e.g. 2 one-CPU actors under ``ray.init(num_cpus=2)``) leaves them unschedulable and the
    dataset waits forever (ray-project/ray#44687). Logical CPUs are scheduling slots only: an
    actor granted 0.5 still runs XLA on every core it can get.
    """
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    return min(1.0, max(cluster_cpus - 1.0, 0.0) / num_workers)
