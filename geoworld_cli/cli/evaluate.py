"""``geoworld evaluate``: SR / mAcc / mIoU tables of one or more runs (Markdown + JSON)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from geoworld_cli.cli.common import (
    DEFAULT_RUN,
    ConfigOpt,
    ForceOpt,
    FromOpt,
    JsonOpt,
    console,
    err_console,
    handle_errors,
    is_quiet,
    open_run,
    print_json,
    runs_option,
)
from geoworld_cli.cli.options import Given, config_options, field_help, stage_config
from geoworld_cli.cli.tables import comparison_table, results_table
from geoworld_cli.evaluation.config import EvaluateConfig

RunsOpt = runs_option(
    "Run directory whose plans to evaluate; repeat it to put several runs (e.g. one "
    "per geometry, or every run of a sweep) in one table. The stage is recorded in the "
    "FIRST run; results go to RUN/eval/ unless --out."
)


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` to the app."""
    app.command("evaluate")(evaluate)


@handle_errors
@config_options(EvaluateConfig)
def evaluate(
    run: RunsOpt = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Folder for results.md / results.json (default: FIRST-RUN/eval)."
        ),
    ] = None,
    compare: Annotated[
        tuple[str, str] | None,
        typer.Option("--compare", help=field_help(EvaluateConfig, "compare")),
    ] = None,
    from_run: FromOpt = None,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    *,
    given: Given,
) -> None:
    """Gather the plans of every --run and write RUN/eval/results.md and results.json.

    Rows are method and checkpoint (Random, Retrieval, Euclidean SFT, Euclidean SFT+GRL,
    GeoWorld SFT, GeoWorld SFT+GRL, Oracle, ...), columns the settings that differ between the
    runs and SR / mAcc / mIoU per horizon. Runs that differ only by seed are one row (mean ±
    std over seeds, n seeds). Paired bootstrap intervals compare rows (--compare, and
    hyperbolic − Euclidean by default). The files also hold a per-task breakdown and the
    model-vs-search error split. A --from run is the source of every --run (where their
    sft/grl stages may live); without it each run's recorded source is used.
    """
    from geoworld_cli.evaluation.evaluate import run_evaluate

    if compare:
        given["compare"] = [list(compare)]
    cfg = stage_config(EvaluateConfig, config, "evaluate", given)
    paths = list(run) if run else [DEFAULT_RUN]
    runs = [open_run(p, from_run, create=False) for p in paths]  # after the config is valid
    result = run_evaluate(runs, cfg, force=force, out=out)
    if as_json:
        print_json(
            {
                "skipped": result.skipped,
                "results_md": str(result.markdown_path),
                "results_json": str(result.json_path),
                "report": result.report,
            }
        )
        return
    if is_quiet():
        return
    if result.skipped:
        err_console.print(
            "[green]evaluate[/] is up to date (same config and plans); use --force to rerun it"
        )
    console.print(results_table(result.report))
    if result.report.get("comparisons"):
        console.print(comparison_table(result.report))
    console.print(
        f"wrote {result.markdown_path} and {result.json_path}", soft_wrap=True, markup=False
    )
