"""Out-of-range and non-finite numbers for every numeric option of every command.

The cases are generated from the Typer command definitions (every ``int`` / ``float`` option,
including tuples and repeated options), not listed by hand: a new numeric option is covered
the day it is added, and must have both bounds.
"""

from __future__ import annotations

import inspect
import typing
from pathlib import Path

import pytest

from geoworld_cli.cli.app import app

HUGE_INTS = ["99999999999999999999", "-99999999999999999999"]
BAD_FLOATS = ["nan", "inf", "-inf", "1e308", "-1e308"]
#: Option names whose config key is spelled differently.
KEY_ALIASES = {"T": "horizon", "lambda": "lam"}


def _commands(typer_app, prefix=()):
    for c in typer_app.registered_commands:
        yield prefix + (c.name or c.callback.__name__,), c.callback
    for g in typer_app.registered_groups:
        yield from _commands(g.typer_instance, prefix + (g.name,))


def numeric_options() -> list[tuple[tuple[str, ...], str, str, type, int]]:
    """(command, option flag, parameter name, int|float, values per flag) for every option."""
    found = []
    for name, fn in _commands(app):
        hints = typing.get_type_hints(fn, include_extras=True)
        for pname in inspect.signature(fn).parameters:
            hint = hints[pname]
            meta = getattr(hint, "__metadata__", ())
            info = next((m for m in meta if type(m).__name__ == "OptionInfo"), None)
            if info is None:
                continue
            base = typing.get_args(hint)[0]
            args = [a for a in typing.get_args(base) if a is not type(None)] or [base]
            tp = args[0]
            inner = typing.get_args(tp)
            kind = tp if tp in (int, float) else (inner[0] if inner else None)
            if kind not in (int, float):
                continue
            nargs = len(inner) if typing.get_origin(tp) is tuple else 1
            decls = list(info.param_decls)
            if isinstance(info.default, str) and info.default.startswith("-"):
                decls.insert(0, info.default)  # Annotated[..., typer.Option("--flag")]
            flags = [d for d in decls if d.startswith("-")]
            flag = flags[0] if flags else "--" + pname.replace("_", "-")
            found.append((name, flag, pname, kind, nargs))
    return found


OPTIONS = numeric_options()
#: The default run tries one value per option (the first of each list); ``-m faults`` all.
CASES = [
    pytest.param(
        cmd,
        flag,
        pname,
        value,
        nargs,
        id=f"{' '.join(cmd)} {flag} {value}",
        marks=() if i == 0 else pytest.mark.faults,
    )
    for cmd, flag, pname, kind, nargs in OPTIONS
    for i, value in enumerate(
        HUGE_INTS if kind is int else ["nan", "inf", "-inf", "1e308", "-1e308"]
    )
]


def test_the_generator_sees_every_command():
    commands = {cmd[0] for cmd, *_ in OPTIONS}
    assert {"synth", "extract", "sft", "grl", "plan", "evaluate", "landscape", "demo"} <= commands
    assert len(OPTIONS) >= 90  # about 100 numeric options today


def _base_args(cmd: tuple[str, ...], tmp: Path) -> list[str]:
    if cmd[0] == "synth":
        return ["synth", "--out", str(tmp / "out"), "--preset", "test"]
    if cmd[0] == "dataset":
        return [*cmd, "--dataset", "synthetic", "--data-root", str(tmp / "data")]
    if cmd[0] == "extract":
        return ["extract", "--run", str(tmp / "run"), "--data-root", str(tmp / "data")]
    if cmd[0] == "demo":
        return ["demo", "--run", str(tmp / "run"), "--preset", "test"]
    if cmd[0] == "sweep":
        return ["sweep", "--root", str(tmp / "run")]
    return [*cmd, "--run", str(tmp / "run")]


@pytest.mark.parametrize(("cmd", "flag", "pname", "value", "nargs"), CASES)
def test_out_of_range_number_is_a_clean_error(probe, tmp_path, cmd, flag, pname, value, nargs):
    args = [*_base_args(cmd, tmp_path), flag, *([value] * nargs)]
    out = probe.cli(args)
    probe.expect_error(out)
    key = KEY_ALIASES.get(flag.lstrip("-"), pname).removesuffix("s")
    line = out.stderr.strip()
    assert key in line or key.replace("_", "-") in line, (key, line)
    # nothing was written: no run directory, no dataset folder
    assert not (tmp_path / "run").exists() and not (tmp_path / "out").exists()
