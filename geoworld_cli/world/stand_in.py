"""Stand-in videos for real CrossTask / COIN annotations (``geoworld synth --from-annotations``).

The real episode structure (tasks, step numbers / ids, order, overlaps, relative timing) is
kept; only time is compressed by ``time_scale`` and the pixels are synthetic. Every step class
gets a **glyph**: a (slot, shape, colour, fill) combination, distinct among the classes of each
task; the step's effect draws that glyph in its slot (if the slot already shows it, the glyph
is lifted or put down instead, so every step changes the scene). Each task starts from its own
scene of two grey glyphs, so the first frame tells tasks apart as a real scene would.

Inputs are read with the project's readers (``geoworld_cli.data.crosstask`` / ``coin``), so ids
are exactly theirs: CrossTask merged class ids (first appearance of names), COIN
``int(id) - 1``. Output files are the inputs restricted to the rendered videos, with every time
multiplied by ``time_scale``: CrossTask ``tasks_primary.txt`` (copied), ``videos.csv``,
``annotations/``, ``splits/`` (PDPP lists filtered, action index copied), ``videos_val.csv``;
COIN ``COIN.json`` (only ``database``), ``pdpp_train_70.json`` / ``pdpp_test_30.json``,
``official_split_ids.json`` and the taxonomy CSVs when present beside the input.

Rendering: steps are animated in time order (start, then file order); a step that starts
before the previous one ends is started when it ends (and lasts at least 2 frames). For files
whose rows are in time order without overlaps (most of them), frames at a step's start / end
show exactly the states in ``states.json`` (file order); the others are counted in
``anomalies`` (``render_order_differs``).
"""

from __future__ import annotations

import json
import math
import zlib
from pathlib import Path
from typing import Any

from geoworld_cli import __version__
from geoworld_cli.data.ids import check_id
from geoworld_cli.data.types import ProcedureDataset, Segment
from geoworld_cli.errors import ConfigError, DataError
from geoworld_cli.world.presets import SynthConfig
from geoworld_cli.world.procedural import (
    EFFECTS,
    PRECONDITIONS,
    RENDER_STREAM,
    action_entry,
    rng_for,
    state_space,
)
from geoworld_cli.world.render import Span, Timeline
from geoworld_cli.world.world import (
    COLOURS,
    EMPTY_SLOT,
    SHAPES,
    WORLD_FORMAT,
    Effect,
    State,
    apply_effect,
    initial_state,
    state_to_json,
)
from geoworld_cli.world.writer import (
    DatasetPlan,
    RenderJob,
    TaskInfo,
    VideoInfo,
    csv_bytes,
    format_time,
    json_bytes,
    round_time,
)

GLYPH_STREAM, SCENE_STREAM = 10, 11
TAIL_SECONDS = 1.0  # CrossTask gives no duration: the video ends this long after the last step
_EPS = 1e-6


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


def assign_glyphs(
    num_actions: int, task_actions: dict[str, list[int]], n_slots: int, seed: int
) -> list[Effect]:
    """One glyph effect per class id, distinct among the classes of every task (greedy)."""
    combos = [
        (slot, shape, colour, fill)
        for slot in range(n_slots)
        for shape in range(1, len(SHAPES) + 1)
        for colour in range(1, len(COLOURS))
        for fill in (0, 1)
    ]
    order = rng_for(seed, GLYPH_STREAM).permutation(len(combos))
    combos = [combos[i] for i in order]
    peers: dict[int, set[int]] = {a: set() for a in range(num_actions)}
    for actions in task_actions.values():
        for a in actions:
            peers[a].update(actions)
    chosen: dict[int, int] = {}
    for a in range(num_actions):
        taken = {chosen[b] for b in peers[a] if b in chosen}
        if len(taken) >= len(combos):
            raise ConfigError(
                f"step class {a}: the tasks that use it have more than {len(combos)} step "
                f"classes, more than {n_slots} slots can tell apart; use more --slots"
            )
        k = a % len(combos)
        while k in taken:
            k = (k + 1) % len(combos)
        chosen[a] = k
    return [
        Effect("glyph", combos[k][0], shape=combos[k][1], colour=combos[k][2], fill=combos[k][3])
        for k in (chosen[a] for a in range(num_actions))
    ]


def task_scene(task_index: int, n_slots: int, seed: int) -> State:
    """The task's opening scene: two grey glyphs in two slots (a task signature)."""
    rng = rng_for(seed, SCENE_STREAM, task_index)
    slots = [EMPTY_SLOT] * n_slots
    for s in rng.choice(n_slots, size=min(2, n_slots), replace=False):
        slots[int(s)] = (int(rng.integers(1, len(SHAPES) + 1)), 0, int(rng.integers(0, 2)), 0)
    return initial_state(slots)


def render_spans(
    segments: list[Segment], effects: list[Effect], initial: State, fps: int, scale: float
) -> tuple[list[Span], bool]:
    """Spans in time order (overlaps pushed back); and whether that order is the file order."""
    order = sorted(range(len(segments)), key=lambda i: (segments[i].start, i))
    spans: list[Span] = []
    state = initial
    busy_until = 0
    for j, i in enumerate(order):
        seg = segments[i]
        start = max(busy_until, int(math.floor(max(seg.start, 0.0) * scale * fps + _EPS)))
        end = max(start + 2, int(math.ceil(seg.end * scale * fps - _EPS)))
        if j + 1 < len(order):
            nxt = int(math.floor(max(segments[order[j + 1]].start, 0.0) * scale * fps + _EPS))
            if nxt >= start + 2:
                end = min(end, nxt)
        post = apply_effect(effects[seg.action], state)
        assert post is not None  # glyph effects always apply
        spans.append(Span(start, end, effects[seg.action], state, post))
        state = post
        busy_until = end
    same = order == list(range(len(segments))) and all(
        segments[i].end <= segments[i + 1].start for i in range(len(segments) - 1)
    )
    return spans, same


def plan_stand_in(cfg: SynthConfig) -> DatasetPlan:
    from geoworld_cli.data.loader import annotation_anomalies, load_dataset

    assert cfg.from_annotations is not None
    source = find_source(Path(cfg.from_annotations), cfg.layout)
    ds = load_dataset(cfg.layout, source)
    if not ds.videos:
        raise DataError(source, None, "no annotated video found")
    splits = _splits(ds, cfg.layout, source)
    selected = select_videos(ds, cfg.max_videos, splits)
    actions_of = task_action_sets(ds, cfg.layout, source)
    num_actions = len(ds.vocabulary)
    effects = assign_glyphs(num_actions, actions_of, cfg.slots, cfg.seed)
    task_ids = list(ds.tasks)
    scene = {tid: task_scene(i, cfg.slots, cfg.seed) for i, tid in enumerate(task_ids)}
    scale, fps = cfg.time_scale, cfg.fps
    out_videos = Path(cfg.out) / "videos"  # type: ignore[arg-type]

    videos: list[VideoInfo] = []
    jobs: list[RenderJob] = []
    differs = 0
    for vid in selected:
        v = ds.videos[vid]
        initial = scene[v.task_id]
        states = [initial]
        for seg in v.segments:
            states.append(apply_effect(effects[seg.action], states[-1]))  # type: ignore[arg-type]
        spans, same = render_spans(v.segments, effects, initial, fps, scale)
        differs += not same
        last = max((s.end for s in v.segments), default=0.0) * scale
        duration = v.duration * scale if v.duration else last + TAIL_SECONDS
        n_frames = max(
            int(math.ceil(duration * fps - _EPS)), max((s.end for s in spans), default=0) + 1
        )
        videos.append(
            VideoInfo(
                video_id=vid,
                task_id=v.task_id,
                split=splits.get(vid, "none"),
                steps=[s.step for s in v.segments],
                labels=[ds.vocabulary[s.action] for s in v.segments],
                actions=[s.action for s in v.segments],
                segments=[(s.start * scale, s.end * scale) for s in v.segments],
                duration=n_frames / fps,
                n_frames=n_frames,
                states=states,  # type: ignore[arg-type]
            )
        )
        jobs.append(
            RenderJob(
                video_id=vid,
                path=out_videos / f"{check_id(source, vid, 'video id', vid)}.mp4",
                timeline=Timeline(n_frames, initial, tuple(spans)),
                n_slots=cfg.slots,
                size=cfg.size,
                fps=fps,
                crf=cfg.crf,
                difficulty=cfg.difficulty,
                seed=(cfg.seed, RENDER_STREAM, zlib.crc32(vid.encode("utf-8"))),
            )
        )
    keep = set(selected)
    extra = (
        _crosstask_files(source, ds, keep, scale)
        if cfg.layout == "crosstask"
        else _coin_files(source, keep, scale)
    )
    anomalies = annotation_anomalies([ds.videos[v].segments for v in selected])
    anomalies["render_order_differs"] = differs
    anomalies["videos_in_source"] = len(ds.videos)
    tasks = [
        TaskInfo(
            task_id=tid,
            index=i,
            name=ds.tasks[tid].name,
            domain="",
            url="",
            step_names=list(ds.tasks[tid].steps),
            step_actions=actions_of.get(tid, []),
        )
        for i, tid in enumerate(task_ids)
    ]
    world = _world_document(cfg, source, ds, tasks, effects, scene, anomalies)
    return DatasetPlan(cfg.layout, "stand_in", tasks, videos, world, jobs, extra, anomalies)


def _splits(ds: ProcedureDataset, layout: str, source: Path) -> dict[str, str]:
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


def _crosstask_files(
    source: Path, ds: ProcedureDataset, keep: set[str], scale: float
) -> dict[str, bytes]:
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


def _coin_files(source: Path, keep: set[str], scale: float) -> dict[str, bytes]:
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


def _world_document(
    cfg: SynthConfig,
    source: Path,
    ds: ProcedureDataset,
    tasks: list[TaskInfo],
    effects: list[Effect],
    scene: dict[str, State],
    anomalies: dict[str, int],
) -> dict[str, Any]:
    from geoworld_cli.run.fingerprint import to_jsonable

    convention = (
        "crosstask: action id = merged class id of the CrossTask reader"
        if cfg.layout == "crosstask"
        else "coin: action id = int(annotation id) - 1"
    )
    return {
        "format": WORLD_FORMAT,
        "kind": "stand_in",
        "layout": cfg.layout,
        "action_id_convention": convention,
        "state_space": state_space(cfg.slots, reach=False),
        "operations": {
            "glyph": {"precondition": PRECONDITIONS["glyph"], "effect": EFFECTS["glyph"]}
        },
        "actions": [
            action_entry(a, ds.vocabulary[a], e, ds.vocabulary[a]) for a, e in enumerate(effects)
        ],
        "tasks": [
            {
                "task_id": t.task_id,
                "index": t.index,
                "name": t.name,
                "layout_name": t.name,
                "actions": t.step_actions,
                "step_names": t.step_names,
                "initial_state": state_to_json(scene[t.task_id]),
            }
            for t in tasks
        ],
        "source": {
            "path": str(source.resolve()),
            "time_scale": cfg.time_scale,
            "max_videos": cfg.max_videos,
            "anomalies": anomalies,
        },
        "generator": {
            "package_version": __version__,
            "seed": cfg.seed,
            "config": {k: v for k, v in to_jsonable(cfg).items() if k not in ("out", "workers")},
            "difficulty": to_jsonable(cfg.difficulty_params),
        },
    }
