"""One entry point for every dataset: ``load_dataset(name, data_root)``.

``crosstask`` and ``coin`` go to their readers; ``synthetic`` datasets (written by ``geoworld
synth``) use either layout, detected from the files present: ``tasks_primary.txt`` means the
CrossTask layout, ``COIN.json`` (or a ``.json`` file given directly) the COIN layout. The result
is the same :class:`ProcedureDataset` with ``name="synthetic"``.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from geoworld_cli.data.types import ProcedureDataset
from geoworld_cli.errors import ConfigError, DataError

DATASETS = ("crosstask", "coin", "synthetic")
#: Video file extensions looked for under ``videos/``, in order of preference.
VIDEO_EXTENSIONS = (".mp4", ".webm", ".mkv")


def load_dataset(
    name: str,
    data_root: str | os.PathLike[str],
    vocabulary: str | None = None,
    sort: bool = False,
) -> ProcedureDataset:
    """Read a dataset's annotations into the common form.

    Args:
        name: "crosstask", "coin" or "synthetic".
        data_root: the dataset folder (COIN: the folder holding ``COIN.json`` or the JSON file).
        vocabulary: CrossTask "merged" (105 classes, the default) or "task" (133); COIN only
            has "coin" (778 classes; ``None`` means it).
        sort: sort each video's segments by (start, end) instead of keeping file order.

    Raises:
        ConfigError: unknown dataset name or vocabulary.
        DataError: a missing or malformed file (names the file and line/key).
    """
    from geoworld_cli.data import coin, crosstask

    root = Path(data_root)
    if name == "crosstask":
        return crosstask.load_crosstask(root, vocabulary=vocabulary, sort=sort)
    if name == "coin":
        return coin.load_coin(root, vocabulary=vocabulary, sort=sort)
    if name == "synthetic":
        layout = detect_layout(root)
        if layout == "crosstask":
            ds = crosstask.load_crosstask(root, vocabulary=vocabulary, sort=sort)
        else:
            ds = coin.load_coin(root, vocabulary=vocabulary, sort=sort)
        return dataclasses.replace(ds, name="synthetic")
    raise ConfigError(f"dataset: unknown dataset {name!r}; expected one of {', '.join(DATASETS)}")


def detect_layout(root: Path) -> str:
    """ "crosstask" or "coin", from the files present under ``root`` (see module docstring)."""
    if root.is_file() and root.suffix == ".json":
        return "coin"
    if (root / "tasks_primary.txt").is_file():
        return "crosstask"
    if (root / "COIN.json").is_file():
        return "coin"
    if not root.exists():
        raise DataError(root, None, "dataset folder does not exist")
    raise DataError(
        root,
        None,
        "not a dataset folder: expected tasks_primary.txt (CrossTask layout) or COIN.json "
        "(COIN layout)",
    )


def find_videos(folder: Path) -> dict[str, Path]:
    """Map video id -> file for ``folder/<video_id>.{mp4,webm,mkv}`` (empty if no folder).

    One directory listing instead of a stat per video. When several extensions exist for one id,
    the first in :data:`VIDEO_EXTENSIONS` wins.
    """
    if not folder.is_dir():
        return {}
    rank = {ext: i for i, ext in enumerate(VIDEO_EXTENSIONS)}
    found: dict[str, tuple[int, Path]] = {}
    for entry in os.scandir(folder):
        stem, ext = os.path.splitext(entry.name)
        if ext.lower() not in rank or not entry.is_file():
            continue
        r = rank[ext.lower()]
        if stem not in found or r < found[stem][0]:
            found[stem] = (r, Path(entry.path))
    return {stem: p for stem, (_, p) in found.items()}


def annotation_anomalies(segment_lists: list[list]) -> dict[str, int]:
    """Count what procedure-planning code has to live with in a set of annotated videos.

    ``segment_lists`` holds each video's segments in file order (``Segment`` objects). Keys:

    - ``unsorted_videos``: videos whose start times decrease somewhere in file order;
    - ``overlapping_videos`` / ``overlapping_segment_pairs``: segments whose time spans share a
      positive-length interval (touching at an end point is not an overlap);
    - ``double_annotated_videos``: videos annotated twice, i.e. whose rows restart in time: two
      consecutive time-sorted runs where the later run starts before the earlier one ends and
      the runs share at least half of their step numbers (Jaccard >= 0.5);
    - ``duplicate_segments``: rows identical to an earlier row of the same video;
    - ``empty_videos``: videos with no segment at all;
    - ``negative_times``: segments that start before 0 s (kept as they are; the frame lookup
      clamps them to the first frame).
    """
    counts = dict.fromkeys(
        (
            "unsorted_videos",
            "overlapping_videos",
            "overlapping_segment_pairs",
            "double_annotated_videos",
            "duplicate_segments",
            "empty_videos",
            "negative_times",
        ),
        0,
    )
    for segs in segment_lists:
        if not segs:
            counts["empty_videos"] += 1
            continue
        starts = [s.start for s in segs]
        counts["negative_times"] += sum(1 for t in starts if t < 0)
        if any(b < a for a, b in zip(starts, starts[1:], strict=False)):
            counts["unsorted_videos"] += 1
        pairs = _overlapping_pairs(segs)
        counts["overlapping_segment_pairs"] += pairs
        counts["overlapping_videos"] += pairs > 0
        counts["double_annotated_videos"] += _is_double_annotated(segs)
        rows = [(s.step, s.start, s.end) for s in segs]
        counts["duplicate_segments"] += len(rows) - len(set(rows))
    return counts


def _overlapping_pairs(segs: list) -> int:
    """Number of pairs (i < j) with max(start) < min(end); O(n log n + pairs)."""
    order = sorted(segs, key=lambda s: s.start)
    pairs = 0
    for i, a in enumerate(order):
        for b in order[i + 1 :]:
            if b.start >= a.end:
                break
            if max(a.start, b.start) < min(a.end, b.end):
                pairs += 1
    return pairs


def _is_double_annotated(segs: list) -> bool:
    runs: list[list] = [[segs[0]]]
    for prev, cur in zip(segs, segs[1:], strict=False):
        if cur.start < prev.start:
            runs.append([])
        runs[-1].append(cur)
    for a, b in zip(runs, runs[1:], strict=False):
        steps_a, steps_b = {s.step for s in a}, {s.step for s in b}
        jaccard = len(steps_a & steps_b) / len(steps_a | steps_b)
        if b[0].start < a[-1].end and jaccard >= 0.5:
            return True
    return False


def sort_segments(segments: list) -> list:
    """Segments sorted by (start, end); ties keep file order (stable sort)."""
    return sorted(segments, key=lambda s: (s.start, s.end))
