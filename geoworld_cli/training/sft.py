"""``geoworld sft``: supervised fine-tuning of projection + predictor on cached features.

L_SFT = λ·L_TF + (1 − λ)·L_rollout (+ the InfoNCE anti-collapse term; ``training/losses.py``),
learned from every training video's whole step sequence, cut into windows of ``window`` steps
(``training/data.py``). Reads ``extract/`` (this run or ``--from``), writes ``RUN/sft/``:
``model.safetensors``, ``trainer_state.safetensors``, ``metrics.jsonl``, ``summary.json``.

A run killed at any point resumes from its last checkpoint when rerun with the same config.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch

from geoworld_cli.config import check, check_between
from geoworld_cli.run.rundir import RunDir
from geoworld_cli.run.stage import StageContext
from geoworld_cli.training.distributed import DistContext, init_distributed, run_stage_on_ranks
from geoworld_cli.training.losses import AntiCollapse, Batch, LossTerms, sft_loss, sft_terms
from geoworld_cli.training.objectives import (
    ObjectiveName,
    anti_collapse_for,
    check_objective,
    model_overrides,
)
from geoworld_cli.training.settings import settings_from, validate_common
from geoworld_cli.training.stage import (
    TrainingStageResult,
    resume_key,
    schedule_dict,
    write_summary,
)
from geoworld_cli.training.trainer import Trainer

STAGE = "sft"


@dataclass
class SFTConfig:
    """Settings of ``geoworld sft`` (recipe table ``[sft]``).

    Objective: ``objective`` = "paper" (the default: the paper's fixed exp₀ projection,
    non-contrastive; it planned better on validation episodes, docs/RESULTS.md) or
    "anticollapse" (trainable projection + InfoNCE terms); see ``training/objectives.py``.
    Model: ``geometry``, ``preset`` and the optional overrides ``curvature`` (initial c),
    ``learn_curvature``, ``ema_decay``, ``dropout`` (None keeps the preset's value).
    Loss: ``lam`` weighs teacher forcing against the 2-step rollout; ``predictive_weight``,
    ``instance_weight``, ``temperature``, ``variance_weight``, ``variance_floor`` are the
    anti-collapse terms (``training/losses.py`` ``AntiCollapse``; None = the objective's value).
    Data: ``window`` steps per sampled window; ``val_fraction`` of the training videos (by
    video, seeded by ``val_seed``, not by ``seed``: runs of every seed hold out the same videos,
    which ``geoworld plan --split val`` plans) is held out for validation.
    Optimiser: AdamW with ``weight_decay`` (not on biases, norms, log c, log α), gradient-norm
    clip ``grad_clip`` (0 = off), learning rate ``start_lr`` → ``lr`` over ``warmup_steps``,
    ``constant_steps`` at ``lr``, ``decay_steps`` down to ``final_lr``; ``max_steps`` rescales
    the three phases to that many steps. ``batch_size`` is the global batch (all processes).
    Loop: checkpoint every ``checkpoint_every`` steps, a metrics line every ``log_every``;
    ``nonfinite_retries`` restarts from the last checkpoint after a NaN/inf before giving up;
    ``device`` auto/cpu/cuda; ``amp`` = bf16 autocast of the loss on CUDA (the geometry
    disables it for its maps and distances, which stay float32).
    """

    objective: ObjectiveName = "paper"
    geometry: Literal["hyperbolic", "euclidean"] = "hyperbolic"
    preset: Literal["tiny", "small", "base", "paper"] = "small"
    curvature: float | None = None
    learn_curvature: bool | None = None
    ema_decay: float | None = None
    dropout: float | None = None
    lam: float = 0.5
    predictive_weight: float | None = None
    instance_weight: float | None = None
    temperature: float = AntiCollapse.temperature
    variance_weight: float | None = None
    variance_floor: float = AntiCollapse.variance_floor
    window: int = 8
    lr: float = 4.25e-4
    start_lr: float = 7.5e-5
    final_lr: float = 0.0
    warmup_steps: int = 100
    constant_steps: int = 1800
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
        check_objective(self.objective)
        validate_common(self)
        check(0 <= self.lam <= 1, "lam", self.lam, "a number in [0, 1]")
        check(self.window >= 1, "window", self.window, "an integer >= 1")
        check_between(self.window, "window", 1, 4096)
        if self.curvature is not None:
            check(self.curvature > 0, "curvature", self.curvature, "a positive number")
            check_between(self.curvature, "curvature", 0.0, 1e4)
        for key in ("ema_decay", "dropout"):
            value = getattr(self, key)
            if value is not None:
                check_between(value, key, 0.0, 1.0)
        self.anti_collapse().validate()

    def anti_collapse(self) -> AntiCollapse:
        return anti_collapse_for(self, self.objective)


class SFTResult(TrainingStageResult):
    """Result of :func:`run_sft` (see :class:`TrainingStageResult`)."""


def _sft_step_loss(model, batch: Batch, lam: float, reg: AntiCollapse):
    return sft_loss(model, batch, lam, reg)


class SFTObjective:
    """Windows of whole training sequences under the SFT loss."""

    def __init__(self, data, lam: float, reg: AntiCollapse):
        self.data = data
        self.lam = lam
        self.reg = reg
        self.num_train_items = len(data.train)

    def sample(self, generator, global_batch, rank, world, device) -> Batch:
        return self.data.train.sample(generator, global_batch, rank, world, device)

    def loss(self, model, batch: Batch):
        # Through model(...) so that a DDP wrapper all-reduces the gradients.
        return model(_sft_step_loss, batch, self.lam, self.reg)

    def terms(self, model, batch: Batch) -> LossTerms:
        """The loss split in prediction and regulariser parts (``pred_grad_share``)."""
        return sft_terms(model, batch, self.lam, self.reg)

    def validation(self, batch_size, rank, world, device):
        return self.data.val.batches(batch_size, rank, world, device)


def build_model_config(cfg: SFTConfig, feature_dim: int, num_actions: int):
    """The ModelConfig for this SFT: the preset, the data's dimensions and the overrides."""
    from geoworld_cli.models.config import ModelConfig, preset_config

    overrides: dict[str, Any] = {
        "geometry": cfg.geometry,
        "feature_dim": feature_dim,
        "num_actions": num_actions,
        "max_steps": max(ModelConfig.max_steps, cfg.window),
        **model_overrides(cfg.objective, feature_dim),
    }
    for key in ("curvature", "learn_curvature", "ema_decay", "dropout"):
        value = getattr(cfg, key)
        if value is not None:
            overrides[key] = value
    return preset_config(cfg.preset, **overrides)


def _body(
    ctx: StageContext,
    cfg: SFTConfig,
    inputs: dict[str, Path],
    dist_ctx: DistContext,
    force: bool,
    progress: bool,
) -> dict[str, Any]:
    from geoworld_cli.data.features import FeatureStore
    from geoworld_cli.models.checkpoint import save_world_model
    from geoworld_cli.models.world_model import WorldModel
    from geoworld_cli.training.data import build_training_data, sft_windows

    store = FeatureStore.open(inputs["extract"])
    ds = store.dataset()
    data = build_training_data(
        store, ds, sft_windows(cfg.window), cfg.window, cfg.val_fraction, cfg.val_seed
    )
    model_cfg = build_model_config(cfg, store.dim, len(ds.vocabulary))
    torch.manual_seed(cfg.seed)
    model = WorldModel(model_cfg).to(dist_ctx.device)
    if dist_ctx.rank:
        torch.manual_seed(cfg.seed + dist_ctx.rank)  # own dropout stream per process
    settings = settings_from(cfg)
    trainer = Trainer(
        model,
        SFTObjective(data, cfg.lam, cfg.anti_collapse()),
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
        "objective": cfg.objective,
        "seed": cfg.seed,
        "training": dataclasses.asdict(result),
        "data": data.summary(),
        "val_video_ids": data.val_videos,
        "model": model_cfg.to_dict(),
        "parameters": sum(p.numel() for p in model.parameters() if p.requires_grad),
        "schedule": schedule_dict(settings.schedule),
        "extract": str(inputs["extract"]),
        "encoder": store.encoder,
    }
    write_summary(ctx.out, summary, dist_ctx)
    return summary


def run_sft(run: RunDir, cfg: SFTConfig, force: bool = False, progress: bool = True) -> SFTResult:
    """Train (or resume, or skip when up to date) the SFT stage of ``run``.

    Under ``torchrun`` (``WORLD_SIZE > 1``) every process calls this; rank 0 owns the stage
    record and the files. Raises RunError when no extract completed in ``run`` or its
    ``--from`` source, NonFiniteError when training diverges.
    """
    extract_dir = run.find("extract").path("extract")
    inputs = {"extract": extract_dir}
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
    return SFTResult.from_summary(STAGE, outcome.result, outcome.skipped)
