"""The action catalog of a scene with ``n_slots`` slots.

The **catalog** lists every concrete action (place each shape on each slot, paint each slot each
colour, fill, lift, lower, move between slots, remove, cover); its names are the step names, so
two tasks that use the same action share the step (CrossTask's merged vocabulary).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from geoworld_cli.world.world import COLOURS, SHAPES, Effect, grid_neighbours, slot_grid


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
