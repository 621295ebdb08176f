"""Ray Data path (ray_refine.py): a local Ray instance, 2 workers, output identical to the CLI's."""

import numpy as np
import pyarrow.parquet as pq
import pytest

from eco_jax import stream
from eco_jax.data import io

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
