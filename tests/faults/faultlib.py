"""The fault suite's bookkeeping: every hostile input and injected fault is counted.

``probe`` runs a ``geoworld`` command (in process, or as a child process for fault injection)
and classifies the outcome:

* ``clean``: the expected exit code, a one-line ``error: ...`` message, no traceback;
* ``traceback``: an exception escaped (or ``Traceback`` was printed) — always a bug;
* ``crash``: a child process running hostile input died (a signal, the memory cap) or hung
  past its timeout (``isolated.py``) — always a bug;
* ``data lost``: a check of the data around the command failed (files outside the output,
  user files deleted, a resumed run that differs from an uninterrupted one).

At the end of the session the counts are printed ("geoworld fault suite: ...") and, when the
environment variable ``GEOWORLD_FAULTS_JSON`` names a file, written there as JSON.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

from typer.testing import CliRunner

from geoworld_cli.cli.app import app

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Counts:
    inputs_tried: int = 0
    clean_errors: int = 0
    accepted: int = 0
    tracebacks: int = 0
    data_lost: int = 0
    faults_injected: int = 0
    resumed_equal: int = 0
    crashes: int = 0
    failures: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "inputs_tried": self.inputs_tried,
            "clean_errors": self.clean_errors,
            "accepted": self.accepted,
            "tracebacks": self.tracebacks,
            "data_lost": self.data_lost,
            "faults_injected": self.faults_injected,
            "resumed_equal": self.resumed_equal,
            "crashes": self.crashes,
            "failures": self.failures[:50],
        }


COUNTS = Counts()


@dataclass
class Outcome:
    exit_code: int
    stdout: str
    stderr: str
    exception: BaseException | None = None

    @property
    def output(self) -> str:
        return self.stdout + self.stderr


def has_traceback(out: Outcome) -> bool:
    escaped = out.exception is not None and not isinstance(out.exception, SystemExit)
    return escaped or "Traceback (most recent call last)" in out.output


def error_lines(out: Outcome) -> list[str]:
    return [line for line in out.stderr.splitlines() if line.startswith("error:")]


class Probe:
    """Runs commands and counts what happened (see the module docstring)."""

    def __init__(self) -> None:
        self.runner = CliRunner()

    def cli(self, args: list[str], input: str | None = None) -> Outcome:
        """``geoworld ARGS`` in this process (fast; torch already imported)."""
        res = self.runner.invoke(app, [str(a) for a in args], input=input)
        return Outcome(res.exit_code, res.stdout, res.stderr, res.exception)

    def child(
        self, args: list[str], timeout: float = 300, env: dict | None = None, **kw
    ) -> subprocess.CompletedProcess:
        """``geoworld ARGS`` as a child process (for signals, rlimits, read-only mounts)."""
        return subprocess.run(
            [sys.executable, "-m", "geoworld_cli", *map(str, args)],
            capture_output=True,
            text=True,
            timeout=timeout,
            env={**os.environ, **(env or {})},
            **kw,
        )

    def expect_error(
        self, out: Outcome, codes: tuple[int, ...] = (2,), mentions: str | None = None
    ) -> None:
        """Count ``out`` as one hostile input; assert it was refused cleanly.

        Clean: exit code in ``codes``, no traceback, exactly one ``error:`` line on stderr
        (which mentions ``mentions`` when given).
        """
        COUNTS.inputs_tried += 1
        label = f"exit {out.exit_code}: {out.stderr.strip()[-300:]!r}"
        if has_traceback(out):
            COUNTS.tracebacks += 1
            COUNTS.failures.append("traceback: " + label + f" {out.exception!r}")
            raise AssertionError(f"traceback instead of a clean error: {label} {out.exception!r}")
        lines = error_lines(out)
        ok = out.exit_code in codes and len(lines) == 1
        if ok and mentions is not None:
            ok = mentions in lines[0]
        if not ok:
            COUNTS.failures.append("unclean: " + label)
            raise AssertionError(f"expected a one-line error (exit {codes}), got {label}")
        COUNTS.clean_errors += 1

    def expect_ok_or_error(self, out: Outcome, codes: tuple[int, ...] = (2,)) -> None:
        """A hostile input that may be accepted (exit 0) or refused cleanly; never a traceback."""
        if out.exit_code == 0 and not has_traceback(out):
            COUNTS.inputs_tried += 1
            COUNTS.accepted += 1
            return
        self.expect_error(out, codes)

    def data_check(self, ok: bool, what: str) -> None:
        """Count one data-integrity check; a failed one is ``data lost``."""
        if not ok:
            COUNTS.data_lost += 1
            COUNTS.failures.append("data lost: " + what)
            raise AssertionError("data lost: " + what)

    def fault(self) -> None:
        COUNTS.faults_injected += 1

    def resumed(self, equal: bool, what: str) -> None:
        if equal:
            COUNTS.resumed_equal += 1
        self.data_check(equal, f"resume differs from an uninterrupted run: {what}")


def readonly_prefix(path: Path) -> list[str] | None:
    """argv prefix that runs a command with ``path`` bind-mounted read-only (a private mount
    namespace: ``unshare -m``), or None where this machine does not allow it."""
    import shutil

    if shutil.which("unshare") is None or shutil.which("mount") is None:
        return None
    script = 'mount --bind -o ro "$0" "$0" && exec "$@"'
    probe_cmd = ["unshare", "-m", "sh", "-c", script, str(path), "true"]
    try:
        ok = subprocess.run(probe_cmd, capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    return ["unshare", "-m", "sh", "-c", script, str(path)] if ok else None
