"""Stand-in videos for real CrossTask / COIN annotations (``geoworld synth --from-annotations``).

The real episode structure (tasks, step numbers / ids, order, overlaps, relative timing) is
kept; only time is compressed by ``time_scale`` and the pixels are synthetic. Every step class
gets a **glyph**: a (slot, shape, colour, fill) combination, distinct among the classes of each
task; the step's effect draws that glyph in its slot (if the slot already shows it, the glyph
is lifted or put down instead, so every step changes the scene). Each task starts from its own
scene of two grey glyphs, so the first frame tells tasks apart as a real scene would. What is
read from the real annotations, and the layout files copied from them: :mod:`.stand_in_source`.
The glyphs are drawn under the realistic nuisance of ``--nuisance`` (:mod:`.nuisance`; the
stand-in's default is the calibrated ``presets.STAND_IN_NUISANCE``), so a step class does not
look the same in two videos; ``--nuisance 0`` renders the clean stand-in of releases before.

Rendering: steps are animated in time order (start, then file order); a step that starts
before the previous one ends is started when it ends (and lasts at least 2 frames). For files
whose rows are in time order without overlaps (most of them), frames at a step's start / end
show exactly the states in ``states.json`` (file order); the others are counted in
``anomalies`` (``render_order_differs``).
"""

from __future__ import annotations

import math
import zlib
from pathlib import Path
from typing import Any

from geoworld_cli import __version__
from geoworld_cli.data.ids import check_id
from geoworld_cli.data.types import ProcedureDataset, Segment
from geoworld_cli.errors import ConfigError, DataError
from geoworld_cli.world.presets import SynthConfig, content_values
from geoworld_cli.world.procedural import (
    EFFECTS,
    PRECONDITIONS,
    RENDER_STREAM,
    action_entry,
    rng_for,
    state_space,
)
from geoworld_cli.world.stand_in_source import (
    find_source,
    read_splits,
    restricted_coin_files,
    restricted_crosstask_files,
    select_videos,
    task_action_sets,
)
from geoworld_cli.world.timeline import Span, Timeline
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
)

GLYPH_STREAM, SCENE_STREAM = 10, 11
TAIL_SECONDS = 1.0  # CrossTask gives no duration: the video ends this long after the last step
_EPS = 1e-6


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


def task_scene(task_index: int, n_slots: int, seed: int, marks: int = 0) -> State:
    """The task's opening scene: two grey glyphs in two slots (a task signature), and an
    empty board of ``marks`` order marks."""
    rng = rng_for(seed, SCENE_STREAM, task_index)
    slots = [EMPTY_SLOT] * n_slots
    for s in rng.choice(n_slots, size=min(2, n_slots), replace=False):
        slots[int(s)] = (int(rng.integers(1, len(SHAPES) + 1)), 0, int(rng.integers(0, 2)), 0)
    return initial_state(slots, marks)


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
    from geoworld_cli.data.loader import load_dataset
    from geoworld_cli.data.segments import annotation_anomalies

    assert cfg.from_annotations is not None
    source = find_source(Path(cfg.from_annotations), cfg.layout)
    ds = load_dataset(cfg.layout, source)
    if not ds.videos:
        raise DataError(source, None, "no annotated video found")
    splits = read_splits(ds, cfg.layout, source)
    selected = select_videos(ds, cfg.max_videos, splits)
    actions_of = task_action_sets(ds, cfg.layout, source)
    num_actions = len(ds.vocabulary)
    effects = assign_glyphs(num_actions, actions_of, cfg.slots, cfg.seed)
    task_ids = list(ds.tasks)
    scene = {
        tid: task_scene(i, cfg.slots, cfg.seed, cfg.order_mark_count)
        for i, tid in enumerate(task_ids)
    }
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
        restricted_crosstask_files(source, ds, keep, scale)
        if cfg.layout == "crosstask"
        else restricted_coin_files(source, keep, scale)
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
            "config": content_values(cfg),
            "difficulty": to_jsonable(cfg.difficulty_params),
        },
    }
