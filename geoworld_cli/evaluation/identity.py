"""What a plan stage is, as data: written into its ``summary.json`` (key ``identity``) and the
metadata of its ``plans.parquet``, read back by ``evaluate`` instead of parsing stage names.

Fields: ``method``, ``label`` (method with ``_task`` / ``_prior``), ``checkpoint``,
``horizon``, ``split``, ``prior_weight`` (0 without a prior), ``restrict_to_task``,
``plan_seed``; for a plan over a model also ``geometry``, ``objective`` (``"paper"`` or
``"anticollapse"``; ``"anticollapse"`` when the training config predates the field),
``training_seed`` (seed of the checkpoint's stage), ``model_preset`` and ``training_run``
(the run that trained it), all read from the checkpoint stage's resolved config in the
manifest (the sft stage's, for what grl inherits from it).
"""

from __future__ import annotations

from typing import Any

from geoworld_cli.errors import RunError
from geoworld_cli.run.rundir import RunDir

DEFAULT_OBJECTIVE = "anticollapse"


def _stage_config(run: RunDir, stage: str) -> tuple[RunDir | None, dict[str, Any]]:
    try:
        owner = run.find(stage)
    except RunError:
        return None, {}
    config = (owner.record(stage) or {}).get("config")
    return owner, config if isinstance(config, dict) else {}


def training_identity(run: RunDir, checkpoint: str) -> dict[str, Any]:
    """geometry / objective / training seed / preset of the model a plan searched."""
    owner, config = _stage_config(run, checkpoint)
    _, sft = _stage_config(run, "sft") if checkpoint != "sft" else (owner, config)
    model = config.get("model") if isinstance(config.get("model"), dict) else {}
    return {
        "geometry": config.get("geometry") or model.get("geometry") or sft.get("geometry"),
        "objective": config.get("objective") or sft.get("objective") or DEFAULT_OBJECTIVE,
        "training_seed": config.get("seed"),
        "model_preset": config.get("preset") or sft.get("preset"),
        "training_run": str(owner.root) if owner is not None else None,
    }


def plan_identity(run: RunDir, cfg: Any) -> dict[str, Any]:
    """The identity of ``cfg``'s plan stages in ``run`` (all but ``horizon``)."""
    out: dict[str, Any] = {
        "method": cfg.method,
        "label": cfg.label,
        "checkpoint": cfg.checkpoint,
        "split": cfg.split,
        "prior_weight": cfg.prior_weight if cfg.uses_prior else 0.0,
        "restrict_to_task": bool(cfg.restrict_to_task),
        "plan_seed": cfg.seed,
        "tag": getattr(cfg, "tag", ""),
    }
    if cfg.checkpoint in ("sft", "grl"):
        out.update(training_identity(run, cfg.checkpoint))
    return out
