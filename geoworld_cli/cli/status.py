"""``geoworld status``: what each stage of a run did, what is stale, what failed."""

from __future__ import annotations

import typer
from rich.markup import escape

from geoworld_cli.cli.common import (
    DEFAULT_RUN,
    JsonOpt,
    RunOpt,
    console,
    handle_errors,
    lit,
    print_json,
)


def register(app: typer.Typer) -> None:
    app.command("status")(status)


@handle_errors
def status(run: RunOpt = DEFAULT_RUN, as_json: JsonOpt = False) -> None:
    """Show every stage of a run: status, when it ran, how long, config hash, up to date/stale."""
    from geoworld_cli.errors import RunError
    from geoworld_cli.run.rundir import STAGES, RunDir

    if run.exists() and not run.is_dir():
        raise RunError(f"run directory {run} exists but is not a folder")
    if not run.is_dir():
        raise RunError(f"run directory {run} does not exist (pass --run DIR or set GEOWORLD_RUN)")
    rd = RunDir(run, create=False)
    records = rd.read_manifest()["stages"]
    order = {s: i for i, s in enumerate(STAGES)}
    keys = sorted(records, key=lambda k: (order.get(k.split(".")[0], 99), k))
    rows = []
    for key in keys:
        rec = records[key]
        state, detail = rd.stage_state(key)
        rows.append(
            {
                "stage": key,
                "status": rec.get("status"),
                "state": state,
                "detail": detail,
                "started_at": rec.get("started_at"),
                "duration_s": rec.get("duration_s"),
                "peak_rss_mb": rec.get("peak_rss_mb"),
                "peak_rss_scope": rec.get("peak_rss_scope"),
                "config_hash": rec.get("config_hash"),
                "version": rec.get("version"),
                "code_version": rec.get("code_version"),
                "source": rd.read_manifest().get("source"),
            }
        )
    if as_json:
        print_json({"run": str(run), "stages": rows})
        return
    if not rows:
        console.print(f"run [bold]{lit(run)}[/]: no stage has run yet")
        return
    from geoworld_cli.cli.tables import summary_table

    table = summary_table(lit(f"run {run}"))
    table.add_column("stage", no_wrap=True)
    table.add_column("state", no_wrap=True)
    table.add_column("started (UTC)", no_wrap=True)
    table.add_column("duration", justify="right", no_wrap=True)
    table.add_column("peak RSS", justify="right", no_wrap=True)
    wide = console.width >= 100  # the config hash only where it fits (always in --json)
    if wide:
        table.add_column("config", no_wrap=True)
    colours = {"up to date": "green", "stale": "yellow", "failed": "red", "running": "cyan"}
    notes = []
    for r in rows:
        colour = colours.get(r["state"], "magenta")
        dur = f"{r['duration_s']:.1f} s" if isinstance(r["duration_s"], int | float) else "-"
        rss = _rss_cell(r["peak_rss_mb"], r["peak_rss_scope"])
        state = f"[{colour}]{r['state']}[/]"
        if r["detail"]:
            notes.append((r["stage"], colour, r["state"], r["detail"]))
            state += f" \\[{len(notes)}]"
        table.add_row(
            lit(r["stage"]),
            state,
            (r["started_at"] or "-")[5:16].replace("T", " ") or "-",
            dur,
            rss,
            *([(r["config_hash"] or "-")[:8]] if wide else []),
        )
    console.print(table)
    if any(r["peak_rss_scope"] == "process" for r in rows):
        console.print(
            "peak RSS marked * is the process's since it started (the stage's own peak could "
            "not be read on this system), an upper bound of the stage's"
        )
    # Reasons go below the table as wrapped sentences, readable in 80 columns.
    for i, (stage, colour, state, detail) in enumerate(notes, 1):
        console.print(f"\\[{i}] [bold]{lit(stage)}[/] [{colour}]{state}[/]: {escape(detail)}")


def _rss_cell(mb, scope) -> str:
    """The peak RSS of a stage's own process (render workers excluded); * = process peak."""
    if not isinstance(mb, int | float) or isinstance(mb, bool):
        return "-"
    text = f"{mb / 1024:.2f} GB" if mb >= 1024 else f"{mb:.0f} MB"
    return text + ("*" if scope == "process" else "")
