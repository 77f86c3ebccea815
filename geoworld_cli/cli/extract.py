"""``geoworld extract``: decode observation clips, encode them, cache the features (Parquet)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from geoworld_cli.cli.common import (
    DEFAULT_RUN,
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    RunOpt,
    console,
    err_console,
    handle_errors,
    human_bytes,
    lit,
    open_run,
    print_json,
)


def register(app: typer.Typer) -> None:
    app.command("extract")(extract)


@handle_errors
def extract(
    run: RunOpt = DEFAULT_RUN,
    dataset: Annotated[
        str | None,
        typer.Option(
            "--dataset", help="Dataset kind: crosstask, coin or synthetic (default: synthetic)."
        ),
    ] = None,
    data_root: Annotated[
        Path | None,
        typer.Option(
            "--data-root",
            help="Dataset folder (CrossTask: holds tasks_primary.txt and annotations/; COIN: "
            "holds COIN.json; videos in videos/`<id>`.mp4|webm|mkv).",
        ),
    ] = None,
    encoder: Annotated[
        str | None,
        typer.Option(
            "--encoder",
            help="Frozen encoder: pixels (weight-free baseline), efficientnet-lite0 (ImageNet, "
            "offline; extra 'efficientnet'), vjepa2 (needs --encoder-path), or precomputed "
            "(no video: import per-second features from --features-dir). Default: vjepa2 "
            "for crosstask/coin, pixels for synthetic.",
        ),
    ] = None,
    encoder_path: Annotated[
        str | None,
        typer.Option(
            "--encoder-path",
            help="vjepa2 weights: a local save_pretrained folder or a hub id such as "
            "facebook/vjepa2-vitl-fpc64-256.",
        ),
    ] = None,
    pooling: Annotated[
        str | None,
        typer.Option(
            "--pooling",
            help="vjepa2 token pooling: mean, or attentive (needs a classifier checkpoint).",
        ),
    ] = None,
    device: Annotated[
        str | None, typer.Option("--device", help="cpu, cuda, cuda:N, mps or auto.")
    ] = None,
    dtype: Annotated[
        str | None,
        typer.Option("--dtype", help="Encoder precision: fp32 or bf16 (efficientnet, vjepa2)."),
    ] = None,
    obs: Annotated[
        str | None,
        typer.Option(
            "--obs",
            help="Observation mode: clip (a video clip per observation: visual planning) or "
            "image (a frame at the step boundary, or a few around it: procedural planning).",
        ),
    ] = None,
    frames: Annotated[
        int | None,
        typer.Option(
            "--frames",
            help="Frames per observation, sampled uniformly in the window (default: 8 for "
            "clip, 1 for image).",
        ),
    ] = None,
    window: Annotated[
        float | None,
        typer.Option(
            "--window",
            help="Observation window in seconds: pre starts at the step's start, post ends at "
            "its end; image mode: the spread of several frames (default: 3.0 clip, "
            "2.0 image; 0.5 for synthetic).",
        ),
    ] = None,
    batch_size: Annotated[
        int | None,
        typer.Option("--batch-size", help="Observations per encoder batch (default: 32)."),
    ] = None,
    part_videos: Annotated[
        int | None,
        typer.Option(
            "--part-videos",
            help="Videos per Parquet part file: the unit of resume and of sharding (default: 16).",
        ),
    ] = None,
    split: Annotated[
        str | None,
        typer.Option(
            "--split",
            help="Split: pdpp, official, val, random or none (default: pdpp, or random "
            "when the PDPP split files are absent).",
        ),
    ] = None,
    split_file: Annotated[
        list[Path] | None,
        typer.Option(
            "--split-file", help="Replace the PDPP lists: give TRAIN then TEST (or one file)."
        ),
    ] = None,
    split_seed: Annotated[
        int | None, typer.Option("--split-seed", help="Seed of the random split (default: 0).")
    ] = None,
    vocabulary: Annotated[
        str | None,
        typer.Option("--vocabulary", help="CrossTask classes: merged (105) or task (133)."),
    ] = None,
    backend: Annotated[
        str | None,
        typer.Option(
            "--backend",
            help="Video decoder: auto (decord, PyAV when decord cannot read a file), decord "
            "or pyav.",
        ),
    ] = None,
    end_tolerance: Annotated[
        float | None,
        typer.Option(
            "--end-tolerance",
            help="Seconds an annotated end may exceed the video's length (it is clamped); "
            "further is a per-video failure (default: 1.0).",
        ),
    ] = None,
    shard: Annotated[
        str | None,
        typer.Option(
            "--shard",
            help="I/N: extract only shard I of N (parts k with k mod N = I) into the same run; "
            "the last shard to finish merges. 'auto' reads torchrun's RANK/WORLD_SIZE.",
        ),
    ] = None,
    features_dir: Annotated[
        Path | None,
        typer.Option(
            "--features-dir",
            help="--encoder precomputed: folder of per-video feature files (<video_id>.npy, "
            "<task>_<video_id>.npy, ...; searched recursively), e.g. the unpacked "
            "crosstask_features.zip, CrossTask_s3d.zip or COIN_s3d.zip; or one Parquet table "
            "(video_id, second, feature).",
        ),
    ] = None,
    features_format: Annotated[
        str | None,
        typer.Option(
            "--features-format",
            help="What the feature files are: crosstask (release .npy, seconds x 3200), s3d "
            "(PDPP's pickled dicts / .npz with 'frames_features', seconds x 512), generic "
            "(.npy/.npz/.safetensors/Parquet of seconds x D) or auto (by content; default).",
        ),
    ] = None,
    feature_window: Annotated[
        int | None,
        typer.Option(
            "--feature-window",
            help="--encoder precomputed: seconds per observation, PDPP's M (default 3): a "
            "step's start reads seconds [s, s+M), the goal [e-2, e-2+M).",
        ),
    ] = None,
    feature_pooling: Annotated[
        str | None,
        typer.Option(
            "--feature-pooling",
            help="--encoder precomputed: concat (M x D, PDPP's observation; default) or mean "
            "(the D-d average of the M seconds).",
        ),
    ] = None,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Decode a pre and a post observation for every annotated step, encode them with a frozen
    encoder and write features/part-*.parquet, videos, failures and the dataset table into
    RUN/extract. Resumes after a kill; --shard I/N splits the work over processes. With
    --encoder precomputed the observations come from per-second feature files instead (PDPP's
    windows; CrossTask release, PDPP's S3D or generic files)."""
    from geoworld_cli.config import build_config, load_recipe, recipe_section
    from geoworld_cli.extraction.config import ExtractConfig
    from geoworld_cli.extraction.stage import run_extract

    recipe = load_recipe(config)
    values = recipe_section(recipe, "extract", str(config) if config else "config")
    overrides = {
        "dataset": dataset,
        "data_root": data_root,
        "encoder": encoder,
        "encoder_path": encoder_path,
        "pooling": pooling,
        "device": device,
        "dtype": dtype,
        "obs": obs,
        "frames": frames,
        "window": window,
        "batch_size": batch_size,
        "part_videos": part_videos,
        "split": split,
        "split_files": split_file or None,
        "split_seed": split_seed,
        "vocabulary": vocabulary,
        "backend": backend,
        "end_tolerance": end_tolerance,
        "shard": shard,
        "features_dir": features_dir,
        "features_format": features_format,
        "feature_window": feature_window,
        "feature_pooling": feature_pooling,
    }
    cfg = build_config(
        ExtractConfig,
        values,
        overrides,
        source=str(config) if config else "config",
        section="extract",
    )
    rd = open_run(run)
    if as_json:
        result = run_extract(rd, cfg, force=force, progress=_JsonProgress())
        print_json(result.to_dict())
        return
    with _BarProgress() as bar:
        result = run_extract(rd, cfg, force=force, progress=bar)
    if result.skipped:
        err_console.print(
            f"[green]{lit(result.key)}[/] is up to date (same config and inputs); use --force to "
            "rerun it"
        )
    _summary(result)


class _JsonProgress:
    """--json: nothing on stdout but the result; notices go to stderr."""

    def start(self, videos: int, clips: int) -> None:
        pass

    def advance(self, videos: int, clips: int) -> None:
        pass

    def notice(self, message: str) -> None:
        err_console.print(f"[yellow]notice:[/] {lit(message)}", highlight=False)


class _BarProgress:
    """A rich progress bar on stderr: videos, videos/s, clips/s, ETA."""

    def __enter__(self):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._progress = Progress(
            TextColumn("[bold]extract[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("videos"),
            TextColumn("{task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=err_console,
            transient=False,
        )
        self._progress.__enter__()
        self._task = None
        self._clips = 0
        self._videos = 0
        self._t0 = time.time()
        return self

    def __exit__(self, *exc):
        return self._progress.__exit__(*exc)

    def start(self, videos: int, clips: int) -> None:
        self._task = self._progress.add_task("extract", total=videos, rate="")
        self._t0 = time.time()
        self._clips = self._videos = 0

    def advance(self, videos: int, clips: int) -> None:
        if self._task is None:
            return
        self._videos += videos
        self._clips += clips
        dt = max(time.time() - self._t0, 1e-6)
        rate = f"{self._videos / dt:.1f} videos/s {self._clips / dt:.1f} clips/s"
        self._progress.update(self._task, advance=videos, rate=rate)

    def notice(self, message: str) -> None:
        self._progress.console.print(f"[yellow]notice:[/] {lit(message)}", highlight=False)


def _summary(result) -> None:
    from rich.table import Table

    table = Table(title=lit(f"extract → {result.out}"), show_header=False)
    table.add_column("what")
    table.add_column("value")
    table.add_row("stage", lit(result.key + (" (merged)" if result.merged else "")))
    table.add_row("dataset / split", lit(f"{result.dataset} / {result.split}"))
    table.add_row("encoder", lit(f"{result.encoder} ({result.feature_dim}-d)"))
    table.add_row(
        "videos",
        f"{result.videos_ok} ok, {result.videos_failed} failed, {result.videos_skipped} "
        f"skipped, of {result.videos_total}",
    )
    table.add_row("clips", str(result.clips))
    table.add_row(
        "parts",
        f"{result.parts_computed} computed, {result.parts_reused} reused, of {result.parts_total}",
    )
    table.add_row("bytes written", human_bytes(result.bytes_written))
    table.add_row("wall time", f"{result.wall_s:.1f} s")
    console.print(table)
    if result.failures:
        shown = result.failures[:10]
        console.print(f"[red]{len(result.failures)} failed video(s)[/] (extract/failures.parquet):")
        for f in shown:
            console.print(f"  {f['video_id']}: {f['reason']}", highlight=False, markup=False)
        if len(result.failures) > len(shown):
            console.print(f"  ... and {len(result.failures) - len(shown)} more")
