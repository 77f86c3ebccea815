"""Write a planned synthetic dataset in the real CrossTask or COIN layout.

CrossTask layout (the official release format, plus PDPP's split files)::

    tasks_primary.txt             blocks: task id, name, URL, number of steps, steps (comma)
    videos.csv                    <task id>,<video id>,<url>
    videos_val.csv                the test videos, same format (for the ``val`` split)
    annotations/<task>_<vid>.csv  <step number (1-based within the task)>,<start s>,<end s>
    splits/pdpp_train_list.json   [{"vid", "task", "length" (number of rows)}]
    splits/pdpp_test_list.json
    splits/pdpp_action_index.json "<task>_<step>" -> merged class id (first appearance of names)
    videos/<vid>.mp4

COIN layout (COIN.json, PDPP's 70/30 lists, the taxonomy CSVs)::

    COIN.json                     {"database": {vid: {recipe_type, class, subset, start, end,
                                  duration, video_url, annotation: [{id, segment, label}]}}}
    pdpp_train_70.json            [{vid: {...same fields...}}], pdpp_test_30.json
    domain_target_mapping.csv     Domains,Targets
    target_action_mapping.csv     Target Id,Target Label,Action Id,Action Label
    videos/<vid>.mp4

Both layouts also get ``world.json``, ``states.json`` (see ``world.py``), ``synth.json`` (the
generating config and its hash) and a ``README.md``. Every file is written atomically and only
when its content changes, so rerunning ``geoworld synth`` leaves a finished dataset untouched.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geoworld_cli.run.atomic import atomic_write_bytes
from geoworld_cli.world.timeline import Timeline
from geoworld_cli.world.world import (
    STATES_FILE,
    STATES_FORMAT,
    WORLD_FILE,
    State,
    state_to_json,
)

SUBSET = {"train": "training", "test": "testing"}


@dataclass
class TaskInfo:
    """A task as the layout files show it; ``step_actions[k]`` is the class id of step k+1."""

    task_id: str
    index: int
    name: str
    domain: str
    url: str
    step_names: list[str]
    step_actions: list[int]


@dataclass
class VideoInfo:
    """A video's annotation: ``steps`` are CrossTask step numbers / COIN step ids (1-based)."""

    video_id: str
    task_id: str
    split: str  # "train" | "test"
    steps: list[int]
    labels: list[str]
    actions: list[int]
    segments: list[tuple[float, float]]
    duration: float
    n_frames: int
    states: list[State]
    url: str = ""


@dataclass(frozen=True)
class RenderJob:
    """Everything a worker needs to render and encode one video (picklable)."""

    video_id: str
    path: Path
    timeline: Timeline
    n_slots: int
    size: int
    fps: int
    crf: int
    difficulty: str
    seed: tuple[int, ...]


@dataclass
class DatasetPlan:
    """A dataset before rendering: tasks, annotated videos, world description, render jobs."""

    layout: str
    kind: str  # "procedural" | "stand_in"
    tasks: list[TaskInfo]
    videos: list[VideoInfo]
    world: dict[str, Any]
    jobs: list[RenderJob]
    extra_files: dict[str, bytes] = field(default_factory=dict)  # relative path -> content
    anomalies: dict[str, int] = field(default_factory=dict)


def write_if_changed(path: Path, data: bytes) -> bool:
    """Atomically write ``data`` unless ``path`` already holds exactly it; True if written."""
    try:
        if path.read_bytes() == data:
            return False
    except FileNotFoundError:
        pass
    atomic_write_bytes(path, data)
    return True


def json_bytes(obj: Any, indent: int | None = 1) -> bytes:
    return (json.dumps(obj, indent=indent, sort_keys=False) + "\n").encode("utf-8")


def format_time(t: float) -> str:
    """Seconds as CrossTask writes them: a short decimal (``2.1``, ``13.31``, ``0.0``)."""
    text = f"{t:.3f}".rstrip("0")
    return text + "0" if text.endswith(".") else text


def round_time(t: float) -> float:
    return float(format_time(t))


def ceil_time(t: float) -> float:
    """``t`` rounded up to the millisecond: a start time written this way still maps to its
    own frame (``floor(start * fps)``) after the decimal round trip."""
    return math.ceil(t * 1000.0 - 1e-6) / 1000.0


def crosstask_annotation(video: VideoInfo) -> bytes:
    rows = [
        f"{step},{format_time(s)},{format_time(e)}"
        for step, (s, e) in zip(video.steps, video.segments, strict=True)
    ]
    return ("\n".join(rows) + "\n").encode("utf-8")


def tasks_primary_text(tasks: list[TaskInfo]) -> bytes:
    blocks = []
    for t in tasks:
        if any("," in s for s in t.step_names):
            raise ValueError(f"task {t.task_id}: step names must not contain commas")
        blocks.append(
            f"{t.task_id}\n{t.name}\n{t.url}\n{len(t.step_names)}\n{','.join(t.step_names)}\n"
        )
    return "\n".join(blocks).encode("utf-8") + b"\n"


def csv_bytes(rows: list[list[Any]]) -> bytes:
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue().encode("utf-8")


def crosstask_files(plan: DatasetPlan) -> dict[str, bytes]:
    """Relative path -> content of the CrossTask-layout annotation files."""
    files: dict[str, bytes] = {"tasks_primary.txt": tasks_primary_text(plan.tasks)}
    files["videos.csv"] = csv_bytes([[v.task_id, v.video_id, v.url] for v in plan.videos])
    files["videos_val.csv"] = csv_bytes(
        [[v.task_id, v.video_id, v.url] for v in plan.videos if v.split == "test"]
    )
    for v in plan.videos:
        files[f"annotations/{v.task_id}_{v.video_id}.csv"] = crosstask_annotation(v)
    for split in ("train", "test"):
        entries = [
            {"vid": v.video_id, "task": v.task_id, "length": len(v.steps)}
            for v in plan.videos
            if v.split == split
        ]
        files[f"splits/pdpp_{split}_list.json"] = json_bytes(entries, indent=None)
    index = {
        f"{t.task_id}_{k}": a for t in plan.tasks for k, a in enumerate(t.step_actions, start=1)
    }
    files["splits/pdpp_action_index.json"] = json_bytes(index)
    return files


def coin_entry(task: TaskInfo, video: VideoInfo, coin_class: str) -> dict[str, Any]:
    return {
        "recipe_type": task.index,
        "annotation": [
            {"id": str(step), "segment": [round_time(s), round_time(e)], "label": label}
            for step, (s, e), label in zip(video.steps, video.segments, video.labels, strict=True)
        ],
        "video_url": video.url,
        "start": 0.0,
        "end": round_time(video.duration),
        "duration": round_time(video.duration),
        "class": coin_class,
        "subset": SUBSET[video.split],
    }


def coin_class_name(name: str) -> str:
    """COIN task names are CamelCase without spaces (``MakeSoap``)."""
    return "".join(w[:1].upper() + w[1:] for w in name.replace("-", " ").split())


def coin_files(plan: DatasetPlan) -> dict[str, bytes]:
    """Relative path -> content of the COIN-layout annotation files."""
    tasks = {t.task_id: t for t in plan.tasks}
    classes = {t.task_id: coin_class_name(t.name) for t in plan.tasks}
    database = {
        v.video_id: coin_entry(tasks[v.task_id], v, classes[v.task_id]) for v in plan.videos
    }
    files = {"COIN.json": json_bytes({"database": database}, indent=None)}
    for split, name in (("train", "pdpp_train_70.json"), ("test", "pdpp_test_30.json")):
        entries = [{v.video_id: database[v.video_id]} for v in plan.videos if v.split == split]
        files[name] = json_bytes(entries, indent=None)
    files["domain_target_mapping.csv"] = csv_bytes(
        [["Domains", "Targets"]] + [[t.domain, classes[t.task_id]] for t in plan.tasks]
    )
    rows: list[list[Any]] = [["Target Id", "Target Label", "Action Id", "Action Label"]]
    for t in plan.tasks:
        for a, name in zip(t.step_actions, t.step_names, strict=True):
            rows.append([t.index, classes[t.task_id], a + 1, name])
    files["target_action_mapping.csv"] = csv_bytes(rows)
    return files


def states_document(plan: DatasetPlan) -> dict[str, Any]:
    return {
        "format": STATES_FORMAT,
        "fields": ["kind", "colour", "fill", "raised"],
        "videos": {
            v.video_id: {
                "task_id": v.task_id,
                "split": v.split,
                "actions": v.actions,
                "states": [state_to_json(s) for s in v.states],
            }
            for v in plan.videos
        },
    }


def layout_files(plan: DatasetPlan) -> dict[str, bytes]:
    """Every metadata file of the dataset (not the videos, not synth.json)."""
    if plan.kind == "procedural":
        files = crosstask_files(plan) if plan.layout == "crosstask" else coin_files(plan)
    else:
        files = {}
    files.update(plan.extra_files)
    files[WORLD_FILE] = json_bytes(plan.world)
    files[STATES_FILE] = json_bytes(states_document(plan), indent=None)
    files["README.md"] = readme(plan).encode("utf-8")
    return files


def write_files(out: Path, files: dict[str, bytes]) -> int:
    """Write every file under ``out`` when changed; return how many were (re)written."""
    return sum(write_if_changed(out / rel, data) for rel, data in sorted(files.items()))


def readme(plan: DatasetPlan) -> str:
    n_train = sum(v.split == "train" for v in plan.videos)
    n_test = sum(v.split == "test" for v in plan.videos)
    segments = sum(len(v.steps) for v in plan.videos)
    convention = (
        "Class ids (CrossTask layout) are the merged vocabulary: the position of a step name in "
        "the order names first appear in tasks_primary.txt (= splits/pdpp_action_index.json)."
        if plan.layout == "crosstask"
        else "Class ids (COIN layout) are int(annotation id) - 1; step ids are task-specific, "
        "so a step shared by several tasks has one id per task (same label, same effect)."
    )
    kind = (
        "a procedural world (hierarchical, branching step grammar over a shared vocabulary)"
        if plan.kind == "procedural"
        else "stand-in videos for real annotations (real tasks, steps, order, relative timing)"
    )
    return (
        f"# Synthetic procedure dataset ({plan.layout} layout)\n\n"
        f"Written by `geoworld synth`: {kind}. {len(plan.tasks)} tasks, "
        f"{len(plan.videos)} videos ({n_train} train / {n_test} test), {segments} annotated "
        f"steps. Videos are H.264 MP4 files under `videos/`.\n\n"
        f"{convention}\n\n"
        "- `world.json`: the true transition function (state space, every action's effect, "
        "each task's grammar or step list, generator parameters and seeds).\n"
        "- `states.json`: the true scene state before the first step and after every step of "
        "every video, with the video's action ids in annotation order.\n"
        "- `synth.json`: the configuration that wrote this folder (rerunning the same command "
        "resumes or does nothing).\n\n"
        "Load the oracle with `geoworld_cli.world.world.World.load(<this folder>)`.\n"
    )
