"""Exhaustive search over all V^T step-label sequences, and the CEM search gap it measures.

``exhaustive_search`` scores every sequence of the candidate vocabulary (all A actions, or each
episode's task actions) and returns the lowest terminal energy; ties go to the first sequence in
lexicographic order of action ids. Enumeration is chunked so at most ``max_batch`` sequences are
rolled out at once. It refuses (ConfigError) when V^T exceeds ``limit``.

``search_gap`` compares CEM plans with the exhaustive optimum: the fraction of episodes where
CEM reached the true minimum, and the ratio of energies.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from geoworld_cli.errors import ConfigError
from geoworld_cli.planning.rollout import score_flat
from geoworld_cli.planning.types import Plans, RolloutModel, check_mask, check_states

#: Default cap on the number of sequences per episode (V^T).
DEFAULT_LIMIT = 2_000_000


@dataclass
class ExhaustiveResult:
    """actions (E, T) int64 optimum; energy (E,) float32; sequences (E,) int64 searched."""

    actions: Tensor
    energy: Tensor
    sequences: Tensor


def sequences_from_index(index: Tensor, vocab: Tensor, horizon: int) -> Tensor:
    """Sequence number i in [0, V^T) -> (len(i), T) action ids, first step most significant.

    With ``vocab`` sorted ascending, increasing ``i`` is lexicographic order of the sequences.
    """
    v = len(vocab)
    digits = torch.empty(len(index), horizon, dtype=torch.int64)
    rest = index.clone()
    for t in range(horizon - 1, -1, -1):
        digits[:, t] = rest % v
        rest = rest // v
    return vocab[digits]


def check_size(vocab_size: int, horizon: int, limit: int) -> int:
    """V^T, or ConfigError when it exceeds ``limit``."""
    total = vocab_size**horizon
    if total > limit:
        raise ConfigError(
            f"exhaustive search over {vocab_size}^{horizon} = {total:,} sequences exceeds the "
            f"limit of {limit:,}; lower --horizon, restrict to the task's actions, or raise "
            "--exhaustive-limit"
        )
    return total


@torch.no_grad()
def exhaustive_search(
    model: RolloutModel,
    s1: Tensor,
    goal: Tensor,
    horizon: int,
    num_actions: int,
    allowed: Tensor | None = None,
    max_batch: int = 4096,
    limit: int = DEFAULT_LIMIT,
    sharing: str = "tree",
) -> ExhaustiveResult:
    """The minimum-energy sequence of length ``horizon`` for each of E episodes.

    Args:
        s1, goal: (E, S) start and goal states.
        num_actions: A; allowed: optional (E, A) bool candidate mask (episodes with the same
            mask are searched together).
        max_batch: most sequences rolled out at once (episodes × sequences per chunk).
        limit: largest V^T accepted.
        sharing: "tree" (one model step per distinct prefix of a chunk, for models with a
            step interface) or "none" (``model.rollout`` on every sequence).
    """
    check_states(s1, goal)
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    if max_batch < 1:
        raise ValueError(f"max_batch must be >= 1, got {max_batch}")
    e = s1.shape[0]
    mask = check_mask(allowed, e, num_actions)
    if mask is None:
        mask = torch.ones(e, num_actions, dtype=torch.bool)
    groups, group_of = torch.unique(mask, dim=0, return_inverse=True)
    for g in range(len(groups)):
        check_size(int(groups[g].sum()), horizon, limit)

    best_seq = torch.zeros(e, horizon, dtype=torch.int64)
    best_e = torch.full((e,), float("inf"))
    n_seq = torch.zeros(e, dtype=torch.int64)
    for g in range(len(groups)):
        vocab = groups[g].nonzero().flatten()
        total = len(vocab) ** horizon
        members = (group_of == g).nonzero().flatten()
        n_seq[members] = total
        # Chunk over (episode block) x (sequence block) with at most max_batch rows.
        seq_block = min(total, max_batch)
        ep_block = max(1, max_batch // seq_block)
        for lo_s in range(0, total, seq_block):
            idx = torch.arange(lo_s, min(total, lo_s + seq_block))
            seqs = sequences_from_index(idx, vocab, horizon)  # (C, T)
            c = len(seqs)
            for lo_e in range(0, len(members), ep_block):
                eps = members[lo_e : lo_e + ep_block]
                rows = eps.repeat_interleave(c)
                acts = seqs.repeat(len(eps), 1)
                # consecutive sequences share prefixes: the prefix tree steps each once
                en, _ = score_flat(model, s1, goal, rows, acts, num_actions, max_batch, sharing)
                en = en.view(len(eps), c)
                j = en.argmin(1)  # first minimum = lexicographically first in this chunk
                e_min = en[torch.arange(len(eps)), j]
                better = e_min < best_e[eps]
                upd = eps[better]
                best_e[upd] = e_min[better]
                best_seq[upd] = seqs[j[better]]
    return ExhaustiveResult(best_seq, best_e, n_seq)


def search_gap(
    cem_energy: Tensor,
    exact_energy: Tensor,
    cem_actions: Tensor | None = None,
    exact_actions: Tensor | None = None,
    rtol: float = 1e-5,
    atol: float = 1e-6,
) -> dict[str, float]:
    """How far CEM is from the exhaustive optimum, over E episodes.

    An episode counts as *found* when CEM's energy is within ``atol + rtol * |exact|`` of the
    optimum (rollouts of the same sequence in different batches may differ in the last bits),
    or when the two sequences are identical. Returns ``found`` (fraction), ``same_sequence``
    (fraction, when the actions are given), ``energy_ratio`` (mean over episodes of
    E_cem / E_exact, episodes with E_exact > 0) and ``excess`` (mean E_cem - E_exact).
    """
    if cem_energy.shape != exact_energy.shape or cem_energy.dim() != 1:
        raise ValueError("cem_energy and exact_energy must both be (E,)")
    c = cem_energy.double()
    x = exact_energy.double()
    found = c <= x + atol + rtol * x.abs()
    out: dict[str, float] = {"episodes": float(len(c))}
    if cem_actions is not None and exact_actions is not None:
        same = (cem_actions == exact_actions).all(1)
        found = found | same
        out["same_sequence"] = float(same.double().mean())
    out["found"] = float(found.double().mean())
    pos = x > 0
    out["energy_ratio"] = float((c[pos] / x[pos]).mean()) if pos.any() else 1.0
    out["excess"] = float((c - x).mean())
    return out


class ExhaustivePlanner:
    """``plan(episodes)`` by exhaustive search on a world model (see :func:`exhaustive_search`).

    ``states``: episodes -> (s1, goal); ``task_mask``: optional episodes -> (E, A) bool.
    """

    name = "exhaustive"

    def __init__(
        self,
        model: RolloutModel,
        states: Callable[[Sequence], tuple[Tensor, Tensor]],
        num_actions: int,
        max_batch: int = 4096,
        limit: int = DEFAULT_LIMIT,
        task_mask: Callable[[Sequence], Tensor] | None = None,
    ):
        self.model = model
        self.states = states
        self.num_actions = num_actions
        self.max_batch = max_batch
        self.limit = limit
        self.task_mask = task_mask

    def check(self, horizon: int, episodes: Sequence | None = None) -> None:
        """ConfigError now (before any work) when the search would exceed the limit."""
        if self.task_mask is not None and episodes:
            sizes = self.task_mask(episodes).sum(1)
            check_size(int(sizes.max()), horizon, self.limit)
        else:
            check_size(self.num_actions, horizon, self.limit)

    def plan(self, episodes: Sequence) -> Plans:
        horizon = episodes[0].horizon
        s1, goal = self.states(episodes)
        allowed = self.task_mask(episodes) if self.task_mask is not None else None
        res = exhaustive_search(
            self.model,
            s1,
            goal,
            horizon,
            self.num_actions,
            allowed,
            max_batch=self.max_batch,
            limit=self.limit,
        )
        return Plans(res.actions, res.energy, extra={"sequences": res.sequences})
