"""Energy surfaces: the 2-D energy landscape of a world model around a plan's start state.

Around a reference state s (an encoded episode start) with goal g, two tangent directions at s
are swept:

- u1 = logmap_s(g), normalised;
- u2 = the direction of *another* trajectory (start s', goal g') seen from s,
  logmap_s(g') − logmap_s(s') (exactly g' − s' in flat space), made orthogonal to u1 by
  Gram–Schmidt and normalised.

On the Poincaré ball the tangent space at s carries the Riemannian metric
⟨u, v⟩_s = λ_s²·⟨u, v⟩ with λ_s = 2/(1 − c|s|²). Because it is a multiple of the Euclidean
inner product, orthogonality is the Euclidean one, and a unit vector has Euclidean norm 1/λ_s:
both directions are divided by their Riemannian length λ_s·|u| (``geometry.norm_tangent``).
Then expmap_s(α u1 + β u2) lies at geodesic distance √(α² + β²) from s, so the grid
coordinates (α, β) ∈ [−R, R]² are geodesic lengths and the goal sits at (d(s, g), 0). For the
Euclidean model λ_s = 1 and the grid is s + α u1 + β u2 with α, β L2 lengths (its energy, the
mean L1, is not the length of the grid coordinates), and the goal sits at (|g − s|₂, 0). On the
hyperboloid (Lorentz model) tangent vectors at s are ambient vectors with ⟨s, u⟩_L = 0 and the
metric is the Minkowski product, not conformal: Gram–Schmidt runs in that metric
(``geometry.orthogonal``), and the grid coordinates are again geodesic lengths.

Two landscapes are evaluated on the grid points p(α, β):

- ``distance``: the planning energy ``model.energy(p, g)`` (the latent distance to the goal);
- ``one_step``: ``model.energy(rollout(p, [a1])[:, -1], x2)`` — one predictor step with the
  episode's ground-truth first action a1, scored against the encoded true next state x2.

As in ``geoworld plan``, s = ``encode(x_1)`` (online projection) while the goal g and x2 go
through ``encode_target`` (the EMA projection the predictions were trained to match), unless
``goal_projection = "online"``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from geoworld_cli.analysis.config import LandscapeConfig
from geoworld_cli.errors import RunError

# ------------------------------------------------------------------------ tangent frame


@dataclass
class TangentFrame:
    """Two orthonormal (in the metric at s) tangent vectors at s, each (S,) float64.

    ``goal_distance`` = |logmap_s(g)|_s, the goal's α coordinate (= d(s, g) on the ball; the
    L2 length in flat space, where the energy is the mean L1); ``u2_source`` says
    where u2 came from: the index of the other trajectory used, or "random".
    """

    u1: Tensor
    u2: Tensor
    goal_distance: float
    u2_source: int | str


def tangent_frame(
    geometry,
    s: Tensor,
    goal: Tensor,
    others: list[tuple[Tensor, Tensor]],
    seed: int = 0,
    tol: float = 1e-6,
) -> TangentFrame:
    """The (u1, u2) frame at ``s`` (see the module docstring). All tensors (S,), float64.

    ``others`` lists (start, goal) of other trajectories, tried in order until one gives a
    direction that is not (numerically) parallel to u1; if none does, u2 is a seeded random
    direction. Raises ValueError when s and the goal coincide (u1 undefined).
    """
    raw = geometry.logmap(s, goal)
    length = geometry.norm_tangent(s, raw)
    goal_distance = float(length)
    if not goal_distance > tol:
        raise ValueError(
            f"the goal coincides with the reference state (d = {goal_distance:.3g}"
            f"{_how_far(geometry, s)})"
        )
    u1 = raw / length
    for j, (start_j, goal_j) in enumerate(others):
        w = geometry.logmap(s, goal_j) - geometry.logmap(s, start_j)
        u2 = _orthonormal(geometry, s, w, u1, tol)
        if u2 is not None:
            return TangentFrame(u1, u2, goal_distance, j)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(8):
        w = torch.randn(s.shape, generator=gen, dtype=s.dtype)
        u2 = _orthonormal(geometry, s, w, u1, tol)
        if u2 is not None:
            return TangentFrame(u1, u2, goal_distance, "random")
    raise ValueError(
        "could not find a second direction (the latent space is 1-dimensional?"
        f"{_how_far(geometry, s)})"
    )


#: Beyond this distance from the origin a state's tangent vectors are lost to float64
#: cancellation (the hyperboloid's x_0 ~ e^d/2, the ball's 1 - |x|² ~ e^-d).
_FAR = 20.0


def _how_far(geometry, s: Tensor) -> str:
    """The reference state's distance from the origin, and what to do when it is too far."""
    d0 = float(geometry.dist0(s))
    if not d0 > _FAR:
        return ""
    return (
        f"; the reference state lies at distance {d0:.3g} from the origin, where float64 "
        "rounding erases its tangent directions: a raw projection of unnormalised features "
        "(--objective paper) puts states at the geometry's cap; --projection scaled keeps "
        "them near the origin"
    )


def _orthonormal(geometry, s: Tensor, w: Tensor, u1: Tensor, tol: float) -> Tensor | None:
    """Gram–Schmidt of w against u1 in the metric at s (``geometry.orthogonal``: the Euclidean
    projection for conformal models), unit |·|_s. w is first made tangent at s
    (``geometry.proju``: a no-op but on the hyperboloid)."""
    w = geometry.proju(s, w)
    norm_w = w.norm()
    if not norm_w > 0:
        return None
    w = geometry.orthogonal(s, w, u1)
    if not w.norm() > tol * norm_w:
        return None
    return w / geometry.norm_tangent(s, w)


def grid_coordinates(grid: int, radius: float) -> Tensor:
    """(G,) float64: ``grid`` evenly spaced values in [−radius, radius]."""
    return torch.linspace(-radius, radius, grid, dtype=torch.float64)


def grid_points(geometry, s: Tensor, frame: TangentFrame, coords: Tensor) -> Tensor:
    """(G, G, S) points p[i, j] = expmap_s(coords[i]·u1 + coords[j]·u2) (i: α, j: β)."""
    a = coords[:, None, None]
    b = coords[None, :, None]
    tangents = a * frame.u1 + b * frame.u2  # (G, G, S)
    return geometry.expmap(s.expand_as(tangents), tangents)


# ------------------------------------------------------------------------ landscapes


@torch.no_grad()
def distance_landscape(model, points: Tensor, goal: Tensor) -> Tensor:
    """(G, G) float64 planning energy ``model.energy(p, goal)`` at every grid point."""
    e = model.energy(points, goal.expand_as(points)).double()
    _check_finite(e, "distance landscape")
    return e


@torch.no_grad()
def one_step_landscape(
    model, points: Tensor, action: Tensor, target: Tensor, chunk: int = 4096
) -> Tensor:
    """(G, G) float64 energy of one predictor step from every grid point.

    Args:
        points: (G, G, S) grid points; action: the first action, () int64 or (A,) float;
        target: (S,) the encoded true next state x2.
    """
    g1, g2, dim = points.shape
    flat = points.reshape(-1, dim)
    dtype = _model_dtype(model)
    out = []
    for lo in range(0, flat.shape[0], chunk):
        p = flat[lo : lo + chunk].to(dtype)
        acts = action.expand(p.shape[0], 1, *action.shape)
        nxt = model.rollout(p, acts)[:, -1]
        out.append(model.energy(nxt.double(), target.expand(p.shape[0], dim)).double())
    e = torch.cat(out).reshape(g1, g2)
    _check_finite(e, "one-step landscape")
    return e


def _model_dtype(model) -> torch.dtype:
    """The dtype the model computes in: its weight matrices' (the curvature's 0-d log c is
    float64 whatever the model's dtype)."""
    params = getattr(model, "parameters", None)
    if params is not None:
        for p in params():
            if p.ndim > 0:
                return p.dtype
    return torch.float32


def _check_finite(e: Tensor, what: str) -> None:
    if not torch.isfinite(e).all():
        bad = (~torch.isfinite(e)).nonzero()[0].tolist()
        raise FloatingPointError(f"{what}: non-finite energy at grid index {bad}")


@dataclass
class EpisodeStates:
    """The encoded states of one episode, as the planner sees them.

    ``states`` (T+1, S): x_1 .. x_{T+1} through the online projection (``encode``, what the
    predictor is fed); ``targets`` (T+1, S): the same through the goal projection (the EMA
    ``encode_target`` by default, what predictions are trained to match and what the planner
    uses as goal). None means "same as states".
    """

    episode_id: str
    task_id: str
    states: Tensor
    actions: Tensor  # (T,) int64 or (T, A) float
    targets: Tensor | None = None

    @property
    def start(self) -> Tensor:
        return self.states[0]

    @property
    def goal(self) -> Tensor:
        return (self.states if self.targets is None else self.targets)[-1]

    @property
    def next_target(self) -> Tensor:
        """x_2 as a target (what one step from x_1 should reach)."""
        return (self.states if self.targets is None else self.targets)[1]


@torch.no_grad()
def episode_landscape(
    model,
    episode: EpisodeStates,
    others: list[EpisodeStates],
    coords: Tensor,
    seed: int = 0,
) -> dict[str, Any]:
    """Both landscapes around one episode's start state (float64 geometry, JSON-able dict)."""
    geometry = model.geometry
    s, goal, x2 = episode.start.double(), episode.goal.double(), episode.next_target.double()
    frame = tangent_frame(
        geometry, s, goal, [(o.start.double(), o.goal.double()) for o in others], seed=seed
    )
    points = grid_points(geometry, s, frame, coords)
    distance = distance_landscape(model, points, goal)
    one_step = one_step_landscape(model, points, episode.actions[0], x2)
    return {
        "episode_id": episode.episode_id,
        "task_id": episode.task_id,
        "start_energy": float(model.energy(s, goal)),
        "goal_distance": frame.goal_distance,
        "goal_coords": [frame.goal_distance, 0.0],
        "u2_source": (
            others[frame.u2_source].episode_id
            if isinstance(frame.u2_source, int)
            else frame.u2_source
        ),
        "first_action": episode.actions[0].tolist(),
        "distance": distance.tolist(),
        "one_step": one_step.tolist(),
    }


def tangent_length(geometry, s: Tensor, goal: Tensor) -> float:
    """|logmap_s(goal)|_s: the goal's α coordinate, in grid units (= d(s, goal) on the ball;
    the L2 length |goal − s| in flat space, whose energy is the mean L1 instead)."""
    return float(geometry.norm_tangent(s, geometry.logmap(s, goal)))


@torch.no_grad()
def auto_radius(geometry, episodes: list[EpisodeStates], factor: float = 1.5) -> float:
    """``factor`` × the largest goal α coordinate, so every goal lies inside the grid."""
    lengths = [tangent_length(geometry, e.start.double(), e.goal.double()) for e in episodes]
    radius = factor * max(lengths)
    if not radius > 0:
        raise ValueError("every selected episode has its goal equal to its start state")
    return radius


@torch.no_grad()
def encode_states(model, feats: Tensor, goal_projection: str) -> tuple[Tensor, Tensor]:
    """(E, T+1, D) features -> online states and goal-projection states, each (E, T+1, S)."""
    x = feats.to(_model_dtype(model))
    states = model.encode(x)
    if goal_projection == "target" and hasattr(model, "encode_target"):
        return states, model.encode_target(x)
    return states, states


@torch.no_grad()
def model_landscapes(model, episodes: list[EpisodeStates], cfg: LandscapeConfig) -> dict[str, Any]:
    """Landscapes around the first ``cfg.episodes`` usable episodes of ``episodes``.

    An episode whose goal equals its start (u1 undefined) is skipped and listed. For each
    landscaped episode the following episodes of the list, in order, supply u2.
    """
    usable, degenerate = [], []
    for k, e in enumerate(episodes):
        d = tangent_length(model.geometry, e.start.double(), e.goal.double())
        (usable if d > 1e-9 else degenerate).append(k)
    chosen = usable[: cfg.episodes]
    if not chosen:
        raise RunError("every episode has its goal state equal to its start state")
    radius = cfg.radius or auto_radius(model.geometry, [episodes[k] for k in chosen])
    coords = grid_coordinates(cfg.grid, radius)
    results = [
        episode_landscape(
            model, episodes[k], episodes[k + 1 :] + episodes[:k], coords, seed=cfg.seed + k
        )
        for k in chosen
    ]
    return {
        "radius": radius,
        "coords": coords.tolist(),
        "episodes": results,
        "skipped_start_equals_goal": [episodes[k].episode_id for k in degenerate],
    }
