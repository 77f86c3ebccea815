"""The run directory under faults: damaged manifests, full disks, read-only runs, Ctrl-C."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from faultlib import Outcome, readonly_prefix

from geoworld_cli.errors import StageFailed
from geoworld_cli.run import RunDir, atomic_path, execute_stage


@dataclass
class Cfg:
    n: int = 3


def _writer(ctx):
    (ctx.out / "data.txt").write_text(str(ctx.cfg.n))
    return {"n": ctx.cfg.n}


WRONG_SHAPES = [
    b"[1, 2, 3]",
    b'"text"',
    b'{"stages": [1]}',
    b'{"stages": {"sft": 1}}',
    b'{"stages": {"sft": {"status": 5}}}',
    b'{"stages": {"sft": {"status": "done", "inputs": {"a": 1}}}}',
    b'{"stages": {"sft": {"status": "done", "inputs": [1]}}}',
    b'{"stages": {"extract": {"status": "done", "out_dir": 7}}}',
    b"[" * 100_000,
    b'{"stages": {}, "x": "\xff"}',
]


@pytest.mark.parametrize("doc", WRONG_SHAPES, ids=range(len(WRONG_SHAPES)))
@pytest.mark.parametrize("command", ["status", "sft", "plan", "evaluate", "landscape"])
def test_damaged_manifest_is_a_clean_error(probe, tmp_path: Path, doc: bytes, command: str):
    run = tmp_path / "run"
    run.mkdir()
    (run / "manifest.json").write_bytes(doc)
    out = probe.cli([command, "--run", run])
    probe.expect_error(out, mentions="run directory damaged")
    probe.data_check((run / "manifest.json").read_bytes() == doc, "manifest was rewritten")


def test_disk_full_before_the_config_is_written(tmp_path: Path, monkeypatch):
    import geoworld_cli.run.stage as stage

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run/config"))

    monkeypatch.setattr(stage, "atomic_write_json", full)
    run = RunDir(tmp_path / "run")
    with pytest.raises(StageFailed, match="No space left on device"):
        execute_stage(run, "demo", Cfg(), {}, _writer)
    assert run.record("demo") is None  # nothing half-recorded


def test_disk_full_while_recording_a_failure_keeps_the_first_error(tmp_path: Path, monkeypatch):
    run = RunDir(tmp_path / "run")
    calls = []
    original = RunDir.update_record

    def update(self, key, **fields):
        calls.append(fields.get("status"))
        if fields.get("status") == "failed":
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, key, **fields)

    monkeypatch.setattr(RunDir, "update_record", update)

    def body(ctx):
        raise ValueError("the real reason")

    with pytest.raises(StageFailed, match="the real reason"):
        execute_stage(run, "demo", Cfg(), {}, body)
    assert calls == ["running", "failed"]


def test_ctrl_c_is_recorded_as_interrupted(probe, tmp_path: Path):
    run = RunDir(tmp_path / "run")

    def body(ctx):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        execute_stage(run, "demo", Cfg(), {}, body)
    assert run.record("demo")["status"] == "interrupted"
    assert run.stage_state("demo")[0] == "interrupted"
    out = probe.cli(["status", "--run", tmp_path / "run"])
    assert out.exit_code == 0 and "interrupted" in out.stdout and "failed" not in out.stdout
    again = execute_stage(run, "demo", Cfg(), {}, _writer)  # a rerun resumes
    assert not again.skipped and run.record("demo")["status"] == "done"


def test_safetensors_artifacts_get_the_umask_mode(tmp_path: Path):
    import torch
    from safetensors.torch import save_file

    umask = os.umask(0o022)
    os.umask(umask)
    path = tmp_path / "model.safetensors"
    with atomic_path(path) as tmp:
        save_file({"w": torch.zeros(2)}, str(tmp))
    assert oct(path.stat().st_mode & 0o777) == oct(0o666 & ~umask)


def test_trained_stage_files_all_have_one_mode(tmp_path: Path):
    from geoworld_cli.models import ModelConfig, WorldModel
    from geoworld_cli.models.checkpoint import save_world_model

    cfg = ModelConfig(preset="tiny", feature_dim=8, num_actions=3)
    save_world_model(WorldModel(cfg), tmp_path / "model.safetensors")
    (tmp_path / "summary.json").write_text("{}")
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert len(set(modes.values())) == 1, modes


READ_ONLY_SCRIPT = """
import sys
from dataclasses import dataclass
from geoworld_cli.cli.common import handle_errors
from geoworld_cli.run import RunDir, execute_stage

@dataclass
class Cfg:
    n: int = 3

def body(ctx):
    (ctx.out / "data.txt").write_text(str(ctx.cfg.n))
    return {}

@handle_errors
def main():
    out = execute_stage(RunDir(sys.argv[1], create=False), "demo", Cfg(int(sys.argv[2])), {}, body)
    print("skipped" if out.skipped else "ran")

import typer

try:
    main()
except typer.Exit as e:
    raise SystemExit(e.exit_code) from None
"""


@pytest.mark.parametrize("with_locks", [True, False])
def test_read_only_run_directory(probe, tmp_path: Path, with_locks: bool):
    run = RunDir(tmp_path / "run")
    execute_stage(run, "demo", Cfg(3), {}, _writer)
    if not with_locks:
        import shutil

        shutil.rmtree(tmp_path / "run" / ".locks")
    prefix = readonly_prefix(tmp_path / "run")
    if prefix is None:
        pytest.skip("cannot bind-mount a folder read-only here (needs unshare -m and mount)")
    before = sorted((p.relative_to(tmp_path), p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    script = tmp_path / "ro.py"
    script.write_text(READ_ONLY_SCRIPT)
    cmd = [*prefix, sys.executable, str(script), str(tmp_path / "run")]
    up_to_date = subprocess.run([*cmd, "3"], capture_output=True, text=True, timeout=120)
    assert up_to_date.returncode == 0 and up_to_date.stdout.strip() == "skipped", up_to_date
    stale = subprocess.run([*cmd, "4"], capture_output=True, text=True, timeout=120)
    probe.expect_error(_outcome(stale), mentions=f"run directory {tmp_path / 'run'}")
    after = sorted((p.relative_to(tmp_path), p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    probe.data_check(before == [a for a in after if a[0].name != "ro.py"], "read-only run changed")


def _outcome(proc):
    return Outcome(proc.returncode, proc.stdout, proc.stderr)
