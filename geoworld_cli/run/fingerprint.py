"""Cheap, stable, content-based fingerprints of input artifacts and configs.

A file's fingerprint is its size and a SHA-256 of its content — the whole content up to
:data:`FULL_HASH_BYTES`, and for larger files (videos, big feature shards) the first, middle and
last :data:`SAMPLE_BYTES` — so a copied or moved run (``cp -r``, which changes modification
times) keeps its fingerprints. Hashes are cached per process by (path, size, mtime), so a file
is read at most once per command. A folder's fingerprint hashes its files' relative paths and
fingerprints; hidden files (temp files, locks) and ``*.log`` files (console logs, written after
the stage's outputs) are left out.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

MISSING = "missing"
#: Files up to this size are hashed whole; larger ones by three samples plus their size.
FULL_HASH_BYTES = 64 * 1024 * 1024
SAMPLE_BYTES = 1024 * 1024
#: Files in a folder that its fingerprint ignores (besides hidden ones).
IGNORED_SUFFIXES = (".log",)

_CACHE: dict[tuple[str, int, int], str] = {}


def _content_hash(path: Path, size: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        if size <= FULL_HASH_BYTES:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        else:
            for offset in (0, size // 2, size - SAMPLE_BYTES):
                f.seek(offset)
                h.update(f.read(SAMPLE_BYTES))
    return h.hexdigest()[:16]


def file_fingerprint(path: Path) -> str:
    """``<size>:<content hash>`` of one file (cached by path, size and mtime)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
    cached = _CACHE.get(key)
    if cached is None:
        cached = _CACHE[key] = f"{st.st_size}:{_content_hash(path, st.st_size)}"
    return cached


def path_fingerprint(path: str | os.PathLike[str]) -> str:
    """Fingerprint of a file or a folder (recursively; hidden files and logs are ignored)."""
    path = Path(path)
    if not path.exists():
        return MISSING
    h = hashlib.sha256()
    if path.is_file():
        h.update(f"{path.name}:{file_fingerprint(path)}".encode())
        return h.hexdigest()[:16]
    for root, dirs, files in os.walk(path):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(files):
            if name.startswith(".") or name.endswith(IGNORED_SUFFIXES):
                continue
            p = Path(root, name)
            rel = p.relative_to(path).as_posix()
            try:
                fp = file_fingerprint(p)
            except OSError:  # a dangling link or an unreadable file: the stage reports it
                h.update(f"{rel}:unreadable\n".encode())
                continue
            h.update(f"{rel}:{fp}\n".encode())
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
