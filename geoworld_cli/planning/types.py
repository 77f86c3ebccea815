"""What every planner needs from a world model, what every planner returns, and shared helpers.

A planner only needs two calls of the world model (:class:`RolloutModel`):

- ``rollout(s1 (B, S), actions (B, T) int64 | (B, T, A) float) -> (B, T, S)``: the predicted
  states ŝ_2 .. ŝ_{T+1} after each action;
- ``energy(states (..., S), goal (..., S)) -> (...)``: the geometry's distance (geodesic on the
  Poincaré ball, mean L1 for the Euclidean baseline).

Planning minimises the *terminal* energy ``energy(rollout(s1, a)[:, -1], goal)``; intermediate
predictions are not scored (as in V-JEPA 2-AC, ``docs/REFERENCES.md`` §3).

Every planner exposes ``plan(episodes) -> Plans`` (:class:`Planner`), so the plan stage treats
CEM and the baselines alike.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import torch
from torch import Tensor

from geoworld_cli.errors import ConfigError

if TYPE_CHECKING:
    from geoworld_cli.data.types import Episode


@runtime_checkable
class RolloutModel(Protocol):
    """The part of a world model that planning uses (see the module docstring for shapes)."""

    def rollout(self, s1: Tensor, actions: Tensor) -> Tensor: ...

    def energy(self, states: Tensor, goal: Tensor) -> Tensor: ...


@dataclass
class Plans:
    """Plans for E episodes of horizon T.

    Attributes:
        actions: (E, T) int64 predicted step labels (or (E, T, A) float for continuous actions).
        energy: (E,) float32 terminal energy of ``actions`` under the planner's model, or None for
            planners that use no model (random, retrieval, oracle).
        extra: further per-episode columns, each of length E (e.g. the oracle's number of valid
            sequences); written next to the plans.
    """

    actions: Tensor
    energy: Tensor | None = None
    extra: dict[str, Tensor] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.actions.shape[0]
        if self.energy is not None and self.energy.shape != (n,):
            raise ValueError(f"energy has shape {tuple(self.energy.shape)}, expected ({n},)")
        for name, col in self.extra.items():
            if len(col) != n:
                raise ValueError(f"extra column {name!r} has length {len(col)}, expected {n}")


class Planner(Protocol):
    """The call every planner implements: plans for a list of episodes of one horizon."""

    name: str

    def plan(self, episodes: Sequence[Episode]) -> Plans: ...


def episode_seeds(seed: int, episode_ids: Iterable[str]) -> list[int]:
    """One 32-bit seed per episode: the first 4 bytes of SHA-256("<seed>:<episode id>").

    Seeding per episode makes a plan independent of which other episodes are planned with it and
    in what order, chunking or batching included. (32 bits because torch's CPU generator only
    uses the low 32 bits of a seed; two episodes sharing a stream is harmless.)
    """
    out = []
    for eid in episode_ids:
        digest = hashlib.sha256(f"{int(seed)}:{eid}".encode()).digest()
        out.append(int.from_bytes(digest[:4], "little"))
    return out


def generators(seeds: Sequence[int]) -> list[torch.Generator]:
    """A CPU ``torch.Generator`` per seed (one per episode)."""
    out = []
    for s in seeds:
        g = torch.Generator()
        g.manual_seed(int(s))
        out.append(g)
    return out


def check_states(s1: Tensor, goal: Tensor) -> None:
    """Start and goal states must both be (E, S) with the same shape and be finite."""
    if s1.dim() != 2 or s1.shape != goal.shape:
        raise ValueError(
            f"start and goal must both be (E, S); got {tuple(s1.shape)} and {tuple(goal.shape)}"
        )
    if not (torch.isfinite(s1).all() and torch.isfinite(goal).all()):
        raise ValueError("start or goal states contain NaN or inf")


def check_mask(allowed: Tensor | None, num_episodes: int, num_actions: int) -> Tensor | None:
    """Validate an (E, A) bool candidate mask: every episode keeps at least one action."""
    if allowed is None:
        return None
    if allowed.shape != (num_episodes, num_actions) or allowed.dtype != torch.bool:
        raise ValueError(
            f"allowed must be a bool tensor of shape ({num_episodes}, {num_actions}), got "
            f"{allowed.dtype} {tuple(allowed.shape)}"
        )
    empty = (~allowed.any(1)).nonzero().flatten()
    if len(empty):
        raise ConfigError(
            f"task restriction leaves no candidate action for episode index {int(empty[0])}"
        )
    return allowed


def task_mask(
    task_ids: Sequence[str], task_actions: Callable[[str], Iterable[int]], num_actions: int
) -> Tensor:
    """(E, A) bool mask: True for the actions of each episode's task.

    ``task_actions(task_id)`` lists the class ids of the task's steps; an id outside
    [0, num_actions) is a ConfigError (vocabulary mismatch between data and model).
    """
    mask = torch.zeros(len(task_ids), num_actions, dtype=torch.bool)
    cache: dict[str, list[int]] = {}
    for i, tid in enumerate(task_ids):
        if tid not in cache:
            ids = sorted({int(a) for a in task_actions(tid)})
            bad = [a for a in ids if not 0 <= a < num_actions]
            if bad:
                raise ConfigError(
                    f"task {tid!r} lists action id {bad[0]}, outside the model's vocabulary "
                    f"of {num_actions} actions"
                )
            if not ids:
                raise ConfigError(f"task {tid!r} has no actions to restrict the plan to")
            cache[tid] = ids
        mask[i, cache[tid]] = True
    return mask


@torch.no_grad()
def terminal_energy(
    model: RolloutModel, s1: Tensor, actions: Tensor, goal: Tensor, max_batch: int = 65536
) -> Tensor:
    """(B,) ``energy(rollout(s1, actions)[:, -1], goal)`` in chunks of at most ``max_batch`` rows.

    Args:
        s1: (B, S) start states; goal: (B, S) goal states.
        actions: (B, T) int64 step labels or (B, T, A) float actions.
    """
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    b = s1.shape[0]
    out = torch.empty(b, dtype=torch.float32)
    for lo in range(0, b, max_batch):
        hi = min(b, lo + max_batch)
        states = model.rollout(s1[lo:hi], actions[lo:hi])
        e = model.energy(states[:, -1], goal[lo:hi])
        out[lo:hi] = e.detach().to(torch.float32).cpu()
    if not torch.isfinite(out).all():
        bad = int((~torch.isfinite(out)).nonzero()[0])
        raise FloatingPointError(f"the world model gave a non-finite energy (row {bad})")
    return out
