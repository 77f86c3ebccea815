"""How hard a synthetic dataset is for planning, measured on its true states (brute force).

Episodes are windows of ``horizon`` consecutive steps of a video (videos with fewer steps are
skipped); the start is the true state before the first step, the goal the state after the
last. Three measurements:

- **ambiguity**: how many (start, goal) pairs are reached by more than one action sequence,
  among the videos (observed) and in the world (every sequence of the task's actions of that
  length from start to goal, found by depth-first search);
- **oracle**: knows the true transition function and the true start and goal: among the
  sequences that reach the goal it picks the one seen most often in training episodes of the
  task (ties: the smallest), so its success rate is an upper bound for a planner that only has
  the start and goal;
- **state retrieval**: the best case of a retrieval baseline: it sees the true states (perfect
  features) and returns the actions of the training episode whose (start, goal) is nearest in
  Hamming distance over all slot attributes, the hand and the order marks (ties: the most
  frequent sequence, then the smallest).

A dataset is hard in the intended way when state retrieval stays well below the oracle: the
start and goal frames do not reveal the intermediate steps, the transition function does.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from geoworld_cli.world.world import State, World


@dataclass(frozen=True)
class StateEpisode:
    video_id: str
    task_id: str
    split: str
    start: State
    goal: State
    actions: tuple[int, ...]


def state_episodes(world: World, horizon: int) -> list[StateEpisode]:
    """Every window of ``horizon`` steps of every video, with its true start and goal."""
    out = []
    for vid in world.video_ids:
        states = world.boundary_states(vid)
        actions = world.video_actions(vid)
        task, split = world.video_task(vid), world.video_split(vid)
        for i in range(len(actions) - horizon + 1):
            out.append(
                StateEpisode(
                    vid,
                    task,
                    split,
                    states[i],
                    states[i + horizon],
                    tuple(actions[i : i + horizon]),
                )
            )
    return out


def valid_plans(
    world: World, start: State, goal: State, horizon: int, actions: Sequence[int]
) -> list[tuple[int, ...]]:
    """Every sequence of ``horizon`` actions from ``actions`` that leads from start to goal."""
    pool = sorted(set(actions))
    found: list[tuple[int, ...]] = []
    dead: set[tuple[State, int]] = set()  # (state, steps left) from which the goal is unreachable

    def search(state: State, left: int, prefix: tuple[int, ...]) -> bool:
        if left == 0:
            if state == goal:
                found.append(prefix)
                return True
            return False
        if (state, left) in dead:
            return False
        hit = False
        for a in pool:
            nxt = world.step(state, a)
            if nxt is not None and search(nxt, left - 1, prefix + (a,)):
                hit = True
        if not hit:
            dead.add((state, left))
        return hit

    search(start, horizon, ())
    return found


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return (a != b).sum(axis=-1)


def _vector(ep: StateEpisode) -> np.ndarray:
    """Start and goal as one vector: every slot attribute, the hand's slot and the marks."""
    values = [x for s in (ep.start, ep.goal) for slot in s[0] for x in slot]
    values += [ep.start[1], ep.goal[1]]
    values += [x for s in (ep.start, ep.goal) for mark in s[2] for x in mark]
    return np.array(values, dtype=np.int16)


def difficulty_report(world: World, horizon: int = 3) -> dict:
    """Ambiguity counts and oracle vs. state-retrieval success rates (see module docstring)."""
    eps = state_episodes(world, horizon)
    by_pair: dict[tuple, set[tuple[int, ...]]] = {}
    for e in eps:
        by_pair.setdefault((e.task_id, e.start, e.goal), set()).add(e.actions)
    plans = {}
    for key in by_pair:
        task, start, goal = key
        plans[key] = valid_plans(world, start, goal, horizon, sorted(world.task_actions(task)))
    multi_world = sum(len(p) > 1 for p in plans.values())
    ep_multi_world = sum(len(plans[(e.task_id, e.start, e.goal)]) > 1 for e in eps)

    train = [e for e in eps if e.split == "train"]
    test = [e for e in eps if e.split == "test"]
    freq: dict[str, Counter] = {}
    for e in train:
        freq.setdefault(e.task_id, Counter())[e.actions] += 1
    oracle_hits = retrieval_hits = exact_pairs = 0
    if train and test:
        train_vecs = np.stack([_vector(e) for e in train])
        train_pairs = {(e.start, e.goal) for e in train}
        for e in test:
            candidates = plans[(e.task_id, e.start, e.goal)]
            counts = freq.get(e.task_id, Counter())
            best = min(candidates, key=lambda p: (-counts[p], p))
            oracle_hits += best == e.actions
            d = _hamming(train_vecs, _vector(e)[None, :])
            tied = Counter(train[i].actions for i in np.flatnonzero(d == d.min()))
            guess = min(tied, key=lambda p: (-tied[p], p))
            retrieval_hits += guess == e.actions
            exact_pairs += (e.start, e.goal) in train_pairs
    n_test = len(test)
    return {
        "horizon": horizon,
        "episodes": len(eps),
        "train_episodes": len(train),
        "test_episodes": n_test,
        "distinct_pairs": len(by_pair),
        "pairs_with_several_observed_sequences": sum(len(s) > 1 for s in by_pair.values()),
        "pairs_with_several_valid_sequences": multi_world,
        "episodes_with_several_valid_sequences": ep_multi_world,
        "mean_valid_sequences": float(np.mean([len(p) for p in plans.values()])) if plans else 0.0,
        "oracle_sr": 100.0 * oracle_hits / n_test if n_test else float("nan"),
        "state_retrieval_sr": 100.0 * retrieval_hits / n_test if n_test else float("nan"),
        "test_pairs_seen_in_train": 100.0 * exact_pairs / n_test if n_test else float("nan"),
    }
