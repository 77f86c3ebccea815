"""``run_synth``: plan, write the layout files, render the videos, record ``synth.json``.

Resumable and idempotent: ``synth.json`` holds the hash of the content-defining config. Into a
folder written with the same hash, a rerun rewrites nothing that is unchanged and renders only
videos whose file is missing (video files appear atomically, so a present file is complete).
A folder that is not empty and holds another config (or no ``synth.json``) is refused unless
``force``, which first deletes what ``geoworld synth`` writes there.

Rendering is per video and depends only on that video's job (its own seed), so a process
pool (``workers``) gives the same bytes as one process.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoworld_cli import __version__
from geoworld_cli.data.synthetic.encode import write_mp4
from geoworld_cli.data.synthetic.presets import DIFFICULTIES, NON_CONTENT_KEYS, SynthConfig
from geoworld_cli.data.synthetic.render import make_geometry, make_look, render_video
from geoworld_cli.data.synthetic.writer import (
    DatasetPlan,
    RenderJob,
    json_bytes,
    layout_files,
    write_files,
    write_if_changed,
)
from geoworld_cli.errors import ConfigError
from geoworld_cli.run.fingerprint import config_hash, path_fingerprint, to_jsonable

MANIFEST = "synth.json"
MANIFEST_FORMAT = "geoworld-synth/1"
#: Names ``geoworld synth`` may write in a dataset folder (removed by ``force``).
OUTPUTS = (
    "videos",
    "annotations",
    "splits",
    "tasks_primary.txt",
    "tasks_related.txt",
    "videos.csv",
    "videos_val.csv",
    "COIN.json",
    "pdpp_train_70.json",
    "pdpp_test_30.json",
    "official_split_ids.json",
    "domain_target_mapping.csv",
    "target_action_mapping.csv",
    "world.json",
    "states.json",
    "README.md",
    MANIFEST,
)

Progress = Callable[[int, int], None]


@dataclass
class SynthResult:
    """What ``geoworld synth`` did. ``seconds`` is this run's wall time; ``videos_per_s`` counts
    the videos rendered in this run (0 when every video was already there)."""

    out: Path
    layout: str
    kind: str
    preset: str
    tasks: int
    actions: int
    videos: int
    rendered: int
    skipped: int
    frames: int
    bytes: int
    video_bytes: int
    seconds: float
    videos_per_s: float
    train_videos: int
    test_videos: int
    segments: int
    config_hash: str
    files_written: int
    anomalies: dict[str, int]


def content_hash(cfg: SynthConfig) -> str:
    """Hash of everything that changes the dataset's bytes (not ``out`` or ``workers``)."""
    values = {k: v for k, v in to_jsonable(cfg).items() if k not in NON_CONTENT_KEYS}
    if cfg.from_annotations is not None:
        source = Path(cfg.from_annotations).resolve()
        values["from_annotations"] = str(source)
        values["source_fingerprint"] = path_fingerprint(source)
    return config_hash(values)


def prepare_output(out: Path, chash: str, force: bool) -> dict | None:
    """Check ``out`` for reuse; return its manifest when it can be resumed, else None."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file; expected a folder for the dataset")
    if not out.exists() or not any(out.iterdir()):
        return None
    manifest = _read_manifest(out)
    if manifest is not None and manifest.get("config_hash") == chash and not force:
        return manifest
    if not force:
        why = (
            f"it was written by another configuration (config hash {manifest.get('config_hash')}"
            f", this one is {chash})"
            if manifest is not None
            else f"it has no {MANIFEST} (not written by geoworld synth)"
        )
        raise ConfigError(
            f"--out {out} is not empty and {why}; pass --force to replace it or choose an "
            "empty folder"
        )
    for name in OUTPUTS:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    return None


def _read_manifest(out: Path) -> dict | None:
    try:
        doc = json.loads((out / MANIFEST).read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return doc if isinstance(doc, dict) and doc.get("format") == MANIFEST_FORMAT else None


def render_job(job: RenderJob) -> tuple[str, int, int]:
    """Render and encode one video; return (video id, frames, bytes). Runs in workers too."""
    params = DIFFICULTIES[job.difficulty]
    rng = np.random.default_rng(np.random.SeedSequence(list(job.seed)))
    geo = make_geometry(job.n_slots, job.size, params.jitter)
    look = make_look(geo, params, rng)
    frames = render_video(job.timeline, geo, look, params, job.fps, rng)
    size = write_mp4(job.path, frames, job.fps, job.crf)
    return job.video_id, int(frames.shape[0]), size


def _render_all(jobs: list[RenderJob], workers: int, progress: Progress | None) -> None:
    total = len(jobs)
    if progress:
        progress(0, total)
    if workers == 1 or total <= 1:
        for i, job in enumerate(jobs, start=1):
            render_job(job)
            if progress:
                progress(i, total)
        return
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(render_job, job) for job in jobs]
        for i, fut in enumerate(as_completed(futures), start=1):
            fut.result()
            if progress:
                progress(i, total)


def make_plan(cfg: SynthConfig) -> DatasetPlan:
    if cfg.from_annotations is not None:
        from geoworld_cli.data.synthetic.stand_in import plan_stand_in

        return plan_stand_in(cfg)
    from geoworld_cli.data.synthetic.procedural import plan_procedural

    return plan_procedural(cfg)


def run_synth(
    cfg: SynthConfig, force: bool = False, progress: Progress | None = None
) -> SynthResult:
    """Write the dataset ``cfg`` describes into ``cfg.out`` (see module docstring).

    Raises ConfigError for an invalid config or a non-empty ``out`` of another config; DataError
    for unreadable ``from_annotations`` files.
    """
    cfg.validate()
    t0 = time.perf_counter()
    out = Path(cfg.out)  # type: ignore[arg-type]
    chash = content_hash(cfg)
    previous = prepare_output(out, chash, force)
    plan = make_plan(cfg)
    out.mkdir(parents=True, exist_ok=True)
    written = write_files(out, layout_files(plan))
    manifest = {
        "format": MANIFEST_FORMAT,
        "config_hash": chash,
        "config": {k: v for k, v in to_jsonable(cfg).items() if k not in NON_CONTENT_KEYS},
        "kind": plan.kind,
        "layout": plan.layout,
        "videos": len(plan.jobs),
        "frames": sum(j.timeline.n_frames for j in plan.jobs),
        "package_version": __version__,
    }
    if previous is None or previous.get("status") != "complete":
        written += write_if_changed(
            out / MANIFEST, json_bytes({**manifest, "status": "incomplete"})
        )
    todo = [j for j in plan.jobs if not j.path.is_file()]
    workers = cfg.workers or (os.cpu_count() or 1)
    _render_all(todo, workers, progress)
    written += write_if_changed(out / MANIFEST, json_bytes({**manifest, "status": "complete"}))
    seconds = time.perf_counter() - t0
    video_bytes = sum(j.path.stat().st_size for j in plan.jobs)
    meta_bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) - video_bytes
    return SynthResult(
        out=out,
        layout=plan.layout,
        kind=plan.kind,
        preset=cfg.preset,
        tasks=len(plan.tasks),
        actions=len(plan.world["actions"]),
        videos=len(plan.jobs),
        rendered=len(todo),
        skipped=len(plan.jobs) - len(todo),
        frames=manifest["frames"],
        bytes=video_bytes + meta_bytes,
        video_bytes=video_bytes,
        seconds=seconds,
        videos_per_s=len(todo) / seconds if todo and seconds > 0 else 0.0,
        train_videos=sum(v.split == "train" for v in plan.videos),
        test_videos=sum(v.split == "test" for v in plan.videos),
        segments=sum(len(v.steps) for v in plan.videos),
        config_hash=chash,
        files_written=written,
        anomalies=dict(plan.anomalies),
    )
