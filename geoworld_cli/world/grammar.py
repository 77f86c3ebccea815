"""Hierarchical, branching step grammars over one shared action catalog.

The **catalog** lists every concrete action of a scene with ``n_slots`` slots (place each shape
on each slot, paint each slot each colour, fill, lift, lower, move between slots, remove,
cover); its names are the step names, so two tasks that use the same action share the step
(CrossTask's merged vocabulary).

A task's grammar is a sequence of **sub-procedures** (:class:`Macro`), each a sequence of
**nodes** (:class:`Node`):

- ``step``: one action;
- ``optional``: one action, taken with probability ``p``;
- ``choice``: one of several actions (alternatives, uniform);
- ``unordered``: several actions in a uniformly random order (reorderable steps).

Tasks come in **families**: the tasks of a family start from the same initial scene and share
their first sub-procedures (a common prefix), then diverge, so several futures branch from the
state after the prefix. Sub-procedure templates (:data:`TEMPLATES`) include ones whose effects
are later overwritten (``repaint``), hidden under a lid (``wrap``) or removed (``tidy``), so a
goal state does not reveal every intermediate step.

Every expansion of a task grammar is applicable from the task's initial state: templates are
instantiated against the *set* of states that the grammar so far can reach, an action is only
used where it is applicable in all of them, and :func:`check_task` verifies the expansions.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

from geoworld_cli.world.presets import DifficultyParams
from geoworld_cli.world.world import (
    COLOURS,
    EMPTY,
    REST,
    SHAPES,
    Effect,
    State,
    apply_effect,
    grid_neighbours,
    initial_state,
    is_shape,
    slot_grid,
)

NodeKind = str  # "step" | "optional" | "choice" | "unordered"
#: Cap on the number of distinct states a partial grammar may reach (keeps generation cheap).
MAX_STATE_SET = 256
#: Expansions enumerated by :func:`check_task` before it switches to sampling.
MAX_ENUMERATED = 20000

FAMILY_VERBS = ("Arrange", "Decorate", "Pack", "Sort", "Assemble", "Display", "Stage", "Set Up")
FAMILY_NOUNS = ("Tokens", "Blocks", "Tiles", "Gems", "Pieces", "Figures", "Beads", "Cards")


@dataclass(frozen=True)
class Catalog:
    """Every concrete action of a scene; ``names[i]`` describes ``effects[i]``; ``reach[s]``
    the slots the hand at ``s`` can work on."""

    slot_names: tuple[str, ...]
    effects: tuple[Effect, ...]
    names: tuple[str, ...]
    reach: tuple[frozenset[int], ...]
    index: dict[Effect, int] = field(repr=False, compare=False)

    def find(self, op: str, slot: int, **kw: int) -> int:
        return self.index[Effect(op, slot, **kw)]


def build_catalog(n_slots: int) -> Catalog:
    """All actions for ``n_slots`` slots, with their step names (no commas).

    Moves go to neighbouring slots only (the hand's reach).
    """
    _, _, slots = slot_grid(n_slots)
    reach = grid_neighbours(n_slots)
    effects: list[Effect] = []
    names: list[str] = []

    def add(effect: Effect, name: str) -> None:
        effects.append(effect)
        names.append(name)

    for s, sname in enumerate(slots):
        for k, shape in enumerate(SHAPES, start=1):
            add(Effect("place", s, shape=k), f"place {shape} on {sname}")
        for c in range(1, len(COLOURS)):
            add(Effect("paint", s, colour=c), f"paint {sname} {COLOURS[c]}")
        add(Effect("fill", s), f"fill {sname}")
        add(Effect("lift", s), f"lift {sname}")
        add(Effect("lower", s), f"lower {sname}")
        add(Effect("remove", s), f"remove {sname}")
        add(Effect("cover", s), f"cover {sname}")
        for d, dname in enumerate(slots):
            if d != s and d in reach[s]:
                add(Effect("move", s, dest=d), f"move {sname} to {dname}")
    assert all("," not in n for n in names)
    index = {e: i for i, e in enumerate(effects)}
    return Catalog(tuple(slots), tuple(effects), tuple(names), reach, index)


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


# ---------------------------------------------------------------------------------------------
# Sub-procedure templates. Each takes the builder and the reachable state set and returns
# (name, nodes) or None when the scene does not allow it.


class _Builder:
    """Draws template parameters, preferring actions other tasks already use (``share``)."""

    def __init__(self, catalog: Catalog, params: DifficultyParams, rng: np.random.Generator):
        self.catalog = catalog
        self.params = params
        self.rng = rng
        self.used: set[int] = set()

    def slots(
        self, states: frozenset[State], pred: Callable[[tuple], bool], near: int | None = None
    ) -> list[int]:
        """Slots where ``pred(slot attributes)`` holds in every state and that the hand can
        reach in every state (and, with ``near``, that neighbour slot ``near``)."""
        n = len(self.catalog.slot_names)
        reach = self.catalog.reach
        out = []
        for i in range(n):
            if near is not None and i not in reach[near]:
                continue
            if all(pred(s[0][i]) and (s[1] == REST or i in reach[s[1]]) for s in states):
                out.append(i)
        return out

    def pick_slot(self, options: list[int]) -> int | None:
        return int(options[int(self.rng.integers(len(options)))]) if options else None

    def pick(self, options: list[int], k: int = 1) -> list[int] | None:
        """``k`` distinct catalog ids from ``options``; reuse used ones with prob ``share``."""
        options = list(dict.fromkeys(options))
        if len(options) < k:
            return None
        chosen: list[int] = []
        for _ in range(k):
            pool = [o for o in options if o not in chosen]
            shared = [o for o in pool if o in self.used]
            if shared and self.rng.random() < self.params.share:
                pool = shared
            chosen.append(pool[int(self.rng.integers(len(pool)))])
        return chosen

    def paints(self, states: frozenset[State], slot: int, exclude: Sequence[int] = ()) -> list[int]:
        """Paint actions for ``slot`` applicable in every state (colour differs everywhere)."""
        out = []
        for c in range(1, len(COLOURS)):
            if c in exclude or any(s[0][slot][1] == c for s in states):
                continue
            out.append(self.catalog.find("paint", slot, colour=c))
        return out

    def name(self, template: str, slot: int) -> str:
        return f"{template} {self.catalog.slot_names[slot]}"

    def step(self, op: str, slot: int, **kw: int) -> int:
        return self.catalog.find(op, slot, **kw)

    def branchy(self) -> bool:
        return self.rng.random() < min(0.9, 0.5 * self.params.branch_weight)


def _present(a: tuple) -> bool:
    return is_shape(a[0])


def _t_build(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, lambda a: a[0] == EMPTY))
    if x is None:
        return None
    place = b.pick([b.step("place", x, shape=k) for k in range(1, len(SHAPES) + 1)])
    # after the place: a grey outline shape in x, the hand at x
    after = frozenset({(s[0][:x] + ((1, 0, 0, 0),) + s[0][x + 1 :], x) for s in states})
    paint = b.pick(b.paints(after, x), 2 if b.branchy() else 1)
    if place is None or paint is None:
        return None
    nodes = [Node("step", (place[0],))]
    nodes.append(Node("choice", tuple(paint)) if len(paint) > 1 else Node("step", (paint[0],)))
    nodes.append(Node("optional", (b.step("fill", x),), b.params.p_optional))
    return b.name("build", x), nodes


def _t_decorate(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, _present))
    if x is None:
        return None
    paint = b.pick(b.paints(states, x))
    if paint is None:
        return None
    others = []
    if all(s[0][x][2] == 0 for s in states):
        others.append(b.step("fill", x))
    if all(s[0][x][3] == 0 for s in states):
        others.append(b.step("lift", x))
    other = b.pick(others)
    if other is None:
        return None
    return b.name("decorate", x), [Node("unordered", (paint[0], other[0]))]


def _t_style_pair(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, _present))
    if x is None:
        return None
    y = b.pick_slot([v for v in b.slots(states, _present, near=x) if v != x])
    if y is None:
        return None
    px, py = b.pick(b.paints(states, x)), b.pick(b.paints(states, y))
    if px is None or py is None:
        return None
    return b.name("style", x) + f" and {b.catalog.slot_names[y]}", [
        Node("unordered", (px[0], py[0]))
    ]


def _t_shift(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, _present))
    if x is None:
        return None
    empty = [d for d in range(len(b.catalog.slot_names)) if d != x and d in b.catalog.reach[x]]
    empty = [d for d in empty if all(s[0][d][0] == EMPTY for s in states)]
    if not empty:
        return None
    y = b.pick([b.step("move", x, dest=d) for d in empty])
    if y is None:
        return None
    dest = b.catalog.effects[y[0]].dest
    nodes = [Node("step", (y[0],))]
    if all(s[0][x][3] == 0 for s in states):
        nodes.append(Node("optional", (b.step("lift", dest),), b.params.p_optional))
    return b.name("shift", x), nodes


def _t_repaint(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, _present))
    if x is None:
        return None
    first = b.pick(b.paints(states, x))
    if first is None:
        return None
    c1 = b.catalog.effects[first[0]].colour
    second = b.pick(b.paints(states, x, exclude=(c1,)))
    if second is None:
        return None
    return b.name("repaint", x), [
        Node("optional", (first[0],), b.params.p_optional),
        Node("step", (second[0],)),
    ]


def _t_wrap(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, _present))
    if x is None:
        return None
    if b.branchy():
        paint = b.pick(b.paints(states, x), 2)
        if paint is None:
            return None
        first = Node("choice", tuple(paint))
    elif all(s[0][x][2] == 0 for s in states):
        first = Node("optional", (b.step("fill", x),), b.params.p_optional)
    else:
        return None
    return b.name("wrap", x), [first, Node("step", (b.step("cover", x),))]


def _t_tidy(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, _present))
    if x is None:
        return None
    nodes = []
    if all(s[0][x][3] == 0 for s in states):
        nodes.append(Node("optional", (b.step("lift", x),), b.params.p_optional))
    nodes.append(Node("step", (b.step("remove", x),)))
    return b.name("tidy", x), nodes


def _t_finish(b: _Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, lambda a: _present(a) and a[2] == 0 and a[3] == 0))
    if x is None:
        return None
    return b.name("finish", x), [Node("choice", (b.step("fill", x), b.step("lift", x)))]


#: name -> (template, base weight, weight multiplier key: "" | "hide" | "branch").
TEMPLATES: dict[str, tuple[Callable, float, str]] = {
    "build": (_t_build, 1.2, ""),
    "decorate": (_t_decorate, 0.8, "branch"),
    "style": (_t_style_pair, 0.6, "branch"),
    "shift": (_t_shift, 0.7, ""),
    "finish": (_t_finish, 0.5, "branch"),
    "repaint": (_t_repaint, 0.6, "hide"),
    "wrap": (_t_wrap, 0.5, "hide"),
    "tidy": (_t_tidy, 0.35, "hide"),
}


def _template_weights(params: DifficultyParams) -> tuple[list[str], np.ndarray]:
    names = list(TEMPLATES)
    mult = {"": 1.0, "hide": params.hide_weight, "branch": params.branch_weight}
    w = np.array([TEMPLATES[n][1] * mult[TEMPLATES[n][2]] for n in names], dtype=np.float64)
    return names, w / w.sum()


def _grow(
    b: _Builder,
    states: frozenset[State],
    target: float,
    taken: set[str] | None = None,
    attempts: int = 60,
) -> tuple[list[Macro], frozenset[State]]:
    """Append sub-procedures until the expected number of steps reaches ``target``.

    ``taken`` holds the titles (template + slot) the task already has; they are not repeated.
    """
    names, weights = _template_weights(b.params)
    taken = set(taken or ())
    macros: list[Macro] = []
    total = 0.0
    for _ in range(attempts):
        if total >= target - 1e-9:
            break
        name = names[int(b.rng.choice(len(names), p=weights))]
        made = TEMPLATES[name][0](b, states)
        if made is None or made[0] in taken:
            continue
        title, nodes = made
        nxt = simulate(states, nodes, b.catalog)
        if nxt is None:
            continue
        macro = Macro(title, tuple(nodes))
        macros.append(macro)
        taken.add(title)
        total += macro.expected_steps()
        states = nxt
        b.used.update(a for n in nodes for a in n.actions)
    return macros, states


def _initial_scene(b: _Builder, n_slots: int) -> State:
    """About half the slots hold a grey outline shape (at least one, at least one empty)."""
    m = min(n_slots - 1, max(1, int(round(n_slots * 0.5))))
    occupied = set(int(i) for i in b.rng.choice(n_slots, size=m, replace=False))
    slots = []
    for i in range(n_slots):
        kind = int(b.rng.integers(1, len(SHAPES) + 1)) if i in occupied else EMPTY
        slots.append((kind, 0, 0, 0))
    return initial_state(slots)


def generate_tasks(
    n_tasks: int,
    steps_per_task: int,
    catalog: Catalog,
    params: DifficultyParams,
    rng: np.random.Generator,
) -> list[TaskGrammar]:
    """Task grammars in families of 2 (3 once there are 9 or more tasks)."""
    n_slots = len(catalog.slot_names)
    per_family = 3 if n_tasks >= 9 else 2
    n_families = -(-n_tasks // per_family)
    sizes = [n_tasks // n_families + (i < n_tasks % n_families) for i in range(n_families)]
    b = _Builder(catalog, params, rng)
    tasks: list[TaskGrammar] = []
    for fam, size in enumerate(sizes):
        verb = FAMILY_VERBS[fam % len(FAMILY_VERBS)]
        noun = FAMILY_NOUNS[(fam // len(FAMILY_VERBS) + fam) % len(FAMILY_NOUNS)]
        family_name = f"{verb} {noun}"
        if fam >= len(FAMILY_VERBS):
            family_name += f" {fam // len(FAMILY_VERBS) + 1}"
        initial = _initial_scene(b, n_slots)
        start = frozenset({initial})
        prefix_target = max(1.0, round(steps_per_task * 0.35))
        prefix, after_prefix = _grow(b, start, prefix_target)
        siblings: list[set[int]] = []
        for member in range(size):
            body: list[Macro] = []
            for _ in range(20):  # tasks of a family must diverge right after the prefix
                remaining = steps_per_task - sum(m.expected_steps() for m in prefix)
                taken = {m.name for m in prefix}
                body, _ = _grow(b, after_prefix, max(1.0, remaining), taken)
                first = _first_actions(body)
                if body and first not in siblings:
                    break
            siblings.append(_first_actions(body))
            task = TaskGrammar(
                index=len(tasks),
                family=fam,
                name=f"{family_name} {chr(ord('A') + member)}",
                family_name=family_name,
                initial=initial,
                macros=prefix + body,
                prefix=len(prefix),
            )
            check_task(task, catalog, rng)
            tasks.append(task)
    return tasks


def _first_actions(macros: list[Macro]) -> set[int]:
    if not macros:
        return set()
    return set(macros[0].nodes[0].actions)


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


def vary_initial(
    task: TaskGrammar,
    sequence: Sequence[int],
    catalog: Catalog,
    rng: np.random.Generator,
    clutter: float = 0.0,
    tries: int = 30,
) -> State:
    """A per-video initial scene for ``sequence`` (the video's steps).

    Objects of the task's scene keep their slots but get a random shape, colour, fill and
    lift; each empty slot holds a random object with probability ``clutter``. Slot by slot, a
    variant is kept only if ``sequence`` still applies (rejection sampling; after ``tries``
    failures the canonical slot stays), so the result is always valid.
    """
    slots, hand = task.initial
    state = list(slots)
    for i, (kind, *_rest) in enumerate(slots):
        if not is_shape(kind) and not (kind == EMPTY and rng.random() < clutter):
            continue
        for _ in range(tries):
            cand = (
                int(rng.integers(1, len(SHAPES) + 1)),
                int(rng.integers(0, len(COLOURS))),
                int(rng.integers(0, 2)),
                int(rng.integers(0, 2)),
            )
            trial = (tuple(state[:i] + [cand] + state[i + 1 :]), hand)
            if _applies(trial, sequence, catalog):
                state[i] = cand
                break
    return tuple(state), hand


def _applies(state: State, sequence: Sequence[int], catalog: Catalog) -> bool:
    s: State | None = state
    for a in sequence:
        s = apply_effect(catalog.effects[a], s, catalog.reach)
        if s is None:
            return False
    return True
