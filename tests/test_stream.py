"""Chunked refine (stream.py), ``eco-jax refine``: bad rows, order, resume after SIGKILL, sharding.

Every in-process refine here uses one shape (C = 16 rows, N = 6, K = 2, (x, y, theta), float64), so
the suite compiles the solver once; subprocess tests share a persistent compilation cache.
"""

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import eco_jax as eco
from eco_jax import stream
from eco_jax.data import dataset, io
from eco_jax.metrics import deficit
from eco_jax.refine import STATUS_NAMES

from . import helpers

C = 16  # chunk size of every test


def _arc_poses(t: np.ndarray, v: float, w: float) -> np.ndarray:
    """Poses at times t (s) of a constant speed v (m/s), yaw rate w (rad/s) motion through 0."""
    w = w if abs(w) > 1e-9 else 1e-9
    return np.stack([v / w * np.sin(w * t), v / w * (1 - np.cos(w * t)), w * t], axis=-1)


def _dataset(b: int, seed: int = 0) -> dataset.PlanDataset:
    """b noisy arc plans (numpy only: no emulator compile) with histories and a row_id column."""
    rng = np.random.default_rng(seed)
    t = 0.5 * np.arange(1, 7)
    v, w = rng.uniform(2, 12, b), rng.uniform(-0.4, 0.4, b)
    future = np.stack([_arc_poses(t, v[i], w[i]) for i in range(b)])
    env = np.sin(np.pi * t / 3.0)[:, None] * np.array([0.6, 0.4, 0.05])
    plan = future + env * rng.normal(size=future.shape)
    plan[:, -1] = future[:, -1]
    hist = np.stack([_arc_poses(np.array([-1.0, -0.5]), v[i], w[i]) for i in range(b)])
    mask = np.ones((b, 2), bool)
    mask[::5, 0] = False  # episode starts: the oldest pose is missing
    return dataset.PlanDataset(
        plan=plan,
        dt=np.full(b, 0.5),
        history=np.where(mask[..., None], hist, 0.0),
        history_mask=mask,
        future=future,
        ids={
            "row_id": np.arange(b, dtype=np.int64),
            "scene": np.array([f"s{i}" for i in range(b)]),
        },
    )


def _same_column(a: pa.Array, b: pa.Array) -> bool:
    """Equal values and nulls, NaN equal to NaN (Arrow's equals says NaN != NaN)."""
    a, b = a.combine_chunks(), b.combine_chunks()
    if a.type != b.type or not a.is_null().equals(b.is_null()):
        return False
    while pa.types.is_nested(a.type):
        a, b = a.flatten(), b.flatten()
    if pa.types.is_floating(a.type):
        return np.array_equal(
            a.to_numpy(zero_copy_only=False), b.to_numpy(zero_copy_only=False), equal_nan=True
        )
    return a.equals(b)


def _with_bad_rows(ds: dataset.PlanDataset) -> tuple[dataset.PlanDataset, dict]:
    plan, dt, hist, mask = ds.plan.copy(), ds.dt.copy(), ds.history.copy(), ds.history_mask.copy()
    plan[2, 3, 0] = np.nan
    plan[5, 0, 2] = np.inf
    dt[7] = 0.0
    hist[9, 1] = np.nan  # present: bad
    mask[9, 1] = True
    hist[11, 0] = np.nan  # absent: fine
    mask[11, 0] = False
    expect = {2: "plan: non-finite value", 5: "plan: non-finite value", 7: "dt:", 9: "history:"}
    return ds._replace(plan=plan, dt=dt, history=hist, history_mask=mask), expect


@pytest.mark.slow
def test_refine_rows_flags_bad_rows_and_matches_refine():
    ds, expect = _with_bad_rows(_dataset(C))
    out = stream.refine_rows(ds, stream.RefineOptions(chunk_size=C))
    assert all(len(v) == C for v in out.values())
    for r in range(C):
        if r in expect:
            assert out["status"][r] == stream.BAD_ROW
            assert out["bad_reason"][r].startswith(expect[r])
            np.testing.assert_array_equal(out["refined_plan"][r], ds.plan[r])  # passed through
            assert np.isnan(out["objective_after"][r]) and out["iterations"][r] == 0
            assert not out["converged"][r]
        else:
            assert out["bad_reason"][r] == "" and out["status"][r] in STATUS_NAMES
    # good rows: exactly what refine gives for them (bad rows swapped for clean ones)
    good = np.array([r not in expect for r in range(C)])
    clean = np.where(good[:, None, None], ds.plan, _dataset(C, seed=1).plan)
    hist = np.where(ds.history_mask[..., None], ds.history, 0.0)
    hist = np.where(good[:, None, None], hist, 0.0)
    ref = eco.refine(
        clean, hist, ds.history_mask | ~good[:, None], solver=stream.RefineOptions().config.solver
    )
    np.testing.assert_array_equal(out["refined_plan"][good], ref.plan[good])
    np.testing.assert_array_equal(out["objective_after"][good], ref.objective[good])
    np.testing.assert_array_equal(out["iterations"][good], ref.iterations[good])
    # endpoint pinned, objective not worse, deficit a fraction of N = 6 waypoints
    np.testing.assert_array_equal(out["refined_plan"][good, -1], ds.plan[good, -1])
    assert (out["objective_after"][good] <= out["objective_before"][good]).all()
    for col in ("deficit_before", "deficit_after"):
        np.testing.assert_allclose(out[col][good] * 6, np.round(out[col][good] * 6), atol=1e-12)
    d0 = deficit(ds.plan[good], hist[good], ds.history_mask[good], 0.5, "paper")
    np.testing.assert_allclose(out["deficit_before"][good], d0, atol=1e-6)


@pytest.mark.slow
def test_run_keeps_every_row_in_order(tmp_path):
    ds, expect = _with_bad_rows(_dataset(3 * C + 5))
    io.write(tmp_path / "in", ds, rows_per_file=20, row_group_size=7)
    summary = stream.run(tmp_path / "in", tmp_path / "out", stream.RefineOptions(chunk_size=C))
    assert summary.rows == ds.num_rows and summary.parts == 4 and summary.parts_resumed == 0
    assert summary.bad_rows == len(expect)
    assert sum(summary.bad_reasons.values()) == len(expect)
    assert sum(summary.status.values()) == ds.num_rows
    out = pq.read_table(tmp_path / "out")
    assert out.num_rows == ds.num_rows
    np.testing.assert_array_equal(out.column("row_id").to_numpy(), np.arange(ds.num_rows))
    inp = io.read_table(tmp_path / "in")
    for name in inp.column_names:  # input columns pass through untouched
        assert _same_column(out.column(name), inp.column(name)), name
    back = io.read(tmp_path / "out", check_rows=False)  # the output is a dataset again
    assert back.num_rows == ds.num_rows
    status = out.column("status").to_numpy(zero_copy_only=False)
    assert (status[list(expect)] == stream.BAD_ROW).all()
    assert json.loads((tmp_path / "out" / io.SUMMARY).read_text())["rows"] == ds.num_rows
    # the same command again resumes everything and changes nothing
    again = stream.run(tmp_path / "in", tmp_path / "out", stream.RefineOptions(chunk_size=C))
    assert again.parts_resumed == 4 and again.status == summary.status
    with pytest.raises(ValueError, match="different run"):
        stream.run(tmp_path / "in", tmp_path / "out", stream.RefineOptions(chunk_size=C + 1))


@pytest.mark.slow
def test_ragged_input_wrong_n_passed_through(tmp_path):
    ds = _dataset(C)
    rows = [p.tolist() for p in ds.plan]
    rows[4] = rows[4][:5]  # wrong N
    rows[6] = None  # null plan
    table = io.dataset_to_table(ds).set_column(
        0, "plan", pa.array(rows, type=pa.list_(pa.list_(pa.float64())))
    )
    pq.write_table(table, tmp_path / "in.parquet")
    summary = stream.run(
        tmp_path / "in.parquet", tmp_path / "out", stream.RefineOptions(chunk_size=C)
    )
    assert summary.bad_rows == 2
    out = pq.read_table(tmp_path / "out")
    reasons = out.column("bad_reason").to_pylist()
    assert reasons[4] == "plan: wrong N (expected 6)" and reasons[6].startswith("plan:")
    refined = out.column("refined_plan").to_pylist()
    assert refined[4] == rows[4] and refined[6] is None
    assert out.column("plan").equals(table.column("plan"))
    assert len(refined[0]) == 6 and refined[0][-1] == rows[0][-1]


def _env(cache) -> dict:
    env = dict(os.environ)
    env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    env["XLA_FLAGS"] = os.environ.get("ECO_JAX_TEST_XLA_FLAGS", "")  # the suite's, no device count
    return env


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "eco_jax.cli", "refine", *map(str, args), "--quiet"]


@pytest.mark.slow
def test_cli_resume_after_sigkill_is_identical(tmp_path):
    ds, _ = _with_bad_rows(_dataset(30 * C))
    io.write(tmp_path / "in", ds, rows_per_file=100, row_group_size=50)
    cmd = ("--chunk-size", C, "--weights", "3,8,0.05", "--limits", "hugsim")
    env = _env(tmp_path / "cache")
    full = subprocess.run(_cli(tmp_path / "in", tmp_path / "full", *cmd), env=env, timeout=300)
    assert full.returncode == 0
    parts = sorted((tmp_path / "full").glob("part-*.parquet"))
    assert len(parts) == 30
    # --workers 2: the same files, byte for byte
    two = subprocess.run(
        _cli(tmp_path / "in", tmp_path / "two", *cmd, "--workers", 2),
        env=env, timeout=300, capture_output=True, text=True,
    )  # fmt: skip
    assert two.returncode == 0, two.stderr[-2000:]
    assert "workers              2 processes, CPU pool 1 thread each" in two.stdout
    for p in parts:
        assert (tmp_path / "two" / p.name).read_bytes() == p.read_bytes(), p.name
    # kill -9 after the second part lands, then restart the same command
    proc = subprocess.Popen(_cli(tmp_path / "in", tmp_path / "cut", *cmd), env=env)
    deadline = time.monotonic() + 240
    while len(list((tmp_path / "cut").glob("part-*.parquet"))) < 2:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.002)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_at_kill = len(list((tmp_path / "cut").glob("part-*.parquet")))
    assert 2 <= done_at_kill < 30, "the run finished before it could be killed"
    res = subprocess.run(
        _cli(tmp_path / "in", tmp_path / "cut", *cmd), env=env, timeout=300, capture_output=True,
        text=True,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    resumed = int(re.search(r"resumed parts +(\d+)", res.stdout)[1])
    summary = json.loads((tmp_path / "cut" / io.SUMMARY).read_text())
    assert resumed >= done_at_kill and summary["rows"] == ds.num_rows
    assert not list((tmp_path / "cut").glob(".part-*"))
    # byte for byte the same files, the manifest and the summary (no timings) included
    for p in parts + [tmp_path / "full" / io.MANIFEST, tmp_path / "full" / io.SUMMARY]:
        assert (tmp_path / "cut" / p.name).read_bytes() == p.read_bytes(), p.name
    # a different option on the same output directory is refused, nothing is touched
    bad = subprocess.run(
        _cli(tmp_path / "in", tmp_path / "cut", "--chunk-size", C + 1),
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "different run" in bad.stderr


_SHARD_SCRIPT = textwrap.dedent(
    """
    import sys, json
    import numpy as np, jax
    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, sys.argv[1])
    from tests.test_stream import _dataset, _with_bad_rows, C
    from eco_jax import stream
    assert len(jax.devices()) == 2, jax.devices()
    ds, _ = _with_bad_rows(_dataset(C))
    opts = stream.RefineOptions(chunk_size=C)
    one = stream.refine_rows(ds, opts, devices=None)
    two = stream.refine_rows(ds, opts, devices=jax.devices())
    clean, mesh = _dataset(C), stream._mesh(jax.devices())
    put = lambda a: stream._put(jax.numpy.asarray(a), mesh)
    res = stream.refine(put(clean.plan), put(clean.history), put(clean.history_mask), dt=0.5)
    same = {k: bool(np.array_equal(one[k], two[k], equal_nan=one[k].dtype.kind == "f"))
            for k in one}
    print(json.dumps({"same": same, "devices": len(res.objective.sharding.device_set)}))
    """
)


@pytest.mark.slow
def test_sharded_over_two_host_devices_equals_one(tmp_path):
    env = _env(tmp_path / "cache")
    # not the suite's legacy emitter (helpers.SUITE_XLA_FLAGS): with XLA's default emitters,
    # which users run, one device and two agree bit for bit
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    res = subprocess.run(
        [sys.executable, "-c", _SHARD_SCRIPT, str(helpers.ROOT)],
        env=env,
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    assert report["devices"] == 2
    assert all(report["same"].values()), report["same"]


@pytest.mark.slow
def test_guard_counts_harmful_rows_in_the_summary(tmp_path):
    """--guard deficit through the stream: rows whose deficit ECO (paper objective) would raise
    come back unchanged with status "harmful", counted in _summary.json; the manifest records the
    guard, so a resume without it is a different run."""
    plans, hist, meta = helpers.arc_grid(6)
    pick = np.flatnonzero(meta[:, 0] >= 15)[:C]  # fast feasible arcs: the paper distorts many
    ds = dataset.PlanDataset(
        plan=plans[pick], dt=np.full(len(pick), 0.5), history=hist[pick],
        history_mask=np.ones(hist[pick].shape[:2], bool), future=plans[pick],
        ids={"row_id": np.arange(len(pick), dtype=np.int64)},
    )  # fmt: skip
    io.write(tmp_path / "in.npz", ds)
    options = stream.RefineOptions(eco.RefineConfig(guard="deficit"), chunk_size=C)
    summary = stream.run(tmp_path / "in.npz", tmp_path / "out", options)
    out = pq.read_table(tmp_path / "out")
    status = out.column("status").to_numpy(zero_copy_only=False)
    harmful = status == "harmful"
    assert harmful.sum() >= 3 and summary.harmful_rows == harmful.sum()
    assert json.loads((tmp_path / "out" / io.SUMMARY).read_text())["harmful_rows"] == harmful.sum()
    before = out.column("deficit_before").to_numpy()
    after = out.column("deficit_after").to_numpy()
    assert np.all(after <= before)
    col = out.column("refined_plan").to_numpy(zero_copy_only=False)
    refined = np.stack([np.stack(list(r)) for r in col])
    np.testing.assert_array_equal(refined[harmful], plans[pick][harmful])
    with pytest.raises(ValueError, match="different run"):
        stream.run(tmp_path / "in.npz", tmp_path / "out", stream.RefineOptions(chunk_size=C))


@pytest.mark.slow
def test_workers_write_the_same_parts_as_one_process(tmp_path):
    """stream.run(workers=2): two spawned one-thread workers share the parts left to do (two of
    four are there already, from a run in this process) and write them byte for byte as this
    process does; progress reports every part once."""
    ds, _ = _with_bad_rows(_dataset(3 * C + 5))
    io.write(tmp_path / "in", ds, rows_per_file=20, row_group_size=7)
    options = stream.RefineOptions(chunk_size=C)
    one = stream.run(tmp_path / "in", tmp_path / "one", options)
    (tmp_path / "two").mkdir()
    for name in (io.MANIFEST, "part-00000.parquet", "part-00002.parquet"):
        (tmp_path / "two" / name).write_bytes((tmp_path / "one" / name).read_bytes())
    seen = []
    two = stream.run(
        tmp_path / "in", tmp_path / "two", options, workers=2,
        on_part=lambda i, rows, resumed: seen.append((i, rows, resumed)),
    )  # fmt: skip
    assert sorted(seen) == [(0, C, True), (1, C, False), (2, C, True), (3, 5, False)]
    assert two.parts_resumed == 2 and two.rows == one.rows and two.status == one.status
    assert two.bad_reasons == one.bad_reasons
    parts = sorted((tmp_path / "one").glob("part-*.parquet"))
    assert len(parts) == 4
    for p in parts:
        assert (tmp_path / "two" / p.name).read_bytes() == p.read_bytes(), p.name


def test_workers_arguments_are_checked(tmp_path):
    ds = _dataset(3)
    io.write(tmp_path / "in.npz", ds)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="workers must be an integer >= 1"):
            stream.run(tmp_path / "in.npz", tmp_path / "out", workers=bad)
    with pytest.raises(ValueError, match="threads must be an integer >= 1 or None"):
        stream.run(tmp_path / "in.npz", tmp_path / "out", workers=2, worker_threads=0)
    with pytest.raises(ValueError, match="devices"):
        stream.run(tmp_path / "in.npz", tmp_path / "out", workers=2, devices=["a", "b"])
    assert not (tmp_path / "out").exists()  # nothing written


def test_an_empty_input_refines_to_an_empty_output(tmp_path):
    """Zero rows (an empty shard of a larger job, a filtered dataset): one empty part with the
    output schema and a summary of zero rows, not an error."""
    full = _dataset(3)
    cut = {f: v[:0] for f, v in full._asdict().items() if isinstance(v, np.ndarray)}
    empty = full._replace(**cut, ids={k: v[:0] for k, v in full.ids.items()})
    io.write(tmp_path / "in.parquet", empty)
    summary = stream.run(tmp_path / "in.parquet", tmp_path / "out", stream.RefineOptions())
    assert summary.rows == 0
    table = pq.read_table(tmp_path / "out")
    assert table.num_rows == 0 and "refined_plan" in table.column_names
    assert json.loads((tmp_path / "out" / "_summary.json").read_text())["rows"] == 0
