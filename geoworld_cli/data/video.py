"""Video decoding: decord and PyAV behind one reader interface, and writing test videos.

Two decoders sit behind one small interface (:class:`VideoReader`): decord, where its wheel
exists (x86_64 Linux; it bundles FFmpeg 4.1, so no AV1), and PyAV (every platform, FFmpeg 8).
``open_video(path, backend="auto")`` tries decord first and falls back to PyAV per file when
decord is missing or cannot open or decode the file, or when the file is larger than
:data:`DECORD_MAX_FILE_BYTES` (decord holds the compressed file in memory). Both return the
same frames for the same index: frame ``i`` is the ``i``-th frame in presentation-time order,
as RGB ``uint8``.

Only the requested frames are decoded (random access: seek to the preceding keyframe, decode
forward), so decoded frames never accumulate.

Which frames observe a step (pure functions, no decoding) is in ``data/observations.py``.
"""

from __future__ import annotations

import bisect
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

Backend = Literal["auto", "decord", "pyav"]

#: decord keeps the whole compressed stream in memory (measured: anonymous RSS grows by about
#: the file size, +60 MB for a 56 MB file, whichever frames are read); PyAV's memory does not
#: depend on the file. ``auto`` hands larger files to PyAV, so decord adds at most this much
#: (under 10 % of the extract's ~330 MB baseline).
DECORD_MAX_FILE_BYTES = 32 * 1024 * 1024


class VideoError(Exception):
    """A video could not be opened or decoded; ``str(e)`` is the reason recorded for it."""


@dataclass(frozen=True)
class VideoInfo:
    """What a reader knows about an opened video. ``duration`` = ``num_frames / fps`` seconds."""

    num_frames: int
    fps: float
    width: int
    height: int
    backend: str

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps


class VideoReader(Protocol):
    """An opened video with random access to frames."""

    info: VideoInfo

    def get_batch(self, indices: list[int] | np.ndarray) -> np.ndarray:
        """Frames at ``indices`` (any order, repeats allowed) as (N, H, W, 3) uint8 RGB."""
        ...

    def close(self) -> None: ...


def decord_available() -> bool:
    try:
        import decord  # noqa: F401
    except ImportError:
        return False
    return True


# ---------------------------------------------------------------------------------- decord
class DecordReader:
    """decord ``VideoReader`` (``get_batch`` on the requested indices only)."""

    def __init__(self, path: str | Path, num_threads: int = 1):
        import decord

        try:
            self._vr = decord.VideoReader(str(path), ctx=decord.cpu(0), num_threads=num_threads)
            n = len(self._vr)
            fps = float(self._vr.get_avg_fps())
            if n <= 0:
                raise VideoError(f"{path} has no video frames")
            if not (fps > 0 and math.isfinite(fps)):
                raise VideoError(f"{path} has no valid frame rate (got {fps})")
            # decoding one frame also catches decord's failures on some frame sizes (e.g. a
            # 48-pixel-wide H.264 stream: "DECORDArrayCopyFromTo: The size must exactly match")
            first = self._decode([0])
        except VideoError:
            raise
        except Exception as e:  # decord raises DECORDError / RuntimeError with FFmpeg text
            raise VideoError(f"decord cannot open {path}: {_short(e)}") from e
        self.info = VideoInfo(n, fps, int(first.shape[2]), int(first.shape[1]), "decord")
        self._path = str(path)

    def _decode(self, indices: list[int]) -> np.ndarray:
        return self._vr.get_batch(indices).asnumpy()

    def get_batch(self, indices: list[int] | np.ndarray) -> np.ndarray:
        idx = _check_indices(indices, self.info.num_frames)
        uniq, inverse = np.unique(idx, return_inverse=True)
        try:
            frames = self._decode([int(i) for i in uniq])
        except Exception as e:
            raise VideoError(f"decord failed to decode {self._path}: {_short(e)}") from e
        return frames[inverse]

    def close(self) -> None:
        self._vr = None


# ------------------------------------------------------------------------------------ PyAV
class PyAVReader:
    """PyAV reader with exact random access.

    Opening demuxes the stream once (packets only, no decoding) to build the table of
    presentation timestamps and keyframes, which is what decord does too; frame ``i`` is the
    ``i``-th smallest timestamp. A request seeks to the keyframe at or before the first wanted
    frame and decodes forward, without seeking again while the next wanted frame is reachable
    by decoding on.
    """

    def __init__(self, path: str | Path):
        import av

        self._path = str(path)
        try:
            self._container = av.open(self._path)
        except Exception as e:
            raise VideoError(f"PyAV cannot open {path}: {_short(e)}") from e
        try:
            if not self._container.streams.video:
                raise VideoError(f"{path} has no video stream")
            self._stream = self._container.streams.video[0]
            pts: list[int] = []
            keys: list[int] = []
            for packet in self._container.demux(self._stream):
                ts = packet.pts if packet.pts is not None else packet.dts
                if ts is None or packet.size == 0:
                    continue
                pts.append(ts)
                if packet.is_keyframe:
                    keys.append(ts)
        except VideoError:
            self._container.close()
            raise
        except Exception as e:
            self._container.close()
            raise VideoError(f"PyAV cannot read {path}: {_short(e)}") from e
        if not pts:
            self._container.close()
            raise VideoError(f"{path} has no video frames")
        declared = self._stream.frames  # from the container index (0 when it has none)
        if declared and len(pts) < declared:
            self._container.close()
            raise VideoError(
                f"{path} is truncated: its index lists {declared} frames but only {len(pts)} "
                "are present"
            )
        self._pts = sorted(pts)
        self._keys = sorted(keys) or [self._pts[0]]
        rate = self._stream.average_rate or self._stream.guessed_rate
        fps = float(rate) if rate else 0.0
        if not (fps > 0 and math.isfinite(fps)):
            self._container.close()
            raise VideoError(f"{path} has no valid frame rate")
        self._frames = None  # the running decode generator
        self._last_pts: int | None = None
        w = self._stream.codec_context.width
        h = self._stream.codec_context.height
        self.info = VideoInfo(len(self._pts), fps, int(w), int(h), "pyav")

    def _seek(self, target_pts: int) -> None:
        k = bisect.bisect_right(self._keys, target_pts) - 1
        key = self._keys[max(k, 0)]
        self._container.seek(key, stream=self._stream, backward=True, any_frame=False)
        self._frames = self._container.decode(self._stream)
        self._last_pts = None

    def _needs_seek(self, target_pts: int) -> bool:
        if self._frames is None or self._last_pts is None or target_pts <= self._last_pts:
            return True
        # a keyframe between the decoder's position and the target: seeking skips work
        k = bisect.bisect_right(self._keys, target_pts) - 1
        return k >= 0 and self._keys[k] > self._last_pts

    def get_batch(self, indices: list[int] | np.ndarray) -> np.ndarray:
        idx = _check_indices(indices, self.info.num_frames)
        uniq, inverse = np.unique(idx, return_inverse=True)
        out = np.empty((len(uniq), self.info.height, self.info.width, 3), np.uint8)
        try:
            for j, i in enumerate(uniq):
                target = self._pts[int(i)]
                if self._needs_seek(target):
                    self._seek(target)
                out[j] = self._decode_until(target)
        except VideoError:
            raise
        except Exception as e:
            self._frames = None
            raise VideoError(f"PyAV failed to decode {self._path}: {_short(e)}") from e
        return out[inverse]

    def _decode_until(self, target: int) -> np.ndarray:
        assert self._frames is not None
        for frame in self._frames:
            ts = frame.pts
            if ts is None:
                continue
            self._last_pts = ts
            if ts >= target:
                if ts != target:
                    raise VideoError(
                        f"{self._path}: frame with timestamp {target} missing from the decoded "
                        f"stream (next is {ts}); the file is damaged"
                    )
                arr = frame.to_ndarray(format="rgb24")
                if arr.shape[:2] != (self.info.height, self.info.width):
                    raise VideoError(f"{self._path}: frame size changes mid-stream")
                return arr
        self._frames = None
        raise VideoError(f"{self._path}: stream ended before frame timestamp {target} (truncated)")

    def close(self) -> None:
        self._frames = None
        self._container.close()


# ----------------------------------------------------------------------------- selection
class _FallbackReader:
    """decord first; on a decode error, reopen the file with PyAV and keep using that."""

    def __init__(self, path: str | Path, primary: DecordReader):
        self._path = path
        self._reader: VideoReader = primary
        self.info = primary.info
        self.decord_error: str | None = None

    def get_batch(self, indices: list[int] | np.ndarray) -> np.ndarray:
        try:
            return self._reader.get_batch(indices)
        except VideoError as e:
            if self.info.backend != "decord":
                raise
            self.decord_error = str(e)
            self._reader.close()
            pyav = PyAVReader(self._path)
            if pyav.info.num_frames != self.info.num_frames:
                pyav.close()
                raise VideoError(
                    f"{e}; PyAV reads {pyav.info.num_frames} frames where decord read "
                    f"{self.info.num_frames}, so the file is not decoded consistently"
                ) from e
            self._reader = pyav
            self.info = pyav.info
            return pyav.get_batch(indices)

    def close(self) -> None:
        self._reader.close()


def open_video(path: str | Path, backend: Backend = "auto") -> VideoReader:
    """Open ``path`` with ``backend``; ``auto`` = decord when installed and the file is at
    most :data:`DECORD_MAX_FILE_BYTES`, PyAV otherwise or when decord cannot open/decode the
    file. Raises :class:`VideoError` with the reason."""
    p = Path(path)
    if not p.exists():
        raise VideoError(f"video file {p} does not exist")
    if not p.is_file():
        raise VideoError(f"{p} is not a file")
    if backend == "pyav":
        return PyAVReader(p)
    if backend == "decord":
        if not decord_available():
            raise VideoError("decord is not installed (use backend 'auto' or 'pyav')")
        return DecordReader(p)
    if backend != "auto":
        raise ValueError(f"unknown video backend {backend!r}")
    if decord_available() and p.stat().st_size <= DECORD_MAX_FILE_BYTES:
        try:
            return _FallbackReader(p, DecordReader(p))
        except VideoError as decord_err:
            try:
                return PyAVReader(p)
            except VideoError as e:
                raise VideoError(f"{e} (decord: {decord_err})") from e
    return PyAVReader(p)


def write_video(
    path: str | Path,
    frames,
    fps: float = 30.0,
    codec: str = "libx264",
    pix_fmt: str = "yuv420p",
    options: dict[str, str] | None = None,
    container_options: dict[str, str] | None = None,
) -> Path:
    """Encode RGB frames (an iterable of (H, W, 3) uint8 arrays) to ``path`` with PyAV.

    ``options`` go to the encoder (e.g. ``{"g": "10"}``: a keyframe every 10 frames),
    ``container_options`` to the muxer (e.g. ``{"movflags": "+faststart"}``). Streams: frames
    are encoded one by one, so a long video never sits in memory. Returns ``path``. Used by
    tests and benchmarks to make clips with known content.
    """
    from fractions import Fraction

    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rate = Fraction(fps).limit_denominator(1001)
    with av.open(str(path), "w", options=dict(container_options or {})) as container:
        stream = None
        for frame in frames:
            arr = np.ascontiguousarray(frame, dtype=np.uint8)
            if stream is None:
                stream = container.add_stream(codec, rate=rate)
                stream.height, stream.width = arr.shape[:2]
                stream.pix_fmt = pix_fmt
                if options:
                    stream.options = dict(options)
            for packet in stream.encode(av.VideoFrame.from_ndarray(arr, format="rgb24")):
                container.mux(packet)
        if stream is None:
            raise ValueError("write_video needs at least one frame")
        for packet in stream.encode():
            container.mux(packet)
    return path


def _check_indices(indices: list[int] | np.ndarray, n: int) -> np.ndarray:
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if idx.size == 0:
        raise ValueError("no frame indices requested")
    if idx.min() < 0 or idx.max() >= n:
        raise IndexError(f"frame index out of range [0, {n}): {idx.min()}..{idx.max()}")
    return idx


_DECORD_PREFIX = re.compile(r"\[\d{2}:\d{2}:\d{2}\] \S+?:\d+: ")


def _short(e: BaseException, limit: int = 300) -> str:
    """A one-line, bounded, reproducible version of a decoder's error text (decord's wall-clock
    and source-file prefix and its stack trace are dropped, so reruns record the same reason)."""
    text = str(e).split("Stack trace")[0]
    text = _DECORD_PREFIX.sub("", text)
    text = " ".join(text.split()) or type(e).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."
