"""What a synthetic video shows over time: the initial state and the steps as frame spans.

Frame ``f`` of a step spanning frames ``[start, end)`` shows progress ``p = (f - start) / (end -
start - 1)``: the first frame of a step shows the state before it, the last frame the state
after it, so the frame at an annotated start time (``start / fps``) shows the pre-step state and
the last frame before the annotated end time (``end / fps``) the post-step state. Frames
between steps (idle gaps) show the state with only nuisance motion.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geoworld_cli.world.world import Effect, State


@dataclass(frozen=True)
class Span:
    """A step over frames ``[start, end)`` (end exclusive, at least 2 frames)."""

    start: int
    end: int
    effect: Effect
    pre: State
    post: State


@dataclass(frozen=True)
class Timeline:
    """What a video shows: ``initial`` state, steps sorted by start, not overlapping."""

    n_frames: int
    initial: State
    spans: tuple[Span, ...]


def schedule(
    n_steps: int,
    fps: int,
    step_seconds: Sequence[float],
    gap_seconds: Sequence[float],
    rng: np.random.Generator,
) -> tuple[list[tuple[int, int]], int]:
    """Frame spans of ``n_steps`` steps separated by idle gaps; and the number of frames.

    Step lengths are uniform in ``step_seconds`` (at least 2 frames), gaps (also before the
    first and after the last step) uniform in ``gap_seconds`` (at least 1 frame).
    """
    t = max(1, int(round(rng.uniform(*gap_seconds) * fps)))
    spans = []
    for _ in range(n_steps):
        length = max(2, int(round(rng.uniform(*step_seconds) * fps)))
        spans.append((t, t + length))
        t += length + max(1, int(round(rng.uniform(*gap_seconds) * fps)))
    return spans, t
