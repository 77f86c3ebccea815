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
    ProgressOpt,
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
from geoworld_cli.errors import ConfigError
from geoworld_cli.evaluation.config import EvaluateConfig

RunsOpt = runs_option(
    "Run directory whose plans to evaluate; repeat it to put several runs (e.g. one "
    "per geometry, or every run of a sweep) in one table. The stage is recorded in the "
    "FIRST run; results go to RUN/eval/ unless --out."
)


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` to the app."""
    # Extra arguments carry the B of each repeated ``--compare A B`` (see compare_pairs).
    app.command("evaluate", context_settings={"allow_extra_args": True})(evaluate)


def compare_pairs(firsts: list[str], extras: list[str]) -> list[list[str]]:
    """The pairs of ``--compare A B [--compare C D ...]``.

    Typer cannot repeat a two-value option, so ``--compare`` takes one value (A, C, ...) and
    each pair's second value (B, D, ...) is left among the command's extra arguments, in
    order: the i-th A pairs with the i-th extra argument. Any other count is a usage error.
    """
    if len(extras) != len(firsts):
        if not firsts:
            raise ConfigError(f"unexpected argument(s) {' '.join(map(repr, extras))}")
        raise ConfigError(
            f"--compare takes two rows, A and B (got {len(firsts)} --compare with "
            f"{len(extras)} second value(s)); repeat it as --compare A B --compare C D"
        )
    return [[a, b] for a, b in zip(firsts, extras, strict=True)]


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
        list[str] | None,
        typer.Option(
            "--compare",
            metavar="A B",
            help=field_help(EvaluateConfig, "compare") + " Repeat for more pairs.",
        ),
    ] = None,
    from_run: FromOpt = None,
    config: ConfigOpt = None,
    progress: ProgressOpt = True,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
    *,
    ctx: typer.Context,
    given: Given,
) -> None:
    """Gather the plans of every --run and write RUN/eval/results.md and results.json.

    Rows are method and checkpoint (Random, Retrieval, Euclidean SFT, Euclidean SFT+GRL,
    GeoWorld SFT, GeoWorld SFT+GRL, Oracle, ...), columns the settings that differ between the
    runs and SR / mAcc / mIoU per horizon. Runs that differ only by seed are one row (mean ±
    std over seeds, n seeds). Paired bootstrap intervals compare rows (--compare, and
    hyperbolic − Euclidean by default), with the trained models held fixed; where both rows
    have the same 2+ seeds, the seed-level interval (training seeds as a random sample, the
    one a claim about a method rests on) is printed beside it. The files also hold a per-task
    breakdown and the model-vs-search error split. A --from run is the source of every --run
    (where their sft/grl stages may live); without it each run's recorded source is used.
    """
    from geoworld_cli.cli.progress import progress_display
    from geoworld_cli.evaluation.evaluate import run_evaluate

    pairs = compare_pairs(list(compare or []), list(ctx.args))
    if pairs:
        given["compare"] = pairs
    cfg = stage_config(EvaluateConfig, config, "evaluate", given)
    paths = list(run) if run else [DEFAULT_RUN]
    runs = [open_run(p, from_run, create=False) for p in paths]  # after the config is valid
    with progress_display(progress and not as_json) as shown:
        result = run_evaluate(runs, cfg, force=force, out=out, progress=shown)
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
