"""The Poincaré ball of curvature -c (c > 0), optionally with learnable c.

Formulas and constants follow ``shared/notes/hyperbolic.md`` §5: the asinh form of the distance
(accurate for close pairs and near the boundary), tangent-space clipping before ``expmap0``,
projection to maxnorm = (1 - eps)/sqrt(c) with eps = 4e-3 (float32) / 1e-5 (float64), and a
log-space curvature that :meth:`PoincareBall.clamp_` keeps in [c_min, c_max] *in place* after
each optimiser step (a clamp inside forward would zero its gradient).

All maps work over the last dimension and broadcast over the leading ones. Computation runs
in float32 or float64 with autocast disabled: half-precision inputs are upcast to float32.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

_MIN_NORM = 1e-15
_BALL_EPS = {torch.float32: 4e-3, torch.float64: 1e-5}


def _upcast(x: Tensor) -> Tensor:
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _norm(x: Tensor) -> Tensor:
    return x.norm(dim=-1, keepdim=True).clamp_min(_MIN_NORM)


def _no_autocast():
    device = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.autocast(device_type=device, enabled=False)


class PoincareBall(nn.Module):
    """Poincaré ball with curvature -c.

    Args:
        c: initial curvature magnitude (> 0).
        learnable: make ``log_c`` an ``nn.Parameter`` (exclude it from weight decay).
        c_min, c_max: the range :meth:`clamp_` keeps c in.
        clip_r: tangent vectors are clipped to sqrt(c)·|v| <= clip_r before ``expmap0``
            (tanh(3) = 0.995, inside the float32 margin).
    """

    def __init__(
        self,
        c: float = 1.0,
        learnable: bool = False,
        c_min: float = 0.1,
        c_max: float = 10.0,
        clip_r: float = 3.0,
    ):
        super().__init__()
        if not (c > 0 and 0 < c_min <= c <= c_max):
            raise ValueError(f"need 0 < c_min <= c <= c_max, got c={c}, [{c_min}, {c_max}]")
        log_c = torch.tensor(math.log(c), dtype=torch.float32)
        if learnable:
            self.log_c = nn.Parameter(log_c)
        else:
            self.register_buffer("log_c", log_c)
        self.learnable = learnable
        self.c_min, self.c_max, self.clip_r = c_min, c_max, clip_r
        self.name = "poincare"

    def extra_repr(self) -> str:
        return f"c={self.c.item():.4g}, learnable={self.learnable}, range=[{self.c_min}, {self.c_max}]"

    @property
    def c(self) -> Tensor:
        """Curvature magnitude c = exp(log_c) (0-d tensor, carries the gradient)."""
        return self.log_c.exp()

    @torch.no_grad()
    def clamp_(self) -> None:
        """Keep c in [c_min, c_max]; call after every optimiser step."""
        self.log_c.clamp_(math.log(self.c_min), math.log(self.c_max))

    def _sqrt_c(self, like: Tensor) -> Tensor:
        return self.c.to(like.dtype).sqrt()

    # ------------------------------------------------------------------ maps
    def project(self, x: Tensor) -> Tensor:
        """Pull points back inside the ball: |x| <= (1 - eps)/sqrt(c)."""
        with _no_autocast():
            x = _upcast(x)
            maxnorm = (1 - _BALL_EPS[x.dtype]) / self._sqrt_c(x)
            norm = _norm(x)
            return torch.where(norm > maxnorm, x / norm * maxnorm, x)

    def clip_tangent(self, v: Tensor) -> Tensor:
        """Scale tangent vectors so that sqrt(c)·|v| <= clip_r (no-op below it)."""
        with _no_autocast():
            v = _upcast(v)
            sc = self._sqrt_c(v)
            scale = (self.clip_r / (sc * v.norm(dim=-1, keepdim=True) + 1e-5)).clamp(max=1.0)
            return v * scale

    def expmap0(self, v: Tensor) -> Tensor:
        """Exponential map at the origin: tanh(sqrt(c)|v|)·v/(sqrt(c)|v|). (..., D) -> (..., D)."""
        with _no_autocast():
            v = _upcast(v)
            sc = self._sqrt_c(v)
            n = _norm(v)
            return self.project(torch.tanh(sc * n) * v / (sc * n))

    def logmap0(self, y: Tensor) -> Tensor:
        """Logarithmic map at the origin (inverse of :meth:`expmap0`)."""
        with _no_autocast():
            y = _upcast(y)
            sc = self._sqrt_c(y)
            n = _norm(y)
            z = (sc * n).clamp(max=1 - _BALL_EPS[y.dtype])
            return torch.atanh(z) * y / (sc * n)

    def mobius_add(self, x: Tensor, y: Tensor) -> Tensor:
        """Möbius addition x ⊕ y (broadcasting)."""
        with _no_autocast():
            x, y = _upcast(x), _upcast(y)
            c = self.c.to(x.dtype)
            xy = (x * y).sum(-1, keepdim=True)
            x2 = (x * x).sum(-1, keepdim=True)
            y2 = (y * y).sum(-1, keepdim=True)
            num = (1 + 2 * c * xy + c * y2) * x + (1 - c * x2) * y
            den = (1 + 2 * c * xy + c * c * x2 * y2).clamp_min(_MIN_NORM)
            return self.project(num / den)

    def lambda_x(self, x: Tensor) -> Tensor:
        """Conformal factor 2/(1 - c|x|²), shape (..., 1)."""
        c = self.c.to(x.dtype)
        return 2 / (1 - c * (x * x).sum(-1, keepdim=True)).clamp_min(_MIN_NORM)

    def expmap(self, x: Tensor, u: Tensor) -> Tensor:
        """Exponential map at x: x ⊕ tanh(sqrt(c)·λ_x|u|/2)·u/(sqrt(c)|u|)."""
        with _no_autocast():
            x, u = _upcast(x), _upcast(u)
            sc = self._sqrt_c(x)
            n = _norm(u)
            second = torch.tanh(sc * self.lambda_x(x) * n / 2) * u / (sc * n)
            return self.mobius_add(x, second)

    def logmap(self, x: Tensor, y: Tensor) -> Tensor:
        """Logarithmic map at x: (d(x, y)/λ_x)·w/|w| with w = (-x) ⊕ y (stable magnitude)."""
        with _no_autocast():
            x, y = _upcast(x), _upcast(y)
            w = self.mobius_add(-x, y)
            d = self.dist(x, y).unsqueeze(-1)
            return d / self.lambda_x(x) * w / _norm(w)

    # ------------------------------------------------------------- distances
    def dist(self, x: Tensor, y: Tensor) -> Tensor:
        """Geodesic distance over the last dim (broadcasting): (..., D), (..., D) -> (...).

        (2/sqrt(c))·asinh(sqrt(c)|x - y| / sqrt((1 - c|x|²)(1 - c|y|²))): value and gradient are
        0 and finite at x == y (the gradient of |x - y| is taken as 0 there).
        """
        with _no_autocast():
            x, y = _upcast(x), _upcast(y)
            c = self.c.to(x.dtype)
            sc = c.sqrt()
            diff = x - y
            sq = (diff * diff).sum(-1)
            # sqrt'(0) is infinite; route exact zeros through a safe branch so grads stay finite.
            zero = sq == 0
            num = torch.where(zero, torch.zeros_like(sq), torch.where(zero, 1.0, sq).sqrt())
            cx = (1 - c * (x * x).sum(-1)).clamp_min(_MIN_NORM)
            cy = (1 - c * (y * y).sum(-1)).clamp_min(_MIN_NORM)
            return 2 / sc * torch.asinh(sc * num / (cx * cy).sqrt())

    def cdist(self, x: Tensor, y: Tensor) -> Tensor:
        """Pairwise distances (..., n, D), (..., m, D) -> (..., n, m), never materialising n·m·D."""
        with _no_autocast():
            x, y = _upcast(x), _upcast(y)
            c = self.c.to(x.dtype)
            sc = c.sqrt()
            num = torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist")
            cx = (1 - c * (x * x).sum(-1)).clamp_min(_MIN_NORM)
            cy = (1 - c * (y * y).sum(-1)).clamp_min(_MIN_NORM)
            den = (cx.unsqueeze(-1) * cy.unsqueeze(-2)).sqrt()
            return 2 / sc * torch.asinh(sc * num / den)

    def dist0(self, x: Tensor) -> Tensor:
        """Distance to the origin: (2/sqrt(c))·artanh(sqrt(c)|x|)."""
        with _no_autocast():
            x = _upcast(x)
            sc = self._sqrt_c(x)
            z = (sc * x.norm(dim=-1)).clamp(max=1 - _BALL_EPS[x.dtype])
            return 2 / sc * torch.atanh(z)
