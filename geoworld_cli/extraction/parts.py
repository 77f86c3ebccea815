"""Part-file bookkeeping of the extract: which parts are done, shard folders, the tables.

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
- determinism: encoder batches never cross a part boundary (``pipe.py``), so a part's features
  do not depend on which process computed it, and a resumed or sharded extract equals a single
  uninterrupted one.

The tables (``videos.parquet``, ``failures.parquet``, ``dataset.parquet`` and ``info.json``,
the completion mark) are written from the parts' own metadata (``write_tables``).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

from geoworld_cli.data import features as fs
from geoworld_cli.extraction.config import ExtractConfig
from geoworld_cli.extraction.work import Work
from geoworld_cli.run.artifacts import DATASET_TABLE_FILE, FAILURES_TABLE_FILE, VIDEOS_TABLE_FILE
from geoworld_cli.run.fingerprint import to_jsonable

#: Failed videos listed in the stage result (and the manifest); all are in failures.parquet.
MAX_FAILURES_IN_RESULT = 100


def clean_dir(folder: Path, w: Work) -> None:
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


def remove_parts(folder: Path) -> None:
    """Delete every part file in ``folder`` (``--force``: recompute from scratch)."""
    if folder.is_dir():
        for p in folder.iterdir():
            if fs.part_index(p) is not None:
                p.unlink()


def done_parts(folder: Path, w: Work, wanted: list[int]) -> set[int]:
    return {k for k in wanted if fs.valid_part(folder / fs.part_name(k), w.work_id, k)}


def missing_parts(extract_dir: Path, w: Work) -> list[int]:
    """Parts not yet complete anywhere (features/ or any shard folder)."""
    have = done_parts(extract_dir / fs.FEATURES_DIR, w, list(range(len(w.parts))))
    for d in shard_dirs(extract_dir):
        have |= done_parts(d, w, [k for k in range(len(w.parts)) if k not in have])
    return [k for k in range(len(w.parts)) if k not in have]


def shard_dirs(extract_dir: Path) -> list[Path]:
    root = extract_dir / fs.SHARDS_DIR
    return sorted(p for p in root.iterdir() if p.is_dir()) if root.is_dir() else []


def link_shard_parts(extract_dir: Path, w: Work) -> int:
    """Hard-link (or copy) complete shard parts into features/; returns how many."""
    import shutil

    feat_dir = extract_dir / fs.FEATURES_DIR
    linked = 0
    for k in range(len(w.parts)):
        dst = feat_dir / fs.part_name(k)
        if fs.valid_part(dst, w.work_id, k):
            continue
        for d in shard_dirs(extract_dir):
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


def part_records(folder: Path, w: Work, parts: list[int]) -> list[dict[str, Any]]:
    records: list[dict[str, Any]] = []
    for k in parts:
        meta = fs.valid_part(folder / fs.part_name(k), w.work_id, k)
        if meta is None:
            raise RuntimeError(f"part {k} is missing from {folder}")
        records.extend(meta["videos"])
    return records


def encoder_of(metas: list[dict[str, Any] | None]) -> dict[str, Any]:
    for m in metas:
        if m and m.get("encoder"):
            return m["encoder"]
    return {}


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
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


def write_tables(out: Path, w: Work, records, metas) -> int:
    from geoworld_cli.data.table import save_dataset_table

    written = fs.write_video_table(out / VIDEOS_TABLE_FILE, records)
    written += fs.write_failures_table(out / FAILURES_TABLE_FILE, records)
    save_dataset_table(w.dataset, out / DATASET_TABLE_FILE)
    written += (out / DATASET_TABLE_FILE).stat().st_size
    enc = encoder_of(metas)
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
            "observation": observation_meta(cfg),
            "parts": [fs.part_name(k) for k in range(len(w.parts))],
            "rows": sum(m["rows"] for m in metas if m),
            "config": to_jsonable(dataclasses.replace(cfg, shard=None)),
        },
    )
    return written + (out / fs.INFO_FILE).stat().st_size


def observation_meta(cfg: ExtractConfig) -> dict[str, Any]:
    """The observation block of ``info.json`` (mode, frames, window; or the feature windows)."""
    if cfg.encoder == "precomputed":
        from geoworld_cli.features_import.importer import observation_meta as windows_meta

        return windows_meta(int(cfg.feature_window), cfg.feature_pooling)
    return {"mode": cfg.obs, "frames": cfg.frames, "window": cfg.window}
