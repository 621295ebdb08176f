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

    ctx = ray.data.DataContext.get_current()
    ctx.execution_options.preserve_order = True
    src = io.PlanSource(source)
    n = options.n
    if n is None:
        first = src.read_rows(0, min(options.chunk_size, src.num_rows))
        n = stream.plan_length(io.table_to_dataset(first, default_dt=options.dt))
    data = ray.data.read_parquet(str(source))
    data = data.map_batches(
        RefineBatch,
        fn_constructor_kwargs={"options": options, "n": n, "x64": options.dtype == "float64"},
        batch_size=options.chunk_size,
        batch_format="pyarrow",
        concurrency=num_workers,
    )
    data.write_parquet(str(out_dir))
    return Path(out_dir)
