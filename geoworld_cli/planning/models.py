"""The world model a plan searches: finding its checkpoint, loading and checking it, encoding
the start and goal states of episodes.

States, in float32: s_1 = ``model.encode(x_1)`` (the online projection, what the predictor is
fed in training) and the goal = ``model.encode_target(x_{T+1})`` (the EMA target projection,
what predictions are trained to match); ``goal_projection = "online"`` encodes the goal with
the online projection instead. The ground-truth sequence's energy is computed the same way.

What the model *is* (geometry, objective, training seed) is read from its checkpoint's stage in
one place: ``evaluation/identity.py`` ``model_run_identity``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

from geoworld_cli.errors import ConfigError


def load_model(path: Path, device: torch.device):
    """The world model of a checkpoint, in eval mode, float32, on ``device``."""
    from geoworld_cli.models.checkpoint import load_world_model

    model = load_world_model(path)
    return model.to(device=device, dtype=torch.float32).eval()


def check_model(model, path: Path, store, num_actions: int, horizon: int) -> None:
    """ConfigError when the checkpoint does not fit the features, vocabulary or horizon."""
    mc = model.config
    if mc.feature_dim != store.dim:
        raise ConfigError(
            f"{path}: model expects {mc.feature_dim}-d features but the extract {store.root} "
            f"has {store.dim}-d ones (another encoder?); train on this extract"
        )
    if mc.num_actions != num_actions:
        raise ConfigError(
            f"{path}: model has {mc.num_actions} step classes but the dataset has "
            f"{num_actions} (another vocabulary?)"
        )
    if getattr(mc, "positional", "learned") == "learned" and horizon > mc.max_steps:
        raise ConfigError(
            f"horizon {horizon} exceeds max_steps = {mc.max_steps} of the model {path}"
        )


class ModelStates:
    """``episodes -> (s1, goal)``: encoded start and goal states (float32, on the model's
    device), see the module docstring for the projections used."""

    def __init__(self, model, store, device: torch.device, goal_projection: str = "target"):
        self.model = model
        self.store = store
        self.device = device
        self.goal_projection = goal_projection

    @torch.no_grad()
    def __call__(self, episodes: Sequence) -> tuple[Tensor, Tensor]:
        import numpy as np

        x = self.store.episode_states(episodes)  # (E, T+1, D)
        x = torch.from_numpy(np.ascontiguousarray(x)).to(self.device, torch.float32)
        s1 = self.model.encode(x[:, 0]).float()
        goal_enc = self.model.encode
        if self.goal_projection == "target" and hasattr(self.model, "encode_target"):
            goal_enc = self.model.encode_target
        goal = goal_enc(x[:, -1]).float()
        return s1, goal
