"""H-JEPA projection: frozen-encoder features -> points of the latent space.

    f (..., D_enc) -> LayerNorm -> Linear(D_enc, S) -> × α -> clip_tangent -> expmap0 -> (..., S)

α = exp(log α) is one learnable scale, initialised to S^(-1/2) (MERU), so that with the
Linear initialised at std D_enc^(-1/2) a layer-normed feature maps to a tangent vector of norm
~1 (raw features have norm ~sqrt(D_enc) and would saturate tanh, notes/hyperbolic.md pitfall 1).
``clamp_`` keeps log α <= 0. On the Poincaré ball the tangent vector is clipped to
sqrt(c)·|v| <= clip_r and mapped with ``expmap0``; with the Euclidean geometry both are identities,
so the same module is the V-JEPA 2 baseline's (normalised, linearly projected) latent.

``fixed=True`` is the paper's H-JEPA projection: exp₀ of the frozen feature itself, with only
the curvature learnable. Its one operation before the map is a fixed, non-trained
normalisation: LayerNorm without affine parameters (per-vector zero mean, unit variance), times
D_enc^(-1/2), so every tangent vector has norm ~1 whatever the encoder's feature scale (raw
V-JEPA 2 features have norm ~30 and would all land on the boundary). The state dimension is
then D_enc. (The ``stable`` objective's projection, ``ModelConfig.projection = "fixed"``.)

``raw=True`` (with ``fixed``) is the paper's Eq. 2 read literally, s = exp₀(E(x)): no
normalisation, no scale, no clip (``ModelConfig.projection = "exp0"``, the ``paper``
objective). A feature with sqrt(c)·|f| past artanh(1 - 4e-3) ≈ 3.1 lands on the float32
projection sphere |s| = (1 - 4e-3)/sqrt(c) (``geometry/poincare.py``: tanh saturates and
``project`` rescales; the value stays finite, the direction is kept, the length is lost).
With the Euclidean geometry s = f.

``scale`` = κ ≠ 1 (with ``raw``) maps s = exp₀(κ·E(x)) with a fixed, non-trained κ
(``ModelConfig.projection = "scaled"``, ``tangent_scale``): the reading of a public
implementation of the paper (κ = 0.01 against boundary saturation; docs/REFERENCES.md §5).

The geometry (which owns the learnable curvature) is *shared* with the world model and is not
registered as a submodule here: one ``log_c`` parameter, one state-dict key.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class HJEPAProjection(nn.Module):
    """Light projection onto the geometry's space: trainable, or the paper's fixed exp₀.

    Args:
        feature_dim: D_enc, the frozen-encoder feature dimension.
        state_dim: S, the latent dimension (must equal D_enc when ``fixed``).
        geometry: a ``geometry/base.py:Geometry`` (held by reference, not registered).
        fixed: no trainable parameter: tangent = LayerNorm(f, no affine) · D_enc^(-1/2).
        raw: with ``fixed``, tangent = f (the paper's s = exp₀(f), no normalisation or clip).
        scale: with ``raw``, tangent = scale · f (a fixed κ > 0; 1 = the paper's exp₀(f)).
    """

    def __init__(
        self,
        feature_dim: int,
        state_dim: int,
        geometry: nn.Module,
        fixed=False,
        raw=False,
        scale: float = 1.0,
    ):
        super().__init__()
        if fixed and state_dim != feature_dim:
            raise ValueError(
                f"a fixed projection keeps D_enc: state_dim {state_dim} != {feature_dim}"
            )
        if raw and not fixed:
            raise ValueError("a raw projection is a fixed one: pass fixed=True")
        if scale != 1.0 and not raw:
            raise ValueError("a tangent scale applies to the raw projection: pass raw=True")
        if not scale > 0:
            raise ValueError(f"scale must be > 0, got {scale}")
        self.fixed = bool(fixed)
        self.raw = bool(raw)
        self.scale = float(scale)  # a Python float: exact in any dtype the model is cast to
        self.norm = nn.LayerNorm(feature_dim, elementwise_affine=not fixed)
        object.__setattr__(self, "geometry", geometry)  # shared, deliberately unregistered
        if fixed:
            self.linear = None
            log_alpha = math.log(scale) if raw else -0.5 * math.log(feature_dim)
            self.register_buffer("log_alpha", torch.tensor(log_alpha))
            return
        self.linear = nn.Linear(feature_dim, state_dim)
        self.log_alpha = nn.Parameter(torch.tensor(-0.5 * math.log(state_dim)))
        nn.init.normal_(self.linear.weight, std=feature_dim**-0.5)
        nn.init.zeros_(self.linear.bias)

    def tangent(self, features: Tensor) -> Tensor:
        """(..., D_enc) -> (..., S): the clipped tangent vector at the origin (before expmap0);
        the feature itself when ``raw`` (times the fixed κ when scaled)."""
        if self.raw:
            return features * self.scale if self.scale != 1.0 else features
        v = self.norm(features)
        if self.linear is not None:
            v = self.linear(v)
        return self.geometry.clip_tangent(v * self.log_alpha.exp())

    def forward(self, features: Tensor) -> Tensor:
        """(..., D_enc) -> (..., S) points of the latent space (inside the ball; S + 1
        ambient coordinates on the hyperboloid)."""
        return self.geometry.expmap0(self.tangent(features))

    def forward_with_tangent(self, features: Tensor) -> tuple[Tensor, Tensor | None]:
        """-> (points as :meth:`forward`, their ``logmap0``): the clipped tangent vector
        itself, which is the logmap0 of its exp₀ in exact arithmetic where the geometry's
        expmap0 caps nothing below the clip (``Geometry.inverts_clipped``); None for the raw
        projection (unclipped: the cap may bind) and where it does not invert."""
        u = self.tangent(features)
        points = self.geometry.expmap0(u)
        exact = not self.raw and self.geometry.inverts_clipped(u.dtype)
        return points, (u if exact else None)

    @torch.no_grad()
    def clamp_(self) -> None:
        """Keep log α <= 0 (α <= 1); call after each optimiser step."""
        self.log_alpha.clamp_(max=0.0)
