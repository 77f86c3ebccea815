"""What every reader does with a video's annotated segments (:class:`~.types.Segment` lists):
count what planning code has to live with (:func:`annotation_anomalies`) and sort them
(:func:`sort_segments`).

Shared by the readers (``crosstask.py``, ``coin.py``) and the stand-in generator.
"""

from __future__ import annotations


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
