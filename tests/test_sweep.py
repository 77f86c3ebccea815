"""``geoworld sweep``: grid expansion, recipes, resume, and one table with seed aggregates."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from test_training import base_run  # noqa: F401  (a fixture: a run with a finished extract)
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.errors import ConfigError
from geoworld_cli.run.sweep import parse_set, spec_from, toml_text

runner = CliRunner()
REPO = Path(__file__).resolve().parents[1]

RECIPE = """
[sweep]
stages = ["sft", "plan"]

[sft]
preset = "tiny"
window = 4
batch_size = 8
max_steps = 4
log_every = 2
checkpoint_every = 4
device = "cpu"

[plan]
horizons = [3]
samples = 8
elites = 2
iterations = 1
"""


def test_set_parsing_accepts_field_and_cli_names():
    assert parse_set("sft.lambda=0.25,0.5") == ("sft.lam", [0.25, 0.5])
    assert parse_set("grl.beta=0,0.1") == ("grl.beta", [0, 0.1])
    assert parse_set("plan.horizons=[3,4],[5]") == ("plan.horizons", [[3, 4], [5]])
    assert parse_set("grl.triangle=hinge,slack") == ("grl.triangle", ["hinge", "slack"])
    with pytest.raises(ConfigError, match="sft has no setting 'lamda'"):
        parse_set("sft.lamda=1")
    with pytest.raises(ConfigError, match="<stage>.<field>"):
        parse_set("lam=1")


def test_grid_points_names_seeds_and_recipes(tmp_path):
    spec = spec_from(
        {"sft": {"preset": "tiny"}},
        "cli",
        tmp_path,
        None,
        ["sft.lam=0.25,0.75", "grl.beta=0,0.1"],
        2,
        None,
    )
    points = spec.points()
    assert len(points) == 2 * 2 * 2
    assert points[0].name == "lam0.25-beta0-seed0" and points[-1].name == "lam0.75-beta0.1-seed1"
    recipe = spec.run_recipe(points[-1])
    assert recipe["sft"] == {"preset": "tiny", "lam": 0.75, "seed": 1}
    assert recipe["grl"] == {"beta": 0.1, "seed": 1}
    assert recipe["plan"] == {"seed": 1, "checkpoint": "grl"}  # plans the last checkpoint
    assert tomllib.loads(toml_text(recipe)) == recipe
    with pytest.raises(ConfigError, match="nothing to sweep"):
        spec_from({}, "cli", tmp_path, None, [], 1, None)


def test_pipeline_recipes_expand(tmp_path):
    lam = tomllib.loads((REPO / "pipelines" / "sweep_lambda.toml").read_text())
    spec = spec_from(lam, "sweep_lambda.toml", None, None, [], None, None)
    assert spec.grid["sft.lam"] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert len(spec.points()) == 2 * 5 * len(spec.seeds)
    tri = tomllib.loads((REPO / "pipelines" / "ablation_triangle.toml").read_text())
    spec = spec_from(tri, "ablation_triangle.toml", None, None, [], None, None)
    names = [p.name.rsplit("-seed", 1)[0] for p in spec.points()]
    assert sorted(set(names)) == ["beta0", "hinge", "slack"] and spec.stages == ["grl", "plan"]


def test_lambda_sweep_two_seeds_gives_one_table_with_a_lambda_column(tmp_path, base_run):  # noqa: F811
    recipe = tmp_path / "sweep.toml"
    recipe.write_text(RECIPE)
    root = tmp_path / "lambda"
    args = ["sweep", "--recipe", str(recipe), "--root", str(root), "--from", str(base_run)]
    args += ["--set", "sft.lambda=0.25,0.75", "--seeds", "2"]
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert sorted(out["state"]["runs"]) == [
        "lam0.25-seed0",
        "lam0.25-seed1",
        "lam0.75-seed0",
        "lam0.75-seed1",
    ]
    assert all(r["status"] == "done" for r in out["state"]["runs"].values())
    report = out["evaluate"]["report"]
    assert report["setting_columns"] == ["sft.lam"]
    rows = report["rows"]
    assert [r["settings"]["sft.lam"] for r in rows] == [0.25, 0.75]
    assert [r["seeds"] for r in rows] == [2, 2]
    for r in rows:
        m = r["horizons"]["3"]
        assert m["seeds"] == 2 and m["sr"] == pytest.approx(sum(m["per_seed"]["sr"]) / 2)
    assert (root / "eval" / "results.md").is_file()
    # every run trained with its own seed and λ, from the shared extract
    cfg = json.loads((root / "lam0.75-seed1" / "config" / "sft.json").read_text())
    assert cfg["lam"] == 0.75 and cfg["seed"] == 1
    # resume: a rerun skips every stage and prints the same table
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "up to date" in res.output and "results.md" in res.output
    md = (root / "eval" / "results.md").read_text()  # the terminal table wraps with the width
    assert "sft.lam" in md and "GeoWorld SFT (paper) [sft.lam=0.25]" in md
