"""Each setting is declared once: the config field is the option, the recipe key and the
dumped config (``cli/options.py``); hashes of existing configs are unchanged."""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pytest
import typer
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.cli.common import ConfigOpt
from geoworld_cli.cli.options import Given, config_options, stage_config
from geoworld_cli.config import build_config, setting
from geoworld_cli.geometry.registry import GEOMETRIES
from geoworld_cli.run.fingerprint import config_hash, to_jsonable

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]

#: config_hash of each default config, computed on c65bdf5 (before the options were generated
#: from the dataclasses): run directories of that code stay up to date. SFTConfig and GRLConfig
#: were re-pinned with issue 23 (their paper-deviation options; ``paper`` changed meaning, so
#: its runs must not stay up to date; before: 19b834277f303963 and c1835febf1993e0e).
DEFAULT_HASHES = {
    "SFTConfig": "559b998fdc5236c4",
    "GRLConfig": "110fdc7e067e3ef9",
    "PlanConfig": "083744e9987adca9",
    "ExtractConfig": "dfa90bde093d6f25",
    "EvaluateConfig": "64ef9e947b72f569",
    "LandscapeConfig": "4af1e738665c1716",
    "SynthConfig": "7444ef3d13a7a2da",
    "DemoConfig": "c6aba392015d755b",  # objective "stable" since issue 23 (was e2bf038391b3a93b)
}


def _configs():
    from geoworld_cli.analysis.config import LandscapeConfig
    from geoworld_cli.demo import DemoConfig
    from geoworld_cli.evaluation.evaluate import EvaluateConfig
    from geoworld_cli.extraction.config import ExtractConfig
    from geoworld_cli.planning.config import PlanConfig
    from geoworld_cli.training.grl import GRLConfig
    from geoworld_cli.training.sft import SFTConfig
    from geoworld_cli.world.presets import SynthConfig

    return [SFTConfig, GRLConfig, PlanConfig, ExtractConfig, EvaluateConfig, LandscapeConfig] + [
        SynthConfig,
        DemoConfig,
    ]


#: Fields added after the pin, with the value that leaves every stage as before (a plan
#: stage's hash leaves them out at that value: ``PlanConfig.stage_config``).
ADDED_SINCE = {
    "PlanConfig": {
        "prior_proposals": 0.0,
        "oracle_ties": "id",
        "sequence_steps": 600,
        "sequence_hidden": 256,
    },
    "SynthConfig": {"order_marks": None, "hierarchy": 1, "nuisance": None},
    "DemoConfig": {"order_marks": None, "threads": 2, "hierarchy": None},
}


def pinned_hash(cfg) -> str:
    """config_hash of ``cfg`` without the fields added since the pin, which must hold their
    neutral value (else the hash includes them and differs, as it should)."""
    values = to_jsonable(cfg)
    for name, neutral in ADDED_SINCE.get(type(cfg).__name__, {}).items():
        if values.get(name) == neutral:
            values.pop(name)
    return config_hash(values)


@pytest.mark.parametrize("cls", _configs(), ids=lambda c: c.__name__)
def test_default_config_hashes_are_those_of_before(cls):
    assert pinned_hash(cls()) == DEFAULT_HASHES[cls.__name__]


def test_training_hashes_with_settings_are_those_of_before():
    from geoworld_cli.planning.config import PlanConfig
    from geoworld_cli.training.grl import GRLConfig
    from geoworld_cli.training.sft import SFTConfig

    sft = SFTConfig(
        objective="anticollapse", geometry="euclidean", lr=1e-3, max_steps=5,
        instance_weight=0.2, amp=True,
    )  # fmt: skip
    grl = GRLConfig(objective="paper", lr=1e-3, warmup_steps=3, batch_size=8, horizon=3)
    # re-pinned with issue 23 (before: 72d0efcbe1fc3e1b and e0483801577f908a)
    assert config_hash(sft) == "f9e47985856e6b59"
    assert config_hash(grl) == "42ee1cc57e13382a"
    assert config_hash(PlanConfig().stage_config(3)) == "7f30b910588143fe"
    # flat, as before: the shared parts add no nesting to the dumped config
    assert all(not isinstance(v, dict) for v in to_jsonable(sft).values())


def test_grl_keeps_the_shared_settings_meaning_with_its_own_defaults():
    from geoworld_cli.training.anticollapse import AntiCollapse
    from geoworld_cli.training.config import Optimiser
    from geoworld_cli.training.grl import GRLConfig
    from geoworld_cli.training.sft import SFTConfig

    assert (SFTConfig().lr, GRLConfig().lr) == (4.25e-4, 2e-4)
    assert (SFTConfig().constant_steps, GRLConfig().constant_steps) == (1800, 400)
    fields = {f.name: f for f in __import__("dataclasses").fields(GRLConfig)}
    base = {f.name: f for f in __import__("dataclasses").fields(Optimiser)}
    assert fields["lr"].metadata["help"] == base["lr"].metadata["help"]
    # the anti-collapse defaults are those of the loss (training/config.py avoids torch)
    assert SFTConfig().temperature == AntiCollapse.temperature
    assert SFTConfig().variance_floor == AntiCollapse.variance_floor


def _help(*cmd: str) -> str:
    res = runner.invoke(app, [*cmd, "--help"], env={"COLUMNS": "200", "TERM": "dumb"})
    assert res.exit_code == 0, res.output
    return re.sub(r"[\s│]+", " ", res.output)


def test_help_shows_real_defaults_and_choices():
    sft = _help("sft")
    assert "--lr <float> Peak learning rate (constant phase). [default: 0.000425]" in sft
    assert "<paper|stable|anticollapse>" in sft and "[default: paper]" in sft
    assert "<exp0|normalised|scaled>" in sft and "--target-grad --no-target-grad" in sft
    assert "<paper|averaged>" in sft
    assert f"<{'|'.join(GEOMETRIES)}>" in sft and "--lambda" in sft  # the registry's names
    assert "[default: no-amp]" in sft and "--learn-curvature --fixed-curvature" in sft
    grl = _help("grl")
    assert "[default: 0.0002]" in grl and "<slack|hinge|literal>" in grl
    assert "<one-step|rollout>" in grl
    plan = _help("plan")
    assert "-T <list[int]>" in plan and "[default: 3]" in plan
    assert "<tree|dedup|none>" in plan and "[default: 800]" in plan
    assert "--restrict-to-task --all-actions" in plan and "<cem|exhaustive|" in plan
    extract = _help("extract")
    assert "<crosstask|coin|synthetic>" in extract and "[default: synthetic]" in extract
    assert "--split-file" in extract and "[default: 32]" in extract


# ------------------------------------------------------------ adding a setting is one edit
@dataclass
class ToyConfig:
    steps: int = setting(3, "Steps.")
    style: Literal["plain", "fancy"] = setting("plain", "Look of the output.")
    new_knob: float = setting(0.25, "The one added setting.")  # the one edit

    def validate(self) -> None:
        pass


def _toy_app(seen: dict) -> typer.Typer:
    toy = typer.Typer()

    @toy.command("toy")
    @config_options(ToyConfig)
    def command(config: ConfigOpt = None, *, given: Given) -> None:
        """A toy stage."""
        seen["cfg"] = stage_config(ToyConfig, config, "toy", given)

    @toy.command("other")
    def other() -> None:
        """Keeps typer from collapsing the app into one command."""

    return toy


def test_adding_a_setting_is_one_edit(tmp_path: Path):
    seen: dict = {}
    toy = _toy_app(seen)
    res = runner.invoke(toy, ["toy", "--help"], env={"COLUMNS": "200"})
    text = re.sub(r"[\s│]+", " ", res.output)
    assert "--new-knob <float> The one added setting. [default: 0.25]" in text
    assert "<plain|fancy>" in text
    # the recipe reader knows it, the command line overrides it, the default stays below both
    recipe = tmp_path / "r.toml"
    recipe.write_text("[toy]\nnew_knob = 0.5\nsteps = 7\n")
    assert runner.invoke(toy, ["toy", "--config", str(recipe)]).exit_code == 0
    assert (seen["cfg"].new_knob, seen["cfg"].steps) == (0.5, 7)
    args = ["toy", "--config", str(recipe), "--new-knob", "2", "--style", "fancy"]
    assert runner.invoke(toy, args).exit_code == 0
    assert (seen["cfg"].new_knob, seen["cfg"].steps, seen["cfg"].style) == (2.0, 7, "fancy")
    assert runner.invoke(toy, ["toy"]).exit_code == 0 and seen["cfg"].new_knob == 0.25
    # a bad choice is the recipe reader's one-line error
    res = runner.invoke(toy, ["toy", "--style", "loud"])
    assert res.exit_code != 0
    # and the dumped config (what the stage hashes and writes to config/<stage>.json) has it
    assert json.loads(json.dumps(to_jsonable(seen["cfg"])))["new_knob"] == 0.25


def test_a_field_without_help_is_refused():
    @dataclass
    class NoHelp:
        x: int = 1

    with pytest.raises(TypeError, match="NoHelp.x has no help"):
        config_options(NoHelp)(lambda *, given: None)


def test_options_not_given_leave_the_recipe_alone(tmp_path: Path, monkeypatch):
    import geoworld_cli.training.sft as sft_module

    seen = {}

    def fake_run_sft(rd, cfg, **kw):
        seen["cfg"] = cfg
        raise KeyboardInterrupt

    monkeypatch.setattr(sft_module, "run_sft", fake_run_sft)
    recipe = tmp_path / "r.toml"
    recipe.write_text("[sft]\nlr = 0.001\nbatch_size = 8\namp = true\nseed = 3\n")
    args = ["sft", "--run", str(tmp_path / "run"), "--config", str(recipe)]
    res = runner.invoke(app, [*args, "--batch-size", "16", "--seed", "0"])
    assert res.exit_code == 130
    cfg = seen["cfg"]
    # typed 0 (the default's value) still wins: what counts is where a value came from
    assert (cfg.lr, cfg.batch_size, cfg.amp, cfg.seed, cfg.lam) == (0.001, 16, True, 0, 0.5)


# ------------------------------------------------------------------- the demo's budgets
def test_pipelines_demo_toml_says_what_the_demo_preset_does():
    from geoworld_cli.demo import PRESETS, DemoConfig
    from geoworld_cli.planning.config import PlanConfig
    from geoworld_cli.training.grl import GRLConfig
    from geoworld_cli.training.sft import SFTConfig
    from geoworld_cli.world.presets import SynthConfig

    recipe = tomllib.loads((ROOT / "pipelines" / "demo.toml").read_text())
    budget = PRESETS["demo"]
    tables = budget.tables()
    assert recipe["demo"]["preset"] == "demo" and recipe["demo"]["encoder"] == budget.encoder
    # the demo's objective (it passes DemoConfig.objective to sft and grl)
    objective = DemoConfig().objective
    assert recipe["demo"]["objective"] == recipe["sft"]["objective"] == objective
    assert recipe["extract"] == tables["extract"]
    out = {"out": "x"}
    for stage, cls, extra, demo_adds in (
        ("synth", SynthConfig, out, {}),
        ("sft", SFTConfig, {}, {"objective": objective}),
        ("grl", GRLConfig, {}, {}),
        ("plan", PlanConfig, {}, {}),
    ):
        from_toml = build_config(cls, {**recipe[stage], **extra})
        from_budget = build_config(cls, {**tables[stage], **extra, **demo_adds})
        assert to_jsonable(from_toml) == to_jsonable(from_budget), stage


#: Hash of the (stage, config hash) list run_demo builds per case. First pinned on c65bdf5 (the
#: 13-argument positional budgets, to show the declared-once budgets built the same stages);
#: re-pinned when the presets were resized to their measured times (demo: T = 3, 4, SFT 400 +
#: GRL 200, CEM 128/16/4; no preset plans the SFT checkpoint on val any more), and when the
#: prior rows got the prior's proposals (prior_proposals 0.9; the pure-energy rows unchanged),
#: and when the demo preset stopped planning pure-energy val episodes (they chose nothing), and
#: when the benchmark was sized for under an hour (SFT 400 + GRL 300, no SFT or val pure rows,
#: pure energy at T = 3, 4 with and without the prior's proposals), and when every preset
#: gained the model-free planners (chain, endpoints, sequence) and the true-world ceiling (the
#: demo preset plans them on test only), and when the presets' world became the order-visible
#: one (synth --order-marks 6), and when the sft/grl configs gained the paper-deviation options
#: of issue 23 (projection, target_grad, rollout_term, grl_cost) and the demo moved to the
#: ``stable`` objective (the literal ``paper`` one plans near random on its world).
DEMO_STAGE_HASHES = {
    "test": "28871510c6dc1f4b",
    "demo": "ae93e089aab0c886",
    "benchmark": "8c85fb65f5168e8f",
    "demo-options": "bde33735c303f17c",
}


def demo_stages(case: str, tmp_path: Path, monkeypatch) -> list[tuple[str, object]]:
    """The (stage name, config) list run_demo builds for a preset (every stage faked)."""
    import types

    import geoworld_cli.analysis.landscape as landscape
    import geoworld_cli.demo as demo
    import geoworld_cli.evaluation.evaluate as evaluate
    import geoworld_cli.extraction.stage as extraction
    import geoworld_cli.planning.stage as planner
    import geoworld_cli.run as run
    import geoworld_cli.training.grl as grl
    import geoworld_cli.training.sft as sft
    import geoworld_cli.world.pipeline as synthetic

    built = []

    def fake(name):
        def runner(*args, **kw):
            cfg = [a for a in args if hasattr(a, "__dataclass_fields__")][-1]
            built.append((name, cfg))
            done = types.SimpleNamespace(skipped=True, summary={"metrics": {"sr": 1.0}})
            return types.SimpleNamespace(
                sets=[done], skipped=True, rendered=0, markdown="", json_path=None, files={}
            )

        return runner

    for module, name in (
        (synthetic, "run_synth"), (extraction, "run_extract"), (sft, "run_sft"),
        (grl, "run_grl"), (planner, "run_plan"), (evaluate, "run_evaluate"),
        (landscape, "run_landscape"),
    ):  # fmt: skip
        monkeypatch.setattr(module, name, fake(name.removeprefix("run_")))

    def execute(rd, key, cfg, inputs, body, force=False):
        body(types.SimpleNamespace(out=tmp_path / "out"))

    (tmp_path / "out").mkdir()
    monkeypatch.setattr(run, "execute_stage", execute)
    monkeypatch.chdir(tmp_path)
    options = {"horizons": [3], "sft_steps": 7, "samples": 50, "model_preset": "small"}
    options |= {"seeds": 1, "encoder": "pixels"}
    cfg = (
        demo.DemoConfig(preset="demo", **options)
        if case == "demo-options"
        else demo.DemoConfig(preset=case)
    )
    demo.run_demo(Path("d"), cfg)
    return built


@pytest.mark.parametrize("case", sorted(DEMO_STAGE_HASHES))
def test_demo_builds_the_pinned_stage_configs(case, tmp_path, monkeypatch):
    built = demo_stages(case, tmp_path, monkeypatch)
    assert config_hash([(name, pinned_hash(cfg)) for name, cfg in built]) == DEMO_STAGE_HASHES[case]


@pytest.mark.parametrize("case", ["test", "demo", "benchmark"])
def test_demo_chooses_on_val_and_plans_test_with_the_choice(case, tmp_path, monkeypatch):
    """Every plan a preset builds: the prior weights are tried on val at the first horizon
    only, the SFT checkpoint is planned on test only (it chooses nothing), and every model
    plans test once pure and once with the chosen weight (the fake planner's SR ties, so the
    smallest weight wins), the prior rows with the prior's proposals."""
    from geoworld_cli.demo import PRESETS

    budget = PRESETS[case]
    plans = [cfg for name, cfg in demo_stages(case, tmp_path, monkeypatch) if name == "plan"]
    cem = [p for p in plans if p.method == "cem"]
    tried = sorted({p.prior_weight for p in cem if p.split == "val" and p.prior_weight > 0})
    assert tried == sorted(budget.prior_grid)
    for p in cem:
        if p.prior_weight > 0 and p.split == "val":
            assert p.horizons == [budget.horizons[0]] and p.checkpoint == "grl"
        assert not (p.checkpoint == "sft" and p.split == "val")
        if p.split == "val" and p.prior_weight == 0:  # pure-energy val plans: where asked only
            assert "val" in budget.grl_splits
    n_models = 2 * budget.seeds
    test = [p for p in cem if p.split == "test"]
    pure = [p for p in test if p.prior_weight == 0 and p.prior_proposals == 0]
    searched = [p for p in test if p.prior_weight == 0 and p.prior_proposals > 0]
    assert sum(p.checkpoint == "grl" for p in pure) == n_models
    assert sum(p.checkpoint == "sft" for p in test) == n_models * ("test" in budget.sft_splits)
    assert len(searched) == n_models * budget.energy_proposals
    chosen = min(budget.prior_grid)
    assert sum(p.prior_weight == chosen for p in test) == n_models
    # the prior rows plan every horizon; the pure-energy ones those the preset names
    for p in test:
        want = budget.horizons if p.prior_weight > 0 else budget.pure_horizons()
        assert list(p.horizons) == list(want)
    # the prior proposes samples in the prior rows (and, where the preset asks, in the pure
    # energy rows that say so); the other pure-energy rows are the paper's planner
    assert budget.prior_proposals > 0
    for p in cem:
        if p.prior_weight > 0 or p in searched:
            assert p.prior_proposals == budget.prior_proposals and p.checkpoint == "grl"
        else:
            assert p.prior_proposals == 0.0


def test_benchmark_pure_energy_rows_plan_their_horizons_unless_told():
    """The benchmark's pure-energy rows plan T = 3, 4 (terminal energy cannot order what it
    cannot tell apart at T >= 5) while its prior rows plan every T; ``--horizon`` sets them all."""
    from geoworld_cli.demo import PRESETS, DemoConfig

    budget = PRESETS["benchmark"]
    assert budget.horizons == (3, 4, 5, 6) and budget.pure_horizons() == [3, 4]
    assert PRESETS["demo"].pure_horizons() == list(PRESETS["demo"].horizons)
    told = DemoConfig(preset="benchmark", horizons=[4, 6]).budget()
    assert told.horizons == (4, 6) and told.pure_horizons() == [4, 6]


def test_demo_world_knobs_reach_the_synth_table_and_only_when_given():
    """``geoworld demo --order-marks K --hierarchy L`` render the demo's world with those knobs;
    unset, the preset's synth table is unchanged (so its stage hash is too)."""
    from geoworld_cli.demo import PRESETS, DemoConfig
    from geoworld_cli.errors import ConfigError

    preset = PRESETS["demo"].tables()["synth"]
    assert DemoConfig().budget().tables()["synth"] == preset
    told = DemoConfig(hierarchy=2, order_marks=0).budget().tables()["synth"]
    assert told == {**preset, "hierarchy": 2, "order_marks": 0}
    with pytest.raises(ConfigError, match="hierarchy"):
        DemoConfig(hierarchy=4).validate()
