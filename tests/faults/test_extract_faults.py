"""Extract against hostile inputs: nothing decodable, damaged parts, negative times, --frames."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from geoworld_cli.data.video import write_video

TASK = "100"


def make_dataset(root: Path, videos: dict[str, bytes | None]) -> Path:
    """CrossTask layout; a video's bytes, or None to write a real 1.5 s clip."""
    import numpy as np

    (root / "annotations").mkdir(parents=True)
    (root / "videos").mkdir()
    (root / "tasks_primary.txt").write_text(f"{TASK}\nToy\nhttp://x\n2\ncut,glue\n\n")
    rows = []
    for k, (vid, data) in enumerate(videos.items()):
        rows.append(f"{TASK},{vid},http://x")
        (root / "annotations" / f"{TASK}_{vid}.csv").write_text("1,0.0,0.6\n2,0.7,1.4\n")
        if data is None:
            rng = np.random.default_rng(k)
            frames = (rng.integers(0, 256, (16, 16, 3), dtype=np.uint8) for _ in range(15))
            write_video(root / "videos" / f"{vid}.mp4", frames, fps=10)
        else:
            (root / "videos" / f"{vid}.mp4").write_bytes(data)
    (root / "videos.csv").write_text("\n".join(rows) + "\n")
    return root


def args(run: Path, data: Path, *extra) -> list:
    return [
        "extract", "--run", run, "--dataset", "crosstask", "--data-root", data,
        "--encoder", "pixels", "--frames", "2", "--window", "0.5", "--split", "random",
        *extra,
    ]  # fmt: skip


def test_no_video_extracted_is_a_failure(probe, tmp_path: Path):
    data = make_dataset(
        tmp_path / "d", {f"v{i}": b"\x00\x00\x00\x18ftypisom" + b"x" * 99 for i in range(4)}
    )
    out = probe.cli(args(tmp_path / "run", data))
    probe.expect_error(out, codes=(1,), mentions="no video could be extracted (4 failed")
    from geoworld_cli.run import RunDir

    assert RunDir(tmp_path / "run").record("extract")["status"] == "failed"


@pytest.fixture(scope="module")
def extracted(tmp_path_factory) -> tuple[Path, Path]:
    from typer.testing import CliRunner

    from geoworld_cli.cli.app import app

    tmp = tmp_path_factory.mktemp("ext")
    data = make_dataset(tmp / "d", {f"v{i}": None for i in range(3)})
    res = CliRunner().invoke(app, [str(a) for a in args(tmp / "run", data, "--part-videos", "1")])
    assert res.exit_code == 0, res.output
    return tmp / "run", data


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "missing"])
def test_damaged_feature_part_is_exit_2_naming_it(probe, extracted, tmp_path: Path, damage: str):
    run = tmp_path / "run"
    shutil.copytree(extracted[0], run)
    part = sorted((run / "extract" / "features").glob("part-*.parquet"))[1]
    if damage == "garbage":
        part.write_bytes(b"PAR1" + b"\x00" * 64 + b"PAR1")
    elif damage == "truncated":
        part.write_bytes(part.read_bytes()[: part.stat().st_size // 2])
    elif damage == "empty":
        part.write_bytes(b"")
    else:
        part.unlink()
    from geoworld_cli.data.features import FeatureStore
    from geoworld_cli.errors import GeoWorldError

    with pytest.raises(GeoWorldError, match=part.name):
        FeatureStore.open(run / "extract")
    out = probe.cli(["sft", "--run", run, "--max-steps", "1", "--batch-size", "2"])
    probe.expect_error(out, mentions=part.name)


def test_negative_crosstask_times_are_counted_like_coin(tmp_path: Path):
    from geoworld_cli.data.loader import load_dataset

    data = make_dataset(tmp_path / "d", {"v0": b"", "v1": b""})
    (data / "annotations" / f"{TASK}_v0.csv").write_text("1,-0.5,0.6\n2,-0.1,1.4\n")
    ds = load_dataset("crosstask", data)
    assert ds.anomalies["negative_times"] == 2
    coin = tmp_path / "COIN.json"
    entry = {"recipe_type": 0, "annotation": [{"id": "1", "segment": [-0.5, 1.0], "label": "a"}]}
    import json

    coin.write_text(json.dumps({"database": {"v0": entry, "v1": {**entry, "annotation": []}}}))
    assert load_dataset("coin", coin).anomalies["negative_times"] == 1


@pytest.mark.parametrize("frames", ["100000", "257"])
def test_frames_that_would_exhaust_memory(probe, tmp_path: Path, frames: str):
    data = make_dataset(tmp_path / "d", {"v0": b""})
    out = probe.cli(args(tmp_path / "run", data)[:-4] + ["--frames", frames])
    probe.expect_error(out, mentions="frames")
    assert not (tmp_path / "run").exists()
