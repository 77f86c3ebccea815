"""The loop settings the trainer reads, derived from a stage config (``training/config.py``
holds the shared settings themselves and their checks)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from geoworld_cli.training.schedule import WSDSchedule


@dataclass(frozen=True)
class TrainerSettings:
    """Loop settings common to SFT and GRL (see the stage configs for their meaning)."""

    schedule: WSDSchedule
    batch_size: int
    weight_decay: float
    grad_clip: float
    checkpoint_every: int
    log_every: int
    seed: int
    amp: bool = False
    nonfinite_retries: int = 0

    @property
    def total_steps(self) -> int:
        return self.schedule.total_steps


def settings_from(cfg: Any) -> TrainerSettings:
    """The loop settings of a stage config (SFTConfig or GRLConfig); ``max_steps`` rescales the
    warmup/constant/decay phases to that many steps (see :meth:`WSDSchedule.scaled_to`)."""
    schedule = WSDSchedule(
        start_lr=cfg.start_lr,
        lr=cfg.lr,
        final_lr=cfg.final_lr,
        warmup_steps=cfg.warmup_steps,
        constant_steps=cfg.constant_steps,
        decay_steps=cfg.decay_steps,
    )
    if cfg.max_steps is not None:
        schedule = schedule.scaled_to(cfg.max_steps)
    return TrainerSettings(
        schedule=schedule,
        batch_size=cfg.batch_size,
        weight_decay=cfg.weight_decay,
        grad_clip=cfg.grad_clip,
        checkpoint_every=cfg.checkpoint_every,
        log_every=cfg.log_every,
        seed=cfg.seed,
        amp=cfg.amp,
        nonfinite_retries=cfg.nonfinite_retries,
    )
