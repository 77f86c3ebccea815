"""Observation sampling: which frames observe each annotated step (pure functions, no decoding).

For every annotated step a ``pre`` observation (a window starting at the step's start) and a
``post`` observation (a window ending at its end). ``clip`` mode samples ``frames`` frames
uniformly inside a ``window``-second window; ``image`` mode takes one frame at the boundary, or
``frames`` frames spread over ``window`` seconds centred on it. Windows are shifted to lie
inside the video. Times map to frames as ``floor(t · fps)`` with the stream's average frame rate
(exact for constant-frame-rate video, which is what YouTube-sourced datasets and ``geoworld
synth`` contain). Decoding the frames is ``data/video.py``'s job.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from geoworld_cli.data.types import Video

if TYPE_CHECKING:
    from geoworld_cli.data.video import VideoInfo

ObsMode = Literal["clip", "image"]
Kind = Literal["pre", "post"]

#: Tolerance (in frames) for float error when mapping a time to a frame index.
_EPS_FRAMES = 1e-6


class AnnotationPastEnd(Exception):
    """An annotated step lies (partly) past the end of its video; ``str(e)`` is the reason."""


@dataclass(frozen=True)
class ObservationSpec:
    """How to sample one observation: ``mode``, number of ``frames``, ``window`` seconds."""

    mode: ObsMode = "clip"
    frames: int = 8
    window: float = 3.0

    def __post_init__(self) -> None:
        if self.mode not in ("clip", "image"):
            raise ValueError(f"observation mode must be 'clip' or 'image', got {self.mode!r}")
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if not self.window > 0:
            raise ValueError(f"window must be > 0 seconds, got {self.window}")


@dataclass(frozen=True)
class Observation:
    """One observation of a step: which frames and which time span (seconds) they cover."""

    segment_index: int
    kind: Kind
    t_start: float
    t_end: float
    frame_indices: tuple[int, ...]


def time_to_frame(t: np.ndarray, fps: float, num_frames: int) -> np.ndarray:
    """Index of the frame shown at time ``t`` (frame i covers [i/fps, (i+1)/fps)), clamped."""
    idx = np.floor(np.asarray(t, np.float64) * fps + _EPS_FRAMES).astype(np.int64)
    return np.clip(idx, 0, num_frames - 1)


def observation_times(
    kind: Kind, start: float, end: float, duration: float, spec: ObservationSpec, fps: float
) -> tuple[float, float, np.ndarray]:
    """(window start, window end, sample times) in seconds for one observation of a step.

    ``clip``: window [start, start + W] (pre) or [end - W, end] (post), W = min(window,
    duration), shifted into [0, duration]; ``frames`` times at the centres of equal sub-windows.
    ``image``: one frame at the boundary (pre: the frame at ``start``; post: the last frame
    before ``end``) or ``frames`` times spread evenly over ``window`` seconds centred on it.
    """
    if spec.mode == "clip":
        length = min(spec.window, duration)
        if kind == "pre":
            a = min(max(start, 0.0), duration - length)
        else:
            a = min(max(end, length), duration) - length
        b = a + length
        k = np.arange(spec.frames, dtype=np.float64)
        times = a + (k + 0.5) * (length / spec.frames)
        return a, b, times
    centre = start if kind == "pre" else end - 0.5 / fps
    if spec.frames == 1:
        t = min(max(centre, 0.0), max(duration - 0.5 / fps, 0.0))
        return t, t, np.array([t])
    span = min(spec.window, duration - 1.0 / fps) if duration > 1.0 / fps else 0.0
    a = centre - span / 2
    a = min(max(a, 0.0), max(duration - 1.0 / fps - span, 0.0))
    times = a + np.linspace(0.0, span, spec.frames)
    return a, a + span, times


def plan_observations(
    video: Video, info: VideoInfo, spec: ObservationSpec, end_tolerance: float = 1.0
) -> list[Observation]:
    """The ``pre`` and ``post`` observations of every segment of ``video``, in segment order.

    Raises :class:`AnnotationPastEnd` when a segment starts at or after the video's end, or
    ends more than ``end_tolerance`` seconds after it; ends within the tolerance are clamped.
    """
    duration = info.duration
    obs: list[Observation] = []
    for i, seg in enumerate(video.segments):
        if seg.start >= duration:
            raise AnnotationPastEnd(
                f"annotation past the video's end: segment {i} (step {seg.step}) starts at "
                f"{seg.start:g} s but the video lasts {duration:.3f} s ({info.num_frames} frames "
                f"at {info.fps:g} fps)"
            )
        if seg.end > duration + end_tolerance:
            raise AnnotationPastEnd(
                f"annotation past the video's end: segment {i} (step {seg.step}) ends at "
                f"{seg.end:g} s but the video lasts {duration:.3f} s (tolerance "
                f"{end_tolerance:g} s)"
            )
        end = min(seg.end, duration)
        for kind in ("pre", "post"):
            a, b, times = observation_times(kind, seg.start, end, duration, spec, info.fps)
            idx = time_to_frame(times, info.fps, info.num_frames)
            obs.append(Observation(i, kind, float(a), float(b), tuple(int(x) for x in idx)))
    return obs
