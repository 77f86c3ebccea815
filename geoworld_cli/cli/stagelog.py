"""A stage's console output, also kept in its stage folder: ``RUN/<folder>/<stage>.log``.

:func:`stage_log` tees ``sys.stdout`` and ``sys.stderr`` (which the Rich consoles write to)
into the log while a command runs: each invocation appends a header (UTC time and command
line), then everything printed, without colour codes. Live progress-bar frames (text with
cursor movements) are left out of the log; the final summary table is in it. The log does not
count as a stage output (``*.log`` is not fingerprinted), so writing it never makes the stage
stale. Only the main process (``RANK`` 0) writes. The log is a convenience: a run directory that
cannot take it (read-only, full disk) runs the command without it, as it would run with it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\x1b\][^\x07]*\x07")
_CURSOR = re.compile(r"\x1b\[[0-9]*[ABCDEFGHJK]|\x1b\[\?25[lh]")


class _Tee:
    """A text stream that writes to ``stream`` and, without ANSI codes, to ``log``."""

    def __init__(self, stream: IO[str], log: IO[str]):
        self._stream = stream
        self._log: IO[str] | None = log

    def write(self, text: str) -> int:
        n = self._stream.write(text)
        if self._log is not None and not _CURSOR.search(text) and "\r" not in text:
            self._log_call(self._log.write, _ANSI.sub("", text))
        return n if n is not None else len(text)

    def flush(self) -> None:
        self._stream.flush()
        if self._log is not None:
            self._log_call(self._log.flush)

    def _log_call(self, fn, *args) -> None:
        try:
            fn(*args)
        except OSError:  # the disk filled up under the log: go on without it
            self._log = None

    def __getattr__(self, name: str) -> Any:  # isatty, fileno, encoding, ...
        return getattr(self._stream, name)


def _open_log(path: Path) -> IO[str] | None:
    """``path`` opened for appending, with this invocation's header; None when it cannot be."""
    log = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        log = open(path, "a", encoding="utf-8")  # noqa: SIM115 (stage_log closes it)
        now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        log.write(f"==> {now} {' '.join([Path(sys.argv[0]).name, *sys.argv[1:]])}\n")
        return log
    except OSError:
        if log is not None:
            with contextlib.suppress(OSError):
                log.close()
        return None


@contextlib.contextmanager
def stage_log(path: Path) -> Iterator[None]:
    """Tee the console into ``path`` (appending) for the duration of the block."""
    if int(os.environ.get("RANK", "0")) != 0:
        yield
        return
    log = _open_log(path)
    if log is None:  # read-only run directory, full disk: the command runs without its log
        yield
        return
    out, err = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = _Tee(out, log), _Tee(err, log)
    try:
        yield
    except BaseException as e:
        with contextlib.suppress(OSError):
            log.write(f"error: {type(e).__name__}: {e}\n")
        raise
    finally:
        sys.stdout, sys.stderr = out, err
        with contextlib.suppress(OSError):  # closing flushes: the disk may be full by now
            log.close()
