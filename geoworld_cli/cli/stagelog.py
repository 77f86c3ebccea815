"""A stage's console output, also kept in its stage folder: ``RUN/<folder>/<stage>.log``.

:func:`stage_log` tees ``sys.stdout`` and ``sys.stderr`` (which the Rich consoles write to)
into the log while a command runs: each invocation appends a header (UTC time and command
line), then everything printed, without colour codes. Live progress-bar frames (text with
cursor movements) are left out of the log; the final summary table is in it. The log does not
count as a stage output (``*.log`` is not fingerprinted), so writing it never makes the stage
stale. Only the main process (``RANK`` 0) writes.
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
        self._log = log

    def write(self, text: str) -> int:
        n = self._stream.write(text)
        if not _CURSOR.search(text) and "\r" not in text:
            self._log.write(_ANSI.sub("", text))
        return n if n is not None else len(text)

    def flush(self) -> None:
        self._stream.flush()
        self._log.flush()

    def __getattr__(self, name: str) -> Any:  # isatty, fileno, encoding, ...
        return getattr(self._stream, name)


@contextlib.contextmanager
def stage_log(path: Path) -> Iterator[None]:
    """Tee the console into ``path`` (appending) for the duration of the block."""
    if int(os.environ.get("RANK", "0")) != 0:
        yield
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as log:
        now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        log.write(f"==> {now} {' '.join([Path(sys.argv[0]).name, *sys.argv[1:]])}\n")
        out, err = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = _Tee(out, log), _Tee(err, log)
        try:
            yield
        except BaseException as e:
            log.write(f"error: {type(e).__name__}: {e}\n")
            raise
        finally:
            sys.stdout, sys.stderr = out, err
