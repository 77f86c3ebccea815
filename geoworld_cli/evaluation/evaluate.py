"""The ``evaluate`` stage: gather plans of one or more runs into ``RUN/eval/results.{md,json}``.

The stage lives in the FIRST run given; its inputs are every gathered plan folder, so it is
skipped while none of them (and the config) changed, and ``geoworld status`` reports it stale
when a plan is rerun.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geoworld_cli.errors import RunError
from geoworld_cli.evaluation.config import EvaluateConfig
from geoworld_cli.evaluation.report import build_report, find_plan_sets, render_markdown
from geoworld_cli.run import RunDir, atomic_write_json, atomic_write_text, execute_stage
from geoworld_cli.run.artifacts import RESULTS_FILE, RESULTS_MD_FILE

STAGE_KEY = "evaluate"
OUT_DIR = "eval"


@dataclass
class EvaluateResult:
    skipped: bool
    out_dir: Path
    markdown_path: Path
    json_path: Path
    report: dict[str, Any]  # the content of results.json
    markdown: str


def plan_inputs(runs: list[RunDir], split: str = "test") -> dict[str, Path]:
    """Every completed plan folder of ``split`` in ``runs``, keyed "<run path>:<stage key>"."""
    return {
        f"{ps.run.root}:{ps.key}": ps.folder for run in runs for ps in find_plan_sets(run, split)
    }


def run_evaluate(
    runs: list[RunDir], cfg: EvaluateConfig, force: bool = False, out: Path | None = None
) -> EvaluateResult:
    """Evaluate every completed plan stage of ``runs``; write into ``out`` (default
    ``runs[0]/eval/``). The stage is recorded in the first run's manifest either way."""
    if not runs:
        raise RunError("evaluate needs at least one --run")
    roots = [r.root.resolve() for r in runs]
    if len(set(roots)) != len(roots):
        raise RunError("the same run was given twice: " + ", ".join(str(r.root) for r in runs))
    inputs = plan_inputs(runs, cfg.split)
    if not inputs:
        names = ", ".join(str(r.root) for r in runs)
        raise RunError(
            f"no completed plan stage of split '{cfg.split}' in {names}; run `geoworld plan` "
            f"first{' with --split ' + cfg.split if cfg.split != 'test' else ''}"
        )
    target = runs[0]

    def body(ctx) -> dict[str, Any]:
        report = build_report(
            runs,
            miou=cfg.miou,
            batch_size=cfg.batch_size,
            macc=cfg.macc,
            compare=[(a, b) for a, b in cfg.compare],
            default_compare=cfg.default_compare,
            resamples=cfg.resamples,
            bootstrap_seed=cfg.bootstrap_seed,
            split=cfg.split,
        )
        report["split"] = cfg.split
        atomic_write_json(ctx.out / RESULTS_FILE, report)
        atomic_write_text(ctx.out / RESULTS_MD_FILE, render_markdown(report))
        return {
            "rows": [row["label"] for row in report["rows"]],
            "horizons": report["horizons"],
            "miou_mode": cfg.miou,
            "macc_mode": cfg.macc,
            "results_md": str(ctx.out / RESULTS_MD_FILE),
            "results_json": str(ctx.out / RESULTS_FILE),
        }

    default_dir = OUT_DIR if cfg.split == "test" else f"{OUT_DIR}-{cfg.split}"
    out_dir = str(Path(out).resolve()) if out is not None else default_dir
    key = STAGE_KEY if cfg.split == "test" else f"{STAGE_KEY}.{cfg.split}"
    outcome = execute_stage(target, key, cfg, inputs, body, force=force, out_dir=out_dir)
    out = target.path(out_dir)
    md_path, json_path = out / RESULTS_MD_FILE, out / RESULTS_FILE
    report = json.loads(json_path.read_text())
    return EvaluateResult(
        skipped=outcome.skipped,
        out_dir=out,
        markdown_path=md_path,
        json_path=json_path,
        report=report,
        markdown=md_path.read_text(),
    )
