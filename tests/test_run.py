"""Run directory: atomic writes, manifest, locks, up-to-date / stale / failed logic."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from dataclasses import dataclass
from pathlib import Path

import pytest

from geoworld_cli.errors import ConfigError, RunBusyError, RunError, StageFailed
from geoworld_cli.run import RunDir, atomic_path, atomic_write_json, execute_stage
from geoworld_cli.run.fingerprint import config_hash, path_fingerprint


@dataclass
class Cfg:
    n: int = 3


def _writer(ctx):
    (ctx.out / "data.txt").write_text(str(ctx.cfg.n))
    return {"n": ctx.cfg.n}


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path: Path):
    p = tmp_path / "a.json"
    atomic_write_json(p, {"x": 1})
    atomic_write_json(p, {"x": 2})
    assert json.loads(p.read_text()) == {"x": 2}
    assert [q.name for q in tmp_path.iterdir()] == ["a.json"]


def test_atomic_path_keeps_previous_version_on_error(tmp_path: Path):
    p = tmp_path / "t.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_text("half-written")
        raise RuntimeError("killed mid-write")
    assert p.read_text() == "old"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["t.txt"]


def test_ctrl_c_while_the_temp_file_is_made_leaves_nothing(tmp_path: Path, monkeypatch):
    """The interrupt can land right after the temp file exists, before the writer starts
    (seen once in tests/faults/test_extract_interrupt.py under load): no file may remain."""
    import geoworld_cli.run.atomic as atomic

    real_close, calls = os.close, []

    def close_then_interrupt(fd):
        real_close(fd)
        calls.append(fd)
        raise KeyboardInterrupt

    p = tmp_path / "t.txt"
    p.write_text("old")
    monkeypatch.setattr(atomic.os, "close", close_then_interrupt)
    with pytest.raises(KeyboardInterrupt), atomic_path(p) as tmp:
        tmp.write_text("never reached")
    monkeypatch.undo()
    assert calls  # the interrupt came after the file was created
    assert p.read_text() == "old"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["t.txt"]


def test_config_hash_is_order_independent_and_value_sensitive():
    assert config_hash({"a": 1, "b": 2}) == config_hash({"b": 2, "a": 1})
    assert config_hash(Cfg(3)) != config_hash(Cfg(4))


def test_stage_runs_then_is_up_to_date_then_reruns_on_change(tmp_path: Path):
    run = RunDir(tmp_path / "run")
    src = tmp_path / "input.txt"
    src.write_text("v1")
    first = execute_stage(run, "demo", Cfg(3), {"src": src}, _writer)
    assert not first.skipped and first.result == {"n": 3}
    rec = run.record("demo")
    assert rec["status"] == "done" and rec["config_hash"] == config_hash(Cfg(3))
    assert rec["outputs"] == ["demo/data.txt"]
    assert json.loads(run.path("config", "demo.json").read_text()) == {"n": 3}
    assert run.stage_state("demo") == ("up to date", "")

    again = execute_stage(run, "demo", Cfg(3), {"src": src}, _writer)
    assert again.skipped and again.result == {"n": 3}
    forced = execute_stage(run, "demo", Cfg(3), {"src": src}, _writer, force=True)
    assert not forced.skipped

    changed = execute_stage(run, "demo", Cfg(5), {"src": src}, _writer)
    assert not changed.skipped and (run.path("demo", "data.txt").read_text() == "5")

    # Touching an input (same content) keeps it up to date; new content makes it stale and
    # the next call reruns it.
    os.utime(src, ns=(1, 1))
    assert run.stage_state("demo") == ("up to date", "")
    src.write_text("v2")
    state, detail = run.stage_state("demo")
    assert state == "stale" and "src" in detail
    assert not execute_stage(run, "demo", Cfg(5), {"src": src}, _writer).skipped


def test_deleted_outputs_make_the_stage_stale(tmp_path: Path):
    run = RunDir(tmp_path / "run")
    execute_stage(run, "demo", Cfg(), {}, _writer)
    run.path("demo", "data.txt").unlink()
    assert run.stage_state("demo")[0] == "stale"
    assert not execute_stage(run, "demo", Cfg(), {}, _writer).skipped


def test_crash_marks_failed_and_keeps_previous_outputs(tmp_path: Path):
    run = RunDir(tmp_path / "run")
    execute_stage(run, "demo", Cfg(1), {}, _writer)

    def boom(ctx):
        raise ZeroDivisionError("bad math")

    with pytest.raises(StageFailed, match="bad math"):
        execute_stage(run, "demo", Cfg(2), {}, boom)
    rec = run.record("demo")
    assert rec["status"] == "failed" and "ZeroDivisionError" in rec["error"]
    assert "Traceback" in rec["traceback"]
    assert run.path("demo", "data.txt").read_text() == "1"
    assert run.stage_state("demo")[0] == "failed"


def test_user_error_in_stage_propagates_as_is(tmp_path: Path):
    run = RunDir(tmp_path / "run")

    def bad(ctx):
        raise ConfigError("invalid lr = -1: expected a positive number")

    with pytest.raises(ConfigError):
        execute_stage(run, "demo", Cfg(), {}, bad)
    assert run.record("demo")["error"] == "invalid lr = -1: expected a positive number"


def _hold_lock(root: str, ready, release):
    run = RunDir(root)
    with run.stage_lock("demo"):
        ready.set()
        release.wait(10)


def test_second_process_gets_busy_error(tmp_path: Path):
    ctx = mp.get_context("fork")
    ready, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_lock, args=(str(tmp_path / "run"), ready, release))
    p.start()
    try:
        assert ready.wait(10)
        run = RunDir(tmp_path / "run")
        with pytest.raises(RunBusyError, match="busy"):
            execute_stage(run, "demo", Cfg(), {}, _writer)
        assert run.is_locked("demo")
    finally:
        release.set()
        p.join(10)
    assert not RunDir(tmp_path / "run").is_locked("demo")


def test_interrupted_stage_is_reported(tmp_path: Path):
    run = RunDir(tmp_path / "run")
    run.update_record("demo", status="running", started_at="2026-01-01T00:00:00+00:00")
    assert run.stage_state("demo")[0] == "interrupted"


def test_find_searches_the_from_run(tmp_path: Path):
    base = RunDir(tmp_path / "base")
    execute_stage(base, "extract", Cfg(), {}, _writer)
    child = RunDir(tmp_path / "child", source=base)
    assert child.find("extract").root == base.root
    with pytest.raises(RunError, match="stage 'sft' has not completed"):
        child.find("sft")


def test_missing_run_dir_without_create(tmp_path: Path):
    with pytest.raises(RunError, match="does not exist"):
        RunDir(tmp_path / "nope", create=False)


def test_path_fingerprint_tracks_folder_contents(tmp_path: Path):
    d = tmp_path / "d"
    d.mkdir()
    (d / "a").write_text("1")
    fp = path_fingerprint(d)
    (d / ".tmp-hidden").write_text("x")  # in-flight temp files do not count
    assert path_fingerprint(d) == fp
    (d / "b").write_text("2")
    assert path_fingerprint(d) != fp
    assert path_fingerprint(tmp_path / "missing") == "missing"


def test_atomic_writes_get_the_umask_mode_not_0600(tmp_path: Path):
    p = tmp_path / "shared.json"
    atomic_write_json(p, {"x": 1})
    umask = os.umask(0)
    os.umask(umask)
    assert p.stat().st_mode & 0o777 == 0o666 & ~umask


def test_dangling_link_in_an_input_folder_does_not_crash_fingerprinting(tmp_path: Path):
    d = tmp_path / "videos"
    d.mkdir()
    (d / "ok.mp4").write_bytes(b"x")
    (d / "gone.mp4").symlink_to(tmp_path / "nowhere.mp4")
    fp = path_fingerprint(d)
    assert fp != "missing" and fp == path_fingerprint(d)
    run = RunDir(tmp_path / "run")
    assert not execute_stage(run, "demo", Cfg(), {"videos": d}, _writer).skipped
