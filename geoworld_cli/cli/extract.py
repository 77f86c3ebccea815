"""``geoworld extract``: decode observation clips, encode them, cache the features (Parquet)."""

from __future__ import annotations

import time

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
from geoworld_cli.cli.options import Given, config_options, stage_config
from geoworld_cli.extraction.config import ExtractConfig


def register(app: typer.Typer) -> None:
    app.command("extract")(extract)


@handle_errors
@config_options(ExtractConfig)
def extract(
    run: RunOpt = DEFAULT_RUN,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    *,
    given: Given,
) -> None:
    """Decode a pre and a post observation for every annotated step, encode them with a frozen
    encoder and write features/part-*.parquet, videos, failures and the dataset table into
    RUN/extract. Resumes after a kill; --shard I/N splits the work over processes. With
    --encoder precomputed the observations come from per-second feature files instead (PDPP's
    windows; CrossTask release, PDPP's S3D or generic files)."""
    from geoworld_cli.extraction.stage import run_extract

    cfg = stage_config(ExtractConfig, config, "extract", given)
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
