"""``geoworld curves``: training curves of one or more runs, overlaid in one PNG per stage."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from geoworld_cli.cli.common import (
    DEFAULT_RUN,
    JsonOpt,
    console,
    handle_errors,
    is_quiet,
    print_json,
)


def register(app: typer.Typer) -> None:
    app.command("curves")(curves)


@handle_errors
def curves(
    run: Annotated[
        list[Path] | None,
        typer.Option(
            "--run",
            help="Run whose training curves to draw; repeat it to overlay runs (one colour per "
            f"run). Default: {DEFAULT_RUN}.",
        ),
    ] = None,
    stage: Annotated[
        list[str] | None,
        typer.Option("--stage", help="Training stage(s) to draw: sft, grl (default: both)."),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Folder for curves-<stage>.png (default: RUN/curves of the first --run).",
        ),
    ] = None,
    tensorboard: Annotated[
        bool,
        typer.Option(
            "--tensorboard",
            help="Also write TensorBoard events of each run's stages to "
            "OUT/tensorboard/<run>/<stage> (OUT: --out, default FIRST-RUN/curves; the runs' "
            "own folders are never written; needs the optional extra geoworld[tensorboard]).",
        ),
    ] = False,
    as_json: JsonOpt = False,
) -> None:
    """Overlay the train/val loss terms, lr, c, spread and grad norm of --run A --run B ...

    Reads RUN/<stage>/metrics.jsonl of each run (a stage trained in a --from source is found
    there too) and writes one PNG per stage.
    """
    from geoworld_cli.analysis.curves import (
        TENSORBOARD_DIR,
        NoFiniteMetrics,
        check_logdir,
        plot_curves,
        read_metrics,
        tensorboard_available,
        tensorboard_records,
        write_tensorboard,
    )
    from geoworld_cli.cli.common import open_run
    from geoworld_cli.cli.tables import summary_table
    from geoworld_cli.errors import ConfigError, DataError, RunError
    from geoworld_cli.run.artifacts import METRICS_FILE

    paths = list(run) if run else [DEFAULT_RUN]
    stages = list(stage) if stage else ["sft", "grl"]
    bad = [s for s in stages if s not in ("sft", "grl")]
    if bad:
        raise ConfigError(f"--stage {bad[0]!r}: expected 'sft' or 'grl'")
    if tensorboard and not tensorboard_available():
        raise ConfigError(
            "--tensorboard needs the tensorboard package: pip install 'geoworld[tensorboard]'"
        )
    if out is not None and out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file; expected a folder for curves-<stage>.png")
    runs = [open_run(p, create=False) for p in paths]
    names = [r.root.name or str(r.root) for r in runs]
    if len(set(names)) < len(names):
        names = [str(r.root) for r in runs]
    folder = out or runs[0].path("curves")
    # one plain folder name per run for its TensorBoard events (never a path)
    tb_names = [r.root.resolve().name or "run" for r in runs]
    if len(set(tb_names)) < len(tb_names):
        tb_names = [f"{i + 1}-{n}" for i, n in enumerate(tb_names)]
    written = []
    exports: list = []  # (records, logdir): only under the curves' own folder
    for s in stages:
        series = []
        for rd, name, tb_name in zip(runs, names, tb_names, strict=True):
            try:
                owner = rd.find(s)
            except RunError:
                continue
            metrics = owner.path(s, METRICS_FILE)
            if not metrics.is_file():
                continue
            records = read_metrics(metrics)
            series.append({"label": name, "records": records, "metrics": metrics})
            if tensorboard:  # checked before anything is written
                logdir = folder / TENSORBOARD_DIR / tb_name / s
                for parent in (folder / TENSORBOARD_DIR, logdir.parent, logdir):
                    check_logdir(parent)
                exports.append((tensorboard_records(metrics), logdir))
        if not series:
            continue
        where = ", ".join(str(x["metrics"]) for x in series)
        folder.mkdir(parents=True, exist_ok=True)
        try:
            png = plot_curves(series, folder / f"curves-{s}.png", f"{s} training curves — {where}")
        except NoFiniteMetrics as e:
            raise DataError(where, None, str(e)) from None
        written.append({"stage": s, "png": str(png), "runs": [x["label"] for x in series]})
    for records, logdir in exports:
        write_tensorboard(records, logdir)
    if not written:
        raise RunError(
            "no metrics.jsonl of a completed "
            + "/".join(stages)
            + " stage in "
            + ", ".join(str(p) for p in paths)
        )
    if as_json:
        print_json({"curves": written})
        return
    if is_quiet():
        return
    table = summary_table("training curves")
    table.add_column("stage")
    table.add_column("runs")
    table.add_column("PNG")
    for w in written:
        table.add_row(w["stage"], ", ".join(w["runs"]), w["png"])
    console.print(table)
