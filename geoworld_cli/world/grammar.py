"""Hierarchical, branching step grammars over one shared action catalog (:mod:`.catalog`).

A task's grammar is a sequence of **sub-procedures** (:class:`Macro`), each a sequence of
**nodes** (:class:`Node`):

- ``step``: one action;
- ``optional``: one action, taken with probability ``p``;
- ``choice``: one of several actions (alternatives, uniform);
- ``unordered``: several actions in a uniformly random order (reorderable steps).

Every expansion of a task grammar is applicable from the task's initial state: templates
(:mod:`.templates`) are instantiated against the *set* of states that the grammar so far can
reach (:func:`simulate`), an action is only used where it is applicable in all of them, and
:func:`check_task` verifies the expansions. Generation in task families: :mod:`.tasks`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from geoworld_cli.world.catalog import Catalog
from geoworld_cli.world.world import State, apply_effect

NodeKind = str  # "step" | "optional" | "choice" | "unordered"
#: Cap on the number of distinct states a partial grammar may reach (keeps generation cheap).
MAX_STATE_SET = 256
#: Expansions enumerated by :func:`check_task` before it switches to sampling.
MAX_ENUMERATED = 20000


@dataclass(frozen=True)
class Node:
    """One grammar node over catalog (or, after renumbering, dataset) action ids."""

    kind: NodeKind
    actions: tuple[int, ...]
    p: float = 1.0  # probability of an optional step

    def alternatives(self) -> list[tuple[int, ...]]:
        """Every action sequence this node can produce."""
        if self.kind == "step":
            return [self.actions]
        if self.kind == "optional":
            return [(), self.actions]
        if self.kind == "choice":
            return [(a,) for a in self.actions]
        if self.kind == "unordered":
            return list(itertools.permutations(self.actions))
        raise ValueError(f"unknown node kind {self.kind!r}")

    def sample(self, rng: np.random.Generator) -> tuple[int, ...]:
        if self.kind == "step":
            return self.actions
        if self.kind == "optional":
            return self.actions if rng.random() < self.p else ()
        if self.kind == "choice":
            return (self.actions[int(rng.integers(len(self.actions)))],)
        order = rng.permutation(len(self.actions))
        return tuple(self.actions[i] for i in order)

    def expected_steps(self) -> float:
        return (
            self.p
            if self.kind == "optional"
            else 1.0
            if self.kind == "choice"
            else len(self.actions)
        )

    def remap(self, mapping: dict[int, int]) -> Node:
        return Node(self.kind, tuple(mapping[a] for a in self.actions), self.p)

    def to_json(self, names: Sequence[str]) -> dict:
        out: dict = {"type": self.kind, "actions": list(self.actions)}
        out["names"] = [names[a] for a in self.actions]
        if self.kind == "optional":
            out["p"] = self.p
        return out


@dataclass(frozen=True)
class Macro:
    """A named sub-procedure: a sequence of nodes."""

    name: str
    nodes: tuple[Node, ...]

    def expected_steps(self) -> float:
        return sum(n.expected_steps() for n in self.nodes)


@dataclass
class TaskGrammar:
    """A task: initial scene, sub-procedures; the first ``prefix`` are shared by its family."""

    index: int
    family: int
    name: str
    family_name: str
    initial: State
    macros: list[Macro]
    prefix: int

    def nodes(self) -> Iterator[Node]:
        for m in self.macros:
            yield from m.nodes

    def sample(self, rng: np.random.Generator) -> list[int]:
        return [a for node in self.nodes() for a in node.sample(rng)]

    def num_sequences(self) -> int:
        """Number of expansions counted with multiplicity (distinct node choices)."""
        return math.prod(len(n.alternatives()) for n in self.nodes())

    def sequences(self) -> Iterator[tuple[int, ...]]:
        """Every expansion (may repeat a sequence reached by different node choices)."""
        for parts in itertools.product(*(n.alternatives() for n in self.nodes())):
            yield tuple(a for part in parts for a in part)

    def step_list(self) -> list[int]:
        """The task's actions in order of first appearance in the grammar (its step list)."""
        return list(dict.fromkeys(a for n in self.nodes() for a in n.actions))

    def expected_steps(self) -> float:
        return sum(m.expected_steps() for m in self.macros)

    def remap(self, mapping: dict[int, int]) -> TaskGrammar:
        macros = [Macro(m.name, tuple(n.remap(mapping) for n in m.nodes)) for m in self.macros]
        return TaskGrammar(
            self.index, self.family, self.name, self.family_name, self.initial, macros, self.prefix
        )


def simulate(states: frozenset[State], nodes: Sequence[Node], catalog: Catalog):
    """States reachable after ``nodes`` from any of ``states``; None if some expansion fails."""
    effects, reach = catalog.effects, catalog.reach
    current = states
    for node in nodes:
        nxt: set[State] = set()
        for s in current:
            for alt in node.alternatives():
                t: State | None = s
                for a in alt:
                    t = apply_effect(effects[a], t, reach)
                    if t is None:
                        return None
                nxt.add(t)
        if len(nxt) > MAX_STATE_SET:
            return None
        current = frozenset(nxt)
    return current


def check_task(task: TaskGrammar, catalog: Catalog, rng: np.random.Generator) -> None:
    """Every expansion (or 2000 samples of a big grammar) applies from the initial state."""
    if task.num_sequences() <= MAX_ENUMERATED:
        seqs: Iterator[tuple[int, ...]] | list = task.sequences()
    else:
        seqs = [tuple(task.sample(rng)) for _ in range(2000)]
    for seq in seqs:
        s: State | None = task.initial
        for a in seq:
            s = apply_effect(catalog.effects[a], s, catalog.reach)
            if s is None:
                raise RuntimeError(f"grammar of task {task.name} has an inapplicable expansion")
