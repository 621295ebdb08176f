"""Ray Data path (ray_refine.py): a local Ray instance, 2 workers, output identical to the CLI's."""

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from eco_jax import stream
from eco_jax.data import io
from eco_jax.data.dataset import OUTPUT_COLUMNS

from .test_stream import C, _dataset, _same_column, _with_bad_rows

ray = pytest.importorskip("ray")


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_ray_output_identical_to_cli(tmp_path):
    from eco_jax import ray_refine

    ds, expect = _with_bad_rows(_dataset(2 * C + 3))
    io.write(tmp_path / "in", ds, rows_per_file=20, row_group_size=8)
    options = stream.RefineOptions(chunk_size=C)
    stream.run(tmp_path / "in", tmp_path / "cli", options)
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        runtime_env={"env_vars": {"JAX_COMPILATION_CACHE_DIR": str(tmp_path / "cache")}},
    )
    try:
        ray_refine.refine_with_ray(tmp_path / "in", tmp_path / "ray", options, num_workers=2)
    finally:
        ray.shutdown()
    assert len(list((tmp_path / "ray").glob("*.parquet"))) > 1  # the order spans several files
    cli = pq.read_table(tmp_path / "cli")
    got = pq.read_table(tmp_path / "ray")
    assert got.num_rows == cli.num_rows == ds.num_rows
    np.testing.assert_array_equal(got.column("row_id").to_numpy(), np.arange(ds.num_rows))
    assert got.column_names == cli.column_names
    for name in cli.column_names:
        assert _same_column(got.column(name), cli.column(name)), name
    status = got.column("status").to_numpy(zero_copy_only=False)
    assert (status[list(expect)] == stream.BAD_ROW).all()


# --------------------------------------------------------------------------------------------
# ray_refine.refine_batch / RefineBatch: ECO inside a user's own Ray pipeline

NULL_ROW = 12  # a null plan (not one of _with_bad_rows' rows)


def _write_with_null_plan(path, ds) -> None:
    """`ds` as Parquet files of 13 rows (row groups of 8), row NULL_ROW's plan null."""
    table = io.dataset_to_table(ds)
    plan = table.column("plan").combine_chunks()
    nulls = np.zeros(table.num_rows, bool)
    nulls[NULL_ROW] = True
    plan = pa.FixedSizeListArray.from_arrays(plan.values, plan.type.list_size, mask=pa.array(nulls))
    table = table.set_column(0, "plan", plan)
    path.mkdir()
    for i, start in enumerate(range(0, table.num_rows, 13)):
        pq.write_table(table.slice(start, 13), path / f"part-{i:05d}.parquet", row_group_size=8)


def _by_row_id(table: pa.Table) -> pa.Table:
    return table.take(pc.sort_indices(table, sort_keys=[("row_id", "ascending")]))


def _same_view(a, b) -> bool:
    """Equal numpy views of a column (pyarrow's to_numpy): same nesting, dtypes, None, NaN."""
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype == object:
        return all(_same_view(x, y) for x, y in zip(a.ravel(), b.ravel()))
    return np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def _numpy_view(table: pa.Table) -> dict:
    """A table as Ray's numpy batch of it (``to_numpy(zero_copy_only=False)`` per column)."""
    return {
        n: table.column(n).combine_chunks().to_numpy(zero_copy_only=False)
        for n in table.column_names
    }


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_refine_batch_in_ray_pipeline_identical_to_cli(tmp_path):
    from eco_jax import ray_refine

    ds, expect = _with_bad_rows(_dataset(2 * C + 3))
    _write_with_null_plan(tmp_path / "in", ds)
    options = stream.RefineOptions(chunk_size=C)
    stream.run(tmp_path / "in", tmp_path / "cli", options)
    cli = pq.read_table(tmp_path / "cli")
    # the workers inherit this process's environment: the suite's compilation cache and flags
    ray.init(num_cpus=2, include_dashboard=False)
    ctx = ray.data.DataContext.get_current()
    saved = ctx.target_max_block_size, ctx.enable_progress_bars
    try:
        # blocks of about 10 rows, so that both actors and both tasks get some; read once
        ctx.target_max_block_size, ctx.enable_progress_bars = 4096, False
        plans = ray.data.read_parquet(str(tmp_path / "in")).materialize()
        assert plans.num_blocks() > 1
        # the class form on 2 actors, Arrow batches that straddle the CLI's parts; half a CPU
        # each, as docs/ray.md says (actors holding every CPU starve Ray Data's own tasks)
        arrow_out = plans.map_batches(
            ray_refine.RefineBatch,
            fn_constructor_kwargs={"config": options},
            batch_size=C - 5,
            batch_format="pyarrow",
            compute=ray.data.ActorPoolStrategy(size=2),
            num_cpus=0.5,
        ).take_batch(cli.num_rows, batch_format="pyarrow")
        # the function form on 2 tasks, Ray's default numpy batches, some of more than C rows
        numpy_out = plans.map_batches(
            ray_refine.refine_batch,
            fn_kwargs={"config": options},
            batch_size=2 * C + 1,
            compute=ray.data.TaskPoolStrategy(size=2),
            num_cpus=0.5,
        ).take_batch(cli.num_rows, batch_format="numpy")
        pandas_in = plans.take_batch(cli.num_rows, batch_format="pandas")
    finally:
        ctx.target_max_block_size, ctx.enable_progress_bars = saved
        ray.shutdown()
    rows = np.arange(ds.num_rows)
    # class form: every column, values and Arrow types, as the CLI's
    got = _by_row_id(arrow_out)
    np.testing.assert_array_equal(got.column("row_id").to_numpy(), rows)
    assert got.column_names == cli.column_names
    for name in cli.column_names:
        assert _same_column(got.column(name), cli.column(name)), name
    status = got.column("status").to_numpy(zero_copy_only=False)
    assert (status[list(expect) + [NULL_ROW]] == stream.BAD_ROW).all()
    assert got.column("refined_plan")[NULL_ROW].as_py() is None
    # function form: the numpy view Ray gives of the CLI's output columns
    order = np.argsort(numpy_out["row_id"])
    np.testing.assert_array_equal(numpy_out["row_id"][order], rows)
    view = _numpy_view(cli)
    for name in OUTPUT_COLUMNS:
        assert _same_view(numpy_out[name][order], view[name]), name
    # a pandas batch as Ray makes it (Arrow-backed columns), refined here
    pandas_out = ray_refine.refine_batch(pandas_in, options)
    pandas_out = pandas_out.iloc[np.argsort(pandas_out["row_id"].to_numpy())]
    back = pa.Table.from_pandas(pandas_out, preserve_index=False)
    for name in OUTPUT_COLUMNS:
        assert _same_column(back.column(name), cli.column(name)), name


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore")
def test_refine_batch_formats_ragged_empty_and_errors(tmp_path):
    from eco_jax import ray_refine

    options = stream.RefineOptions(chunk_size=C)
    # a ragged plan column (a wrong-N row, a null row): Arrow and numpy batches as the CLI
    ds = _dataset(C)
    rows = [p.tolist() for p in ds.plan]
    rows[4], rows[6] = rows[4][:5], None
    table = io.dataset_to_table(ds).set_column(
        0, "plan", pa.array(rows, type=pa.list_(pa.list_(pa.float64())))
    )
    pq.write_table(table, tmp_path / "ragged.parquet")
    stream.run(tmp_path / "ragged.parquet", tmp_path / "cli", options)
    cli = pq.read_table(tmp_path / "cli").slice(2)
    part = table.slice(2)
    got = ray_refine.refine_batch(part, options)
    for name in cli.column_names:
        assert _same_column(got.column(name), cli.column(name)), name
    got = ray_refine.refine_batch(_numpy_view(part), options)
    view = _numpy_view(cli)
    for name in OUTPUT_COLUMNS:
        assert _same_view(got[name], view[name]), name
    # a tensor plan column (dense numpy arrays): refined_plan comes back as one (B, N, D) array
    dense = {name: getattr(ds, name) for name in ("plan", "dt", "history", "history_mask")}
    got = ray_refine.refine_batch(dense | {"row_id": np.arange(C)}, options)
    ref = ray_refine.refine_batch(io.dataset_to_table(ds), options)
    assert got["refined_plan"].dtype == np.float64
    np.testing.assert_array_equal(got["refined_plan"], ref.column("refined_plan").to_pylist())
    for name in OUTPUT_COLUMNS[1:]:
        assert _same_view(got[name], _numpy_view(ref)[name]), name
    # empty batches (Ray hands over empty blocks): the output columns, of the same types
    full = ray_refine.refine_batch(part, options)
    empty = ray_refine.refine_batch(table.slice(0, 0), options)
    assert empty.num_rows == 0 and empty.schema.equals(full.schema)
    empty = ray_refine.refine_batch({k: v[:0] for k, v in _numpy_view(table).items()}, options)
    for name in OUTPUT_COLUMNS:
        assert empty[name].dtype == _numpy_view(full)[name].dtype and len(empty[name]) == 0, name
    # errors
    with pytest.raises(ValueError, match="already has refine's output column"):
        ray_refine.refine_batch(cli, options)
    with pytest.raises(ValueError, match="already has refine's output column"):
        ray_refine.refine_batch(view, options)
    with pytest.raises(TypeError, match="batch must be"):
        ray_refine.refine_batch([1, 2], options)
    with pytest.raises(TypeError, match="config must be"):
        ray_refine.refine_batch(part, {"chunk_size": C})
    with pytest.raises(ValueError, match="chunk_size"):
        ray_refine.RefineBatch(options._replace(chunk_size=0))
    # a RefineConfig is the CLI's default options with that config
    config = options.config.replace(turn="scaled")
    assert ray_refine._options(config) == stream.RefineOptions(config=config)
