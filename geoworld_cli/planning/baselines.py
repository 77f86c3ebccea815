"""Model-free planners with the same ``plan(episodes) -> Plans`` call as CEM.

- ``random``: every step uniform over the vocabulary (or the episode's task actions when the
  task restriction is on), from a per-episode generator seeded by the run seed and the episode
  id; mAcc ≈ 100 / A (DDN's Random baseline, ``docs/REFERENCES.md`` §4).
- ``retrieval``: the action sequence of the nearest *training* episode of the same horizon, by
  the concatenated [start, goal] features. Metric ``cosine`` (default): each half is
  L2-normalised and the score is the mean of the two cosine similarities, so start and goal
  weigh the same whatever the feature scale; ``l2``: Euclidean distance between the raw
  concatenations. Raw encoder features are used (no model). Ties go to the training episode that
  comes first in episode order.
- ``oracle`` (synthetic datasets only): breadth-first search of the *true* transition function
  of ``world.json`` from the episode's true start state to its true goal state. Among the
  action sequences of length T that reach the goal exactly, the first in lexicographic order
  of action ids is returned; the number of such sequences (the ambiguity of the episode) is
  reported (``valid_sequences``). When no sequence of length T reaches the goal, the
  lexicographically first sequence of T *applicable* steps is returned (``reached`` false); if
  not even that exists, the first candidate action repeated T times. Candidates are all actions,
  or the task's actions (``World.task_actions``) with the task restriction. Episodes with the
  same (start, goal) states share one search. With ``--oracle-ties prior`` (the true-world
  ceiling, "True world + prior") the goal-reaching sequence of the highest train-split
  step-chain probability is returned instead: a planner that knows the true dynamics and
  breaks the ties it cannot see with the prior. Its ``valid_sequences`` give the bound of an
  order-blind planner that picks uniformly among them, E[1/n].
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from geoworld_cli.errors import ConfigError, DataError
from geoworld_cli.planning.types import Plans, check_mask, episode_seeds, generators


# ------------------------------------------------------------------------------------ random
def random_plans(
    num_episodes: int,
    horizon: int,
    num_actions: int,
    seeds: Sequence[int],
    allowed: Tensor | None = None,
) -> Tensor:
    """(E, T) int64 sequences, each step uniform over the candidates of its episode."""
    if len(seeds) != num_episodes:
        raise ValueError(f"got {len(seeds)} seeds for {num_episodes} episodes")
    mask = check_mask(allowed, num_episodes, num_actions)
    out = torch.empty(num_episodes, horizon, dtype=torch.int64)
    for i, g in enumerate(generators(seeds)):
        if mask is None:
            out[i] = torch.randint(num_actions, (horizon,), generator=g)
        else:
            cand = mask[i].nonzero().flatten()
            out[i] = cand[torch.randint(len(cand), (horizon,), generator=g)]
    return out


class RandomPlanner:
    """Uniform random step labels; ``task_actions`` given = restrict to the episode's task."""

    name = "random"

    def __init__(
        self,
        num_actions: int,
        seed: int = 0,
        task_mask: Callable[[Sequence], Tensor] | None = None,
    ):
        self.num_actions = num_actions
        self.seed = seed
        self.task_mask = task_mask

    def plan(self, episodes: Sequence) -> Plans:
        if not episodes:
            return Plans(torch.zeros(0, 0, dtype=torch.int64))
        horizon = episodes[0].horizon
        seeds = episode_seeds(self.seed, [ep.episode_id for ep in episodes])
        allowed = self.task_mask(episodes) if self.task_mask is not None else None
        return Plans(random_plans(len(episodes), horizon, self.num_actions, seeds, allowed))


# --------------------------------------------------------------------------------- retrieval
def retrieval_keys(start: Tensor, goal: Tensor, metric: str) -> Tensor:
    """(E, D), (E, D) features -> (E, 2D) float32 keys for :func:`nearest`."""
    start, goal = start.float(), goal.float()
    if metric == "cosine":
        return torch.cat([F.normalize(start, dim=-1), F.normalize(goal, dim=-1)], -1)
    if metric == "l2":
        return torch.cat([start, goal], -1)
    raise ValueError(f"metric must be 'cosine' or 'l2', got {metric!r}")


def nearest(
    train_keys: Tensor, query_keys: Tensor, metric: str, chunk: int = 1024
) -> tuple[Tensor, Tensor]:
    """Index (E,) of the nearest train key for each query and its distance (E,).

    Cosine distance is 1 - (mean of the two cosines); L2 is the Euclidean distance. Computed in
    float64 in chunks of ``chunk`` queries; ties go to the lowest train index.
    """
    if len(train_keys) == 0:
        raise ValueError("no training episodes to retrieve from")
    tk = train_keys.double()
    idx = torch.empty(len(query_keys), dtype=torch.int64)
    dist = torch.empty(len(query_keys), dtype=torch.float64)
    for lo in range(0, len(query_keys), chunk):
        q = query_keys[lo : lo + chunk].double()
        if metric == "cosine":
            d = 1.0 - (q @ tk.T) / 2.0
        elif metric == "l2":
            d = torch.cdist(q, tk)
        else:
            raise ValueError(f"metric must be 'cosine' or 'l2', got {metric!r}")
        j = d.argmin(1)  # first minimum
        idx[lo : lo + chunk] = j
        dist[lo : lo + chunk] = d[torch.arange(len(q)), j]
    return idx, dist


class RetrievalPlanner:
    """1-NN over training episodes of the same horizon.

    Args:
        train_start, train_goal: (M, D) features of the training episodes' start and goal.
        train_actions: (M, T) int64 their action sequences.
        features: ``episodes -> (start (E, D), goal (E, D))`` for the queries.
        metric: "cosine" or "l2" (see the module docstring).
    """

    name = "retrieval"

    def __init__(
        self,
        train_start: Tensor,
        train_goal: Tensor,
        train_actions: Tensor,
        features: Callable[[Sequence], tuple[Tensor, Tensor]],
        metric: str = "cosine",
        train_ids: Sequence[str] | None = None,
    ):
        if len(train_actions) == 0:
            raise ValueError("retrieval needs at least one training episode of this horizon")
        self.metric = metric
        self.keys = retrieval_keys(train_start, train_goal, metric)
        self.actions = train_actions.to(torch.int64)
        self.features = features
        self.train_ids = list(train_ids) if train_ids is not None else None

    def plan(self, episodes: Sequence) -> Plans:
        start, goal = self.features(episodes)
        idx, dist = nearest(self.keys, retrieval_keys(start, goal, self.metric), self.metric)
        return Plans(
            self.actions[idx].clone(),
            extra={"retrieved": idx, "retrieval_distance": dist.float()},
        )


# ------------------------------------------------------------------------------------ oracle
@dataclass
class OracleResult:
    """sequence: the chosen actions (None if no T valid steps exist); count: sequences reaching
    the goal in exactly T steps (the ambiguity); reached: whether ``sequence`` reaches it."""

    sequence: tuple[int, ...] | None
    count: int
    reached: bool


def oracle_search(
    step: Callable[[Hashable, int], Hashable | None],
    start: Hashable,
    goal: Hashable,
    horizon: int,
    actions: Sequence[int],
    max_states: int = 2_000_000,
    prior: tuple[Sequence[float], Sequence[Sequence[float]]] | None = None,
) -> OracleResult:
    """Search the true transition ``step(state, action) -> state | None`` (None = invalid).

    Forward layers L_0 = {start}, L_{t+1} = {step(s, a)}; then the number of paths of length T
    to ``goal`` from every state by dynamic programming backwards, counting each action
    sequence once. The returned sequence is the lexicographically first (in ``actions`` sorted
    ascending) that reaches ``goal``; with ``prior = (log p0 (A,), log P (A, A))`` it is the
    goal-reaching sequence of the highest prior log-probability (exact, a Viterbi pass over
    the layers restricted to states that still reach the goal; ties: the lexicographically
    first). Without a goal-reaching sequence, the first sequence of T valid steps.
    States must be hashable. A layer of more than ``max_states`` states is a ConfigError.
    """
    acts = sorted({int(a) for a in actions})
    layers: list[dict[Hashable, dict[int, Hashable]]] = []  # per t: state -> {a: next}
    frontier: set[Hashable] = {start}
    for _ in range(horizon):
        trans: dict[Hashable, dict[int, Hashable]] = {}
        nxt: set[Hashable] = set()
        for s in frontier:
            out = {}
            for a in acts:
                s2 = step(s, a)
                if s2 is not None:
                    out[a] = s2
                    nxt.add(s2)
            trans[s] = out
        layers.append(trans)
        frontier = nxt
        if len(frontier) > max_states:
            raise ConfigError(
                f"oracle search reached {len(frontier):,} distinct world states within "
                f"{len(layers)} of {horizon} steps (limit {max_states:,}); restrict it to the "
                "task's actions (--restrict-to-task) or use a shorter horizon"
            )

    # paths[t][s]: number of length-(T - t) sequences from s (at depth t) ending at the goal.
    paths: list[dict[Hashable, int]] = [dict() for _ in range(horizon + 1)]
    paths[horizon] = {s: int(s == goal) for s in frontier}
    alive: list[dict[Hashable, bool]] = [dict() for _ in range(horizon + 1)]
    alive[horizon] = {s: True for s in frontier}  # a valid path of T steps ends here
    for t in range(horizon - 1, -1, -1):
        for s, out in layers[t].items():
            paths[t][s] = sum(paths[t + 1].get(s2, 0) for s2 in out.values())
            alive[t][s] = any(alive[t + 1].get(s2, False) for s2 in out.values())
    count = paths[0].get(start, 0) if horizon > 0 else int(start == goal)

    def walk(score: list[dict[Hashable, int | bool]]) -> tuple[int, ...] | None:
        if not score[0].get(start, False):
            return None
        seq, s = [], start
        for t in range(horizon):
            for a, s2 in sorted(layers[t][s].items()):
                if score[t + 1].get(s2, False):
                    seq.append(a)
                    s = s2
                    break
        return tuple(seq)

    if count > 0 and prior is not None:
        return OracleResult(
            _most_likely_path(layers, paths, start, goal, horizon, prior), count, True
        )
    if count > 0:
        return OracleResult(walk(paths), count, True)
    return OracleResult(walk(alive), 0, False)


#: Log-probabilities closer than this count as tied (float sums in different orders differ).
TIE_TOLERANCE = 1e-9


def _most_likely_path(layers, paths, start, goal, horizon: int, prior) -> tuple[int, ...]:
    """The goal-reaching path of highest ``log p0(a_1) + sum log P(a_{t+1} | a_t)``.

    Forward Viterbi over (state, last action) at each depth, only through states from which
    the goal is still reachable in the remaining steps (``paths[t][s] > 0``). Candidates are
    visited in ascending action order and replaced only by a score better by more than
    ``TIE_TOLERANCE`` nats, so ties (up to the rounding of sums taken in another order) go to
    the lexicographically first sequence.
    """
    log_p0, log_tr = prior
    # best[(state, last action)] = (log-prob, sequence)
    best: dict = {}
    for a, s2 in sorted(layers[0][start].items()):
        if paths[1].get(s2, 0) > 0:
            best[(s2, a)] = (float(log_p0[a]), (a,))
    for t in range(1, horizon):
        nxt: dict = {}
        for (s, last), (lp, seq) in sorted(best.items(), key=lambda kv: kv[1][1]):
            for a, s2 in sorted(layers[t][s].items()):
                if paths[t + 1].get(s2, 0) <= 0:
                    continue
                cand = lp + float(log_tr[last][a])
                old = nxt.get((s2, a))
                if old is None or cand > old[0] + TIE_TOLERANCE:
                    nxt[(s2, a)] = (cand, seq + (a,))
        best = nxt
    ends = [v for (s, _), v in best.items() if s == goal]
    top = max(v[0] for v in ends)
    return min(v[1] for v in ends if v[0] >= top - TIE_TOLERANCE)


class OraclePlanner:
    """``plan(episodes)`` by searching the true transitions of a synthetic ``World``.

    The episode's true start state is ``boundary_states(video)[i_1]`` (before its first
    segment) and its goal ``boundary_states(video)[i_T + 1]`` (after its last segment), with
    i_t the episode's ``segment_indices``.
    """

    name = "oracle"

    def __init__(
        self,
        world,
        restrict_to_task: bool = False,
        max_states: int = 2_000_000,
        prior=None,
    ):
        self.world = world
        self.restrict_to_task = restrict_to_task
        self.max_states = max_states
        # ties among goal-reaching sequences: the prior's most likely (a TransitionPrior), or
        # the lexicographically first
        self.prior = (
            None if prior is None else (prior.start.log().tolist(), prior.transition.log().tolist())
        )
        self._memo: dict[tuple, OracleResult] = {}
        # Episodes of one task share most of their reachable states: memoise the transitions.
        self._step = functools.lru_cache(maxsize=1 << 21)(world.step)

    def candidates(self, task_id: str) -> tuple[int, ...]:
        if not self.restrict_to_task:
            return tuple(range(self.world.num_actions))
        try:
            return tuple(sorted(self.world.task_actions(task_id)))
        except KeyError as e:
            raise DataError(self.world.root / "world.json", "tasks", str(e.args[0])) from None

    def endpoints(self, ep) -> tuple[Hashable, Hashable]:
        """(true start state, true goal state) of an episode."""
        try:
            states = self.world.boundary_states(ep.video_id)
        except KeyError as e:
            raise DataError(self.world.root / "states.json", ep.video_id, str(e.args[0])) from None
        last = ep.segment_indices[-1] + 1
        if last >= len(states):
            raise DataError(
                self.world.root / "states.json",
                ep.video_id,
                f"{len(states)} recorded states, but episode {ep.episode_id} needs the state "
                f"after segment {last - 1}",
            )
        return states[ep.segment_indices[0]], states[last]

    def plan(self, episodes: Sequence) -> Plans:
        horizon = episodes[0].horizon
        out = torch.empty(len(episodes), horizon, dtype=torch.int64)
        counts = torch.empty(len(episodes), dtype=torch.int64)
        reached = torch.empty(len(episodes), dtype=torch.bool)
        for i, ep in enumerate(episodes):
            start, goal = self.endpoints(ep)
            cand = self.candidates(ep.task_id)
            key = (start, goal, horizon, cand)
            res = self._memo.get(key)
            if res is None:
                res = oracle_search(
                    self._step,
                    start,
                    goal,
                    horizon,
                    cand,
                    max_states=self.max_states,
                    prior=self.prior,
                )
                self._memo[key] = res
            seq = res.sequence if res.sequence is not None else (cand[0],) * horizon
            out[i] = torch.tensor(seq, dtype=torch.int64)
            counts[i] = res.count
            reached[i] = res.reached
        return Plans(out, None, extra={"valid_sequences": counts, "reached": reached})
