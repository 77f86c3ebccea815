"""Task grammars generated in families, and per-video initial scenes.

Tasks come in **families**: the tasks of a family start from the same initial scene and share
their first sub-procedures (a common prefix), then diverge, so several futures branch from the
state after the prefix. Sub-procedures are drawn from :data:`~.templates.TEMPLATES` until a
task's expected number of steps is reached.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from geoworld_cli.world.catalog import Catalog
from geoworld_cli.world.grammar import Macro, TaskGrammar, check_task, simulate
from geoworld_cli.world.presets import DifficultyParams
from geoworld_cli.world.templates import TEMPLATES, Builder, template_weights
from geoworld_cli.world.world import (
    COLOURS,
    EMPTY,
    SHAPES,
    State,
    apply_effect,
    initial_state,
    is_shape,
)

FAMILY_VERBS = ("Arrange", "Decorate", "Pack", "Sort", "Assemble", "Display", "Stage", "Set Up")
FAMILY_NOUNS = ("Tokens", "Blocks", "Tiles", "Gems", "Pieces", "Figures", "Beads", "Cards")


def _grow(
    b: Builder,
    states: frozenset[State],
    target: float,
    taken: set[str] | None = None,
    attempts: int = 60,
) -> tuple[list[Macro], frozenset[State]]:
    """Append sub-procedures until the expected number of steps reaches ``target``.

    ``taken`` holds the titles (template + slot) the task already has; they are not repeated.
    """
    names, weights = template_weights(b.params)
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


def _initial_scene(b: Builder, n_slots: int) -> State:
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
    b = Builder(catalog, params, rng)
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
    slots, hand, marks = task.initial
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
            trial = (tuple(state[:i] + [cand] + state[i + 1 :]), hand, marks)
            if _applies(trial, sequence, catalog):
                state[i] = cand
                break
    return tuple(state), hand, marks


def _applies(state: State, sequence: Sequence[int], catalog: Catalog) -> bool:
    s: State | None = state
    for a in sequence:
        s = apply_effect(catalog.effects[a], s, catalog.reach)
        if s is None:
            return False
    return True
