"""Baselines: random (mAcc ≈ 100/A), retrieval (1-NN, exact on train copies), oracle (true
world)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import torch

from geoworld_cli.data.episodes import build_episodes
from geoworld_cli.data.types import Episode, ProcedureDataset, Segment, Task, Video
from geoworld_cli.errors import ConfigError, DataError
from geoworld_cli.planning.baselines import (
    OraclePlanner,
    RandomPlanner,
    RetrievalPlanner,
    nearest,
    oracle_search,
    retrieval_keys,
)
from geoworld_cli.planning.types import task_mask
from geoworld_cli.world.world import EMPTY_SLOT, World, initial_state, state_to_json


def episode(i: int, horizon: int, task: str = "t0", actions=None) -> Episode:
    actions = tuple(actions) if actions is not None else (0,) * horizon
    return Episode(
        episode_id=f"v{i}/T{horizon}/0",
        video_id=f"v{i}",
        task_id=task,
        split="test",
        horizon=horizon,
        actions=actions,
        step_numbers=tuple(range(1, horizon + 1)),
        starts=(0.0,) * horizon,
        ends=(1.0,) * horizon,
        segment_indices=tuple(range(horizon)),
    )


# ------------------------------------------------------------------------------ random
def test_random_macc_is_one_over_the_vocabulary():
    a, horizon, n = 10, 3, 3000
    rng = np.random.default_rng(0)
    gt = rng.integers(a, size=(n, horizon))
    eps = [episode(i, horizon, actions=gt[i]) for i in range(n)]
    plans = RandomPlanner(a, seed=0).plan(eps).actions.numpy()
    assert plans.min() >= 0 and plans.max() < a
    macc = 100.0 * (plans == gt).mean()
    sigma = 100.0 * np.sqrt(0.1 * 0.9 / (n * horizon))
    assert abs(macc - 100.0 / a) < 4 * sigma, macc
    # every class is drawn about equally often
    counts = np.bincount(plans.ravel(), minlength=a)
    assert counts.min() > 0.8 * n * horizon / a


def test_random_is_seeded_per_episode():
    eps = [episode(i, 4) for i in range(20)]
    a = RandomPlanner(7, seed=3).plan(eps).actions
    b = RandomPlanner(7, seed=3).plan(eps).actions
    assert torch.equal(a, b)
    shuffled = RandomPlanner(7, seed=3).plan(eps[::-1]).actions
    assert torch.equal(shuffled, a.flip(0))  # independent of order and companions
    assert not torch.equal(RandomPlanner(7, seed=4).plan(eps).actions, a)


def test_random_with_task_restriction_draws_only_task_actions():
    vocab = {"t0": [1, 4], "t1": [0, 2, 6]}
    eps = [episode(i, 3, task="t0" if i % 2 else "t1") for i in range(200)]

    def mask(episodes):
        return task_mask([e.task_id for e in episodes], lambda t: vocab[t], 7)

    plans = RandomPlanner(7, seed=0, task_mask=mask).plan(eps).actions
    for ep, row in zip(eps, plans.tolist(), strict=True):
        assert set(row) <= set(vocab[ep.task_id])
    assert set(plans[1::2].flatten().tolist()) == {1, 4}
    assert set(plans[0::2].flatten().tolist()) == {0, 2, 6}


def test_task_mask_rejects_ids_outside_the_vocabulary():
    with pytest.raises(ConfigError, match="outside the model's vocabulary of 5"):
        task_mask(["t"], lambda t: [1, 7], 5)


# --------------------------------------------------------------------------- retrieval
def test_retrieval_returns_the_train_sequence_of_an_identical_query():
    g = torch.Generator().manual_seed(0)
    m, d, horizon = 40, 8, 3
    start, goal = torch.randn(m, d, generator=g), torch.randn(m, d, generator=g)
    actions = torch.randint(20, (m, horizon), generator=g)
    picks = [3, 17, 39, 0]

    def features(eps):
        idx = [int(e.video_id[1:]) for e in eps]
        return start[idx], goal[idx]

    for metric in ("cosine", "l2"):
        planner = RetrievalPlanner(start, goal, actions, features, metric)
        plans = planner.plan([episode(i, horizon) for i in picks])
        assert plans.actions.tolist() == actions[picks].tolist()
        assert plans.extra["retrieved"].tolist() == picks
        assert float(plans.extra["retrieval_distance"].abs().max()) < 1e-5


def test_nearest_matches_a_numpy_brute_force():
    rng = np.random.default_rng(1)
    ts, tg = rng.normal(size=(30, 5)), rng.normal(size=(30, 5))
    qs, qg = rng.normal(size=(12, 5)), rng.normal(size=(12, 5))

    def cos(u, v):
        return float(u @ v / np.linalg.norm(u) / np.linalg.norm(v))

    for metric in ("cosine", "l2"):
        keys = retrieval_keys(torch.tensor(ts), torch.tensor(tg), metric)
        q = retrieval_keys(torch.tensor(qs), torch.tensor(qg), metric)
        idx, dist = nearest(keys, q, metric, chunk=5)
        for i in range(12):
            if metric == "cosine":
                d = [1 - (cos(qs[i], ts[j]) + cos(qg[i], tg[j])) / 2 for j in range(30)]
            else:
                d = [np.linalg.norm(np.r_[qs[i] - ts[j], qg[i] - tg[j]]) for j in range(30)]
            assert int(idx[i]) == int(np.argmin(d))
            assert float(dist[i]) == pytest.approx(min(d), abs=1e-5)


def test_retrieval_ties_go_to_the_first_training_episode():
    start = torch.ones(3, 4)
    goal = torch.ones(3, 4)
    actions = torch.tensor([[5, 5], [1, 1], [2, 2]])
    planner = RetrievalPlanner(start, goal, actions, lambda eps: (start[:1], goal[:1]), "l2")
    assert planner.plan([episode(0, 2)]).actions.tolist() == [[5, 5]]


# ------------------------------------------------------------------------------ oracle
EFFECTS = [
    {"op": "place", "slot": 0, "shape": 1},  # 0 place circle left
    {"op": "paint", "slot": 0, "colour": 1},  # 1 paint left red
    {"op": "fill", "slot": 0},  # 2 fill left
    {"op": "place", "slot": 1, "shape": 2},  # 3 place square right
    {"op": "paint", "slot": 1, "colour": 3},  # 4 paint right blue
    {"op": "lift", "slot": 0},  # 5 lift left
    {"op": "remove", "slot": 1},  # 6 remove right
]
EMPTY = initial_state([EMPTY_SLOT, EMPTY_SLOT])
SCRIPTS = {"vA": ("t0", [0, 1, 2, 3, 4]), "vB": ("t0", [3, 0, 4, 1, 2]), "vC": ("t1", [0, 5])}


def tiny_world(root: Path) -> tuple[World, ProcedureDataset]:
    """A two-slot world written by hand; true states are recorded by stepping the world."""
    spec = {
        "kind": "procedural",
        "layout": "crosstask",
        "state_space": {"slots": [{"name": "left"}, {"name": "right"}]},
        "actions": [{"name": f"a{i}", "effect": e} for i, e in enumerate(EFFECTS)],
        "tasks": [
            {"task_id": "t0", "index": 0, "name": "zero", "actions": [0, 1, 2, 3, 4]},
            {"task_id": "t1", "index": 1, "name": "one", "actions": [0, 5]},
        ],
    }
    videos: dict = {}
    world = World(spec, videos, root)
    ds_videos = {}
    for vid, (task, acts) in SCRIPTS.items():
        states = world.rollout(EMPTY, acts)
        assert states is not None
        videos[vid] = {
            "task_id": task,
            "actions": acts,
            "states": [state_to_json(x) for x in states],
        }
        segs = [Segment(i + 1, a, float(i), i + 0.5, i) for i, a in enumerate(acts)]
        ds_videos[vid] = Video(vid, task, segs, split="test")
    tasks = {"t0": Task("t0", "zero", []), "t1": Task("t1", "one", [])}
    ds = ProcedureDataset("synthetic", root, tasks, [f"a{i}" for i in range(7)], "x", ds_videos)
    return world, ds


def count_paths(world: World, state, goal, steps: int, actions) -> int:
    """Depth-first count of the sequences of ``steps`` actions from ``state`` to ``goal``."""
    if steps == 0:
        return int(state == goal)
    total = 0
    for a in actions:
        nxt = world.step(state, a)
        if nxt is not None:
            total += count_paths(world, nxt, goal, steps - 1, actions)
    return total


def brute_oracle(world: World, start, goal, horizon, actions):
    """All sequences over ``actions`` reaching ``goal`` exactly, in lexicographic order."""
    hits = []
    for seq in itertools.product(sorted(actions), repeat=horizon):
        states = world.rollout(start, seq)
        if states is not None and states[-1] == goal:
            hits.append(seq)
    return hits


@pytest.mark.parametrize("restrict", [False, True])
def test_oracle_reaches_the_goal_with_the_first_sequence_and_counts_them(tmp_path, restrict):
    world, ds = tiny_world(tmp_path)
    for horizon in (2, 3):
        eps = build_episodes(ds, horizon, convention="plain", split="test")
        planner = OraclePlanner(world, restrict_to_task=restrict)
        plans = planner.plan(eps)
        for i, ep in enumerate(eps):
            states = world.boundary_states(ep.video_id)
            start, goal = states[ep.segment_indices[0]], states[ep.segment_indices[-1] + 1]
            cand = world.task_actions(ep.task_id) if restrict else range(7)
            hits = brute_oracle(world, start, goal, horizon, cand)
            assert hits, "the ground truth itself reaches the goal"
            assert tuple(plans.actions[i].tolist()) == hits[0]
            assert world.rollout(start, plans.actions[i].tolist())[-1] == goal
            assert int(plans.extra["valid_sequences"][i]) == len(hits)
            assert bool(plans.extra["reached"][i])
    # some episodes are ambiguous: reorderable steps (placing left or right first)
    eps = build_episodes(ds, 3, convention="plain", split="test")
    assert int(OraclePlanner(world).plan(eps).extra["valid_sequences"].max()) > 1


def test_oracle_unreachable_goal_returns_valid_steps(tmp_path):
    world, _ = tiny_world(tmp_path)
    far = world.rollout(EMPTY, [0, 1, 2, 3, 4, 5])[-1]  # six changes: not reachable in 3
    res = oracle_search(world.step, EMPTY, far, 3, range(7))
    assert res.count == 0 and not res.reached
    assert res.sequence is not None and world.rollout(EMPTY, res.sequence) is not None
    assert res.sequence == (0, 1, 2)  # first applicable sequence in lexicographic order
    res6 = oracle_search(world.step, EMPTY, far, 6, range(7))
    assert res6.reached and res6.count == count_paths(world, EMPTY, far, 6, range(7))
    assert res6.count > 1
    assert world.rollout(EMPTY, res6.sequence)[-1] == far


def test_oracle_state_limit_is_a_clear_error(tmp_path):
    world, _ = tiny_world(tmp_path)
    with pytest.raises(ConfigError, match="restrict it to the task"):
        oracle_search(world.step, EMPTY, EMPTY, 4, range(7), max_states=3)


def test_oracle_missing_video_states_is_a_data_error(tmp_path):
    world, _ = tiny_world(tmp_path)
    bad = episode(9, 2)
    with pytest.raises(DataError, match="v9"):
        OraclePlanner(world).plan([bad])
