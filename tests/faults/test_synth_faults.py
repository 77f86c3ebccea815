"""``geoworld synth`` against hostile annotations and careless folders; workers and locks."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ABSOLUTE = "ABSOLUTE"  # replaced by an absolute path under the test's folder
PATH_IDS = [ABSOLUTE, "../../../x", "a/b", "..", ".hidden", "x\\y", "tab\tid", "", "z" * 300]


def tree(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``root`` (folders as 'dir')."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def coin_json(vids: list[str]) -> dict:
    entry = {
        "recipe_type": 0,
        "class": "MakeTea",
        "subset": "training",
        "duration": 4.0,
        "annotation": [
            {"id": "1", "segment": [0.0, 1.0], "label": "boil"},
            {"id": "2", "segment": [1.5, 3.0], "label": "pour"},
        ],
    }
    return {"database": {v: entry for v in vids}}


def write_crosstask(root: Path, task_id: str = "101", vid: str = "v1") -> Path:
    (root / "annotations").mkdir(parents=True, exist_ok=True)
    (root / "tasks_primary.txt").write_text(f"{task_id}\nMake tea\nhttp://x\n2\nboil,pour\n\n")
    (root / "videos.csv").write_text(f"{task_id},{vid},http://x\n")
    if "/" not in task_id and "/" not in vid:
        (root / "annotations" / f"{task_id}_{vid}.csv").write_text("1,0.0,1.0\n2,1.5,3.0\n")
    return root


@pytest.mark.parametrize("vid", PATH_IDS, ids=range(len(PATH_IDS)))
def test_path_like_coin_ids_are_refused(probe, tmp_path: Path, vid: str):
    outside = tmp_path / "outside" / "x"
    vid = str(outside) if vid == ABSOLUTE else vid
    src = tmp_path / "src"
    src.mkdir()
    (src / "COIN.json").write_text(json.dumps(coin_json(["good", vid])))
    before = tree(tmp_path)
    out = probe.cli(
        ["synth", "--from-annotations", src, "--layout", "coin", "--out", tmp_path / "out"]
    )
    probe.expect_error(out, mentions="video id")
    probe.data_check(tree(tmp_path) == before, f"synth wrote files for id {vid!r}")
    probe.data_check(not outside.parent.exists(), f"wrote {outside}.mp4")


@pytest.mark.parametrize("where", ["video", "task"])
@pytest.mark.parametrize("bad", ["../../../x", "/abs/x", ".."])
def test_path_like_crosstask_ids_are_refused(probe, tmp_path: Path, where: str, bad: str):
    src = write_crosstask(
        tmp_path / "src", **({"vid": bad} if where == "video" else {"task_id": bad})
    )
    before = tree(tmp_path)
    out = probe.cli(["synth", "--from-annotations", src, "--out", tmp_path / "out"])
    probe.expect_error(out, mentions=f"{where} id")
    probe.data_check(tree(tmp_path) == before, "synth wrote files")
    info = probe.cli(["dataset", "info", "--dataset", "crosstask", "--data-root", src])
    probe.expect_error(info, mentions=f"{where} id")


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    from geoworld_cli.world.pipeline import run_synth
    from geoworld_cli.world.presets import make_config

    out = tmp_path_factory.mktemp("synthetic") / "data"
    run_synth(make_config(overrides={"out": out, "preset": "test", "layout": "coin"}))
    return out


@pytest.mark.parametrize("vid", ["../../../x", "/abs/x"])
def test_path_like_ids_in_a_synthetic_dataset(probe, synthetic: Path, tmp_path: Path, vid: str):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(synthetic, data)
    doc = json.loads((data / "COIN.json").read_text())
    first = next(iter(doc["database"]))
    doc["database"][vid] = doc["database"].pop(first)
    (data / "COIN.json").write_text(json.dumps(doc))
    out = probe.cli(["dataset", "info", "--dataset", "synthetic", "--data-root", data])
    probe.expect_error(out, mentions="video id")
    ext = probe.cli(
        ["extract", "--run", tmp_path / "r", "--dataset", "synthetic", "--data-root", data]
    )
    probe.expect_error(ext, mentions="video id")


def test_deeply_nested_coin_json(probe, tmp_path: Path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "COIN.json").write_text("[" * 100_000)
    out = probe.cli(
        ["synth", "--from-annotations", src, "--layout", "coin", "--out", tmp_path / "o"]
    )
    probe.expect_error(out, mentions="nested too deeply")
    info = probe.cli(["dataset", "info", "--dataset", "coin", "--data-root", src])
    probe.expect_error(info, mentions="nested too deeply")


def test_non_utf8_annotations(probe, tmp_path: Path):
    src = tmp_path / "coin"
    src.mkdir()
    (src / "COIN.json").write_bytes(b'{"database": {"caf\xe9": {}}}')
    probe.expect_error(
        probe.cli(["dataset", "info", "--dataset", "coin", "--data-root", src]), mentions="byte 18"
    )
    ct = write_crosstask(tmp_path / "ct")
    (ct / "tasks_primary.txt").write_bytes(b"101\nMake t\xe9a\nhttp://x\n2\nboil,pour\n")
    probe.expect_error(
        probe.cli(["dataset", "info", "--dataset", "crosstask", "--data-root", ct]),
        mentions="byte 10",
    )


def test_source_equal_to_output_is_refused_before_deleting(probe, tmp_path: Path):
    src = write_crosstask(tmp_path / "d")
    (src / "videos").mkdir()
    (src / "videos" / "v1.mp4").write_bytes(b"user video")
    before = tree(src)
    for out_dir in (src, src / "inside"):
        out = probe.cli(["synth", "--from-annotations", src, "--out", out_dir, "--force"])
        probe.expect_error(out, mentions="overlap")
        probe.data_check(tree(src) == before, "synth deleted or changed the annotations")
    coin = tmp_path / "c"
    coin.mkdir()
    (coin / "COIN.json").write_text(json.dumps(coin_json(["v1"])))
    out = probe.cli(
        [
            "synth",
            "--from-annotations",
            coin / "COIN.json",
            "--layout",
            "coin",
            "--out",
            coin,
            "--force",
        ]
    )
    probe.expect_error(out, mentions="overlap")
    probe.data_check((coin / "COIN.json").is_file(), "synth deleted the COIN.json it reads")


def test_force_never_deletes_user_files(probe, tmp_path: Path):
    folder = tmp_path / "mine"
    (folder / "videos").mkdir(parents=True)
    (folder / "annotations").mkdir()
    (folder / "videos" / "holiday.mp4").write_bytes(b"precious")
    (folder / "annotations" / "notes.csv").write_text("mine\n")
    before = tree(folder)
    out = probe.cli(["synth", "--out", folder, "--preset", "test", "--force"])
    probe.expect_error(out, mentions="deletes only its own files")
    probe.data_check(tree(folder) == before, "synth --force deleted user files")


def test_force_replaces_only_what_synth_wrote(probe, tmp_path: Path):
    out_dir = tmp_path / "data"
    args = ["synth", "--out", out_dir, "--preset", "test", "--json"]
    first = probe.cli([*args, "--seed", "1"])
    assert first.exit_code == 0, first.output
    (out_dir / "videos" / "holiday.mp4").write_bytes(b"precious")
    (out_dir / "my_notes.txt").write_text("keep me")
    second = probe.cli([*args, "--seed", "2", "--force"])
    assert second.exit_code == 0, second.output
    probe.data_check((out_dir / "videos" / "holiday.mp4").read_bytes() == b"precious", "user video")
    probe.data_check((out_dir / "my_notes.txt").read_text() == "keep me", "user notes")
    listed = set(json.loads((out_dir / "synth.json").read_text())["files"])
    present = {p.relative_to(out_dir).as_posix() for p in out_dir.rglob("*") if p.is_file()}
    assert present - listed == {"videos/holiday.mp4", "my_notes.txt"}
    assert listed <= present


def test_two_synth_runs_into_one_folder_are_locked(probe, tmp_path: Path):
    from geoworld_cli.world.pipeline import output_lock

    out_dir = tmp_path / "data"
    out_dir.mkdir()
    with output_lock(out_dir):
        out = probe.cli(["synth", "--out", out_dir, "--preset", "test"])
    probe.expect_error(out, codes=(3,), mentions="busy")
    assert list(out_dir.iterdir()) == []


def _children(pid: int) -> list[int]:
    kids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(entry.name))
    return kids


@pytest.mark.faults
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc to find the workers")
def test_workers_end_with_their_parent(probe, tmp_path: Path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "geoworld_cli",
            "synth",
            "--out",
            str(tmp_path / "d"),
            "--preset",
            "test",
            "--workers",
            "2",
            "--videos-per-task",
            "30",
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 120
    while len(_children(proc.pid)) < 3 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)  # the resource tracker and two workers
    kids = _children(proc.pid)
    assert proc.poll() is None and len(kids) >= 2, "synth ended before its workers were seen"
    probe.fault()
    os.kill(proc.pid, signal.SIGKILL)
    t0 = time.time()
    proc.communicate(timeout=30)  # EOF on the pipes: nobody holds them any more
    time.sleep(1.0)
    alive = [k for k in kids if Path(f"/proc/{k}").exists() and "Z" not in _state(k)]
    probe.data_check(alive == [], f"workers still alive after the parent was killed: {alive}")
    assert time.time() - t0 < 30


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "gone"
