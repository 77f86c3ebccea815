"""The ``evaluate`` stage: gather plans of one or more runs into ``RUN/eval/results.{md,json}``.

The stage lives in the FIRST run given; its inputs are every gathered plan folder, so it is
skipped while none of them (and the config) changed, and ``geoworld status`` reports it stale
when a plan is rerun.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from geoworld_cli.config import check, check_between, check_seed
from geoworld_cli.errors import ConfigError, RunError
from geoworld_cli.evaluation.report import build_report, find_plan_sets, render_markdown
from geoworld_cli.run import RunDir, atomic_write_json, atomic_write_text, execute_stage
from geoworld_cli.run.artifacts import RESULTS_FILE, RESULTS_MD_FILE

STAGE_KEY = "evaluate"
OUT_DIR = "eval"


@dataclass
class EvaluateConfig:
    """Options of ``geoworld evaluate``.

    miou: which mIoU convention (benchmarks.md §3.3); "sequence" is the intended definition.
    batch_size: episodes per mini-batch, in test-set order, for the batch-dependent mIoU
        conventions: required by "batch", optional for "cumulative" (sets then reset per
        batch; without it they accumulate over the whole test set), meaningless otherwise.
    macc: "micro" per-step accuracy (the default) or "macro_precision" (P3IV's "mAcc").
    split: which plans to evaluate: "test" (the default) or "val" (the held-out training
        videos every choice is made on); written to ``eval/`` and ``eval-val/`` respectively.
    compare: pairs [A, B] of row selectors (a label as printed, or a 1-based row number) whose
        paired bootstrap interval of A − B is reported; default_compare adds hyperbolic −
        Euclidean for every pair of rows alike but in geometry. resamples / bootstrap_seed:
        the bootstrap's resamples and generator seed (``evaluation/bootstrap.py``).
    """

    split: str = "test"
    miou: Literal["sequence", "batch", "cumulative", "bitwise"] = "sequence"
    batch_size: int | None = None
    macc: Literal["micro", "macro_precision"] = "micro"
    compare: list[list[str]] = field(default_factory=list)
    default_compare: bool = True
    resamples: int = 10_000
    bootstrap_seed: int = 0

    def validate(self) -> None:
        for pair in self.compare:
            check(
                isinstance(pair, list | tuple) and len(pair) == 2,
                "compare",
                pair,
                "pairs of two row selectors [A, B]",
            )
        check_between(self.resamples, "resamples", 100, 10_000_000)
        check_seed(self.bootstrap_seed, "bootstrap_seed")
        if self.batch_size is not None:
            check_between(self.batch_size, "batch_size", 1, 10_000_000)
        if self.batch_size is not None:
            check(self.batch_size >= 1, "batch_size", self.batch_size, "a positive integer")
            check_between(self.batch_size, "batch_size", 1, 10**9)
            if self.miou not in ("batch", "cumulative"):
                raise ConfigError(
                    f"batch_size = {self.batch_size} only applies to miou = 'batch' or "
                    f"'cumulative' (got miou = {self.miou!r})"
                )
        elif self.miou == "batch":
            raise ConfigError("miou = 'batch' needs batch_size (e.g. --batch-size 256, as in PDPP)")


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
