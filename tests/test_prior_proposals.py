"""The step prior as a CEM proposal: ``TransitionPrior.sample`` and ``--prior-proposals``."""

from __future__ import annotations

import itertools
import json

import pytest
import torch
from test_cem import problem, seeds_for
from test_plan_stage import base, new_run  # noqa: F401  (``base``: a fixture)

from geoworld_cli.errors import ConfigError
from geoworld_cli.evaluation.report import build_report, find_plan_sets, row_label
from geoworld_cli.planning.cem import CategoricalCEMConfig, categorical_cem
from geoworld_cli.planning.config import PlanConfig
from geoworld_cli.planning.prior import TransitionPrior
from geoworld_cli.planning.stage import run_plan
from geoworld_cli.planning.types import generators

SEQS = [[2, 0, 3, 1], [2, 0, 1], [0, 3, 1, 2], [3, 2, 0], [1, 1, 2]]


def chain_probability(prior: TransitionPrior, seq, allowed=None) -> float:
    """p(seq) under the chain restricted to ``allowed`` (renormalised), in float64 loops."""
    a = prior.num_actions
    ok = [True] * a if allowed is None else allowed
    start = [float(prior.start[i]) * ok[i] for i in range(a)]
    p = start[seq[0]] / sum(start)
    for x, y in zip(seq[:-1], seq[1:], strict=True):
        row = [float(prior.transition[x, j]) * ok[j] for j in range(a)]
        p *= row[y] / sum(row)
    return p


def test_sample_draws_sequences_with_the_chain_probabilities():
    prior = TransitionPrior.fit(SEQS, 4, smoothing=0.5)
    n, t = 40_000, 3
    draws = prior.sample(n, t, generators([11, 12]))
    assert draws.shape == (2, n, t) and draws.dtype == torch.int64
    assert not torch.equal(draws[0], draws[1])  # each episode has its own generator
    for seq in itertools.product(range(4), repeat=t):
        p = chain_probability(prior, seq)
        freq = float((draws[0] == torch.tensor(seq)).all(-1).double().mean())
        assert abs(freq - p) <= 5 * (p * (1 - p) / n) ** 0.5 + 1e-4, (seq, freq, p)
    again = prior.sample(n, t, generators([11, 12]))
    assert torch.equal(draws, again)  # reproducible from the seeds


def test_sample_respects_the_candidate_mask_and_renormalises():
    prior = TransitionPrior.fit(SEQS, 4, smoothing=0.5)
    allowed = torch.tensor([[True, False, True, True], [False, True, True, False]])
    n, t = 30_000, 2
    draws = prior.sample(n, t, generators([3, 4]), allowed)
    for e in range(2):
        assert allowed[e][draws[e]].all()  # a label outside the mask is never drawn
        ok = allowed[e].tolist()
        for seq in itertools.product([i for i in range(4) if ok[i]], repeat=t):
            p = chain_probability(prior, seq, ok)
            freq = float((draws[e] == torch.tensor(seq)).all(-1).double().mean())
            assert abs(freq - p) <= 5 * (p * (1 - p) / n) ** 0.5 + 1e-4, (e, seq, freq, p)
    with pytest.raises(ValueError, match="allowed"):
        prior.sample(4, 2, generators([1, 2]), allowed[:1])


def test_sample_is_uniform_over_the_mask_where_the_chain_has_no_mass():
    # smoothing 0: label 3 never starts a sequence and never follows 1
    prior = TransitionPrior.fit([[0, 1], [1, 2], [2, 0]], 4, smoothing=0.0)
    allowed = torch.tensor([[False, True, False, True]])  # after 1 only {1, 3}: both mass 0
    draws = prior.sample(20_000, 2, generators([5]), allowed)
    assert (draws[0, :, 0] == 1).all()  # the only allowed start with mass
    second = draws[0, :, 1]
    assert set(second.tolist()) == {1, 3}
    assert abs(float((second == 3).double().mean()) - 0.5) < 0.02


class OneNeedle:
    """Energy 0 for one target sequence, 1 for every other: blind sampling rarely finds it."""

    def __init__(self, target):
        self.target = torch.tensor(target)

    def rollout(self, s1, actions):
        hit = (actions == self.target).cumprod(-1).to(s1.dtype)  # (B, T): prefix matches so far
        return s1[:, None] + hit[..., None]

    def energy(self, states, goal):
        return 1.0 - states[..., 0]


def test_proposals_replace_the_last_samples_and_zero_is_the_plain_search():
    toy, s1, goal = problem(num_episodes=6, num_actions=5, horizon=3)
    cfg = CategoricalCEMConfig(samples=24, elites=4, iterations=3)
    prior = TransitionPrior.fit([[0, 1, 2, 3, 4], [4, 3]], 5)
    ref = categorical_cem(toy, s1, goal, 3, 5, cfg, seeds_for(6))
    for kwargs in ({"proposal": prior.sample}, {"proposal_fraction": 0.5}):
        res = categorical_cem(toy, s1, goal, 3, 5, cfg, seeds_for(6), **kwargs)
        assert torch.equal(res.actions, ref.actions) and torch.equal(res.probs, ref.probs)
    with pytest.raises(ConfigError, match="prior_proposals"):
        categorical_cem(
            toy, s1, goal, 3, 5, cfg, seeds_for(6), proposal=prior.sample, proposal_fraction=1.0
        )

    # A needle among 6^4 = 1,296 sequences, one iteration of 8 samples: the plain search
    # misses it; a proposal that knows the needle finds it in every episode, and a
    # fraction of 0.25 hands it exactly the last 2 samples.
    target = [4, 1, 5, 2]
    needle = OneNeedle(target)
    s1, goal = torch.zeros(3, 1, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64)
    cfg = CategoricalCEMConfig(samples=8, elites=2, iterations=1)
    calls = []

    def propose(n, horizon, gens, allowed):
        calls.append(n)
        return torch.tensor(target).expand(len(gens), n, horizon).clone()

    plain = categorical_cem(needle, s1, goal, 4, 6, cfg, seeds_for(3))
    assert (plain.energy == 1).all()
    found = categorical_cem(
        needle, s1, goal, 4, 6, cfg, seeds_for(3), proposal=propose, proposal_fraction=0.25
    )
    assert calls == [2] and (found.energy == 0).all()
    assert found.actions.tolist() == [target] * 3


def test_a_prior_proposal_finds_the_likely_order_the_plain_search_misses():
    # Energy is flat; the chain puts its mass on one order. With pure energy the returned plan
    # is the first minimum seen, so proposals change the plan only through what was sampled;
    # under the score (weight > 0) the proposals reach the brute-force optimum with a budget
    # at which the factorised search does not, on every episode.
    a, t = 8, 4
    chain = [[0, 5, 2, 7]] * 50 + [[1, 2, 3]]
    prior = TransitionPrior.fit(chain, a, smoothing=0.1)
    best = prior.most_likely(t)[0]
    assert best == [0, 5, 2, 7]

    class Flat:
        def rollout(self, s1, actions):
            return s1[:, None].expand(-1, actions.shape[1], -1)

        def energy(self, states, goal):
            return torch.ones(states.shape[0], dtype=states.dtype)

    e = 8
    s1 = goal = torch.zeros(e, 1, dtype=torch.float64)
    cfg = CategoricalCEMConfig(samples=16, elites=4, iterations=2)
    kw = {"prior_cost": prior.cost, "prior_weight": 1.0}
    plain = categorical_cem(Flat(), s1, goal, t, a, cfg, seeds_for(e), **kw)
    seeded = categorical_cem(
        Flat(), s1, goal, t, a, cfg, seeds_for(e), **kw, proposal=prior.sample,
        proposal_fraction=0.5,
    )  # fmt: skip
    assert seeded.actions.tolist() == [best] * e
    assert sum(row == best for row in plain.actions.tolist()) < e


def test_proposal_options_are_validated_and_kept_out_of_plain_hashes():
    with pytest.raises(ConfigError, match="prior_proposals"):
        PlanConfig(method="retrieval", prior_proposals=0.5).validate()
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ConfigError, match="prior_proposals"):
            PlanConfig(method="cem", prior_proposals=bad).validate()
    assert PlanConfig(method="cem").stage_config(3) == PlanConfig(
        method="cem", prior_proposals=0.0
    ).stage_config(3)
    cfg = PlanConfig(method="cem", prior_proposals=0.5, prior_weight=0.1, restrict_to_task=True)
    assert cfg.label == "cem_task_prior_proposals"
    assert cfg.stage_config(3)["prior_proposals"] == 0.5
    assert PlanConfig(method="cem", prior_proposals=0.5).label == "cem_proposals"


def test_plan_stage_with_proposals_writes_its_own_rows(tmp_path, base):  # noqa: F811
    base_root, _, _, _ = base
    run = new_run(tmp_path, base_root)
    common = {"method": "cem", "horizons": [2], "samples": 16, "elites": 4, "iterations": 2}
    run_plan(run, PlanConfig(**common))
    pp = run_plan(run, PlanConfig(**common, prior_proposals=0.5)).sets[0]
    both = run_plan(run, PlanConfig(**common, prior_proposals=0.5, prior_weight=1.0)).sets[0]
    assert pp.key == "plan.cem_proposals-sft-T2"
    assert both.key == "plan.cem_prior_proposals-sft-T2"
    summary = json.loads((pp.out_dir / "summary.json").read_text())
    assert summary["prior_proposals"] == 0.5 and summary["identity"]["prior_proposals"] == 0.5
    assert summary["prior"]["fitted_on"] == "train" and summary["prior_weight"] == 0.0
    sets = {ps.key: ps for ps in find_plan_sets(run)}
    assert sets["plan.cem_proposals-sft-T2"].proposals and not sets["plan.cem-sft-T2"].proposals
    labels = [row["label"] for row in build_report([run])["rows"]]
    assert labels == [
        "GeoWorld SFT",
        "GeoWorld SFT (proposals)",
        "GeoWorld SFT (prior, proposals)",
    ]
    assert row_label("cem", "grl", "euclidean", proposals=True) == "Euclidean SFT+GRL (proposals)"


def test_cli_rejects_proposals_for_a_method_without_cem(tmp_path):
    from typer.testing import CliRunner

    from geoworld_cli.cli.app import app

    args = ["plan", "--run", str(tmp_path / "r"), "--method", "random", "--prior-proposals", "0.5"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2
    assert "prior_proposals" in res.output and "Traceback" not in res.output
