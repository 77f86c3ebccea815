"""Observations from per-second features, the way PDPP builds them.

PDPP (MCG-NJU/PDPP: ``dataloader/data_load_mlp.py``, ``PlanningDataset.curate_dataset`` with
``self.M = 3``, and ``process_single`` / the COIN branch of ``__init__`` for the seconds) reads a
video's features ``images`` (L, D), one row per second, and for an episode's steps
(start, end) with start = floor(annotated start) and end = ceil(annotated end), an end >= L
clipped to L - 1:

- the observation of a step is ``images[s : s+M]`` with s = max(0, start), or, when s + M > L,
  the last M rows ``images[L-M : L]``, the M rows concatenated (M·D);
- the goal after the last step is ``images[e-2 : e-2+M]`` with e = max(2, end of the last step).

Here every annotated step gets two observations, so that training sees the intermediate states
too: ``pre`` (the step's start, by the first rule) and ``post`` (the step's end, by the goal
rule). An episode's start is then ``pre`` of its first step and its goal ``post`` of its last
step, exactly PDPP's pair. ``pooling = "mean"`` averages the M rows instead (D-d). For M > 3
the goal window may run past L even with the clipped end (PDPP would return fewer rows); it is
then the last M rows, like the start rule.

PDPP also drops whole videos by the feature length (CrossTask: a step with start >= L; COIN:
ceil(end of the last annotated step) > L); :func:`pdpp_drop_reason` says when.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geoworld_cli.data.types import Segment

POOLINGS = ("concat", "mean")


@dataclass(frozen=True)
class PlannedObservation:
    """Which seconds (feature rows) one observation of segment ``segment_index`` reads."""

    segment_index: int
    kind: str  # "pre" | "post"
    seconds: tuple[int, ...]


def step_seconds(segments: Sequence[Segment], length: int) -> list[tuple[int, int]]:
    """(start, end) second of each segment as PDPP (and ``episodes.py``'s ``pdpp`` convention
    with ``lengths``) computes them: floor(start), ceil(end), an end >= ``length`` clipped to
    ``length`` - 1."""
    out = []
    for seg in segments:
        start = math.floor(seg.start)
        end = math.ceil(seg.end)
        out.append((start, length - 1 if end >= length else end))
    return out


def start_seconds(start: int, length: int, window: int) -> tuple[int, ...]:
    """Rows of PDPP's observation at a step start: [s, s+M), s = max(0, start); the last M
    rows when s + M > L."""
    s = max(0, start)
    if s + window <= length:
        return tuple(range(s, s + window))
    return tuple(range(length - window, length))


def goal_seconds(end: int, length: int, window: int) -> tuple[int, ...]:
    """Rows of PDPP's goal observation: [e-2, e-2+M), e = max(2, end); the last M rows when
    that runs past L (only for M > 3 or an unclipped end)."""
    e = max(2, end)
    a = e - 2
    if a + window <= length:
        return tuple(range(a, a + window))
    return tuple(range(length - window, length))


def pdpp_drop_reason(segments: Sequence[Segment], length: int, coin: bool) -> str | None:
    """Why PDPP would leave this video out for its feature length (None: it keeps it)."""
    if not segments:
        return None
    if coin:
        last = math.ceil(segments[-1].end)
        if last > length:
            return (
                f"PDPP drops this video: its last step ends at second {last}, past its "
                f"{length} seconds of features"
            )
        return None
    for i, seg in enumerate(segments):
        if math.floor(seg.start) >= length:
            return (
                f"PDPP drops this video: segment {i} (step {seg.step}) starts at second "
                f"{math.floor(seg.start)}, not before its {length} seconds of features"
            )
    return None


def plan_video(segments: Sequence[Segment], length: int, window: int) -> list[PlannedObservation]:
    """``pre`` then ``post`` of every segment, in segment order (the feature store's order).

    ``length`` >= ``window`` is the caller's check (fewer rows cannot give M of them).
    """
    plans: list[PlannedObservation] = []
    for i, (start, end) in enumerate(step_seconds(segments, length)):
        plans.append(PlannedObservation(i, "pre", start_seconds(start, length, window)))
        plans.append(PlannedObservation(i, "post", goal_seconds(end, length, window)))
    return plans


def pool(
    features: np.ndarray, plans: Sequence[PlannedObservation], window: int, pooling: str
) -> np.ndarray:
    """(len(plans), M·D) for ``concat`` (rows in time order), (len(plans), D) for ``mean``."""
    dim = features.shape[1]
    if not plans:
        return np.zeros((0, dim * window if pooling == "concat" else dim), np.float32)
    idx = np.array([p.seconds for p in plans], dtype=np.int64)  # (N, M)
    rows = features[idx]  # (N, M, D)
    if pooling == "mean":
        return rows.mean(axis=1, dtype=np.float64).astype(np.float32)
    return rows.reshape(len(plans), window * dim)
