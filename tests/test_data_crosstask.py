"""CrossTask reader: real release counts, vocabularies, anomalies, file order, errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from geoworld_cli.data.crosstask import build_vocabulary, load_crosstask, read_tasks
from geoworld_cli.data.loader import detect_layout, load_dataset
from geoworld_cli.errors import ConfigError, DataError

TASKS = (
    "10\nMake Tea\nhttp://x\n3\nboil water,add tea,pour water\n\n"
    "20\nMake Soup\nhttp://y\n2\nboil water,add salt\n\n"
)


def write_layout(root: Path, annotations: dict[str, str], videos_csv: str | None = None) -> Path:
    """A tiny CrossTask-layout folder: 2 tasks (3 and 2 steps), given annotation files."""
    (root / "annotations").mkdir(parents=True)
    (root / "tasks_primary.txt").write_text(TASKS)
    if videos_csv is None:
        videos_csv = "".join(f"{k.split('_', 1)[0]},{k.split('_', 1)[1]},u\n" for k in annotations)
    (root / "videos.csv").write_text(videos_csv)
    for key, text in annotations.items():
        (root / "annotations" / f"{key}.csv").write_text(text)
    return root


@pytest.fixture(scope="module")
def real(shared_data: Path):
    return load_dataset("crosstask", shared_data / "crosstask")


def _raw_rows(path: Path) -> list[tuple[int, float, float]]:
    rows = []
    for line in path.read_text().splitlines():
        s, a, b = line.split(",")
        rows.append((int(s), float(a), float(b)))
    return rows


def test_real_release_counts(real):
    assert real.name == "crosstask" and real.vocabulary_name == "merged"
    assert len(real.tasks) == 18
    assert sum(len(t.steps) for t in real.tasks.values()) == 133
    assert len(real.vocabulary) == 105
    assert len(real.videos) == 2750
    assert real.num_segments == 20919
    n = [len(v.segments) for v in real.videos.values()]
    assert (min(n), max(n), round(sum(n) / len(n), 2)) == (1, 40, 7.61)
    assert real.anomalies["related_tasks_ignored"] == 65
    assert all(v.split is None and v.path is None for v in real.videos.values())


def test_real_task_order_is_pdpp_task_class_order(real):
    pdpp_order = "23521 59684 71781 113766 105222 94276 53193 105253 44047 76400 16815 95603 "
    pdpp_order += "109972 44789 40567 77721 87706 91515"
    assert list(real.tasks) == pdpp_order.split()


def test_real_merged_vocabulary_equals_pdpp_action_index(real, shared_data: Path):
    index = json.loads((shared_data / "crosstask/splits/pdpp_action_index.json").read_text())
    assert len(index) == 133 and len(set(index.values())) == 105
    for v in real.videos.values():
        for s in v.segments:
            assert s.action == index[f"{v.task_id}_{s.step}"]
    _, class_of = build_vocabulary(list(real.tasks.values()), "merged")
    assert {f"{t}_{k}": c for (t, k), c in class_of.items()} == index


def test_real_task_vocabulary_has_133_classes(shared_data: Path):
    tasks = read_tasks(shared_data / "crosstask/tasks_primary.txt")
    names, class_of = build_vocabulary(tasks, "task")
    assert len(names) == 133 and len(set(class_of.values())) == 133
    offset = 0  # independent: class = steps of earlier tasks + (step - 1)
    for t in tasks:
        for k in range(1, len(t.steps) + 1):
            assert class_of[(t.task_id, k)] == offset + k - 1
            assert names[offset + k - 1] == f"{t.name} / {t.steps[k - 1]}"
        offset += len(t.steps)


def test_real_file_order_and_anomalies_match_raw_files(real, shared_data: Path):
    ann = shared_data / "crosstask/annotations"
    unsorted = overlapping = 0
    for v in real.videos.values():
        rows = _raw_rows(ann / f"{v.task_id}_{v.video_id}.csv")
        assert [(s.step, s.start, s.end) for s in v.segments] == rows
        starts = [r[1] for r in rows]
        unsorted += starts != sorted(starts)
        overlapping += any(
            max(a[1], b[1]) < min(a[2], b[2]) for i, a in enumerate(rows) for b in rows[i + 1 :]
        )
    assert unsorted == real.anomalies["unsorted_videos"] == 49  # the notes' count
    assert overlapping == real.anomalies["overlapping_videos"]
    assert real.anomalies["double_annotated_videos"] == 49
    seg = real.videos["bjjLIgdnB1Y"].segments  # annotated twice (notes §1.1)
    assert (seg[0].start, seg[11].start, seg[12].start) == (36.5, 462.28, 36.27)


def test_sort_option_sorts_but_counts_file_order(tmp_path: Path):
    root = write_layout(tmp_path / "ct", {"10_a": "2,5,6\n1,1,2\n3,3,4\n", "20_b": "1,0,1\n"})
    kept = load_crosstask(root)
    srt = load_crosstask(root, sort=True)
    assert [s.step for s in kept.videos["a"].segments] == [2, 1, 3]
    assert [s.step for s in srt.videos["a"].segments] == [1, 3, 2]
    assert [s.line for s in srt.videos["a"].segments] == [2, 3, 1]
    assert kept.anomalies == srt.anomalies and kept.anomalies["unsorted_videos"] == 1


def test_small_layout_vocabularies_and_actions(tmp_path: Path):
    root = write_layout(tmp_path / "ct", {"10_a": "1,0,1\n3,2,3\n", "20_b": "1,0,1\n2,1,2\n"})
    merged = load_crosstask(root)
    assert merged.vocabulary == ["boil water", "add tea", "pour water", "add salt"]
    assert [s.action for s in merged.videos["a"].segments] == [0, 2]
    assert [s.action for s in merged.videos["b"].segments] == [0, 3]  # "boil water" shared
    task = load_crosstask(root, vocabulary="task")
    assert len(task.vocabulary) == 5
    assert [s.action for s in task.videos["b"].segments] == [3, 4]
    with pytest.raises(ConfigError, match="vocabulary"):
        load_crosstask(root, vocabulary="coin")


def test_overlap_and_double_annotation_counts(tmp_path: Path):
    twice = "1,0,2\n2,3,5\n3,6,8\n1,0.2,2.1\n2,3.1,5.2\n3,6,7.9\n"
    root = write_layout(
        tmp_path / "ct", {"10_a": twice, "10_b": "1,0,4\n2,1,2\n3,2,3\n", "20_c": "1,0,1\n2,1,2\n"}
    )
    ds = load_crosstask(root)
    a = ds.anomalies
    assert a["double_annotated_videos"] == 1 and a["unsorted_videos"] == 1
    # pairs in video a: (1a,1b) (2a,2b) (3a,3b) and nothing else; b: (1,2) (1,3); c touches only
    assert a["overlapping_segment_pairs"] == 5 and a["overlapping_videos"] == 2


def test_videos_csv_bookkeeping_and_order(tmp_path: Path):
    csv = "20,b,u\n10,a,u\n10,zz,u\n99,r,u\n"
    root = write_layout(
        tmp_path / "ct", {"10_a": "1,0,1\n", "10_c": "2,0,1\n", "20_b": "1,0,1\n"}, csv
    )
    (root / "tasks_related.txt").write_text("99\nRelated\nhttp://r\n1\nstep\n\n")
    (root / "annotations" / "99_r.csv").write_text("1,0,1\n")
    ds = load_crosstask(root)
    assert list(ds.videos) == ["a", "c", "b"]  # task order, then videos.csv order, then unlisted
    assert ds.anomalies["videos_csv_rows_without_annotation"] == 1  # 10,zz
    assert ds.anomalies["annotations_not_in_videos_csv"] == 1  # 10_c
    assert ds.anomalies["annotations_of_related_tasks"] == 1
    assert ds.anomalies["related_tasks_ignored"] == 1
    assert list(ds.tasks) == ["10", "20"]


def test_video_files_are_found(tmp_path: Path):
    root = write_layout(tmp_path / "ct", {"10_a": "1,0,1\n", "20_b": "1,0,1\n", "20_c": "1,0,1\n"})
    (root / "videos").mkdir()
    for name in ("a.webm", "a.mp4", "b.mkv", "c.txt"):
        (root / "videos" / name).write_bytes(b"")
    ds = load_crosstask(root)
    assert ds.videos["a"].path == root / "videos" / "a.mp4"  # .mp4 preferred
    assert ds.videos["b"].path == root / "videos" / "b.mkv"
    assert ds.videos["c"].path is None


@pytest.mark.parametrize(
    ("text", "where", "expected"),
    [
        ("1,0,1\n2,3\n", "line 2", "expected 3 comma-separated fields"),
        ("1,0,1\n1,zero,1\n", "line 2", "expected a number of seconds for start"),
        ("1,0,nan\n", "line 1", "expected a finite end"),
        ("1,0,1\n2,5,4\n", "line 2", "end 4.0 < start 5.0"),
        ("1,0,1\n\n4,1,2\n", "line 3", "unknown step number 4; task 10 has steps 1..3"),
        ("0,0,1\n", "line 1", "unknown step number 0"),
        ("one,0,1\n", "line 1", "expected an integer step number"),
    ],
)
def test_malformed_annotation_rows(tmp_path: Path, text: str, where: str, expected: str):
    root = write_layout(tmp_path / "ct", {"10_a": text})
    with pytest.raises(DataError) as e:
        load_crosstask(root)
    msg = str(e.value)
    assert msg.startswith(str(root / "annotations" / "10_a.csv") + f":{where}: ")
    assert expected in msg and "\n" not in msg


@pytest.mark.parametrize(
    ("missing", "expected"),
    [("tasks_primary.txt", "missing file"), ("videos.csv", "missing file"), ("annotations", "")],
)
def test_missing_files(tmp_path: Path, missing: str, expected: str):
    root = write_layout(tmp_path / "ct", {"10_a": "1,0,1\n"})
    target = root / missing
    if target.is_dir():
        (target / "10_a.csv").unlink()
        target.rmdir()
        expected = "missing annotations folder"
    else:
        target.unlink()
    with pytest.raises(DataError, match=expected) as e:
        load_crosstask(root)
    assert str(target) in str(e.value)


@pytest.mark.parametrize(
    ("tasks", "where", "expected"),
    [
        ("10\nTea\nu\n3\na,b\n\n", "line 5", "declares 3 steps but lists 2"),
        ("10\nTea\nu\nthree\na,b,c\n\n", "line 4", "expected the number of steps"),
        ("10\nTea\nu\n", "line 1", "truncated task block"),
        ("10\nTea\nu\n1\na\n\n10\nTea\nu\n1\na\n", "line 7", "appears twice"),
    ],
)
def test_malformed_tasks_file(tmp_path: Path, tasks: str, where: str, expected: str):
    root = write_layout(tmp_path / "ct", {"10_a": "1,0,1\n"})
    (root / "tasks_primary.txt").write_text(tasks)
    with pytest.raises(DataError, match=expected) as e:
        load_crosstask(root)
    assert f"tasks_primary.txt:{where}:" in str(e.value)


def test_bad_file_names_and_unknown_tasks(tmp_path: Path):
    root = write_layout(tmp_path / "ct", {"10_a": "1,0,1\n"})
    (root / "annotations" / "noseparator.csv").write_text("1,0,1\n")
    with pytest.raises(DataError, match="must be <task id>_<video id>.csv"):
        load_crosstask(root)
    (root / "annotations" / "noseparator.csv").unlink()
    (root / "annotations" / "77_x.csv").write_text("1,0,1\n")
    with pytest.raises(DataError, match="task 77 is not listed"):
        load_crosstask(root)


def test_loader_detects_synthetic_crosstask_layout(tmp_path: Path):
    root = write_layout(tmp_path / "ct", {"10_a": "1,0,1\n"})
    assert detect_layout(root) == "crosstask"
    ds = load_dataset("synthetic", root)
    assert ds.name == "synthetic" and ds.vocabulary_name == "merged" and list(ds.videos) == ["a"]
    with pytest.raises(DataError, match="not a dataset folder"):
        load_dataset("synthetic", tmp_path)
    with pytest.raises(ConfigError, match="unknown dataset"):
        load_dataset("niv", root)
