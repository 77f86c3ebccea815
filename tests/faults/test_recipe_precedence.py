"""Options not given on the command line never override the recipe (``--config``)."""

from __future__ import annotations

import inspect
from pathlib import Path

import pytest

from geoworld_cli.cli.app import app

#: Options that are not recipe keys (where to run, how to print, what to force).
NOT_RECIPE_KEYS = {"run", "from_run", "config", "force", "as_json", "progress"}


def _commands(typer_app, prefix=()):
    for c in typer_app.registered_commands:
        yield prefix + (c.name or c.callback.__name__,), c.callback
    for g in typer_app.registered_groups:
        yield from _commands(g.typer_instance, prefix + (g.name,))


RECIPE_COMMANDS = [
    (name, fn) for name, fn in _commands(app) if "config" in inspect.signature(fn).parameters
]


def test_every_stage_command_reads_a_recipe():
    names = {name[0] for name, _ in RECIPE_COMMANDS}
    assert {"synth", "extract", "sft", "grl", "plan", "evaluate", "landscape", "demo"} <= names


@pytest.mark.parametrize(
    ("name", "fn"), RECIPE_COMMANDS, ids=lambda x: " ".join(x) if isinstance(x, tuple) else ""
)
def test_recipe_options_default_to_not_given(name, fn):
    """A default other than None would be passed as an override and beat the recipe, unless
    the option is generated from the config (``cli/options.py``: only typed values override)."""
    generated = set(getattr(fn, "config_fields", ()))
    bad = {
        p: par.default
        for p, par in inspect.signature(fn).parameters.items()
        if p not in NOT_RECIPE_KEYS | generated
        and par.default is not None
        and par.default is not inspect.Parameter.empty
    }
    assert bad == {}, f"geoworld {' '.join(name)}: options with a default that overrides: {bad}"


def test_demo_preset_from_the_recipe_wins(tmp_path: Path, monkeypatch):
    from typer.testing import CliRunner

    import geoworld_cli.demo as demo_module

    seen = {}

    def fake_run_demo(root, cfg, **kw):
        seen["cfg"] = cfg
        raise KeyboardInterrupt  # stop here: only the resolved config matters

    monkeypatch.setattr(demo_module, "run_demo", fake_run_demo)
    recipe = tmp_path / "demo.toml"
    recipe.write_text('[demo]\npreset = "test"\n')
    res = CliRunner().invoke(app, ["demo", "--run", str(tmp_path / "d"), "--config", str(recipe)])
    assert res.exit_code == 130 and seen["cfg"].preset == "test"
    res = CliRunner().invoke(
        app, ["demo", "--run", str(tmp_path / "d"), "--config", str(recipe), "--preset", "demo"]
    )
    assert seen["cfg"].preset == "demo"  # the command line still overrides the recipe
    res = CliRunner().invoke(app, ["demo", "--run", str(tmp_path / "d")])
    assert seen["cfg"].preset == "demo"  # and without either, the default
