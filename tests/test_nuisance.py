"""``geoworld synth --nuisance LEVEL``: level 0 is the rendering of releases before byte for
byte, frames are a function of (seed, video), each component changes frames, the state stays
visible, the level is hashed only where it is not neutral, bad values exit 2."""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import pytest
from typer.testing import CliRunner

from geoworld_cli.errors import ConfigError
from geoworld_cli.world.nuisance import COMPONENTS
from geoworld_cli.world.pipeline import content_hash, render_frames
from geoworld_cli.world.presets import (
    STAND_IN_NUISANCE,
    STAND_IN_ORDER_MARKS,
    content_values,
    make_config,
)
from geoworld_cli.world.procedural import plan_procedural
from geoworld_cli.world.timeline import Timeline
from geoworld_cli.world.world import EMPTY_SLOT, initial_state

#: sha256 (first 16 hex digits) of the frames of the first two videos of the ``test`` preset per
#: difficulty, of the first video with 4 order marks, and of two CrossTask stand-in videos
#: (max_videos 2, time scale 0.5, 2 fps, 32 px, steps of 1-2 s), computed on main at 7daa890,
#: before the nuisance existed.
MAIN_FRAMES = {
    "easy": ["b987fa38644181fc", "baf89ddc51ce7d84"],
    "medium": ["43c87540c20652f7", "d62f49b1193c3f45"],
    "hard": ["e5561d12570b5986", "7a0ae992d47f542a"],
    "marks4": ["3fe2d9b0d0202937"],
    "standin": ["18765fbddb4deff5", "9f2236d1d18435e9"],
}
#: content_hash of the test preset, and of the test preset with hard difficulty and 4 order
#: marks, on main at 7daa890.
MAIN_HASHES = {"test": "afaf5d8d33cf3f01", "test-hard-marks4": "a5ece80e3b89d71b"}
STAND_IN = {"time_scale": 0.5, "fps": 2, "size": 32, "step_seconds": [1, 2], "max_videos": 2}


def _digest(frames: np.ndarray) -> str:
    return hashlib.sha256(frames.tobytes()).hexdigest()[:16]


def _jobs(**kw):
    return plan_procedural(make_config({"preset": "test", "out": "unused", **kw})).jobs


def _stand_in_jobs(shared_data, **kw):
    from geoworld_cli.world.stand_in import plan_stand_in

    src = shared_data / "crosstask"
    cfg = make_config({"out": "unused", "from_annotations": src, **STAND_IN, **kw})
    return cfg, plan_stand_in(cfg).jobs


@pytest.mark.parametrize("difficulty", ["easy", "medium", "hard"])
def test_level_zero_renders_the_frames_of_main(difficulty):
    jobs = _jobs(difficulty=difficulty)
    assert [_digest(render_frames(j)) for j in jobs[:2]] == MAIN_FRAMES[difficulty]
    assert [_digest(render_frames(j, 0.0)) for j in jobs[:2]] == MAIN_FRAMES[difficulty]
    # every component off at a positive level draws nothing either: the components are the
    # only changes
    assert [_digest(render_frames(j, 1.0, ())) for j in jobs[:2]] == MAIN_FRAMES[difficulty]
    marks = _jobs(order_marks=4)[0]
    assert _digest(render_frames(marks, 0.0)) == MAIN_FRAMES["marks4"][0]


def test_level_zero_stand_in_renders_the_frames_of_main(shared_data):
    cfg, jobs = _stand_in_jobs(shared_data, nuisance=0, order_marks=0)
    assert cfg.nuisance_level == 0.0 and cfg.order_mark_count == 0
    assert [_digest(render_frames(j, cfg.nuisance_level)) for j in jobs] == MAIN_FRAMES["standin"]
    default, _ = _stand_in_jobs(shared_data)
    assert default.nuisance_level == STAND_IN_NUISANCE > 0
    assert content_values(default)["nuisance"] == STAND_IN_NUISANCE


def test_stand_ins_default_to_the_order_board_and_zero_restores_the_old_world(shared_data):
    """A stand-in without --order-marks renders the calibrated board of STAND_IN_ORDER_MARKS
    marks (recorded in its hash and world.json); --order-marks 0 is the stand-in of releases
    before (no board, no key); the procedural world's default stays 0; rendering is a function
    of the seed."""
    from geoworld_cli.world.stand_in import plan_stand_in

    default, jobs = _stand_in_jobs(shared_data, nuisance=0)
    zero, zero_jobs = _stand_in_jobs(shared_data, nuisance=0, order_marks=0)
    assert default.order_mark_count == STAND_IN_ORDER_MARKS > 0
    assert content_values(default)["order_marks"] == STAND_IN_ORDER_MARKS
    assert "order_marks" not in content_values(zero)
    explicit, _ = _stand_in_jobs(shared_data, nuisance=0, order_marks=STAND_IN_ORDER_MARKS)
    assert content_hash(explicit) == content_hash(default) != content_hash(zero)
    # every initial state carries an empty board of K marks; without it, none
    assert all(len(j.timeline.initial[2]) == STAND_IN_ORDER_MARKS for j in jobs)
    assert all(len(j.timeline.initial[2]) == 0 for j in zero_jobs)
    world = plan_stand_in(default).world
    assert all(len(t["initial_state"]["marks"]) == STAND_IN_ORDER_MARKS for t in world["tasks"])
    # the board is drawn: same timeline slots, different pixels; the same seed, the same bytes
    a = render_frames(jobs[0], default.nuisance_level)
    assert np.array_equal(a, render_frames(jobs[0], default.nuisance_level))
    assert not np.array_equal(a, render_frames(zero_jobs[0], 0.0))
    assert make_config({"preset": "test", "out": "x"}).order_mark_count == 0


def test_the_neutral_level_is_not_hashed():
    assert content_hash(make_config({"preset": "test", "out": "x"})) == MAIN_HASHES["test"]
    hard = {"preset": "test", "out": "x", "difficulty": "hard", "order_marks": 4}
    assert content_hash(make_config({**hard, "nuisance": 0})) == MAIN_HASHES["test-hard-marks4"]
    assert "nuisance" not in content_values(make_config({"preset": "test", "out": "x"}))
    on = make_config({"preset": "test", "out": "x", "nuisance": 0.25})
    assert content_values(on)["nuisance"] == 0.25
    assert content_hash(on) != MAIN_HASHES["test"]


def test_frames_are_a_function_of_seed_and_video():
    a, b = _jobs()[:2]
    fa = render_frames(a, 0.8)
    assert np.array_equal(fa, render_frames(a, 0.8))  # same seed, same bytes
    assert not np.array_equal(fa, render_frames(a, 0.0))
    # the same timeline under another video's seed: other nuisance
    moved = dataclasses.replace(b, timeline=a.timeline)
    fb = render_frames(moved, 0.8)
    assert fb.shape == fa.shape and np.abs(fa.astype(int) - fb.astype(int)).mean() > 5


def test_the_nuisance_grows_with_the_level():
    """Mean absolute difference from the clean frames rises with the level (per video)."""
    for job in _jobs()[:3]:
        clean = render_frames(job, 0.0).astype(np.int64)
        gaps = [
            np.abs(render_frames(job, lv).astype(np.int64) - clean).mean() for lv in (0.1, 0.4, 1)
        ]
        assert 0 < gaps[0] < gaps[1] < gaps[2]


@pytest.mark.parametrize("component", COMPONENTS)
def test_each_component_changes_frames(component):
    job = _jobs()[0]
    clean = render_frames(job, 0.0).astype(np.int64)
    alone = render_frames(job, 1.0, (component,)).astype(np.int64)
    diff = np.abs(alone - clean)
    assert diff.mean() > 0.3, component
    if component in ("occlusion", "distractors"):  # local objects: some frames, some pixels
        assert (diff.max(axis=-1) > 40).mean() < 0.5
    else:  # per-video appearance: most frames change
        assert np.mean([d.max() > 10 for d in diff]) > 0.9


def _static(job, state, n=24):
    return dataclasses.replace(job, timeline=Timeline(n, state, ()))


def test_the_state_stays_visible_at_full_nuisance():
    """Two states that differ in one slot, rendered under the same video's nuisance: the
    pixels that differ clearly (> 60 of 255 in a channel) stay about as many as without
    nuisance: in every video on at least half of the frames more than a fifth of the clean
    count, and over the videos the median count is at least half of the clean one."""
    a = initial_state([(1, 1, 1, 0), EMPTY_SLOT, (2, 3, 0, 0), EMPTY_SLOT])
    b = initial_state([(1, 1, 1, 0), (3, 4, 1, 0), (2, 3, 0, 0), EMPTY_SLOT])

    def changed(job, level):
        fa = render_frames(_static(job, a), level).astype(np.int64)
        fb = render_frames(_static(job, b), level).astype(np.int64)
        return (np.abs(fa - fb).max(axis=-1) > 60).sum(axis=(1, 2))  # per frame

    jobs = _jobs()[:6]
    clean = np.median(np.concatenate([changed(j, 0.0) for j in jobs]))
    assert clean > 40  # the glyph covers that many pixels at 56 px
    medians = []
    for job in jobs:
        counts = changed(job, 1.0)
        assert np.mean(counts > 0.2 * clean) >= 0.5
        medians.append(np.median(counts))
    assert np.median(medians) >= 0.5 * clean


@pytest.mark.parametrize("bad", [-0.1, 1.5, True, "x"])
def test_bad_levels_are_refused(bad):
    with pytest.raises(ConfigError, match="nuisance"):
        make_config({"preset": "test", "out": "x", "nuisance": bad})


def test_cli_refuses_a_bad_level_with_exit_2(tmp_path):
    from geoworld_cli.cli.app import app

    runner = CliRunner()
    for value in ("1.5", "-1", "much"):
        res = runner.invoke(app, ["synth", "--out", str(tmp_path / "d"), "--nuisance", value])
        assert res.exit_code == 2, res.output
        assert "nuisance" in res.output and "Traceback" not in res.output
    assert not (tmp_path / "d").exists()
    res = runner.invoke(app, ["synth", "--help"])
    assert "--nuisance" in res.output
