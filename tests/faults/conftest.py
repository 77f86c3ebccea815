"""Fixtures of the fault suite and its end-of-session report (see ``faultlib.py``).

The counts are printed at the end of the run ("geoworld fault suite: ...") and, when the
environment variable ``GEOWORLD_FAULTS_JSON`` names a file, written there as JSON.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from faultlib import COUNTS, Probe


@pytest.fixture
def probe() -> Probe:
    return Probe()


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if COUNTS.inputs_tried == 0 and COUNTS.faults_injected == 0:
        return
    c = COUNTS
    terminalreporter.write_line(
        f"geoworld fault suite: {c.inputs_tried} inputs tried, {c.clean_errors} clean errors, "
        f"{c.accepted} accepted, {c.tracebacks} tracebacks, {c.crashes} crashes or hangs, "
        f"{c.data_lost} data lost; "
        f"{c.faults_injected} faults injected, {c.resumed_equal} resumed equal"
    )
    for line in c.failures[:20]:
        terminalreporter.write_line("  " + line)
    target = os.environ.get("GEOWORLD_FAULTS_JSON")
    if target:
        Path(target).write_text(json.dumps(c.to_dict(), indent=2) + "\n")
