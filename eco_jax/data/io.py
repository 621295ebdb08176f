"""The only module that touches files: driving logs, the bundled sample, plan datasets.

Logs. A log file is one ``.npz`` per scene (schema in ``data/sample/ATTRIBUTION.md`` and the
shared ``SOURCES.md``): ``t`` (T,), ``ego_pose`` (T, 3), ``ego_valid`` (T,), optionally
``agent_pose`` (A, T, 3), ``agent_valid`` (A, T), ``agent_size`` (A, 2), ``keyframe`` (T,),
``meta`` (JSON).

Plan datasets (``docs/dataset_format.md``; rows as in ``data.dataset.PlanDataset``)

    .npz       one file, one array per column (``ids/<name>`` for free-form ids), small sets
    .parquet   one file, or a directory of ``*.parquet`` files read in name order; array columns
               are (nested) fixed-size lists, e.g. plan = fixed_size_list<fixed_size_list<
               double, D>, N>; a variable-size ``plan`` list is read as a ragged column
    refine output: a directory of ``part-%05d.parquet`` files, one per input chunk of C rows,
               each written to a temporary name and renamed atomically, plus ``_manifest.json``
               and ``_summary.json``; hidden ``.lock*`` files hold the runs' locks
Row r of chunk c is input row c C + r; nothing is reordered or dropped.

Where files live (``Location``): a local path (os and pathlib: a temporary file is fsynced and
renamed into place), or a URI through fsspec (``file://``, ``memory://``, ``s3://`` with s3fs,
``gs://`` with gcsfs): a temporary object is written beside the final name, then moved onto it
(``fs.mv``: a rename on a local disk; a server-side copy and a delete on an object store, whose
objects appear whole or not at all).
"""

import contextlib
import datetime
import hashlib
import json
import os
import re
import shutil
import socket
import sys
import tempfile
import uuid
from collections.abc import Callable, Iterator
from importlib import resources
from io import BytesIO
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from .._types import check_real
from .dataset import FORMAT, OUTPUT_COLUMNS, PLAN_COLUMNS, PlanDataset, check_dataset, row_problems

if TYPE_CHECKING:  # for annotations only: pyarrow is imported where it is used (``_pa``)
    import pyarrow

SAMPLE_SCENES = ("scene-0061", "scene-0103", "scene-0655", "scene-0916")


class Log(NamedTuple):
    """One recorded log, world frame (numpy arrays; agents empty for ego-only logs)."""

    name: str
    times: np.ndarray  # (T,) s
    ego_pose: np.ndarray  # (T, 3) m, m, rad
    ego_valid: np.ndarray  # (T,) bool
    agent_pose: np.ndarray  # (A, T, 3)
    agent_valid: np.ndarray  # (A, T) bool
    agent_size: np.ndarray  # (A, 2) length, width, m
    meta: dict


def _npz_get(d, key: str, where: str) -> np.ndarray:
    """``d[key]`` of an open npz; an object array (``allow_pickle=False`` refuses to read it)
    is a ValueError naming `where`."""
    try:
        return d[key]
    except ValueError as e:
        raise ValueError(f"{where}: an object array, not a real numeric array ({e})") from None


def load_log(path: str | Path) -> Log:
    """Read one log ``.npz``; raise ValueError naming the missing or malformed key."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as d:
        for key in ("t", "ego_pose"):
            if key not in d.files:
                raise ValueError(f"{path}: missing key {key!r} (have {sorted(d.files)})")

        def arr(key, mask=False):
            where = f"{path}: key {key!r}"
            return check_real(_npz_get(d, key, where), where, mask=mask)

        t = np.asarray(arr("t"), float)
        ego = np.asarray(arr("ego_pose"), float)
        if t.ndim != 1 or ego.shape != (t.shape[0], 3):
            raise ValueError(
                f"{path}: 't' must be (T,) and 'ego_pose' (T, 3), got {t.shape}, {ego.shape}"
            )
        T = t.shape[0]
        valid = np.ones(T, bool)
        if "ego_valid" in d.files:
            valid = np.asarray(arr("ego_valid", True), bool)
        if "agent_pose" in d.files:
            ap = np.asarray(arr("agent_pose"), float)
            av = np.asarray(arr("agent_valid", True), bool)
            asz = np.asarray(arr("agent_size"), float)
        else:
            ap, av, asz = np.zeros((0, T, 3)), np.zeros((0, T), bool), np.zeros((0, 2))
        meta = json.loads(str(d["meta"])) if "meta" in d.files else {}
    return Log(path.stem, t, ego, valid, ap, av, asz, meta)


def sample_paths() -> list[Path]:
    """Paths of the bundled nuScenes sample logs (CC BY-NC-SA 4.0, see ATTRIBUTION.md)."""
    root = resources.files("eco_jax.data") / "sample"
    return [Path(str(root / f"nuscenes_{s}.npz")) for s in SAMPLE_SCENES]


def load_sample() -> list[Log]:
    """Load the bundled nuScenes sample logs."""
    return [load_log(p) for p in sample_paths()]


def load_logs(directory: str | Path, pattern: str = "*.npz") -> list[Log]:
    """Load every log in a directory (sorted by name)."""
    paths = sorted(Path(directory).glob(pattern))
    if not paths:
        raise ValueError(f"no log files matching {pattern!r} in {directory}")
    return [load_log(p) for p in paths]


# --------------------------------------------------------------------------------------------
# where files live: a local path, or a filesystem URI through fsspec

_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.\-]*://")
_EXTRA = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs"}  # the pip extra of a protocol
_HOST = socket.gethostname()


def _protocols(fs) -> tuple[str, ...]:
    p = fs.protocol
    return (p,) if isinstance(p, str) else tuple(p)


class Location(NamedTuple):
    """A file or directory: a local path, or a path in an fsspec filesystem named by a URI.

    Attributes:
        fs: the fsspec filesystem, or None for a local path (os and pathlib).
        path: the local path, or the path inside `fs` (its protocol stripped).
        shown: how messages name it: the path or URI as given, children joined to it.
    """

    fs: Any
    path: str
    shown: str

    def __str__(self) -> str:
        return self.shown

    @property
    def name(self) -> str:
        """The last component of the path."""
        if self.fs is None:
            return os.path.basename(self.path)
        return self.path.rstrip("/").rsplit("/", 1)[-1]

    @property
    def suffix(self) -> str:
        """The file name's extension (``.npz``, ``.parquet``, or '')."""
        return Path(self.name).suffix

    @property
    def local_path(self) -> str | None:
        """The path on this machine's disk (a local path or a ``file://`` URI), else None."""
        return self.path if self.fs is None or "file" in _protocols(self.fs) else None

    @property
    def in_process(self) -> bool:
        """True for a store only this process sees (fsspec's ``memory://``)."""
        return self.fs is not None and "memory" in _protocols(self.fs)

    def child(self, name: str) -> "Location":
        """The entry `name` of this directory."""
        if self.fs is None:
            return Location(None, os.path.join(self.path, name), os.path.join(self.shown, name))
        path, shown = self.path.rstrip("/"), self.shown.rstrip("/")
        return Location(self.fs, f"{path}/{name}", f"{shown}/{name}")

    def sibling(self, name: str) -> "Location":
        """The entry `name` of the directory holding this one."""
        if self.fs is None:
            up = os.path.dirname
            return Location(
                None, os.path.join(up(self.path), name), os.path.join(up(self.shown), name)
            )
        path, shown = self.path.rstrip("/"), self.shown.rstrip("/")
        return Location(
            self.fs, f"{path.rsplit('/', 1)[0]}/{name}", f"{shown.rsplit('/', 1)[0]}/{name}"
        )

    def exists(self) -> bool:
        """Whether a file or directory is there (an object store's listing cache is dropped)."""
        if self.fs is None:
            return os.path.exists(self.path)
        self.fs.invalidate_cache(self.path)
        return self.fs.exists(self.path)

    def is_dir(self) -> bool:
        """Whether this is a directory (an object store: a prefix with objects under it)."""
        return os.path.isdir(self.path) if self.fs is None else self.fs.isdir(self.path)

    def names(self) -> list[str]:
        """The names of a directory's entries, sorted (none if it does not exist)."""
        if self.fs is None:
            return sorted(os.listdir(self.path)) if os.path.isdir(self.path) else []
        self.fs.invalidate_cache(self.path)  # other processes write here: no stale listing
        if not self.fs.isdir(self.path):
            return []
        return sorted(p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(self.path, detail=False))

    def size(self) -> int:
        """The file's size in bytes."""
        return os.path.getsize(self.path) if self.fs is None else int(self.fs.size(self.path))

    def open(self, mode: str = "rb"):
        """The file opened in a binary `mode` ("rb", "wb" or "xb": create, fail if present)."""
        return open(self.path, mode) if self.fs is None else self.fs.open(self.path, mode)

    def mkdir(self) -> None:
        """Create the directory and its parents (an object store needs none: a no-op there)."""
        if self.fs is None:
            os.makedirs(self.path, exist_ok=True)
        else:
            self.fs.makedirs(self.path, exist_ok=True)

    def remove(self) -> None:
        """Delete the file; one already gone is no error."""
        try:
            os.unlink(self.path) if self.fs is None else self.fs.rm_file(self.path)
        except FileNotFoundError:
            pass


def location(where: "str | os.PathLike | Location") -> Location:
    """Resolve a local path or a filesystem URI (``scheme://...``) to a ``Location``.

    A ``pathlib.Path`` is always local; a string with a scheme goes through fsspec
    (``fsspec.core.url_to_fs``), so any fsspec store with its package installed works.

    Raises:
        ValueError: an unknown scheme, or a store whose package is missing (naming the extra).
    """
    if isinstance(where, Location):
        return where
    text = os.fspath(where)
    if isinstance(where, os.PathLike) or not _URI.match(text):
        return Location(None, str(Path(text)), str(Path(text)))
    scheme = text.split("://", 1)[0].lower()
    extra = f"'eco-jax[{_EXTRA[scheme]}]'" if scheme in _EXTRA else "its fsspec package"
    try:
        import fsspec

        fs, path = fsspec.core.url_to_fs(text)
    except ImportError as e:
        raise ValueError(f"{text}: this store needs {extra}: pip install {extra} ({e})") from None
    except ValueError as e:
        raise ValueError(f"{text}: {e}") from None
    return Location(fs, path, text if text.rstrip("/").endswith(":") else text.rstrip("/"))


def _user_path(loc: Location) -> "Path | str":
    """What a function hands back for `loc`: a Path for a local path, else the URI."""
    return Path(loc.path) if loc.fs is None else loc.shown


def _temporary(loc: Location) -> Location:
    """The hidden name `loc` is written under before it is published."""
    return loc.sibling(f".{loc.name}.tmp-{_HOST}-{os.getpid()}")


def _publish(tmp: Location, final: Location) -> None:
    """Give the written file `tmp` its final name: fsync and rename on a disk (atomic), a move
    on a store (``fs.mv``: a copy and a delete on S3 / GCS, where an object appears whole)."""
    if tmp.local_path is not None:
        with open(tmp.local_path, "rb") as f:
            os.fsync(f.fileno())
    if final.fs is None:
        os.replace(tmp.path, final.path)
    else:
        final.fs.mv(tmp.path, final.path)


def _write_atomic(loc: Location, write: Callable) -> None:
    """Write `loc` with ``write(binary_file)`` under a temporary name, then publish it."""
    tmp = _temporary(loc)
    try:
        with tmp.open("wb") as f:
            write(f)
    except BaseException:
        tmp.remove()
        raise
    _publish(tmp, loc)


def _write_json(loc: Location, record: dict) -> None:
    text = json.dumps(record, sort_keys=True, indent=1).encode()
    _write_atomic(loc, lambda f: f.write(text))


def _read_json(loc: Location) -> dict | None:
    """The JSON object in `loc`, None where there is none, {} where it is not JSON (torn)."""
    try:
        with loc.open("rb") as f:
            return json.loads(f.read())
    except FileNotFoundError:
        return None
    except ValueError:
        return {}


# --------------------------------------------------------------------------------------------
# plan datasets

_FORMAT_KEY = b"eco_format"
MANIFEST = "_manifest.json"
SUMMARY = "_summary.json"


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:  # pragma: no cover - pyarrow is a core dependency
        raise ImportError(
            f"Parquet needs pyarrow, a dependency of eco-jax: pip install 'pyarrow>=14' ({e})"
        ) from None
    return pa, pq


def _fixed_array(values: np.ndarray, null_rows: np.ndarray | None = None):
    """(B, *tail) numpy array -> nested fixed-size-list Arrow array (B entries)."""
    pa, _ = _pa()
    arr = pa.array(np.ascontiguousarray(values).reshape(-1))
    for i, size in enumerate(reversed(values.shape[1:])):
        mask = None
        if null_rows is not None and i == values.ndim - 2 and null_rows.any():
            mask = pa.array(null_rows)
        arr = pa.FixedSizeListArray.from_arrays(arr, size, mask=mask)
    return arr


def _column(table, name):
    col = table.column(name)
    return col.combine_chunks() if col.num_chunks != 1 else col.chunk(0)


def _leaf_numpy(arr, name: str, kind: str) -> np.ndarray:
    pa, _ = _pa()
    import pyarrow.compute as pc

    t = arr.type
    if kind == "float":
        if not (pa.types.is_floating(t) or pa.types.is_integer(t)):
            raise ValueError(f"column {name!r}: values must be floating point, got type {t}")
        out = arr.to_numpy(zero_copy_only=False)
        return out if pa.types.is_floating(t) else out.astype(float)
    if kind == "bool":
        if not pa.types.is_boolean(t):
            raise ValueError(f"column {name!r}: values must be bool, got type {t}")
        return pc.fill_null(arr, False).to_numpy(zero_copy_only=False).astype(bool)
    if not pa.types.is_integer(t):
        raise ValueError(f"column {name!r}: values must be integers, got type {t}")
    if arr.null_count:
        row = int(np.flatnonzero(arr.is_null().to_numpy(zero_copy_only=False))[0])
        raise ValueError(f"column {name!r}: row {row}: null value")
    return arr.to_numpy(zero_copy_only=False).astype(np.int64)


def _fixed_numpy(arr, name: str, dims: int, kind: str, tail: tuple = ()) -> np.ndarray:
    """A `dims`-deep fixed-size-list column -> (B, *sizes) array; null slots become NaN/False."""
    pa, _ = _pa()
    if dims == 0:
        return _leaf_numpy(arr, name, kind)
    if not pa.types.is_fixed_size_list(arr.type):
        raise ValueError(
            f"column {name!r}: must be a {dims}-deep fixed-size list, got type {arr.type}"
        )
    size = arr.type.list_size
    if tail and tail[0] is not None and size != tail[0]:
        raise ValueError(f"column {name!r}: inner size must be {tail[0]}, got {size}")
    child = arr.values.slice(arr.offset * size, len(arr) * size)
    out = _fixed_numpy(child, name, dims - 1, kind, tail[1:])
    out = out.reshape((len(arr), size) + out.shape[1:])
    if arr.null_count:
        nulls = arr.is_null().to_numpy(zero_copy_only=False)
        out = out.copy()
        out[nulls] = False if kind == "bool" else np.nan
    return out


def _ragged_plan(arr, name: str) -> np.ndarray:
    """A variable-size plan list -> (B,) object array of (n_r, D) float arrays."""
    rows = np.empty(len(arr), dtype=object)
    for i, r in enumerate(arr.to_pylist()):
        if r is None:
            rows[i] = np.full((0, 0), np.nan)
            continue
        try:
            rows[i] = np.array([[np.nan if v is None else v for v in w] for w in r], float)
        except (TypeError, ValueError):  # waypoints of unequal width
            rows[i] = np.full((0, 0), np.nan)
        if rows[i].ndim != 2:
            rows[i] = np.full((0, 0), np.nan)
    return rows


def table_to_dataset(table: "pyarrow.Table", *, default_dt: float | None = None) -> PlanDataset:
    """Convert an Arrow table of the plan format to a PlanDataset (schema checked).

    Args:
        table: the Arrow table.
        default_dt: seconds, the dt of every row when the table has no ``dt`` column.

    Raises:
        ValueError: naming the column (and row, where one is at fault) and the reason.
    """
    pa, _ = _pa()
    names = table.column_names
    for required in ("plan", "dt"):
        if required not in names and not (required == "dt" and default_dt is not None):
            raise ValueError(f"column {required!r}: missing (have {names})")
    plan_arr = _column(table, "plan")
    t = plan_arr.type
    if pa.types.is_fixed_size_list(t) and pa.types.is_fixed_size_list(t.value_type):
        if t.value_type.list_size not in (2, 3):
            raise ValueError(
                f"column 'plan': waypoint width must be 2 or 3, got {t.value_type.list_size}"
            )
        plan = _fixed_numpy(plan_arr, "plan", 2, "float")
    elif pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        if not (
            pa.types.is_list(t.value_type)
            or pa.types.is_large_list(t.value_type)
            or pa.types.is_fixed_size_list(t.value_type)
        ):
            raise ValueError(f"column 'plan': must be a list of waypoint lists, got type {t}")
        leaf = t.value_type.value_type
        if not (pa.types.is_floating(leaf) or pa.types.is_integer(leaf) or pa.types.is_null(leaf)):
            raise ValueError(f"column 'plan': values must be floating point, got type {leaf}")
        plan = _ragged_plan(plan_arr, "plan")
    else:
        raise ValueError(f"column 'plan': must be a list of waypoint lists, got type {t}")
    if "dt" in names:
        dt = _leaf_numpy(_column(table, "dt"), "dt", "float").astype(float)
    else:
        dt = np.full(table.num_rows, float(default_dt))
    cols = {"plan": plan, "dt": dt}
    if "history" in names:
        cols["history"] = _fixed_numpy(_column(table, "history"), "history", 2, "float", (None, 3))
    if "history_mask" in names:
        if "history" not in names:
            raise ValueError("column 'history_mask': given without 'history'")
        k = cols["history"].shape[1]
        cols["history_mask"] = _fixed_numpy(
            _column(table, "history_mask"), "history_mask", 1, "bool", (k,)
        )
    if "future" in names:
        cols["future"] = _fixed_numpy(_column(table, "future"), "future", 2, "float", (None, 3))
    for name in ("sample", "state_id"):
        if name in names:
            cols[name] = _leaf_numpy(_column(table, name), name, "int")
    ids = {}
    for name in names:
        if name in PLAN_COLUMNS or name in OUTPUT_COLUMNS:
            continue
        arr = _column(table, name)
        if pa.types.is_nested(arr.type):
            continue  # passed through by refine, not part of the in-memory ids
        ids[name] = arr.to_numpy(zero_copy_only=False)
    return check_dataset(PlanDataset(**cols, ids=ids))


def dataset_to_table(ds: PlanDataset):
    """Convert a PlanDataset to an Arrow table of the plan format (columns in schema order)."""
    pa, _ = _pa()
    ds = check_dataset(ds)
    arrays, names = [], []
    if ds.plan.dtype == object:
        width = max((np.shape(p)[1] for p in ds.plan if np.ndim(p) == 2), default=3)
        typ = pa.list_(pa.list_(pa.float64(), width))
        arrays.append(pa.array([np.asarray(p).tolist() for p in ds.plan], type=typ))
    else:
        arrays.append(_fixed_array(ds.plan))
    arrays.append(pa.array(np.asarray(ds.dt, float)))
    names += ["plan", "dt"]
    for name in ("history", "history_mask", "future"):
        a = getattr(ds, name)
        if a is not None:
            arrays.append(_fixed_array(a))
            names.append(name)
    for name in ("sample", "state_id"):
        a = getattr(ds, name)
        if a is not None:
            arrays.append(pa.array(np.asarray(a, np.int64)))
            names.append(name)
    for name, a in ds.ids.items():
        arrays.append(pa.array(a))
        names.append(name)
    schema_meta = {_FORMAT_KEY: FORMAT.encode()}
    return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(schema_meta)


def _check_rows(ds: PlanDataset, where) -> None:
    reasons = row_problems(ds)
    bad = np.flatnonzero(reasons != "")
    if bad.size:
        r = int(bad[0])
        column, _, why = reasons[r].partition(": ")
        raise ValueError(
            f"{where}: row {r}, column {column!r}: {why} ({bad.size} bad rows in all; "
            f"pass check_rows=False to read them and let refine flag them)"
        )


def _parquet_files(loc: Location) -> list[Location]:
    if loc.is_dir():
        files = [loc.child(n) for n in loc.names() if n.endswith(".parquet") and n[0] != "."]
        if not files:
            raise ValueError(f"{loc}: no .parquet files in the directory")
        return files
    return [loc]


def _parquet_call(loc: Location, call: Callable):
    """``call(source)`` with `source` a path pyarrow opens itself (a local file) or an open
    fsspec file, closed when the call returns."""
    if loc.fs is None:
        return call(loc.path)
    with loc.open("rb") as f:
        return call(f)


def read_table(path: "str | Path | Location"):
    """Read a plan file or directory (.npz, .parquet, directory of .parquet) as one Arrow table.

    `path` is a local path or a filesystem URI (``location``).
    """
    pa, pq = _pa()
    loc = location(path)
    if not loc.exists():
        raise ValueError(f"{loc}: no such file or directory")
    if loc.suffix == ".npz":
        return dataset_to_table(_read_npz(loc))
    tables = [_parquet_call(f, pq.read_table) for f in _parquet_files(loc)]
    try:
        return pa.concat_tables(tables)
    except pa.ArrowInvalid as e:
        raise ValueError(f"{loc}: files have different schemas: {e}") from e


def read(path: "str | Path | Location", *, check_rows: bool = True) -> PlanDataset:
    """Read a plan dataset (.npz, .parquet file, or a directory of .parquet files).

    Args:
        path: the file or directory: a local path or a filesystem URI (``location``).
        check_rows: raise on the first bad row (NaN, wrong N, bad dt); False reads bad rows
            as they are (``eco-jax refine`` flags and passes them through).

    Returns:
        The dataset, rows in file order (files by name, then row groups, then rows).

    Raises:
        ValueError: naming the file, the column, the row where one is at fault, and the reason.
    """
    loc = location(path)
    if loc.suffix == ".npz":
        ds = _read_npz(loc)
    else:
        try:
            ds = table_to_dataset(read_table(loc))
        except ValueError as e:
            if str(e).startswith(str(loc)):
                raise
            raise ValueError(f"{loc}: {e}") from None
    if check_rows:
        _check_rows(ds, loc)
    return ds


def _read_npz(loc: Location) -> PlanDataset:
    with contextlib.ExitStack() as stack:
        source = loc.path if loc.fs is None else stack.enter_context(loc.open("rb"))
        d = stack.enter_context(np.load(source, allow_pickle=False))
        files = set(d.files)
        for required in ("plan", "dt"):
            if required not in files:
                raise ValueError(f"{loc}: column {required!r}: missing (have {sorted(files)})")
        get = lambda name: np.asarray(_npz_get(d, name, f"{loc}: column {name!r}"))  # noqa: E731
        cols = {name: get(name) for name in PLAN_COLUMNS if name in files}
        ids = {f[4:]: get(f) for f in sorted(files) if f.startswith("ids/")}
    try:
        return check_dataset(PlanDataset(**cols, ids=ids))
    except ValueError as e:
        raise ValueError(f"{loc}: {e}") from None


def write(
    path: "str | Path | Location",
    ds: PlanDataset,
    *,
    rows_per_file: int | None = None,
    row_group_size: int | None = None,
) -> list:
    """Write a plan dataset; the container follows the path.

    Args:
        path: ``x.npz`` (one npz), ``x.parquet`` (one Parquet file), or a directory (Parquet
            files ``part-%05d.parquet`` of `rows_per_file` rows each, default all in one); a
            local path or a filesystem URI (``location``).
        ds: the dataset (shapes checked; bad rows are written as they are).
        rows_per_file: rows per Parquet file in a directory.
        row_group_size: rows per Parquet row group (default: pyarrow's).

    Returns:
        The files written, in row order (Paths, or URIs for a URI). Each is written to a
        temporary name and renamed.

    Raises:
        ValueError: naming the column whose shape or kind is wrong.
    """
    loc = location(path)
    ds = check_dataset(ds)
    if loc.suffix == ".npz":  # numpy only: no pyarrow on this path
        cols = {n: getattr(ds, n) for n in PLAN_COLUMNS if getattr(ds, n) is not None}
        if ds.plan.dtype == object:
            raise ValueError("column 'plan': a ragged plan column needs Parquet, not .npz")
        cols.update({f"ids/{n}": np.asarray(a) for n, a in ds.ids.items()})
        cols["eco_format"] = np.asarray(FORMAT)
        buf = BytesIO()  # zip needs a seekable file; a store's is not
        np.savez(buf, **cols)
        _write_atomic(loc, lambda f: f.write(buf.getvalue()))
        return [_user_path(loc)]
    table = dataset_to_table(ds)
    if loc.suffix == ".parquet":
        _write_parquet(loc, table, row_group_size)
        return [_user_path(loc)]
    loc.mkdir()
    step = rows_per_file or max(table.num_rows, 1)
    out = []
    for i, start in enumerate(range(0, max(table.num_rows, 1), step)):
        p = loc.child(f"part-{i:05d}.parquet")
        _write_parquet(p, table.slice(start, step), row_group_size)
        out.append(_user_path(p))
    return out


def _write_parquet(loc: Location, table, row_group_size: int | None = None) -> None:
    _, pq = _pa()
    _write_atomic(loc, lambda f: pq.write_table(table, f, row_group_size=row_group_size))


class PlanSource:
    """A plan dataset opened for reading row ranges without loading it whole.

    Parquet row counts come from the file footers; a row range reads only the row groups it
    overlaps. An .npz source is small by definition and is held in memory. The dataset is a
    local path or a filesystem URI (``location``).
    """

    def __init__(self, path: "str | Path | Location"):
        _, pq = _pa()
        loc = location(path)
        self.path = _user_path(loc)
        if not loc.exists():
            raise ValueError(f"{loc}: no such file or directory")
        self._table = None
        self._groups = []  # (file, group index, first row, rows)
        if loc.suffix == ".npz":
            self._table = dataset_to_table(_read_npz(loc))
            self.num_rows = self._table.num_rows
            self._files = [loc]
        else:
            self._files = _parquet_files(loc)
            start = 0
            for f in self._files:
                md = _parquet_call(f, lambda s: pq.ParquetFile(s).metadata)
                for g in range(md.num_row_groups):
                    rows = md.row_group(g).num_rows
                    self._groups.append((f, g, start, rows))
                    start += rows
            self.num_rows = start
        self._cache = (None, None)

    def _empty(self):
        _, pq = _pa()
        if self._table is not None:
            return self._table.slice(0, 0)
        return _parquet_call(self._files[0], pq.read_schema).remove_metadata().empty_table()

    def fingerprint(self) -> str:
        """A digest of the source's file names, sizes and row count (resume checks it)."""
        h = hashlib.sha256(str(self.num_rows).encode())
        for f in self._files:
            h.update(f"{f.name}:{f.size()}".encode())
        return h.hexdigest()[:16]

    def _group(self, f, g):
        _, pq = _pa()
        if self._cache[0] != (f, g):
            table = _parquet_call(f, lambda s: pq.ParquetFile(s).read_row_group(g))
            self._cache = ((f, g), table)
        return self._cache[1]

    def read_rows(self, start: int, stop: int):
        """Rows [start, stop) as one Arrow table, in order."""
        pa, _ = _pa()
        if self._table is not None:
            return self._table.slice(start, stop - start)
        if stop <= start:
            return self._empty()
        parts = []
        for f, g, first, rows in self._groups:
            lo, hi = max(start, first), min(stop, first + rows)
            if lo < hi:
                parts.append(self._group(f, g).slice(lo - first, hi - lo))
        if not parts:
            raise ValueError(f"{self.path}: rows [{start}, {stop}) out of range")
        tables = [p.replace_schema_metadata(None) for p in parts]
        return pa.concat_tables(tables).combine_chunks()


def output_columns(
    table: "pyarrow.Table", columns: dict[str, np.ndarray], plan_nulls: np.ndarray | None = None
):
    """Append refine's output columns to a chunk of input rows (input columns untouched).

    Args:
        table: the input chunk (Arrow table), its columns passed through as they are.
        columns: ``OUTPUT_COLUMNS`` as numpy arrays of the chunk's length; ``refined_plan`` is
            (B, N, D) float or, for a ragged input plan column, a (B,) object array.
        plan_nulls: (B,) True where the input plan was null (the refined plan stays null).

    Returns:
        The table with the output columns appended.
    """
    pa, _ = _pa()
    for name in OUTPUT_COLUMNS:
        if name in table.column_names:
            raise ValueError(f"column {name!r}: the input already has refine's output column")
    for name in columns:
        if name not in OUTPUT_COLUMNS:
            raise ValueError(f"column {name!r}: not an output column")
    out = table
    for name in OUTPUT_COLUMNS:
        a = columns[name]
        if name == "refined_plan":
            if a.dtype == object:
                typ = _column(table, "plan").type
                nulls = np.zeros(len(a), bool) if plan_nulls is None else plan_nulls
                values = [None if z else np.asarray(p).tolist() for p, z in zip(a, nulls)]
                arr = pa.array(values, typ)
            else:
                arr = _fixed_array(a, plan_nulls)
        else:
            arr = pa.array(a)
        out = out.append_column(name, arr)
    return out


def part_path(out_dir, index: int) -> "Path | str":
    """The file of output part `index` (a Path, or a URI for a URI `out_dir`)."""
    return _user_path(_part(location(out_dir), index))


def _part(out: Location, index: int) -> Location:
    return out.child(f"part-{index:05d}.parquet")


_PART = re.compile(r"^part-(\d+)\.parquet$")
_PART_TMP = re.compile(r"^\.part-(\d+)\.parquet\.tmp-")


def part_indices(out_dir) -> set[int]:
    """The indices of the complete parts in a refine output directory (every ``part-*.parquet``
    there is complete: it got its name only once fully written)."""
    return {int(m[1]) for n in location(out_dir).names() if (m := _PART.match(n))}


def read_manifest(out_dir) -> dict | None:
    """The ``_manifest.json`` of a refine output directory, or None where it has none."""
    return _read_json(location(out_dir).child(MANIFEST))


def write_manifest(out_dir, manifest: dict) -> None:
    """Write (or replace) the manifest of a refine output directory, atomically."""
    _write_json(location(out_dir).child(MANIFEST), manifest)


def _differences(old: dict, new: dict) -> list[str]:
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def _brief(value) -> str:
    text = "absent" if value is None else json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."


def open_output(out_dir, manifest: dict, *, parts=None) -> set[int]:
    """Prepare a refine output directory; return the indices of its complete parts.

    A fresh directory gets `manifest` (written atomically). An existing one must hold the same
    manifest (same input and options), else ValueError naming the keys that differ and their
    values. Leftover temporary files of the parts `parts` (a killed run's) are removed, and
    every ``part-*.parquet`` present is complete (it was renamed into place only after it was
    fully written). The caller holds the lock (``lock_output``) that makes those parts its own.

    Args:
        out_dir: the directory (a local path or a URI; created if missing).
        manifest: the run's input fingerprint and options (JSON values).
        parts: the part indices this run writes, whose leftover temporary files it removes
            (None: every part's).
    """
    out = location(out_dir)
    out.mkdir()
    manifest = json.loads(json.dumps(manifest, sort_keys=True))
    old = read_manifest(out)
    if old is not None and old != manifest:
        diff = _differences(old, manifest)
        values = "; ".join(f"{k}: {_brief(old.get(k))} there, {_brief(manifest.get(k))} here"
                           for k in diff)  # fmt: skip
        raise ValueError(
            f"{out}: holds the output of a different run (differs in {diff}); {values}; "
            "use a new output directory or the same command"
        )
    if old is None:
        if part_indices(out):
            raise ValueError(f"{out}: has part files but no {MANIFEST}; refusing to mix")
        write_manifest(out, manifest)
    mine = None if parts is None else set(parts)
    for name in out.names():
        m = _PART_TMP.match(name)
        if m and (mine is None or int(m[1]) in mine):
            out.child(name).remove()
    return part_indices(out)


def write_part(out_dir, index: int, table: "pyarrow.Table") -> "Path | str":
    """Write output part `index` to a temporary file, then rename it into place."""
    loc = _part(location(out_dir), index)
    _write_parquet(loc, table.replace_schema_metadata({_FORMAT_KEY: FORMAT.encode()}))
    return _user_path(loc)


def copy_part(from_dir, out_dir, index: int) -> None:
    """Copy output part `index` of one refine output directory into another (the same bytes,
    written under a temporary name and published as ``write_part`` does)."""
    source = _part(location(from_dir), index)

    def copy(f) -> None:
        with source.open("rb") as g:
            shutil.copyfileobj(g, f, 1 << 20)

    _write_atomic(_part(location(out_dir), index), copy)


def write_summary(out_dir, summary: dict) -> "Path | str":
    """Write the run summary JSON of a refine output directory (atomically)."""
    loc = location(out_dir).child(SUMMARY)
    _write_json(loc, summary)
    return _user_path(loc)


def read_part_columns(out_dir, index: int, names: tuple[str, ...]) -> dict:
    """Some columns of one output part, as numpy arrays (for run summaries)."""
    _, pq = _pa()
    loc = _part(location(out_dir), index)
    table = _parquet_call(loc, lambda s: pq.read_table(s, columns=list(names)))
    return {name: _column(table, name).to_numpy(zero_copy_only=False) for name in names}


# --------------------------------------------------------------------------------------------
# the lock a run holds on its output directory (or on its shard of it)


class OutputLocked(RuntimeError):
    """Another live run holds the lock on an output directory (or on that shard of it)."""


def _lock_name(shard: tuple[int, int] | None) -> tuple[str, str]:
    """(the lock file's name, how messages name what it guards)."""
    if shard is None:
        return ".lock", ""
    i, n = shard
    return f".lock-shard-{i}-of-{n}", f" (shard {i}/{n})"


@contextlib.contextmanager
def lock_output(out_dir, shard: tuple[int, int] | None = None) -> Iterator[None]:
    """Hold an exclusive lock on `out_dir`, or on one shard of it, while the block runs.

    On a local disk (a path or ``file://``) the lock is ``filelock``'s OS lock on
    ``OUT/.lock`` (``.lock-shard-I-of-N`` for a shard), which dies with its process, so a killed
    run's lock is free at once; ``<lock>.owner`` names the holder for the message. On a store
    with no OS locks (``memory://``, ``s3://``, ``gs://``) the lock is a lease object at the same
    name holding the owner's host, pid and a token, created exclusively (open mode "xb", where
    the store supports it) and deleted at the end; a lease of a process that is no longer
    running on this host is taken over, one from another host is refused until it is deleted.

    Args:
        out_dir: the output directory (created if missing).
        shard: (i, n) to lock shard i of n only, None for the whole directory.

    Raises:
        OutputLocked: another run holds it; the message names its host, pid and start time.
    """
    loc = location(out_dir)
    loc.mkdir()
    name, what = _lock_name(shard)
    lock = loc.child(name)
    release = _os_lock(lock, what) if lock.local_path is not None else _lease(lock, what)
    try:
        yield
    finally:
        release()


def _owner() -> dict:
    return {
        "host": _HOST,
        "pid": os.getpid(),
        "since": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join(sys.argv)[:300],
    }


def _locked(lock: Location, what: str, holder: dict | None, hint: str) -> OutputLocked:
    out = lock.shown.rsplit("/", 1)[0] if lock.fs is not None else os.path.dirname(lock.shown)
    who = "another run (no owner record)"
    if holder:
        who = f"pid {holder.get('pid')} on host {holder.get('host')}, since {holder.get('since')}"
        who += f" ({holder['command']})" if holder.get("command") else ""
    return OutputLocked(f"{out}{what} is locked by {who}; lock {lock.shown}: {hint}")


def _os_lock(lock: Location, what: str) -> Callable[[], None]:
    import filelock

    owner = lock.sibling(lock.name + ".owner")
    held = filelock.FileLock(lock.local_path)
    try:
        held.acquire(timeout=0)
    except filelock.Timeout:
        hint = "wait for that run to end, or use another output directory"
        raise _locked(lock, what, _read_json(owner), hint) from None
    try:
        _write_json(owner, _owner())
    except BaseException:
        held.release()
        raise

    def release() -> None:
        owner.remove()
        held.release()

    return release


def _running_here(holder: dict) -> bool:
    """False for a holder on this host whose process has ended; True otherwise (unknown)."""
    if holder.get("host") != _HOST or not isinstance(holder.get("pid"), int):
        return True
    try:
        os.kill(holder["pid"], 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _lease(lock: Location, what: str) -> Callable[[], None]:
    import filelock

    me = _owner() | {"token": uuid.uuid4().hex}
    text = json.dumps(me, sort_keys=True, indent=1).encode()
    # the takers of one lease on this host go one at a time (a stale lease is only ever taken
    # over by a process on its own host, so two of them never both take it)
    key = hashlib.sha256(lock.shown.encode()).hexdigest()[:16]
    with filelock.FileLock(os.path.join(tempfile.gettempdir(), f"eco-jax-lease-{key}.lock")):
        holder = _read_json(lock)
        if holder is not None and _running_here(holder):
            hint = (
                "wait for that run to end, or use another output directory; if that run is "
                "gone (its host is down), delete the lock"
            )
            raise _locked(lock, what, holder, hint)
        if holder is not None:
            lock.remove()  # its process has ended on this host: taken over
        try:
            with lock.open("xb") as f:
                f.write(text)
        except FileExistsError:
            raise _locked(lock, what, _read_json(lock), "it was taken just now") from None
        except (ValueError, NotImplementedError):  # no exclusive create on this store
            with lock.open("wb") as f:
                f.write(text)
        holder = _read_json(lock)
        if holder is None or holder.get("token") != me["token"]:
            raise _locked(lock, what, holder, "it was taken just now")

    def release() -> None:
        now = _read_json(lock)
        if now is not None and now.get("token") == me["token"]:
            lock.remove()

    return release
