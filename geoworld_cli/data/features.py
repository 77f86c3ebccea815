"""The Parquet feature store written by ``geoworld extract`` and read by training and planning.

Layout of ``RUN/extract/``::

    info.json               written last: encoder, dim, observation spec, the part list (the
                            store is complete only when this file exists)
    features/part-NNNNN.parquet
                            one row per observation (see :data:`FEATURE_COLUMNS`); ``feature``
                            is ``fixed_size_list<float32>[D]``; the schema metadata key
                            ``geoworld`` holds JSON: format, work id, part index, encoder (name,
                            version, dim, config), observation spec and the part's video records
    videos.parquet          per video: status (ok / failed / skipped), reason, frames, fps, ...
    failures.parquet        the failed videos with their reason
    dataset.parquet         the resolved dataset with split labels (``data/table.py``)
    shards/I-of-N/          part files written by ``--shard I/N`` processes (linked into
                            features/ by the merge)

A part holds the observations of a fixed, consecutive group of videos; it is written atomically,
so a part file that exists and whose metadata names the current work id is complete.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from geoworld_cli.data.types import Episode, ProcedureDataset
from geoworld_cli.errors import RunError
from geoworld_cli.run.artifacts import (
    DATASET_TABLE_FILE,
    FAILURES_TABLE_FILE,
    INFO_FILE,
    VIDEOS_TABLE_FILE,
)
from geoworld_cli.run.atomic import atomic_path, atomic_write_json

FORMAT = 1
META_KEY = b"geoworld"
FEATURES_DIR = "features"
SHARDS_DIR = "shards"
PART_PREFIX = "part-"

Key = tuple[str, int, str]

#: Columns of a feature part file, in order (``feature`` last).
FEATURE_COLUMNS = (
    "video_id",
    "task_id",
    "split",
    "segment_index",
    "kind",
    "step",
    "action",
    "t_start",
    "t_end",
    "frame_indices",
    "encoder",
    "feature",
)

VIDEO_COLUMNS = (
    "video_id",
    "task_id",
    "split",
    "path",
    "status",
    "reason",
    "backend",
    "frames",
    "fps",
    "duration",
    "width",
    "height",
    "segments",
    "clips",
    "part",
)


class MissingFeatures(RunError):
    """An observation was asked for that the store does not hold (e.g. its video failed)."""


def feature_schema(dim: int, meta: dict[str, Any] | None = None) -> pa.Schema:
    """Arrow schema of a part file with ``dim``-d features and optional ``geoworld`` metadata."""
    fields = [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("task_id", pa.string(), nullable=False),
        pa.field("split", pa.string()),
        pa.field("segment_index", pa.int32(), nullable=False),
        pa.field("kind", pa.string(), nullable=False),
        pa.field("step", pa.int32(), nullable=False),
        pa.field("action", pa.int32(), nullable=False),
        pa.field("t_start", pa.float64(), nullable=False),
        pa.field("t_end", pa.float64(), nullable=False),
        pa.field("frame_indices", pa.list_(pa.int32()), nullable=False),
        pa.field("encoder", pa.string(), nullable=False),
        pa.field("feature", pa.list_(pa.float32(), dim), nullable=False),
    ]
    metadata = {META_KEY: json.dumps(meta, sort_keys=True).encode()} if meta is not None else None
    return pa.schema(fields, metadata=metadata)


def video_schema() -> pa.Schema:
    return pa.schema(
        [
            pa.field("video_id", pa.string(), nullable=False),
            pa.field("task_id", pa.string(), nullable=False),
            pa.field("split", pa.string()),
            pa.field("path", pa.string()),
            pa.field("status", pa.string(), nullable=False),
            pa.field("reason", pa.string()),
            pa.field("backend", pa.string()),
            pa.field("frames", pa.int64()),
            pa.field("fps", pa.float64()),
            pa.field("duration", pa.float64()),
            pa.field("width", pa.int32()),
            pa.field("height", pa.int32()),
            pa.field("segments", pa.int32(), nullable=False),
            pa.field("clips", pa.int32(), nullable=False),
            pa.field("part", pa.int32(), nullable=False),
        ]
    )


def part_name(index: int) -> str:
    return f"{PART_PREFIX}{index:05d}.parquet"


def part_index(path: Path) -> int | None:
    """The part index of a file named ``part-NNNNN.parquet``; None for other names."""
    name = path.name
    if not (name.startswith(PART_PREFIX) and name.endswith(".parquet")):
        return None
    digits = name[len(PART_PREFIX) : -len(".parquet")]
    return int(digits) if digits.isdigit() else None


# -------------------------------------------------------------------------------- writing
def write_part(
    path: Path,
    rows: dict[str, list],
    features: np.ndarray,
    dim: int,
    meta: dict[str, Any],
) -> int:
    """Write one part file atomically; ``rows`` holds every column but ``feature``.

    ``features`` is (N, dim) float32 (N may be 0). Returns the file size in bytes.
    """
    feats = np.ascontiguousarray(features, dtype=np.float32).reshape(-1, dim)
    if not np.isfinite(feats).all():
        bad = int((~np.isfinite(feats)).any(axis=1).sum())
        raise ValueError(f"{bad} feature vector(s) contain NaN or inf; refusing to write {path}")
    schema = feature_schema(dim, meta)
    flat = pa.array(feats.reshape(-1), type=pa.float32())
    columns = []
    for field in schema:
        if field.name == "feature":
            columns.append(pa.FixedSizeListArray.from_arrays(flat, dim))
        else:
            columns.append(pa.array(rows[field.name], type=field.type))
    table = pa.Table.from_arrays(columns, schema=schema)
    # no dictionary or statistics for the feature floats: on (near-)unique floats a dictionary
    # only costs time (4x the write time of a part, measured) and makes the file larger
    small = [f.name for f in schema if f.name != "feature"]
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", use_dictionary=small, write_statistics=small)
    return path.stat().st_size


def read_part_meta(path: Path) -> dict[str, Any] | None:
    """The ``geoworld`` metadata of a part file, or None if it is unreadable/not ours."""
    try:
        schema = pq.read_schema(path)
    except (OSError, pa.ArrowException):
        return None
    raw = (schema.metadata or {}).get(META_KEY)
    if raw is None:
        return None
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError:
        return None
    return meta if isinstance(meta, dict) else None


def valid_part(path: Path, work_id: str, index: int) -> dict[str, Any] | None:
    """The metadata of ``path`` if it is a complete part ``index`` of work ``work_id``."""
    meta = read_part_meta(path)
    if meta is None or meta.get("work_id") != work_id or meta.get("part") != index:
        return None
    try:
        rows = pq.read_metadata(path).num_rows
    except (OSError, pa.ArrowException):
        return None
    return meta if rows == meta.get("rows") else None


def write_video_table(path: Path, records: Sequence[dict[str, Any]]) -> int:
    schema = video_schema()
    cols = {f.name: [r.get(f.name) for r in records] for f in schema}
    table = pa.Table.from_pydict(cols, schema=schema)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)
    return path.stat().st_size


def write_failures_table(path: Path, records: Sequence[dict[str, Any]]) -> int:
    schema = pa.schema(
        [
            pa.field("video_id", pa.string(), nullable=False),
            pa.field("task_id", pa.string(), nullable=False),
            pa.field("split", pa.string()),
            pa.field("path", pa.string()),
            pa.field("reason", pa.string(), nullable=False),
        ]
    )
    failed = [r for r in records if r["status"] == "failed"]
    cols = {f.name: [r.get(f.name) for r in failed] for f in schema}
    with atomic_path(path) as tmp:
        pq.write_table(pa.Table.from_pydict(cols, schema=schema), tmp)
    return path.stat().st_size


def write_info(extract_dir: Path, info: dict[str, Any]) -> None:
    atomic_write_json(extract_dir / INFO_FILE, {"format": FORMAT, **info})


# -------------------------------------------------------------------------------- reading
class AvailableEpisodes(list):
    """A list of episodes whose observations are all in the store, plus what was dropped.

    ``dropped`` counts the episodes left out; ``dropped_videos`` maps each video that lost
    episodes to its failure reason.
    """

    def __init__(self, kept: Iterable[Episode], dropped: int, dropped_videos: dict[str, str]):
        super().__init__(kept)
        self.dropped = dropped
        self.dropped_videos = dropped_videos


class FeatureStore:
    """Read-only access to a completed extract: features by (video_id, segment index, kind)."""

    def __init__(
        self,
        root: Path,
        info: dict[str, Any],
        features: np.ndarray,
        keys: list[Key],
        videos: pa.Table,
        failures: dict[str, str],
    ):
        self.root = root
        self.info = info
        self.features = features
        self.keys = keys
        self._index = {k: i for i, k in enumerate(keys)}
        self.videos = videos
        self.failed_videos = failures

    # ----------------------------------------------------------------- opening
    @classmethod
    def open(cls, extract_dir: str | Path) -> FeatureStore:
        """Open ``RUN/extract`` (the folder holding ``info.json``). RunError if incomplete."""
        root = Path(extract_dir)
        info_path = root / INFO_FILE
        if not info_path.is_file():
            raise RunError(
                f"{root}: no complete extract ({INFO_FILE} missing); run `geoworld extract` "
                "(after --shard runs, rerun without --shard to merge)"
            )
        try:
            info = json.loads(info_path.read_bytes().decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise RunError(f"{info_path}: not valid JSON ({e}); rerun geoworld extract") from None
        if not isinstance(info, dict):
            raise RunError(f"{info_path}: expected a JSON object; rerun geoworld extract --force")
        if info.get("format") != FORMAT:
            raise RunError(
                f"{info_path}: feature store format {info.get('format')!r}, this version reads "
                f"{FORMAT}; rerun geoworld extract --force"
            )
        dim, parts = info.get("dim"), info.get("parts")
        if not isinstance(dim, int) or not isinstance(parts, list):
            raise RunError(f"{info_path}: expected 'dim' and 'parts'; rerun geoworld extract")
        feats: list[np.ndarray] = []
        keys: list[Key] = []
        for name in parts:
            path = root / FEATURES_DIR / str(name)
            if not path.is_file():
                raise RunError(f"{path}: part file missing; rerun geoworld extract to rebuild it")
            with _damaged_part(path):
                table = pq.read_table(
                    path, columns=["video_id", "segment_index", "kind", "feature"]
                )
                col = table.column("feature").combine_chunks()
                if col.type.list_size != dim:
                    raise RunError(f"{path}: features are {col.type.list_size}-d, info says {dim}")
                values = col.flatten().to_numpy(zero_copy_only=False)
                feats.append(values.astype(np.float32, copy=False).reshape(-1, dim))
                keys.extend(
                    zip(
                        table.column("video_id").to_pylist(),
                        table.column("segment_index").to_pylist(),
                        table.column("kind").to_pylist(),
                        strict=True,
                    )
                )
        features = np.concatenate(feats) if feats else np.zeros((0, dim), np.float32)
        with _damaged_part(root / VIDEOS_TABLE_FILE):
            videos = pq.read_table(root / VIDEOS_TABLE_FILE)
        with _damaged_part(root / FAILURES_TABLE_FILE):
            fail_table = pq.read_table(root / FAILURES_TABLE_FILE)
            failures = dict(
                zip(
                    fail_table.column("video_id").to_pylist(),
                    fail_table.column("reason").to_pylist(),
                    strict=True,
                )
            )
        return cls(root, info, features, keys, videos, failures)

    # --------------------------------------------------------------- properties
    @property
    def dim(self) -> int:
        return int(self.info["dim"])

    @property
    def encoder(self) -> str:
        """The encoder's name (``encoder_info`` has its version and config)."""
        return str(self.info["encoder"]["name"])

    @property
    def encoder_info(self) -> dict[str, Any]:
        return dict(self.info["encoder"])

    @property
    def observation(self) -> dict[str, Any]:
        """The observation spec the features were extracted with (mode, frames, window)."""
        return dict(self.info["observation"])

    def lengths(self) -> dict[str, float]:
        """Video id -> decoded length in seconds, for the videos that were extracted (the
        ``lengths`` argument of ``episodes.build_episodes``)."""
        rows = self.videos.select(["video_id", "status", "duration"]).to_pylist()
        return {r["video_id"]: r["duration"] for r in rows if r["status"] == "ok"}

    def __len__(self) -> int:
        return len(self.keys)

    def __contains__(self, key: object) -> bool:
        return key in self._index

    def table(self) -> pa.Table:
        """All feature rows with every column (reads the part files again)."""
        parts = [pq.read_table(self.root / FEATURES_DIR / n) for n in self.info["parts"]]
        if not parts:
            return feature_schema(self.dim).empty_table()
        return pa.concat_tables(parts).replace_schema_metadata(None)

    # ------------------------------------------------------------------ lookups
    def get(self, video_id: str, segment_index: int, kind: str) -> np.ndarray:
        """The (D,) float32 feature of one observation; MissingFeatures if absent."""
        return self.features[self._row((video_id, int(segment_index), kind))]

    def lookup(self, keys: Sequence[Key]) -> np.ndarray:
        """(N, D) float32 features for ``keys`` = [(video_id, segment index, kind), ...]."""
        rows = np.fromiter((self._row(k) for k in keys), dtype=np.int64, count=len(keys))
        return self.features[rows]

    def episode_states(self, episodes: Sequence[Episode]) -> np.ndarray:
        """(N, T+1, D) float32: x_1 = pre(first step), x_{t+1} = post(step t) per episode."""
        if not episodes:
            return np.zeros((0, 0, self.dim), np.float32)
        horizon = {len(e.segment_indices) for e in episodes}
        if len(horizon) != 1:
            raise ValueError(f"episodes of different horizons in one batch: {sorted(horizon)}")
        keys = [k for e in episodes for k in e.observation_keys()]
        return self.lookup(keys).reshape(len(episodes), horizon.pop() + 1, self.dim)

    def available(self, episodes: Iterable[Episode]) -> AvailableEpisodes:
        """The episodes whose observations are all present (failed videos are dropped)."""
        kept: list[Episode] = []
        dropped = 0
        dropped_videos: dict[str, str] = {}
        for e in episodes:
            if all(k in self._index for k in e.observation_keys()):
                kept.append(e)
            else:
                dropped += 1
                dropped_videos[e.video_id] = self._why_missing(e.video_id)
        return AvailableEpisodes(kept, dropped, dropped_videos)

    def dataset(self) -> ProcedureDataset:
        """The dataset (with split labels) that was extracted, from ``dataset.parquet``."""
        from geoworld_cli.data.table import load_dataset_table

        return load_dataset_table(self.root / DATASET_TABLE_FILE)

    # ------------------------------------------------------------------ helpers
    def _row(self, key: Key) -> int:
        try:
            return self._index[key]
        except KeyError:
            raise MissingFeatures(
                f"{self.root}: no feature for observation {key} ({self._why_missing(key[0])}); "
                "filter episodes with FeatureStore.available() first"
            ) from None

    def _why_missing(self, video_id: str) -> str:
        if video_id in self.failed_videos:
            return f"video failed: {self.failed_videos[video_id]}"
        vids = self.videos.column("video_id").to_pylist()
        if video_id in vids:
            status = self.videos.column("status")[vids.index(video_id)].as_py()
            reason = self.videos.column("reason")[vids.index(video_id)].as_py()
            return f"video {status}" + (f": {reason}" if reason else "")
        return "video not in this extract"


@contextlib.contextmanager
def _damaged_part(path: Path) -> Iterator[None]:
    """Turn an unreadable Parquet file of the extract into a RunError naming it (exit 2)."""
    try:
        yield
    except (OSError, pa.ArrowException, KeyError, ValueError, TypeError) as e:
        raise RunError(
            f"{path}: damaged extract file ({type(e).__name__}: {e}); rerun geoworld extract "
            "--force to rebuild it"
        ) from None
