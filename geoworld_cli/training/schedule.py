"""Warmup–constant–decay ("WSD") learning-rate schedule, as a pure function of the step.

V-JEPA 2-AC trains with this shape (facebookresearch/vjepa2 ``WSDSchedule``; notes/vjepa2.md
§1.5): a linear warmup from ``start_lr`` to ``lr``, a constant phase at ``lr``, then a linear
decay to ``final_lr``. ``step`` counts optimiser steps already taken, so the first update uses
``lr_at(0) == start_lr``; the peak ``lr`` is reached at ``step == warmup_steps`` and
``final_lr`` at ``step == total_steps`` (and stays there beyond it).

Because the value depends on nothing but the step, resuming a run needs only the step count.
"""

from __future__ import annotations

from dataclasses import dataclass

from geoworld_cli.config import check


@dataclass(frozen=True)
class WSDSchedule:
    """Learning rates (1/step units of the optimiser) and phase lengths (optimiser steps)."""

    start_lr: float
    lr: float
    final_lr: float
    warmup_steps: int
    constant_steps: int
    decay_steps: int

    def __post_init__(self) -> None:
        for key in ("start_lr", "lr", "final_lr"):
            value = getattr(self, key)
            check(value >= 0 and value < float("inf"), key, value, "a finite number >= 0")
        for key in ("warmup_steps", "constant_steps", "decay_steps"):
            value = getattr(self, key)
            check(isinstance(value, int) and value >= 0, key, value, "an integer >= 0")
        check(self.total_steps > 0, "warmup_steps", self.warmup_steps, "phases summing to > 0")

    @property
    def total_steps(self) -> int:
        return self.warmup_steps + self.constant_steps + self.decay_steps

    def lr_at(self, step: int) -> float:
        """Learning rate for the update that follows ``step`` completed steps (step >= 0)."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        if step < self.warmup_steps:
            return self.start_lr + (self.lr - self.start_lr) * step / self.warmup_steps
        decay_start = self.warmup_steps + self.constant_steps
        if step < decay_start:
            return self.lr
        if step >= self.total_steps:
            return self.final_lr
        return self.lr + (self.final_lr - self.lr) * (step - decay_start) / self.decay_steps

    def scaled_to(self, total_steps: int) -> WSDSchedule:
        """The same shape over ``total_steps`` steps: each phase keeps its share (rounded).

        Used when ``--max-steps`` shortens (or lengthens) a recipe's schedule, so a short run
        still warms up and decays. Rounding error goes to the constant phase.
        """
        check(isinstance(total_steps, int) and total_steps > 0, "max_steps", total_steps, "> 0")
        if total_steps == self.total_steps:
            return self
        scale = total_steps / self.total_steps
        warmup = round(self.warmup_steps * scale)
        decay = round(self.decay_steps * scale)
        if warmup + decay > total_steps:  # only possible without a constant phase
            decay = total_steps - warmup
        return WSDSchedule(
            start_lr=self.start_lr,
            lr=self.lr,
            final_lr=self.final_lr,
            warmup_steps=warmup,
            constant_steps=total_steps - warmup - decay,
            decay_steps=decay,
        )
