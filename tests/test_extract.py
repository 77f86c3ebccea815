"""``geoworld extract``: feature store, failures, resume after SIGKILL, shards, CLI, schema."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.data.features import FeatureStore, MissingFeatures
from geoworld_cli.data.video import PyAVReader, write_video
from geoworld_cli.encoders.registry import get_encoder
from geoworld_cli.errors import ConfigError
from geoworld_cli.extraction.config import ExtractConfig
from geoworld_cli.extraction.stage import KILL_ENV, run_extract
from geoworld_cli.extraction.work import plan_work
from geoworld_cli.run import RunDir

REPO = Path(__file__).resolve().parents[1]
FPS = 10
TASK = "100"
STEPS = ["cut paper", "glue", "paint"]

# video id -> (segments as (step, start, end), seconds of video or a special kind)
VIDEOS: dict[str, tuple[list[tuple[int, float, float]], object]] = {
    "vid00": ([(1, 0.2, 1.0), (2, 1.2, 2.0), (3, 2.1, 2.9)], 3.0),
    "vid01": ([(1, 0.0, 0.8), (3, 1.0, 2.4)], 2.5),
    "vid02": ([(2, 0.5, 1.5)], "corrupt"),
    "vid03": ([(1, 0.3, 1.1), (2, 1.4, 2.2)], "missing"),
    "vid04": ([(1, 0.1, 0.9), (2, 2.6, 3.4)], 2.0),  # step 2 starts after the 2 s video ends
    "vid05": ([(3, 0.4, 1.6), (1, 1.7, 2.5), (2, 2.5, 2.9)], 3.0),
    "vid06": ([(2, 0.0, 1.0)], 1.5),
}
OK = ["vid00", "vid01", "vid05", "vid06"]


def frames_of(seconds: float, seed: int, size=(32, 40)):
    rng = np.random.default_rng(seed)
    n = int(round(seconds * FPS))
    base = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
    for i in range(n):
        f = np.roll(base, 2 * i, axis=1)
        f[:4] = (i * 8) % 256
        yield f


def make_crosstask(root: Path) -> Path:
    """A tiny dataset in the CrossTask layout (no PDPP split files: random split)."""
    (root / "annotations").mkdir(parents=True)
    (root / "videos").mkdir()
    (root / "tasks_primary.txt").write_text(
        f"{TASK}\nMake a toy\nhttp://example.org\n{len(STEPS)}\n{','.join(STEPS)}\n\n"
    )
    rows = []
    for k, (vid, (segs, kind)) in enumerate(VIDEOS.items()):
        rows.append(f"{TASK},{vid},http://example.org/{vid}")
        text = "".join(f"{s},{a},{b}\n" for s, a, b in segs)
        (root / "annotations" / f"{TASK}_{vid}.csv").write_text(text)
        if kind == "corrupt":
            (root / "videos" / f"{vid}.mp4").write_bytes(b"\x00\x00\x00\x18ftypisom" + b"x" * 500)
        elif kind != "missing":
            write_video(root / "videos" / f"{vid}.mp4", frames_of(kind, k), fps=FPS)
    (root / "videos.csv").write_text("\n".join(rows) + "\n")
    return root


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return make_crosstask(tmp_path_factory.mktemp("ds") / "crosstask")


def config(data_root: Path, **kw) -> ExtractConfig:
    values = dict(
        dataset="crosstask",
        data_root=data_root,
        encoder="pixels",
        pixels_dim=16,
        pixels_size=8,
        frames=4,
        window=1.0,
        batch_size=5,
        part_videos=2,
    )
    values.update(kw)
    cfg = ExtractConfig(**values)
    cfg.validate()
    return cfg


def cli_args(run: Path, data_root: Path, *extra: str) -> list[str]:
    return [
        "extract",
        "--run", str(run),
        "--dataset", "crosstask",
        "--data-root", str(data_root),
        "--encoder", "pixels",
        "--frames", "4",
        "--window", "1.0",
        "--batch-size", "5",
        "--part-videos", "2",
        *extra,
    ]  # fmt: skip


def cli_config_file(tmp_path: Path) -> Path:
    # pixels_dim / pixels_size have no CLI flag: set them through a recipe
    path = tmp_path / "recipe.toml"
    path.write_text("[extract]\npixels_dim = 16\npixels_size = 8\n")
    return path


def store_table(run: Path) -> pa.Table:
    return FeatureStore.open(run / "extract").table()


# -------------------------------------------------------------------------- end to end
def test_extract_features_failures_and_store(tmp_path, data_root):
    run = RunDir(tmp_path / "run")
    cfg = config(data_root)
    res = run_extract(run, cfg)
    assert not res.skipped and res.key == "extract"
    assert (res.videos_total, res.videos_ok, res.videos_failed) == (7, 4, 3)
    assert res.split == "random" and any("PDPP split files not found" in n for n in res.notices)
    n_clips = 2 * sum(len(VIDEOS[v][0]) for v in OK)
    assert res.clips == n_clips and res.feature_dim == 16 and res.parts_total == 4
    assert res.parts_computed == 4 and res.bytes_written > 0

    store = FeatureStore.open(run.path("extract"))
    assert store.dim == 16 and store.encoder == "pixels" and len(store) == n_clips
    assert store.observation == {"mode": "clip", "frames": 4, "window": 1.0}
    reasons = store.failed_videos
    assert set(reasons) == {"vid02", "vid03", "vid04"}
    assert reasons["vid02"].startswith("unreadable video")
    assert reasons["vid03"].startswith("missing video")
    assert "annotation past the video's end: segment 1 (step 2) starts at 2.6 s" in reasons["vid04"]

    # features equal an independent decode (PyAV) + encode of the hand-computed frames
    enc = get_encoder("pixels", dim=16, size=8)
    # vid00 step 2 (segment 1): pre window [1.2, 2.2] -> times 1.325..2.075 -> frames 13,15,18,20
    #                          post window [1.0, 2.0] -> frames 11, 13, 16, 18
    reader = PyAVReader(data_root / "videos" / "vid00.mp4")
    for kind, idx in (("pre", [13, 15, 18, 20]), ("post", [11, 13, 16, 18])):
        clip = reader.get_batch(idx)[None].transpose(0, 1, 4, 2, 3)
        expected = enc.encode(np.ascontiguousarray(clip)).numpy()[0]
        np.testing.assert_allclose(store.get("vid00", 1, kind), expected, rtol=1e-5, atol=1e-6)
    table = store.table()
    row = table.filter(pa.compute.equal(table["video_id"], "vid00")).to_pylist()[2]
    assert (row["segment_index"], row["kind"], row["frame_indices"]) == (1, "pre", [13, 15, 18, 20])
    assert row["step"] == 2 and row["action"] == 1 and row["t_start"] == pytest.approx(1.2)

    keys = [("vid05", 0, "pre"), ("vid00", 2, "post")]
    np.testing.assert_array_equal(store.lookup(keys), np.stack([store.get(*k) for k in keys]))
    with pytest.raises(MissingFeatures, match="video failed: annotation past"):
        store.get("vid04", 0, "pre")

    videos = {r["video_id"]: r for r in store.videos.to_pylist()}
    assert videos["vid00"]["status"] == "ok" and videos["vid00"]["frames"] == 30
    assert videos["vid00"]["fps"] == FPS and videos["vid00"]["duration"] == pytest.approx(3.0)
    assert videos["vid04"]["status"] == "failed" and videos["vid04"]["frames"] == 20
    assert videos["vid03"]["frames"] is None and videos["vid00"]["part"] == 0


def test_decode_error_mid_video_is_a_failure(tmp_path, data_root, monkeypatch):
    import geoworld_cli.data.video as video
    import geoworld_cli.extraction.pipe as extract

    real_open = video.open_video

    class FailsLate:
        """vid05 decodes its first chunk, then the decoder fails."""

        def __init__(self, reader):
            self.reader, self.info, self.calls = reader, reader.info, 0

        def get_batch(self, idx):
            self.calls += 1
            if self.calls > 1:
                raise video.VideoError("simulated: invalid NAL unit")
            return self.reader.get_batch(idx)

        def close(self):
            self.reader.close()

    def fake_open(path, backend="auto"):
        reader = real_open(path, backend)
        return FailsLate(reader) if Path(path).stem == "vid05" else reader

    monkeypatch.setattr(video, "open_video", fake_open)
    monkeypatch.setattr(extract, "CHUNK_FRAMES", 8)  # two observations per decode call
    run = RunDir(tmp_path / "run")
    res = run_extract(run, config(data_root))
    assert res.videos_ok == 3 and res.videos_failed == 4
    store = FeatureStore.open(run.path("extract"))
    assert store.failed_videos["vid05"] == "decode error: simulated: invalid NAL unit"
    assert not any(k[0] == "vid05" for k in store.keys)
    assert len(store) == 2 * sum(len(VIDEOS[v][0]) for v in OK if v != "vid05")


def test_episode_states_and_available(tmp_path, data_root):
    from geoworld_cli.data.episodes import build_episodes

    run = RunDir(tmp_path / "run")
    run_extract(run, config(data_root))
    store = FeatureStore.open(run.path("extract"))
    ds = store.dataset()
    assert set(ds.videos) == set(VIDEOS)
    assert {v.split for v in ds.videos.values()} <= {"train", "test"}
    episodes = build_episodes(ds, horizon=2, convention="plain")
    avail = store.available(episodes)
    # plain T=2 windows: vid00 2, vid01 1, vid05 2 (vid06 has one step); vid03, vid04 fail
    assert len(avail) == 5 and avail.dropped == 2
    assert set(avail.dropped_videos) == {"vid03", "vid04"}
    states = store.episode_states(avail)
    assert states.shape == (5, 3, 16) and states.dtype == np.float32
    e = avail[0]
    np.testing.assert_array_equal(states[0, 0], store.get(e.video_id, e.segment_indices[0], "pre"))
    np.testing.assert_array_equal(states[0, 2], store.get(e.video_id, e.segment_indices[1], "post"))
    with pytest.raises(MissingFeatures):
        store.episode_states(episodes)
    lengths = store.lengths()
    assert set(lengths) == set(OK) and lengths["vid01"] == pytest.approx(2.5)


def test_parquet_schema_and_metadata(tmp_path, data_root):
    run = RunDir(tmp_path / "run")
    run_extract(run, config(data_root))
    parts = sorted(run.path("extract", "features").glob("part-*.parquet"))
    assert [p.name for p in parts] == [f"part-{k:05d}.parquet" for k in range(4)]
    schema = pq.read_schema(parts[0])
    assert schema.field("feature").type == pa.list_(pa.float32(), 16)
    assert schema.names[:3] == ["video_id", "task_id", "split"]
    meta = json.loads(schema.metadata[b"geoworld"])
    assert meta["encoder"] == {
        "name": "pixels",
        "version": "1",
        "dim": 16,
        "config": {"dim": 16, "seed": 0, "size": 8},
    }
    assert meta["part"] == 0 and meta["observation"] == {"mode": "clip", "frames": 4, "window": 1.0}
    info = json.loads(run.path("extract", "info.json").read_text())
    assert info["encoder"] == meta["encoder"] and info["dim"] == 16
    rec = run.record("extract")
    assert rec["status"] == "done" and rec["result"]["encoder"] == "pixels"
    assert rec["config"]["encoder"] == "pixels"
    fail = pq.read_table(run.path("extract", "failures.parquet"))
    assert fail.schema.names == ["video_id", "task_id", "split", "path", "reason"]
    assert sorted(fail.column("video_id").to_pylist()) == ["vid02", "vid03", "vid04"]
    vids = pq.read_table(run.path("extract", "videos.parquet"))
    assert {"frames", "fps", "duration", "status", "reason"} <= set(vids.schema.names)


def test_feature_store_refuses_incomplete_extracts(tmp_path, data_root):
    from geoworld_cli.errors import RunError

    run = RunDir(tmp_path / "run")
    run_extract(run, config(data_root))
    info_path = run.path("extract", "info.json")
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "format": 99}))
    with pytest.raises(RunError, match="format 99"):
        FeatureStore.open(run.path("extract"))
    info_path.write_text(json.dumps(info))
    run.path("extract", "features", "part-00002.parquet").unlink()
    with pytest.raises(RunError, match="part-00002.parquet: part file missing"):
        FeatureStore.open(run.path("extract"))
    assert run.stage_state("extract")[0] == "stale"
    again = run_extract(run, config(data_root))  # stale outputs: the missing part is redone
    assert again.parts_computed == 1 and again.parts_reused == 3
    assert len(FeatureStore.open(run.path("extract"))) == again.clips


def test_rerun_is_up_to_date_and_config_change_recomputes(tmp_path, data_root):
    run = RunDir(tmp_path / "run")
    first = run_extract(run, config(data_root))
    assert not first.skipped
    again = run_extract(run, config(data_root))
    assert again.skipped and again.parts_computed == 0 and again.videos_ok == 4
    changed = run_extract(run, config(data_root, frames=2))
    assert not changed.skipped and changed.parts_computed == 4
    table = store_table(run.root)
    assert all(len(f) == 2 for f in table.column("frame_indices").to_pylist())


def test_image_mode(tmp_path, data_root):
    run = RunDir(tmp_path / "run")
    res = run_extract(run, config(data_root, obs="image", frames=None, window=None))
    assert res.videos_ok == 4
    table = store_table(run.root)
    rows = table.filter(pa.compute.equal(table["video_id"], "vid00")).to_pylist()
    # pre of segment 0 at 0.2 s -> frame 2; post at 1.0 s -> last frame before: 0.95 s -> 9
    assert rows[0]["frame_indices"] == [2] and rows[1]["frame_indices"] == [9]
    assert FeatureStore.open(run.path("extract")).observation["mode"] == "image"


# ------------------------------------------------------------------ resume and scale-out
def _subprocess_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("GEOWORLD_RUN", None)
    env.update(extra)
    return env


def test_kill_and_resume_equals_uninterrupted(tmp_path, data_root):
    recipe = cli_config_file(tmp_path)
    killed = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "geoworld_cli",
        *cli_args(killed, data_root, "--config", str(recipe)),
    ]
    proc = subprocess.run(
        cmd, env=_subprocess_env(**{KILL_ENV: "2"}), capture_output=True, text=True, cwd=REPO
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    parts = sorted(p.name for p in (killed / "extract" / "features").glob("part-*.parquet"))
    assert parts == ["part-00000.parquet", "part-00001.parquet"]
    assert RunDir(killed).stage_state("extract")[0] == "interrupted"
    # damage: a half-written temp file and a truncated part 1 must be cleaned and redone
    (killed / "extract" / "features" / ".part-00002.parquet.abc.tmp").write_bytes(b"junk")
    p1 = killed / "extract" / "features" / "part-00001.parquet"
    p1.write_bytes(p1.read_bytes()[:100])

    cfg = config(data_root)
    resumed = run_extract(RunDir(killed), cfg)
    assert resumed.parts_computed == 3 and resumed.parts_reused == 1
    assert not list((killed / "extract" / "features").glob(".*"))
    clean = tmp_path / "clean"
    run_extract(RunDir(clean), cfg)
    assert store_table(killed).equals(store_table(clean))
    for name in ("videos.parquet", "failures.parquet"):
        a = pq.read_table(killed / "extract" / name)
        b = pq.read_table(clean / "extract" / name)
        assert a.equals(b), name


def test_two_shards_merge_to_the_single_process_result(tmp_path, data_root):
    recipe = cli_config_file(tmp_path)
    run = tmp_path / "sharded"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "geoworld_cli",
                *cli_args(run, data_root, "--config", str(recipe), "--shard", f"{i}/2", "--json"),
            ],
            env=_subprocess_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )  # fmt: skip
        for i in range(2)
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1] for o in outs]
    results = [json.loads(o[0]) for o in outs]
    assert sorted(r["parts_computed"] for r in results) == [2, 2]
    assert any(r["merged"] for r in results)
    rd = RunDir(run)
    assert rd.record("extract")["status"] == "done"
    assert rd.stage_state("extract")[0] == "up to date"
    for i in range(2):
        assert rd.stage_state(f"extract.shard-{i}-of-2")[0] == "up to date"
    single = tmp_path / "single"
    run_extract(RunDir(single), config(data_root))
    assert store_table(run).equals(store_table(single))
    # the unsharded command now finds everything done
    again = run_extract(rd, config(data_root))
    assert again.skipped


def test_shard_of_an_unfinished_set_does_not_merge(tmp_path, data_root):
    run = RunDir(tmp_path / "run")
    res = run_extract(run, config(data_root, shard="1/3"))
    assert not res.merged and res.parts_computed == 1  # parts 1 of 0..3
    assert run.record("extract") is None
    with pytest.raises(Exception, match="no complete extract"):
        FeatureStore.open(run.path("extract"))
    # finishing the work without --shard reuses the shard's part and merges
    full = run_extract(run, config(data_root))
    assert full.parts_computed == 3 and full.parts_reused == 1
    assert store_table(run.root).num_rows == 2 * sum(len(VIDEOS[v][0]) for v in OK)


# -------------------------------------------------------------------------------- config
def test_config_validation(data_root):
    with pytest.raises(ConfigError, match="data-root"):
        ExtractConfig(dataset="crosstask").validate()
    for bad in ({"frames": 0}, {"window": -1.0}, {"batch_size": 0}, {"shard": "2/2"}):
        with pytest.raises(ConfigError):
            config(data_root, **bad)
    with pytest.raises(ConfigError, match="--encoder-path"):
        config(data_root, encoder="vjepa2")
    assert config(data_root, encoder=None, encoder_path="some/model").encoder == "vjepa2"
    cfg = ExtractConfig(dataset="synthetic", data_root=data_root)
    cfg.validate()
    assert (cfg.encoder, cfg.frames, cfg.window) == ("pixels", 8, 0.5)
    real = ExtractConfig(dataset="crosstask", data_root=data_root, encoder_path="x")
    real.validate()
    assert (real.encoder, real.frames, real.window) == ("vjepa2", 8, 3.0)
    img = ExtractConfig(dataset="coin", data_root=data_root, obs="image", encoder="pixels")
    img.validate()
    assert (img.frames, img.window) == (1, 2.0)


def test_parse_shard(monkeypatch):
    from geoworld_cli.extraction.config import parse_shard

    assert parse_shard("0/1") == (0, 1) and parse_shard("3/4") == (3, 4)
    for bad in ("4/4", "1", "a/b", "-1/2", "0/0"):
        with pytest.raises(ConfigError, match="shard"):
            parse_shard(bad)
    monkeypatch.delenv("RANK", raising=False)
    with pytest.raises(ConfigError, match="RANK and WORLD_SIZE"):
        parse_shard("auto")
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "3")
    assert parse_shard("auto") == (2, 3)


def test_work_id_ignores_shard_and_tracks_config(data_root):
    a = plan_work(config(data_root))
    b = plan_work(config(data_root, shard="0/2"))
    c = plan_work(config(data_root, frames=3))
    assert a.work_id == b.work_id != c.work_id
    assert [len(p) for p in a.parts] == [2, 2, 2, 1]
    assert dataclasses.replace(a.cfg, shard=None) == a.cfg


# ----------------------------------------------------------------------------------- CLI
def test_cli_json_and_human_output(tmp_path, data_root):
    recipe = cli_config_file(tmp_path)
    runner = CliRunner()
    run = tmp_path / "run"
    res = runner.invoke(app, cli_args(run, data_root, "--config", str(recipe), "--json"))
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["videos_ok"] == 4 and out["videos_failed"] == 3 and out["feature_dim"] == 16
    res = runner.invoke(app, cli_args(run, data_root, "--config", str(recipe)))
    assert res.exit_code == 0
    assert "up to date" in res.output and "4 ok, 3 failed" in res.output
    assert "vid04" in res.output  # failures listed in the summary
    bad = runner.invoke(app, cli_args(run, data_root, "--shard", "5/2"))
    assert bad.exit_code == 2 and "shard" in bad.output
    bad = runner.invoke(app, cli_args(run, data_root, "--obs", "movie"))
    assert bad.exit_code == 2 and "--obs" in bad.output


# ------------------------------------------------------------------ with `geoworld synth`
@pytest.fixture(scope="module", params=["crosstask", "coin"])
def synth_root(request, tmp_path_factory) -> Path:
    from geoworld_cli.world.pipeline import run_synth
    from geoworld_cli.world.presets import make_config

    out = tmp_path_factory.mktemp("synth") / request.param
    cfg = make_config(
        overrides={
            "preset": "test",
            "layout": request.param,
            "out": out,
            "videos_per_task": 3,
            "workers": 1,
        }
    )
    run_synth(cfg)
    return out


def test_extract_a_synth_dataset_end_to_end(tmp_path, synth_root):
    from geoworld_cli.data.episodes import build_episodes
    from geoworld_cli.data.loader import load_dataset

    run = RunDir(tmp_path / "run")
    cfg = ExtractConfig(dataset="synthetic", data_root=synth_root, part_videos=4, batch_size=8)
    cfg.validate()
    res = run_extract(run, cfg)
    ds = load_dataset("synthetic", synth_root)
    assert res.split == "pdpp" and not res.notices  # synth writes the PDPP split files
    assert res.videos_ok == res.videos_total == len(ds.videos) and res.videos_failed == 0
    assert res.clips == 2 * ds.num_segments and res.encoder == "pixels"
    store = FeatureStore.open(run.path("extract"))
    assert len(store) == res.clips and store.dim == 256
    stored = store.dataset()
    assert stored == plan_work(cfg).dataset
    assert {v.split for v in stored.videos.values()} == {"train", "test"}
    episodes = build_episodes(stored, horizon=3, convention="pdpp")
    avail = store.available(episodes)
    assert avail.dropped == 0 and len(avail) == len(episodes) > 0
    states = store.episode_states(avail)
    assert states.shape == (len(episodes), 4, 256) and np.isfinite(states).all()
    # different observations get different features (the encoder sees the video)
    assert np.linalg.norm(states[:, 0] - states[:, -1], axis=1).min() > 0
