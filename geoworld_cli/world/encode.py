"""Write frames as an H.264 MP4 (PyAV, libx264, yuv420p), atomically.

Settings: constant-quality ``crf``, ``veryfast`` preset, one keyframe per second (``g = fps``)
so clip sampling seeks cheaply, no B-frames, one encoder thread (x264 output is then a pure
function of the frames: same frames, same bytes).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoworld_cli.run.atomic import atomic_path


def write_mp4(path: Path, frames: np.ndarray, fps: int, crf: int = 20) -> int:
    """Encode (N, H, W, 3) uint8 RGB ``frames`` at ``fps`` to ``path``; return its size in bytes.

    H and W must be even (yuv420p). The file appears only once complete (temp + rename).
    """
    import av

    n, h, w, c = frames.shape
    if c != 3 or h % 2 or w % 2 or frames.dtype != np.uint8:
        raise ValueError(f"expected (N, even H, even W, 3) uint8 frames, got {frames.shape}")
    with atomic_path(path) as tmp:
        with av.open(str(tmp), mode="w", format="mp4") as container:
            stream = container.add_stream("libx264", rate=int(fps))
            stream.width = w
            stream.height = h
            stream.pix_fmt = "yuv420p"
            stream.options = {
                "crf": str(crf),
                "preset": "veryfast",
                "g": str(max(1, int(fps))),
                "bf": "0",
                "threads": "1",
            }
            for frame in frames:
                video_frame = av.VideoFrame.from_ndarray(
                    np.ascontiguousarray(frame), format="rgb24"
                )
                for packet in stream.encode(video_frame):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)
    return path.stat().st_size
