"""The real annotations behind a stand-in dataset (``geoworld synth --from-annotations``):
where they are, which videos to render, their splits and step sets, and the layout files
copied from them.

Inputs are read with the project's readers (``geoworld_cli.data.crosstask`` / ``coin``), so ids
are exactly theirs: CrossTask merged class ids (first appearance of names), COIN
``int(id) - 1``. Output files are the inputs restricted to the rendered videos, with every time
multiplied by ``time_scale``: CrossTask ``tasks_primary.txt`` (copied), ``videos.csv``,
``annotations/``, ``splits/`` (PDPP lists filtered, action index copied), ``videos_val.csv``;
COIN ``COIN.json`` (only ``database``), ``pdpp_train_70.json`` / ``pdpp_test_30.json``,
``official_split_ids.json`` and the taxonomy CSVs when present beside the input.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from geoworld_cli.data.types import ProcedureDataset
from geoworld_cli.errors import DataError
from geoworld_cli.world.writer import csv_bytes, format_time, json_bytes, round_time


def find_source(path: Path, layout: str) -> Path:
    """The dataset root the reader takes: CrossTask folder; COIN JSON file (or its folder)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, None, "--from-annotations path does not exist")
    if layout == "crosstask":
        if not (path.is_dir() and (path / "tasks_primary.txt").is_file()):
            raise DataError(
                path,
                None,
                "not a CrossTask annotation folder: expected tasks_primary.txt, videos.csv and "
                "annotations/ (for COIN annotations pass --layout coin)",
            )
        return path
    if path.is_file():
        return path
    for name in ("COIN.json", "COIN_partial.json"):
        if (path / name).is_file():
            return path / name
    raise DataError(
        path,
        None,
        "not a COIN annotation source: expected a COIN.json-format file or a folder holding "
        "COIN.json (for CrossTask annotations pass --layout crosstask)",
    )


def select_videos(
    ds: ProcedureDataset, max_videos: int | None, splits: dict[str, str] | None = None
) -> list[str]:
    """Video ids to render, in dataset order.

    ``max_videos`` takes them round-robin over tasks; within a task train and test videos
    alternate (by ``splits``), so a small subset still has both splits.
    """
    ids = list(ds.videos)
    if max_videos is None or max_videos >= len(ids):
        return ids
    splits = splits or {}
    by_task: dict[str, list[str]] = {}
    for vid in ids:
        by_task.setdefault(ds.videos[vid].task_id, []).append(vid)
    queues = []
    for vids in by_task.values():
        test = [v for v in vids if splits.get(v) == "test"]
        rest = [v for v in vids if splits.get(v) != "test"]
        mixed = [v for pair in zip(rest, test, strict=False) for v in pair]
        n = min(len(rest), len(test))
        queues.append(mixed + rest[n:] + test[n:])
    chosen: set[str] = set()
    while len(chosen) < max_videos:
        for q in queues:
            if q and len(chosen) < max_videos:
                chosen.add(q.pop(0))
    return [v for v in ids if v in chosen]


def task_action_sets(ds: ProcedureDataset, layout: str, source: Path) -> dict[str, list[int]]:
    """Class ids each task can use: its step list (taxonomy) and every id its videos use."""
    out: dict[str, list[int]] = {}
    if layout == "crosstask":
        index = {name: i for i, name in enumerate(ds.vocabulary)}
        for tid, task in ds.tasks.items():
            out[tid] = list(dict.fromkeys(index[s] for s in task.steps))
    else:
        from geoworld_cli.data.coin import read_taxonomy

        taxonomy = read_taxonomy(source.parent)
        for tid in ds.tasks:
            out[tid] = []
        if taxonomy is not None:
            for action, (target, _) in sorted(taxonomy.actions.items()):
                out.setdefault(str(target), []).append(action - 1)
    for v in ds.videos.values():
        lst = out.setdefault(v.task_id, [])
        for s in v.segments:
            if s.action not in lst:
                lst.append(s.action)
    return out


def read_splits(ds: ProcedureDataset, layout: str, source: Path) -> dict[str, str]:
    """Video id -> "train"/"test" from the PDPP lists (CrossTask) or ``subset`` (COIN)."""
    if layout == "coin":
        return {vid: v.split for vid, v in ds.videos.items() if v.split}
    out: dict[str, str] = {}
    for split in ("train", "test"):
        path = source / "splits" / f"pdpp_{split}_list.json"
        if path.is_file():
            for entry in _load_json(path):
                if isinstance(entry, dict) and "vid" in entry:
                    out[str(entry["vid"])] = split  # test is read last and wins, as in PDPP
    return out


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(path, None, f"cannot read JSON ({e})") from None
    except RecursionError:
        raise DataError(path, None, "JSON nested too deeply") from None


def restricted_crosstask_files(
    source: Path, ds: ProcedureDataset, keep: set[str], scale: float
) -> dict[str, bytes]:
    """The CrossTask layout files of ``source`` restricted to ``keep``, times scaled."""
    import csv

    files = {"tasks_primary.txt": (source / "tasks_primary.txt").read_bytes()}
    for name in ("videos.csv", "videos_val.csv"):
        path = source / name
        if path.is_file():
            with open(path, encoding="utf-8", newline="") as f:
                rows = [r for r in csv.reader(f) if len(r) >= 2 and r[1].strip() in keep]
            files[name] = csv_bytes(rows)
    for vid in keep:
        v = ds.videos[vid]
        text = "".join(
            f"{s.step},{format_time(s.start * scale)},{format_time(s.end * scale)}\n"
            for s in v.segments
        )
        files[f"annotations/{v.task_id}_{vid}.csv"] = text.encode("utf-8")
    splits = source / "splits"
    for name in ("pdpp_train_list.json", "pdpp_test_list.json"):
        if (splits / name).is_file():
            entries = _load_json(splits / name)
            kept = [e for e in entries if isinstance(e, dict) and str(e.get("vid")) in keep]
            files[f"splits/{name}"] = json_bytes(kept, indent=None)
    if (splits / "pdpp_action_index.json").is_file():
        files["splits/pdpp_action_index.json"] = (splits / "pdpp_action_index.json").read_bytes()
    return files


def _scale_entry(entry: dict[str, Any], scale: float) -> dict[str, Any]:
    out = dict(entry)
    for key in ("start", "end", "duration"):
        if isinstance(out.get(key), int | float) and not isinstance(out.get(key), bool):
            out[key] = round_time(out[key] * scale)
    out["annotation"] = [
        {**a, "segment": [round_time(a["segment"][0] * scale), round_time(a["segment"][1] * scale)]}
        for a in entry.get("annotation", [])
    ]
    return out


def restricted_coin_files(source: Path, keep: set[str], scale: float) -> dict[str, bytes]:
    """The COIN layout files of ``source`` restricted to ``keep``, times scaled."""
    db = _load_json(source)["database"]
    database = {vid: _scale_entry(e, scale) for vid, e in db.items() if vid in keep}
    files = {"COIN.json": json_bytes({"database": database}, indent=None)}
    folder = source.parent
    for name in ("pdpp_train_70.json", "pdpp_test_30.json"):
        if (folder / name).is_file():
            kept = []
            for entry in _load_json(folder / name):
                if isinstance(entry, dict) and len(entry) == 1:
                    ((vid, body),) = entry.items()
                    if vid in keep:
                        kept.append({vid: _scale_entry(body, scale)})
            files[name] = json_bytes(kept, indent=None)
    if (folder / "official_split_ids.json").is_file():
        doc = _load_json(folder / "official_split_ids.json")
        if isinstance(doc, dict):
            files["official_split_ids.json"] = json_bytes(
                {k: [v for v in vs if v in keep] for k, vs in doc.items() if isinstance(vs, list)},
                indent=None,
            )
    for name in ("domain_target_mapping.csv", "target_action_mapping.csv"):
        if (folder / name).is_file():
            files[name] = (folder / name).read_bytes()
    return files
