"""The training loop's interface: what a stage gives it (an :class:`Objective`), what it
returns (a :class:`TrainResult`) and what it raises when training diverges
(:class:`NonFiniteError`). ``sft.py`` and ``grl.py`` implement the protocol."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from geoworld_cli.errors import GeoWorldError


class NonFiniteError(GeoWorldError):
    """The loss, the gradients or the weights became NaN/inf (names the step; exit 1)."""

    exit_code = 1


class Objective(Protocol):
    """What the loop trains: a sampler over training items plus the loss of a batch."""

    #: Number of training items (windows or episodes); an epoch is ceil(items / batch) steps.
    num_train_items: int

    def sample(
        self, generator: torch.Generator, global_batch: int, rank: int, world: int, device
    ) -> Any:
        """Draw a global batch from ``generator`` and return this rank's slice, on ``device``."""

    def loss(self, model: nn.Module, batch: Any) -> tuple[Tensor, dict[str, float]]:
        """Scalar loss and float logs. ``model`` is the WorldModel or its DDP wrapper."""

    def validation(
        self, batch_size: int, rank: int, world: int, device
    ) -> Iterator[tuple[Any, int]]:
        """This rank's share of the validation set as (batch, number of items) pairs."""


@dataclass
class TrainResult:
    """What a finished training loop reports (floats are None when not measured).

    ``samples_per_s``/``steps_per_s`` count only time inside optimiser steps of this process
    (not validation, checkpoints or start-up); ``wall_s`` is the whole loop.
    """

    steps: int
    epochs: float
    resumed_from: int | None
    final_train_loss: float | None
    final_val_loss: float | None
    best_val_loss: float | None
    curvature: float
    target_spread: float | None
    samples_per_s: float | None
    steps_per_s: float | None
    wall_s: float
    retries: int
    checkpoint: str
    device: str
    world_size: int
