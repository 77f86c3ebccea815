"""Per-episode categorical draws shared by CEM (``cem.py``) and the step prior (``prior.py``).

Each episode e draws with its own ``torch.Generator`` ``gens[e]``, so a draw does not depend
on the other episodes drawn with it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

#: ``(n, T, generators, allowed (E, A) bool or None) -> (E, n, T) int64`` sequence sampler
#: (a CEM proposal, e.g. ``prior.TransitionPrior.sample``).
Proposal = Callable[[int, int, Sequence[torch.Generator], Tensor | None], Tensor]


def sample_categorical(probs: Tensor, n: int, gens: Sequence[torch.Generator]) -> Tensor:
    """(E, T, A) probabilities -> (E, n, T) int64 draws, episode e drawn with ``gens[e]``.

    Inverse-CDF sampling with u in (0, total]: an action of probability 0 is never drawn.
    The rows need not be normalised (each is scaled by its own total).
    """
    e, t, _ = probs.shape
    u = torch.empty(e, t, n, dtype=probs.dtype)
    for i, g in enumerate(gens):
        u[i] = 1.0 - torch.rand(t, n, generator=g, dtype=probs.dtype)  # (0, 1]
    cdf = probs.cumsum(-1)
    u = u * cdf[..., -1:]
    idx = torch.searchsorted(cdf.contiguous(), u.contiguous())
    return idx.clamp_(max=probs.shape[-1] - 1).transpose(1, 2).contiguous()
