"""Cheap, stable fingerprints of input artifacts and configs.

A file's fingerprint is its relative path, size and modification time (ns); a folder's is the
hash of its files' fingerprints. Content hashing would be exact but reads gigabytes of video.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

MISSING = "missing"


def path_fingerprint(path: str | os.PathLike[str]) -> str:
    """Fingerprint of a file or a folder (recursively; hidden temp files are ignored)."""
    path = Path(path)
    if not path.exists():
        return MISSING
    h = hashlib.sha256()
    if path.is_file():
        st = path.stat()
        h.update(f"{path.name}:{st.st_size}:{st.st_mtime_ns}".encode())
        return h.hexdigest()[:16]
    for root, dirs, files in os.walk(path):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(files):
            if name.startswith("."):
                continue
            p = Path(root, name)
            rel = p.relative_to(path).as_posix()
            try:
                st = p.stat()
            except OSError:  # a dangling link or an unreadable file: the stage reports it
                h.update(f"{rel}:unreadable\n".encode())
                continue
            h.update(f"{rel}:{st.st_size}:{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def to_jsonable(obj: Any) -> Any:
    """Dataclasses, paths and tuples as plain JSON values (for hashing and saving configs)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def config_hash(cfg: Any) -> str:
    """Hash of a config's resolved values (key order does not matter)."""
    blob = json.dumps(to_jsonable(cfg), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]
