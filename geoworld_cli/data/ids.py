"""Ids that become file names: a video id names ``videos/<id>.mp4``, a CrossTask task id names
``annotations/<task>_<video>.csv``. Annotation files are untrusted input, so an id must be a
plain file name — no folder separators, no ``..``, nothing that could point outside the
dataset folder when joined to it.
"""

from __future__ import annotations

from geoworld_cli.errors import DataError

#: Longest id accepted (file systems allow 255 bytes for a name, with room for a suffix).
MAX_ID_BYTES = 200


def plain_name_problem(value: str) -> str | None:
    """Why ``value`` is not a plain file name (None when it is one)."""
    if not value:
        return "is empty"
    if "/" in value or "\\" in value:
        return "contains a folder separator"
    if value in (".", "..") or value.startswith("."):
        return "starts with '.'"
    if any(ord(ch) < 32 or ch == "\x7f" for ch in value):
        return "contains a control character"
    if len(value.encode("utf-8", "surrogatepass")) > MAX_ID_BYTES:
        return f"is longer than {MAX_ID_BYTES} bytes"
    return None


def check_id(path: object, where: str | None, kind: str, value: str) -> str:
    """``value`` unchanged, or DataError naming the file, the place and the id."""
    problem = plain_name_problem(value)
    if problem is not None:
        raise DataError(
            path, where, f"{kind} {value!r} {problem}; expected a plain file name (it names a file)"
        )
    return value
