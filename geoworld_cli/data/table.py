"""A :class:`ProcedureDataset` as one Parquet file, split labels included, and back (lossless).

The extract stage stores the dataset it used in the run, so downstream stages rebuild the same
episodes without the original annotation folder. One row per video, in dataset order:

    video_id: string, task_id: string, split: string (null = no split), path: string (null),
    duration: float64 (null), segments: list<struct<step: int64, action: int64,
    start: float64, end: float64, line: int64>>

Everything else (name, root, tasks in order with their step names, vocabulary and its name,
anomalies) is JSON in the schema metadata under ``geoworld.dataset``. Times are float64, so a
round trip returns a dataset equal (``==``) to the one saved.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from geoworld_cli.data.types import ProcedureDataset, Segment, Task, Video
from geoworld_cli.errors import DataError, path_text
from geoworld_cli.run.atomic import atomic_path

FORMAT_VERSION = 1
_META_KEY = b"geoworld.dataset"
_SEGMENT = pa.struct(
    [
        ("step", pa.int64()),
        ("action", pa.int64()),
        ("start", pa.float64()),
        ("end", pa.float64()),
        ("line", pa.int64()),
    ]
)
_SCHEMA = pa.schema(
    [
        ("video_id", pa.string()),
        ("task_id", pa.string()),
        ("split", pa.string()),
        ("path", pa.string()),
        ("duration", pa.float64()),
        ("segments", pa.list_(_SEGMENT)),
    ]
)


def dataset_to_table(ds: ProcedureDataset) -> pa.Table:
    """The dataset as an Arrow table (see module docstring)."""
    videos = list(ds.videos.values())
    meta = {
        "format_version": FORMAT_VERSION,
        "name": ds.name,
        "root": str(ds.root),
        "vocabulary_name": ds.vocabulary_name,
        "vocabulary": list(ds.vocabulary),
        "tasks": [
            {"task_id": t.task_id, "name": t.name, "steps": list(t.steps)}
            for t in ds.tasks.values()
        ],
        "anomalies": dict(ds.anomalies),
    }
    columns = {
        "video_id": [v.video_id for v in videos],
        "task_id": [v.task_id for v in videos],
        "split": [v.split for v in videos],
        "path": [None if v.path is None else path_text(v.path) for v in videos],
        "duration": [v.duration for v in videos],
        "segments": [
            [
                {"step": s.step, "action": s.action, "start": s.start, "end": s.end, "line": s.line}
                for s in v.segments
            ]
            for v in videos
        ],
    }
    schema = _SCHEMA.with_metadata({_META_KEY: json.dumps(meta, sort_keys=True)})
    return pa.table(columns, schema=schema)


def dataset_from_table(table: pa.Table, source: str | Path = "<dataset table>") -> ProcedureDataset:
    """Inverse of :func:`dataset_to_table`; ``source`` names the file in errors."""
    raw = (table.schema.metadata or {}).get(_META_KEY)
    if raw is None:
        raise DataError(source, None, "not a GeoWorld dataset table (no geoworld.dataset metadata)")
    meta = json.loads(raw)
    if meta.get("format_version") != FORMAT_VERSION:
        raise DataError(
            source,
            "format_version",
            f"expected dataset table format {FORMAT_VERSION}, got {meta.get('format_version')!r}",
        )
    missing = [c for c in _SCHEMA.names if c not in table.column_names]
    if missing:
        raise DataError(source, None, f"missing columns {missing}")
    cols = {c: table.column(c).to_pylist() for c in _SCHEMA.names}
    videos: dict[str, Video] = {}
    for i, vid in enumerate(cols["video_id"]):
        segs = [
            Segment(s["step"], s["action"], s["start"], s["end"], s["line"])
            for s in cols["segments"][i]
        ]
        path = cols["path"][i]
        videos[vid] = Video(
            video_id=vid,
            task_id=cols["task_id"][i],
            segments=segs,
            split=cols["split"][i],
            path=None if path is None else Path(path),
            duration=cols["duration"][i],
        )
    return ProcedureDataset(
        name=meta["name"],
        root=Path(meta["root"]),
        tasks={
            t["task_id"]: Task(t["task_id"], t["name"], list(t["steps"])) for t in meta["tasks"]
        },
        vocabulary=list(meta["vocabulary"]),
        vocabulary_name=meta["vocabulary_name"],
        videos=videos,
        anomalies={k: int(v) for k, v in meta["anomalies"].items()},
    )


def save_dataset_table(ds: ProcedureDataset, path: str | Path) -> None:
    """Write ``ds`` (with its split labels) to a Parquet file, atomically."""
    with atomic_path(path) as tmp:
        pq.write_table(dataset_to_table(ds), tmp)


def load_dataset_table(path: str | Path) -> ProcedureDataset:
    """Read a file written by :func:`save_dataset_table`."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, None, "missing dataset table")
    try:
        table = pq.read_table(path)
    except (OSError, ValueError, pa.ArrowException) as e:
        raise DataError(path, None, f"cannot read the dataset table ({e})") from None
    return dataset_from_table(table, path)
