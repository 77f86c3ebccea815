"""H-JEPA projection: frozen-encoder features -> points of the latent space.

    f (..., D_enc) -> LayerNorm -> Linear(D_enc, S) -> × α -> clip_tangent -> expmap0 -> (..., S)

α = exp(log α) is one learnable scale, initialised to S^(-1/2) (MERU), so that with the
Linear initialised at std D_enc^(-1/2) a layer-normed feature maps to a tangent vector of norm
~1 (raw features have norm ~sqrt(D_enc) and would saturate tanh, notes/hyperbolic.md pitfall 1).
``clamp_`` keeps log α <= 0. On the Poincaré ball the tangent vector is clipped to
sqrt(c)·|v| <= clip_r and mapped with ``expmap0``; with the Euclidean geometry both are identities,
so the same module is the V-JEPA 2 baseline's (normalised, linearly projected) latent.

The geometry (which owns the learnable curvature) is *shared* with the world model and is not
registered as a submodule here: one ``log_c`` parameter, one state-dict key.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class HJEPAProjection(nn.Module):
    """Trainable light projection onto the geometry's space.

    Args:
        feature_dim: D_enc, the frozen-encoder feature dimension.
        state_dim: S, the latent dimension.
        geometry: a ``PoincareBall`` or ``Euclidean`` (held by reference, not registered).
    """

    def __init__(self, feature_dim: int, state_dim: int, geometry: nn.Module):
        super().__init__()
        self.norm = nn.LayerNorm(feature_dim)
        self.linear = nn.Linear(feature_dim, state_dim)
        self.log_alpha = nn.Parameter(torch.tensor(-0.5 * math.log(state_dim)))
        object.__setattr__(self, "geometry", geometry)  # shared, deliberately unregistered
        nn.init.normal_(self.linear.weight, std=feature_dim**-0.5)
        nn.init.zeros_(self.linear.bias)

    def tangent(self, features: Tensor) -> Tensor:
        """(..., D_enc) -> (..., S): the clipped tangent vector at the origin (before expmap0)."""
        v = self.linear(self.norm(features)) * self.log_alpha.exp()
        return self.geometry.clip_tangent(v)

    def forward(self, features: Tensor) -> Tensor:
        """(..., D_enc) -> (..., S): points of the latent space (inside the ball)."""
        return self.geometry.expmap0(self.tangent(features))

    @torch.no_grad()
    def clamp_(self) -> None:
        """Keep log α <= 0 (α <= 1); call after each optimiser step."""
        self.log_alpha.clamp_(max=0.0)
