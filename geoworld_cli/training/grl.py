"""``geoworld grl``: Geometric RL refinement of the SFT world model.

L_GRL = Σ_t γ^{t-1} d(ŝ_{t+1}, s̄_{t+1}) + β·L_Δ (+ InfoNCE; ``training/losses.py``) over the
full autoregressive rollout of the ground-truth actions, on every training episode of horizon
``min_horizon..horizon`` (padded to ``horizon`` with a mask; ``training/data.py``). Starts from
``RUN/sft/model.safetensors`` of the run where ``sft`` completed (this one or ``--from``); the
model config comes from that checkpoint. Writes ``RUN/grl/`` like ``sft`` writes ``RUN/sft/``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from geoworld_cli.config import check, check_between
from geoworld_cli.errors import ConfigError, RunError
from geoworld_cli.run.artifacts import MODEL_FILE, SUMMARY_FILE
from geoworld_cli.run.rundir import RunDir
from geoworld_cli.run.stage import StageContext
from geoworld_cli.training.distributed import DistContext, init_distributed, run_stage_on_ranks
from geoworld_cli.training.losses import AntiCollapse, Batch, LossTerms, grl_terms
from geoworld_cli.training.objectives import (
    ObjectiveName,
    anti_collapse_for,
    check_objective,
    freeze_for_grl,
)
from geoworld_cli.training.settings import settings_from, validate_common
from geoworld_cli.training.stage import (
    TrainingStageResult,
    resume_key,
    schedule_dict,
    write_summary,
)
from geoworld_cli.training.trainer import Trainer

STAGE = "grl"


@dataclass
class GRLConfig:
    """Settings of ``geoworld grl`` (recipe table ``[grl]``).

    Objective: ``objective`` "paper" (predictor only, non-contrastive) or "anticollapse"
    (``training/objectives.py``); None = the objective the SFT checkpoint was trained with.
    Loss: discount ``gamma``, triangle weight ``beta``, ``triangle`` = "slack" (geodesic slack,
    the default) or "hinge" (the paper's literal form, identically 0 for a metric; kept for the
    ablation); anti-collapse terms as in SFT; ``negatives`` corrupted action sequences per
    episode weighed by ``negative_weight`` in a sequence-level InfoNCE on the final energy
    (``training/sequence_contrast.py``; 0 = off, and 0 under objective "paper"). Data:
    episodes of ``min_horizon..horizon`` steps.
    The optimiser/schedule/loop fields mean what they mean for :class:`SFTConfig`.
    """

    objective: ObjectiveName | None = None
    gamma: float = 0.99
    beta: float = 0.1
    triangle: Literal["slack", "hinge"] = "slack"
    horizon: int = 6
    min_horizon: int = 1
    negatives: int = 0
    negative_weight: float = 1.0
    predictive_weight: float | None = None
    instance_weight: float | None = None
    temperature: float = AntiCollapse.temperature
    variance_weight: float | None = None
    variance_floor: float = AntiCollapse.variance_floor
    lr: float = 2e-4
    start_lr: float = 5e-5
    final_lr: float = 0.0
    warmup_steps: int = 50
    constant_steps: int = 400
    decay_steps: int = 100
    batch_size: int = 64
    max_steps: int | None = None
    seed: int = 0
    val_seed: int = 0
    val_fraction: float = 0.1
    checkpoint_every: int = 200
    log_every: int = 10
    weight_decay: float = 0.04
    grad_clip: float = 1.0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: bool = False
    nonfinite_retries: int = 0

    def validate(self) -> None:
        if self.objective is not None:
            check_objective(self.objective)
        validate_common(self)
        check(0 < self.gamma <= 1, "gamma", self.gamma, "a number in (0, 1]")
        check(self.beta >= 0, "beta", self.beta, "a number >= 0")
        check(self.horizon >= 1, "horizon", self.horizon, "an integer >= 1")
        check_between(self.beta, "beta", 0.0, 1e6)
        check_between(self.horizon, "horizon", 1, 4096)
        check(
            1 <= self.min_horizon <= self.horizon,
            "min_horizon",
            self.min_horizon,
            f"an integer in [1, horizon = {self.horizon}]",
        )
        check_between(self.negatives, "negatives", 0, 1024)
        check_between(self.negative_weight, "negative_weight", 0.0, 1e6)
        self.anti_collapse(self.objective or "anticollapse")
        self.check_objective(self.objective)

    def check_objective(self, objective: str | None) -> None:
        """The paper's GRL is non-contrastive: no sequence negatives under it."""
        if objective == "paper" and self.negatives > 0 and self.negative_weight > 0:
            raise ConfigError(
                f"invalid negatives = {self.negatives} with objective 'paper': the paper's GRL "
                "is non-contrastive; use --negatives 0 or --objective anticollapse"
            )

    def anti_collapse(self, objective: str) -> AntiCollapse:
        return anti_collapse_for(self, objective)


class GRLResult(TrainingStageResult):
    """Result of :func:`run_grl` (see :class:`TrainingStageResult`)."""


def _grl_step_terms(model, batch: Batch, cfg: GRLConfig, reg) -> LossTerms:
    s1 = model.encode(batch.features[:, 0])
    targets = model.encode_target(batch.features[:, 1:])
    return grl_terms(
        model,
        s1,
        batch.actions,
        targets,
        cfg.gamma,
        cfg.beta,
        cfg.triangle,
        mask=batch.mask,
        reg=reg,
        features=batch.features,  # the instance anti-collapse term needs them
        negatives=cfg.negatives,
        negative_weight=cfg.negative_weight,
    )


def _grl_step_loss(model, batch: Batch, cfg: GRLConfig, reg):
    terms = _grl_step_terms(model, batch, cfg, reg)
    return terms.total, terms.logs


class GRLObjective:
    """Training episodes under the GRL loss."""

    def __init__(self, data, cfg: GRLConfig, objective: str):
        self.data = data
        self.cfg = cfg
        self.reg = cfg.anti_collapse(objective)
        self.num_train_items = len(data.train)

    def sample(self, generator, global_batch, rank, world, device) -> Batch:
        return self.data.train.sample(generator, global_batch, rank, world, device)

    def loss(self, model, batch: Batch):
        return model(_grl_step_loss, batch, self.cfg, self.reg)

    def terms(self, model, batch: Batch) -> LossTerms:
        """The loss split in prediction and regulariser parts (``pred_grad_share``)."""
        return _grl_step_terms(model, batch, self.cfg, self.reg)

    def validation(self, batch_size, rank, world, device):
        return self.data.val.batches(batch_size, rank, world, device)


def sft_checkpoint(run: RunDir) -> Path:
    """``sft/model.safetensors`` of the run where sft completed; RunError if it is missing."""
    path = run.find("sft").path("sft", MODEL_FILE)
    if not path.is_file():
        raise RunError(f"{path}: the SFT checkpoint is missing; rerun `geoworld sft --force`")
    return path


def sft_objective(checkpoint: Path) -> str:
    """The objective the SFT checkpoint was trained with (its summary.json; runs from before
    the presets were anticollapse)."""
    import json

    try:
        summary = json.loads((checkpoint.parent / SUMMARY_FILE).read_text())
    except (OSError, ValueError):
        return "anticollapse"
    value = summary.get("objective", "anticollapse") if isinstance(summary, dict) else None
    return check_objective(value)


def _check_compatible(model_cfg, store, ds, cfg: GRLConfig, checkpoint: Path) -> None:
    if model_cfg.feature_dim != store.dim:
        raise RunError(
            f"{checkpoint}: model expects {model_cfg.feature_dim}-d features but the extract "
            f"{store.root} has {store.dim}-d ones (another encoder?); rerun sft on this extract"
        )
    if model_cfg.num_actions != len(ds.vocabulary):
        raise RunError(
            f"{checkpoint}: model has {model_cfg.num_actions} step classes but the extract's "
            f"dataset has {len(ds.vocabulary)}; rerun sft on this extract"
        )
    if cfg.horizon > model_cfg.max_steps:
        raise RunError(
            f"invalid horizon = {cfg.horizon}: the SFT model accepts at most max_steps = "
            f"{model_cfg.max_steps} steps ({checkpoint})"
        )


def _body(
    ctx: StageContext,
    cfg: GRLConfig,
    inputs: dict[str, Path],
    dist_ctx: DistContext,
    force: bool,
    progress: bool,
) -> dict[str, Any]:
    from geoworld_cli.data.features import FeatureStore
    from geoworld_cli.models.checkpoint import load_world_model, save_world_model
    from geoworld_cli.training.data import build_training_data, grl_windows

    store = FeatureStore.open(inputs["extract"])
    ds = store.dataset()
    model = load_world_model(inputs["sft"])
    _check_compatible(model.config, store, ds, cfg, inputs["sft"])
    model = model.to(dist_ctx.device)
    objective = cfg.objective or sft_objective(inputs["sft"])
    cfg.check_objective(objective)
    freeze_for_grl(model, objective)
    torch.manual_seed(cfg.seed + dist_ctx.rank)
    data = build_training_data(
        store,
        ds,
        grl_windows(cfg.min_horizon, cfg.horizon),
        cfg.horizon,
        cfg.val_fraction,
        cfg.val_seed,
    )
    settings = settings_from(cfg)
    trainer = Trainer(
        model,
        GRLObjective(data, cfg, objective),
        settings,
        ctx.out,
        resume_key(cfg, inputs),
        dist_ctx,
        STAGE,
        save_model=save_world_model,
        fresh=force,
        progress=progress,
    )
    result = trainer.fit()
    summary = {
        "stage": STAGE,
        "objective": objective,
        "seed": cfg.seed,
        "training": dataclasses.asdict(result),
        "data": data.summary(),
        "val_video_ids": data.val_videos,
        "model": model.config.to_dict(),
        "parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "schedule": schedule_dict(settings.schedule),
        "extract": str(inputs["extract"]),
        "init_checkpoint": str(inputs["sft"]),
    }
    write_summary(ctx.out, summary, dist_ctx)
    return summary


def run_grl(run: RunDir, cfg: GRLConfig, force: bool = False, progress: bool = True) -> GRLResult:
    """Refine the SFT model of ``run`` (or its ``--from`` source) with GRL.

    Raises RunError when sft or extract has not completed, or the SFT model does not fit the
    extract (feature dimension, step vocabulary, horizon > the model's max_steps).
    """
    inputs = {"extract": run.find("extract").path("extract"), "sft": sft_checkpoint(run)}
    dist_ctx = init_distributed(cfg.device)
    try:
        outcome = run_stage_on_ranks(
            dist_ctx,
            run,
            STAGE,
            cfg,
            inputs,
            lambda ctx: _body(ctx, cfg, inputs, dist_ctx, force, progress),
            force=force,
        )
    finally:
        dist_ctx.close()
    return GRLResult.from_summary(STAGE, outcome.result, outcome.skipped)
