"""Where a dataset's video files are: ``<folder>/<video_id>.{mp4,webm,mkv}``.

Shared by the readers (``crosstask.py``, ``coin.py``), which fill ``Video.path`` with it.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Video file extensions looked for under ``videos/``, in order of preference.
VIDEO_EXTENSIONS = (".mp4", ".webm", ".mkv")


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
