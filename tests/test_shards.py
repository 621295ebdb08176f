"""Shards of one refine (``stream.run(..., shard=(i, n))``, ``eco-jax refine --shard I/N``), their
merge (``stream.merge``, ``eco-jax merge``) and the lock a run holds on its output.

Every refine here has the shape of tests/test_stream.py (C = 16 rows, N = 6, K = 2, float64), so
the solver compiles once per process; the subprocesses load it from the suite's compilation cache.
"""

import json
import os
import select
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from eco_jax import cli, stream
from eco_jax.data import io

from .test_stream import C, _dataset, _with_bad_rows

OPTIONS = stream.RefineOptions(chunk_size=C)
PARTS = 8  # the input below: 7 C + 5 rows


def _files(d) -> dict[str, bytes]:
    """Every file of an output directory that is not hidden (the hidden ones are locks)."""
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if not p.name.startswith(".")}


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """(input directory, the output of one unsharded run): 8 parts over files of 20 rows and row
    groups of 7, so shard boundaries cut files and row groups."""
    tmp = tmp_path_factory.mktemp("shards")
    ds, _ = _with_bad_rows(_dataset(7 * C + 5))
    io.write(tmp / "in", ds, rows_per_file=20, row_group_size=7)
    summary = stream.run(tmp / "in", tmp / "ref", OPTIONS)
    assert summary.parts == PARTS and summary.complete
    return tmp / "in", tmp / "ref"


def _env() -> dict:
    env = dict(os.environ)  # the suite's compile options and its shared compilation cache
    env["XLA_FLAGS"] = os.environ.get("ECO_JAX_TEST_XLA_FLAGS", "")
    return env


def test_shard_spans_cover_every_part_once():
    for rows, c in [(0, 4), (1, 4), (37, 4), (128, 16), (5, 1)]:
        parts = max(1, -(-rows // c))
        for n in (1, 2, 3, 7, parts + 2):
            spans = [stream.shard_span(rows, c, (i, n) if n > 1 else None) for i in range(n)]
            assert [p for s in spans for p in s.parts] == list(range(parts))  # in order, once
            sizes = [len(s.parts) for s in spans]
            assert max(sizes) - min(sizes) <= 1
            assert sum(s.stop - s.start for s in spans) == rows
            assert all(s.start == min(s.parts.start * c, rows) for s in spans)
    for bad in [(3, 3), (-1, 2), (0, 0), (1.0, 2), (True, 2), "1/3", (0, 1, 2)]:
        with pytest.raises(ValueError, match="shard must be"):
            stream.check_shard(bad)
    assert stream.check_shard((0, 1)) is None and stream.check_shard([1, 3]) == (1, 3)
    assert cli.build_parser().parse_args(["refine", "a", "b", "--shard", "2/3"]).shard == (2, 3)
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["refine", "a", "b", "--shard", "3/3"])


# shard 1/3 of the 8 parts (parts 2, 3, 4) in its own process, SIGKILLed by itself when part 3,
# written to its temporary file, is about to be renamed into place
_DYING_SHARD = textwrap.dedent(
    """
    import os, signal, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from eco_jax import stream
    from eco_jax.data import io
    publish = io._publish
    def dying(tmp, final):
        if final.name == "part-00003.parquet":
            os.kill(os.getpid(), signal.SIGKILL)
        publish(tmp, final)
    io._publish = dying
    stream.run(sys.argv[1], sys.argv[2], stream.RefineOptions(chunk_size=int(sys.argv[3])),
               shard=(1, 3))
    """
)


@pytest.mark.slow
def test_three_shards_into_one_output_one_killed_equal_one_run(ref, tmp_path):
    """Shards 2/3, 1/3 (killed mid-part, in its own process), 0/3, then 1/3 again, into one OUT:
    every file equals the unsharded run's, _manifest.json and _summary.json included; no shard
    touches another's temporary files; another layout is refused while the output is partial."""
    src, ref_out = ref
    out = tmp_path / "out"
    assert not stream.run(src, out, OPTIONS, shard=(2, 3)).complete
    killed = subprocess.run(
        [sys.executable, "-c", _DYING_SHARD, str(src), str(out), str(C)],
        env=_env(), timeout=300, capture_output=True, text=True,
    )  # fmt: skip
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    leftover = [p.name for p in out.glob(".part-00003.parquet.tmp-*")]
    assert len(leftover) == 1 and io.part_indices(out) == {2, 5, 6, 7}
    assert json.loads((out / io.MANIFEST).read_text())["shards"] == 3
    for shard in [(0, 2), None]:  # another layout: refused, naming the difference
        with pytest.raises(
            ValueError, match=r"being refined as 3 shards .*differs in \['shards'\]"
        ):
            stream.run(src, out, OPTIONS, shard=shard)
    s0 = stream.run(src, out, OPTIONS, shard=(0, 3))
    assert (s0.parts, s0.rows, s0.complete) == (2, 2 * C, False)
    assert not (out / io.SUMMARY).exists() and (out / leftover[0]).exists()  # not shard 0's
    s1 = stream.run(src, out, OPTIONS, shard=(1, 3))  # resumed: part 2 kept, 3 and 4 computed
    assert (s1.parts, s1.parts_resumed, s1.complete) == (3, 1, True)
    assert not list(out.glob(".part-*"))
    assert _files(out) == _files(ref_out)
    # the same shard again, or the unsharded command, on the complete output: nothing to do
    again = stream.run(src, out, OPTIONS, shard=(1, 3))
    assert again.parts_resumed == 3 and again.complete
    assert stream.run(src, out, OPTIONS).parts_resumed == PARTS
    assert _files(out) == _files(ref_out)


@pytest.mark.slow
def test_three_shard_outputs_merged_equal_one_run(ref, tmp_path, capsys):
    """Shards 0/3, 1/3, 2/3 into three OUTs (run in the order 2, 0, 1), joined by `eco-jax merge`:
    byte for byte the unsharded output; a missing shard and a mixed layout are refused by name."""
    src, ref_out = ref
    dirs = [tmp_path / f"shard{i}" for i in range(3)]
    for i in (2, 0, 1):
        summary = stream.run(src, dirs[i], OPTIONS, shard=(i, 3))
        assert summary.parts == len(stream.shard_span(7 * C + 5, C, (i, 3)).parts)
        assert not (dirs[i] / io.SUMMARY).exists()
    with pytest.raises(ValueError, match=r"parts 2-4 of 8 are in none .*shard 1/3; run those"):
        stream.merge([dirs[0], dirs[2]], tmp_path / "m2")
    merged = tmp_path / "merged"
    assert cli.main(["merge", *map(str, dirs), "--into", str(merged), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"{7 * C + 5} rows, {PARTS} parts ({PARTS} copied, 0 already there)" in out
    assert _files(merged) == _files(ref_out)
    assert stream.merge(dirs, merged).parts_resumed == PARTS  # again: nothing to copy
    assert stream.merge(dirs[1:], dirs[0]).parts_resumed == 2  # into a shard's own output
    assert _files(dirs[0]) == _files(ref_out)
    two = tmp_path / "two"
    stream.run(src, two, OPTIONS, shard=(0, 2))
    assert cli.main(["merge", str(dirs[2]), str(two), "--into", str(tmp_path / "m3")]) == 2
    assert "differs in ['shards']" in capsys.readouterr().err
    assert not (tmp_path / "m2").exists() and not (tmp_path / "m3").exists()


def test_more_shards_than_parts_merge(ref, tmp_path):
    """More shards than parts: of two shards of a one-part input, one holds the part and comes
    out complete (the unsharded manifest), the other holds none; they merge to one run's bytes,
    in either order."""
    src, ref_out = ref
    one = tmp_path / "one_part_in"
    ds, _ = _with_bad_rows(_dataset(C - 3))  # fewer rows than a chunk: one part
    io.write(one, ds)
    whole = tmp_path / "whole"
    stream.run(one, whole, OPTIONS)
    dirs = [tmp_path / f"s{i}" for i in range(2)]
    for i in range(2):
        stream.run(one, dirs[i], OPTIONS, shard=(i, 2))
    full = [d for d in dirs if (d / io.SUMMARY).exists()]  # the shard that held the one part
    assert len(full) == 1 and [io.part_indices(d) for d in dirs if d not in full] == [set()]
    for k, order in enumerate((dirs, dirs[::-1])):
        assert stream.merge(order, tmp_path / f"merged{k}").rows == C - 3
        assert _files(tmp_path / f"merged{k}") == _files(whole)


# holds the lock on OUT (argv[1]) until killed
_HOLDER = textwrap.dedent(
    """
    import sys, time
    from eco_jax.data import io
    with io.lock_output(sys.argv[1]):
        print("held", flush=True)
        time.sleep(300)
    """
)


@pytest.mark.slow
def test_a_second_run_on_a_locked_output_exits_at_once_naming_the_holder(ref, tmp_path):
    """A process holds OUT's lock; `eco-jax refine IN OUT` in another process exits 3 at once,
    naming the holder's pid and host, and leaves the holder's files alone. Once the holder is
    killed (SIGKILL: its lock file stays), a run takes the lock over and cleans up after it."""
    src, ref_out = ref
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [sys.executable, "-c", _HOLDER, str(out)], env=_env(), stdout=subprocess.PIPE, text=True
    )
    try:
        ready, _, _ = select.select([holder.stdout], [], [], 120)
        assert ready and holder.stdout.readline().strip() == "held"
        theirs = out / f".part-00000.parquet.tmp-{socket.gethostname()}-{holder.pid}"
        theirs.write_bytes(b"half a part")  # as if the holder were writing part 0
        t0 = time.monotonic()
        second = subprocess.run(
            [sys.executable, "-m", "eco_jax.cli", "refine", str(src), str(out), "--chunk-size",
             str(C), "--quiet"],
            env=_env(), timeout=120, capture_output=True, text=True,
        )  # fmt: skip
        took = time.monotonic() - t0
        assert second.returncode == 3, second.stderr[-3000:]
        assert f"is locked by pid {holder.pid} on host {socket.gethostname()}" in second.stderr
        assert took < 60  # it did not wait for the lock
        assert theirs.read_bytes() == b"half a part" and not (out / io.MANIFEST).exists()
        with pytest.raises(io.OutputLocked, match=f"pid {holder.pid}"):  # in process too
            stream.run(src, out, OPTIONS)
    finally:
        holder.kill()
        holder.wait(timeout=60)
        holder.stdout.close()
    summary = stream.run(src, out, OPTIONS)  # the dead holder's lock is taken over
    assert summary.parts == PARTS and not theirs.exists()
    assert _files(out) == _files(ref_out)


@pytest.mark.slow
def test_shards_lock_only_their_own_share(ref, tmp_path):
    """A held shard lock refuses that shard only; the other shards of the same OUT run."""
    src, _ = ref
    out = tmp_path / "out"
    with io.lock_output(out, (1, 3)):
        with pytest.raises(io.OutputLocked, match=r"out \(shard 1/3\) is locked by pid"):
            stream.run(src, out, OPTIONS, shard=(1, 3))
        assert stream.run(src, out, OPTIONS, shard=(0, 3)).parts == 2
    assert stream.run(src, out, OPTIONS, shard=(1, 3)).parts == 3  # released


@pytest.mark.slow
def test_uris_give_the_bytes_of_a_local_run(ref, tmp_path):
    """`file://` and fsspec's `memory://` (a store with no rename and no OS locks: the path a
    remote store takes) in and out: the same bytes as a local run; shards and merge too."""
    fsspec = pytest.importorskip("fsspec")
    src, ref_out = ref
    summary = stream.run(f"file://{src}", f"file://{tmp_path}/out", OPTIONS)
    assert summary.complete and _files(tmp_path / "out") == _files(ref_out)
    mem = fsspec.filesystem("memory")
    root = f"/eco-jax-test-{os.getpid()}"
    try:
        for p in sorted(src.iterdir()):
            mem.pipe_file(f"{root}/in/{p.name}", p.read_bytes())
        uri = f"memory://{root}"
        stream.run(f"{uri}/in", f"{uri}/out", OPTIONS)
        stream.run(f"{uri}/in", f"{uri}/s0", OPTIONS, shard=(0, 2))
        stream.run(f"{uri}/in", f"{uri}/s1", OPTIONS, shard=(1, 2))
        stream.merge([f"{uri}/s0", f"{uri}/s1"], f"{uri}/merged")
        for out in ("out", "merged"):
            names = [n for n in io.location(f"{uri}/{out}").names() if n[0] != "."]
            assert {n: mem.cat_file(f"{root}/{out}/{n}") for n in names} == _files(ref_out), out
            assert not mem.exists(f"{root}/{out}/.lock")  # the lease is gone with its run
        with pytest.raises(ValueError, match="lives in this process only"):
            stream.run(f"{uri}/in", f"{uri}/w", OPTIONS, workers=2)
    finally:
        mem.rm(root, recursive=True)
