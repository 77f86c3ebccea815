"""Stage plumbing the ``sft`` and ``grl`` stages share: the resume key, the stage result and
``summary.json``, and the schedule as recorded in it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geoworld_cli.run.artifacts import SUMMARY_FILE
from geoworld_cli.training.distributed import DistContext
from geoworld_cli.training.schedule import WSDSchedule

#: Config fields that do not change what is computed: a checkpoint written under other values
#: of these still resumes.
NOT_IN_RESUME_KEY = ("device", "checkpoint_every", "log_every", "nonfinite_retries")


def resume_key(cfg: Any, inputs: dict[str, Path]) -> str:
    """Hash of the config (less :data:`NOT_IN_RESUME_KEY`), the inputs' fingerprints (not
    their paths, so ``--from ./a`` and ``--from /abs/a`` resume the same checkpoint) and the
    code version (a checkpoint of other code is not resumed: the stage retrains)."""
    from geoworld_cli.run.fingerprint import config_hash, path_fingerprint, to_jsonable
    from geoworld_cli.run.provenance import code_version

    values = {k: v for k, v in to_jsonable(cfg).items() if k not in NOT_IN_RESUME_KEY}
    prints = {name: path_fingerprint(p) for name, p in inputs.items()}
    return config_hash({"config": values, "inputs": prints, "code": code_version()})


@dataclass
class TrainingStageResult:
    """What ``run_sft``/``run_grl`` return (also the stage's manifest result and summary.json).

    ``summary`` holds everything (data counts, model config, schedule); the attributes are the
    numbers the CLI's summary table shows.
    """

    stage: str
    skipped: bool
    steps: int
    final_train_loss: float | None
    final_val_loss: float | None
    curvature: float | None
    target_spread: float | None
    samples_per_s: float | None
    wall_s: float | None
    checkpoint: str
    summary: dict[str, Any]

    @classmethod
    def from_summary(cls, stage: str, summary: dict[str, Any], skipped: bool):
        train = summary.get("training", {})
        return cls(
            stage=stage,
            skipped=skipped,
            steps=int(train.get("steps", 0)),
            final_train_loss=train.get("final_train_loss"),
            final_val_loss=train.get("final_val_loss"),
            curvature=train.get("curvature"),
            target_spread=train.get("target_spread"),
            samples_per_s=train.get("samples_per_s"),
            wall_s=train.get("wall_s"),
            checkpoint=str(train.get("checkpoint", "")),
            summary=summary,
        )

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def write_summary(out: Path, summary: dict[str, Any], dist_ctx: DistContext) -> None:
    """``summary.json`` and the stage's ``curves.png`` (rank 0, atomic)."""
    from geoworld_cli.run.atomic import atomic_write_json

    if dist_ctx.is_main:
        atomic_write_json(out / SUMMARY_FILE, summary)
        from geoworld_cli.analysis.curves import write_stage_curves

        write_stage_curves(out)  # curves.png (+ TensorBoard events with --tensorboard)


def schedule_dict(schedule: WSDSchedule) -> dict[str, Any]:
    """The schedule's fields plus ``total_steps``, as recorded in ``summary.json``."""
    return {**dataclasses.asdict(schedule), "total_steps": schedule.total_steps}
