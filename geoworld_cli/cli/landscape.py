"""``geoworld landscape``: energy surfaces, Gromov δ histograms, curvature trend, SR vs T."""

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
        help="Run directory with a trained model; repeat it (e.g. one Euclidean and one "
        "hyperbolic run) to put the models side by side. Output goes into the FIRST run "
        f"(RUN/landscape/). Default: {DEFAULT_RUN} (env GEOWORLD_RUN).",
    ),
]


def register(app: typer.Typer) -> None:
    """Add ``landscape`` to the app."""
    app.command("landscape")(landscape)


@handle_errors
def landscape(
    run: RunsOpt = None,
    grid: Annotated[
        int | None, typer.Option("--grid", help="Grid points per axis (default 41).")
    ] = None,
    radius: Annotated[
        float | None,
        typer.Option(
            "--radius",
            help="Half-width R of the (α, β) grid in tangent length (geodesic length on the "
            "ball, L2 for the Euclidean model). Default: 1.5 × the largest start-to-goal "
            "length of the chosen episodes.",
        ),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option("--episodes", help="Test episodes to landscape per model (default 4)."),
    ] = None,
    horizon: Annotated[
        int | None, typer.Option("--horizon", help="Episode horizon T (default 3).")
    ] = None,
    convention: Annotated[
        str | None,
        typer.Option("--convention", help="Episode convention: pdpp, p3iv, schema or plain."),
    ] = None,
    split: Annotated[
        str | None, typer.Option("--split", help="Which split's episodes (default test).")
    ] = None,
    delta_subsets: Annotated[
        int | None,
        typer.Option("--delta-subsets", help="Gromov δ: number K of random subsets (default 10)."),
    ] = None,
    delta_size: Annotated[
        int | None,
        typer.Option(
            "--delta-size", help="Gromov δ: points M per subset, without replacement (500)."
        ),
    ] = None,
    delta_base_points: Annotated[
        int | None,
        typer.Option(
            "--delta-base-points",
            help="Gromov δ: base points per subset (1 = fast lower bound; M = exact).",
        ),
    ] = None,
    checkpoint: Annotated[
        str | None,
        typer.Option(
            "--checkpoint", help="Which model: auto (grl if present, else sft), sft or grl."
        ),
    ] = None,
    goal_projection: Annotated[
        str | None,
        typer.Option(
            "--goal-projection",
            help="Encode goals and one-step targets with the EMA 'target' projection (the "
            "default, as geoworld plan does) or the 'online' one.",
        ),
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", help="Episode order and δ subset draws (default 0).")
    ] = None,
    from_run: FromOpt = None,
    config: ConfigOpt = None,
    force: ForceOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Energy landscapes, Gromov δ, curvature trend and SR vs horizon (PNG + JSON).

    Around test start states (Euclidean and hyperbolic models side by side) the latent distance
    to the goal and the one-step predicted energy are swept over two tangent directions; the
    Gromov δ of the latent states, c during training and SR per horizon of every method are
    plotted too. Written into RUN/landscape/ of the first --run. A --from run is the source of
    every --run (e.g. their shared extract).
    """
    from geoworld_cli.analysis.config import LandscapeConfig
    from geoworld_cli.analysis.landscape import run_landscape
    from geoworld_cli.config import build_config, load_recipe, recipe_section
    from geoworld_cli.run import RunDir

    overrides = {
        "grid": grid,
        "radius": radius,
        "episodes": episodes,
        "horizon": horizon,
        "convention": convention,
        "split": split,
        "delta_subsets": delta_subsets,
        "delta_size": delta_size,
        "delta_base_points": delta_base_points,
        "checkpoint": checkpoint,
        "goal_projection": goal_projection,
        "seed": seed,
    }
    cfg = build_config(
        LandscapeConfig,
        recipe_section(load_recipe(config), "landscape", str(config)),
        overrides,
        source=str(config),
        section="landscape",
    )
    paths = list(run) if run else [DEFAULT_RUN]
    source = RunDir(from_run, create=False) if from_run is not None else None
    runs = [RunDir(p, source=source, create=False) for p in paths]
    result = run_landscape(runs, cfg, force=force)
    if as_json:
        print_json({"skipped": result.skipped, "out_dir": str(result.out_dir), **result.summary})
        return
    if result.skipped:
        err_console.print(
            "[green]landscape[/] is up to date (same config and inputs); use --force to rerun it"
        )
    _print_summary(result)


def _print_summary(result) -> None:
    from rich.markup import escape
    from rich.table import Table

    table = Table(title=escape(f"analysis in {result.out_dir}"))
    for col in ("model", "geometry", "radius", "episodes", "energy at s"):
        table.add_column(col, justify="left" if col in ("model", "geometry") else "right")
    for m in result.summary.get("models", []):
        table.add_row(
            escape(m["label"]),
            m["geometry"],
            f"{m['radius']:.3g}",
            str(len(m["episodes"])),
            f"{m['start_energy']:.4g}",
        )
    console.print(table)
    delta = Table(title="relative Gromov δ (2δ/diam)")
    for col in ("points", "mean", "std", "subset size"):
        delta.add_column(col, justify="right" if col != "points" else "left")
    for d in result.summary.get("delta", []):
        delta.add_row(escape(d["label"]), f"{d['mean']:.4f}", f"{d['std']:.4f}", str(d["size"]))
    console.print(delta)
    for note in result.summary.get("notes", []):
        err_console.print(f"[yellow]note:[/] {escape(note)}")
    console.print(
        f"wrote {len(result.files)} files to {result.out_dir}", soft_wrap=True, markup=False
    )
