"""Planners without a world model (``planning/model_free.py``) and the true-world ceiling
(``oracle --oracle-ties prior``), checked against brute force over every sequence."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from geoworld_cli.planning.baselines import OraclePlanner, oracle_search
from geoworld_cli.planning.model_free import (
    ChainPlanner,
    EndpointPlanner,
    Standardiser,
    fit_softmax,
    sequence_log_score,
    train_sequence_model,
    viterbi,
)
from geoworld_cli.planning.prior import TransitionPrior
from tests.test_baselines import EMPTY, SCRIPTS, brute_oracle, tiny_world


class Ep:
    """The fields of an Episode the planners read."""

    def __init__(self, eid, horizon, task_id="t0", video_id="v", segment_indices=(0,)):
        self.episode_id, self.horizon, self.task_id = eid, horizon, task_id
        self.video_id, self.segment_indices = video_id, segment_indices


def brute_best(unary, log_tr, allowed=None):
    """The lexicographically first sequence of the highest float64 score, by enumeration."""
    e, t_len, a = unary.shape
    out = []
    for i in range(e):
        cand = [x for x in range(a) if allowed is None or bool(allowed[i, x])]
        best, best_s = None, -math.inf
        for seq in itertools.product(cand, repeat=t_len):
            s = sum(float(unary[i, t, x]) for t, x in enumerate(seq))
            s += sum(float(log_tr[x, y]) for x, y in zip(seq[:-1], seq[1:], strict=True))
            if s > best_s + 1e-12:
                best, best_s = seq, s
        out.append(best)
    return torch.tensor(out)


@pytest.mark.parametrize("horizon", [1, 2, 3, 4])
def test_viterbi_equals_brute_force(horizon):
    g = torch.Generator().manual_seed(horizon)
    a = 5
    unary = torch.randn(6, horizon, a, generator=g, dtype=torch.float64)
    log_tr = torch.log_softmax(torch.randn(a, a, generator=g, dtype=torch.float64), -1)
    allowed = torch.rand(6, a, generator=g) > 0.3
    allowed[:, 0] = True
    for mask in (None, allowed):
        got = viterbi(unary, log_tr, mask)
        want = brute_best(unary, log_tr, mask)
        assert torch.equal(got, want)
        # the score function agrees with the enumeration's arithmetic
        s = sequence_log_score(unary, log_tr, got)
        for i in range(len(got)):
            ref = sum(float(unary[i, t, x]) for t, x in enumerate(got[i].tolist()))
            ref += sum(float(log_tr[x, y]) for x, y in zip(got[i, :-1], got[i, 1:], strict=True))
            assert math.isclose(float(s[i]), ref, rel_tol=1e-12, abs_tol=1e-12)


def test_chain_planner_is_the_chains_most_likely_sequence():
    seqs = [[0, 1, 2, 3], [0, 1, 2], [2, 3, 0, 1], [1, 2, 3]]
    prior = TransitionPrior.fit(seqs, 4, smoothing=0.5)
    planner = ChainPlanner(prior.start.log(), prior.transition.log())
    eps = [Ep("a", 3), Ep("b", 3)]
    plans = planner.plan(eps)
    best, cost = prior.most_likely(3)
    assert plans.actions.tolist() == [best, best]
    # and it is the brute-force minimum of the prior's cost (its mean -log p per step)
    all_seqs = torch.tensor(list(itertools.product(range(4), repeat=3)))
    costs = prior.cost(all_seqs).double()
    assert math.isclose(float(costs.min()), cost, rel_tol=1e-6)
    assert math.isclose(float(plans.extra["log_score"][0]), -3 * cost, rel_tol=1e-5)


def test_chain_planner_keeps_to_the_candidates():
    prior = TransitionPrior.fit([[0, 1, 0, 1]], 3, smoothing=0.1)
    allowed = torch.tensor([[False, True, True]])
    planner = ChainPlanner(prior.start.log(), prior.transition.log(), lambda eps: allowed)
    plans = planner.plan([Ep("a", 4)])
    assert set(plans.actions.flatten().tolist()) <= {1, 2}


def test_endpoint_planner_reads_first_and_last_step_and_fills_the_middle_with_the_chain():
    """Separable features: the classifiers are right, the middle is the chain's best bridge."""
    d, a = 6, 4
    protos = torch.eye(a, d) * 4.0
    g = torch.Generator().manual_seed(0)
    y = torch.arange(a).repeat(30)
    x = protos[y] + 0.1 * torch.randn(len(y), d, generator=g)
    standardise = Standardiser.fit(x)
    first = fit_softmax(standardise(x), y, a)
    last = fit_softmax(standardise(x), y, a)
    assert (first(standardise(x)).argmax(1) == y).all()
    # the chain: 0 -> 2 -> 3 most likely, 1 -> 3 too
    prior = TransitionPrior.fit([[0, 2, 3], [0, 2, 3], [1, 3], [0, 1, 3]], a, smoothing=0.1)

    def features(eps):
        start = torch.stack([protos[e.first] for e in eps])
        goal = torch.stack([protos[e.last] for e in eps])
        return start, goal

    eps = [Ep("a", 3), Ep("b", 2)]
    eps[0].first, eps[0].last = 0, 3
    eps[1].first, eps[1].last = 1, 3
    planner = EndpointPlanner(first, last, standardise, prior.transition.log(), features)
    got = [planner.plan([e]).actions[0].tolist() for e in eps]
    assert got == [[0, 2, 3], [1, 3]]
    # the decode is exact: brute force over the same potentials
    unary = planner.unary([eps[0]])
    assert torch.equal(
        viterbi(unary, prior.transition.log()), brute_best(unary, prior.transition.log())
    )


def test_softmax_fit_matches_the_float64_optimum_of_its_objective():
    """L-BFGS reaches the convex objective's minimum: the gradient vanishes there."""
    g = torch.Generator().manual_seed(1)
    x = torch.randn(80, 5, generator=g)
    y = torch.randint(3, (80,), generator=g)
    layer = fit_softmax(x, y, 3, weight_decay=1e-2)
    w = layer.weight.detach().double().requires_grad_()
    b = layer.bias.detach().double().requires_grad_()
    loss = torch.nn.functional.cross_entropy(x.double() @ w.T + b, y) + 1e-2 * w.pow(2).sum()
    gw, gb = torch.autograd.grad(loss, [w, b])
    assert gw.abs().max() < 1e-3 and gb.abs().max() < 1e-3


def test_sequence_model_is_seeded_and_learns_a_deterministic_map():
    g = torch.Generator().manual_seed(2)
    n, a, h = 200, 5, 3
    acts = torch.randint(a, (n, h), generator=g)
    onehot = torch.nn.functional.one_hot(acts, a).float()  # (n, h, a)
    start = torch.cat([onehot[:, 0], onehot[:, 1]], 1) + 0.05 * torch.randn(n, 2 * a, generator=g)
    goal = torch.cat([onehot[:, 2], torch.zeros(n, a)], 1)
    m1 = train_sequence_model(start, goal, acts, a, steps=300, hidden=64, seed=3)
    m2 = train_sequence_model(start, goal, acts, a, steps=300, hidden=64, seed=3)
    for p1, p2 in zip(m1.parameters(), m2.parameters(), strict=True):
        assert torch.equal(p1, p2)
    with torch.no_grad():
        acc = (m1(start, goal).argmax(-1) == acts).float().mean()
    assert acc > 0.95
    m3 = train_sequence_model(start, goal, acts, a, steps=300, hidden=64, seed=4)
    assert any(
        not torch.equal(p1, p3) for p1, p3 in zip(m1.parameters(), m3.parameters(), strict=True)
    )


@pytest.mark.parametrize("horizon", [2, 3, 4, 5])
def test_oracle_with_prior_ties_is_the_most_likely_goal_reaching_sequence(tmp_path, horizon):
    world, _ = tiny_world(tmp_path)
    prior = TransitionPrior.fit(
        [acts for _, acts in SCRIPTS.values()] + [[3, 4, 0, 1, 2, 6]], world.num_actions, 0.5
    )
    lp0, ltr = prior.start.log().tolist(), prior.transition.log().tolist()
    acts = range(world.num_actions)
    start = EMPTY
    # every goal the world reaches in `horizon` steps
    goals = set()
    for seq in itertools.product(acts, repeat=horizon):
        states = world.rollout(start, seq)
        if states is not None:
            goals.add(states[-1])
    assert goals
    for goal in sorted(goals, key=repr)[:12]:
        hits = brute_oracle(world, start, goal, horizon, acts)
        res = oracle_search(world.step, start, goal, horizon, acts, prior=(lp0, ltr))
        assert res.count == len(hits) and res.reached

        def logp(seq):
            return lp0[seq[0]] + sum(ltr[x][y] for x, y in zip(seq[:-1], seq[1:], strict=True))

        best = max(logp(s) for s in hits)
        first_best = next(s for s in hits if logp(s) >= best - 1e-12)
        assert res.sequence == first_best
        # without the prior: the lexicographically first, as before
        assert oracle_search(world.step, start, goal, horizon, acts).sequence == hits[0]


def test_oracle_planner_takes_a_prior(tmp_path):
    world, _ = tiny_world(tmp_path)
    prior = TransitionPrior.fit([[3, 0, 4, 1, 2]], world.num_actions, 0.01)
    planner = OraclePlanner(world, prior=prior)
    ep = Ep("vB", 5, video_id="vB", segment_indices=(0, 1, 2, 3, 4))
    plans = planner.plan([ep])
    # several orders reach vB's goal; the prior (fitted on vB's order) picks vB's
    assert int(plans.extra["valid_sequences"][0]) > 1
    assert plans.actions[0].tolist() == [3, 0, 4, 1, 2]
