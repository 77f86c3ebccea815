"""Exceptions that mean "the user asked for something wrong" (the CLI exits 2, no traceback).

Anything else that escapes a stage is a bug or an environment failure and keeps its traceback.
"""

from __future__ import annotations

_ESCAPES = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}


def one_line(text: str) -> str:
    """``text`` with every character that is not printable (newlines, tabs, escape sequences,
    undecodable bytes of a file name) written as its Python escape, so a message stays one line
    whatever the names in it hold."""
    if text.isprintable():
        return text
    out = []
    for ch in text:
        if ch.isprintable() or ch == " ":
            out.append(ch)
        else:
            out.append(_ESCAPES.get(ch) or _escape(ch))
    return "".join(out)


def path_text(path: object) -> str:
    """``path`` as valid UTF-8 text for a table cell or a JSON value: bytes of a file name that
    are not UTF-8 (held by Python as surrogate escapes) are written as ``\\xNN``."""
    text = str(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raw = text.encode("utf-8", "surrogateescape")
        text = raw.decode("utf-8", "backslashreplace")
    return text


def _escape(ch: str) -> str:
    if "\udc80" <= ch <= "\udcff":  # an undecodable byte of a file name (surrogateescape)
        return f"\\x{ord(ch) - 0xDC00:02x}"
    return ascii(ch)[1:-1]


class GeoWorldError(Exception):
    """A user-facing error: bad input, bad config, missing file. Message is one line."""

    exit_code = 2


class ConfigError(GeoWorldError):
    """An invalid configuration key or value (names the key, the value and what was expected)."""


class DataError(GeoWorldError):
    """Malformed dataset input (names the file, line or key, and what was expected)."""

    def __init__(self, path: object, where: str | None, message: str):
        self.path = str(path)
        self.where = where
        loc = f"{self.path}:{where}" if where else self.path
        super().__init__(f"{loc}: {message}")


def require_regular(path: object) -> None:
    """DataError unless ``path`` is a regular file (or missing: the caller reports that): a
    FIFO, a device or a link to one would block a reader forever or feed it endless bytes."""
    import os
    import stat

    try:
        st = os.stat(path)  # follows links: a link to /dev/zero is a device
    except OSError:
        return
    if not stat.S_ISREG(st.st_mode):
        raise DataError(path, None, "not a regular file (a FIFO, a device or a link to one)")


class RunError(GeoWorldError):
    """A problem with the run directory (missing inputs, stage not run yet, ...)."""


class RunBusyError(GeoWorldError):
    """Another process holds the run's lock."""

    exit_code = 3


class StageFailed(Exception):
    """A stage raised; the manifest records it as failed (exit 1)."""

    exit_code = 1
