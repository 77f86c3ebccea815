"""Benchmark of ``geoworld extract``: decode-only vs. decode + encode throughput, and memory.

Prints one JSON object:

- ``decode_only``: clips/s decoding exactly the frames the extract samples (same videos, same
  observation plan, same chunking), no encoder, nothing written;
- ``pixels``: clips/s of the full extract stage with the built-in ``pixels`` encoder (decode,
  preprocess, encode, Parquet parts, tables);
- ``vjepa2_tiny``: the same with a tiny random V-JEPA 2 (built here, loaded from a folder);
- ``ratio_pixels`` / ``ratio_vjepa2_tiny``: pipeline clips/s divided by decode-only clips/s,
  best of ``--repeats`` interleaved runs (goal for pixels: >= 0.8); ``ratio_pixels_median``
  uses medians (on a shared machine the spread between runs is ±20 %);
- ``memory``: peak RSS (VmHWM) of a fresh process extracting one long video (default 10
  minutes) and one of a tenth of its length, with the same number of steps, for the ``auto``
  backend (decord here) and for PyAV: memory must not grow with the length of the video.

Videos are written here with PyAV (libx264, moving textured frames) in the CrossTask layout.
No assertion on time: run ``python benchmarks/extract.py`` and read the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from geoworld_cli.data.video import decord_available, write_video  # noqa: E402

TASK = "1"
STEPS = ["a", "b", "c", "d"]


def frames(seconds: float, fps: int, size: int, seed: int):
    """Textured frames that move every frame (a realistic amount of inter-frame change)."""
    rng = np.random.default_rng(seed)
    tile = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)
    yy, xx = np.mgrid[0:size, 0:size]
    for i in range(int(seconds * fps)):
        f = np.roll(tile, (i % size, (3 * i) % size), axis=(0, 1))
        f[..., 0] = ((xx + 2 * i) % 256).astype(np.uint8)
        yield f


def write_dataset(root: Path, videos: dict[str, float], steps: int, fps: int, size: int) -> Path:
    """CrossTask layout; each video gets ``steps`` evenly spread segments."""
    (root / "annotations").mkdir(parents=True, exist_ok=True)
    (root / "videos").mkdir(exist_ok=True)
    (root / "tasks_primary.txt").write_text(
        f"{TASK}\nbench\nhttp://example.org\n{len(STEPS)}\n{','.join(STEPS)}\n\n"
    )
    rows = []
    for k, (vid, seconds) in enumerate(videos.items()):
        rows.append(f"{TASK},{vid},http://example.org/{vid}")
        span = seconds / steps
        lines = [
            f"{s % len(STEPS) + 1},{s * span + 0.1 * span:.3f},{(s + 1) * span - 0.1 * span:.3f}"
            for s in range(steps)
        ]
        (root / "annotations" / f"{TASK}_{vid}.csv").write_text("\n".join(lines) + "\n")
        path = root / "videos" / f"{vid}.mp4"
        if not path.exists():
            write_video(path, frames(seconds, fps, size, k), fps=fps, options={"preset": "fast"})
    (root / "videos.csv").write_text("\n".join(rows) + "\n")
    return root


def decode_only(cfg) -> tuple[int, float]:
    """Decode the frames of every planned observation, as the extract does; (clips, seconds)."""
    from geoworld_cli.data.observations import ObservationSpec, plan_observations
    from geoworld_cli.data.video import open_video
    from geoworld_cli.extraction.pipe import CHUNK_FRAMES, _chunks
    from geoworld_cli.extraction.work import plan_work

    work = plan_work(cfg)
    spec = ObservationSpec(cfg.obs, cfg.frames, cfg.window)
    t0 = time.perf_counter()
    clips = 0
    for v in work.videos:
        reader = open_video(v.path, cfg.backend)
        obs = plan_observations(v, reader.info, spec, cfg.end_tolerance)
        order = sorted(obs, key=lambda o: o.frame_indices[0])
        for group in _chunks(order, CHUNK_FRAMES):
            wanted = sorted({i for o in group for i in o.frame_indices})
            frames_ = reader.get_batch(wanted)
            pos = {f: j for j, f in enumerate(wanted)}
            _ = frames_[np.array([[pos[f] for f in o.frame_indices] for o in group])]
        clips += len(obs)
        reader.close()
    return clips, time.perf_counter() - t0


def pipeline(cfg, run_dir: Path) -> tuple[int, float]:
    from geoworld_cli.extraction.stage import run_extract
    from geoworld_cli.run import RunDir

    t0 = time.perf_counter()
    res = run_extract(RunDir(run_dir), cfg, force=True)
    return res.clips, time.perf_counter() - t0


def tiny_vjepa2(folder: Path) -> Path:
    import torch
    from transformers import VJEPA2Config, VJEPA2Model

    torch.manual_seed(0)
    cfg = VJEPA2Config(
        crop_size=64,
        patch_size=16,
        frames_per_clip=8,
        tubelet_size=2,
        hidden_size=64,
        num_attention_heads=4,
        num_hidden_layers=2,
        mlp_ratio=4.0,
        pred_hidden_size=32,
        pred_num_attention_heads=4,
        pred_num_hidden_layers=1,
    )
    VJEPA2Model(cfg).save_pretrained(folder)
    return folder


PEAK_SCRIPT = """
import resource, sys
sys.path.insert(0, {repo!r})
from pathlib import Path
from geoworld_cli.extraction.stage import run_extract
from geoworld_cli.extraction.config import ExtractConfig
from geoworld_cli.run import RunDir
cfg = ExtractConfig(dataset="crosstask", data_root=Path({root!r}), encoder="pixels",
                    split="none", frames=8, window=3.0, backend={backend!r})
cfg.validate()
res = run_extract(RunDir({run!r}), cfg, force=True)
assert res.videos_ok == 1, res.failures
# VmHWM: this process's own peak (ru_maxrss would include the parent's, inherited at fork)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
print(int(hwm[0].split()[1]) if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def peak_rss_mb(root: Path, run: Path, backend: str) -> float:
    code = PEAK_SCRIPT.format(repo=str(REPO), root=str(root), run=str(run), backend=backend)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1024  # KB -> MB on Linux


def _rate(clips: int, seconds: list[float]) -> dict[str, float]:
    best, median = min(seconds), statistics.median(seconds)
    return {
        "clips_per_s": round(clips / best, 1),
        "clips_per_s_median": round(clips / median, 1),
        "seconds": round(best, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--videos", type=int, default=8, help="videos in the throughput set")
    ap.add_argument("--seconds", type=float, default=30.0, help="length of each video")
    ap.add_argument("--steps", type=int, default=8, help="annotated steps per video")
    ap.add_argument("--size", type=int, default=224, help="frame size (square)")
    ap.add_argument("--fps", type=int, default=30)
    ap.add_argument("--frames", type=int, default=8, help="frames per observation")
    ap.add_argument("--long-minutes", type=float, default=10.0, help="0 skips the memory test")
    ap.add_argument("--repeats", type=int, default=3, help="best of N for each measurement")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the videos here")
    args = ap.parse_args()

    from geoworld_cli.extraction.config import ExtractConfig

    work = Path(args.workdir or tempfile.mkdtemp(prefix="geoworld-bench-"))
    t0 = time.perf_counter()
    names = {f"v{k:03d}": args.seconds for k in range(args.videos)}
    root = write_dataset(work / "set", names, args.steps, args.fps, args.size)
    write_s = time.perf_counter() - t0

    def cfg(**kw):
        c = ExtractConfig(
            dataset="crosstask",
            data_root=root,
            split="none",
            frames=args.frames,
            window=3.0,
            **kw,
        )
        c.validate()
        return c

    # interleaved repeats, best of each: load from other processes hits all three alike
    vj = tiny_vjepa2(work / "vjepa2-tiny")
    times: dict[str, list[float]] = {"decode": [], "pixels": [], "vjepa2": []}
    for _ in range(args.repeats):
        clips, t = decode_only(cfg(encoder="pixels"))
        times["decode"].append(t)
        times["pixels"].append(pipeline(cfg(encoder="pixels"), work / "run-pixels")[1])
        vj_cfg = cfg(encoder="vjepa2", encoder_path=str(vj))
        times["vjepa2"].append(pipeline(vj_cfg, work / "run-vjepa2")[1])
    t_dec, t_pix, t_vj = (min(times[k]) for k in ("decode", "pixels", "vjepa2"))
    result = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_1min": round(os.getloadavg()[0], 2),
        },
        "set": {
            "videos": args.videos,
            "seconds": args.seconds,
            "size": args.size,
            "fps": args.fps,
            "steps": args.steps,
            "frames_per_clip": args.frames,
            "clips": clips,
            "write_s": round(write_s, 2),
        },
        "backend": "auto: " + ("decord" if decord_available() else "pyav"),
        "decode_only": _rate(clips, times["decode"]),
        "pixels": _rate(clips, times["pixels"]),
        "vjepa2_tiny": _rate(clips, times["vjepa2"]),
        "ratio_pixels": round(t_dec / t_pix, 3),
        "ratio_vjepa2_tiny": round(t_dec / t_vj, 3),
        "ratio_pixels_median": round(
            statistics.median(times["decode"]) / statistics.median(times["pixels"]), 3
        ),
    }
    if args.long_minutes > 0:
        long_s = args.long_minutes * 60
        mem: dict = {"steps": 30}
        for backend in ("auto", "pyav"):  # auto = decord here (PyAV where decord is missing)
            rows = {}
            for label, seconds in (("short", long_s / 10), ("long", long_s)):
                t0 = time.perf_counter()
                d = write_dataset(work / f"mem-{label}", {label: seconds}, 30, args.fps, args.size)
                write_t = time.perf_counter() - t0
                t0 = time.perf_counter()
                rss = peak_rss_mb(d, work / f"run-mem-{label}", backend)
                rows[label] = {
                    "video_s": seconds,
                    "frames": int(seconds * args.fps),
                    "peak_rss_mb": round(rss, 1),
                    "extract_s": round(time.perf_counter() - t0, 2),
                    "write_s": round(write_t, 2),
                }
            rows["growth_mb"] = round(rows["long"]["peak_rss_mb"] - rows["short"]["peak_rss_mb"], 1)
            mem[backend] = rows
        result["memory"] = mem
    result["self_peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
