"""Splits and episode construction: hand-computed conventions, real PDPP counts, tables."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from geoworld_cli.data.episodes import (
    EPISODE_COLUMNS,
    build_episodes,
    dataset_summary,
    episodes_from_table,
    episodes_to_table,
    observation_windows,
    read_episodes,
    task_index,
    write_episodes,
)
from geoworld_cli.data.loader import load_dataset
from geoworld_cli.data.splits import apply_split
from geoworld_cli.data.table import load_dataset_table, save_dataset_table
from geoworld_cli.data.types import ProcedureDataset, Segment, Task, Video
from geoworld_cli.errors import ConfigError, DataError


def toy(vocabulary_name: str = "merged", split: str | None = "test") -> ProcedureDataset:
    """Video a: 3 steps; b: 1 step; c: 4 steps (times chosen to exercise each rounding)."""
    seg = Segment
    videos = {
        "a": Video("a", "t1", [seg(1, 0, 0.4, 2.5), seg(2, 1, 2.5, 3.5), seg(3, 2, 4.5, 6.2)]),
        "b": Video("b", "t1", [seg(2, 1, 1.7, 2.2)]),
        "c": Video(
            "c",
            "t2",
            [seg(1, 3, 0.5, 1.5), seg(1, 3, 2.0, 3.0), seg(2, 4, 3.0, 9.6), seg(1, 3, 10.0, 11.0)],
        ),
    }
    for v in videos.values():
        v.split = split
    tasks = {"t1": Task("t1", "one", ["x", "y", "z"]), "t2": Task("t2", "two", ["u", "w"])}
    return ProcedureDataset(
        "crosstask", Path("/nowhere"), tasks, list("xyzuw"), vocabulary_name, videos
    )


def windows(eps):
    return [(e.video_id, e.segment_indices, e.starts, e.ends) for e in eps]


def test_pdpp_rounding_padding_and_windows():
    eps = build_episodes(toy(), 2, "pdpp")
    assert windows(eps) == [
        ("a", (0, 1), (0.0, 2.0), (3.0, 4.0)),
        ("a", (1, 2), (2.0, 4.0), (4.0, 7.0)),
        ("b", (0, 0), (1.0, 1.0), (3.0, 3.0)),  # one step, padded with a copy of step 1
        ("c", (0, 1), (0.0, 2.0), (2.0, 3.0)),
        ("c", (1, 2), (2.0, 3.0), (3.0, 10.0)),
        ("c", (2, 3), (3.0, 10.0), (10.0, 11.0)),
    ]
    padded = build_episodes(toy(), 5, "pdpp")
    assert [e.segment_indices for e in padded] == [
        (0, 0, 0, 1, 2),
        (0, 0, 0, 0, 0),
        (0, 0, 1, 2, 3),
    ]
    assert padded[0].actions == (0, 0, 0, 1, 2) and padded[0].step_numbers == (1, 1, 1, 2, 3)
    assert [e.episode_id for e in eps[:2]] == ["a/T2/0", "a/T2/1"]
    assert all(e.split == "test" and e.horizon == 2 for e in eps)


def test_other_conventions_by_hand():
    p3iv = build_episodes(toy(), 3, "p3iv")  # floor/floor, drop n <= T (a has exactly 3)
    assert windows(p3iv) == [
        ("c", (0, 1, 2), (0.0, 2.0, 3.0), (1.0, 3.0, 9.0)),
        ("c", (1, 2, 3), (2.0, 3.0, 10.0), (3.0, 9.0, 11.0)),
    ]
    schema = build_episodes(toy(), 3, "schema")  # round half to even: 2.5 -> 2, 3.5 -> 4
    assert windows(schema)[0] == ("a", (0, 1, 2), (0.0, 2.0, 4.0), (2.0, 4.0, 6.0))
    assert [e.video_id for e in schema] == ["a", "c", "c"]
    plain = build_episodes(toy(), 3, "plain")
    assert windows(plain)[0] == ("a", (0, 1, 2), (0.4, 2.5, 4.5), (2.5, 3.5, 6.2))
    assert len(plain) == 3 and build_episodes(toy(), 5, "plain") == []


def test_lengths_drop_and_clip_rules():
    ds = toy()
    # CrossTask layout: drop a video whose floor(start) >= L, clip ends >= L to L - 1
    eps = build_episodes(ds, 2, "pdpp", lengths={"a": 6.9, "b": 2.0, "c": 10.0})
    assert {e.video_id for e in eps} == {"a", "b"}  # c: floor(10.0) >= 10 -> dropped
    assert eps[1].ends == (4.0, 5.0)  # a: ceil(6.2) = 7 >= L = 6 -> 5
    assert eps[2].ends == (1.0, 1.0)  # b: ceil(2.2) = 3 >= 2 -> 1
    # COIN layout: drop when ceil(end of the last segment) > L
    coin = toy("coin")
    eps = build_episodes(coin, 2, "pdpp", lengths={"a": 7.5, "b": 2.5, "c": 10.9})
    assert [e.video_id for e in eps] == ["a", "a"]  # b: 3 > 2; c: 11 > 10
    eps = build_episodes(coin, 2, "pdpp", lengths={"c": 11.0})  # ceil(11.0) = 11 is not > 11
    assert [e.ends for e in eps][-1] == (10.0, 10.0)  # 11 >= 11 clipped to 10
    # schema skips windows running past the features; missing lengths skip the video
    # c rounds to ends (2, 3, 10, 11): only the first window stays below L = 10
    assert windows(build_episodes(ds, 2, "schema", lengths={"c": 10.0})) == [
        ("c", (0, 1), (0.0, 2.0), (2.0, 3.0))
    ]
    assert len(build_episodes(ds, 2, "plain", lengths={})) == len(build_episodes(ds, 2, "plain"))
    assert build_episodes(ds, 2, "p3iv", lengths={}) == []
    with pytest.raises(DataError, match="<lengths>:a: expected a length >= 0"):
        build_episodes(ds, 2, "pdpp", lengths={"a": float("nan")})


def test_coin_and_crosstask_drop_rules_differ():
    """PDPP drops a CrossTask video for any start >= L, a COIN video only for its last end."""
    for name, kept in (("merged", False), ("coin", True)):
        ds = toy(name)
        ds.videos = {
            "d": Video("d", "t1", [Segment(1, 0, 5.2, 6.0), Segment(2, 1, 1.0, 2.0)], split="test")
        }
        eps = build_episodes(ds, 2, "pdpp", lengths={"d": 3.0})
        assert bool(eps) is kept
        if kept:
            assert eps[0].starts == (5.0, 1.0) and eps[0].ends == (2.0, 2.0)  # 6 clipped to 2


def test_split_filter_and_errors():
    ds = toy()
    ds.videos["b"].split = "train"
    ds.videos["c"].split = None
    assert {e.video_id for e in build_episodes(ds, 1, "plain", split="train")} == {"b"}
    assert {e.video_id for e in build_episodes(ds, 1, "plain")} == {"a", "b"}
    with pytest.raises(ConfigError, match="no video has a split label"):
        build_episodes(toy(split=None), 3)
    with pytest.raises(ConfigError, match="horizon"):
        build_episodes(ds, 0)
    with pytest.raises(ConfigError, match="unknown convention"):
        build_episodes(ds, 3, "ddn")
    assert len(build_episodes(apply_split(toy(split=None), "none"), 1, "plain")) == 8


def test_observation_windows_follow_the_design():
    ep = build_episodes(toy(), 3, "pdpp")[0]
    obs = observation_windows(ep)
    assert [(o.kind, o.segment_index, o.time) for o in obs] == [
        ("pre", 0, 0.0),
        ("post", 0, 3.0),
        ("post", 1, 4.0),
        ("post", 2, 7.0),
    ]
    assert [(o.video_id, o.segment_index, o.kind) for o in obs] == ep.observation_keys()


def test_random_split_is_stratified_seeded_and_complete():
    videos = {f"v{i}": Video(f"v{i}", f"t{i % 3}", []) for i in range(31)}
    ds = ProcedureDataset("synthetic", Path("x"), {}, [], "merged", videos)
    a, b, c = (apply_split(ds, "random", seed=s) for s in (0, 0, 1))
    assert [v.split for v in a.videos.values()] == [v.split for v in b.videos.values()]
    assert [v.split for v in a.videos.values()] != [v.split for v in c.videos.values()]
    for t in ("t0", "t1", "t2"):
        labels = [v.split for v in a.videos.values() if v.task_id == t]
        assert labels.count("train") == math.floor(0.7 * len(labels) + 0.5)
        assert labels.count("train") + labels.count("test") == len(labels)
    assert all(v.split is None for v in ds.videos.values())  # input untouched


def test_split_errors(tmp_path: Path):
    ds = toy(split=None)
    with pytest.raises(ConfigError, match="unknown split"):
        apply_split(ds, "dev")
    with pytest.raises(ConfigError, match="no official"):
        apply_split(ds, "official")
    with pytest.raises(DataError, match="missing PDPP split file"):
        apply_split(ds, "pdpp")
    with pytest.raises(ConfigError, match="expected 2 files"):
        apply_split(ds, "pdpp", split_files=[tmp_path / "a", tmp_path / "b", tmp_path / "c"])
    train, test = tmp_path / "train.json", tmp_path / "test.json"
    train.write_text(json.dumps([{"vid": "a", "task": "t1"}, {"vid": "c", "task": "t2"}]))
    test.write_text(json.dumps([{"vid": "b", "task": "t2"}]))
    with pytest.raises(DataError, match="test.json:entry 0: video b is listed under task t2"):
        apply_split(ds, "pdpp", split_files=[train, test])
    test.write_text("[{")
    with pytest.raises(DataError, match="test.json:line 1 column 3: broken JSON"):
        apply_split(ds, "pdpp", split_files=[train, test])


def test_pdpp_split_files_rules(tmp_path: Path):
    ds = toy(split=None)
    train, test = tmp_path / "train.json", tmp_path / "test.json"
    entries = [("c", "t2"), ("a", "t1"), ("z", "t9"), ("b", "t1"), ("c", "t2")]
    train.write_text(json.dumps([{"vid": v, "task": t, "length": 1} for v, t in entries]))
    test.write_text(json.dumps(["b"]))
    out = apply_split(ds, "pdpp", split_files=[train, test])
    assert [(v.video_id, v.split) for v in out.videos.values()] == [
        ("c", "train"),
        ("a", "train"),
        ("b", "test"),
    ]  # grouped by task as first seen
    assert out.anomalies["split_entries_not_in_dataset"] == 1
    assert out.anomalies["split_train_entries_in_test"] == 1
    assert out.anomalies["split_duplicate_entries"] == 1


# --- real data -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def crosstask(shared_data: Path):
    return apply_split(load_dataset("crosstask", shared_data / "crosstask"), "pdpp")


def test_real_crosstask_pdpp_counts_match_list_lengths(crosstask, shared_data: Path):
    lists = {
        s: json.loads((shared_data / f"crosstask/splits/pdpp_{s}_list.json").read_text())
        for s in ("train", "test")
    }
    for T in range(1, 9):  # independent: PDPP's own `length` field (= rows of the CSV)
        for split, entries in lists.items():
            expected = sum(max(1, e["length"] - T + 1) for e in entries)
            assert len(build_episodes(crosstask, T, "pdpp", split)) == expected
    documented = {3: 4619, 4: 3929, 5: 3316, 6: 2820}  # episodes.py docstring
    assert {T: len(build_episodes(crosstask, T, "pdpp", "test")) for T in documented} == documented


def test_real_crosstask_pdpp_episodes_match_published_list(crosstask):
    """First and last T=3 test episodes of PDPP's list (WiserZhou/MTID test_list_3.json)."""
    eps = build_episodes(crosstask, 3, "pdpp", "test")
    rng = [
        [(int(s), int(e), a) for s, e, a in zip(x.starts, x.ends, x.actions, strict=True)]
        for x in eps
    ]
    assert eps[0].video_id == "GNJfDOoVORM" and eps[3].video_id == "_FhZ9ygWd1o"
    assert rng[:4] == [
        [(66, 73, 1), (73, 80, 2), (79, 90, 4)],
        [(73, 80, 2), (79, 90, 4), (92, 106, 3)],
        [(79, 90, 4), (92, 106, 3), (106, 113, 5)],
        [(35, 43, 2), (50, 83, 4), (109, 118, 2)],
    ]
    assert eps[-1].video_id == "OdO9xCoIb3Q"
    assert rng[-1] == [(168, 173, 102), (199, 203, 103), (233, 241, 104)]
    # a double-annotated video keeps file order across the restart (449 -> 48)
    w = [r for x, r in zip(eps, rng, strict=True) if x.video_id == "W0587ftyNsU"]
    assert [(422, 436, 103), (449, 458, 104), (48, 60, 34)] in w
    index = task_index(crosstask)
    order = [index[e.task_id] for e in eps]
    assert order == sorted(order) and index["23521"] == 0 and index["91515"] == 17


def test_real_other_conventions_and_val_split(crosstask):
    every = apply_split(crosstask, "none")
    n = [len(v.segments) for v in every.videos.values()]
    for T in (3, 6):
        assert len(build_episodes(every, T, "plain")) == sum(k - T + 1 for k in n if k >= T)
        assert len(build_episodes(every, T, "p3iv")) == sum(k - T + 1 for k in n if k > T)
    val = apply_split(crosstask, "val")
    labels = [v.split for v in val.videos.values()]
    assert (labels.count("test"), labels.count("train")) == (360, 2390)


def test_real_coin_pdpp_test_count(shared_data: Path):
    ds = apply_split(load_dataset("coin", shared_data / "coin/COIN_partial.json"), "pdpp")
    test = json.loads((shared_data / "coin/pdpp_test_30.json").read_text())
    for T in (3, 4):
        expected = sum(max(1, len(next(iter(e.values()))["annotation"]) - T + 1) for e in test)
        assert len(build_episodes(ds, T, "pdpp", "test")) == expected
    assert len(build_episodes(ds, 3, "pdpp", "test")) == 6397


def test_real_dataset_table_round_trip(crosstask, tmp_path: Path):
    path = tmp_path / "ds.parquet"
    save_dataset_table(crosstask, path)
    back = load_dataset_table(path)
    assert back == crosstask and list(back.videos) == list(crosstask.videos)
    eps = build_episodes(crosstask, 4, "pdpp", "train")
    assert build_episodes(back, 4, "pdpp", "train") == eps


# --- tables ----------------------------------------------------------------------------------


def test_episode_table_round_trip(tmp_path: Path):
    eps = build_episodes(toy(), 3, "plain") + build_episodes(toy(), 2, "pdpp")
    table = episodes_to_table(eps)
    assert tuple(table.column_names) == EPISODE_COLUMNS and table.num_rows == len(eps)
    assert episodes_from_table(table) == eps
    path = tmp_path / "eps.parquet"
    write_episodes(path, eps, {"convention": "mixed"})
    back, meta = read_episodes(path)
    assert back == eps and meta == {"convention": "mixed"}
    assert pq.read_table(path).column("starts").to_pylist()[0] == [0.4, 2.5, 4.5]
    assert episodes_to_table([]).num_rows == 0


def test_dataset_table_keeps_paths_durations_none_and_order(tmp_path: Path):
    ds = toy()
    ds.videos["a"].path = tmp_path / "a.mp4"
    ds.videos["b"].duration = 12.345678901234567
    ds.videos["c"].split = None
    ds.videos["empty"] = Video("empty", "t2", [], split="train")
    ds.anomalies["unsorted_videos"] = 3
    path = tmp_path / "ds.parquet"
    save_dataset_table(ds, path)
    assert load_dataset_table(path) == ds
    with pytest.raises(DataError, match="missing dataset table"):
        load_dataset_table(tmp_path / "none.parquet")
    pq.write_table(episodes_to_table([]), tmp_path / "other.parquet")
    with pytest.raises(DataError, match="not a GeoWorld dataset table"):
        load_dataset_table(tmp_path / "other.parquet")


def test_dataset_summary_counts():
    ds = toy()
    ds.videos["c"].split = "train"
    s = dataset_summary(ds, [1, 3], "pdpp")
    assert (s["videos"], s["segments"], s["tasks"], s["task_steps"]) == (3, 8, 2, 5)
    assert s["splits"] == {
        "test": {"videos": 2, "segments": 4},
        "train": {"videos": 1, "segments": 4},
    }
    assert s["episodes"] == {"test": {"1": 4, "3": 2}, "train": {"1": 4, "3": 2}}
    assert s["steps_per_video"] == {"min": 1, "max": 4, "mean": round(8 / 3, 4)}
    json.dumps(s)
