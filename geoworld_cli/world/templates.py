"""Sub-procedure templates and the :class:`Builder` that instantiates them.

Each template takes the builder and the reachable state set and returns (name, nodes) or None
when the scene does not allow it. Templates include ones whose effects are later overwritten
(``repaint``), hidden under a lid (``wrap``) or removed (``tidy``), so a goal state does not
reveal every intermediate step; :data:`TEMPLATES` weighs them by difficulty.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from geoworld_cli.world.catalog import Catalog
from geoworld_cli.world.grammar import Node
from geoworld_cli.world.presets import DifficultyParams
from geoworld_cli.world.world import COLOURS, EMPTY, REST, SHAPES, State, is_shape


class Builder:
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


def _t_build(b: Builder, states: frozenset[State]):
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


def _t_decorate(b: Builder, states: frozenset[State]):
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


def _t_style_pair(b: Builder, states: frozenset[State]):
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


def _t_shift(b: Builder, states: frozenset[State]):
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


def _t_repaint(b: Builder, states: frozenset[State]):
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


def _t_wrap(b: Builder, states: frozenset[State]):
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


def _t_tidy(b: Builder, states: frozenset[State]):
    x = b.pick_slot(b.slots(states, _present))
    if x is None:
        return None
    nodes = []
    if all(s[0][x][3] == 0 for s in states):
        nodes.append(Node("optional", (b.step("lift", x),), b.params.p_optional))
    nodes.append(Node("step", (b.step("remove", x),)))
    return b.name("tidy", x), nodes


def _t_finish(b: Builder, states: frozenset[State]):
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


def template_weights(params: DifficultyParams) -> tuple[list[str], np.ndarray]:
    names = list(TEMPLATES)
    mult = {"": 1.0, "hide": params.hide_weight, "branch": params.branch_weight}
    w = np.array([TEMPLATES[n][1] * mult[TEMPLATES[n][2]] for n in names], dtype=np.float64)
    return names, w / w.sum()
