"""Euclidean space with the same interface as :class:`PoincareBall` (maps are identities).

``distance="l1"`` is the V-JEPA 2 energy: the *mean* absolute difference over the last dim;
``"l2"`` is the ordinary Euclidean norm. Training and planning code never branch on the space.

``scale`` multiplies every distance. The world model sets it with :func:`matched_scale` so that
the baseline's energy has the magnitude of the ball's: near the origin the Poincaré distance
is 2|x - y|_2 (its flat limit), while the mean L1 of an isotropic difference of per-dimension
std σ is σ·sqrt(2/π) against 2σ·sqrt(S) for 2|·|_2. Without it the Euclidean regression terms
are ~sqrt(2πS) times smaller than the hyperbolic ones (20× at S = 64), and under the same
weights, temperature and gradient clip the two geometries would train on different
objectives. A constant scale changes no plan (CEM's argmin and the relative step prior are
scale-free).
"""

from __future__ import annotations

import math
from typing import Any, Literal

import torch
from torch import Tensor

from geoworld_cli.errors import ConfigError
from geoworld_cli.geometry.base import Geometry, _euclidean_cdist


def matched_scale(distance: str, dim: int) -> float:
    """The scale that gives ``distance`` over ``dim`` dims the magnitude of the ball's flat limit
    2|x - y|_2 for isotropic differences: sqrt(2π·dim) for mean L1, 2 for L2."""
    return math.sqrt(2 * math.pi * dim) if distance == "l1" else 2.0


class Euclidean(Geometry):
    """Flat space: ``dist`` is scale · mean |x - y| ("l1", the V-JEPA 2 energy up to a constant)
    or scale · |x - y|_2 ("l2"); ``scale`` (default 1) is a fixed positive constant."""

    def __init__(self, distance: Literal["l1", "l2"] = "l1", scale: float = 1.0):
        super().__init__()
        if distance not in ("l1", "l2"):
            raise ConfigError(f"distance: expected 'l1' or 'l2', got {distance!r}")
        if not (math.isfinite(scale) and scale > 0):
            raise ConfigError(f"scale: expected a finite number > 0, got {scale!r}")
        self.distance = distance
        self.scale = float(scale)
        self.learnable = False

    name = "euclidean"
    conformal = True

    @classmethod
    def from_config(cls, config: Any) -> Euclidean:
        """Mean-L1 energy, scale-matched to the ball when ``config.match_scale``."""
        scale = matched_scale("l1", config.state_dim) if config.match_scale else 1.0
        return cls("l1", scale)

    @classmethod
    def make(cls, c: float = 1.0, learnable: bool = True, **kwargs: Any) -> Euclidean:
        """Only the ``distance`` ("l1" default, or "l2") and ``scale`` (default 1) keywords."""
        return cls(kwargs.get("distance", "l1"), kwargs.get("scale", 1.0))

    def extra_repr(self) -> str:
        return f"distance={self.distance}, scale={self.scale:.4g}"

    @property
    def c(self) -> Tensor:
        """Curvature 0 (flat), for logging alongside the ball's c."""
        return torch.zeros(())

    def clamp_(self) -> None:
        """Nothing to clamp (kept so training code never branches on the space)."""

    def project(self, x: Tensor) -> Tensor:
        return x

    def clip_tangent(self, v: Tensor) -> Tensor:
        return v

    def inverts_clipped(self, dtype: torch.dtype) -> bool:
        return True  # expmap0 and logmap0 are the identity

    def expmap0(self, v: Tensor) -> Tensor:
        return v

    def logmap0(self, y: Tensor) -> Tensor:
        return y

    def mobius_add(self, x: Tensor, y: Tensor) -> Tensor:
        return x + y

    def transp0(self, x: Tensor, v: Tensor) -> Tensor:
        return v

    def step(self, x: Tensor, v: Tensor) -> Tensor:
        """Head update x + v."""
        return x + v

    def inner(self, x: Tensor, u: Tensor, v: Tensor) -> Tensor:
        """⟨u, v⟩ (the flat metric): (..., D) -> (...)."""
        return (u * v).sum(-1)

    def expmap(self, x: Tensor, u: Tensor) -> Tensor:
        return x + u

    def logmap(self, x: Tensor, y: Tensor) -> Tensor:
        return y - x

    def dist(self, x: Tensor, y: Tensor) -> Tensor:
        """(..., D), (..., D) -> (...): scale · mean |x - y| (l1) or scale · |x - y|_2 (l2)."""
        diff = x - y
        if self.distance == "l1":
            d = diff.abs().mean(-1)
        else:
            sq = (diff * diff).sum(-1)
            zero = sq == 0  # sqrt'(0) is infinite: keep the gradient at x == y finite (0)
            d = torch.where(zero, torch.zeros_like(sq), torch.where(zero, 1.0, sq).sqrt())
        return d if self.scale == 1.0 else d * self.scale

    def cdist(self, x: Tensor, y: Tensor) -> Tensor:
        """(..., n, D), (..., m, D) -> (..., n, m)."""
        if self.distance == "l1":
            d = torch.cdist(x, y, p=1) / x.shape[-1]
        else:
            d = _euclidean_cdist(x, y)
        return d if self.scale == 1.0 else d * self.scale

    def dist0(self, x: Tensor) -> Tensor:
        """(..., D) -> (...): distance to the origin."""
        return self.dist(x, torch.zeros_like(x))

    def dist_tangent(self, u: Tensor, v: Tensor) -> Tensor:
        """Same as :meth:`dist` (tangent vectors are points in flat space)."""
        return self.dist(u, v)

    def norm_tangent(self, x: Tensor, u: Tensor) -> Tensor:
        """Length of a tangent vector u at x under the flat metric (λ = 1): |u|_2, (..., D) ->
        (...). The metric's norm, not :meth:`dist` (which may be the scaled mean L1)."""
        return u.norm(dim=-1)

    def lambda_x(self, x: Tensor) -> Tensor:
        """Conformal factor of flat space: ones of shape (..., 1)."""
        return torch.ones_like(x[..., :1])
