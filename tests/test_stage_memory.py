"""Every stage record carries the peak RSS of its own process over the stage (``peak_rss_mb``,
``run/memory.py``): at least what the stage held, reset between stages where the kernel allows
it, shown by ``geoworld status``."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.run import RunDir, execute_stage, memory

ALLOC_MB = 300


@dataclass
class Cfg:
    n: int = 1


def _rss_mb() -> float:
    """This process's current RSS from /proc (the independent reading)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def _hold(seen: dict):
    def body(ctx):
        block = np.ones(ALLOC_MB * 1024 * 1024 // 8)  # touched: resident
        seen["rss"] = _rss_mb()
        del block
        return {}

    return body


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc (Linux)")
def test_a_stage_records_its_own_peak_and_the_next_stage_starts_from_zero(tmp_path):
    run = RunDir(tmp_path / "run")
    seen: dict = {}
    execute_stage(run, "extract", Cfg(), {}, _hold(seen))
    execute_stage(run, "sft", Cfg(), {}, lambda ctx: {})
    big, small = run.record("extract"), run.record("sft")
    if big["peak_rss_scope"] != "stage":
        pytest.skip("this kernel does not let a process reset its RSS high-water mark")
    # the peak is at least what the body held, read independently while it held it
    assert big["peak_rss_mb"] >= seen["rss"] - 1
    assert seen["rss"] > ALLOC_MB  # the block was resident
    # the next stage's peak was reset: it does not inherit the 300 MB
    assert small["peak_rss_scope"] == "stage"
    assert small["peak_rss_mb"] < big["peak_rss_mb"] - 0.8 * ALLOC_MB


def test_without_a_reset_the_process_peak_is_recorded_and_marked(tmp_path, monkeypatch):
    monkeypatch.setattr(memory, "_CLEAR_REFS", tmp_path / "no" / "clear_refs")
    run = RunDir(tmp_path / "run")
    seen: dict = {}
    execute_stage(run, "extract", Cfg(), {}, _hold(seen))
    rec = run.record("extract")
    assert rec["peak_rss_scope"] == "process"
    assert rec["peak_rss_mb"] >= ALLOC_MB  # the process's peak includes the block
    res = CliRunner().invoke(app, ["status", "--run", str(tmp_path / "run")])
    assert res.exit_code == 0 and "*" in res.output and "upper bound" in res.output


def test_status_shows_the_peak_and_json_carries_it(tmp_path):
    run = RunDir(tmp_path / "run")
    execute_stage(run, "extract", Cfg(), {}, _hold({}))
    res = CliRunner().invoke(app, ["status", "--run", str(tmp_path / "run"), "--json"])
    assert res.exit_code == 0
    row = json.loads(res.output)["stages"][0]
    assert row["stage"] == "extract" and row["peak_rss_mb"] >= ALLOC_MB * 0.9
    table = CliRunner().invoke(app, ["status", "--run", str(tmp_path / "run")])
    assert "peak RSS" in table.output
