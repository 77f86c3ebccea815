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
    print_json,
)

RunsOpt = Annotated[
    list[Path] | None,
    typer.Option(
        "--run",
        envvar="GEOWORLD_RUN",
        help="Run directory whose plans to evaluate; repeat it to put several runs (e.g. one "
        "per geometry) in one table. The results are written into the FIRST run "
        f"(RUN/eval/). Default: {DEFAULT_RUN} (env GEOWORLD_RUN).",
    ),
]


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` to the app."""
    app.command("evaluate")(evaluate)


@handle_errors
def evaluate(
    run: RunsOpt = None,
    miou: Annotated[
        str | None,
        typer.Option(
            "--miou",
            help="mIoU convention: sequence (per-episode set IoU, the default), batch "
            "(batch-level set IoU, needs --batch-size), cumulative (never-cleared sets) or "
            "bitwise (P3IV integer IoU).",
        ),
    ] = None,
    batch_size: Annotated[
        int | None,
        typer.Option(
            "--batch-size",
            help="Episodes per batch, in test order: required by --miou batch (e.g. 256 as in "
            "PDPP); optional for cumulative (sets reset per batch).",
        ),
    ] = None,
    macc: Annotated[
        str | None,
        typer.Option(
            "--macc",
            help="mAcc: micro (per-step accuracy, the default) or macro_precision (P3IV).",
        ),
    ] = None,
    from_run: FromOpt = None,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Gather the plans of every --run and write RUN/eval/results.md and results.json.

    Rows are method and checkpoint (Random, Retrieval, Euclidean SFT, Euclidean SFT+GRL,
    GeoWorld SFT, GeoWorld SFT+GRL, Oracle, ...), columns SR / mAcc / mIoU per horizon; the
    files also hold a per-task breakdown and the model-vs-search error split of failed plans.
    A --from run is the source of every --run (where their sft/grl stages may live).
    """
    from geoworld_cli.config import build_config, load_recipe, recipe_section
    from geoworld_cli.evaluation.evaluate import EvaluateConfig, run_evaluate
    from geoworld_cli.run import RunDir

    recipe = load_recipe(config)
    cfg = build_config(
        EvaluateConfig,
        recipe_section(recipe, "evaluate", str(config)),
        {"miou": miou, "batch_size": batch_size, "macc": macc},
        source=str(config),
        section="evaluate",
    )
    paths = list(run) if run else [DEFAULT_RUN]
    source = RunDir(from_run, create=False) if from_run is not None else None
    runs = [RunDir(p, source=source, create=False) for p in paths]
    result = run_evaluate(runs, cfg, force=force)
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
    if result.skipped:
        err_console.print(
            "[green]evaluate[/] is up to date (same config and plans); use --force to rerun it"
        )
    console.print(_results_table(result.report))
    console.print(
        f"wrote {result.markdown_path} and {result.json_path}", soft_wrap=True, markup=False
    )


def _results_table(report: dict):
    from rich.markup import escape
    from rich.table import Table

    title = (
        f"procedure planning (percent; mIoU: {report['miou_mode']}, mAcc: {report['macc_mode']})"
    )
    table = Table(title=title)
    table.add_column("method", no_wrap=True)
    for h in report["horizons"]:
        for name in ("SR", "mAcc", "mIoU"):
            table.add_column(f"T={h}\n{name}", justify="right")
    for row in report["rows"]:
        cells = [escape(row["label"])]
        for h in report["horizons"]:
            m = row["horizons"].get(str(h))
            cells += [f"{m[k]:.2f}" if m else "–" for k in ("sr", "macc", "miou")]
        table.add_row(*cells)
    return table
