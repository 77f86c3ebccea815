"""The rows the feature store is written from: one ``videos.parquet`` record per video and one
feature-table row per observation (columns ``data/features.FEATURE_COLUMNS`` without the
vector), shared by the extract stage and the precomputed-feature import."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from geoworld_cli.data.features import FEATURE_COLUMNS
from geoworld_cli.errors import path_text


def empty_columns() -> dict[str, list]:
    """One empty list per feature-table column except ``feature`` (the vectors go apart)."""
    return {c: [] for c in FEATURE_COLUMNS if c != "feature"}


def append_observation(
    cols: dict[str, list],
    video,
    segment_index: int,
    kind: str,
    t_start: float,
    t_end: float,
    frame_indices: Sequence[int],
    encoder: str,
) -> None:
    """Append the row of one observation (``kind`` "pre"/"post" of segment ``segment_index`` of
    ``video``; times in seconds) to ``cols``."""
    seg = video.segments[segment_index]
    cols["video_id"].append(video.video_id)
    cols["task_id"].append(video.task_id)
    cols["split"].append(video.split)
    cols["segment_index"].append(segment_index)
    cols["kind"].append(kind)
    cols["step"].append(seg.step)
    cols["action"].append(seg.action)
    cols["t_start"].append(t_start)
    cols["t_end"].append(t_end)
    cols["frame_indices"].append(list(frame_indices))
    cols["encoder"].append(encoder)


def video_record(video, path, part: int) -> dict[str, Any]:
    """A fresh ``videos.parquet`` row for ``video`` (status "ok", nothing decoded yet): the
    extract and the precomputed-feature import fill in what they learn."""
    return {
        "video_id": video.video_id,
        "task_id": video.task_id,
        "split": video.split,
        "path": path_text(path) if path is not None else None,
        "status": "ok",
        "reason": None,
        "backend": None,
        "frames": None,
        "fps": None,
        "duration": None,
        "width": None,
        "height": None,
        "segments": len(video.segments),
        "clips": 0,
        "part": part,
    }
