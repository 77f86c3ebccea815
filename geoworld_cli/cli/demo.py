"""``geoworld demo``: synth → extract → sft/grl (both geometries) → plan → evaluate → landscape."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from geoworld_cli.cli.common import (
    ConfigOpt,
    ForceOpt,
    JsonOpt,
    console,
    err_console,
    handle_errors,
    lit,
    print_json,
)


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


@handle_errors
def demo(
    run: Annotated[
        Path,
        typer.Option(
            "--run",
            envvar="GEOWORLD_RUN",
            help="Demo folder: holds data/, base/, hyperbolic-s<seed>/, euclidean-s<seed>/ "
            "and demo/.",
        ),
    ] = Path("runs/demo"),
    preset: Annotated[
        str | None,
        typer.Option(
            "--preset",
            help="Budget of every stage: 'test' (about 2 min on 2 CPU cores), 'demo' (about "
            "10 min; the default, unless the recipe's [demo] table names one) or 'benchmark' "
            "(3 seeds, under an hour).",
        ),
    ] = None,
    encoder: Annotated[
        str | None,
        typer.Option(
            "--encoder",
            help="Frozen encoder of the extract: 'auto' (efficientnet-lite0 when installed, "
            "else pixels), 'pixels', 'efficientnet-lite0'.",
        ),
    ] = None,
    horizon: Annotated[
        list[int] | None,
        typer.Option("--horizon", help="Plan length T; repeat for several (default: preset's)."),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option("--seed", help="Seed of every stage (training seeds: seed, seed+1, ...)."),
    ] = None,
    seeds: Annotated[
        int | None,
        typer.Option("--seeds", help="Training seeds per geometry (default: preset's)."),
    ] = None,
    objective: Annotated[
        str | None,
        typer.Option("--objective", help="sft/grl objective: paper or anticollapse."),
    ] = None,
    sft_steps: Annotated[
        int | None, typer.Option("--sft-steps", help="SFT steps (default: preset's).")
    ] = None,
    grl_steps: Annotated[
        int | None, typer.Option("--grl-steps", help="GRL steps (default: preset's).")
    ] = None,
    samples: Annotated[
        int | None, typer.Option("--samples", help="CEM samples N (default: preset's).")
    ] = None,
    elites: Annotated[
        int | None, typer.Option("--elites", help="CEM elites K (default: preset's).")
    ] = None,
    iterations: Annotated[
        int | None, typer.Option("--iterations", help="CEM iterations I (default: preset's).")
    ] = None,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Run the whole pipeline on the embedded procedural world and print the results table.

    Resumable: a rerun skips every stage that is up to date (use --force to redo them all).
    """
    from geoworld_cli.config import build_config, load_recipe, recipe_section
    from geoworld_cli.demo import DemoConfig, run_demo

    source = str(config) if config else "command line"
    values = recipe_section(load_recipe(config), "demo", source)
    overrides = {
        "preset": preset,
        "encoder": encoder,
        "horizons": horizon or None,
        "seed": seed,
        "seeds": seeds,
        "objective": objective,
        "sft_steps": sft_steps,
        "grl_steps": grl_steps,
        "samples": samples,
        "elites": elites,
        "iterations": iterations,
    }
    cfg = build_config(DemoConfig, values, overrides, source=source, section="demo")

    def reporter(event: str, name: str, info: dict[str, Any]) -> None:
        if as_json:
            return
        if event == "start":
            err_console.print(f"[bold cyan]▶ {lit(name)}[/]", highlight=False)
        elif info.get("skipped"):
            err_console.print(f"  [green]up to date[/] ({lit(info['run'])})", highlight=False)
        else:
            err_console.print(
                f"  done in {info['seconds']:.1f} s ({lit(info['run'])})", highlight=False
            )

    result = run_demo(run, cfg, force=force, reporter=reporter, progress=not as_json)
    if as_json:
        print_json(result.to_dict())
        return
    import json

    from geoworld_cli.cli.tables import comparison_table, results_table

    console.rule(f"GeoWorld demo ({cfg.preset} preset) — {result.seconds:.0f} s")
    report = json.loads(Path(result.results_json).read_text())
    console.print(results_table(report))  # the same table as `geoworld evaluate`
    if report.get("comparisons"):
        console.print(comparison_table(report))
    console.print(
        f"results: {result.results_json} (Markdown beside it)", soft_wrap=True, markup=False
    )
    for name, path in sorted(result.plots.items()):
        console.print(f"plot {name}: {path}", markup=False)
