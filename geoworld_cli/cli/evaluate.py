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
)
from geoworld_cli.cli.tables import comparison_table, results_table

RunsOpt = Annotated[
    list[Path] | None,
    typer.Option(
        "--run",
        envvar="GEOWORLD_RUN",
        help="Run directory whose plans to evaluate; repeat it to put several runs (e.g. one "
        "per geometry, or every run of a sweep) in one table. The stage is recorded in the "
        f"FIRST run; results go to RUN/eval/ unless --out. Default: {DEFAULT_RUN} "
        "(env GEOWORLD_RUN).",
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
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Folder for results.md / results.json (default: FIRST-RUN/eval)."
        ),
    ] = None,
    compare: Annotated[
        tuple[str, str] | None,
        typer.Option(
            "--compare",
            help="Two rows A B (each a label as printed, e.g. 'GeoWorld SFT', or a 1-based row "
            "number such as 3): the paired bootstrap 95% interval of A − B in SR / mAcc / mIoU "
            "over their common episodes (more pairs: compare = [[A, B], ...] in the recipe's "
            "[evaluate] table).",
        ),
    ] = None,
    default_compare: Annotated[
        bool | None,
        typer.Option(
            "--default-compare/--no-default-compare",
            help="Also compare hyperbolic − Euclidean for each pair of rows alike but in "
            "geometry (default on).",
        ),
    ] = None,
    resamples: Annotated[
        int | None, typer.Option("--resamples", help="Bootstrap resamples (default 10000).")
    ] = None,
    bootstrap_seed: Annotated[
        int | None, typer.Option("--bootstrap-seed", help="Seed of the bootstrap's generator.")
    ] = None,
    split: Annotated[
        str | None,
        typer.Option(
            "--split",
            help="Plans of this split: test (default; RUN/eval/) or val (held-out training "
            "videos, where choices are made; RUN/eval-val/).",
        ),
    ] = None,
    from_run: FromOpt = None,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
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
    from geoworld_cli.config import build_config, load_recipe, recipe_section
    from geoworld_cli.evaluation.evaluate import EvaluateConfig, run_evaluate

    recipe = load_recipe(config)
    overrides = {
        "split": split,
        "miou": miou,
        "batch_size": batch_size,
        "macc": macc,
        "compare": [list(compare)] if compare else None,
        "default_compare": default_compare,
        "resamples": resamples,
        "bootstrap_seed": bootstrap_seed,
    }
    cfg = build_config(
        EvaluateConfig,
        recipe_section(recipe, "evaluate", str(config)),
        {k: v for k, v in overrides.items() if v is not None},
        source=str(config),
        section="evaluate",
    )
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
