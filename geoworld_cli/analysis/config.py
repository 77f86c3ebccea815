"""``LandscapeConfig``: the options of ``geoworld landscape`` and their checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from geoworld_cli.config import check, check_between, check_seed, setting


@dataclass
class LandscapeConfig:
    """Options of ``geoworld landscape``.

    grid: points per axis of the (α, β) grid (odd keeps s on a grid point).
    radius: half-width R of the grid in tangent-length units (geodesic length on the ball, L2
        length for the flat model); None = 1.5 × the largest goal α coordinate of the
        selected episodes, per model.
    episodes: test episodes per model (all are in the JSON; the PNGs show the first).
    horizon, convention, split: which episodes (``data/episodes.py``).
    delta_subsets, delta_size, delta_base_points: Gromov δ protocol (K subsets of M points
        drawn without replacement, δ at that many base points each; exact when equal to M).
    checkpoint: "auto" (grl if the run has it, else sft), "sft" or "grl".
    goal_projection: how goals and one-step targets are encoded, as in ``geoworld plan``:
        "target" (the EMA projection) or "online"; start states always use the online one.
    seed: episode order, subset draws, fallback u2 direction.
    """

    grid: int = setting(41, "Grid points per axis.")
    radius: float | None = setting(
        None,
        "Half-width R of the (α, β) grid in tangent length (geodesic length on the ball, L2 "
        "for the Euclidean model). Default: 1.5 × the largest start-to-goal length of the "
        "chosen episodes.",
    )
    episodes: int = setting(4, "Test episodes to landscape per model.")
    horizon: int = setting(3, "Episode horizon T.")
    convention: Literal["pdpp", "p3iv", "schema", "plain"] = setting(
        "pdpp", "Episode convention: pdpp, p3iv, schema or plain."
    )
    split: str = setting("test", "Which split's episodes.")
    delta_subsets: int = setting(10, "Gromov δ: number K of random subsets.")
    delta_size: int = setting(500, "Gromov δ: points M per subset, without replacement.")
    delta_base_points: int = setting(
        1, "Gromov δ: base points per subset (1 = fast lower bound; M = exact)."
    )
    checkpoint: Literal["auto", "sft", "grl"] = setting(
        "auto", "Which model: auto (grl if present, else sft), sft or grl."
    )
    goal_projection: Literal["target", "online"] = setting(
        "target",
        "Encode goals and one-step targets with the EMA 'target' projection (the default, as "
        "geoworld plan does) or the 'online' one.",
    )
    seed: int = setting(0, "Episode order and δ subset draws.")

    def validate(self) -> None:
        check(self.grid >= 3, "grid", self.grid, "an integer >= 3")
        check(self.radius is None or self.radius > 0, "radius", self.radius, "a positive number")
        check(self.episodes >= 1, "episodes", self.episodes, "an integer >= 1")
        check(self.horizon >= 1, "horizon", self.horizon, "an integer >= 1")
        check(self.delta_subsets >= 1, "delta_subsets", self.delta_subsets, "an integer >= 1")
        check(self.delta_size >= 4, "delta_size", self.delta_size, "an integer >= 4")
        check(
            1 <= self.delta_base_points <= self.delta_size,
            "delta_base_points",
            self.delta_base_points,
            f"an integer in [1, delta_size = {self.delta_size}]",
        )
        check_between(self.grid, "grid", 3, 1001)
        if self.radius is not None:
            check_between(self.radius, "radius", 0.0, 1e3)
        check_between(self.episodes, "episodes", 1, 100_000)
        check_between(self.horizon, "horizon", 1, 256)
        check_between(self.delta_subsets, "delta_subsets", 1, 100_000)
        check_between(self.delta_size, "delta_size", 4, 20_000)
        check_seed(self.seed)
