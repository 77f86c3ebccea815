"""Render workers end with their parent: a ``kill -9`` of ``geoworld synth`` leaves no process.

A worker process (and, through it, multiprocessing's resource tracker, which exits when the
last process holding its pipe is gone) would otherwise be re-parented and keep running —
holding the caller's stdout, so a script reading that pipe would wait forever. Two guards:

* Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker when its parent dies;
* everywhere: a daemon thread polls the parent pid twice a second and exits the worker when it
  changed (also covers the parent dying before the ``prctl`` call).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1
POLL_SECONDS = 0.5


class ParentWatch:
    """``ProcessPoolExecutor(initializer=ParentWatch.install, initargs=(os.getpid(),))``."""

    @staticmethod
    def install(parent_pid: int) -> None:
        tie_to_parent(parent_pid)
        threading.Thread(target=_watch, args=(parent_pid,), daemon=True).start()


def tie_to_parent(parent_pid: int) -> None:
    """Linux: ask the kernel to kill this process when its parent dies (``prctl``); everywhere:
    exit at once if the parent ``parent_pid`` has died already (this process was
    re-parented). Standard library only, so the console entry point can use it."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no usable libc
            pass
    if os.getppid() != parent_pid:  # the parent died before the guard was set
        os._exit(1)


def _watch(parent_pid: int) -> None:
    while True:
        time.sleep(POLL_SECONDS)
        if os.getppid() != parent_pid:
            os._exit(1)
