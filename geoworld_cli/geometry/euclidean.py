"""Euclidean space with the same interface as :class:`PoincareBall` (maps are identities).

``distance="l1"`` is the V-JEPA 2 energy: the *mean* absolute difference over the last dim;
``"l2"`` is the ordinary Euclidean norm. Training and planning code never branch on the space.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor, nn

from geoworld_cli.errors import ConfigError


class Euclidean(nn.Module):
    """Flat space: ``dist`` is mean |x - y| ("l1", the V-JEPA 2 energy) or |x - y|_2 ("l2")."""

    def __init__(self, distance: Literal["l1", "l2"] = "l1"):
        super().__init__()
        if distance not in ("l1", "l2"):
            raise ConfigError(f"distance: expected 'l1' or 'l2', got {distance!r}")
        self.distance = distance
        self.learnable = False
        self.name = "euclidean"

    def extra_repr(self) -> str:
        return f"distance={self.distance}"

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

    def expmap0(self, v: Tensor) -> Tensor:
        return v

    def logmap0(self, y: Tensor) -> Tensor:
        return y

    def mobius_add(self, x: Tensor, y: Tensor) -> Tensor:
        return x + y

    def expmap(self, x: Tensor, u: Tensor) -> Tensor:
        return x + u

    def logmap(self, x: Tensor, y: Tensor) -> Tensor:
        return y - x

    def dist(self, x: Tensor, y: Tensor) -> Tensor:
        """(..., D), (..., D) -> (...): mean |x - y| (l1) or |x - y|_2 (l2)."""
        diff = x - y
        if self.distance == "l1":
            return diff.abs().mean(-1)
        sq = (diff * diff).sum(-1)
        zero = sq == 0  # sqrt'(0) is infinite: keep the gradient at x == y finite (0)
        return torch.where(zero, torch.zeros_like(sq), torch.where(zero, 1.0, sq).sqrt())

    def cdist(self, x: Tensor, y: Tensor) -> Tensor:
        """(..., n, D), (..., m, D) -> (..., n, m)."""
        if self.distance == "l1":
            return torch.cdist(x, y, p=1) / x.shape[-1]
        return torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist")

    def dist0(self, x: Tensor) -> Tensor:
        """(..., D) -> (...): distance to the origin."""
        return self.dist(x, torch.zeros_like(x))

    def dist_tangent(self, u: Tensor, v: Tensor) -> Tensor:
        """Same as :meth:`dist` (tangent vectors are points in flat space)."""
        return self.dist(u, v)

    def lambda_x(self, x: Tensor) -> Tensor:
        """Conformal factor of flat space: ones of shape (..., 1)."""
        return torch.ones_like(x[..., :1])
