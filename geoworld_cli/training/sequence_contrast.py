"""Sequence-level contrast for GRL: the ground-truth action sequence must reach the goal closer
than corrupted ones (an option of the ``anticollapse`` objective; off in ``paper``).

Planning picks the sequence whose rolled-out final state is nearest the goal, so what it needs
from the model is a ranking of *sequences*: E(a_gt) = d(ŝ_{T+1}(a_gt), s̄_{T+1}) below E(a') for
the sequences a' a search would find instead. The regression terms never compare sequences;
this term does. For each episode, ``k`` negatives are the ground truth with 1..T of its real
steps replaced by other step labels drawn from the batch's own actions (so most stay within the
episode's task, the near misses CEM meets), and

    L_seq = CE(softmax(-[E(a_gt), E(a'_1), .., E(a'_k)] / τ), 0).

A negative may, by chance, be another order that truly reaches the goal; pushing it away then
teaches the order the data prefers, which is what SR rewards.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def corrupt_sequences(actions: Tensor, mask: Tensor | None, k: int, num_actions: int) -> Tensor:
    """(B, T) long ground truth, (B, T) bool real steps -> (B, k, T) negatives.

    Each negative replaces a uniformly chosen non-empty subset of the real steps (at least one)
    by labels drawn from the batch's real actions, re-drawn where a draw equals the original
    (then shifted by a random non-zero offset mod ``num_actions``), so every negative differs
    from its ground truth in every replaced position. Padding is left untouched. Uses the
    global torch generator (checkpointed by the trainer).
    """
    b, t = actions.shape
    real = torch.ones_like(actions, dtype=torch.bool) if mask is None else mask
    pool = actions[real]
    neg = actions[:, None].expand(b, k, t).clone()
    flip = (torch.rand(b, k, t, device=actions.device) < 0.5) & real[:, None]
    # at least one replaced real step: force one uniformly chosen real position
    lengths = real.sum(1).clamp_min(1)
    forced = (torch.rand(b, k, device=actions.device) * lengths[:, None]).long()
    flip.scatter_(2, forced[..., None], True)
    flip &= real[:, None]
    draw = pool[torch.randint(pool.numel(), (b, k, t), device=actions.device)]
    same = draw == neg
    offset = torch.randint(1, max(num_actions, 2), (b, k, t), device=actions.device)
    draw = torch.where(same, (draw + offset) % num_actions, draw)
    return torch.where(flip, draw, neg)


def sequence_contrast_loss(
    model,
    s1: Tensor,
    actions: Tensor,
    goal: Tensor,
    mask: Tensor | None,
    k: int,
    temperature: float,
) -> tuple[Tensor, Tensor]:
    """L_seq and its top-1 accuracy (the ground truth has the lowest energy).

    s1 (B, S) start states, actions (B, T) ground truth, goal (B, S) target of each episode's
    last real observation, mask (B, T). Rolls out B·(k + 1) sequences with the model's
    KV-cached rollout and reads each one's state after its last real step.
    """
    b, t = actions.shape
    negs = corrupt_sequences(actions, mask, k, model.config.num_actions)
    seqs = torch.cat([actions[:, None], negs], dim=1).reshape(b * (k + 1), t)
    starts = s1[:, None].expand(b, k + 1, s1.shape[-1]).reshape(b * (k + 1), -1)
    states = model.rollout(starts, seqs).reshape(b, k + 1, t, -1)
    last = (mask.sum(1) - 1).clamp_min(0) if mask is not None else torch.full((b,), t - 1)
    idx = last.to(states.device)[:, None, None, None].expand(b, k + 1, 1, states.shape[-1])
    final = states.gather(2, idx)[:, :, 0]  # (B, k+1, S)
    energy = model.energy(final, goal[:, None])
    logits = -energy / temperature
    labels = torch.zeros(b, dtype=torch.long, device=logits.device)
    acc = (logits.detach().argmax(1) == 0).to(logits.dtype).mean()
    return F.cross_entropy(logits, labels), acc


def contrast_to_last_target(
    model, s1, actions, targets, mask, k: int, reg
) -> tuple[Tensor, Tensor]:
    """:func:`sequence_contrast_loss` with each episode's goal = its target after the last real
    step. targets (B, T, S), mask (B, T) or None; ``reg.temperature`` is τ."""
    b, t = actions.shape
    last = (mask.sum(1) - 1).clamp_min(0) if mask is not None else torch.full((b,), t - 1)
    goal = targets[torch.arange(b, device=targets.device), last.to(targets.device)]
    return sequence_contrast_loss(model, s1, actions, goal, mask, k, reg.temperature)
