"""The step-transition prior (``planning/prior.py``) and its use in CEM and the plan stage."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch
from test_cem import problem, seeds_for
from test_plan_stage import base, new_run, split_episodes  # noqa: F401  (``base``: a fixture)

from geoworld_cli.errors import ConfigError, DataError
from geoworld_cli.evaluation.report import build_report, find_plan_sets, row_label
from geoworld_cli.planning.cem import CategoricalCEMConfig, categorical_cem
from geoworld_cli.planning.config import PlanConfig
from geoworld_cli.planning.plans_file import read_plans
from geoworld_cli.planning.prior import TransitionPrior, fit_from_dataset
from geoworld_cli.planning.stage import run_plan
from geoworld_cli.run import RunDir

SEQS = [[0, 1, 2], [0, 1], [1, 2, 2]]


def test_fit_counts_and_smoothed_probabilities():
    p = TransitionPrior.fit(SEQS, num_actions=3, smoothing=1.0, start="video")
    # pairs: 0->1 twice, 1->2 twice, 2->2 once
    expected = torch.zeros(3, 3, dtype=torch.float64)
    expected[0, 1], expected[1, 2], expected[2, 2] = 2, 2, 1
    assert torch.equal(p.transition_counts, expected)
    assert p.start_counts.tolist() == [2.0, 1.0, 0.0]  # first steps: 0, 0, 1
    assert p.start.tolist() == pytest.approx([3 / 6, 2 / 6, 1 / 6])
    assert p.transition[0].tolist() == pytest.approx([1 / 5, 3 / 5, 1 / 5])
    assert p.transition[2].tolist() == pytest.approx([1 / 4, 1 / 4, 2 / 4])
    window = TransitionPrior.fit(SEQS, num_actions=3, smoothing=1.0)  # every step
    assert window.start_counts.tolist() == [2.0, 3.0, 3.0]
    assert window.start.tolist() == pytest.approx([3 / 11, 4 / 11, 4 / 11])
    assert torch.equal(window.transition_counts, expected)
    assert p.to_dict()["sequences"] == 3 and p.to_dict()["transitions"] == 5


def test_cost_equals_the_hand_computed_mean_negative_log_probability():
    p = TransitionPrior.fit(SEQS, num_actions=3, smoothing=1.0, start="video")
    # -(log p0(0) + log P(1|0) + log P(2|1)) / 3 with p0(0) = 1/2, P(1|0) = 3/5, P(2|1) = 3/5
    hand = -(math.log(1 / 2) + math.log(3 / 5) + math.log(3 / 5)) / 3
    seqs = torch.tensor([[[0, 1, 2], [2, 2, 0]]])  # (1, 2, 3): batch dims are kept
    cost = p.cost(seqs)
    assert cost.shape == (1, 2) and cost.dtype == torch.float32
    other = -(math.log(1 / 6) + math.log(2 / 4) + math.log(1 / 4)) / 3
    assert cost[0].tolist() == pytest.approx([hand, other], rel=1e-6)
    assert float(p.cost(torch.tensor([1]))) == pytest.approx(-math.log(2 / 6), rel=1e-6)
    # smoothing 0: an unseen transition costs +inf, never NaN
    hard = TransitionPrior.fit(SEQS, num_actions=3, smoothing=0.0, start="video")
    assert math.isinf(float(hard.cost(torch.tensor([2, 0]))))


def test_most_likely_is_the_brute_force_minimum_cost():
    prior = TransitionPrior.fit([[2, 0, 3, 1], [2, 0, 1], [0, 3, 1, 2], [3, 2, 0]], 4, 0.5)
    for t in (1, 2, 3):
        seqs = torch.tensor(list(itertools.product(range(4), repeat=t)))
        costs = prior.cost(seqs).double()
        seq, cost = prior.most_likely(t)
        assert seq == seqs[int(costs.argmin())].tolist()
        assert cost == pytest.approx(float(costs.min()), rel=1e-6)


def test_fit_from_dataset_uses_the_train_split_only(base):  # noqa: F811
    _, ds, _, _ = base
    prior = fit_from_dataset(ds, smoothing=1.0)
    train = [[s.action for s in v.segments] for v in ds.videos.values() if v.split == "train"]
    test = [[s.action for s in v.segments] for v in ds.videos.values() if v.split == "test"]
    assert test  # the fixture has test videos, and they must not be counted
    pairs = sum(len(q) - 1 for q in train)
    assert int(prior.transition_counts.sum()) == pairs
    assert prior.sequences == len(train)
    with pytest.raises(DataError, match="'val' split"):
        fit_from_dataset(ds, split="val")


def test_zero_weight_or_no_prior_is_identical_to_the_energy_only_search():
    toy, s1, goal = problem(num_episodes=6, num_actions=5, horizon=3)
    cfg = CategoricalCEMConfig(samples=24, elites=4, iterations=3)
    seeds = seeds_for(6)
    prior = TransitionPrior.fit([[0, 1, 2, 3, 4], [4, 3]], 5)
    ref = categorical_cem(toy, s1, goal, 3, 5, cfg, seeds)
    for kwargs in ({"prior_cost": prior.cost, "prior_weight": 0.0}, {"prior_weight": 3.0}):
        res = categorical_cem(toy, s1, goal, 3, 5, cfg, seeds, **kwargs)
        assert torch.equal(res.actions, ref.actions)
        assert torch.equal(res.energy, ref.energy)
        assert torch.equal(res.probs, ref.probs)
        for k in ref.history:
            assert torch.equal(res.history[k], ref.history[k])
    with pytest.raises(ConfigError, match="prior_weight"):
        categorical_cem(toy, s1, goal, 3, 5, cfg, seeds, prior_cost=prior.cost, prior_weight=-1)


class FlatEnergy:
    """Energy that ignores the order of the steps: the goal is reached by any permutation.

    State = how often each step was taken; rollout only (no step interface, so CEM dedups).
    """

    def __init__(self, num_actions: int):
        self.num_actions = num_actions

    def rollout(self, s1, actions):
        onehot = torch.nn.functional.one_hot(actions, self.num_actions).to(s1.dtype)
        counts = onehot.cumsum(1)  # (B, T, A): which steps were taken, not in what order
        return s1[:, None] + counts

    def energy(self, states, goal):
        return (states - goal).abs().sum(-1)


class ConstantEnergy(FlatEnergy):
    """Every sequence has the same energy (1): only the prior can rank them."""

    def energy(self, states, goal):
        return torch.ones(states.shape[0], dtype=states.dtype)


def brute_force_score(model, s1, goal, prior, weight, a, t):
    """(argmin over all A^T sequences of energy + weight * prior cost, its score), loops."""
    best, best_score = None, float("inf")
    scale = float(model.energy(s1[:1], goal[:1]))  # the weight is relative to d(s1, goal)
    for seq in itertools.product(range(a), repeat=t):
        x = torch.tensor([seq])
        en = float(model.energy(model.rollout(s1[:1], x)[:, -1], goal[:1]))
        score = en + weight * scale * float(prior.cost(x))
        if score < best_score:
            best, best_score = seq, score
    return best, best_score


@pytest.mark.parametrize("weight", [0.5, 1000.0])
def test_prior_breaks_the_tie_between_orders_that_reach_the_goal(weight):
    a, t = 4, 3
    prior = TransitionPrior.fit([[2, 0, 3, 1], [2, 0, 1], [0, 3, 1, 2], [3, 2, 0]], a)
    s1 = torch.zeros(2, a, dtype=torch.float64)
    # goal: steps {0, 1, 2} taken once each; all 3! orders reach it with energy 0
    goal = torch.tensor([[1.0, 1.0, 1.0, 0.0]] * 2, dtype=torch.float64)
    # 512 draws per iteration over the 64 sequences: the optimum is all but surely sampled
    cfg = CategoricalCEMConfig(samples=512, elites=16, iterations=3)
    for model in (FlatEnergy(a), ConstantEnergy(a)):
        best, best_score = brute_force_score(model, s1, goal, prior, weight, a, t)
        res = categorical_cem(
            model, s1, goal, t, a, cfg, seeds_for(2), prior_cost=prior.cost, prior_weight=weight
        )
        assert [tuple(r) for r in res.actions.tolist()] == [best, best]
        assert float(res.history["best"][-1, 0]) == pytest.approx(best_score, rel=1e-5)
        # the returned energy is the model's pure terminal energy, not the score
        expect = model.energy(model.rollout(s1, res.actions)[:, -1], goal).float()
        assert torch.equal(res.energy, expect)
        if isinstance(model, ConstantEnergy) or weight > 100:  # the prior alone decides
            assert list(best) == prior.most_likely(t)[0]
    # with a small weight an energy-0 order wins, and among them the prior's most likely
    if weight < 1:
        perms = list(itertools.permutations([0, 1, 2]))
        costs = prior.cost(torch.tensor(perms)).tolist()
        assert sorted(costs)[0] < sorted(costs)[1]  # a unique winner, so this can fail
        best, _ = brute_force_score(FlatEnergy(a), s1, goal, prior, weight, a, t)
        assert best == perms[costs.index(min(costs))]
        assert best != tuple(prior.most_likely(t)[0])  # the energy did matter here


def test_plan_stage_with_a_prior_writes_its_own_folder_and_the_report_labels_it(
    tmp_path,
    base,  # noqa: F811
):
    from geoworld_cli.data.features import FeatureStore

    base_root, ds, _, model = base
    run = new_run(tmp_path, base_root)
    common = {"method": "cem", "horizons": [2], "samples": 16, "elites": 4, "iterations": 2}
    plain = run_plan(run, PlanConfig(**common)).sets[0]
    prior = run_plan(run, PlanConfig(**common, prior_weight=2.0, prior_smoothing=0.5)).sets[0]
    assert plain.key == "plan.cem-sft-T2" and prior.key == "plan.cem_prior-sft-T2"
    assert prior.out_dir == run.path("plans/cem_prior-sft-T2") != plain.out_dir
    summary = json.loads((prior.out_dir / "summary.json").read_text())
    assert summary["label"] == "cem_prior" and summary["prior_weight"] == 2.0
    assert summary["prior"]["smoothing"] == 0.5 and summary["prior"]["fitted_on"] == "train"
    assert summary["config"]["prior_weight"] == 2.0
    assert "prior_weight" not in plain.summary["config"]  # the plain config is unchanged
    # energy_pred is the pure model energy of the plan (recomputed independently)
    plans = read_plans(prior.plans_path)
    store = FeatureStore.open(RunDir(base_root, create=False).path("extract"))
    x = torch.from_numpy(store.episode_states(split_episodes(ds, 2)))
    with torch.no_grad():
        s1, goal = model.encode(x[:, 0]), model.encode_target(x[:, -1])
        acts = torch.tensor(plans["pred"])
        ref = model.energy(model.rollout_reference(s1, acts)[:, -1], goal)
    assert plans["energy_pred"] == pytest.approx(ref.tolist(), rel=1e-4, abs=1e-5)
    both = run_plan(run, PlanConfig(**common, prior_weight=1.0, restrict_to_task=True)).sets[0]
    assert both.key == "plan.cem_task_prior-sft-T2"

    sets = {ps.key: ps for ps in find_plan_sets(run)}
    assert sets["plan.cem_prior-sft-T2"].prior and not sets["plan.cem_prior-sft-T2"].restricted
    assert (
        sets["plan.cem_task_prior-sft-T2"].prior and sets["plan.cem_task_prior-sft-T2"].restricted
    )
    assert sets["plan.cem_task_prior-sft-T2"].method == "cem"
    assert not sets["plan.cem-sft-T2"].prior
    labels = [row["label"] for row in build_report([run])["rows"]]
    assert labels == ["GeoWorld SFT", "GeoWorld SFT (prior)", "GeoWorld SFT (task, prior)"]
    assert row_label("cem", "grl", "hyperbolic", prior=True) == "GeoWorld SFT+GRL (prior)"


def test_prior_plans_record_the_score_and_the_error_split_compares_it(
    tmp_path,
    base,  # noqa: F811
):
    """A prior plan's search minimises energy + w·d(s1, goal)·cost, not the energy: the plans
    file records that score for the plan and the ground truth (checked against an independent
    float64 computation), and evaluate's model-vs-search split counts with it."""
    from geoworld_cli.data.features import FeatureStore

    base_root, ds, _, model = base
    run = new_run(tmp_path, base_root)
    weight = 2.0
    common = {"method": "cem", "horizons": [2], "samples": 16, "elites": 4, "iterations": 2}
    prior_set = run_plan(run, PlanConfig(**common, prior_weight=weight)).sets[0]
    plain_set = run_plan(run, PlanConfig(**common)).sets[0]
    plans = read_plans(prior_set.plans_path)
    assert "score_pred" not in read_plans(plain_set.plans_path)  # the energy is the score

    store = FeatureStore.open(RunDir(base_root, create=False).path("extract"))
    x = torch.from_numpy(store.episode_states(split_episodes(ds, 2)))
    prior = fit_from_dataset(ds, PlanConfig().prior_smoothing, PlanConfig().prior_start)
    with torch.no_grad():
        s1, goal = model.encode(x[:, 0]), model.encode_target(x[:, -1])
        d0 = model.energy(s1, goal).double()
    for which in ("pred", "gt"):
        seqs = torch.tensor(plans[which])
        cost = prior.cost(seqs[:, None, :])[:, 0].double()
        expect = torch.tensor(plans[f"energy_{which}"], dtype=torch.float64) + weight * d0 * cost
        assert plans[f"score_{which}"] == pytest.approx(expect.tolist(), rel=1e-5, abs=1e-6)

    sp, sg = np.array(plans["score_pred"]), np.array(plans["score_gt"])
    failed = np.array([p != g for p, g in zip(plans["pred"], plans["gt"], strict=True)])
    by_energy = np.array(plans["energy_gt"]) > np.array(plans["energy_pred"])
    row = next(r for r in build_report([run])["rows"] if r["label"] == "GeoWorld SFT (prior)")
    counts = row["errors"]["2"]["counts"]
    assert counts["model_error"] == int((failed & (sg > sp)).sum())
    assert counts["search_error"] == int((failed & (sg < sp)).sum())
    # on these episodes the energy alone would split them otherwise (7 model errors, not 11)
    assert int((failed & by_energy).sum()) != counts["model_error"]


def test_prior_options_are_validated():
    with pytest.raises(ConfigError, match="prior_weight"):
        PlanConfig(method="retrieval", prior_weight=1.0).validate()
    with pytest.raises(ConfigError, match="prior_weight"):
        PlanConfig(method="cem", prior_weight=-0.5).validate()
    with pytest.raises(ConfigError, match="prior_smoothing"):
        PlanConfig(method="cem", prior_weight=1.0, prior_smoothing=-1).validate()
    PlanConfig(method="retrieval", prior_weight=0.0).validate()  # 0 = off is fine anywhere
    assert PlanConfig(method="cem", prior_weight=0.0).label == "cem"
    assert PlanConfig(method="cem").stage_config(3) == PlanConfig(
        method="cem", prior_smoothing=0.3
    ).stage_config(3)  # prior knobs do not touch the plain stage's hash


def test_cli_rejects_a_prior_weight_for_a_method_without_cem(tmp_path):
    from typer.testing import CliRunner

    from geoworld_cli.cli.app import app

    args = ["plan", "--run", str(tmp_path / "r"), "--method", "retrieval", "--prior-weight", "1"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2
    assert "prior_weight" in res.output and "Traceback" not in res.output
    assert "--prior-weight" in CliRunner().invoke(app, ["plan", "--help"]).output


def test_error_split_of_a_prior_plan_without_scores_is_unknown_not_the_energy_one():
    """A prior plan written before scores were recorded: its energies do not say whether the
    search missed its own optimum, so no split is reported (None), while the same table with
    scores is split by the scores."""
    from geoworld_cli.evaluation.aggregate import error_split
    from geoworld_cli.evaluation.gather import PlanTable

    pred, gt = np.array([[0, 1], [1, 0]]), np.array([[1, 0], [1, 1]])  # both failed
    energies = {"energy_pred": np.array([1.0, 1.0]), "energy_gt": np.array([2.0, 2.0])}
    common = {"episode_id": ["a", "b"], "task_id": ["t", "t"], "pred": pred, "gt": gt}
    assert error_split(PlanTable(**common, **energies))["counts"]["model_error"] == 2
    old = PlanTable(
        **common, **energies, score_pred=np.full(2, np.nan), score_gt=np.full(2, np.nan)
    )
    assert error_split(old) is None
    scored = PlanTable(
        **common, **energies, score_pred=np.array([3.0, 1.0]), score_gt=np.array([2.5, 2.0])
    )
    assert error_split(scored)["counts"] == {"model_error": 1, "search_error": 1, "tie": 0}
