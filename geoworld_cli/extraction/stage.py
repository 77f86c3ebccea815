"""The ``extract`` stage: decode observation clips, run the frozen encoder, cache features.

``run_extract(run, cfg)`` reads a dataset (annotations + videos), applies its split, plans a
``pre`` and a ``post`` observation for every annotated step (``data/video.py``), encodes them in
batches and writes the Parquet feature store described in ``data/features.py``.

Work is cut into *parts*: part k holds videos [k·P, (k+1)·P) of the dataset's video order
(P = ``part_videos``). Parts are the unit of

- resume: a part file is written atomically once all of its videos are done, so a rerun after
  a kill (SIGKILL included) skips the parts that exist and carry the same work id;
- scale-out: ``--shard I/N`` computes the parts k with k mod N = I, under its own stage key
  ``extract.shard-I-of-N`` and into ``extract/shards/I-of-N/``; when the last shard finishes
  (or when an unsharded ``extract`` runs) the parts are linked into ``extract/features/`` and the
  tables are written under the stage key ``extract``. With torchrun,
  ``torchrun --nproc-per-node 4 -m geoworld_cli extract ... --shard auto`` takes I and N from
  RANK and WORLD_SIZE;
- determinism: encoder batches never cross a part boundary, so a part's features do not depend
  on which process computed it, and a resumed or sharded extract equals a single uninterrupted
  one.

Decoding and preprocessing run in a background thread, one video ahead of the encoder, so on a
multi-core machine the decoder and the encoder overlap. Per-video problems (missing, corrupt,
truncated or unreadable file, an annotation past the video's end) become rows of
``failures.parquet`` and never stop the extract.

``GEOWORLD_EXTRACT_KILL_AFTER_PARTS=N`` (fault injection for the resume tests): the process
SIGKILLs itself right after writing its N-th part file.
"""

from __future__ import annotations

import collections
import dataclasses
import hashlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from geoworld_cli.data import features as fs
from geoworld_cli.data.types import ProcedureDataset, Video
from geoworld_cli.errors import GeoWorldError, RunBusyError
from geoworld_cli.extraction.config import (
    ExtractConfig,
    parse_shard,
)
from geoworld_cli.run import RunDir, execute_stage
from geoworld_cli.run.artifacts import (
    DATASET_TABLE_FILE,
    FAILURES_TABLE_FILE,
    INFO_FILE,
    VIDEOS_TABLE_FILE,
)
from geoworld_cli.run.fingerprint import config_hash, path_fingerprint, to_jsonable

STAGE = "extract"
KILL_ENV = "GEOWORLD_EXTRACT_KILL_AFTER_PARTS"
#: Decoded frames per ``get_batch`` call (bounds the memory of one decode step).
CHUNK_FRAMES = 64
#: Bytes of decoded frames the decoding thread may hold ahead of the encoder.
PREFETCH_BYTES = 256 * 1024 * 1024

#: Failed videos listed in the stage result (and the manifest); all are in failures.parquet.
MAX_FAILURES_IN_RESULT = 100


class NothingExtracted(GeoWorldError):
    """Every video of the extract failed or was skipped: the stage failed (exit 1)."""

    exit_code = 1


@dataclass
class ExtractResult:
    """What one ``run_extract`` call did (``skipped`` = up to date, nothing recomputed)."""

    key: str
    skipped: bool
    merged: bool
    out: Path
    dataset: str
    split: str
    encoder: str
    encoder_version: str
    feature_dim: int
    videos_total: int
    videos_ok: int
    videos_failed: int
    videos_skipped: int
    clips: int
    parts_total: int
    parts_computed: int
    parts_reused: int
    bytes_written: int
    feature_bytes: int
    wall_s: float
    notices: list[str] = field(default_factory=list)
    failures: list[dict[str, str]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(self)


class Progress(Protocol):
    """Progress sink (the CLI shows a rich bar; the default prints notices to stderr)."""

    def start(self, videos: int, clips: int) -> None: ...

    def advance(self, videos: int, clips: int) -> None: ...

    def notice(self, message: str) -> None: ...


class QuietProgress:
    def start(self, videos: int, clips: int) -> None:
        pass

    def advance(self, videos: int, clips: int) -> None:
        pass

    def notice(self, message: str) -> None:
        sys.stderr.write(f"notice: {message}\n")


# ------------------------------------------------------------------------------ the plan
@dataclass
class Work:
    """The resolved dataset and how its videos are cut into parts."""

    cfg: ExtractConfig
    dataset: ProcedureDataset
    split: str
    videos: list[Video]
    parts: list[list[Video]]
    work_id: str
    notices: list[str]
    #: encoder "precomputed": the feature source, the per-second dimension, the store's encoder
    features: Any = None
    feature_dim: int = 0
    encoder_info: Any = None

    @property
    def num_clips(self) -> int:
        return 2 * sum(len(v.segments) for v in self.videos if v.split is not None)


def resolve_dataset(cfg: ExtractConfig, notices: list[str]) -> tuple[ProcedureDataset, str]:
    """Load the dataset and apply its split (pdpp → random fallback when ``split`` is None)."""
    from geoworld_cli.data import splits
    from geoworld_cli.data.loader import load_dataset

    ds = load_dataset(cfg.dataset, cfg.data_root, vocabulary=cfg.vocabulary)
    split = cfg.split
    if split is None:
        split = "pdpp"
        if not cfg.split_files:
            names = splits.COIN_PDPP if splits.is_coin_layout(ds) else splits.CROSSTASK_PDPP
            folder = splits.annotation_folder(ds)
            absent = [n for n in names if not (folder / n).is_file()]
            if absent:
                split = "random"
                notices.append(
                    f"PDPP split files not found ({', '.join(str(folder / n) for n in absent)}); "
                    f"using the seeded random 70/30 split (seed {cfg.split_seed}); pass "
                    "--split to choose another"
                )
    ds = splits.apply_split(ds, split, split_files=cfg.split_files, seed=cfg.split_seed)
    return ds, split


def plan_work(cfg: ExtractConfig) -> Work:
    notices: list[str] = []
    ds, split = resolve_dataset(cfg, notices)
    videos = list(ds.videos.values())
    parts = [videos[i : i + cfg.part_videos] for i in range(0, len(videos), cfg.part_videos)]
    if cfg.encoder == "precomputed":
        from geoworld_cli.features_import.config import precomputed_work

        source, dim, info = precomputed_work(cfg, ds)
        wid = work_id(cfg, ds, split, source.files)
        return Work(cfg, ds, split, videos, parts, wid, notices, source, dim, info)
    return Work(cfg, ds, split, videos, parts, work_id(cfg, ds, split), notices)


def work_id(
    cfg: ExtractConfig,
    ds: ProcedureDataset,
    split: str,
    feature_files: dict[str, Path] | None = None,
) -> str:
    """Hash of everything a part's content depends on (config minus shard, videos, files;
    ``feature_files``: the per-video feature file in place of the video file)."""
    h = hashlib.sha256()
    h.update(config_hash(dataclasses.replace(cfg, shard=None)).encode())
    h.update(split.encode())
    for v in ds.videos.values():
        segs = [(s.step, s.action, s.start, s.end) for s in v.segments]
        path = v.path if feature_files is None else feature_files.get(v.video_id)
        fp = path_fingerprint(path) if path is not None else "-"
        h.update(json.dumps([v.video_id, v.task_id, v.split, str(path), fp, segs]).encode())
    return h.hexdigest()[:16]


def inputs_of(cfg: ExtractConfig) -> dict[str, Path]:
    inputs = {"data_root": Path(cfg.data_root)}
    for i, p in enumerate(cfg.split_files or []):
        inputs[f"split_file_{i}"] = Path(p)
    if cfg.encoder == "vjepa2" and cfg.encoder_path and Path(cfg.encoder_path).exists():
        inputs["encoder_path"] = Path(cfg.encoder_path)
    if cfg.encoder == "precomputed" and cfg.features_dir is not None:
        inputs["features_dir"] = Path(cfg.features_dir)
    return inputs


# ---------------------------------------------------------------------------- the stage
def run_extract(
    run: RunDir, cfg: ExtractConfig, force: bool = False, progress: Progress | None = None
) -> ExtractResult:
    """Run (or resume) the extract stage; with ``cfg.shard`` only that shard's parts.

    Raises ConfigError/DataError for bad options or dataset files, RunBusyError when another
    process runs the same stage key, StageFailed for anything unexpected.
    """
    progress = progress or QuietProgress()
    started = time.time()
    state: dict[str, Any] = {}

    def work() -> Work:
        if "work" not in state:
            state["work"] = plan_work(cfg)
            for n in state["work"].notices:
                progress.notice(n)
        return state["work"]

    inputs = inputs_of(cfg)
    if cfg.shard is None:
        outcome = execute_stage(
            run,
            STAGE,
            cfg,
            inputs,
            lambda ctx: _full_body(ctx, work(), progress, fresh=force),
            force=force,
        )
        return _result(outcome.key, outcome.skipped, run.path(STAGE), outcome.result, started)

    i, n = parse_shard(cfg.shard)
    key = f"{STAGE}.shard-{i}-of-{n}"
    out_dir = f"{STAGE}/{fs.SHARDS_DIR}/{i}-of-{n}"
    outcome = execute_stage(
        run,
        key,
        cfg,
        inputs,
        lambda ctx: _shard_body(ctx, work(), i, n, progress, fresh=force),
        force=force,
        out_dir=out_dir,
    )
    result = dict(outcome.result)
    merged = False
    w = work()
    missing = _missing_parts(run.path(STAGE), w)
    if not missing:
        merged_cfg = dataclasses.replace(cfg, shard=None)
        try:
            merge = execute_stage(
                run,
                STAGE,
                merged_cfg,
                inputs,
                lambda ctx: _full_body(ctx, w, progress, compute=False),
            )
            result = {**merge.result, "parts_computed": result.get("parts_computed", 0)}
            merged = True
        except RunBusyError:
            progress.notice("another process is merging the extract; it will finish it")
    else:
        progress.notice(
            f"shard {i}/{n} done; {len(missing)} part(s) of other "
            "shards still missing: the last shard to finish merges them"
        )
    res = _result(key, outcome.skipped, run.path(STAGE), result, started)
    res.merged = merged
    return res


def _result(
    key: str, skipped: bool, out: Path, result: dict[str, Any], started: float
) -> ExtractResult:
    names = {f.name for f in dataclasses.fields(ExtractResult)}
    values = {k: v for k, v in result.items() if k in names}
    values.update(key=key, skipped=skipped, out=out, wall_s=round(time.time() - started, 3))
    if skipped:
        values.update(parts_computed=0, bytes_written=0)
    values.setdefault("merged", False)
    return ExtractResult(**values)


def _shard_body(
    ctx, w: Work, i: int, n: int, progress: Progress, fresh: bool = False
) -> dict[str, Any]:
    mine = [k for k in range(len(w.parts)) if k % n == i]
    if fresh:
        _remove_parts(ctx.out)
    computed, written = _compute_missing(ctx.out, w, mine, progress)
    records = _part_records(ctx.out, w, mine)
    summary = _summarise(records)
    enc = _encoder_of([fs.read_part_meta(ctx.out / fs.part_name(k)) for k in mine])
    return {
        **summary,
        "shard": f"{i}/{n}",
        "dataset": w.dataset.name,
        "split": w.split,
        "encoder": enc.get("name", w.cfg.encoder),
        "encoder_version": enc.get("version", ""),
        "feature_dim": enc.get("dim", 0),
        "feature_bytes": sum((ctx.out / fs.part_name(k)).stat().st_size for k in mine),
        "parts_total": len(mine),
        "parts_computed": computed,
        "parts_reused": len(mine) - computed,
        "bytes_written": written,
        "notices": w.notices,
    }


def _full_body(
    ctx, w: Work, progress: Progress, compute: bool = True, fresh: bool = False
) -> dict[str, Any]:
    """Compute the missing parts (all of them when ``fresh``: --force), then merge."""
    out: Path = ctx.out
    # no reader may see a half-updated store: info.json (the completion mark) goes first
    (out / INFO_FILE).unlink(missing_ok=True)
    feat_dir = out / fs.FEATURES_DIR
    feat_dir.mkdir(parents=True, exist_ok=True)
    if fresh:
        _remove_parts(feat_dir)
    _clean_dir(feat_dir, w)
    everything = list(range(len(w.parts)))
    if not fresh:
        _link_shard_parts(out, w)
    computed, written = (0, 0)
    if compute:
        computed, written = _compute_missing(feat_dir, w, everything, progress)
    missing = sorted(set(everything) - _done_parts(feat_dir, w, everything))
    if missing:
        raise RuntimeError(f"parts {missing[:5]} are still missing after the extract")
    records = _part_records(feat_dir, w, everything)
    metas = [fs.read_part_meta(feat_dir / fs.part_name(k)) for k in everything]
    written += _write_tables(out, w, records, metas)
    summary = _summarise(records)
    if summary["videos_total"] and not summary["videos_ok"]:
        first = next((r for r in records if r["status"] != "ok"), {})
        raise NothingExtracted(
            f"no video could be extracted ({summary['videos_failed']} failed, "
            f"{summary['videos_skipped']} skipped; first: {first.get('video_id')}: "
            f"{first.get('reason')}); every reason is in {out / 'failures.parquet'}"
        )
    feature_bytes = sum((feat_dir / fs.part_name(k)).stat().st_size for k in everything)
    enc = _encoder_of(metas)
    return {
        **summary,
        "dataset": w.dataset.name,
        "split": w.split,
        "encoder": enc.get("name", w.cfg.encoder),
        "encoder_version": enc.get("version", ""),
        "feature_dim": enc.get("dim", 0),
        "parts_total": len(everything),
        "parts_computed": computed,
        "parts_reused": len(everything) - computed,
        "bytes_written": written,
        "feature_bytes": feature_bytes,
        "notices": w.notices,
    }


# ------------------------------------------------------------------------ part bookkeeping
def _clean_dir(folder: Path, w: Work) -> None:
    """Remove temp files of killed writers and part files of other work (stale config/data)."""
    for p in folder.iterdir():
        if p.name.startswith(f".{fs.PART_PREFIX}") and p.name.endswith(".tmp"):
            p.unlink(missing_ok=True)
            continue
        k = fs.part_index(p)
        if k is None:
            continue
        if k >= len(w.parts) or fs.valid_part(p, w.work_id, k) is None:
            p.unlink(missing_ok=True)


def _remove_parts(folder: Path) -> None:
    """Delete every part file in ``folder`` (``--force``: recompute from scratch)."""
    if folder.is_dir():
        for p in folder.iterdir():
            if fs.part_index(p) is not None:
                p.unlink()


def _done_parts(folder: Path, w: Work, wanted: list[int]) -> set[int]:
    return {k for k in wanted if fs.valid_part(folder / fs.part_name(k), w.work_id, k)}


def _missing_parts(extract_dir: Path, w: Work) -> list[int]:
    """Parts not yet complete anywhere (features/ or any shard folder)."""
    have = _done_parts(extract_dir / fs.FEATURES_DIR, w, list(range(len(w.parts))))
    for d in _shard_dirs(extract_dir):
        have |= _done_parts(d, w, [k for k in range(len(w.parts)) if k not in have])
    return [k for k in range(len(w.parts)) if k not in have]


def _shard_dirs(extract_dir: Path) -> list[Path]:
    root = extract_dir / fs.SHARDS_DIR
    return sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []


def _link_shard_parts(extract_dir: Path, w: Work) -> int:
    """Hard-link (or copy) complete shard parts into features/; returns how many."""
    import shutil

    feat_dir = extract_dir / fs.FEATURES_DIR
    linked = 0
    for k in range(len(w.parts)):
        dst = feat_dir / fs.part_name(k)
        if fs.valid_part(dst, w.work_id, k):
            continue
        for d in _shard_dirs(extract_dir):
            src = d / fs.part_name(k)
            if fs.valid_part(src, w.work_id, k):
                tmp = feat_dir / f".{fs.part_name(k)}.link.tmp"
                tmp.unlink(missing_ok=True)
                try:
                    os.link(src, tmp)
                except OSError:
                    shutil.copy2(src, tmp)
                os.replace(tmp, dst)
                linked += 1
                break
    return linked


def _part_records(folder: Path, w: Work, parts: list[int]) -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = []
    for k in parts:
        meta = fs.valid_part(folder / fs.part_name(k), w.work_id, k)
        if meta is None:
            raise RuntimeError(f"part {k} is missing from {folder}")
        records.extend(meta["videos"])
    return records


def _encoder_of(metas: list[dict[str, Any] | None]) -> dict[str, Any]:
    for m in metas:
        if m and m.get("encoder"):
            return m["encoder"]
    return {}


def _summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    status = [r["status"] for r in records]
    failures = [
        {"video_id": r["video_id"], "reason": r["reason"]}
        for r in records
        if r["status"] == "failed"
    ]
    return {
        "videos_total": len(records),
        "videos_ok": status.count("ok"),
        "videos_failed": status.count("failed"),
        "videos_skipped": status.count("skipped"),
        "clips": sum(r["clips"] for r in records),
        # the manifest keeps the first ones; failures.parquet has them all
        "failures": failures[:MAX_FAILURES_IN_RESULT],
    }


def _write_tables(out: Path, w: Work, records, metas) -> int:
    from geoworld_cli.data.table import save_dataset_table

    written = fs.write_video_table(out / VIDEOS_TABLE_FILE, records)
    written += fs.write_failures_table(out / FAILURES_TABLE_FILE, records)
    save_dataset_table(w.dataset, out / DATASET_TABLE_FILE)
    written += (out / DATASET_TABLE_FILE).stat().st_size
    enc = _encoder_of(metas)
    cfg = w.cfg
    fs.write_info(
        out,
        {
            "work_id": w.work_id,
            "dataset": w.dataset.name,
            "data_root": str(cfg.data_root),
            "split": w.split,
            "encoder": enc,
            "dim": enc.get("dim", 0),
            "observation": _observation_meta(cfg),
            "parts": [fs.part_name(k) for k in range(len(w.parts))],
            "rows": sum(m["rows"] for m in metas if m),
            "config": to_jsonable(dataclasses.replace(cfg, shard=None)),
        },
    )
    return written + (out / INFO_FILE).stat().st_size


def _observation_meta(cfg: ExtractConfig) -> dict[str, Any]:
    if cfg.encoder == "precomputed":
        from geoworld_cli.features_import.importer import observation_meta

        return observation_meta(int(cfg.feature_window), cfg.feature_pooling)
    return {"mode": cfg.obs, "frames": cfg.frames, "window": cfg.window}


# ---------------------------------------------------------------------------- computing
def _compute_missing(
    folder: Path, w: Work, wanted: list[int], progress: Progress
) -> tuple[int, int]:
    """Compute the parts of ``wanted`` not complete in ``folder``; (parts, bytes) written."""
    folder.mkdir(parents=True, exist_ok=True)
    _clean_dir(folder, w)
    done = _done_parts(folder, w, wanted)
    todo = [k for k in wanted if k not in done]
    total_videos = sum(len(w.parts[k]) for k in wanted)
    total_clips = sum(2 * len(v.segments) for k in wanted for v in w.parts[k] if v.split)
    progress.start(total_videos, total_clips)
    done_videos = sum(len(w.parts[k]) for k in done)
    done_clips = sum(2 * len(v.segments) for k in done for v in w.parts[k] if v.split)
    if done_videos:
        progress.advance(done_videos, done_clips)
    if not todo:
        return 0, 0
    cfg = w.cfg
    if cfg.encoder == "precomputed":
        from geoworld_cli.features_import.importer import import_parts

        info_of, observation = (lambda: w.encoder_info), _observation_meta(cfg)
        produced = import_parts(w, todo, progress)
    else:
        from geoworld_cli.data.video import ObservationSpec
        from geoworld_cli.encoders.registry import get_encoder

        encoder = get_encoder(cfg.encoder, **cfg.encoder_options())
        spec = ObservationSpec(cfg.obs, int(cfg.frames), float(cfg.window))
        info_of, observation = encoder.info, dataclasses.asdict(spec)
        produced = _encode_parts(w, todo, encoder, spec, progress)
    kill_after = int(os.environ.get(KILL_ENV, "0") or 0)
    written = 0
    for n_done, (k, rows, feats, records) in enumerate(produced, start=1):
        info = info_of()
        meta = {
            "format": fs.FORMAT,
            "work_id": w.work_id,
            "part": k,
            "num_parts": len(w.parts),
            "rows": len(feats),
            "encoder": info.to_dict(),
            "observation": observation,
            "videos": records,
        }
        written += fs.write_part(folder / fs.part_name(k), rows, feats, info.dim, meta)
        if kill_after and n_done >= kill_after:
            os.kill(os.getpid(), signal.SIGKILL)
    return len(todo), written


@dataclass
class _Chunk:
    """Decoded observations of one video: ``clips`` (n, T, 3, H, W) uint8 for ``obs``."""

    video_id: str
    obs: list  # list[Observation]
    clips: Any  # torch.Tensor


@dataclass
class _VideoDone:
    record: dict[str, Any]


@dataclass
class _PartDone:
    part: int


class _Pipe:
    """A FIFO between the decoding thread and the encoder, bounded by bytes in flight (one
    item is always let through, however large)."""

    def __init__(self, budget: int):
        self.budget = budget
        self._items: collections.deque = collections.deque()
        self._bytes = 0
        self._cv = threading.Condition()

    def put(self, item: Any, nbytes: int, stop: threading.Event) -> None:
        with self._cv:
            while self._items and self._bytes + nbytes > self.budget and not stop.is_set():
                self._cv.wait(0.1)
            if stop.is_set():
                return
            self._items.append((item, nbytes))
            self._bytes += nbytes
            self._cv.notify_all()

    def get(self) -> Any:
        with self._cv:
            while not self._items:
                self._cv.wait()
            item, nbytes = self._items.popleft()
            self._bytes -= nbytes
            self._cv.notify_all()
            return item


def _encode_parts(w: Work, todo: list[int], encoder, spec, progress: Progress) -> Iterator:
    """Yield (part index, columns, features (N, D), video records) for each part of ``todo``.

    A background thread decodes (``_produce``); this thread preprocesses and embeds, in
    batches of ``batch_size`` observations that never cross a part boundary.
    """
    import torch

    pipe = _Pipe(PREFETCH_BYTES)
    stop = threading.Event()
    producer = threading.Thread(
        target=_produce, args=(w, todo, spec, pipe, stop), daemon=True, name="decode"
    )
    # an encoder cheaper than decoding leaves one core to the decoding thread: torch's worker
    # threads spinning at a barrier while the decoder holds that core slow both down (measured
    # 20x on the pixels encoder's small ops); heavy encoders keep every core
    torch_threads = torch.get_num_threads()
    if encoder.light:
        torch.set_num_threads(max(1, min(torch_threads, (os.cpu_count() or 1) - 1)))
    producer.start()
    try:
        pending: collections.deque = collections.deque()  # (video_id, obs, input) per clip
        vectors: dict[str, dict[tuple[int, str], np.ndarray]] = {}
        records: list[dict[str, Any]] = []

        def flush(limit: int | None) -> None:
            while pending and (limit is None or len(pending) >= limit):
                take = len(pending) if limit is None else limit
                items = [pending.popleft() for _ in range(take)]
                out = encoder.embed(torch.stack([x for _, _, x in items]), spec.mode).numpy()
                for (vid, o, _), vec in zip(items, out, strict=True):
                    vectors.setdefault(vid, {})[(o.segment_index, o.kind)] = vec

        while True:
            item = pipe.get()
            if isinstance(item, BaseException):
                raise item
            if item is None:
                break
            if isinstance(item, _Chunk):
                inputs = encoder.preprocess(item.clips)
                pending.extend((item.video_id, o, x) for o, x in zip(item.obs, inputs, strict=True))
                flush(w.cfg.batch_size)
            elif isinstance(item, _VideoDone):
                records.append(item.record)
                progress.advance(1, item.record["clips"])
            elif isinstance(item, _PartDone):
                flush(None)
                rows, feats = _assemble(w, item.part, records, vectors, encoder)
                yield item.part, rows, feats, records
                records, vectors = [], {}
    finally:
        stop.set()
        producer.join()
        torch.set_num_threads(torch_threads)


def _assemble(w: Work, k: int, records, vectors, encoder) -> tuple[dict[str, list], np.ndarray]:
    """Rows of part ``k`` in canonical order: video order, segment order, pre before post."""
    cols: dict[str, list] = {c: [] for c in fs.FEATURE_COLUMNS if c != "feature"}
    feats: list[np.ndarray] = []
    status = {r["video_id"]: r for r in records}
    name = encoder.info().name
    for v in w.parts[k]:
        rec = status[v.video_id]
        if rec["status"] != "ok":
            continue
        vecs = vectors.get(v.video_id, {})
        for obs in rec.pop("_obs"):
            seg = v.segments[obs.segment_index]
            cols["video_id"].append(v.video_id)
            cols["task_id"].append(v.task_id)
            cols["split"].append(v.split)
            cols["segment_index"].append(obs.segment_index)
            cols["kind"].append(obs.kind)
            cols["step"].append(seg.step)
            cols["action"].append(seg.action)
            cols["t_start"].append(obs.t_start)
            cols["t_end"].append(obs.t_end)
            cols["frame_indices"].append(list(obs.frame_indices))
            cols["encoder"].append(name)
            feats.append(vecs[(obs.segment_index, obs.kind)])
    for rec in records:
        rec.pop("_obs", None)
    dim = encoder.info().dim
    arr = np.stack(feats).astype(np.float32) if feats else np.zeros((0, dim), np.float32)
    return cols, arr


def _produce(w: Work, todo: list[int], spec, pipe: _Pipe, stop: threading.Event) -> None:
    """Decoding thread: for each part, each video → chunks of decoded clips, then markers."""
    try:
        for k in todo:
            for v in w.parts[k]:
                if stop.is_set():
                    return
                rec = _decode_video(v, k, w.cfg, spec, pipe, stop)
                pipe.put(_VideoDone(rec), 0, stop)
            pipe.put(_PartDone(k), 0, stop)
        pipe.put(None, 0, stop)
    except BaseException as e:  # re-raised in the encoding thread
        pipe.put(e, 0, stop)


def _decode_video(v: Video, part: int, cfg: ExtractConfig, spec, pipe: _Pipe, stop):
    """Decode one video's observations into chunks on ``pipe``; returns its record (status,
    reason). A failure after some chunks were sent drops the video: its features are ignored."""
    import torch

    from geoworld_cli.data.video import AnnotationPastEnd, VideoError, open_video, plan_observations

    rec = fs.video_record(v, v.path, part)
    if v.split is None:
        return {**rec, "status": "skipped", "reason": "not in the split (no split label)"}
    if v.path is None:
        root = cfg.data_root
        return {
            **rec,
            "status": "failed",
            "reason": f"missing video: no file for {v.video_id} "
            f"under {root}/videos (looked for .mp4, .webm, .mkv)",
        }
    try:
        reader = open_video(v.path, cfg.backend)
    except VideoError as e:
        return {**rec, "status": "failed", "reason": f"unreadable video: {e}"}
    try:
        info = reader.info
        rec.update(
            frames=info.num_frames,
            fps=info.fps,
            duration=info.duration,
            width=info.width,
            height=info.height,
            backend=info.backend,
        )
        try:
            obs = plan_observations(v, info, spec, cfg.end_tolerance)
        except AnnotationPastEnd as e:
            return {**rec, "status": "failed", "reason": str(e)}
        order = sorted(range(len(obs)), key=lambda j: (obs[j].frame_indices[0], j))
        for group in _chunks([obs[j] for j in order], CHUNK_FRAMES):
            if stop.is_set():
                return rec
            wanted = sorted({i for o in group for i in o.frame_indices})
            try:
                frames = reader.get_batch(wanted)
            except VideoError as e:
                return {
                    **rec,
                    "status": "failed",
                    "reason": f"decode error: {e}",
                    "backend": reader.info.backend,
                }
            pos = {f: j for j, f in enumerate(wanted)}
            clip_idx = np.array([[pos[f] for f in o.frame_indices] for o in group])
            clips = torch.from_numpy(frames[clip_idx]).permute(0, 1, 4, 2, 3)
            pipe.put(_Chunk(v.video_id, group, clips), clips.numel(), stop)
        rec["backend"] = reader.info.backend
        rec["clips"] = len(obs)
        rec["_obs"] = obs
        return rec
    finally:
        reader.close()


def _chunks(obs: list, max_frames: int) -> Iterator[list]:
    """Consecutive groups of observations whose frames add up to at most ``max_frames``
    (a group always holds at least one observation)."""
    group: list = []
    n = 0
    for o in obs:
        f = len(o.frame_indices)
        if group and n + f > max_frames:
            yield group
            group, n = [], 0
        group.append(o)
        n += f
    if group:
        yield group
