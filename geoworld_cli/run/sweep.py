"""Sweeps: a grid of config overrides × seeds, expanded into runs that share one source run.

A sweep (``geoworld sweep``, or a recipe's ``[sweep]`` table) has a ``root`` folder, a
``from`` run holding the shared extract (and, for a GRL-only sweep, the shared SFT), a
``grid`` of ``"<stage>.<field>" = [values]`` (fields of SFTConfig / GRLConfig / PlanConfig;
the CLI spellings ``lambda`` and dashes are accepted), optional named ``variants`` (override
sets, each one point, crossed with the grid), ``seeds`` (a count or a list; each seed is the
``seed`` of every stage), and the ``stages`` to run per point (default sft → grl → plan).

Each point becomes the run ``ROOT/<name>`` (e.g. ``lam0.25-beta0-seed1``) with its own recipe
``ROOT/<name>/sweep.toml`` (the base recipe's tables plus the point's overrides) and runs its
stages one after the other as ``geoworld --quiet <stage> --run ROOT/<name> --from FROM
--config ROOT/<name>/sweep.toml``. Stages skip when up to date, so rerunning the sweep after
an interruption resumes it. ``ROOT/sweep.json`` records the grid and each run's state.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geoworld_cli.errors import ConfigError

STAGES = ("sft", "grl", "plan")
STATE_FILE = "sweep.json"
RECIPE_FILE = "sweep.toml"


def stage_class(stage: str) -> type:
    """The config dataclass of a sweepable stage."""
    if stage == "sft":
        from geoworld_cli.training.sft import SFTConfig as cls
    elif stage == "grl":
        from geoworld_cli.training.grl import GRLConfig as cls
    elif stage == "plan":
        from geoworld_cli.planning.config import PlanConfig as cls
    else:
        raise ConfigError(f"sweep: stage {stage!r} is not sweepable; expected sft, grl or plan")
    return cls


def stage_fields(stage: str) -> set[str]:
    """The config fields of a sweepable stage."""
    return {f.name for f in dataclasses.fields(stage_class(stage))}


def option_spellings(stage: str) -> dict[str, str]:
    """CLI spellings of a stage's fields that differ from the field name (``lambda`` → ``lam``),
    read from the fields' own flags (``config.setting``)."""
    out = {}
    for f in dataclasses.fields(stage_class(stage)):
        for flag in f.metadata.get("flags", ()):
            name = flag.split("/")[0]
            if name.startswith("--") and name[2:].replace("-", "_") != f.name:
                out[name[2:]] = f.name
    return out


def normalise_key(key: str) -> str:
    """``"sft.lambda"`` -> ``"sft.lam"``; checks that the stage has the field."""
    stage, sep, name = key.strip().partition(".")
    if not sep or not name:
        raise ConfigError(f"sweep: {key!r} is not of the form <stage>.<field>, e.g. sft.lam")
    fields = stage_fields(stage)
    name = option_spellings(stage).get(name, name).replace("-", "_")
    if name not in fields:
        raise ConfigError(
            f"sweep: {stage} has no setting {name!r}; expected one of " + ", ".join(sorted(fields))
        )
    return f"{stage}.{name}"


def parse_value(text: str) -> Any:
    """A TOML value (``0.25``, ``true``, ``[3, 4]``, ``"hinge"``), else the bare string."""
    try:
        return tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def parse_set(option: str) -> tuple[str, list[Any]]:
    """``"sft.lam=0.25,0.5"`` -> ``("sft.lam", [0.25, 0.5])``."""
    key, sep, values = option.partition("=")
    if not sep or not values.strip():
        raise ConfigError(f"--set {option!r}: expected <stage>.<field>=v1,v2,...")
    return normalise_key(key), [parse_value(v) for v in _split_values(values)]


def _split_values(text: str) -> list[str]:
    """Split on commas outside brackets and quotes (so ``[3,4],[5]`` is two values)."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    out.append(cur)
    return [v for v in out if v.strip()]


@dataclass
class Point:
    """One run of the sweep: its folder name and its overrides."""

    name: str
    overrides: dict[str, Any]  # "<stage>.<field>" -> value (seeds included)
    seed: int


@dataclass
class SweepSpec:
    root: Path
    source: Path | None
    grid: dict[str, list[Any]] = field(default_factory=dict)
    variants: list[dict[str, Any]] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [0])
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    recipe: dict[str, dict[str, Any]] = field(default_factory=dict)  # base [sft] [grl] [plan]

    def points(self) -> list[Point]:
        """The grid × variants × seeds, in a stable order."""
        keys = list(self.grid)
        variants = self.variants or [{}]
        out = []
        for values in itertools.product(*(self.grid[k] for k in keys)):
            for variant in variants:
                for seed in self.seeds:
                    over = {k: v for k, v in variant.items() if k != "name"}
                    over.update(dict(zip(keys, values, strict=True)))
                    parts = [str(variant["name"])] if variant.get("name") else []
                    parts += [
                        f"{k.split('.', 1)[1]}{_tag(v)}" for k, v in zip(keys, values, strict=True)
                    ]
                    parts.append(f"seed{seed}")
                    for stage in self.stages:
                        over.setdefault(f"{stage}.seed", seed)
                    out.append(Point("-".join(parts), over, seed))
        names = [p.name for p in out]
        if len(set(names)) != len(names):
            raise ConfigError("sweep: two points get the same run name; name the variants")
        return out

    def run_recipe(self, point: Point) -> dict[str, dict[str, Any]]:
        """The recipe of one run: the base tables with the point's overrides."""
        tables = {s: dict(self.recipe.get(s, {})) for s in STAGES}
        for key, value in point.overrides.items():
            stage, name = key.split(".", 1)
            tables[stage][name] = value
        if "grl" in self.stages and "checkpoint" not in tables["plan"]:
            tables["plan"]["checkpoint"] = "grl"
        return {s: t for s, t in tables.items() if t}


def _tag(value: Any) -> str:
    text = f"{value:g}" if isinstance(value, float) else str(value)
    return re.sub(r"[^A-Za-z0-9.+_]+", "_", text).strip("_") or "x"


#: Most seeds per grid point (a typo such as --seeds 100000 would queue that many runs).
MAX_SEEDS = 1000


def spec_from(
    recipe: dict[str, Any],
    source_name: str,
    root: Path | None,
    from_run: Path | None,
    sets: list[str],
    seeds: int | None,
    stages: list[str] | None,
) -> SweepSpec:
    """The sweep of a recipe's ``[sweep]`` table, updated by the command line."""
    table = dict(recipe.get("sweep", {}))
    known = {"root", "from", "grid", "variants", "seeds", "stages", "jobs"}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(
            f"{source_name} [sweep]: unknown key {unknown[0]!r}; expected "
            + ", ".join(sorted(known))
        )
    root = root or (Path(table["root"]) if "root" in table else None)
    if root is None:
        raise ConfigError("sweep: give --root DIR (or root = ... in the recipe's [sweep])")
    source = from_run or (Path(table["from"]) if "from" in table else None)
    grid: dict[str, list[Any]] = {}
    for key, values in dict(table.get("grid", {})).items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{source_name} [sweep.grid] {key}: expected a non-empty list")
        grid[normalise_key(key)] = values
    for option in sets:
        key, values = parse_set(option)
        grid[key] = values
    variants = []
    for i, v in enumerate(table.get("variants", [])):
        if not isinstance(v, dict):
            raise ConfigError(f"{source_name} [[sweep.variants]] #{i + 1}: expected a table")
        variants.append({("name" if k == "name" else normalise_key(k)): x for k, x in v.items()})
    n = seeds if seeds is not None else table.get("seeds", 1)
    if isinstance(n, int) and not 1 <= n <= MAX_SEEDS:
        raise ConfigError(f"sweep: seeds = {n!r}; expected a count in [1, {MAX_SEEDS}]")
    seed_list = list(range(n)) if isinstance(n, int) else list(n)
    if not seed_list or not all(isinstance(s, int) and s >= 0 for s in seed_list):
        raise ConfigError(f"sweep: seeds = {n!r}; expected a count >= 1 or a list of seeds")
    stage_list = list(stages or table.get("stages", STAGES))
    bad = [s for s in stage_list if s not in STAGES]
    if bad:
        raise ConfigError(f"sweep: stage {bad[0]!r}; expected some of sft, grl, plan")
    if not grid and not variants and len(seed_list) < 2:
        raise ConfigError("sweep: nothing to sweep; give --set, variants or --seeds N >= 2")
    base = {s: dict(recipe.get(s, {})) for s in STAGES if s in recipe}
    return SweepSpec(root, source, grid, variants, seed_list, stage_list, base)


def toml_value(value: Any) -> str:
    """A TOML literal of a recipe value (strings, numbers, booleans, lists of those)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"sweep: value {value} cannot be written to a recipe")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise ConfigError(f"sweep: value {value!r} cannot be written to a recipe")


def toml_text(tables: dict[str, dict[str, Any]]) -> str:
    lines = ["# written by geoworld sweep: the base recipe plus this run's overrides"]
    for name, table in tables.items():
        lines += ["", f"[{name}]"]
        lines += [f"{k} = {toml_value(v)}" for k, v in sorted(table.items())]
    return "\n".join(lines) + "\n"


def stage_command(stage: str, run: Path, recipe: Path, source: Path | None) -> list[str]:
    """The ``geoworld`` arguments that run one stage of one sweep run."""
    args = ["--quiet", stage, "--run", str(run), "--config", str(recipe)]
    if source is not None:
        args += ["--from", str(source)]
    if stage in ("sft", "grl", "plan"):
        args.append("--no-progress")
    return args
