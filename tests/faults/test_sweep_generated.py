"""Generated hostile sweep recipes: every ``[sweep]`` key, and every field of the base
``[sft]`` / ``[grl]`` / ``[plan]`` tables and of the grid, given every wrong type.

The fields are read from the stage config dataclasses (a new field is covered the day it is
added). Each recipe runs ``geoworld sweep --recipe R.toml --dry-run`` (and, for the ``[sweep]``
keys, without ``--dry-run`` too) in a child process capped at 3 GB with a per-case timeout
(``isolated.py``). Each must be exit 2 with one line — or, for a value of the right type,
accepted — never a traceback, a crash or a hang; and nothing is written anywhere (every case is
refused, or a dry run, before a folder is made), checked by a snapshot of the whole test folder.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import pytest
from faultlib import COUNTS, Probe
from isolated import changed, count_crash, run_isolated, snapshot

pytestmark = pytest.mark.faults

#: TOML spellings of one value of each type (and the strings TOML can carry for numbers).
WRONG = {
    "int": "5",
    "negative": "-3",
    "huge-int": "9223372036854775807",
    "float": "3.5",
    "nan": "nan",
    "inf": "-inf",
    "str": '"x"',
    "nan-str": '"nan"',
    "empty-str": '""',
    "bool": "true",
    "list": "[1, 2]",
    "empty-list": "[]",
    "nested-list": "[[1], [2]]",
    "table": "{ a = 1 }",
    "datetime": "1979-05-27T07:32:00Z",
}
#: The wrong values tried as grid values (each field's type errors; the base table tries all).
GRID_VALUES = ("huge-int", "float", "nan", "str", "bool", "nested-list")
#: Which of WRONG each [sweep] key may accept (then the dry run may pass).
SWEEP_KEYS = {
    "root": {"str", "nan-str"},
    "from": {"str", "nan-str"},  # --from on the command line wins (the type is still checked)
    "grid": set(),
    "variants": {"empty-list"},
    "seeds": {"int", "list"},
    "stages": set(),
    "jobs": {"int"},
}
BASE = """
[sweep]
root = {root!r}
stages = ["sft", "plan"]
{line}

[sweep.grid]
"sft.lam" = [0.25, 0.5]

[sft]
preset = "tiny"
max_steps = 4

[plan]
horizons = [3]
"""


def recipe(root: Path, line: str, extra: str = "") -> str:
    text = BASE.format(root=str(root), line=line) + extra
    return text


def stage_fields() -> list[tuple[str, str, str]]:
    """(stage, field, type text) for every field of the swept stages' configs."""
    from geoworld_cli.run.sweep import STAGES, stage_class

    out = []
    for stage in STAGES:
        cls = stage_class(stage)
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            out.append((stage, f.name, str(hints.get(f.name, f.type))))
    return out


def test_the_generator_sees_every_stage_field():
    fields = stage_fields()
    assert {s for s, *_ in fields} == {"sft", "grl", "plan"}
    assert len(fields) >= 80  # about 94 today


def run_and_check(probe: Probe, tmp: Path, cases: list[dict], may_accept: dict[str, bool]):
    before = snapshot(tmp)
    results = run_isolated(cases, cap=3 << 30, per_case=60)
    problems = []
    for case in cases:
        cid = case["id"]
        try:
            res = results[cid]
            count_crash(res, cid)
            if may_accept[cid]:
                probe.expect_ok_or_error(res.outcome)
            else:
                probe.expect_error(res.outcome)
        except AssertionError as e:
            problems.append(f"{cid}: {str(e)[:300]}")
    outside = changed(before, snapshot(tmp))
    try:
        probe.data_check(not outside, f"a refused or dry-run sweep wrote: {outside[:5]}")
    except AssertionError as e:
        problems.append(str(e))
    ids = " ".join(p.split(":", 1)[0] for p in problems)
    assert not problems, f"{len(problems)} of {len(cases)} cases ({ids}):\n" + "\n".join(
        problems[:15]
    )


def test_every_sweep_key_with_every_wrong_type(probe, tmp_path):
    cases, may = [], {}
    src = tmp_path / "src"
    src.mkdir()
    for key, ok_types in SWEEP_KEYS.items():
        for name, value in WRONG.items():
            path = tmp_path / "recipes" / f"{key}-{name}.toml"
            path.parent.mkdir(exist_ok=True)
            root = tmp_path / "root"
            text = recipe(root, "" if key in ("root", "grid", "stages") else f"{key} = {value}")
            if key in ("root", "stages"):  # replace the base recipe's own line
                old = f"root = {str(root)!r}" if key == "root" else 'stages = ["sft", "plan"]'
                text = text.replace(old, f"{key} = {value}")
            if key == "grid":
                text = text.replace('[sweep.grid]\n"sft.lam" = [0.25, 0.5]\n', "")
                text = text.replace("[sweep]\n", f"[sweep]\ngrid = {value}\n")
            path.write_text(text)
            accept = name in ok_types
            args = ["sweep", "--recipe", path, "--from", src]
            cases.append({"id": f"{key}-{name}-dry", "args": [*args, "--dry-run"]})
            may[f"{key}-{name}-dry"] = accept
            if not accept:  # refused before anything is written, so cheap without --dry-run
                cases.append({"id": f"{key}-{name}-run", "args": args})
                may[f"{key}-{name}-run"] = False
    # a root that resolves outside the test folder is never made by a dry run: skip writes
    # elsewhere by keeping the relative spellings ("x", "nan") under tmp_path (cwd is the repo)
    for case in cases:
        if case["id"].startswith("root-") and may[case["id"]]:
            case["args"] = [*case["args"], "--root", tmp_path / "root"]
    run_and_check(probe, tmp_path, cases, may)
    assert COUNTS.inputs_tried > 0


def _may_accept(type_text: str, name: str) -> bool:
    """Whether a value of WRONG[name] could be valid for a field typed ``type_text``."""
    t = type_text.lower()
    if name in ("int", "negative", "huge-int"):
        return "int" in t or "float" in t
    if name in ("float",):
        return "float" in t
    if name in ("str", "nan-str", "empty-str"):
        return "str" in t or "literal" in t or "method" in t or "objective" in t
    if name == "bool":
        return "bool" in t
    if name in ("list", "nested-list", "empty-list"):
        return "list" in t
    return False


@pytest.mark.parametrize("where", ["base", "grid"])
def test_every_stage_field_with_every_wrong_type(probe, tmp_path, where):
    """Each field of [sft] / [grl] / [plan] given each wrong type, in the base table or as the
    values of a grid key: exit 2 with one line (a value of the right type may pass)."""
    cases, may = [], {}
    src = tmp_path / "src"
    src.mkdir()
    (tmp_path / "recipes").mkdir()
    for stage, field, type_text in stage_fields():
        for name, value in WRONG.items():
            if where == "grid" and name not in GRID_VALUES:
                continue  # the base table's cases check the same config fields
            cid = f"{where}-{stage}.{field}-{name}"
            path = tmp_path / "recipes" / f"{cid}.toml"
            text = recipe(tmp_path / "root", "")
            if where == "base":
                table = f"[{stage}]\n"
                if table in text:
                    text = text.replace(table, f"{table}{field} = {value}\n")
                else:
                    text += f"\n{table}{field} = {value}\n"
                text = text.replace('preset = "tiny"\n', "") if field == "preset" else text
                text = text.replace("horizons = [3]\n", "") if field == "horizons" else text
                text = text.replace("max_steps = 4\n", "") if field == "max_steps" else text
            else:
                text = text.replace('"sft.lam" = [0.25, 0.5]', f'"{stage}.{field}" = [{value}]')
            stages = '["sft", "grl", "plan"]' if stage == "grl" else '["sft", "plan"]'
            text = text.replace('stages = ["sft", "plan"]', f"stages = {stages}")
            path.write_text(text)
            args = ["sweep", "--recipe", path, "--from", src, "--dry-run"]
            cases.append({"id": cid, "args": args})
            # a base value every run overrides (the swept seed, the grid's sft.lam) is never
            # used, and not checked: it may pass
            overridden = where == "base" and (field == "seed" or (stage, field) == ("sft", "lam"))
            may[cid] = overridden or _may_accept(type_text, name)
    run_and_check(probe, tmp_path, cases, may)
