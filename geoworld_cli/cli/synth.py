"""``geoworld synth``: write a synthetic video dataset in the CrossTask or COIN layout."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from geoworld_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    console,
    err_console,
    handle_errors,
    human_bytes,
    lit,
    print_json,
)


def register(app: typer.Typer) -> None:
    """Add ``geoworld synth``."""
    app.command("synth")(synth)


@handle_errors
def synth(
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Dataset folder to write (created; resumed if it holds the same config)."
        ),
    ] = None,
    layout: Annotated[
        str | None,
        typer.Option(
            "--layout",
            help="File layout: crosstask or coin (the real formats, so the "
            "same readers load it). With --from-annotations: the input's format.",
        ),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option(
            "--preset",
            help="test (seconds), demo (the default; under a minute) or "
            "benchmark: fills every option below; given options override it.",
        ),
    ] = None,
    tasks: Annotated[int | None, typer.Option("--tasks", help="Number of tasks.")] = None,
    steps_per_task: Annotated[
        int | None,
        typer.Option(
            "--steps-per-task",
            help="Expected number of steps of a video (the grammar "
            "grows until its expected expansion reaches it).",
        ),
    ] = None,
    videos_per_task: Annotated[
        int | None, typer.Option("--videos-per-task", help="Videos generated per task.")
    ] = None,
    slots: Annotated[
        int | None, typer.Option("--slots", help="Object slots in the scene (2..9).")
    ] = None,
    fps: Annotated[int | None, typer.Option("--fps", help="Frames per second.")] = None,
    size: Annotated[
        int | None, typer.Option("--size", help="Frame width = height in pixels (even).")
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", help="Seed: same seed and options, same dataset.")
    ] = None,
    difficulty: Annotated[
        str | None,
        typer.Option(
            "--difficulty",
            help="easy, medium (default) or hard: nuisance (camera "
            "jitter, distractors, occlusion, palette) and how often step effects are "
            "hidden or steps branch.",
        ),
    ] = None,
    test_fraction: Annotated[
        float | None,
        typer.Option("--test-fraction", help="Fraction of each task's videos in the test split."),
    ] = None,
    step_seconds: Annotated[
        tuple[float, float] | None,
        typer.Option("--step-seconds", help="MIN MAX duration of a step in seconds."),
    ] = None,
    gap_seconds: Annotated[
        tuple[float, float] | None,
        typer.Option("--gap-seconds", help="MIN MAX idle gap between steps in seconds."),
    ] = None,
    crf: Annotated[
        int | None, typer.Option("--crf", help="x264 quality (lower = better, bigger files).")
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers",
            help="Processes that render videos (0 = one per CPU; the "
            "output does not depend on it).",
        ),
    ] = None,
    from_annotations: Annotated[
        Path | None,
        typer.Option(
            "--from-annotations",
            help="Render stand-in videos for real annotations: a "
            "CrossTask folder (tasks_primary.txt, videos.csv, annotations/) or a COIN "
            "JSON file / folder holding COIN.json.",
        ),
    ] = None,
    time_scale: Annotated[
        float | None,
        typer.Option(
            "--time-scale",
            help="With --from-annotations: multiply every time by "
            "this (default 0.1: a 3-minute video becomes 18 s).",
        ),
    ] = None,
    max_videos: Annotated[
        int | None,
        typer.Option(
            "--max-videos",
            help="With --from-annotations: render only this many "
            "videos, round-robin over tasks (train and test alternate).",
        ),
    ] = None,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Generate a synthetic procedure dataset: real video files plus annotations in the
    CrossTask or COIN layout, the true scene state at every step boundary (states.json) and
    the true transition function (world.json). Rerunning the same command resumes or does
    nothing; another config into a non-empty folder needs --force."""
    from geoworld_cli.config import load_recipe, recipe_section
    from geoworld_cli.world.pipeline import run_synth
    from geoworld_cli.world.presets import make_config

    recipe = load_recipe(config)
    values = recipe_section(recipe, "synth", str(config)) if config else {}
    overrides = {
        "out": out,
        "layout": layout,
        "preset": preset,
        "tasks": tasks,
        "steps_per_task": steps_per_task,
        "videos_per_task": videos_per_task,
        "slots": slots,
        "fps": fps,
        "size": size,
        "seed": seed,
        "difficulty": difficulty,
        "test_fraction": test_fraction,
        "step_seconds": step_seconds,
        "gap_seconds": gap_seconds,
        "crf": crf,
        "workers": workers,
        "from_annotations": from_annotations,
        "time_scale": time_scale,
        "max_videos": max_videos,
    }
    source = f"{config}" if config else "command line"
    cfg = make_config(values, overrides, source=source)

    if as_json:
        result = run_synth(cfg, force=force)
        print_json(result)
        return
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err_console,
        transient=True,
    ) as bar:
        task_id = bar.add_task("rendering videos", total=None)

        def progress(done: int, total: int) -> None:
            bar.update(task_id, completed=done, total=total)

        result = run_synth(cfg, force=force, progress=progress)
    _summary(result)


def _summary(r) -> None:
    from rich.table import Table

    if r.rendered == 0:
        err_console.print(f"[green]{lit(r.out)}[/] is up to date (same config); nothing rendered")
    table = Table(title=lit(f"geoworld synth -> {r.out} ({r.layout} layout, {r.kind})"))
    for col in ("tasks", "actions", "videos", "frames", "bytes", "seconds", "videos/s"):
        table.add_column(col, justify="right")
    vps = f"{r.videos_per_s:.1f}" if r.rendered else "-"
    table.add_row(
        str(r.tasks),
        str(r.actions),
        f"{r.videos} ({r.rendered} new)",
        str(r.frames),
        human_bytes(r.bytes),
        f"{r.seconds:.1f}",
        vps,
    )
    console.print(table)
    console.print(
        f"splits: {r.train_videos} train / {r.test_videos} test videos, {r.segments} annotated "
        f"steps; config hash {r.config_hash}"
    )
