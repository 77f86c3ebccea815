"""COIN reader: COIN_partial counts, class ids, taxonomy, data-root forms, malformed input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from geoworld_cli.data.coin import load_coin, read_taxonomy
from geoworld_cli.data.loader import load_dataset
from geoworld_cli.data.splits import apply_split
from geoworld_cli.errors import ConfigError, DataError


@pytest.fixture(scope="module")
def raw(shared_data: Path) -> dict:
    return json.loads((shared_data / "coin/COIN_partial.json").read_text())["database"]


@pytest.fixture(scope="module")
def real(shared_data: Path):
    return load_dataset("coin", shared_data / "coin" / "COIN_partial.json")


def entry(recipe=0, steps=(("1", 0.0, 1.0),), subset="training", **extra) -> dict:
    ann = [{"id": i, "segment": [s, e], "label": f"label {i}"} for i, s, e in steps]
    return {"recipe_type": recipe, "annotation": ann, "subset": subset, "class": "Cls", **extra}


def write_coin(folder: Path, database: dict, name: str = "COIN.json") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(json.dumps({"database": database}))
    return path


def test_partial_counts(real):
    assert real.name == "coin" and real.vocabulary_name == "coin"
    assert len(real.videos) == 10361
    assert len(real.tasks) == 180
    assert len(real.vocabulary) == 778
    assert real.num_segments == 40590
    splits = [v.split for v in real.videos.values()]
    assert (splits.count("train"), splits.count("test")) == (7564, 2797)
    assert min(len(v.segments) for v in real.videos.values()) == 2  # no single-step videos
    assert all(count == 0 for count in real.anomalies.values())


def test_partial_class_ids_tasks_and_order_match_raw_json(real, raw: dict):
    assert list(real.videos) == list(raw)
    for vid, e in raw.items():
        v = real.videos[vid]
        assert v.task_id == str(e["recipe_type"]) and v.duration == e["duration"]
        got = [(s.step, s.action, s.start, s.end) for s in v.segments]
        want = [(int(a["id"]), int(a["id"]) - 1, *a["segment"]) for a in e["annotation"]]
        assert got == want


def test_partial_vocabulary_and_tasks_come_from_taxonomy(real, shared_data: Path):
    rows = list(csv.DictReader((shared_data / "coin/target_action_mapping.csv").open()))
    assert len(rows) == 778
    for r in rows:
        assert real.vocabulary[int(r["Action Id"]) - 1] == r["Action Label"]
        assert real.tasks[r["Target Id"]].name == r["Target Label"]
    per_task = {}
    for r in rows:
        per_task.setdefault(r["Target Id"], []).append((int(r["Action Id"]), r["Action Label"]))
    for tid, acts in per_task.items():
        assert real.tasks[tid].steps == [label for _, label in sorted(acts)]
    assert list(real.tasks) == [str(i) for i in range(180)]
    tax = read_taxonomy(shared_data / "coin")
    assert tax is not None and len(set(tax.domains.values())) == 12 and len(tax.domains) == 180


def test_pdpp_and_official_splits_on_partial(real, shared_data: Path):
    pdpp = apply_split(real, "pdpp")
    labels = [v.split for v in pdpp.videos.values()]
    assert (labels.count("train"), labels.count("test"), labels.count(None)) == (7064, 3006, 291)
    train_list = json.loads((shared_data / "coin/pdpp_train_70.json").read_text())
    order = [next(iter(e)) for e in train_list]
    assert list(pdpp.videos)[:7064] == order  # split order = PDPP list order
    ids = json.loads((shared_data / "coin/official_split_ids.json").read_text())
    official = apply_split(pdpp, "official")  # re-read from the file, not from pdpp's labels
    train, test = set(ids["train"]), set(ids["test"])
    for v in official.videos.values():
        assert v.split == ("train" if v.video_id in train else "test")
        assert v.video_id in train or v.video_id in test
    # the official ids as a single split file: 1,466 official-train ids are absent
    by_file = apply_split(real, "pdpp", split_files=[shared_data / "coin/official_split_ids.json"])
    assert [v.split for v in by_file.videos.values()].count("train") == 7564
    assert by_file.anomalies["split_entries_not_in_dataset"] == 9030 - 7564


def test_folder_root_videos_and_full_format_without_taxonomy(tmp_path: Path):
    db = {
        "v1": entry(3, (("12", 1.0, 2.5), ("10", 0.5, 1.0)), duration=30.0, video_url="u"),
        "v2": entry(1, (("10", 4, 9),), subset="testing", start=0.1, end=9.0),
        "v3": entry(3, (("12", 0.0, 1.0), ("12", 0.5, 2.0)), subset="validation"),
    }
    path = write_coin(tmp_path / "coin", db)
    (tmp_path / "coin" / "videos").mkdir()
    (tmp_path / "coin" / "videos" / "v2.mkv").write_bytes(b"")
    ds = load_dataset("coin", tmp_path / "coin")  # the folder form
    assert ds.root == path and ds.videos["v2"].path == tmp_path / "coin/videos/v2.mkv"
    assert ds.videos["v1"].path is None and ds.videos["v1"].duration == 30.0
    assert len(ds.vocabulary) == 12 and ds.vocabulary[11] == "label 12"
    assert ds.vocabulary[0] == "step 1" and ds.anomalies["unnamed_step_classes"] == 10
    assert list(ds.tasks) == ["1", "3"] and ds.tasks["3"].steps == ["label 10", "label 12"]
    assert [v.split for v in ds.videos.values()] == ["train", "test", "val"]
    assert ds.anomalies["unsorted_videos"] == 1 and ds.anomalies["overlapping_videos"] == 1
    srt = load_coin(path, sort=True)
    assert [s.step for s in srt.videos["v1"].segments] == [10, 12]
    assert load_dataset("synthetic", tmp_path / "coin").name == "synthetic"
    with pytest.raises(ConfigError, match="one vocabulary"):
        load_coin(path, vocabulary="merged")


def test_taxonomy_bounds_and_mismatch_counts(tmp_path: Path):
    folder = tmp_path / "coin"
    write_coin(folder, {"v": entry(0, (("1", 0, 1), ("3", 1, 2)))})
    (folder / "target_action_mapping.csv").write_text(
        "Target Id,Target Label,Action Id,Action Label\n0,Cls,1,a\n0,Cls,2,b\n1,Other,3,c\n"
    )
    ds = load_coin(folder)
    assert ds.vocabulary == ["a", "b", "c"] and list(ds.tasks) == ["0", "1"]
    assert ds.anomalies["steps_outside_task_taxonomy"] == 1  # step 3 belongs to task 1
    assert ds.anomalies["inconsistent_step_labels"] == 2  # "label 1" != "a", "label 3" != "c"
    write_coin(folder, {"v": entry(0, (("4", 0, 1),))})
    with pytest.raises(DataError, match=r"annotation\[0\]\.id: unknown step id 4"):
        load_coin(folder)


@pytest.mark.parametrize(
    ("database", "where", "expected"),
    [
        ({"v": [1]}, "database.v", "expected an object"),
        ({"v": {"recipe_type": 0, "annotation": {}}}, "database.v.annotation", "expected a list"),
        ({"v": entry(recipe="x")}, "database.v.recipe_type", "0-based integer task id"),
        ({"v": entry(steps=(("a", 0, 1),))}, "database.v.annotation[0].id", "1-based step id"),
        ({"v": entry(steps=(("0", 0, 1),))}, "database.v.annotation[0].id", "1-based step id"),
        ({"v": entry(steps=(("1", "abc", 1),))}, "database.v.annotation[0].segment", "start"),
        ({"v": entry(steps=(("1", 0, None),))}, "database.v.annotation[0].segment", "for end"),
        ({"v": entry(steps=(("1", 5.0, 2.0),))}, "database.v.annotation[0].segment", "end 2.0 <"),
        ({"v": entry(subset="dev")}, "database.v.subset", "expected one of training"),
    ],
)
def test_malformed_entries(tmp_path: Path, database: dict, where: str, expected: str):
    path = write_coin(tmp_path, database)
    with pytest.raises(DataError) as e:
        load_coin(path)
    assert str(e.value).startswith(f"{path}:{where}: ") and expected in str(e.value)


def test_bad_segment_shape(tmp_path: Path):
    db = {"v": {"recipe_type": 0, "annotation": [{"id": "1", "segment": [1.0]}]}}
    path = write_coin(tmp_path, db)
    with pytest.raises(DataError, match=r"annotation\[0\]\.segment: expected \[start, end\]"):
        load_coin(path)


def test_broken_json_and_missing_files(tmp_path: Path):
    path = tmp_path / "COIN.json"
    path.write_text('{"database": {\n  "v": {"recipe_type": 0,,}\n}}')
    with pytest.raises(DataError, match=r"COIN.json:line 2 column \d+: broken JSON"):
        load_coin(path)
    path.write_text('{"videos": {}}')
    with pytest.raises(DataError, match="COIN.json:database: expected a top-level object"):
        load_coin(path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="missing file; expected COIN.json"):
        load_coin(tmp_path / "empty")
    with pytest.raises(DataError, match="does not exist"):
        load_coin(tmp_path / "nowhere")
