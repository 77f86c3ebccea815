"""``geoworld synth``: real video files, the real CrossTask / COIN layouts, readers, resume, CLI,
stand-in videos for the real annotations."""

from __future__ import annotations

import csv
import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from geoworld_cli.errors import ConfigError
from geoworld_cli.world.pipeline import run_synth
from geoworld_cli.world.presets import make_config
from geoworld_cli.world.procedural import plan_procedural
from geoworld_cli.world.scene import BASE_PALETTE, make_geometry
from geoworld_cli.world.stand_in import assign_glyphs
from geoworld_cli.world.world import COVERED, World, is_shape
from geoworld_cli.world.writer import ceil_time

SMALL = {"preset": "test", "tasks": 2, "videos_per_task": 3}


def _synth(out: Path, **kw):
    return run_synth(make_config(overrides={"out": out, **kw}))


def _decord_frames(path: Path) -> tuple[np.ndarray, float]:
    import decord

    vr = decord.VideoReader(str(path))
    return vr.get_batch(list(range(len(vr)))).asnumpy(), vr.get_avg_fps()


def _pyav_frames(path: Path) -> np.ndarray:
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


def _meta_files(root: Path) -> dict[str, bytes]:
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.suffix != ".mp4"
    }


@pytest.fixture(scope="module")
def crosstask_ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "crosstask"
    return out, _synth(out, preset="test")


@pytest.fixture(scope="module")
def coin_ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "coin"
    return out, _synth(out, preset="test", layout="coin")


def _world_fingerprint(root: Path) -> str:
    """sha256 (16 hex) of what defines a generated world: annotations, splits, states, the true
    world (without ``generator``: package version and config) and the video ids they name.
    Left out: the MP4 bytes (encoder build), README.md (prose) and synth.json (run manifest)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if not p.is_file() or p.suffix == ".mp4" or rel in ("README.md", "synth.json"):
            continue
        data = p.read_bytes()
        if rel == "world.json":
            doc = json.loads(data)
            doc.pop("generator")
            data = json.dumps(doc, sort_keys=True).encode()
        h.update(rel.encode() + b"\0" + data + b"\0")
    return h.hexdigest()[:16]


# Computed before the generator moved from geoworld_cli/data/synthetic/ to geoworld_cli/world/
# and its long modules were split (issue 11): moving code must not change a generated world.
PINNED_WORLDS = {"crosstask": "9840999ba9fb56c0", "coin": "2b3824f2611e8f30"}


@pytest.mark.parametrize("layout", ["crosstask", "coin"])
def test_the_test_preset_world_is_pinned(layout, crosstask_ds, coin_ds):
    out, _ = crosstask_ds if layout == "crosstask" else coin_ds
    assert _world_fingerprint(out) == PINNED_WORLDS[layout]


# ------------------------------------------------------------------------------- videos


def test_same_seed_same_bytes_and_frames_other_seed_differs(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    _synth(a, **SMALL)
    _synth(b, **SMALL, workers=2)  # a process pool gives the same dataset
    _synth(c, **SMALL, seed=1)
    assert _meta_files(a) == _meta_files(b)
    for va in sorted((a / "videos").glob("*.mp4")):
        vb = b / "videos" / va.name
        assert va.read_bytes() == vb.read_bytes()
    first = sorted((a / "videos").glob("*.mp4"))[0]
    assert np.array_equal(_decord_frames(first)[0], _decord_frames(b / "videos" / first.name)[0])
    ann = {k: v for k, v in _meta_files(a).items() if k.startswith("annotations/")}
    ann_c = {k: v for k, v in _meta_files(c).items() if k.startswith("annotations/")}
    assert ann.keys() == ann_c.keys() and ann != ann_c


def test_decord_and_pyav_open_videos_with_the_requested_size_fps_and_length(crosstask_ds):
    out, result = crosstask_ds
    cfg = make_config(overrides={"out": out, "preset": "test"})
    plan = plan_procedural(cfg)
    total = 0
    for job in plan.jobs[:4]:
        frames, fps = _decord_frames(job.path)
        assert frames.shape == (job.timeline.n_frames, cfg.size, cfg.size, 3)
        assert fps == pytest.approx(cfg.fps)
        pyav = _pyav_frames(job.path)
        assert np.array_equal(pyav, frames)  # both decoders see the same frames
    for job in plan.jobs:
        total += job.timeline.n_frames
    assert total == result.frames
    assert result.videos == len(list((out / "videos").glob("*.mp4"))) == 24


def test_boundary_frames_show_the_recorded_states(tmp_path):
    """Independent of the renderer's code path: at every step boundary the colour decoded at the
    centre of every solid object is its recorded colour, and a covered slot shows the lid
    (easy: no camera shake, distractors or occluder)."""
    out = tmp_path / "easy"
    _synth(
        out, preset="test", tasks=3, videos_per_task=4, steps_per_task=6, difficulty="easy", size=64
    )
    world = World.load(out)
    geo = make_geometry(world.num_slots, 64, 0.0)
    lid = np.array([0.50, 0.33, 0.18])
    candidates = np.concatenate([BASE_PALETTE, lid[None]])  # index 7 = the lid
    checked = 0
    for vid in world.video_ids:
        frames, fps = _decord_frames(out / "videos" / f"{vid}.mp4")
        ann = (out / "annotations" / f"{world.video_task(vid)}_{vid}.csv").read_text()
        rows = [list(map(float, r.split(","))) for r in ann.split()]
        states = world.boundary_states(vid)
        frame_of = [int(math.floor(rows[0][1] * fps + 1e-6))]  # the frame at the first start
        frame_of += [int(math.floor((r[2] - 0.5 / fps) * fps + 1e-6)) for r in rows]  # at end
        for f, state in zip(frame_of, states, strict=True):
            for i, (kind, colour, fill, raised) in enumerate(state[0]):
                if is_shape(kind) and fill == 1:
                    expected = colour
                elif kind == COVERED:
                    expected = len(BASE_PALETTE)
                else:
                    continue
                cx, cy = geo.centres[i]
                cy -= raised * geo.lift
                px = frames[f, int(cy) - 1 : int(cy) + 1, int(cx) - 1 : int(cx) + 1].reshape(-1, 3)
                rgb = px.mean(0) / 255.0
                assert int(np.argmin(((candidates - rgb) ** 2).sum(1))) == expected, (vid, f, i)
                checked += 1
    assert checked >= 20


def test_start_times_map_back_to_their_frames():
    for fps in (6, 7, 8, 10, 12, 25, 30):
        for frame in range(0, 400):
            t = float(f"{ceil_time(frame / fps):.3f}")
            assert math.floor(t * fps + 1e-6) == frame


# ------------------------------------------------------------------------------- layouts


def test_crosstask_layout_files_parse_as_the_real_format(crosstask_ds, shared_data_optional):
    out, _ = crosstask_ds
    lines = (out / "tasks_primary.txt").read_text().split("\n")
    tasks: dict[str, list[str]] = {}
    i = 0
    while i < len(lines) and lines[i]:
        tid, name, url, n, steps = lines[i : i + 5]
        assert tid.isdigit() and name and url and lines[i + 5] == ""
        names = steps.split(",")
        assert len(names) == int(n) and all(s and s.strip() == s for s in names)
        tasks[tid] = names
        i += 6
    assert len(tasks) == 3
    with open(out / "videos.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert all(len(r) == 3 and r[0] in tasks for r in rows)
    train = json.loads((out / "splits/pdpp_train_list.json").read_text())
    test = json.loads((out / "splits/pdpp_test_list.json").read_text())
    assert {e["vid"] for e in train}.isdisjoint(e["vid"] for e in test)
    assert len(train) + len(test) == len(rows)
    for entry in train + test:
        assert set(entry) == {"vid", "task", "length"}
        ann = (out / "annotations" / f"{entry['task']}_{entry['vid']}.csv").read_text().split()
        assert len(ann) == entry["length"]
        for line in ann:
            step, start, end = line.split(",")
            assert 1 <= int(step) <= len(tasks[entry["task"]]) and 0 <= float(start) < float(end)
    index = json.loads((out / "splits/pdpp_action_index.json").read_text())
    merged: dict[str, int] = {}
    for tid, names in tasks.items():
        for k, name in enumerate(names, start=1):
            merged.setdefault(name, len(merged))
            assert index[f"{tid}_{k}"] == merged[name]
    if shared_data_optional is not None:  # same key format as PDPP's real index
        real = json.loads(
            (shared_data_optional / "crosstask/splits/pdpp_action_index.json").read_text()
        )
        assert all(k.count("_") == 1 for k in list(real) + list(index))


def test_coin_layout_files_parse_as_the_real_format(coin_ds, shared_data_optional):
    out, _ = coin_ds
    db = json.loads((out / "COIN.json").read_text())["database"]
    with open(out / "target_action_mapping.csv", newline="") as f:
        actions = list(csv.DictReader(f))
    ids = [int(r["Action Id"]) for r in actions]
    assert ids == list(range(1, len(ids) + 1))
    label_of = {int(r["Action Id"]): (int(r["Target Id"]), r["Action Label"]) for r in actions}
    for e in db.values():
        assert set(e) == {
            "recipe_type",
            "class",
            "subset",
            "start",
            "end",
            "duration",
            "video_url",
            "annotation",
        }
        assert e["subset"] in ("training", "testing") and isinstance(e["recipe_type"], int)
        for a in e["annotation"]:
            assert isinstance(a["id"], str) and label_of[int(a["id"])] == (
                e["recipe_type"],
                a["label"],
            )
            assert 0 <= a["segment"][0] < a["segment"][1] <= e["duration"]
    for name, subset in (("pdpp_train_70.json", "training"), ("pdpp_test_30.json", "testing")):
        for entry in json.loads((out / name).read_text()):
            ((vid, body),) = entry.items()
            assert body == db[vid] and body["subset"] == subset
    with open(out / "domain_target_mapping.csv", newline="") as f:
        header = next(csv.reader(f))
    if shared_data_optional is not None:  # the real column headers
        coin = shared_data_optional / "coin"
        for name in ("target_action_mapping.csv", "domain_target_mapping.csv"):
            real = (coin / name).read_text().splitlines()[0]
            ours = (out / name).read_text().splitlines()[0]
            assert real == ours
    assert header == ["Domains", "Targets"]


@pytest.mark.parametrize("layout", ["crosstask", "coin"])
def test_readers_load_both_layouts_and_agree_with_the_world(layout, crosstask_ds, coin_ds):
    from geoworld_cli.data.loader import load_dataset
    from geoworld_cli.data.splits import apply_split

    out, result = crosstask_ds if layout == "crosstask" else coin_ds
    ds = load_dataset("synthetic", out)
    world = World.load(out)
    assert ds.vocabulary == world.action_names and world.num_actions == result.actions
    assert set(ds.videos) == set(world.video_ids)
    for vid, video in ds.videos.items():
        actions = [s.action for s in video.segments]
        assert actions == world.video_actions(vid)
        states = world.boundary_states(vid)
        assert world.rollout(states[0], actions) == states  # step reproduces every boundary
        assert video.path is not None and video.path.is_file()
        assert set(actions) <= world.task_actions(video.task_id)
    split = apply_split(ds, "pdpp")
    labels = [v.split for v in split.videos.values()]
    assert labels.count("train") == result.train_videos and labels.count("test") == 6


# ------------------------------------------------------------------------------- resume


def test_rerun_skips_and_resumes_other_config_needs_force(tmp_path):
    out = tmp_path / "ds"
    first = _synth(out, **SMALL)
    assert first.rendered == 6
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    again = _synth(out, **SMALL)
    assert again.rendered == 0 and again.files_written == 0
    assert mtimes == {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    victim = sorted((out / "videos").glob("*.mp4"))[1]
    data = victim.read_bytes()
    victim.unlink()
    resumed = _synth(out, **SMALL)
    assert resumed.rendered == 1 and victim.read_bytes() == data
    with pytest.raises(ConfigError, match="another configuration"):
        _synth(out, **SMALL, seed=5)
    forced = run_synth(make_config(overrides={"out": out, **SMALL, "seed": 5}), force=True)
    assert forced.rendered == 6
    other = tmp_path / "notours"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(ConfigError, match="synth.json"):
        _synth(other, **SMALL)


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="size"):
        make_config(overrides={"out": "x", "size": 47})
    with pytest.raises(ConfigError, match="layout"):
        make_config(overrides={"out": "x", "layout": "kinetics"})
    with pytest.raises(ConfigError, match="preset"):
        make_config(overrides={"out": "x", "preset": "huge"})
    with pytest.raises(ConfigError, match="unknown key 'colour'"):
        make_config({"colour": 1}, {"out": "x"})
    with pytest.raises(ConfigError, match="--out"):
        make_config()


# ------------------------------------------------------------------------------- CLI


def _app() -> typer.Typer:
    from geoworld_cli.cli.app import app

    return app


def test_cli_json_summary_and_user_errors(tmp_path):
    runner = CliRunner()
    out = tmp_path / "cli"
    args = [
        "synth",
        "--out",
        str(out),
        "--preset",
        "test",
        "--tasks",
        "2",
        "--videos-per-task",
        "2",
        "--layout",
        "coin",
        "--json",
    ]
    res = runner.invoke(_app(), args)
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["videos"] == 4 and doc["layout"] == "coin" and doc["rendered"] == 4
    assert doc["bytes"] > doc["video_bytes"] > 0 and doc["videos_per_s"] > 0
    res = runner.invoke(_app(), ["synth", "--out", str(out), "--preset", "test"])
    assert res.exit_code == 2 and "another configuration" in res.output
    res = runner.invoke(_app(), ["synth", "--out", str(tmp_path / "x"), "--size", "31"])
    assert res.exit_code == 2 and "size" in res.output and "Traceback" not in res.output
    res = runner.invoke(_app(), ["synth", "--help"])
    assert res.exit_code == 0 and "--from-annotations" in res.output


def test_cli_reads_the_synth_table_of_a_recipe(tmp_path):
    runner = CliRunner()
    recipe = tmp_path / "r.toml"
    recipe.write_text('[synth]\npreset = "test"\ntasks = 1\nvideos_per_task = 2\nfps = 5\n')
    out = tmp_path / "ds"
    res = runner.invoke(_app(), ["synth", "--config", str(recipe), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["tasks"] == 1 and doc["videos"] == 2
    assert json.loads((out / "synth.json").read_text())["config"]["fps"] == 5
    recipe.write_text("[synth]\ncolour = 3\n")
    res = runner.invoke(_app(), ["synth", "--config", str(recipe), "--out", str(out)])
    assert res.exit_code == 2 and "unknown key 'colour'" in res.output


# ------------------------------------------------------------------------------- stand-in


@pytest.fixture(scope="session")
def shared_data_optional():
    """``../shared/data`` when present (extra checks against the real files), else None."""
    root = Path(__file__).resolve().parents[2] / "shared" / "data"
    return root if (root / "crosstask").is_dir() and (root / "coin").is_dir() else None


def test_stand_in_crosstask_keeps_real_structure(tmp_path, shared_data):
    from geoworld_cli.data.loader import load_dataset

    out = tmp_path / "st"
    res = _synth(
        out,
        preset="test",
        from_annotations=shared_data / "crosstask",
        layout="crosstask",
        max_videos=36,
        time_scale=0.05,
        size=32,
        fps=4,
    )
    assert res.videos == 36 and res.actions == 105 and res.test_videos >= 10
    real = load_dataset("crosstask", shared_data / "crosstask")
    ds = load_dataset("synthetic", out)
    world = World.load(out)
    assert ds.vocabulary == real.vocabulary and len(ds.videos) == 36
    assert len({v.task_id for v in ds.videos.values()}) == 18
    for vid, v in ds.videos.items():
        r = real.videos[vid]
        assert [(s.step, s.action) for s in v.segments] == [(s.step, s.action) for s in r.segments]
        for s, t in zip(v.segments, r.segments, strict=True):
            assert s.start == pytest.approx(t.start * 0.05, abs=1e-3)
            assert s.end == pytest.approx(t.end * 0.05, abs=1e-3)
        assert world.rollout(world.boundary_states(vid)[0], [s.action for s in v.segments]) == (
            world.boundary_states(vid)
        )
        assert v.path is not None
    train = json.loads((out / "splits/pdpp_train_list.json").read_text())
    real_train = json.loads((shared_data / "crosstask/splits/pdpp_train_list.json").read_text())
    assert train == [e for e in real_train if e["vid"] in ds.videos]
    frames, fps = _decord_frames(next(iter(ds.videos.values())).path)
    assert frames.shape[1:] == (32, 32, 3) and fps == pytest.approx(4)


def test_stand_in_coin_keeps_real_structure(tmp_path, shared_data):
    from geoworld_cli.data.loader import load_dataset

    src = shared_data / "coin" / "COIN_partial.json"
    out = tmp_path / "st"
    res = _synth(
        out, preset="test", from_annotations=src, layout="coin", max_videos=8, size=32, fps=4
    )
    real = load_dataset("coin", src)
    ds = load_dataset("synthetic", out)
    assert res.videos == 8 and len(ds.vocabulary) == 778 and ds.vocabulary == real.vocabulary
    for vid, v in ds.videos.items():
        r = real.videos[vid]
        assert v.task_id == r.task_id and v.split == r.split
        assert [(s.step, s.action) for s in v.segments] == [(s.step, s.action) for s in r.segments]
        assert v.duration == pytest.approx(r.duration * 0.1, abs=1e-3)
    with pytest.raises(Exception, match="not a CrossTask annotation folder"):
        _synth(tmp_path / "bad", preset="test", from_annotations=src, layout="crosstask")


def test_glyphs_are_distinct_within_every_task():
    tasks = {"a": [0, 1, 2, 3], "b": [2, 3, 4, 5, 6], "c": list(range(7, 295))}  # 288 classes
    effects = assign_glyphs(300, tasks, n_slots=6, seed=0)
    for actions in tasks.values():
        glyphs = {
            (effects[a].slot, effects[a].shape, effects[a].colour, effects[a].fill) for a in actions
        }
        assert len(glyphs) == len(actions)
    with pytest.raises(ConfigError, match="slots"):
        assign_glyphs(100, {"c": list(range(97))}, n_slots=2, seed=0)  # 2 slots: 96 glyphs
