"""The order-visible world (``geoworld synth --order-marks K``): the board's dynamics, that
K = 0 is today's world unchanged, that the goal reveals more of the order as K grows (brute
force over every valid sequence), and what the renderer draws."""

from __future__ import annotations

import numpy as np
import pytest

from geoworld_cli.world.difficulty import state_episodes, valid_plans
from geoworld_cli.world.presets import make_config
from geoworld_cli.world.procedural import plan_procedural
from geoworld_cli.world.world import (
    NO_MARK,
    OPS,
    Effect,
    World,
    apply_effect,
    initial_state,
    state_from_json,
    state_to_json,
)
from geoworld_cli.world.writer import states_document


def test_marks_shift_and_record_op_and_slot_hand_computed():
    s0 = initial_state([(0, 0, 0, 0), (2, 3, 0, 0), (0, 0, 0, 0)], marks=2)
    assert s0[2] == (NO_MARK, NO_MARK)
    s1 = apply_effect(Effect("place", 0, shape=1), s0)
    assert s1[2] == (NO_MARK, (OPS.index("place"), 0))
    s2 = apply_effect(Effect("paint", 1, colour=1), s1)
    assert s2[2] == ((OPS.index("place"), 0), (OPS.index("paint"), 1))
    s3 = apply_effect(Effect("move", 1, dest=2), s2)  # a move marks its source slot
    assert s3[2] == ((OPS.index("paint"), 1), (OPS.index("move"), 1))
    # the two orders of two commuting steps: same slots, different boards
    a = apply_effect(Effect("paint", 1, colour=4), apply_effect(Effect("place", 0, shape=2), s0))
    b = apply_effect(Effect("place", 0, shape=2), apply_effect(Effect("paint", 1, colour=4), s0))
    assert a[0] == b[0] and a[2] != b[2]
    # marks never change applicability
    assert apply_effect(Effect("place", 1, shape=1), s0) is None
    # JSON round trip, and no "marks" key without a board
    assert state_from_json(state_to_json(s3)) == s3
    plain = initial_state([(0, 0, 0, 0)])
    assert "marks" not in state_to_json(plain) and state_from_json(state_to_json(plain)) == plain


def test_zero_marks_is_todays_world_byte_for_byte(tmp_path):
    base = plan_procedural(make_config({"preset": "test", "out": str(tmp_path / "a")}))
    zero = plan_procedural(
        make_config({"preset": "test", "out": str(tmp_path / "a"), "order_marks": 0})
    )
    assert states_document(base) == states_document(zero)
    assert base.world == zero.world
    assert "order_marks" not in base.world["generator"]["config"]
    assert all(
        "marks" not in s for v in states_document(base)["videos"].values() for s in v["states"]
    )


def _ambiguity(marks: int, horizon: int) -> float:
    cfg = make_config({"preset": "test", "out": "unused", "order_marks": marks})
    plan = plan_procedural(cfg)
    world = World(plan.world, states_document(plan)["videos"], cfg.out)
    eps = state_episodes(world, horizon)
    counts = []
    memo: dict = {}
    for e in eps:
        key = (e.task_id, e.start, e.goal)
        if key not in memo:
            pool = sorted(world.task_actions(e.task_id))
            memo[key] = valid_plans(world, e.start, e.goal, horizon, pool)
        assert e.actions in memo[key]  # the true sequence is always valid
        counts.append(len(memo[key]))
    return float(np.mean([1.0 / n for n in counts]))


def test_more_marks_reveal_more_of_the_order():
    """E[1/n] (the success rate of a planner that knows the true dynamics and picks uniformly
    among the sequences reaching the goal) grows with K and reaches 1 when the board holds
    every step of the episode and each (op, slot) and state change names one action."""
    h = 3
    e0, e1, e3 = (_ambiguity(k, h) for k in (0, 1, 3))
    assert e0 < e1 <= e3
    assert e3 > 0.95


def test_render_draws_the_board_only_in_its_band():
    from geoworld_cli.world.pipeline import render_frames

    cfg0 = make_config({"preset": "test", "out": "unused", "difficulty": "easy"})
    cfg4 = make_config({"preset": "test", "out": "unused", "difficulty": "easy", "order_marks": 4})
    job0, job4 = plan_procedural(cfg0).jobs[0], plan_procedural(cfg4).jobs[0]
    f0, f4 = render_frames(job0), render_frames(job4)
    assert f0.shape == f4.shape
    band = int(np.ceil(0.14 * cfg0.size))  # the slots start below the board
    assert np.array_equal(f0[:, band:], f4[:, band:])
    assert not np.array_equal(f0[-1, :band], f4[-1, :band])
    # the last frame's board: the last step's op colour in its rightmost cell's upper half
    from geoworld_cli.world import draw

    op, slot = job4.timeline.spans[-1].post[2][-1]
    width = (draw.BOARD_RIGHT - draw.BOARD_LEFT) / 4
    x = int((draw.BOARD_LEFT + 3.5 * width) * cfg4.size)
    height = draw.BOARD_BOTTOM - draw.BOARD_TOP
    for frac, want in ((0.25, draw.MARK_OP_COLOURS[op]), (0.75, draw.MARK_SLOT_COLOURS[slot])):
        got = f4[-1, int((draw.BOARD_TOP + frac * height) * cfg4.size), x] / 255.0
        # the frame's lighting scales every colour by one factor (easy: within a few %)
        assert np.allclose(got, want * got.max() / want.max(), atol=0.03)


@pytest.mark.parametrize("bad", [-1, 13, 2.5])
def test_order_marks_out_of_range_is_a_config_error(bad):
    from geoworld_cli.errors import ConfigError

    with pytest.raises(ConfigError, match="order_marks"):
        make_config({"preset": "test", "out": "unused", "order_marks": bad})
