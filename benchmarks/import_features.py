"""Benchmark of ``geoworld extract --encoder precomputed`` on PDPP-style S3D files.

Writes ``--videos`` feature files of ``--seconds`` x 512 float32 (PDPP's S3D layout: a pickled
dict with ``frames_features``, named ``<task>_<video_id>.npy``) and a CrossTask-layout dataset
with ``--steps`` annotated steps per video, then prints one JSON object:

- ``reference``: videos/s of a bare ``np.load(path, allow_pickle=True)['frames_features']`` loop
  over the same files (what PDPP's loader does, nothing checked, nothing written);
- ``import``: videos/s of the whole extract stage (restricted unpickling, checks, PDPP's
  observation windows, Parquet parts, videos / failures / dataset tables); target >= 200 on 2
  cores;
- ``ratio``: import videos/s / reference videos/s (best of ``--repeats`` interleaved runs);
- ``peak_rss_mb``: peak RSS (VmHWM) of the process that ran the import / the reference, each in
  a fresh process.

The files are read from the page cache (they were just written): on a cold disk both numbers
are bounded by the disk. No assertion: run ``python benchmarks/import_features.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TASK = "1"
STEPS = ["a", "b", "c", "d", "e", "f", "g", "h"]


def write_inputs(root: Path, videos: int, seconds: int, steps: int, dim: int) -> None:
    data, feats = root / "crosstask", root / "features"
    (data / "annotations").mkdir(parents=True)
    feats.mkdir()
    (data / "tasks_primary.txt").write_text(
        f"{TASK}\nBench\nhttp://example.org\n{len(STEPS)}\n{','.join(STEPS)}\n\n"
    )
    rng = np.random.default_rng(0)
    rows = []
    for k in range(videos):
        vid = f"v{k:05d}"
        rows.append(f"{TASK},{vid},http://example.org/{vid}")
        bounds = np.sort(rng.uniform(0, seconds, 2 * steps))
        text = "".join(
            f"{1 + j % len(STEPS)},{bounds[2 * j]:.2f},{bounds[2 * j + 1]:.2f}\n"
            for j in range(steps)
        )
        (data / "annotations" / f"{TASK}_{vid}.csv").write_text(text)
        arr = rng.standard_normal((seconds, dim)).astype(np.float32)
        payload = {"frames_features": arr, "steps_ids": list(range(steps)), "cls": 0}
        (feats / f"{TASK}_{vid}.npy").write_bytes(pickle.dumps(payload, protocol=4))
    (data / "videos.csv").write_text("\n".join(rows) + "\n")


CHILD_REFERENCE = """
import sys, time, numpy as np
from pathlib import Path
files = sorted(Path(sys.argv[1]).iterdir())
t = time.perf_counter()
total = 0
for p in files:
    total += np.load(p, allow_pickle=True)['frames_features'].shape[0]
wall = time.perf_counter() - t
print(wall, total, sys.argv[1])
"""

CHILD_IMPORT = """
import sys, time
from pathlib import Path
from geoworld_cli.extraction.stage import run_extract
from geoworld_cli.extraction.config import ExtractConfig
from geoworld_cli.run import RunDir
root, run = Path(sys.argv[1]), Path(sys.argv[2])
cfg = ExtractConfig(dataset="crosstask", data_root=root / "crosstask", split="none",
                    encoder="precomputed", features_dir=root / "features",
                    features_format="s3d", part_videos=int(sys.argv[3]))
cfg.validate()
t = time.perf_counter()
res = run_extract(RunDir(run), cfg, force=True)
wall = time.perf_counter() - t
print(wall, res.videos_ok, res.clips)
"""


def child(code: str, *args: str) -> tuple[list[str], float]:
    """Run ``code`` in a fresh interpreter; (its last stdout line split, its peak RSS in MB)."""
    wrapper = (
        code
        + "\nfor line in open('/proc/self/status'):\n"
        + "    if line.startswith('VmHWM'): print('HWM', line.split()[1])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", wrapper, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    ).stdout.splitlines()
    hwm = next(float(line.split()[1]) / 1024 for line in out if line.startswith("HWM"))
    result = [line for line in out if not line.startswith("HWM")][-1].split()
    return result, hwm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--videos", type=int, default=1000)
    ap.add_argument("--seconds", type=int, default=180, help="seconds of features per video")
    ap.add_argument("--steps", type=int, default=8, help="annotated steps per video")
    ap.add_argument("--dim", type=int, default=512)
    ap.add_argument("--part-videos", type=int, default=64, help="the recipes use 64")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="geoworld-import-bench-") as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        write_inputs(root, args.videos, args.seconds, args.steps, args.dim)
        write_s = time.perf_counter() - t
        ref_rates, imp_rates, ref_rss, imp_rss = [], [], [], []
        clips = 0
        for r in range(args.repeats):
            (wall, _, _), rss = child(CHILD_REFERENCE, str(root / "features"))
            ref_rates.append(args.videos / float(wall))
            ref_rss.append(rss)
            run = root / f"run{r}"
            (wall, ok, clips_), rss = child(
                CHILD_IMPORT, str(root), str(run), str(args.part_videos)
            )
            assert int(ok) == args.videos, f"only {ok} of {args.videos} videos imported"
            clips = int(clips_)
            imp_rates.append(args.videos / float(wall))
            imp_rss.append(rss)
        size = sum(p.stat().st_size for p in (root / "features").iterdir())
    result = {
        "benchmark": "import_features",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "videos": args.videos,
        "seconds_per_video": args.seconds,
        "dim": args.dim,
        "observations": clips,
        "input_mb": round(size / 2**20, 1),
        "write_inputs_s": round(write_s, 2),
        "reference_videos_per_s": round(max(ref_rates), 1),
        "import_videos_per_s": round(max(imp_rates), 1),
        "import_videos_per_s_all": [round(x, 1) for x in imp_rates],
        "reference_videos_per_s_all": [round(x, 1) for x in ref_rates],
        "ratio": round(max(imp_rates) / max(ref_rates), 3),
        "peak_rss_mb": {"import": round(max(imp_rss), 1), "reference": round(max(ref_rss), 1)},
        "target_videos_per_s": 200,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
