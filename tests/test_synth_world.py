"""The synthetic world without pixels: transition semantics, grammars, difficulty (brute force)."""

from __future__ import annotations

import itertools
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from geoworld_cli.world.catalog import build_catalog
from geoworld_cli.world.difficulty import difficulty_report, valid_plans
from geoworld_cli.world.presets import DIFFICULTIES, make_config
from geoworld_cli.world.procedural import plan_procedural
from geoworld_cli.world.tasks import generate_tasks
from geoworld_cli.world.world import (
    COVERED,
    REST,
    Effect,
    World,
    apply_effect,
    grid_neighbours,
    initial_state,
    slot_grid,
    state_from_json,
)
from geoworld_cli.world.writer import states_document


def _world(plan) -> World:
    """A World straight from a plan (what World.load reads back from world/states.json)."""
    return World(plan.world, states_document(plan)["videos"], Path("."))


@pytest.fixture(scope="module")
def test_plan():
    return plan_procedural(make_config(overrides={"out": "unused", "preset": "test"}))


@pytest.fixture(scope="module")
def demo_plan():
    return plan_procedural(make_config(overrides={"out": "unused", "preset": "demo"}))


# ------------------------------------------------------------------------------- semantics


def test_slot_grid_and_neighbours_hand_computed():
    assert slot_grid(6) == (
        2,
        3,
        ["front left", "front centre", "front right", "back left", "back centre", "back right"],
    )
    assert slot_grid(4)[2] == ["front left", "front right", "back left", "back right"]
    near = grid_neighbours(6)
    # 0 1 2 (front) / 3 4 5 (back): slot 1 touches 0, 2 and 4; corner 3 touches 0 and 4
    assert near[1] == {0, 1, 2, 4} and near[3] == {0, 3, 4} and near[5] == {2, 4, 5}


def test_apply_effect_hand_computed_cases():
    reach = grid_neighbours(6)
    s0 = initial_state([(0, 0, 0, 0), (2, 3, 0, 0)] + [(0, 0, 0, 0)] * 4)
    # place on an empty slot; the hand moves there
    s1 = apply_effect(Effect("place", 0, shape=1), s0, reach)
    assert s1 == (((1, 0, 0, 0), (2, 3, 0, 0)) + ((0, 0, 0, 0),) * 4, 0, ())
    assert apply_effect(Effect("place", 1, shape=1), s0, reach) is None  # slot 1 is taken
    # paint: not to the same colour; fill: only once; lift/lower toggle
    assert apply_effect(Effect("paint", 1, colour=3), s0, reach) is None
    s2 = apply_effect(Effect("paint", 1, colour=1), s1, reach)
    assert s2[0][1] == (2, 1, 0, 0) and s2[1] == 1
    s3 = apply_effect(Effect("fill", 1), s2, reach)
    assert s3[0][1] == (2, 1, 1, 0) and apply_effect(Effect("fill", 1), s3, reach) is None
    assert apply_effect(Effect("lower", 1), s3, reach) is None
    s4 = apply_effect(Effect("lift", 1), s3, reach)
    assert s4[0][1] == (2, 1, 1, 1)
    # reach: from slot 1 the hand cannot work on slot 3 (not a neighbour), can on slot 4
    assert apply_effect(Effect("place", 3, shape=2), s4, reach) is None
    assert apply_effect(Effect("place", 3, shape=2), s4, None) is not None  # no reach limit
    # move carries every attribute to a neighbouring empty slot
    s5 = apply_effect(Effect("move", 1, dest=4), s4, reach)
    assert s5[0][1] == (0, 0, 0, 0) and s5[0][4] == (2, 1, 1, 1) and s5[1] == 4
    assert apply_effect(Effect("move", 4, dest=0), s5, reach) is None  # 0 is not next to 4
    # cover forgets the attributes; nothing else applies to a covered slot
    s6 = apply_effect(Effect("cover", 4), s5, reach)
    assert s6[0][4] == (COVERED, 0, 0, 0)
    for op in ("paint", "fill", "lift", "remove", "cover"):
        assert apply_effect(Effect(op, 4, colour=2), s6, reach) is None
    # remove empties the slot; glyph sets a glyph or toggles raised when it is already shown
    assert apply_effect(Effect("remove", 0), s1, reach)[0][0] == (0, 0, 0, 0)
    g = Effect("glyph", 2, shape=3, colour=4, fill=1)
    t1 = apply_effect(g, s0, None)
    assert t1[0][2] == (3, 4, 1, 0)
    assert apply_effect(g, t1, None)[0][2] == (3, 4, 1, 1)
    assert apply_effect(g, apply_effect(g, t1, None), None)[0][2] == (3, 4, 1, 0)
    assert s0[1] == REST


# ------------------------------------------------------------------------------- grammar


def test_every_grammar_expansion_applies_from_its_initial_state(demo_plan):
    world = _world(demo_plan)
    for task in demo_plan.world["tasks"]:
        nodes = [n for m in task["grammar"] for n in m["nodes"]]
        alternatives = []
        for n in nodes:
            acts = tuple(n["actions"])
            alt = {
                "step": [acts],
                "optional": [(), acts],
                "choice": [(a,) for a in acts],
                "unordered": list(itertools.permutations(acts)),
            }[n["type"]]
            alternatives.append(alt)
        start = state_from_json(task["initial_state"])
        count = 0
        for parts in itertools.product(*alternatives):
            seq = [a for p in parts for a in p]
            assert world.rollout(start, seq) is not None, (task["name"], seq)
            count += 1
        assert count == task["num_expansions"] >= 2


def test_grammar_shares_vocabulary_and_prefixes_and_branches(demo_plan):
    world = _world(demo_plan)
    tasks = demo_plan.world["tasks"]
    # shared vocabulary: some step (class id) belongs to several tasks
    owners = Counter(a for t in tasks for a in set(t["actions"]))
    assert max(owners.values()) >= 2
    assert len(owners) == world.num_actions
    # node kinds: alternatives, optional and reorderable steps all occur
    kinds = {n["type"] for t in tasks for m in t["grammar"] for n in m["nodes"]}
    assert {"step", "optional", "choice", "unordered"} <= kinds
    # common prefixes: tasks of a family share their first sub-procedures
    by_family: dict[int, list[dict]] = {}
    for t in tasks:
        by_family.setdefault(t["family"], []).append(t)
    shared = [f for f in by_family.values() if len(f) > 1]
    assert shared
    for fam in shared:
        k = fam[0]["shared_prefix_macros"]
        assert k >= 1 and all(t["grammar"][:k] == fam[0]["grammar"][:k] for t in fam)
        assert len({str(t["grammar"][k : k + 1]) for t in fam}) == len(fam)  # then they diverge
    # branching in the generated videos: a state followed by >= 2 different next steps
    nexts: dict = {}
    for vid in world.video_ids:
        states, acts = world.boundary_states(vid), world.video_actions(vid)
        for s, a in zip(states, acts, strict=False):
            nexts.setdefault(s, set()).add(a)
    assert max(len(v) for v in nexts.values()) >= 2
    # common prefixes in the videos: videos of different tasks start with the same two steps
    tasks_by_prefix: dict[tuple, set[str]] = {}
    for vid in world.video_ids:
        key = tuple(world.video_actions(vid)[:2])
        tasks_by_prefix.setdefault(key, set()).add(world.video_task(vid))
    assert max(len(t) for t in tasks_by_prefix.values()) >= 2


def test_grammar_generation_is_deterministic_and_seed_dependent():
    cat = build_catalog(6)
    params = DIFFICULTIES["medium"]
    a = generate_tasks(4, 5, cat, params, np.random.default_rng(7))
    b = generate_tasks(4, 5, cat, params, np.random.default_rng(7))
    c = generate_tasks(4, 5, cat, params, np.random.default_rng(8))
    assert [t.macros for t in a] == [t.macros for t in b]
    assert [t.macros for t in a] != [t.macros for t in c]
    assert all("," not in name for name in cat.names)


def test_action_ids_are_the_merged_first_appearance_ids(demo_plan):
    names: list[str] = []
    for t in demo_plan.tasks:
        for s in t.step_names:
            if s not in names:
                names.append(s)
    assert [a["name"] for a in demo_plan.world["actions"]] == names
    for t in demo_plan.tasks:
        assert t.step_actions == [names.index(s) for s in t.step_names]


def test_coin_layout_ids_are_task_specific():
    plan = plan_procedural(make_config(overrides={"out": "x", "preset": "test", "layout": "coin"}))
    ids = [a for t in plan.tasks for a in t.step_actions]
    assert ids == list(range(len(ids)))  # consecutive, one per (task, step)
    world = _world(plan)
    keys = [a["key"] for a in plan.world["actions"]]
    # the same step in two tasks: two ids, one effect
    dup = [k for k, n in Counter(keys).items() if n > 1]
    assert dup
    same = [i for i, k in enumerate(keys) if k == dup[0]]
    assert len({world.effects[i] for i in same}) == 1


# ------------------------------------------------------------------------------- difficulty


def _brute_force_plans(world: World, start, goal, horizon: int, actions) -> set:
    """Every sequence in actions^horizon, rolled out: an independent check of valid_plans."""
    out = set()
    for seq in itertools.product(sorted(actions), repeat=horizon):
        states = world.rollout(start, seq)
        if states is not None and states[-1] == goal:
            out.add(seq)
    return out


def test_start_and_goal_do_not_determine_the_steps_brute_force(test_plan):
    world = _world(test_plan)
    horizon = 3
    pairs = {}
    for vid in world.video_ids:
        st, acts = world.boundary_states(vid), world.video_actions(vid)
        for i in range(len(acts) - horizon + 1):
            pairs[(world.video_task(vid), st[i], st[i + horizon])] = tuple(acts[i : i + horizon])
    ambiguous = 0
    for (task, start, goal), truth in pairs.items():
        plans = _brute_force_plans(world, start, goal, horizon, world.task_actions(task))
        assert truth in plans
        assert plans == set(valid_plans(world, start, goal, horizon, world.task_actions(task)))
        ambiguous += len(plans) > 1
    report = difficulty_report(world, horizon)
    assert report["distinct_pairs"] == len(pairs)
    assert report["pairs_with_several_valid_sequences"] == ambiguous
    assert ambiguous >= len(pairs) // 2  # most (start, goal) pairs admit several step sequences


def test_default_preset_retrieval_stays_well_below_the_oracle(demo_plan):
    world = _world(demo_plan)
    for horizon in (3, 4):
        r = difficulty_report(world, horizon)
        assert r["test_pairs_seen_in_train"] == 0.0
        assert r["oracle_sr"] >= r["state_retrieval_sr"] + 15.0, r
        assert r["oracle_sr"] >= 50.0, r
