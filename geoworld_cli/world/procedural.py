"""Plan a procedural dataset: world, task grammars, per-video sequences, timelines, splits.

Everything here is cheap and deterministic for a seed; rendering happens later from the
:class:`~geoworld_cli.world.writer.RenderJob` list. Random streams are independent
``SeedSequence([seed, stream, ...])`` children, so changing e.g. the number of videos of a
task does not change the grammar, and a video's pixels depend only on its own job.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from geoworld_cli import __version__
from geoworld_cli.errors import ConfigError
from geoworld_cli.run.fingerprint import to_jsonable
from geoworld_cli.world.catalog import Catalog, build_catalog
from geoworld_cli.world.grammar import TaskGrammar
from geoworld_cli.world.presets import SynthConfig, content_values
from geoworld_cli.world.state_graph import state_graph_report
from geoworld_cli.world.tasks import DEFAULT_HIERARCHY, generate_tasks, vary_initial
from geoworld_cli.world.templates import TEMPLATES
from geoworld_cli.world.timeline import Span, Timeline, schedule
from geoworld_cli.world.world import (
    COLOURS,
    FIELDS,
    KINDS,
    SHAPES,
    WORLD_FORMAT,
    Effect,
    apply_effect,
    grid_neighbours,
    slot_grid,
    state_to_json,
    with_marks,
)
from geoworld_cli.world.writer import (
    DatasetPlan,
    RenderJob,
    TaskInfo,
    VideoInfo,
    ceil_time,
    coin_class_name,
    round_time,
)

WORLD_STREAM, SAMPLE_STREAM, RENDER_STREAM, SPLIT_STREAM = 0, 1, 2, 3
TASK_ID_BASE = 10001

PRECONDITIONS = {
    "place": "the slot is empty",
    "paint": "the slot holds a shape of another colour",
    "fill": "the slot holds an outline shape",
    "lift": "the slot holds a shape that is down",
    "lower": "the slot holds a raised shape",
    "move": "the slot holds a shape and the destination, a neighbour, is empty",
    "remove": "the slot holds a shape",
    "cover": "the slot holds a shape",
    "glyph": "always",
}
REACH_RULE = (
    "an action on slot s needs the hand at rest (-1) or at a slot h with s in reach[h]; a move's "
    "destination must be in reach[s]; afterwards the hand is at s (after a move: at the "
    "destination)"
)
EFFECTS = {
    "place": "the slot gets the shape: grey, outline, down",
    "paint": "the shape takes the colour",
    "fill": "the shape becomes solid",
    "lift": "the shape is raised",
    "lower": "the shape is put down",
    "move": "the shape (all its attributes) goes to the destination; the slot is empty",
    "remove": "the slot becomes empty",
    "cover": "a lid covers the slot; what was under it is forgotten",
    "glyph": "the slot shows the glyph (down); if it already did, raised toggles",
}


def rng_for(seed: int, *stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, *stream]))


def state_space(n_slots: int, reach: bool) -> dict:
    """The ``state_space`` object of world.json; ``reach`` limits the hand to neighbours."""
    rows, cols, names = slot_grid(n_slots)
    return {
        "slots": [
            {"index": i, "name": n, "row": i // cols, "col": i % cols} for i, n in enumerate(names)
        ],
        "grid": {"rows": rows, "cols": cols, "row_0": "front (bottom of the frame)"},
        "reach": [sorted(r) for r in grid_neighbours(n_slots)] if reach else None,
        "fields": list(FIELDS),
        "kinds": list(KINDS),
        "colours": list(COLOURS),
        "fills": ["outline", "solid"],
        "raised": ["down", "up"],
        "description": "a state is {slots: one [kind, colour, fill, raised] list per slot, "
        "hand: the slot the hand last worked on, -1 at rest}; empty and covered slots have "
        "colour = fill = raised = 0; reach[h] lists the slots the hand at h can work on "
        "(null: any slot)",
    }


def action_entry(aid: int, name: str, effect: Effect, key: str) -> dict:
    return {
        "id": aid,
        "name": name,
        "key": key,
        "effect": effect.to_json(),
        "precondition": PRECONDITIONS[effect.op],
        "result": EFFECTS[effect.op],
    }


def _layout_ids(
    tasks: list[TaskGrammar], layout: str
) -> tuple[list[dict[int, int]], list[list[int]]]:
    """Per task: catalog id -> dataset class id, and the class ids of its step list.

    CrossTask: merged ids, the first appearance of a name over the tasks' step lists.
    COIN: task-specific ids, consecutive over tasks (COIN id = class id + 1).
    """
    maps: list[dict[int, int]] = []
    merged: dict[int, int] = {}
    offset = 0
    for t in tasks:
        steps = t.step_list()
        if layout == "crosstask":
            for a in steps:
                merged.setdefault(a, len(merged))
            maps.append({a: merged[a] for a in steps})
        else:
            maps.append({a: offset + k for k, a in enumerate(steps)})
            offset += len(steps)
    return maps, [[m[a] for a in t.step_list()] for m, t in zip(maps, tasks, strict=True)]


def _task_id(layout: str, index: int) -> str:
    return str(TASK_ID_BASE + index) if layout == "crosstask" else str(index)


def _split(n: int, fraction: float, rng: np.random.Generator) -> list[str]:
    n_test = (
        0 if n < 2 or fraction <= 0 else min(n - 1, max(1, int(math.floor(fraction * n + 0.5))))
    )
    order = rng.permutation(n)
    labels = ["train"] * n
    for i in order[:n_test]:
        labels[int(i)] = "test"
    return labels


def plan_procedural(cfg: SynthConfig) -> DatasetPlan:
    """Generate the world and every video's annotation, true states and render job."""
    params = cfg.difficulty_params
    catalog = build_catalog(cfg.slots)
    grammars = generate_tasks(
        cfg.tasks,
        cfg.steps_per_task,
        catalog,
        params,
        rng_for(cfg.seed, WORLD_STREAM),
        hierarchy=cfg.hierarchy,
    )
    empty = [g.name for g in grammars if not g.step_list()]
    if empty:
        raise ConfigError(
            f"could not build a procedure for task {empty[0]!r} with {cfg.slots} slots; "
            "use more --slots"
        )
    maps, step_ids = _layout_ids(grammars, cfg.layout)
    tasks: list[TaskInfo] = []
    for g, ids in zip(grammars, step_ids, strict=True):
        tid = _task_id(cfg.layout, g.index)
        tasks.append(
            TaskInfo(
                task_id=tid,
                index=g.index,
                name=g.name,
                domain=g.family_name,
                url=f"synthetic://geoworld/task/{tid}",
                step_names=[catalog.names[a] for a in g.step_list()],
                step_actions=ids,
            )
        )

    videos: list[VideoInfo] = []
    jobs: list[RenderJob] = []
    videos_dir = Path(cfg.out) / "videos"
    for g, task, amap in zip(grammars, tasks, maps, strict=True):
        splits = _split(
            cfg.videos_per_task, cfg.test_fraction, rng_for(cfg.seed, SPLIT_STREAM, g.index)
        )
        step_number = {a: k for k, a in enumerate(g.step_list(), start=1)}
        for k in range(cfg.videos_per_task):
            vid = f"t{g.index + 1:02d}v{k + 1:04d}"
            rng = rng_for(cfg.seed, SAMPLE_STREAM, g.index, k)
            seq = g.sample(rng)
            for _ in range(20):  # a grammar of optional steps only could expand to nothing
                if seq:
                    break
                seq = g.sample(rng)
            if not seq:  # take every optional step
                seq = [a for n in g.nodes() for a in n.alternatives()[-1]]
            initial = (
                vary_initial(g, seq, catalog, rng, params.clutter)
                if params.initial_variation
                else g.initial
            )
            initial = with_marks(initial, cfg.order_mark_count)
            frames, n_frames = schedule(len(seq), cfg.fps, cfg.step_seconds, cfg.gap_seconds, rng)
            states = [initial]
            spans = []
            for (start, end), a in zip(frames, seq, strict=True):
                nxt = apply_effect(catalog.effects[a], states[-1], catalog.reach)
                assert nxt is not None, "grammar produced an inapplicable step"
                spans.append(Span(start, end, catalog.effects[a], states[-1], nxt))
                states.append(nxt)
            if cfg.layout == "crosstask":
                steps = [step_number[a] for a in seq]
            else:
                steps = [amap[a] + 1 for a in seq]
            videos.append(
                VideoInfo(
                    video_id=vid,
                    task_id=task.task_id,
                    split=splits[k],
                    steps=steps,
                    labels=[catalog.names[a] for a in seq],
                    actions=[amap[a] for a in seq],
                    segments=[(ceil_time(s / cfg.fps), round_time(e / cfg.fps)) for s, e in frames],
                    duration=round_time(n_frames / cfg.fps),
                    n_frames=n_frames,
                    states=states,
                    url=f"videos/{vid}.mp4",
                )
            )
            jobs.append(
                RenderJob(
                    video_id=vid,
                    path=videos_dir / f"{vid}.mp4",
                    timeline=Timeline(n_frames, initial, tuple(spans)),
                    n_slots=cfg.slots,
                    size=cfg.size,
                    fps=cfg.fps,
                    crf=cfg.crf,
                    difficulty=cfg.difficulty,
                    seed=(cfg.seed, RENDER_STREAM, g.index, k),
                )
            )
    world = _world_document(cfg, catalog, grammars, tasks, maps)
    if cfg.hierarchy != DEFAULT_HIERARCHY:  # the default world.json stays as it was
        world["state_graph"] = state_graph_report(world)
    return DatasetPlan(cfg.layout, "procedural", tasks, videos, world, jobs)


def _world_document(
    cfg: SynthConfig,
    catalog: Catalog,
    grammars: list[TaskGrammar],
    tasks: list[TaskInfo],
    maps: list[dict[int, int]],
) -> dict:
    actions: dict[int, dict] = {}
    for m in maps:
        for cat_id, aid in m.items():
            name = catalog.names[cat_id]
            actions.setdefault(aid, action_entry(aid, name, catalog.effects[cat_id], name))
    names_by_id = {aid: a["name"] for aid, a in actions.items()}
    task_docs = []
    for g, t, m in zip(grammars, tasks, maps, strict=True):
        remapped = g.remap(m)
        task_docs.append(
            {
                "task_id": t.task_id,
                "index": t.index,
                "name": t.name,
                "layout_name": t.name if cfg.layout == "crosstask" else coin_class_name(t.name),
                "family": g.family,
                "family_name": g.family_name,
                "actions": t.step_actions,
                "step_names": t.step_names,
                "initial_state": state_to_json(with_marks(g.initial, cfg.order_mark_count)),
                "initial_variation": cfg.difficulty_params.initial_variation,
                "shared_prefix_macros": g.prefix,
                "num_expansions": g.num_sequences(),
                "grammar": [
                    {"name": mac.name, "nodes": [n.to_json(names_by_id) for n in mac.nodes]}
                    for mac in remapped.macros
                ],
            }
        )
    convention = (
        "crosstask: action id = merged class id (first appearance of the step name in "
        "tasks_primary.txt order; = splits/pdpp_action_index.json)"
        if cfg.layout == "crosstask"
        else "coin: action id = int(annotation id) - 1; ids are task-specific and actions with "
        "the same key have the same effect"
    )
    return {
        "format": WORLD_FORMAT,
        "kind": "procedural",
        "layout": cfg.layout,
        "action_id_convention": convention,
        "state_space": state_space(cfg.slots, reach=True),
        "operations": {
            op: {"precondition": PRECONDITIONS[op], "effect": EFFECTS[op]} for op in EFFECTS
        },
        "reach_rule": REACH_RULE,
        "actions": [actions[i] for i in sorted(actions)],
        "tasks": task_docs,
        "grammar_nodes": {
            "step": "one action",
            "optional": "one action taken with probability p",
            "choice": "one of the actions, uniformly",
            "unordered": "all the actions in a uniformly random order",
        },
        "templates": sorted(TEMPLATES),
        "shapes": list(SHAPES),
        "generator": {
            "package_version": __version__,
            "seed": cfg.seed,
            "streams": {
                "world": [cfg.seed, WORLD_STREAM],
                "video_sample": [cfg.seed, SAMPLE_STREAM, "<task index>", "<video index>"],
                "video_render": [cfg.seed, RENDER_STREAM, "<task index>", "<video index>"],
                "split": [cfg.seed, SPLIT_STREAM, "<task index>"],
            },
            "config": content_values(cfg),
            "difficulty": to_jsonable(cfg.difficulty_params),
        },
    }
