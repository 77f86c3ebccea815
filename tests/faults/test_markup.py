"""Bracket / markup text in paths, option values and error messages is printed literally."""

from __future__ import annotations

from pathlib import Path

import pytest

from geoworld_cli.cli.common import print_error

BRACKETS = ["x[/].toml", "[bold]red[/bold].toml", "a[sft]b.toml", "[link=file:///etc]z.toml", "]["]


@pytest.mark.parametrize("name", BRACKETS)
def test_missing_config_with_brackets_is_named_literally(probe, tmp_path: Path, name: str):
    path = tmp_path / "cfg" / name
    out = probe.cli(["sft", "--run", tmp_path / "r", "--config", path])
    probe.expect_error(out, mentions=str(path))


@pytest.mark.parametrize("command", ["extract", "sft", "grl", "plan", "evaluate", "landscape"])
def test_run_dir_with_brackets_in_errors(probe, tmp_path: Path, command: str):
    run = tmp_path / "run[/]x[bold]"
    cfg = tmp_path / "c[bold][x].toml"
    cfg.write_text(f"[{command}]\nno_such_key = 1\n")
    args = [command, "--run", run, "--config", cfg]
    out = probe.cli(args)
    probe.expect_error(out, mentions=str(cfg))


def test_table_name_in_message_is_not_swallowed(probe, tmp_path: Path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("lr = 1\n")
    out = probe.cli(["sft", "--run", tmp_path / "r", "--config", cfg])
    probe.expect_error(out, mentions="[sft]")


def test_range_in_message_is_printed(probe, tmp_path: Path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[sft]\nlr = "fast"\n')
    out = probe.cli(["sft", "--run", tmp_path / "r", "--config", cfg])
    probe.expect_error(out, mentions="[sft] key 'lr'")


def test_print_error_keeps_markup_like_text(capsys):
    print_error("expected a number in [0.1, 10.0] for [bold]x[/]")
    assert (
        capsys.readouterr().err.strip() == "error: expected a number in [0.1, 10.0] for [bold]x[/]"
    )


def test_status_detail_with_brackets(probe, tmp_path: Path):
    from geoworld_cli.run import RunDir

    run = RunDir(tmp_path / "r")
    run.update_record("sft", status="failed", error="bad value [/] in [sft]")
    out = probe.cli(["status", "--run", tmp_path / "r"])
    assert out.exit_code == 0 and out.exception is None
    assert "[/] in [sft]" in out.stdout
