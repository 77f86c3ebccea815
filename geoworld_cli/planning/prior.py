"""A first-order Markov prior over step labels, fitted on the training split only.

On procedural data many step orders reach the same goal state (steps on different objects
commute), so a terminal energy alone cannot tell them apart. Procedure-planning methods
(SCHEMA, P3IV's Viterbi decoding) add a step-transition prior estimated on the training videos;
``TransitionPrior`` is that prior for CEM (``categorical_cem(prior_cost=...)``).

Model: p(a_1..a_T) = p0(a_1) * prod_t P(a_{t+1} | a_t), with Laplace-smoothed counts:

- P(b | a) = (n(a -> b) + s) / (n(a) + s * A), n(a -> b) counting consecutive pairs in every
  training video's full ordered action sequence (``Video.segments`` order);
- p0(a) = (m(a) + s) / (M + s * A), where m counts, with ``start="window"`` (the default),
  every step of every training video: a planning episode is a stride-1 window that can start at
  any step of a video (``data/episodes.py``), so its first step follows the step marginal; with
  ``start="video"`` only the first step of each video (the start of a whole procedure).

It is fitted on ``split == "train"`` videos only (``fit_from_dataset``): the test labels never
enter the prior. ``cost`` is the mean negative log-probability per step (nats), so the prior
weight does not have to change with the horizon.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import torch
from torch import Tensor

from geoworld_cli.config import check
from geoworld_cli.errors import DataError
from geoworld_cli.planning.sampling import sample_categorical

StartMode = Literal["window", "video"]
START_MODES = ("window", "video")


@dataclass
class TransitionPrior:
    """Start distribution and transition matrix of a first-order chain over A step labels.

    Attributes:
        start: (A,) float64 probabilities p0(a).
        transition: (A, A) float64, row a = P(. | a); rows sum to 1.
        start_counts: (A,) float64 raw counts m(a); transition_counts: (A, A) raw n(a -> b).
        smoothing: Laplace pseudo-count s added to every count.
        start_mode: "window" or "video" (see the module docstring).
        sequences: number of sequences fitted.
    """

    start: Tensor
    transition: Tensor
    start_counts: Tensor
    transition_counts: Tensor
    smoothing: float
    start_mode: StartMode = "window"
    sequences: int = 0

    @property
    def num_actions(self) -> int:
        return int(self.start.shape[0])

    @classmethod
    def fit(
        cls,
        sequences: Iterable[Sequence[int]],
        num_actions: int,
        smoothing: float = 1.0,
        start: StartMode = "window",
    ) -> TransitionPrior:
        """Count starts and consecutive pairs of ``sequences`` (lists of ids in [0, A))."""
        check(num_actions >= 1, "num_actions", num_actions, "an integer >= 1")
        check(smoothing >= 0, "prior_smoothing", smoothing, "a number >= 0")
        check(start in START_MODES, "prior_start", start, "'window' or 'video'")
        a = num_actions
        s_counts = torch.zeros(a, dtype=torch.float64)
        t_counts = torch.zeros(a, a, dtype=torch.float64)
        n_seq = 0
        for seq in sequences:
            ids = [int(x) for x in seq]
            if not ids:
                continue
            bad = [x for x in ids if not 0 <= x < a]
            if bad:
                raise ValueError(f"step label {bad[0]} outside [0, {a})")
            n_seq += 1
            if start == "window":
                for x in ids:
                    s_counts[x] += 1
            else:
                s_counts[ids[0]] += 1
            for x, y in zip(ids[:-1], ids[1:], strict=True):
                t_counts[x, y] += 1
        p0 = _normalise(s_counts + smoothing)
        trans = _normalise(t_counts + smoothing)
        return cls(p0, trans, s_counts, t_counts, float(smoothing), start, n_seq)

    def cost(self, seqs: Tensor) -> Tensor:
        """(..., T) int64 step labels -> (...) float32 mean negative log-probability per step.

        cost = -(log p0(a_1) + sum_{t<T} log P(a_{t+1} | a_t)) / T, in nats; +inf where a
        probability is 0 (only possible with smoothing 0).
        """
        if seqs.shape[-1] < 1:
            raise ValueError("sequences must have at least one step")
        seqs = seqs.to("cpu", torch.int64)
        log_p0 = self.start.log()
        log_tr = self.transition.log()
        total = log_p0[seqs[..., 0]]
        if seqs.shape[-1] > 1:
            total = total + log_tr[seqs[..., :-1], seqs[..., 1:]].sum(-1)
        return (-total / seqs.shape[-1]).to(torch.float32)

    def sample(
        self,
        n: int,
        horizon: int,
        gens: Sequence[torch.Generator],
        allowed: Tensor | None = None,
    ) -> Tensor:
        """(E, n, T) int64 ancestral draws from the chain, episode e with ``gens[e]``.

        ``allowed``: optional (E, A) bool candidate mask; the chain is restricted to it (start
        and every transition renormalised over the allowed labels; where none of them has
        probability > 0, uniform over them). Without it E = len(gens).
        """
        e, a = len(gens), self.num_actions
        mask = torch.ones(e, a, dtype=torch.bool) if allowed is None else allowed.cpu()
        if mask.shape != (e, a):
            raise ValueError(f"allowed must be ({e}, {a}), got {tuple(mask.shape)}")
        maskf = mask.to(torch.float64)
        out = torch.empty(e, n, horizon, dtype=torch.int64)
        probs = (self.start[None, :] * maskf)[:, None, :].expand(e, n, a)  # (E, n, A)
        for t in range(horizon):
            out[:, :, t] = _draw(probs, maskf, gens)
            if t + 1 < horizon:
                probs = self.transition[out[:, :, t]] * maskf[:, None, :]
        return out

    def most_likely(self, horizon: int) -> tuple[list[int], float]:
        """The lowest-cost sequence of length ``horizon`` (Viterbi) and its cost."""
        log_tr = self.transition.log()
        score = self.start.log()  # (A,) best log-prob of a prefix ending in each label
        back = []
        for _ in range(horizon - 1):
            cand = score[:, None] + log_tr  # (A prev, A next)
            score, arg = cand.max(0)
            back.append(arg)
        last = int(score.argmax())
        seq = [last]
        for arg in reversed(back):
            seq.append(int(arg[seq[-1]]))
        seq.reverse()
        return seq, float(-score[last] / horizon)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (for summary.json): sizes, smoothing, and how it was fitted."""
        return {
            "kind": "first_order_markov",
            "fitted_on": "train",
            "num_actions": self.num_actions,
            "smoothing": self.smoothing,
            "start": self.start_mode,
            "sequences": self.sequences,
            "transitions": int(self.transition_counts.sum()),
            "observed_pairs": int((self.transition_counts > 0).sum()),
        }


def _draw(weights: Tensor, maskf: Tensor, gens: Sequence[torch.Generator]) -> Tensor:
    """(E, n, A) float64 unnormalised weights -> (E, n) int64 draws, one per row, episode e
    with ``gens[e]``; a row of zero total draws uniformly over the (E, A) mask ``maskf``."""
    total = weights.sum(-1, keepdim=True)
    weights = torch.where(total > 0, weights, maskf[:, None, :].expand_as(weights))
    return sample_categorical(weights, 1, gens)[:, 0]  # the n rows as positions, 1 draw each


def _normalise(counts: Tensor) -> Tensor:
    """Rows of ``counts`` divided by their sums; a row summing to 0 (no count, smoothing 0)
    stays all 0, so its sequences cost +inf rather than NaN."""
    total = counts.sum(-1, keepdim=True)
    return torch.where(total > 0, counts / total.clamp(min=1e-300), torch.zeros_like(counts))


def fit_from_dataset(
    ds, smoothing: float = 1.0, start: StartMode = "window", split: str = "train"
) -> TransitionPrior:
    """Fit on the full ordered action sequences of the ``split`` videos (train by default).

    Raises DataError when that split has no annotated video.
    """
    seqs = [[s.action for s in v.segments] for v in ds.videos.values() if v.split == split]
    seqs = [q for q in seqs if q]
    if not seqs:
        raise DataError(
            getattr(ds, "root", "dataset"),
            None,
            f"the step-transition prior is fitted on the '{split}' split, which has no "
            "annotated video",
        )
    return TransitionPrior.fit(seqs, len(ds.vocabulary), smoothing, start)
