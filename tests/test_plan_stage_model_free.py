"""The model-free planners, the true-world ceiling and the novel-composition split through the
plan and evaluate stages, on the hand-built world of ``test_plan_stage.py``."""

from __future__ import annotations

import dataclasses
import json

import pytest

from geoworld_cli.data.episodes import build_episodes
from geoworld_cli.errors import ConfigError
from geoworld_cli.evaluation.bounds import table_bounds
from geoworld_cli.planning.config import PlanConfig
from geoworld_cli.planning.plans_file import read_plans
from geoworld_cli.planning.stage import run_plan
from geoworld_cli.run import RunDir, execute_stage
from tests.test_plan_stage import SCRIPTS, base, build_dataset, new_run, write_store  # noqa: F401


@pytest.fixture(scope="module")
def novel_base(tmp_path_factory):
    """The same world with every video of task t0's third script moved to the test split, so
    some test (start, goal) pairs occur in no training episode: (base run, dataset, world)."""
    root = tmp_path_factory.mktemp("novel")
    ds, feats, world = build_dataset(root / "dataset")
    moved = SCRIPTS["t0"][2]
    for vid, video in list(ds.videos.items()):
        acts = [s.action for s in video.segments]
        split = "test" if acts == moved else video.split
        ds.videos[vid] = dataclasses.replace(video, split=split)
    run = RunDir(root / "base")
    execute_stage(run, "extract", {"t": 2}, {}, lambda ctx: write_store(ctx.out, ds, feats) or {})
    return run.root, ds, world


def brute_novel(ds, world, horizon):
    """Test episode ids whose true (start, goal) pair no training episode has."""

    def pair(e):
        states = world.boundary_states(e.video_id)
        return states[e.segment_indices[0]], states[e.segment_indices[-1] + 1]

    seen = {pair(e) for e in build_episodes(ds, horizon, convention="pdpp", split="train")}
    test = build_episodes(ds, horizon, convention="pdpp", split="test")
    return [e.episode_id for e in test if pair(e) not in seen]


@pytest.mark.parametrize("horizon", [2, 3])
def test_novel_split_plans_exactly_the_unseen_start_goal_pairs(tmp_path, novel_base, horizon):
    base_root, ds, world = novel_base
    run = new_run(tmp_path, base_root)
    want = brute_novel(ds, world, horizon)
    n_test = len(build_episodes(ds, horizon, convention="pdpp", split="test"))
    assert 0 < len(want) < n_test  # the fixture has both kinds
    res = run_plan(run, PlanConfig(method="retrieval", horizons=[horizon], split="novel"))
    assert res.sets[0].key == f"plan.retrieval-none-T{horizon}-novel"
    got = read_plans(res.sets[0].plans_path)["episode_id"]
    assert sorted(got) == sorted(want)


def test_novel_split_needs_a_synthetic_world(tmp_path, base):  # noqa: F811
    from geoworld_cli.planning.episodes import novel_episodes

    ds = base[1]
    other = dataclasses.replace(ds, name="crosstask")
    with pytest.raises(ConfigError, match="needs the true states of a synthetic world"):
        novel_episodes(other, [], [])


def test_model_free_planners_and_the_ceiling_through_the_stage(tmp_path, base):  # noqa: F811
    base_root, ds, world, _ = base
    run = new_run(tmp_path, base_root)
    for method in ("chain", "endpoints", "sequence"):
        res = run_plan(run, PlanConfig(method=method, horizons=[3], sequence_steps=50))
        assert res.sets[0].key == f"plan.{method}-none-T3"
        summary = res.sets[0].summary
        assert summary["prior"]["fitted_on"] == "train"
    ceiling = run_plan(run, PlanConfig(method="oracle", oracle_ties="prior", horizons=[3]))
    assert ceiling.sets[0].key == "plan.oracle_prior-none-T3"
    summary = ceiling.sets[0].summary
    assert summary["identity"]["oracle_ties"] == "prior"
    plans = read_plans(ceiling.sets[0].plans_path)
    eps = build_episodes(ds, 3, convention="pdpp", split="test")
    inv = []
    for ep, pred, n in zip(eps, plans["pred"], plans["valid_sequences"], strict=True):
        states = world.boundary_states(ep.video_id)
        assert (
            world.rollout(states[ep.segment_indices[0]], pred)[-1]
            == states[ep.segment_indices[-1] + 1]
        )
        inv.append(1.0 / n)
    assert summary["oracle_expected_sr_uniform"] == pytest.approx(100 * sum(inv) / len(inv))
    # the chain plans every episode alike (all candidates), so its plan is its Viterbi path
    chain = read_plans(run.path("plans", "chain-none-T3", "plans.parquet"))
    assert len({tuple(p) for p in chain["pred"]}) == 1
    # a sequence setting is part of the sequence stage's hash, not of the others'
    again = run_plan(run, PlanConfig(method="sequence", horizons=[3], sequence_steps=60))
    assert not again.sets[0].skipped
    chain_again = run_plan(run, PlanConfig(method="chain", horizons=[3], sequence_steps=60))
    assert chain_again.sets[0].skipped


def test_oracle_ties_prior_is_refused_for_other_methods():
    with pytest.raises(ConfigError, match="oracle_ties"):
        PlanConfig(method="retrieval", oracle_ties="prior").validate()


def _entry(label, method, checkpoint, srs):
    return {
        "label": label,
        "method": method,
        "checkpoint": checkpoint,
        "horizons": {str(h): {"sr": sr} for h, sr in srs.items()},
    }


def test_bounds_pick_the_best_model_free_row_and_the_gap_closed_is_hand_computed():
    entries = [
        _entry("Random", "random", "none", {3: 1.0, 4: 0.0}),
        _entry("Retrieval", "retrieval", "none", {3: 30.0, 4: 20.0}),
        _entry("Endpoints + chain", "endpoints", "none", {3: 40.0, 4: 10.0}),
        _entry("True world, id ties", "oracle", "none", {3: 95.0, 4: 90.0}),
        _entry("True world + prior", "oracle_prior", "none", {3: 80.0, 4: 60.0}),
        _entry("GeoWorld SFT+GRL", "cem", "grl", {3: 60.0, 4: 15.0}),
    ]
    b = table_bounds([], entries, [3, 4])
    assert b["horizons"]["3"]["best_model_free"] == {"label": "Endpoints + chain", "sr": 40.0}
    assert b["horizons"]["4"]["best_model_free"] == {"label": "Retrieval", "sr": 20.0}
    assert b["horizons"]["3"]["ceiling"]["sr"] == 80.0  # the oracle with id ties is no ceiling
    assert b["gap_closed"]["GeoWorld SFT+GRL"]["3"] == pytest.approx((60 - 40) / (80 - 40))
    assert b["gap_closed"]["GeoWorld SFT+GRL"]["4"] == pytest.approx((15 - 20) / (60 - 20))
    assert set(b["gap_closed"]) == {"GeoWorld SFT+GRL"}  # model rows only
    # no gap to close (the ceiling within MIN_GAP of the best model-free row): no share
    entries[-2]["horizons"]["3"]["sr"] = 40.5
    assert table_bounds([], entries, [3])["gap_closed"]["GeoWorld SFT+GRL"]["3"] is None


def test_evaluate_writes_the_bounds_section(tmp_path, base):  # noqa: F811
    from geoworld_cli.evaluation.evaluate import EvaluateConfig, run_evaluate

    base_root = base[0]
    run = new_run(tmp_path, base_root)
    run_plan(run, PlanConfig(method="endpoints", horizons=[2]))
    run_plan(run, PlanConfig(method="oracle", oracle_ties="prior", horizons=[2]))
    run_plan(run, PlanConfig(method="cem", horizons=[2], samples=16, elites=4, iterations=2))
    res = run_evaluate([run], EvaluateConfig())
    report = json.loads(res.json_path.read_text())
    per = report["bounds"]["horizons"]["2"]
    rows = {r["label"]: r for r in report["rows"]}
    assert per["best_model_free"]["sr"] == rows["Endpoints + chain"]["horizons"]["2"]["sr"]
    assert per["ceiling"]["sr"] == rows["True world + prior"]["horizons"]["2"]["sr"]
    summary = json.loads(run.path("plans", "oracle_prior-none-T2", "summary.json").read_text())
    assert per["expected_inverse_n"]["all"] == summary["oracle_expected_sr_uniform"]
    assert "## Bounds" in res.markdown


def test_unseen_split_plans_the_step_sequences_no_training_episode_has(tmp_path, novel_base):
    base_root, ds, _ = novel_base
    run = new_run(tmp_path, base_root)
    train = {e.actions for e in build_episodes(ds, 3, convention="pdpp", split="train")}
    test = build_episodes(ds, 3, convention="pdpp", split="test")
    want = sorted(e.episode_id for e in test if e.actions not in train)
    assert 0 < len(want) < len(test)
    res = run_plan(run, PlanConfig(method="retrieval", horizons=[3], split="unseen"))
    plans = read_plans(res.sets[0].plans_path)
    assert sorted(plans["episode_id"]) == want
    # retrieval copies a training sequence: it solves none of them
    assert res.sets[0].summary["metrics"]["sr"] == 0.0
