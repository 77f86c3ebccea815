"""The suite's outcome does not depend on the geoworld variables of the user's shell."""

from __future__ import annotations

import os
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_env_the_package_reads_is_cleared_for_every_test(geoworld_behaviour_env):
    read = set()
    for path in (REPO / "geoworld_cli").rglob("*.py"):
        read.update(re.findall(r"GEOWORLD_[A-Z_]+", path.read_text(encoding="utf-8")))
    assert read, "no GEOWORLD_ variable found: the scan is broken"
    assert read <= set(geoworld_behaviour_env), (
        f"not cleared for tests: {sorted(read - set(geoworld_behaviour_env))}"
    )
    assert not any(name in os.environ for name in geoworld_behaviour_env)


def test_a_stale_code_run_is_stale_even_when_the_shell_keeps_stale_code(tmp_path: Path):
    """GEOWORLD_KEEP_STALE_CODE=1 in the shell that runs pytest is not seen by the tests."""
    import subprocess
    import sys

    test = REPO / "tests" / "test_provenance.py"
    env = {**os.environ, "GEOWORLD_KEEP_STALE_CODE": "1"}
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            f"{test}::test_a_code_change_makes_the_stage_stale_and_reruns_it",
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
