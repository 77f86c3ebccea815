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
            out.append(_ESCAPES.get(ch) or ascii(ch)[1:-1])
    return "".join(out)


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


class RunError(GeoWorldError):
    """A problem with the run directory (missing inputs, stage not run yet, ...)."""


class RunBusyError(GeoWorldError):
    """Another process holds the run's lock."""

    exit_code = 3


class StageFailed(Exception):
    """A stage raised; the manifest records it as failed (exit 1)."""

    exit_code = 1
