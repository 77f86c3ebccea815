"""The CLI shell: --version, --help speed, status on empty and populated runs, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from typer.testing import CliRunner

from geoworld_cli import __version__
from geoworld_cli.cli.app import app
from geoworld_cli.run import RunDir, execute_stage

runner = CliRunner()


@dataclass
class Cfg:
    n: int = 1


def test_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"geoworld {__version__}"


def test_help_lists_commands_and_does_not_import_torch():
    code = (
        "import sys; from geoworld_cli.cli.app import app; "
        "print('torch' in sys.modules, 'transformers' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0 and "status" in res.output


def test_status_missing_run_exits_2_with_one_line(tmp_path: Path):
    res = runner.invoke(app, ["status", "--run", str(tmp_path / "nope")])
    assert res.exit_code == 2
    assert "does not exist" in res.output and "Traceback" not in res.output


def test_status_empty_and_populated(tmp_path: Path):
    run = RunDir(tmp_path / "run")
    res = runner.invoke(app, ["status", "--run", str(run.root), "--json"])
    assert res.exit_code == 0 and json.loads(res.output)["stages"] == []

    src = tmp_path / "in.txt"
    src.write_text("a")
    execute_stage(run, "extract", Cfg(), {"src": src}, lambda ctx: {})
    execute_stage(run, "sft", Cfg(), {}, lambda ctx: {})
    src.write_text("changed!")
    res = runner.invoke(app, ["status", "--run", str(run.root), "--json"])
    rows = {r["stage"]: r for r in json.loads(res.output)["stages"]}
    assert [r for r in rows] == ["extract", "sft"]
    assert rows["extract"]["state"] == "stale" and rows["sft"]["state"] == "up to date"

    res = runner.invoke(app, ["status", "--run", str(run.root)])
    assert res.exit_code == 0 and "stale" in res.output and "up to date" in res.output


def test_status_reads_env_var(tmp_path: Path):
    RunDir(tmp_path / "envrun")
    res = runner.invoke(app, ["status", "--json"], env={"GEOWORLD_RUN": str(tmp_path / "envrun")})
    assert res.exit_code == 0 and json.loads(res.output)["run"] == str(tmp_path / "envrun")


def test_status_on_a_file_says_it_is_not_a_folder(tmp_path: Path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    res = runner.invoke(app, ["status", "--run", str(f)])
    assert res.exit_code == 2 and "exists but is not a folder" in res.output
