"""Where each video's precomputed features are: a folder of per-video files, or one table.

Folder (``--features-dir DIR``, searched recursively, hidden files ignored): the file of a video
is the one whose name without its last suffix is the video id (``<video_id>.npy``: CrossTask
release, generic) or ends with ``_<video_id>`` (PDPP's ``<task>_<video_id>.npy`` for CrossTask
S3D, ``<class>_<recipe_type>_<video_id>.npy`` for COIN S3D). Names say nothing about content:
the reader looks at the bytes. A video with two candidate files (e.g. in two sub-folders) is a
per-video failure naming both, unless exactly one of them is named ``<video_id>.*``.

Table (``--features-dir TABLE.parquet``, or a folder holding only Parquet files: one table):
columns ``video_id`` (string), ``second`` (integer, 0-based) and ``feature`` (a list of floats,
the same length in every row); a video's rows must cover seconds 0..L-1 exactly once.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from geoworld_cli.errors import DataError
from geoworld_cli.features_import.readers import (
    FeatureFileError,
    VideoFeatures,
    check_array,
    read_feature_file,
)

TABLE_COLUMNS = ("video_id", "second", "feature")
#: Candidate files a failure reason names (then "and N more"), so the reason stays short.
MAX_NAMED = 5


class FolderSource:
    """Per-video files under ``root``; ``files`` maps video id -> its file."""

    def __init__(self, root: Path, video_ids: Iterable[str], fmt: str):
        self.root = Path(root)
        self.fmt = fmt
        self.files, self.ambiguous = index_files(self.root, set(video_ids))

    def path_of(self, video_id: str) -> Path | None:
        return self.files.get(video_id)

    def missing_reason(self, video_id: str) -> str:
        if video_id in self.ambiguous:
            paths = self.ambiguous[video_id]
            names = ", ".join(str(p) for p in paths[:MAX_NAMED])
            more = f" and {len(paths) - MAX_NAMED:,} more" if len(paths) > MAX_NAMED else ""
            return f"several feature files for {video_id} ({len(paths):,}): {names}{more}"
        return (
            f"missing feature file: none for {video_id} under {self.root} (looked for "
            f"{video_id}.* and *_{video_id}.*)"
        )

    def read(self, video_id: str) -> VideoFeatures:
        path = self.files.get(video_id)
        if path is None:
            raise FeatureFileError(self.missing_reason(video_id))
        return read_feature_file(path, self.fmt)


def index_files(root: Path, video_ids: set[str]) -> tuple[dict[str, Path], dict[str, list[Path]]]:
    """(video id -> file, video id -> several candidate files) for the files under ``root``."""
    found: dict[str, list[Path]] = {}
    exact: dict[str, list[Path]] = {}
    for dirpath, dirs, names in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(names):
            if name.startswith("."):
                continue
            stem = name.rsplit(".", 1)[0] if "." in name else name
            vid = _match(stem, video_ids)
            if vid is None:
                continue
            path = Path(dirpath, name)
            if not _is_regular(path):  # a FIFO, a device, a link to one: never opened
                continue
            found.setdefault(vid, []).append(path)
            if stem == vid:
                exact.setdefault(vid, []).append(path)
    files: dict[str, Path] = {}
    ambiguous: dict[str, list[Path]] = {}
    for vid, paths in found.items():
        if len(paths) == 1:
            files[vid] = paths[0]
        elif len(exact.get(vid, [])) == 1:
            files[vid] = exact[vid][0]
        else:
            ambiguous[vid] = paths
    return files, ambiguous


def _is_regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return True  # a dangling link: kept, so the video's failure row names it


def _match(stem: str, video_ids: set[str]) -> str | None:
    """The video id a file stem names: the stem itself, else the longest ``_``-suffix that is a
    video id (video ids may contain ``_`` themselves)."""
    if stem in video_ids:
        return stem
    pos = stem.find("_")
    while pos != -1:
        tail = stem[pos + 1 :]
        if tail in video_ids:
            return tail
        pos = stem.find("_", pos + 1)
    return None


class TableSource:
    """One Parquet table of (video_id, second, feature) rows for all videos."""

    def __init__(self, path: Path, video_ids: Iterable[str]):
        import pyarrow.parquet as pq

        self.path = Path(path)
        try:
            schema = pq.read_schema(self.path)
            ids = pq.read_table(self.path, columns=["video_id"]).column("video_id")
        except Exception as e:  # not Parquet, or no video_id column
            raise DataError(self.path, None, f"cannot read the feature table ({e})") from None
        missing = [c for c in TABLE_COLUMNS if c not in schema.names]
        if missing:
            raise DataError(
                self.path, None, f"missing column(s) {missing}; expected {list(TABLE_COLUMNS)}"
            )
        check_table_schema(self.path, schema)
        wanted = set(video_ids)
        present = {v for v in _ids_as_strings(ids).unique().to_pylist() if v is not None}
        self.files = {v: self.path for v in present & wanted}
        self._arrays: dict[str, np.ndarray | str] | None = None

    def path_of(self, video_id: str) -> Path | None:
        return self.files.get(video_id)

    def missing_reason(self, video_id: str) -> str:
        return f"missing features: {self.path} has no rows for {video_id}"

    def read(self, video_id: str) -> VideoFeatures:
        if video_id not in self.files:
            raise FeatureFileError(self.missing_reason(video_id))
        if self._arrays is None:
            self._arrays = _load_table(self.path, set(self.files))
        got = self._arrays[video_id]
        if isinstance(got, str):
            raise FeatureFileError(f"{self.path}: video {video_id}: {got}")
        return VideoFeatures(
            check_array(got, f"{self.path}: video {video_id}"), "generic", "parquet"
        )


def check_table_schema(path: Path, schema) -> None:
    """DataError naming the column when a column of the table has a type it cannot hold."""
    import pyarrow as pa

    def kind(t) -> str:
        if pa.types.is_dictionary(t):
            t = t.value_type
        if pa.types.is_string(t) or pa.types.is_large_string(t):
            return "string"
        if pa.types.is_integer(t):
            return "integer"
        if pa.types.is_floating(t):
            return "float"
        if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
            return "list" if kind(t.value_type) in ("integer", "float") else "other"
        return "other"

    want = {
        "video_id": (("string", "integer"), "strings"),
        "second": (("integer", "float"), "integers (the 0-based second)"),
        "feature": (("list",), "a list of numbers per row"),
    }
    for column, (kinds, text) in want.items():
        typ = schema.field(column).type
        if kind(typ) not in kinds:
            raise DataError(path, f"column {column}", f"is {typ}, expected {text}")


def _ids_as_strings(ids):
    """The video_id column as strings (it may be dictionary-encoded, e.g. a pandas category, or
    integers)."""
    import pyarrow as pa

    return ids.cast(pa.string())


def _load_table(path: Path, wanted: set[str]) -> dict[str, np.ndarray | str]:
    """Video id -> (seconds, D) array, or the reason its rows are unusable."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=list(TABLE_COLUMNS))
    table = table.set_column(0, "video_id", _ids_as_strings(table.column("video_id")))
    table = table.filter(pc.is_in(table.column("video_id"), value_set=pa.array(sorted(wanted))))
    table = table.sort_by([("video_id", "ascending"), ("second", "ascending")])
    vids = np.asarray(table.column("video_id").to_pylist(), dtype=object)
    # as float64: a null second reads as NaN (refused below with the video's other faults);
    # unsafe: an integer past 2^53 rounds (it is no valid second either way) instead of raising
    seconds = table.column("second").cast(pa.float64(), safe=False).to_numpy(zero_copy_only=False)
    feats = table.column("feature").combine_chunks()
    null_rows = feats.is_null().to_numpy(zero_copy_only=False)
    if pa.types.is_fixed_size_list(feats.type):
        lengths = np.full(len(feats), feats.type.list_size)
    else:
        lengths = pc.list_value_length(feats).fill_null(0).to_numpy(zero_copy_only=False)
    lengths = np.where(null_rows, 0, lengths).astype(np.int64)
    flat = feats.flatten().to_numpy(zero_copy_only=False)
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    out: dict[str, np.ndarray | str] = {}
    bounds = np.flatnonzero(vids[1:] != vids[:-1]) + 1 if len(vids) else np.array([], int)
    for a, b in zip(np.r_[0, bounds], np.r_[bounds, len(vids)], strict=True):
        if a == b:
            continue
        vid = str(vids[a])
        secs = seconds[a:b]
        bad = int(np.count_nonzero(~np.isfinite(secs)))
        if bad:
            out[vid] = f"{bad} row(s) with a null or NaN second"
            continue
        nulls = int(np.count_nonzero(null_rows[a:b]))
        if nulls:
            out[vid] = f"{nulls} row(s) with a null feature list"
            continue
        if not np.array_equal(secs, np.arange(b - a)):
            out[vid] = f"rows cover seconds {_span(secs)}, expected each of 0..{b - a - 1} once"
            continue
        lens = lengths[a:b]
        if lens.min() != lens.max():
            out[vid] = f"feature lists of different lengths ({lens.min()}..{lens.max()})"
            continue
        out[vid] = flat[offsets[a] : offsets[b]].reshape(b - a, int(lens[0]))
    return out


def _span(secs: np.ndarray) -> str:
    uniq = np.unique(secs)
    dup = len(secs) - len(uniq)
    text = f"{secs.min():g}..{secs.max():g}"
    return text + (f" with {dup} repeated" if dup else "")


def open_source(features_dir: Path, video_ids: Iterable[str], fmt: str):
    """A FolderSource or TableSource for ``--features-dir`` (DataError if it does not exist)."""
    path = Path(features_dir)
    if not path.exists():
        raise DataError(path, None, "--features-dir does not exist")
    if path.is_file():
        return TableSource(path, video_ids)
    if not path.is_dir():
        raise DataError(
            path, None, "--features-dir is not a folder or a file (a FIFO, a device, a link to one)"
        )
    entries = [p for p in path.iterdir() if not p.name.startswith(".")]
    if entries and all(p.is_file() and p.suffix == ".parquet" for p in entries):
        if len(entries) != 1:
            raise DataError(
                path, None, f"holds {len(entries)} Parquet files; give one table as the path"
            )
        return TableSource(entries[0], video_ids)
    return FolderSource(path, video_ids, fmt)
