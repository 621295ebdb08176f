"""Plan dataset format (data/io.py, data/dataset.py): round trips, validation messages, sources;
filesystem URIs (file://, fsspec's memory://) and the output lock's lease."""

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from eco_jax.data import dataset, io

from . import helpers


def synthetic(b: int = 120, n: int = 6, k: int = 2, seed: int = 0) -> dataset.PlanDataset:
    """A numpy-only dataset (no JAX compile): random-walk plans, partial histories, ids."""
    rng = np.random.default_rng(seed)
    plan = np.cumsum(rng.normal(1.0, 0.3, (b, n, 3)), axis=1)
    mask = rng.random((b, k)) > 0.2
    return dataset.PlanDataset(
        plan=plan,
        dt=np.full(b, 0.5),
        history=np.where(mask[..., None], rng.normal(size=(b, k, 3)), 0.0),
        history_mask=mask,
        future=plan + rng.normal(0, 0.1, plan.shape),
        sample=np.tile(np.arange(4), b // 4 + 1)[:b].astype(np.int64),
        state_id=np.repeat(np.arange(b // 4 + 1), 4)[:b].astype(np.int64),
        ids={"scene": np.array([f"s{i % 3}" for i in range(b)]), "row_id": np.arange(b)},
    )


@pytest.fixture(scope="module")
def ds():
    return synthetic()


@pytest.fixture(scope="module")
def real_ds():
    logs = helpers.real_logs()[:2]
    return dataset.dataset_from_logs(logs, seed=3, num_samples=2, n=6, k=2, dt=0.5, stride=1.0)


def _equal(a: dataset.PlanDataset, b: dataset.PlanDataset):
    for name in dataset.PLAN_COLUMNS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype, name
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert sorted(a.ids) == sorted(b.ids)
    for name in a.ids:
        np.testing.assert_array_equal(a.ids[name], b.ids[name], err_msg=name)


@pytest.mark.slow
def test_converter_rows(real_ds, tmp_path):
    ds = real_ds
    logs = helpers.real_logs()[:2]
    b = ds.num_rows
    assert ds.plan.shape == (b, 6, 3) and ds.history.shape == (b, 2, 3)
    assert ds.future.shape == (b, 6, 3) and ds.history_mask.dtype == bool
    # two samples per state, ordered by window then sample, state ids continue across logs
    np.testing.assert_array_equal(ds.sample, np.tile([0, 1], b // 2))
    np.testing.assert_array_equal(ds.state_id, np.repeat(np.arange(b // 2), 2))
    assert set(ds.ids["scene"]) == {log.name for log in logs}
    # the first window of each log starts at t = 0 with no history (episode start)
    first = np.flatnonzero(ds.ids["timestamp_us"] == 0)
    assert first.size == 4 and not ds.history_mask[first].any()
    # emulated endpoint error is small relative to mid-horizon error (the emulator's shape)
    err = np.linalg.norm(ds.plan[..., :2] - ds.future[..., :2], axis=-1)
    assert np.median(err[:, -1]) < np.median(err[:, 2])
    assert (dataset.row_problems(ds) == "").all()
    io.write(tmp_path / "r.parquet", ds)
    _equal(io.read(tmp_path / "r.parquet"), ds)


@pytest.mark.slow
def test_from_any_pose_log():
    t = np.arange(0, 10.0, 0.1)
    poses = np.stack([3.0 * t, 0 * t, 0 * t], -1)  # straight line at 3 m/s, world frame
    import jax

    d = dataset.dataset_from_poses(
        t, poses, key=jax.random.key(0), num_samples=3, n=4, k=2, dt=0.5, stride=2.0
    )
    # windows at t = 0, 2, 4 (6 + 4 * 0.5 = 8 <= 9.9, 8 + 2 > 9.9)
    np.testing.assert_array_equal(np.unique(d.ids["timestamp_us"]), [0, 2e6, 4e6, 6e6])
    np.testing.assert_allclose(d.future[0, :, 0], 1.5 * np.arange(1, 5), atol=1e-9)


@pytest.mark.parametrize("kind", ["npz", "parquet", "dir"])
def test_round_trip(ds, tmp_path, kind):
    path = tmp_path / {"npz": "d.npz", "parquet": "d.parquet", "dir": "d"}[kind]
    files = io.write(path, ds, rows_per_file=37, row_group_size=11)
    if kind == "dir":
        assert len(files) == -(-ds.num_rows // 37)
        assert pq.ParquetFile(files[0]).metadata.num_row_groups == 4
    _equal(io.read(path), ds)


def test_parquet_uses_fixed_size_lists(ds, tmp_path):
    io.write(tmp_path / "d.parquet", ds)
    schema = pq.read_schema(tmp_path / "d.parquet")
    plan = schema.field("plan").type
    assert pa.types.is_fixed_size_list(plan) and plan.list_size == 6
    assert pa.types.is_fixed_size_list(plan.value_type) and plan.value_type.list_size == 3
    assert schema.field("history_mask").type == pa.list_(pa.bool_(), 2)
    assert schema.metadata[b"eco_format"] == dataset.FORMAT.encode()


def test_write_is_atomic_no_temp_left(ds, tmp_path):
    io.write(tmp_path / "d", ds, rows_per_file=50)
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == [
        f"part-{i:05d}.parquet" for i in range(-(-ds.num_rows // 50))
    ]


def test_read_names_bad_row(ds, tmp_path):
    plan = ds.plan.copy()
    plan[17, 4, 1] = np.nan
    io.write(tmp_path / "d.parquet", ds._replace(plan=plan))
    with pytest.raises(ValueError, match=r"row 17, column 'plan': non-finite value"):
        io.read(tmp_path / "d.parquet")
    back = io.read(tmp_path / "d.parquet", check_rows=False)
    assert np.isnan(back.plan[17, 4, 1])
    dt = ds.dt.copy()
    dt[5] = -0.5
    io.write(tmp_path / "e.npz", ds._replace(dt=dt))
    with pytest.raises(ValueError, match=r"e.npz: row 5, column 'dt': not a positive"):
        io.read(tmp_path / "e.npz")


def test_history_nan_only_counts_where_present(ds):
    h = ds.history.copy()
    m = ds.history_mask.copy()
    h[3, 0] = np.nan
    m[3, 0] = False
    h[8, 1] = np.nan
    m[8, 1] = True
    r = dataset.row_problems(ds._replace(history=h, history_mask=m))
    assert r[3] == "" and r[8].startswith("history:")
    assert (np.delete(r, 8) == "").all()


def test_schema_errors_name_the_column(ds, tmp_path):
    table = io.dataset_to_table(ds)
    cases = {
        "plan": table.drop_columns(["plan"]),
        "dt": table.drop_columns(["dt"]),
        "history": table.set_column(
            table.column_names.index("history"),
            "history",
            io._fixed_array(np.zeros((ds.num_rows, 2, 4))),
        ),
        "history_mask": table.drop_columns(["history"]),
        "sample": table.set_column(
            table.column_names.index("sample"), "sample", pa.array(np.ones(ds.num_rows))
        ),
    }
    for column, bad in cases.items():
        pq.write_table(bad, tmp_path / f"{column}.parquet")
        with pytest.raises(ValueError, match=rf"{column}.parquet: column '{column}'"):
            io.read(tmp_path / f"{column}.parquet")
    wide = io._fixed_array(np.zeros((ds.num_rows, 6, 4)))
    pq.write_table(table.set_column(0, "plan", wide), tmp_path / "w.parquet")
    with pytest.raises(ValueError, match=r"column 'plan': waypoint width must be 2 or 3, got 4"):
        io.read(tmp_path / "w.parquet")
    with pytest.raises(ValueError, match=r"column 'future'"):
        io.write(tmp_path / "x.npz", ds._replace(future=ds.future[:-1]))
    with pytest.raises(ValueError, match="no such file"):
        io.read(tmp_path / "missing.parquet")


def test_ragged_plan_column(tmp_path):
    rows = [np.ones((6, 3)), np.ones((5, 3)), None, np.ones((6, 3)) * 2]
    plan = pa.array(
        [None if r is None else r.tolist() for r in rows], type=pa.list_(pa.list_(pa.float64()))
    )
    table = pa.table({"plan": plan, "dt": pa.array([0.5] * 4)})
    pq.write_table(table, tmp_path / "r.parquet")
    d = io.read(tmp_path / "r.parquet", check_rows=False)
    assert d.plan.dtype == object and dataset.plan_length(d) == 6
    r = dataset.row_problems(d)
    assert r[0] == "" and r[3] == ""
    assert r[1] == "plan: wrong N (expected 6)" and r[2] == "plan: malformed waypoints"
    with pytest.raises(ValueError, match=r"row 1, column 'plan': wrong N"):
        io.read(tmp_path / "r.parquet")


def test_source_reads_row_ranges_across_files_and_groups(ds, tmp_path):
    io.write(tmp_path / "d", ds, rows_per_file=23, row_group_size=5)
    src = io.PlanSource(tmp_path / "d")
    assert src.num_rows == ds.num_rows
    whole = io.dataset_to_table(ds)
    for start, stop in [(0, 7), (3, 50), (22, 24), (ds.num_rows - 3, ds.num_rows), (9, 9)]:
        got = src.read_rows(start, stop)
        assert got.num_rows == stop - start
        assert got.equals(whole.slice(start, stop - start).replace_schema_metadata(None))
    assert src.fingerprint() == io.PlanSource(tmp_path / "d").fingerprint()


def test_output_directory_manifest(tmp_path):
    m = {"chunk_size": 4, "input_fingerprint": "abc"}
    assert io.open_output(tmp_path / "o", m) == set()
    (tmp_path / "o" / ".part-00001.parquet.tmp-99").write_bytes(b"half")
    pq.write_table(pa.table({"x": [1]}), io.part_path(tmp_path / "o", 0))
    assert io.open_output(tmp_path / "o", m) == {0}
    assert not list((tmp_path / "o").glob(".part-*"))
    with pytest.raises(ValueError, match=r"different run \(differs in \['chunk_size'\]\)"):
        io.open_output(tmp_path / "o", {**m, "chunk_size": 8})


# not a real numeric array (eco_jax issue 15): ValueError naming the column (and the file)
_NOT_REAL_COLUMNS = [
    pytest.param(name, case, value, id=f"{name}-{case}")
    for name, like in (("plan", synthetic(4).plan), ("dt", np.full(4, 0.5)))
    + (("history", synthetic(4).history), ("future", synthetic(4).future))
    for case, value in helpers.not_real(like).items()
    if case != "list_with_none" and case != "ragged_list"  # a dataset holds arrays
]


@pytest.mark.parametrize("name,case,value", _NOT_REAL_COLUMNS)
def test_not_real_columns_raise_naming_the_column(name, case, value):
    bad = synthetic(4)._replace(**{name: value})
    with pytest.raises(ValueError, match=rf"^column '{name}': must be a real numeric array"):
        dataset.check_dataset(bad)


@pytest.mark.parametrize("name,case,value", _NOT_REAL_COLUMNS)
def test_npz_reader_names_the_file_and_column(tmp_path, name, case, value):
    good = synthetic(4)
    cols = {n: getattr(good, n) for n in dataset.PLAN_COLUMNS if getattr(good, n) is not None}
    cols[name] = value
    path = tmp_path / "bad.npz"
    np.savez(path, **cols)  # an object column is pickled; the reader refuses to unpickle it
    for read in (io.read, io.PlanSource):
        with pytest.raises(ValueError, match=rf"^{path}: column '{name}': "):
            read(path)


def test_ragged_plan_rows_must_be_real_numbers():
    plan = np.empty(3, dtype=object)
    plan[0], plan[1], plan[2] = np.ones((6, 3)), None, np.array([[1.0, "x", 2.0]] * 6)
    bad = dataset.PlanDataset(plan=plan, dt=np.full(3, 0.5))
    with pytest.raises(ValueError, match="^column 'plan': row 2: must be a real numeric array"):
        dataset.check_dataset(bad)


@pytest.mark.parametrize("fixed", [True, False])
def test_parquet_reader_names_a_string_column(tmp_path, fixed):
    typ = pa.list_(pa.list_(pa.string(), 3), 6) if fixed else pa.list_(pa.list_(pa.string()))
    table = pa.table({"plan": pa.array([[["a", "b", "c"]] * 6] * 2, typ), "dt": [0.5, 0.5]})
    pq.write_table(table, tmp_path / "s.parquet")
    with pytest.raises(ValueError, match="column 'plan': values must be floating point"):
        io.read(tmp_path / "s.parquet")


@pytest.mark.parametrize(
    "key,value",
    [
        ("t", np.arange(5).astype(str)),
        ("ego_pose", np.zeros((5, 3), complex)),
        ("ego_pose", np.array([[None, 0.0, 0.0]] * 5)),
        ("ego_valid", np.array(["yes"] * 5)),
    ],
)
def test_log_reader_names_the_key(tmp_path, key, value):
    cols = {"t": np.arange(5) * 0.1, "ego_pose": np.zeros((5, 3)), key: value}
    np.savez(tmp_path / "log.npz", **cols)
    with pytest.raises(ValueError, match=rf"log.npz: key '{key}'"):
        io.load_log(tmp_path / "log.npz")


def test_npz_datasets_need_no_pyarrow(ds, tmp_path, monkeypatch):
    def no_pyarrow():
        raise ImportError("Parquet needs pyarrow")

    monkeypatch.setattr(io, "_pa", no_pyarrow)
    io.write(tmp_path / "x.npz", ds)
    _equal(io.read(tmp_path / "x.npz"), ds)


# --------------------------------------------------------------------------------------------
# filesystem URIs (fsspec) and the output lock


@pytest.fixture
def memory():
    """fsspec's in-memory store (a store with no rename and no OS locks, like a remote one):
    (the filesystem, a root URI of this test's own), emptied afterwards."""
    fsspec = pytest.importorskip("fsspec")
    fs = fsspec.filesystem("memory")
    root = f"/eco-jax-io-{os.getpid()}"
    yield fs, f"memory://{root}"
    if fs.exists(root):
        fs.rm(root, recursive=True)


@pytest.mark.parametrize("kind", ["npz", "parquet", "dir"])
def test_round_trip_through_uris(ds, tmp_path, memory, kind):
    """A memory:// and a file:// URI hold the bytes a local path holds, and read back the same;
    PlanSource reads the same row ranges and gives the same fingerprint (resume checks it)."""
    fs, root = memory
    name = {"npz": "d.npz", "parquet": "d.parquet", "dir": "d"}[kind]
    local = io.write(tmp_path / name, ds, rows_per_file=37, row_group_size=11)
    uris = io.write(f"{root}/{name}", ds, rows_per_file=37, row_group_size=11)
    (tmp_path / "u").mkdir()
    files = io.write(f"file://{tmp_path}/u/{name}", ds, rows_per_file=37, row_group_size=11)
    assert uris == [f"{root}/{p.relative_to(tmp_path)}" for p in local]
    for p, u, f in zip(local, uris, files):
        if kind != "npz":  # npz files carry their write time
            assert fs.cat_file(u.removeprefix("memory://")) == p.read_bytes()
            assert f.startswith("file://") and Path(f[7:]).read_bytes() == p.read_bytes()
    for where in (f"{root}/{name}", f"file://{tmp_path}/u/{name}"):
        _equal(io.read(where), ds)
        src, here = io.PlanSource(where), io.PlanSource(tmp_path / name)
        assert src.fingerprint() == here.fingerprint() and src.num_rows == here.num_rows
        assert src.read_rows(30, 80).equals(here.read_rows(30, 80))
    assert not [p for p in fs.find(root) if "/." in p]  # no temporary object left


def test_uri_errors_name_the_uri_and_the_extra(memory):
    fs, root = memory
    with pytest.raises(ValueError, match=r"^nosuch://x/y: Protocol not known"):
        io.read("nosuch://x/y")
    with pytest.raises(ValueError, match=rf"^{root}/none.parquet: no such file"):
        io.PlanSource(f"{root}/none.parquet")
    try:
        import s3fs  # noqa: F401
    except ImportError:
        with pytest.raises(ValueError, match=r"needs 'eco-jax\[s3\]'"):
            io.PlanSource("s3://bucket/plans")
    assert io.location(tmp := "plans/x.parquet").fs is None and str(io.location(tmp)) == tmp


def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    return int(proc.stdout)


def test_lease_on_a_store_without_os_locks(memory):
    """memory:// gets a lease object: a live holder (this process) is refused by name and its
    lease kept; a dead process's lease on this host is taken over; another host's is refused
    with the way out; the lease is deleted when its run ends."""
    import socket

    fs, root = memory
    lock = f"{root.removeprefix('memory://')}/out/.lock"
    with io.lock_output(f"{root}/out"):
        held = json.loads(fs.cat_file(lock))
        assert (held["host"], held["pid"]) == (socket.gethostname(), os.getpid())
        with pytest.raises(io.OutputLocked, match=rf"out is locked by pid {os.getpid()} on host"):
            with io.lock_output(f"{root}/out"):
                pass
        assert json.loads(fs.cat_file(lock)) == held  # the refused run left it alone
        with io.lock_output(f"{root}/out", (0, 2)):  # a shard's lock is its own
            assert fs.exists(f"{root.removeprefix('memory://')}/out/.lock-shard-0-of-2")
    assert not fs.exists(lock)
    stale = {"host": socket.gethostname(), "pid": _dead_pid(), "token": "old"}
    fs.pipe_file(lock, json.dumps(stale).encode())
    with io.lock_output(f"{root}/out"):
        assert json.loads(fs.cat_file(lock))["pid"] == os.getpid()  # taken over
    fs.pipe_file(lock, json.dumps(stale | {"host": "elsewhere"}).encode())
    with pytest.raises(io.OutputLocked, match="on host elsewhere.*delete the lock"):
        with io.lock_output(f"{root}/out"):
            pass


def test_open_output_cleans_only_its_own_parts_temporaries(tmp_path):
    m = {"chunk_size": 4, "input_fingerprint": "abc", "shards": 2}
    io.open_output(tmp_path / "o", m)
    for i in (0, 3):
        (tmp_path / "o" / f".part-{i:05d}.parquet.tmp-host-99").write_bytes(b"half")
    io.open_output(tmp_path / "o", m, parts=range(0, 2))
    assert [p.name for p in (tmp_path / "o").glob(".part-*")] == [".part-00003.parquet.tmp-host-99"]
    with pytest.raises(ValueError, match=r"\(differs in \['shards'\]\); shards: 2 there, 3 here"):
        io.open_output(tmp_path / "o", {**m, "shards": 3})
