"""Peak resident memory (RSS) of this process over one stage, for the stage record.

On Linux the kernel keeps the process's high-water mark (``VmHWM`` in ``/proc/self/status``)
and resets it to the current RSS when ``5`` is written to ``/proc/self/clear_refs``; a stage
that resets it when it starts reads its own peak when it ends (scope ``"stage"``). Where that
is not possible the peak is the process's since it started (``resource.getrusage``, scope
``"process"``), an upper bound of the stage's. Child processes (synth's render workers) are
not included in either.
"""

from __future__ import annotations

import resource
import sys
from pathlib import Path

_STATUS = Path("/proc/self/status")
_CLEAR_REFS = Path("/proc/self/clear_refs")


def reset_peak() -> bool:
    """Reset this process's RSS high-water mark to its current RSS; False where it cannot."""
    try:
        _CLEAR_REFS.write_text("5")
    except OSError:
        return False
    return _vm_hwm_kb() is not None


def _vm_hwm_kb() -> int | None:
    try:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])  # "VmHWM:   123456 kB"
    except (OSError, ValueError, IndexError):
        return None
    return None


def peak_rss_mb(stage_scope: bool) -> float | None:
    """The peak RSS in MiB: since the last :func:`reset_peak` when ``stage_scope`` (Linux), else
    since the process started; None where neither can be read."""
    if stage_scope:
        kb = _vm_hwm_kb()
        if kb is not None:
            return round(kb / 1024, 1)
    try:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    except (OSError, ValueError):
        return None
    # ru_maxrss is in kilobytes on Linux, in bytes on macOS
    return round(peak / (1024 * 1024 if sys.platform == "darwin" else 1024), 1)
