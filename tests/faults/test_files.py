"""Hostile files: non-UTF-8 bytes, deep nesting, wrong shapes (recipes, annotations, manifests)."""

from __future__ import annotations

from pathlib import Path

NESTED = "[" * 100_000


def test_recipe_with_a_non_utf8_byte_names_file_and_offset(probe, tmp_path: Path):
    cfg = tmp_path / "recipe.toml"
    cfg.write_bytes(b"[sft]\nlr = 0.1\n# caf\xe9\n")
    for command in ("synth", "extract", "sft", "grl", "plan", "evaluate", "landscape", "demo"):
        args = [command, "--config", cfg]
        args += ["--out", tmp_path / "o"] if command == "synth" else ["--run", tmp_path / "r"]
        out = probe.cli(args)
        if command in ("evaluate", "landscape"):
            (tmp_path / "r").mkdir(exist_ok=True)  # these look for the run first
            out = probe.cli(args)
        probe.expect_error(out, mentions=f"{cfg}: byte 20")


def test_recipe_nested_too_deeply(probe, tmp_path: Path):
    cfg = tmp_path / "deep.toml"
    cfg.write_text("x = " + NESTED)
    out = probe.cli(["sft", "--run", tmp_path / "r", "--config", cfg])
    probe.expect_error(out, mentions=str(cfg))
