"""Planners without a world model: the step chain, endpoint classifiers + chain, and a learned
sequence model conditioned on (start, goal). They are the strongest honest baselines a learned
world model has to beat: each reads only what the training split shows, and none of them rolls
anything forward.

- ``chain``: the most likely T-step sequence of the train-split step chain
  (``prior.TransitionPrior``), decoded exactly (Viterbi) over the candidate actions. Every
  episode with the same candidates gets the same plan.
- ``endpoints``: two linear softmax classifiers fitted on the training split, one reading the
  step that *starts* at an observation (fitted on the ``pre`` clip of every training step), one
  the step that *ends* at it (the ``post`` clip). A plan maximises
  ``log q_first(a_1 | start) + sum_t log P(a_{t+1} | a_t) + log q_last(a_T | goal)``, decoded
  exactly; nothing is tuned. The classifiers' posteriors already hold the step marginal, so the
  chain's start distribution is not added again.
- ``sequence``: a two-layer MLP on the concatenated standardised [start, goal] features with T
  softmax heads, trained on the training episodes of horizon T (cross-entropy summed over the
  steps; the field's model-free method class: PDPP, MTID, KEPP learn p(a_1..T | start, goal)
  without a dynamics model). A plan maximises ``sum_t log p(a_t | start, goal) + sum_t log
  P(a_{t+1} | a_t)`` (the chain's transitions, decoded exactly).

Features are the extract's raw encoder features, standardised with the training mean and
standard deviation. Training is seeded (``seed``) and full-batch or mini-batch on the CPU, in
float32; a fit takes seconds on the demo world.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoworld_cli.planning.types import Plans, check_mask

NEG_INF = float("-inf")


# ------------------------------------------------------------------------------------ decode
def viterbi(unary: Tensor, log_transition: Tensor, allowed: Tensor | None = None) -> Tensor:
    """The exact argmax over sequences of ``sum_t unary[e, t, a_t] + sum_t log_transition[a_t,
    a_{t+1}]``.

    Args:
        unary: (E, T, A) float log-potentials per step (-inf = impossible).
        log_transition: (A, A) float, row a = log P(. | a).
        allowed: optional (E, A) bool candidate mask (other actions get -inf at every step).

    Returns (E, T) int64. Ties go to the lowest action id at the last step, then along the
    back-pointers (``argmax`` returns the first maximum). Computed in float64.
    """
    e, t_len, a = unary.shape
    u = unary.to(torch.float64)
    if allowed is not None:
        u = u.masked_fill(~allowed[:, None, :].to(u.device), NEG_INF)
    log_tr = log_transition.to(torch.float64)
    score = u[:, 0]  # (E, A): best prefix ending in each label
    back = []
    for t in range(1, t_len):
        cand = score[:, :, None] + log_tr[None]  # (E, A prev, A next)
        score, arg = cand.max(1)
        back.append(arg)
        score = score + u[:, t]
    out = torch.empty(e, t_len, dtype=torch.int64)
    out[:, -1] = score.argmax(1)
    for t in range(t_len - 1, 0, -1):
        out[:, t - 1] = back[t - 1].gather(1, out[:, t : t + 1]).squeeze(1)
    return out


def sequence_log_score(unary: Tensor, log_transition: Tensor, seqs: Tensor) -> Tensor:
    """(E,) float64 score of (E, T) sequences under the potentials of :func:`viterbi`."""
    u = unary.to(torch.float64)
    idx = torch.arange(len(seqs))
    total = u[idx[:, None], torch.arange(seqs.shape[1])[None], seqs].sum(1)
    if seqs.shape[1] > 1:
        total = total + log_transition.to(torch.float64)[seqs[:, :-1], seqs[:, 1:]].sum(1)
    return total


# ------------------------------------------------------------------------------- classifiers
@dataclass
class Standardiser:
    """x -> (x - mean) / std with the training statistics (std floored at 1e-6)."""

    mean: Tensor
    std: Tensor

    @classmethod
    def fit(cls, x: Tensor) -> Standardiser:
        return cls(x.mean(0), x.std(0, unbiased=False).clamp(min=1e-6))

    def __call__(self, x: Tensor) -> Tensor:
        return (x.float() - self.mean) / self.std


def fit_softmax(
    x: Tensor, y: Tensor, num_classes: int, weight_decay: float = 1e-3, iterations: int = 100
) -> nn.Linear:
    """A multinomial logistic regression (N, D) -> (N, C) fitted by full-batch L-BFGS on the
    mean cross-entropy + ``weight_decay`` * ||W||^2 (a strictly convex objective: the fit does
    not depend on a seed, the zero start is deterministic). On the benchmark world (3,574
    training steps, 256-d pixels features) 100 iterations reach the objective of 200 to 0.1 %
    (0.6922 against 0.6919) with the same training accuracy (88.8 %)."""
    layer = nn.Linear(x.shape[1], num_classes)
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    opt = torch.optim.LBFGS(
        layer.parameters(), lr=1.0, max_iter=iterations, line_search_fn="strong_wolfe"
    )

    def closure() -> Tensor:
        opt.zero_grad()
        loss = F.cross_entropy(layer(x), y) + weight_decay * layer.weight.pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return layer


class SequenceMLP(nn.Module):
    """[start, goal] (B, 2D) -> (B, T, A) logits: Linear-ReLU-Linear-ReLU, then T heads."""

    def __init__(self, dim: int, horizon: int, num_actions: int, hidden: int = 256):
        super().__init__()
        self.horizon, self.num_actions = horizon, num_actions
        self.body = nn.Sequential(
            nn.Linear(2 * dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.head = nn.Linear(hidden, horizon * num_actions)

    def forward(self, start: Tensor, goal: Tensor) -> Tensor:
        h = self.body(torch.cat([start, goal], -1))
        return self.head(h).view(-1, self.horizon, self.num_actions)


def train_sequence_model(
    start: Tensor,
    goal: Tensor,
    actions: Tensor,
    num_actions: int,
    steps: int = 600,
    hidden: int = 256,
    seed: int = 0,
    batch_size: int = 256,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
) -> SequenceMLP:
    """Fit :class:`SequenceMLP` on (N, D) standardised starts / goals and (N, T) actions with
    Adam (mini-batches drawn by a generator seeded with ``seed``; same seed, same model)."""
    g = torch.Generator().manual_seed(int(seed))
    torch_state = torch.random.get_rng_state()
    torch.manual_seed(int(seed))  # the layers' initialisation
    try:
        model = SequenceMLP(start.shape[1], actions.shape[1], num_actions, hidden)
    finally:
        torch.random.set_rng_state(torch_state)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    n = len(actions)
    for _ in range(steps):
        idx = torch.randint(n, (min(batch_size, n),), generator=g)
        logits = model(start[idx], goal[idx])
        loss = F.cross_entropy(logits.reshape(-1, num_actions), actions[idx].reshape(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return model


# ---------------------------------------------------------------------------------- planners
Features = Callable[[Sequence], tuple[Tensor, Tensor]]  # episodes -> (start, goal) (E, D)
Mask = Callable[[Sequence], Tensor] | None


class ChainPlanner:
    """The Viterbi path of the step chain over each episode's candidates."""

    name = "chain"

    def __init__(self, log_start: Tensor, log_transition: Tensor, mask: Mask = None):
        self.log_start, self.log_transition, self.mask = log_start, log_transition, mask

    def plan(self, episodes: Sequence) -> Plans:
        e, t_len, a = len(episodes), episodes[0].horizon, len(self.log_start)
        unary = torch.zeros(e, t_len, a, dtype=torch.float64)
        unary[:, 0] = self.log_start.to(torch.float64)
        allowed = check_mask(self.mask(episodes), e, a) if self.mask is not None else None
        seqs = viterbi(unary, self.log_transition, allowed)
        score = sequence_log_score(unary, self.log_transition, seqs)
        return Plans(seqs, extra={"log_score": score.float()})


class EndpointPlanner:
    """Endpoint classifiers + the chain's transitions, decoded exactly (module docstring)."""

    name = "endpoints"

    def __init__(
        self,
        first: nn.Linear,
        last: nn.Linear,
        standardise: Standardiser,
        log_transition: Tensor,
        features: Features,
        mask: Mask = None,
    ):
        self.first, self.last, self.standardise = first, last, standardise
        self.log_transition, self.features, self.mask = log_transition, features, mask

    @torch.no_grad()
    def unary(self, episodes: Sequence) -> Tensor:
        start, goal = self.features(episodes)
        lf = F.log_softmax(self.first(self.standardise(start)), -1).double()
        ll = F.log_softmax(self.last(self.standardise(goal)), -1).double()
        unary = torch.zeros(len(episodes), episodes[0].horizon, lf.shape[1], dtype=torch.float64)
        unary[:, 0] += lf
        unary[:, -1] += ll
        return unary

    def plan(self, episodes: Sequence) -> Plans:
        unary = self.unary(episodes)
        e, _, a = unary.shape
        allowed = check_mask(self.mask(episodes), e, a) if self.mask is not None else None
        seqs = viterbi(unary, self.log_transition, allowed)
        score = sequence_log_score(unary, self.log_transition, seqs)
        return Plans(seqs, extra={"log_score": score.float()})


class SequencePlanner(EndpointPlanner):
    """The learned sequence model's per-step log-probabilities + the chain's transitions."""

    name = "sequence"

    def __init__(
        self,
        model: SequenceMLP,
        standardise: Standardiser,
        log_transition: Tensor,
        features: Features,
        mask: Mask = None,
    ):
        self.model, self.standardise = model, standardise
        self.log_transition, self.features, self.mask = log_transition, features, mask

    @torch.no_grad()
    def unary(self, episodes: Sequence) -> Tensor:
        start, goal = self.features(episodes)
        logits = self.model(self.standardise(start), self.standardise(goal))
        return F.log_softmax(logits, -1).double()
