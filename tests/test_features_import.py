"""``geoworld extract --encoder precomputed``: formats, safe unpickling, PDPP's indexing,
failures, the store and the episode lists it gives."""

from __future__ import annotations

import json
import math
import pickle
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.data.episodes import build_episodes
from geoworld_cli.data.features import FeatureStore
from geoworld_cli.data.types import Segment
from geoworld_cli.errors import DataError
from geoworld_cli.extraction.config import ExtractConfig
from geoworld_cli.extraction.stage import run_extract
from geoworld_cli.features_import.observations import plan_video, pool
from geoworld_cli.features_import.readers import FeatureFileError, read_feature_file
from geoworld_cli.features_import.safe_pickle import UnsafePickle, safe_loads
from geoworld_cli.run import RunDir

TASK = "100"
STEPS = ["cut", "glue", "paint"]
#: video id -> (segments (step, start, end), seconds of features)
VIDEOS = {
    "v_a1": ([(1, 0.2, 3.5), (2, 4.1, 8.9), (3, 9.0, 11.2)], 12),  # last end ceil 12 -> 11
    "vb": ([(2, 1.0, 2.0)], 9),  # one step: padded episodes
    "vc": ([(3, 10.5, 11.4), (1, 0.0, 1.5)], 11),  # unsorted; start 10 > L-M: last 3 rows
    "vd": ([(1, 0.0, 2.0), (2, 20.0, 25.0)], 12),  # a start past the end: PDPP drops it
    "ve": ([(1, 0.0, 0.6), (2, 0.7, 1.2)], 5),  # ends < 2: goal window from 0
}


def rows_of(vid: str, dim: int = 512) -> np.ndarray:
    seed = sum(map(ord, vid))
    return np.random.default_rng(seed).standard_normal((VIDEOS[vid][1], dim)).astype(np.float32)


def write_s3d_pickle(path: Path, arr: np.ndarray, protocol: int = 2) -> None:
    payload = {"frames_features": arr, "steps_ids": [1, 2], "start": np.float64(0.5), "cls": 3}
    path.write_bytes(pickle.dumps(payload, protocol=protocol))


def make_crosstask(root: Path) -> Path:
    (root / "annotations").mkdir(parents=True)
    (root / "tasks_primary.txt").write_text(
        f"{TASK}\nMake a toy\nhttp://example.org\n{len(STEPS)}\n{','.join(STEPS)}\n\n"
    )
    rows = []
    for vid, (segs, _) in VIDEOS.items():
        rows.append(f"{TASK},{vid},http://example.org/{vid}")
        text = "".join(f"{s},{a},{b}\n" for s, a, b in segs)
        (root / "annotations" / f"{TASK}_{vid}.csv").write_text(text)
    (root / "videos.csv").write_text("\n".join(rows) + "\n")
    return root


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    return make_crosstask(tmp_path_factory.mktemp("ds") / "crosstask")


@pytest.fixture(scope="module")
def s3d_dir(tmp_path_factory) -> Path:
    """PDPP's CrossTask S3D layout, in the three containers PDPP's np.load accepts."""
    d = tmp_path_factory.mktemp("s3d")
    for i, vid in enumerate(VIDEOS):
        arr = rows_of(vid)
        path = d / f"{TASK}_{vid}.npy"
        if i % 3 == 0:
            write_s3d_pickle(path, arr, protocol=2)
        elif i % 3 == 1:
            with open(path, "wb") as f:  # an .npz archive named .npy
                np.savez(f, frames_features=arr, steps_ids=np.array([1, 2]))
        else:
            np.save(path, np.array({"frames_features": arr}, dtype=object), allow_pickle=True)
    return d


def config(data_root: Path, features: Path, **kw) -> ExtractConfig:
    values = dict(
        dataset="crosstask",
        data_root=data_root,
        split="none",
        encoder="precomputed",
        features_dir=features,
        part_videos=2,
    )
    values.update(kw)
    cfg = ExtractConfig(**values)
    cfg.validate()
    return cfg


# ------------------------------------------------------------------------ safe unpickling
class _Payload:
    """Unpickling this calls exec(), which writes the marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('pwned')",))


def test_malicious_pickle_runs_under_np_load_but_not_here(tmp_path):
    marker = tmp_path / "marker.txt"
    evil = tmp_path / "100_evil.npy"
    evil.write_bytes(pickle.dumps({"frames_features": _Payload(marker)}, protocol=2))
    # the payload is live: numpy's own loader runs it
    np.load(evil, allow_pickle=True)
    assert marker.read_text() == "pwned"
    marker.unlink()
    with pytest.raises(FeatureFileError, match=r"100_evil\.npy: refused to unpickle global "):
        read_feature_file(evil, "auto")
    with pytest.raises(UnsafePickle, match=r"(builtins|__builtin__)\.exec"):
        safe_loads(evil.read_bytes())
    # hidden inside an .npy object array and inside an .npz member as well
    np.save(tmp_path / "obj.npy", np.array([_Payload(marker)], dtype=object), allow_pickle=True)
    with pytest.raises(FeatureFileError, match="refused to unpickle"):
        read_feature_file(tmp_path / "obj.npy", "auto")
    with zipfile.ZipFile(tmp_path / "evil.npz", "w") as z:
        z.write(tmp_path / "obj.npy", "frames_features.npy")
    with pytest.raises(FeatureFileError, match="refused to unpickle"):
        read_feature_file(tmp_path / "evil.npz", "s3d")
    assert not marker.exists()


def test_malicious_file_is_a_failure_row_and_the_rest_goes_on(tmp_path, data_root, s3d_dir):
    feats = tmp_path / "feats"
    feats.mkdir()
    for p in s3d_dir.iterdir():
        (feats / p.name).write_bytes(p.read_bytes())
    marker = tmp_path / "marker.txt"
    (feats / f"{TASK}_vb.npy").write_bytes(pickle.dumps({"frames_features": _Payload(marker)}))
    res = run_extract(RunDir(tmp_path / "run"), config(data_root, feats))
    store = FeatureStore.open(tmp_path / "run" / "extract")
    assert (
        "vb" in store.failed_videos
        and "refused to unpickle global builtins.exec" in (store.failed_videos["vb"])
    )
    assert f"{TASK}_vb.npy" in store.failed_videos["vb"]
    assert res.videos_ok == 3 and not marker.exists()


def test_safe_unpickler_reads_numpy_data():
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    for protocol in (0, 2, 4, 5):
        blob = pickle.dumps(
            {"frames_features": arr, "n": [1, 2.5, "x"], "s": np.int64(4)}, protocol
        )
        got = safe_loads(blob)
        np.testing.assert_array_equal(got["frames_features"], arr)
        assert got["n"] == [1, 2.5, "x"] and got["s"] == 4


# --------------------------------------------------------------------------------- formats
def test_formats_are_detected_by_content(tmp_path):
    arr = np.random.default_rng(0).standard_normal((7, 512)).astype(np.float32)
    write_s3d_pickle(tmp_path / "a.npy", arr)
    np.savez(tmp_path / "b.npz", frames_features=arr)
    (tmp_path / "b.npz").rename(tmp_path / "b.pkl")  # names do not matter
    base = np.random.default_rng(1).standard_normal((5, 3200)).astype(np.float32)
    np.save(tmp_path / "c.npy", base)
    from safetensors.numpy import save_file

    save_file({"features": arr[:, :16].copy()}, tmp_path / "d.safetensors")
    got = {p: read_feature_file(tmp_path / p, "auto") for p in ("a.npy", "b.pkl", "c.npy")}
    assert [got[p].source for p in got] == ["s3d:pickle", "s3d:npz", "crosstask:npy"]
    np.testing.assert_array_equal(got["a.npy"].array, arr)
    np.testing.assert_array_equal(got["b.pkl"].array, arr)
    np.testing.assert_array_equal(got["c.npy"].array, base)
    st = read_feature_file(tmp_path / "d.safetensors", "generic")
    assert st.source == "generic:safetensors" and st.array.shape == (7, 16)
    # each named format refuses the others with a hint
    with pytest.raises(FeatureFileError, match="expected a CrossTask release .npy"):
        read_feature_file(tmp_path / "a.npy", "crosstask")
    with pytest.raises(FeatureFileError, match="without a 'frames_features' dict"):
        read_feature_file(tmp_path / "c.npy", "s3d")
    with pytest.raises(FeatureFileError, match="a pickled file"):
        read_feature_file(tmp_path / "a.npy", "generic")
    with pytest.raises(FeatureFileError, match="16-d, the s3d format has 512-d"):
        write_s3d_pickle(tmp_path / "e.npy", arr[:, :16].copy())
        read_feature_file(tmp_path / "e.npy", "s3d")


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (np.zeros(5, np.float32), r"shape \(5,\), expected \(seconds, D\)"),
        (np.zeros((0, 4), np.float32), "empty"),
        (np.array([[1.0, np.nan], [0.0, 1.0], [np.inf, 0]], np.float32), "2 second"),
        (np.array([["a", "b"]]), "expected numbers"),
    ],
)
def test_bad_arrays_give_one_line_reasons(tmp_path, content, reason):
    np.save(tmp_path / "x.npy", content)
    with pytest.raises(FeatureFileError, match=reason) as e:
        read_feature_file(tmp_path / "x.npy", "generic")
    assert "\n" not in str(e.value) and "x.npy" in str(e.value)


def test_garbage_and_truncated_files(tmp_path):
    (tmp_path / "g.npy").write_bytes(b"hello world, not numpy")
    with pytest.raises(FeatureFileError, match="unrecognised first bytes"):
        read_feature_file(tmp_path / "g.npy", "auto")
    write_s3d_pickle(tmp_path / "t.npy", np.zeros((4, 512), np.float32))
    (tmp_path / "t.npy").write_bytes((tmp_path / "t.npy").read_bytes()[:300])
    with pytest.raises(FeatureFileError, match="t.npy: not a readable pickle"):
        read_feature_file(tmp_path / "t.npy", "auto")


# ------------------------------------------------------------------- PDPP's indexing rule
def pdpp_curate(images: np.ndarray, legal_range: list[tuple[int, int]], M: int = 3):
    """A direct transcription of PDPP's ``curate_dataset`` (MCG-NJU/PDPP:
    dataloader/data_load_mlp.py): the observation of each step, then the goal."""
    out = []
    for start_idx, _end in legal_range:
        idx = max(0, start_idx)
        if idx + M <= len(images):
            image_start = images[idx : idx + M]
        else:
            image_start = images[len(images) - M : len(images)]
        out.append(np.concatenate(list(image_start), axis=0))
    end_idx = max(2, legal_range[-1][1])
    out.append(np.concatenate(list(images[end_idx - 2 : end_idx + M - 2]), axis=0))
    return out


def pdpp_legal_range(segs: list[tuple[float, float]], L: int) -> list[tuple[int, int]]:
    """PDPP's ``read_assignment`` + ``process_single`` (floor/ceil, end clipped to L-1)."""
    out = []
    for a, b in segs:
        s, e = math.floor(a), math.ceil(b)
        out.append((s, e if e < L else L - 1))
    return out


def test_observations_match_pdpp_curate_dataset_with_clamping():
    rng = np.random.default_rng(7)
    cases = 0
    for trial in range(300):
        L = int(rng.integers(3, 40))
        n = int(rng.integers(1, 6))
        starts = rng.uniform(0, L + 2, n)  # some past L - M, some past L
        segs = [(float(s), float(s + rng.uniform(0.1, 8))) for s in starts]
        if trial % 10 == 0:
            segs[-1] = (0.0, 0.4)  # end < 2: goal from second 0
        images = rng.standard_normal((L, 4)).astype(np.float32)
        segments = [Segment(1, 0, a, b) for a, b in segs]
        plans = plan_video(segments, L, 3)
        ours = pool(images, plans, 3, "concat")
        legal = pdpp_legal_range(segs, L)
        for i in range(n):
            for j in range(i, n):  # every window of consecutive steps i..j
                want = pdpp_curate(images, legal[i : j + 1])
                for t, k in enumerate(range(i, j + 1)):
                    np.testing.assert_array_equal(ours[2 * k], want[t])  # pre of step k
                np.testing.assert_array_equal(ours[2 * j + 1], want[-1])  # post of last = goal
                cases += 1
    assert cases > 1000
    # mean pooling: the average of the same rows
    mean = pool(images, plans, 3, "mean")
    idx = np.array([p.seconds for p in plans])
    np.testing.assert_allclose(mean, images[idx].mean(axis=1), rtol=1e-6)


def test_observation_clamping_by_hand():
    images = np.arange(10, dtype=np.float32).reshape(10, 1)  # row k holds k
    segs = [Segment(1, 0, 8.5, 9.7), Segment(2, 0, 0.9, 1.2), Segment(3, 0, 3.0, 14.0)]
    plans = plan_video(segs, 10, 3)
    got = [p.seconds for p in plans]
    # 8.5 -> 8, 8+3 > 10: last 3 rows; end ceil(9.7)=10 >= L -> 9, goal [7, 10)
    # 0.9 -> 0: [0, 3); end ceil(1.2)=2: goal [0, 3)
    # 3.0 -> [3, 6); end 14 -> 9: goal [7, 10)
    assert got == [(7, 8, 9), (7, 8, 9), (0, 1, 2), (0, 1, 2), (3, 4, 5), (7, 8, 9)]
    assert pool(images, plans[:1], 3, "concat").tolist() == [[7.0, 8.0, 9.0]]


# ------------------------------------------------------------------ the extract and store
def test_import_store_episodes_equal_pdpp(tmp_path, data_root, s3d_dir):
    res = run_extract(RunDir(tmp_path / "run"), config(data_root, s3d_dir))
    assert (res.videos_total, res.videos_ok, res.videos_skipped, res.videos_failed) == (5, 4, 1, 0)
    assert res.encoder == "precomputed" and res.feature_dim == 1536
    store = FeatureStore.open(tmp_path / "run" / "extract")
    assert store.observation == {
        "mode": "seconds",
        "rule": "pdpp",
        "window": 3,
        "pooling": "concat",
    }
    assert store.lengths() == {v: float(VIDEOS[v][1]) for v in VIDEOS if v != "vd"}
    videos = {r["video_id"]: r for r in store.videos.to_pylist()}
    assert videos["vd"]["status"] == "skipped" and "PDPP drops this video" in videos["vd"]["reason"]
    assert {videos[v]["backend"] for v in ("v_a1", "vb", "vc")} == {
        "s3d:pickle",
        "s3d:npz",
        "s3d:npy-pickle",
    }
    ds = store.dataset()
    all_lengths = {v: float(n) for v, (_, n) in VIDEOS.items()}
    for T in (1, 3, 4):
        kept = store.available(build_episodes(ds, T, "pdpp"))
        want = build_episodes(ds, T, "pdpp", lengths=all_lengths)
        assert [e.episode_id for e in kept] == [e.episode_id for e in want]
        states = store.episode_states(kept)
        for e, x in zip(want, states, strict=True):
            segs = [(s.start, s.end) for s in ds.videos[e.video_id].segments]
            legal = pdpp_legal_range(segs, VIDEOS[e.video_id][1])
            window = [legal[i] for i in e.segment_indices]
            ref = pdpp_curate(rows_of(e.video_id), window)
            np.testing.assert_array_equal(x[0], ref[0])
            np.testing.assert_array_equal(x[-1], ref[-1])
    # a rerun is up to date; touching a file recomputes
    again = run_extract(RunDir(tmp_path / "run"), config(data_root, s3d_dir))
    assert again.skipped


def test_same_store_from_s3d_generic_and_table(tmp_path, data_root, s3d_dir):
    gen = tmp_path / "generic"
    gen.mkdir()
    rows = []
    for vid in VIDEOS:
        np.save(gen / f"{vid}.npy", rows_of(vid))
        rows += [(vid, s, row.tolist()) for s, row in enumerate(rows_of(vid))]
    rows = rows[::-1]  # any row order
    table = pa.table(
        {
            "video_id": [r[0] for r in rows],
            "second": [r[1] for r in rows],
            "feature": pa.array([r[2] for r in rows], pa.list_(pa.float32())),
        }
    )
    pq.write_table(table, tmp_path / "feats.parquet")
    stores = []
    for name, path, fmt in [
        ("s3d", s3d_dir, "s3d"),
        ("gen", gen, "generic"),
        ("tab", tmp_path / "feats.parquet", "auto"),
    ]:
        run_extract(RunDir(tmp_path / name), config(data_root, path, features_format=fmt))
        stores.append(FeatureStore.open(tmp_path / name / "extract"))
    for other in stores[1:]:
        assert other.keys == stores[0].keys
        np.testing.assert_array_equal(other.features, stores[0].features)
    mean = run_extract(
        RunDir(tmp_path / "mean"),
        config(data_root, gen, feature_pooling="mean", feature_window=2),
    )
    assert mean.feature_dim == 512


def test_failures_are_rows_and_the_rest_goes_on(tmp_path, data_root):
    d = tmp_path / "f"
    (d / "sub").mkdir(parents=True)
    np.save(d / "v_a1.npy", rows_of("v_a1", 8))
    np.save(d / "vb.npy", rows_of("vb", 6))  # another dimension
    bad = rows_of("vc", 8)
    bad[3, 2] = np.nan
    np.save(d / "vc.npy", bad)
    np.save(d / f"{TASK}_vd.npy", rows_of("vd", 8))
    np.save(d / "sub" / f"{TASK}_vd.npy", rows_of("vd", 8))  # two candidates: ambiguous
    # ve: no file
    run_extract(RunDir(tmp_path / "run"), config(data_root, d, features_format="generic"))
    store = FeatureStore.open(tmp_path / "run" / "extract")
    fails = store.failed_videos
    assert set(fails) == {"vb", "vc", "vd", "ve"}
    assert "features are 6-d, this import's are 8-d" in fails["vb"]
    assert "NaN or inf (first: second 3)" in fails["vc"]
    assert "several feature files for vd" in fails["vd"]
    assert fails["ve"].startswith("missing feature file: none for ve")
    assert {k[0] for k in store.keys} == {"v_a1"}
    short = tmp_path / "short"
    short.mkdir()
    np.save(short / "vb.npy", np.ones((2, 8), np.float32))
    from geoworld_cli.extraction.stage import NothingExtracted

    with pytest.raises(NothingExtracted, match="no video could be extracted"):
        run_extract(RunDir(tmp_path / "run2"), config(data_root, short))  # every video failed
    rows = pq.read_table(tmp_path / "run2" / "extract" / "failures.parquet").to_pylist()
    fails = {r["video_id"]: r["reason"] for r in rows}
    assert "2 second(s) of features, fewer than the 3" in fails["vb"]


def test_wrong_format_everywhere_is_one_error(tmp_path, data_root, s3d_dir):
    with pytest.raises(DataError, match="none of the 5 feature files could be read as"):
        run_extract(
            RunDir(tmp_path / "run"), config(data_root, s3d_dir, features_format="crosstask")
        )
    assert not (tmp_path / "run" / "extract" / "info.json").exists()
    runner = CliRunner()
    args = ["extract", "--run", str(tmp_path / "r2"), "--dataset", "crosstask"]
    args += ["--data-root", str(data_root), "--split", "none", "--encoder", "precomputed"]
    r = runner.invoke(
        app, [*args, "--features-dir", str(s3d_dir), "--features-format", "crosstask"]
    )
    assert r.exit_code == 2 and "expected a CrossTask release .npy" in r.output
    assert "Traceback" not in r.output
    empty = tmp_path / "empty"
    empty.mkdir()
    r = runner.invoke(app, [*args, "--features-dir", str(empty)])
    assert r.exit_code == 2 and "no feature file matches a video" in r.output
    r = runner.invoke(app, args)
    assert r.exit_code == 2 and "needs --features-dir" in r.output
    r = runner.invoke(app, [*args, "--features-dir", str(s3d_dir), "--feature-window", "0"])
    assert r.exit_code == 2 and "feature_window" in r.output
    r = runner.invoke(app, [*args, "--features-dir", str(s3d_dir), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["videos_ok"] == 4


# ------------------------------------------------------------------------------ real data
def test_real_crosstask_episode_lists_equal_pdpp_rule(tmp_path, shared_data):
    """PDPP's test list videos with generated feature lengths (some too short, some missing):
    the imported store's episodes equal a direct rebuild of PDPP's json lists."""
    from geoworld_cli.data.loader import load_dataset
    from geoworld_cli.data.splits import apply_split

    root = shared_data / "crosstask"
    ds = apply_split(load_dataset("crosstask", root), "pdpp")
    rng = np.random.default_rng(3)
    test = [v for v in ds.videos.values() if v.split == "test"]
    lengths = {}
    rows = {"video_id": [], "second": [], "feature": []}
    for k, v in enumerate(test):
        if k % 50 == 7:
            continue  # no features: PDPP skips it
        last = max(math.ceil(s.end) for s in v.segments)
        L = max(3, last + int(rng.integers(-12, 6)))  # some videos shorter than their steps
        lengths[v.video_id] = L
        rows["video_id"] += [v.video_id] * L
        rows["second"] += list(range(L))
        rows["feature"] += [[float(k), float(s)] for s in range(L)]
    pq.write_table(pa.table(rows), tmp_path / "t.parquet")
    cfg = ExtractConfig(
        dataset="crosstask",
        data_root=root,
        encoder="precomputed",
        features_dir=tmp_path / "t.parquet",
        part_videos=256,
    )
    cfg.validate()
    run_extract(RunDir(tmp_path / "run"), cfg)
    store = FeatureStore.open(tmp_path / "run" / "extract")
    sds = store.dataset()
    action = json.loads((root / "splits/pdpp_action_index.json").read_text())
    for T in (3, 4):
        kept = store.available(build_episodes(sds, T, "pdpp", split="test"))
        # PDPP's __init__: skip videos without a file or with a start >= L, pad, slide
        want = []
        for v in test:
            if v.video_id not in lengths:
                continue
            L = lengths[v.video_id]
            segs = [(s.start, s.end) for s in v.segments]
            if any(math.floor(a) >= L for a, _ in segs):
                continue
            legal = [
                (*r, action[f"{v.task_id}_{s.step}"])
                for r, s in zip(pdpp_legal_range(segs, L), v.segments, strict=True)
            ]
            legal = [legal[0]] * max(0, T - len(legal)) + legal
            want += [(v.video_id, legal[i : i + T]) for i in range(len(legal) - T + 1)]
        got = []
        x = store.episode_states(kept)
        for e, obs in zip(kept, x, strict=True):
            L = lengths[e.video_id]
            ends = [
                min(math.ceil(sds.videos[e.video_id].segments[i].end), L - 1)
                for i in e.segment_indices
            ]
            got.append(
                (
                    e.video_id,
                    [(int(s), en, a) for s, en, a in zip(e.starts, ends, e.actions, strict=True)],
                )
            )
            # the goal's first second is e-2 (row value = second)
            assert obs[-1][1] == max(2, ends[-1]) - 2
        assert got == [(v, [tuple(r) for r in w]) for v, w in want]
        assert len(got) > 2000


# ------------------------------------------------------------- hostile Parquet tables (row 7)
def table_of(vids=("v_a1", "vb"), dim: int = 4, **columns) -> pa.Table:
    """A valid (video_id, second, feature) table of ``vids``; ``columns`` replace columns."""
    rows = [(v, s, row.tolist()) for v in vids for s, row in enumerate(rows_of(v, dim))]
    data = {
        "video_id": pa.array([r[0] for r in rows]),
        "second": pa.array([r[1] for r in rows], pa.int64()),
        "feature": pa.array([r[2] for r in rows], pa.list_(pa.float32())),
    }
    for name, make in columns.items():
        data[name] = make(data[name])
    return pa.table(data)


def with_value(column: pa.Array, row: int, value, typ=None) -> pa.Array:
    values = column.to_pylist()
    values[row] = value
    return pa.array(values, typ or column.type)


def test_null_and_nan_cells_are_failure_rows(tmp_path, data_root):
    n_a1 = VIDEOS["v_a1"][1]  # rows 0..n_a1-1 are v_a1's, then vb's
    cases = {
        "null_second": dict(second=lambda c: with_value(c, 2, None)),
        "nan_second": dict(second=lambda c: with_value(c, 2, math.nan, pa.float64())),
        "null_feature": dict(feature=lambda c: with_value(c, 1, None)),
        "null_in_list": dict(feature=lambda c: with_value(c, 3, [1.0, None, 2.0, 3.0])),
    }
    want = {
        "null_second": "1 row(s) with a null or NaN second",
        "nan_second": "1 row(s) with a null or NaN second",
        "null_feature": "1 row(s) with a null feature list",
        "null_in_list": "NaN or inf (first: second 3)",
    }
    for name, columns in cases.items():
        path = tmp_path / f"{name}.parquet"
        pq.write_table(table_of(**columns), path)
        run_extract(RunDir(tmp_path / name), config(data_root, path))
        store = FeatureStore.open(tmp_path / name / "extract")
        fails = store.failed_videos
        assert want[name] in fails["v_a1"], (name, fails)
        assert "vb" not in fails and {k[0] for k in store.keys} == {"vb"}, name
    assert n_a1 > 3


@pytest.mark.parametrize(
    ("column", "make", "expected"),
    [
        (
            "feature",
            lambda c: pa.array(["x"] * len(c)),
            "column feature: is string, expected a list",
        ),
        (
            "feature",
            lambda c: pa.array([1.0] * len(c)),
            "column feature: is double, expected a list",
        ),
        ("feature", lambda c: pa.array([["a"]] * len(c)), "feature: is list<element: string>"),
        (
            "second",
            lambda c: pa.array(["0"] * len(c)),
            "column second: is string, expected integers",
        ),
        (
            "video_id",
            lambda c: pa.array([1.5] * len(c)),
            "column video_id: is double, expected strings",
        ),
    ],
)
def test_wrong_column_types_are_one_error_naming_the_file(
    tmp_path, data_root, column, make, expected
):
    path = tmp_path / "t.parquet"
    pq.write_table(table_of(**{column: make}), path)
    args = ["extract", "--run", str(tmp_path / "run"), "--dataset", "crosstask"]
    args += ["--data-root", str(data_root), "--split", "none", "--encoder", "precomputed"]
    r = CliRunner().invoke(app, [*args, "--features-dir", str(path)])
    assert r.exit_code == 2, r.output
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}:"), r.output
    assert expected in lines[0]
    assert "Traceback" not in r.output
    assert not (tmp_path / "run" / "extract" / "info.json").exists()


def test_dictionary_encoded_video_ids_are_read(tmp_path, data_root):
    plain = tmp_path / "plain.parquet"
    pq.write_table(table_of(dim=8), plain)
    cat = tmp_path / "cat.parquet"  # how pandas writes a category column
    pq.write_table(table_of(dim=8, video_id=lambda c: c.dictionary_encode()), cat)
    assert pa.types.is_dictionary(pq.read_schema(cat).field("video_id").type)
    stores = []
    for path in (plain, cat):
        run_extract(RunDir(tmp_path / path.stem), config(data_root, path))
        stores.append(FeatureStore.open(tmp_path / path.stem / "extract"))
    assert {k[0] for k in stores[1].keys} == {"v_a1", "vb"}
    assert stores[1].keys == stores[0].keys
    np.testing.assert_array_equal(stores[1].features, stores[0].features)


def test_a_newline_in_a_file_name_gives_one_line(tmp_path, data_root):
    """Row 8: control characters of names are escaped in errors and failure reasons."""
    feats = tmp_path / "fe\nats"
    feats.mkdir()
    (feats / "x\n_v_a1.npy").write_bytes(b"garbage, not numpy")
    args = ["extract", "--run", str(tmp_path / "run"), "--dataset", "crosstask"]
    args += ["--data-root", str(data_root), "--split", "none", "--encoder", "precomputed"]
    runner = CliRunner()
    for where in (feats, tmp_path / "no\nsuch"):
        r = runner.invoke(app, [*args, "--features-dir", str(where)])
        assert r.exit_code == 2, r.output
        lines = [line for line in r.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), r.output
        assert str(where).replace("\n", "\\n") in lines[0]
    np.save(feats / "vb.npy", rows_of("vb", 8))
    r = runner.invoke(app, [*args, "--features-dir", str(feats)])
    assert r.exit_code == 0, r.output
    fails = FeatureStore.open(tmp_path / "run" / "extract").failed_videos
    assert "x\\n_v_a1.npy: not a NumPy" in fails["v_a1"] and "\n" not in fails["v_a1"]


def test_dict_keys_in_a_failure_reason_are_bounded(tmp_path):
    """A dict without features names its keys, each cut short: the reason stays one short line
    (10 keys of 60,000 characters gave a 200 KB reason quoting the file)."""
    path = tmp_path / "100_v_a1.npy"
    path.write_bytes(pickle.dumps({f"k{i}" * 30_000 + "\n": i for i in range(10)}, protocol=2))
    with pytest.raises(FeatureFileError) as e:
        read_feature_file(path, "auto")
    reason = str(e.value)
    assert len(reason) < len(str(path)) + 500 and "\n" not in reason, reason
    assert "no 'frames_features'" in reason and "and 2 more" in reason


def test_npz_member_inflating_past_the_bound_is_refused_before_reading(tmp_path, monkeypatch):
    """An .npz whose member inflates past MAX_MEMBER_BYTES (a 14 MB file can hold a 3 GB
    member of zeros): refused from the zip's declared size before anything is inflated (it
    allocated up to the whole member before). The bound is lowered here to keep the test fast."""
    from geoworld_cli.features_import import readers

    assert readers.MAX_MEMBER_BYTES == 256 << 20
    monkeypatch.setattr(readers, "MAX_MEMBER_BYTES", 1 << 20)
    path = tmp_path / "v_a1.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("frames_features.npy", b"\0" * (2 << 20))
    assert path.stat().st_size < 100_000  # a small file
    with pytest.raises(FeatureFileError, match=r"inflates to 2,097,152 bytes, more than 1,048"):
        read_feature_file(path, "auto")


def test_a_second_past_2_to_the_53_is_a_failure_row(tmp_path, data_root):
    """An int64 second beyond float64's exact range was an Arrow cast error (exit 1)."""
    for name, value in {"huge": 2**62, "min": -(2**63)}.items():
        path = tmp_path / f"{name}.parquet"
        pq.write_table(table_of(second=lambda c, v=value: with_value(c, 2, v)), path)
        run_extract(RunDir(tmp_path / name), config(data_root, path))
        fails = FeatureStore.open(tmp_path / name / "extract").failed_videos
        assert "rows cover seconds" in fails["v_a1"] and "vb" not in fails, fails
