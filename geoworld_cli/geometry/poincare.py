"""The Poincaré ball of curvature -c (c > 0), optionally with learnable c.

Formulas and constants follow ``docs/REFERENCES.md`` §1: the asinh form of the distance
(accurate for close pairs and near the boundary), tangent-space clipping before ``expmap0``,
projection to maxnorm = (1 - eps)/sqrt(c) with eps = 4e-3 (float32) / 1e-5 (float64), and a
log-space curvature (held in float64, so float64 maps match a float64 reference to ~1e-15
whatever c is, while float32 maps see c rounded once) that :meth:`PoincareBall.clamp_` keeps
in [c_min, c_max] *in place* after each optimiser step (a clamp inside forward would zero
its gradient).

All maps work over the last dimension and broadcast over the leading ones. Computation runs
in float32 or float64 with autocast disabled: half-precision inputs are upcast to float32, and
two inputs of different float dtypes are promoted to the wider one.

``expmap0`` is the pure map; the projection head calls :meth:`PoincareBall.clip_tangent` first
so that raw encoder features (|f| ~ 30) do not all land on the float32 boundary sphere.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from geoworld_cli.geometry import ball_autograd as _fused
from geoworld_cli.geometry.base import (
    _MIN_NORM,
    CurvedGeometry,
    _asinh,
    _euclidean_cdist,
    _no_autocast,
    _norm,
    _safe_sqrt,
    _upcast,
    _upcast_pair,
)

_BALL_EPS = {torch.float32: 4e-3, torch.float64: 1e-5}


class PoincareBall(CurvedGeometry):
    """Poincaré ball with curvature -c.

    Args:
        c: initial curvature magnitude (c_min <= c <= c_max).
        learnable: make ``log_c`` an ``nn.Parameter`` (exclude it from weight decay, and call
            :meth:`clamp_` after every optimiser step).
        c_min, c_max: the range :meth:`clamp_` keeps c in.
        clip_r: :meth:`clip_tangent` scales tangent vectors to sqrt(c)·|v| <= clip_r
            (tanh(3) = 0.995, inside the float32 margin).
    """

    name = "poincare"
    distance = "hyperbolic"
    conformal = True

    # ------------------------------------------------------------------ maps
    def project(self, x: Tensor) -> Tensor:
        """Pull points back inside the ball: |x| <= (1 - eps)/sqrt(c). (..., D) -> (..., D)."""
        with _no_autocast():
            x = _upcast(x)
            maxnorm = (1 - _BALL_EPS[x.dtype]) / self._c(x).sqrt()
            norm = _norm(x)
            # one pass over the D coordinates: the per-row factor first (1 inside the ball)
            return x * torch.where(norm > maxnorm, maxnorm / norm, 1.0)

    def inverts_clipped(self, dtype: torch.dtype) -> bool:
        """expmap0 caps at tanh(sqrt(c)|u|) = 1 - eps, beyond the clip when clip_r <
        artanh(1 - eps) (3.106 in float32, 6.10 in float64; the default clip_r is 3)."""
        return self.clip_r < math.atanh(1 - _BALL_EPS.get(dtype, _BALL_EPS[torch.float32]))

    def clip_tangent(self, v: Tensor) -> Tensor:
        """Scale tangent vectors so that sqrt(c)·|v| <= clip_r (no-op below it)."""
        with _no_autocast():
            v = _upcast(v)
            return _fused.clip_tangent(v, self._c(v), self.clip_r)

    def expmap0(self, v: Tensor) -> Tensor:
        """Exponential map at the origin: tanh(sqrt(c)|v|)·v/(sqrt(c)|v|). (..., D) -> (..., D).

        With this (Ganea / geoopt) convention dist(0, expmap0(v)) = 2|v|. The result is capped
        at the ball's radius (1 - eps)/sqrt(c) from its known norm tanh(sqrt(c)|v|)/sqrt(c)
        (``project`` folded in, without a second norm).
        """
        with _no_autocast():
            v = _upcast(v)
            return _fused.expmap0(v, self._c(v), _BALL_EPS[v.dtype], _MIN_NORM)

    def logmap0(self, y: Tensor) -> Tensor:
        """Logarithmic map at the origin (inverse of :meth:`expmap0`). (..., D) -> (..., D)."""
        with _no_autocast():
            y = _upcast(y)
            return _fused.logmap0(y, self._c(y), _BALL_EPS[y.dtype], _MIN_NORM)

    def mobius_add(self, x: Tensor, y: Tensor) -> Tensor:
        """Möbius addition x ⊕ y over the last dim (broadcasting), projected into the ball."""
        with _no_autocast():
            x, y = _upcast_pair(x, y)
            return _fused.mobius_add(x, y, self._c(x), _BALL_EPS[x.dtype], _MIN_NORM)

    def lambda_x(self, x: Tensor) -> Tensor:
        """Conformal factor λ_x = 2/(1 - c|x|²), shape (..., 1)."""
        with _no_autocast():
            x = _upcast(x)
            c = self._c(x)
            return 2 / (1 - c * (x * x).sum(-1, keepdim=True)).clamp_min(_MIN_NORM)

    def norm_tangent(self, x: Tensor, u: Tensor) -> Tensor:
        """Riemannian length |u|_x = λ_x·|u| of a tangent vector u at x: (..., D) -> (...)."""
        with _no_autocast():
            x, u = _upcast_pair(x, u)
            return self.lambda_x(x).squeeze(-1) * u.norm(dim=-1)

    def expmap(self, x: Tensor, u: Tensor) -> Tensor:
        """Exponential map at x: x ⊕ tanh(sqrt(c)·λ_x|u|/2)·u/(sqrt(c)|u|)."""
        with _no_autocast():
            x, u = _upcast_pair(x, u)
            sc = self._c(x).sqrt()
            n = _norm(u)
            second = torch.tanh(sc * self.lambda_x(x) * n / 2) * u / (sc * n)
            return self.mobius_add(x, second)

    def logmap(self, x: Tensor, y: Tensor) -> Tensor:
        """Logarithmic map at x: (d(x, y)/λ_x)·w/|w| with w = (-x) ⊕ y (stable magnitude)."""
        with _no_autocast():
            x, y = _upcast_pair(x, y)
            w = self.mobius_add(-x, y)
            d = self.dist(x, y).unsqueeze(-1)
            return d / self.lambda_x(x) * w / _norm(w)

    def transp0(self, x: Tensor, v: Tensor) -> Tensor:
        """Parallel transport from the origin: P_{0→x}(v) = (λ_0/λ_x)·v = (1 - c|x|²)·v."""
        with _no_autocast():
            x, v = _upcast_pair(x, v)
            return 2 / self.lambda_x(x) * v

    def step(self, x: Tensor, v: Tensor) -> Tensor:
        """Head update x ⊕ expmap0(v) (= expmap(x, P_{0→x}(v)), geodesic length 2|v|)."""
        return self.mobius_add(x, self.expmap0(v))

    def inner(self, x: Tensor, u: Tensor, v: Tensor) -> Tensor:
        """⟨u, v⟩_x = λ_x²·⟨u, v⟩: (..., D) -> (...)."""
        with _no_autocast():
            x, u = _upcast_pair(x, u)
            return self.lambda_x(x).squeeze(-1) ** 2 * (u * v).sum(-1)

    # ------------------------------------------------------------- distances
    def dist(self, x: Tensor, y: Tensor) -> Tensor:
        """Geodesic distance over the last dim (broadcasting): (..., D), (..., D) -> (...).

        (2/sqrt(c))·asinh(sqrt(c)|x - y| / sqrt((1 - c|x|²)(1 - c|y|²))): value and gradient are
        0 and finite at x == y.
        """
        with _no_autocast():
            x, y = _upcast_pair(x, y)
            return _fused.dist(x, y, self._c(x), _MIN_NORM)

    def cdist(self, x: Tensor, y: Tensor) -> Tensor:
        """Pairwise distances (..., n, D), (..., m, D) -> (..., n, m), never materialising n·m·D.

        The Euclidean numerator comes from ``base._euclidean_cdist`` (one matmul, close pairs
        recomputed from their difference: as accurate as the direct mode of ``torch.cdist``);
        the denominator is an outer product of conformal terms.
        """
        with _no_autocast():
            x, y = _upcast_pair(x, y)
            c = self._c(x)
            sc = c.sqrt()
            num = _euclidean_cdist(x, y)
            cx = (1 - c * (x * x).sum(-1)).clamp_min(_MIN_NORM)
            cy = (1 - c * (y * y).sum(-1)).clamp_min(_MIN_NORM)
            den = (cx.unsqueeze(-1) * cy.unsqueeze(-2)).sqrt()
            return 2 / sc * _asinh(sc * num / den)

    def dist0(self, x: Tensor) -> Tensor:
        """Distance to the origin, (2/sqrt(c))·artanh(sqrt(c)|x|): (..., D) -> (...)."""
        with _no_autocast():
            x = _upcast(x)
            sc = self._c(x).sqrt()
            z = (sc * _safe_sqrt((x * x).sum(-1))).clamp(max=1 - _BALL_EPS[x.dtype])
            return 2 / sc * torch.atanh(z)

    def dist_tangent(self, u: Tensor, v: Tensor) -> Tensor:
        """d(expmap0 u, expmap0 v) computed from the tangent vectors, never touching the boundary.

        (2/sqrt(c))·asinh(|sinh a·cosh b·û - cosh a·sinh b·v̂|) with a = sqrt(c)|u|,
        b = sqrt(c)|v| (notes §3.3). Valid for a + b <~ 80 in float32 (cosh overflow); unlike
        :meth:`dist` on projected points it stays exact past the float32 radius limit.
        (..., D), (..., D) -> (...).
        """
        with _no_autocast():
            u, v = _upcast_pair(u, v)
            sc = self._c(u).sqrt()
            nu, nv = _norm(u), _norm(v)
            a, b = sc * nu, sc * nv
            w = torch.sinh(a) * torch.cosh(b) * (u / nu) - torch.cosh(a) * torch.sinh(b) * (v / nv)
            return 2 / sc * _asinh(_safe_sqrt((w * w).sum(-1)))
