"""Per-second features for stand-in videos, written as PDPP's S3D files, imported and checked.

    python pipelines/standin_features.py DATA OUT [--run RUN] [--dim 512] [--horizon 3 ...]

DATA is a stand-in dataset (``geoworld synth --from-annotations``, CrossTask or COIN layout).
For every video with a file: decode the frame at the middle of each whole second k (t = k + 0.5
s; L = floor(duration) seconds), encode it with the ``pixels`` encoder (image mode, ``--dim``)
and write the (L, dim) float32 array as PDPP's S3D files do: a pickled dict with
``frames_features`` (protocol 2, as P3IV's files), named ``<task>_<video_id>.npy`` (CrossTask
layout) or ``<Class>_<recipe_type>_<video_id>.npy`` (COIN layout).

With ``--run RUN``: import OUT with ``geoworld extract --encoder precomputed`` into RUN, then
check the store against the features computed here (in memory, not read back): for every
horizon, the pdpp episodes of the store must be the episodes PDPP's loader builds (a direct
transcription of ``process_single`` / the COIN branch: floor/ceil, drop, clip, pad, slide) and
their start / goal vectors must equal PDPP's ``curate_dataset`` (M = 3) on these arrays, bit for
bit. Prints one JSON object with the timings, the peak RSS and the comparison.
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import resource
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def per_second_features(ds, dim: int) -> dict[str, np.ndarray]:
    """Video id -> (L, dim) float32: the pixels encoding of the frame at k + 0.5 s."""
    import torch

    from geoworld_cli.data.observations import time_to_frame
    from geoworld_cli.data.video import open_video
    from geoworld_cli.encoders.registry import get_encoder

    enc = get_encoder("pixels", dim=dim, size=32)
    out: dict[str, np.ndarray] = {}
    for v in ds.videos.values():
        if v.path is None or v.split is None:
            continue
        reader = open_video(v.path, "pyav")  # sequential decoding: faster for 1 frame a second
        try:
            info = reader.info
            seconds = int(math.floor(info.duration))
            if seconds < 1:
                continue
            idx = time_to_frame(np.arange(seconds) + 0.5, info.fps, info.num_frames)
            frames = reader.get_batch(list(idx))  # (L, H, W, 3)
        finally:
            reader.close()
        clips = torch.from_numpy(frames).permute(0, 3, 1, 2).unsqueeze(1)  # (L, 1, 3, H, W)
        out[v.video_id] = enc.encode(clips, "image").numpy().astype(np.float32)
    return out


def file_name(ds, v, coin: bool) -> str:
    if coin:
        cls = "".join(w.capitalize() for w in ds.tasks[v.task_id].name.split())
        return f"{cls}_{v.task_id}_{v.video_id}.npy"
    return f"{v.task_id}_{v.video_id}.npy"


def write_s3d(ds, feats: dict[str, np.ndarray], out: Path, coin: bool) -> int:
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for vid, arr in feats.items():
        v = ds.videos[vid]
        payload = {
            "frames_features": arr,
            "steps_ids": [s.action for s in v.segments],
            "start": [s.start for s in v.segments],
            "end": [s.end for s in v.segments],
            "cls": v.task_id,
        }
        (out / file_name(ds, v, coin)).write_bytes(pickle.dumps(payload, protocol=2))
        n += 1
    return n


def pdpp_episodes(ds, feats, T: int, coin: bool, split: str = "test"):
    """PDPP's json list, transcribed: [(video id, [(start, end, action), ...])]."""
    out = []
    for v in ds.videos.values():
        if v.split != split or v.video_id not in feats or not v.segments:
            continue
        L = len(feats[v.video_id])
        legal = []
        if coin and math.ceil(v.segments[-1].end) > L:
            continue
        if not coin and any(math.floor(s.start) >= L for s in v.segments):
            continue
        for s in v.segments:
            a, e = math.floor(s.start), math.ceil(s.end)
            legal.append((a, e if e < L else L - 1, s.action))
        legal = [legal[0]] * max(0, T - len(legal)) + legal
        out += [(v.video_id, legal[i : i + T]) for i in range(len(legal) - T + 1)]
    return out


def pdpp_curate(images, legal_range, M=3):
    """PDPP's curate_dataset (MCG-NJU/PDPP: dataloader/data_load_mlp.py): start, goal."""
    idx = max(0, legal_range[0][0])
    if idx + M <= len(images):
        start = images[idx : idx + M]
    else:
        start = images[len(images) - M : len(images)]
    end_idx = max(2, legal_range[-1][1])
    goal = images[end_idx - 2 : end_idx + M - 2]
    return np.concatenate(list(start)), np.concatenate(list(goal))


def check(run: Path, ds, feats, horizons, coin: bool) -> dict:
    from geoworld_cli.data.episodes import build_episodes
    from geoworld_cli.data.features import FeatureStore

    store = FeatureStore.open(run / "extract")
    sds = store.dataset()
    report = {}
    for T in horizons:
        kept = store.available(build_episodes(sds, T, "pdpp", split="test"))
        want = pdpp_episodes(ds, feats, T, coin)
        got_lists = [(e.video_id, [a for a in e.actions]) for e in kept]
        lists_equal = got_lists == [(v, [a for *_, a in w]) for v, w in want]
        states = store.episode_states(kept) if kept else np.zeros((0, 2, store.dim))
        diffs = 0
        for (vid, legal), x in zip(want, states, strict=False):
            s, g = pdpp_curate(feats[vid], legal)
            diffs += int(not np.array_equal(x[0], s)) + int(not np.array_equal(x[-1], g))
        report[str(T)] = {
            "episodes_store": len(kept),
            "episodes_pdpp": len(want),
            "lists_equal": lists_equal,
            "start_goal_mismatches": diffs if lists_equal else None,
        }
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--run", type=Path, default=None)
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--horizon", type=int, action="append", default=None)
    args = ap.parse_args()
    from geoworld_cli.data.loader import load_dataset
    from geoworld_cli.data.splits import apply_split, is_coin_layout

    ds = apply_split(load_dataset("synthetic", args.data), "pdpp")
    coin = is_coin_layout(ds)
    t0 = time.time()
    feats = per_second_features(ds, args.dim)
    t1 = time.time()
    files = write_s3d(ds, feats, args.out, coin)
    t2 = time.time()
    result = {
        "videos": len(feats),
        "seconds": int(sum(len(a) for a in feats.values())),
        "features_s": round(t1 - t0, 1),
        "write_s3d_s": round(t2 - t1, 1),
        "files": files,
    }
    if args.run is not None:
        from geoworld_cli.extraction.config import ExtractConfig
        from geoworld_cli.extraction.stage import run_extract
        from geoworld_cli.run import RunDir

        cfg = ExtractConfig(
            dataset="synthetic",
            data_root=args.data,
            split="pdpp",
            encoder="precomputed",
            features_dir=args.out,
            features_format="s3d",
            part_videos=64,
        )
        cfg.validate()
        res = run_extract(RunDir(args.run), cfg, force=True)
        t3 = time.time()
        result.update(
            import_s=round(t3 - t2, 1),
            import_videos_ok=res.videos_ok,
            import_videos_skipped=res.videos_skipped,
            import_videos_failed=res.videos_failed,
            import_dim=res.feature_dim,
        )
        horizons = args.horizon or ([3, 4] if coin else [3, 4, 5, 6])
        result["check"] = check(args.run, ds, feats, horizons, coin)
        result["check_s"] = round(time.time() - t3, 1)
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
