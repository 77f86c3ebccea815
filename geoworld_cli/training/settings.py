"""Settings SFT and GRL share: their checks and the loop settings derived from a stage config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from geoworld_cli.config import check, check_between, check_seed
from geoworld_cli.device import check_device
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


def validate_common(cfg: Any) -> None:
    """Range checks for the fields SFTConfig and GRLConfig share (ConfigError naming the key)."""
    for key in ("lr", "start_lr", "final_lr"):
        value = getattr(cfg, key)
        check(0 <= value < float("inf"), key, value, "a finite number >= 0")
    check(cfg.lr > 0, "lr", cfg.lr, "a positive number")
    for key in ("warmup_steps", "constant_steps", "decay_steps", "nonfinite_retries"):
        value = getattr(cfg, key)
        check(value >= 0, key, value, "an integer >= 0")
    check(
        cfg.warmup_steps + cfg.constant_steps + cfg.decay_steps > 0,
        "constant_steps",
        cfg.constant_steps,
        "warmup_steps + constant_steps + decay_steps > 0",
    )
    if cfg.max_steps is not None:
        check(cfg.max_steps >= 1, "max_steps", cfg.max_steps, "an integer >= 1")
    check(cfg.batch_size >= 1, "batch_size", cfg.batch_size, "an integer >= 1")
    check(0 <= cfg.val_fraction < 1, "val_fraction", cfg.val_fraction, "a number in [0, 1)")
    check(cfg.checkpoint_every >= 1, "checkpoint_every", cfg.checkpoint_every, "an integer >= 1")
    check(cfg.log_every >= 1, "log_every", cfg.log_every, "an integer >= 1")
    check(cfg.weight_decay >= 0, "weight_decay", cfg.weight_decay, "a number >= 0")
    check(cfg.grad_clip >= 0, "grad_clip", cfg.grad_clip, "a number >= 0 (0 disables clipping)")
    check_device(cfg.device, training=True)
    check_common_bounds(cfg)


#: Upper bounds of the shared training options (memory: batch_size; time: the step counts).
MAX_BATCH_SIZE = 65536
MAX_TRAIN_STEPS = 10**9
MAX_WEIGHT = 1e6
#: Learning rates size nothing; the bound only keeps them float32-representable (a rate that
#: makes training diverge is caught by the non-finite guard, and tests use 1e30 for that).
MAX_LR = 1e30


def check_common_bounds(cfg: Any) -> None:
    """Upper bounds (and the seed range) of the options SFTConfig and GRLConfig share."""
    check_between(cfg.lr, "lr", 0.0, MAX_LR)
    check_between(cfg.start_lr, "start_lr", 0.0, MAX_LR)
    check_between(cfg.final_lr, "final_lr", 0.0, MAX_LR)
    for key in ("warmup_steps", "constant_steps", "decay_steps", "checkpoint_every", "log_every"):
        check_between(getattr(cfg, key), key, 0, MAX_TRAIN_STEPS)
    if cfg.max_steps is not None:
        check_between(cfg.max_steps, "max_steps", 1, MAX_TRAIN_STEPS)
    check_between(cfg.nonfinite_retries, "nonfinite_retries", 0, 1000)
    check_between(cfg.batch_size, "batch_size", 1, MAX_BATCH_SIZE)
    check_between(cfg.weight_decay, "weight_decay", 0.0, 100.0)
    check_between(cfg.grad_clip, "grad_clip", 0.0, MAX_WEIGHT)
    for key in ("predictive_weight", "instance_weight", "variance_weight", "variance_floor"):
        if getattr(cfg, key, None) is not None:  # None = the objective preset's value
            check_between(getattr(cfg, key), key, 0.0, MAX_WEIGHT)
    if hasattr(cfg, "temperature"):
        check_between(cfg.temperature, "temperature", 1e-6, 1e6)
    check_seed(cfg.seed)
    check_seed(cfg.val_seed, "val_seed")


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
