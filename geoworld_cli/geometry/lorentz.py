"""The Lorentz (hyperboloid) model of hyperbolic space of curvature -c, optionally learnable c.

Points are x = (x_0, x_s) ∈ R^{d+1} on the upper sheet {⟨x, x⟩_L = -1/c, x_0 > 0}, with the
Minkowski product ⟨x, y⟩_L = -x_0·y_0 + ⟨x_s, y_s⟩; the origin is o = (1/sqrt(c), 0). A latent
of dimension d has d + 1 ambient coordinates. Formulas follow ``docs/REFERENCES.md`` §1b
(Nickel & Kiela 2018; Chami et al. 2019):

* the distance d(x, y) = (1/sqrt(c))·arccosh(-c⟨x, y⟩_L) is evaluated through the isometry to
  the Poincaré ball p = x_s/(1 + sqrt(c)·x_0), whose conformal factor is exact on the
  hyperboloid (1 - c|p|² = 2/(1 + sqrt(c)·x_0)): the asinh form
  (2/sqrt(c))·asinh(sqrt(c)·|p_x - p_y|·sqrt(a_x·a_y)/2), a = 1 + sqrt(c)·x_0. It equals the
  arccosh form, but needs no clamp of the arccosh argument, is exact for close pairs (the
  arccosh form has a float32 resolution floor of ~5e-4) and has value and gradient 0 at x == y;
* the time coordinate is never trusted: :meth:`Lorentz.project` recomputes
  x_0 = sqrt(1/c + |x_s|²) from the space coordinates, and caps the distance to the origin at
  ``R_MAX[dtype]``/sqrt(c) (40 in float32, 300 in float64) so that cosh and sinh stay finite
  and products x_0·y_0 do not overflow;
* origin coordinates use the ball's convention (``geometry/base.py``): the hyperboloid's
  tangent space at o is R^d through the differential of the isometry, which doubles lengths,
  so expmap0(v) = exp_o((0, 2v)) lies at distance 2|v| from o, expmap0/logmap0/clip_tangent
  read the ball's coordinates, and ``step`` maps onto the ball's x ⊕ expmap0(v);
* the curvature is held like the ball's: float64 log c, c = exp(log c), clamped in place
  after each optimiser step by :meth:`Lorentz.clamp_`.

Computation runs in float32 or float64 with autocast disabled (half-precision inputs are
upcast to float32; two inputs of different float dtypes are promoted to the wider one).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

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

#: Largest sqrt(c)·distance to the origin a point may have, per dtype (cosh/sinh stay finite,
#: and the product of two time coordinates stays below the dtype's maximum).
R_MAX = {torch.float32: 40.0, torch.float64: 300.0}


def minkowski(u: Tensor, v: Tensor) -> Tensor:
    """⟨u, v⟩_L = -u_0·v_0 + ⟨u_s, v_s⟩ over the last dim: (..., n), (..., n) -> (...)."""
    return (u[..., 1:] * v[..., 1:]).sum(-1) - u[..., 0] * v[..., 0]


class Lorentz(CurvedGeometry):
    """The hyperboloid of curvature -c in R^{d+1}.

    Args:
        c: initial curvature magnitude (c_min <= c <= c_max).
        learnable: make ``log_c`` an ``nn.Parameter`` (call :meth:`clamp_` after each step).
        c_min, c_max: the range :meth:`clamp_` keeps c in.
        clip_r: :meth:`clip_tangent` scales origin coordinates to sqrt(c)·|v| <= clip_r, the
            ball's clip (the point then lies within 2·clip_r/sqrt(c) of the origin).
    """

    name = "lorentz"
    distance = "hyperbolic"
    conformal = False

    def _time(self, xs: Tensor, c: Tensor) -> Tensor:
        """x_0 = sqrt(1/c + |x_s|²), shape (..., 1)."""
        return (1 / c + (xs * xs).sum(-1, keepdim=True)).sqrt()

    # ------------------------------------------------------------------ points
    def origin(self, d: int, dtype=torch.float32, device=None) -> Tensor:
        """o = (1/sqrt(c), 0, ..., 0), shape (d + 1,)."""
        o = torch.zeros(d + 1, dtype=dtype, device=device)
        o[0] = 1 / self._c(o).sqrt()
        return o

    def project(self, x: Tensor) -> Tensor:
        """Back onto the hyperboloid: cap sqrt(c)·d(o, x) at R_MAX, then x_0 from x_s.
        (..., d + 1) -> (..., d + 1)."""
        with _no_autocast():
            x = _upcast(x)
            c = self._c(x)
            sc = c.sqrt()
            xs = x[..., 1:]
            cap = math.sinh(R_MAX[x.dtype]) / sc
            n = _norm(xs)
            xs = torch.where(n > cap, xs / n * cap, xs)
            return torch.cat([self._time(xs, c), xs], dim=-1)

    def to_poincare(self, x: Tensor) -> Tensor:
        """The isometry onto the ball of the same c: p = x_s/(1 + sqrt(c)·x_0). (..., d+1) ->
        (..., d)."""
        with _no_autocast():
            x = _upcast(x)
            sc = self._c(x).sqrt()
            return x[..., 1:] / (1 + sc * x[..., :1])

    def from_poincare(self, p: Tensor) -> Tensor:
        """Inverse isometry: ((1 + c|p|²)/(sqrt(c)(1 - c|p|²)), 2p/(1 - c|p|²)). (..., d) ->
        (..., d + 1)."""
        with _no_autocast():
            p = _upcast(p)
            c = self._c(p)
            p2 = c * (p * p).sum(-1, keepdim=True)
            den = (1 - p2).clamp_min(_MIN_NORM)
            return self.project(torch.cat([(1 + p2) / (c.sqrt() * den), 2 * p / den], dim=-1))

    # ------------------------------------------------------ origin coordinates
    def inverts_clipped(self, dtype: torch.dtype) -> bool:
        """expmap0 caps 2·sqrt(c)|u| at R_MAX, beyond the clip when 2·clip_r < R_MAX."""
        return 2 * self.clip_r < R_MAX.get(dtype, R_MAX[torch.float32])

    def clip_tangent(self, v: Tensor) -> Tensor:
        """Scale origin coordinates so that sqrt(c)·|v| <= clip_r (no-op below it)."""
        with _no_autocast():
            v = _upcast(v)
            sc = self._c(v).sqrt()
            scale = (self.clip_r / (sc * v.norm(dim=-1, keepdim=True) + 1e-5)).clamp(max=1.0)
            return v * scale

    def expmap0(self, v: Tensor) -> Tensor:
        """exp_o((0, 2v)): x_s = sinh(2·sqrt(c)|v|)·v/(sqrt(c)|v|), x_0 = sqrt(1/c + |x_s|²).
        (..., d) -> (..., d + 1); d(o, expmap0(v)) = 2|v| (below R_MAX)."""
        with _no_autocast():
            v = _upcast(v)
            c = self._c(v)
            sc = c.sqrt()
            n = _norm(v)
            r = (2 * sc * n).clamp(max=R_MAX[v.dtype])
            xs = torch.sinh(r) / sc * (v / n)  # unit direction first: no inf/inf in backward
            return torch.cat([self._time(xs, c), xs], dim=-1)

    def logmap0(self, x: Tensor) -> Tensor:
        """Inverse of :meth:`expmap0`: asinh(sqrt(c)|x_s|)·x_s/(2·sqrt(c)|x_s|) (only x_s is
        read). (..., d + 1) -> (..., d)."""
        with _no_autocast():
            x = _upcast(x)
            sc = self._c(x).sqrt()
            xs = x[..., 1:]
            n = _norm(xs)
            return _asinh(sc * n) / (2 * sc) * (xs / n)

    def transp0(self, x: Tensor, v: Tensor) -> Tensor:
        """Parallel transport of origin coordinates v to x: u = (0, 2v) carried along the
        geodesic o → x, u + c⟨x, u⟩_L/(1 + sqrt(c)·x_0)·(o + x). (..., d+1), (..., d) ->
        (..., d + 1)."""
        with _no_autocast():
            x, v = _upcast_pair(x, v)
            sc = self._c(x).sqrt()
            u = 2 * v
            xu = (x[..., 1:] * u).sum(-1, keepdim=True)  # ⟨x, (0, u)⟩_L
            a = 1 + sc * x[..., :1]
            time = sc * xu  # c·xu/a·(1/sqrt(c) + x_0) = sqrt(c)·xu
            space = u + (sc * sc) * xu / a * x[..., 1:]
            return torch.cat([time, space], dim=-1)

    def step(self, x: Tensor, v: Tensor) -> Tensor:
        """expmap(x, P_{0→x}(v)), with v first shortened to 2·sqrt(c)|v| <= R_MAX (a longer
        step ends on the R_MAX sphere anyway; this keeps the transport from overflowing)."""
        with _no_autocast():
            x, v = _upcast_pair(x, v)
            sc = self._c(x).sqrt()
            v = v * (R_MAX[v.dtype] / (2 * sc * _norm(v))).clamp(max=1.0)
            return self.expmap(x, self.transp0(x, v))

    # --------------------------------------------------------- tangent vectors
    def inner(self, x: Tensor, u: Tensor, v: Tensor) -> Tensor:
        """⟨u, v⟩_L for tangent vectors at x (the metric does not depend on x): (...)."""
        with _no_autocast():
            u, v = _upcast_pair(u, v)
            return minkowski(u, v)

    def norm_tangent(self, x: Tensor, u: Tensor) -> Tensor:
        """|u|_x = sqrt(⟨u, u⟩_L) (clamped at 0 against rounding): (..., d + 1) -> (...)."""
        with _no_autocast():
            u = _upcast(u)
            return _safe_sqrt(minkowski(u, u).clamp_min(0))

    def proju(self, x: Tensor, u: Tensor) -> Tensor:
        """Projection onto the tangent space at x: u + c⟨x, u⟩_L·x."""
        with _no_autocast():
            x, u = _upcast_pair(x, u)
            return u + self._c(x) * minkowski(x, u).unsqueeze(-1) * x

    def expmap(self, x: Tensor, u: Tensor) -> Tensor:
        """exp_x(u) = cosh(r)·x + sinh(r)·u/(sqrt(c)|u|_L), r = sqrt(c)|u|_L (capped at R_MAX),
        written x + 2sinh²(r/2)·x + ... so that short steps do not cancel; projected."""
        with _no_autocast():
            x, u = _upcast_pair(x, u)
            sc = self._c(x).sqrt()
            n = self.norm_tangent(x, u).unsqueeze(-1).clamp_min(_MIN_NORM)
            r = (sc * n).clamp(max=R_MAX[x.dtype])
            y = x + 2 * torch.sinh(r / 2) ** 2 * x + torch.sinh(r) / sc * (u / n)
            return self.project(y)

    def logmap(self, x: Tensor, y: Tensor) -> Tensor:
        """log_x(y) = d(x, y)·w/|w|_L with w = proju(x, y - x) (the tangent part of the
        short chord, computed from the difference so close pairs do not cancel)."""
        with _no_autocast():
            x, y = _upcast_pair(x, y)
            w = self.proju(x, y - x)
            n = self.norm_tangent(x, w).unsqueeze(-1).clamp_min(_MIN_NORM)
            return self.dist(x, y).unsqueeze(-1) * w / n

    # --------------------------------------------------------------- distances
    def dist(self, x: Tensor, y: Tensor) -> Tensor:
        """Geodesic distance (1/sqrt(c))·arccosh(-c⟨x, y⟩_L), in its stable asinh form
        (module docstring): (..., d + 1), (..., d + 1) -> (...)."""
        with _no_autocast():
            x, y = _upcast_pair(x, y)
            sc = self._c(x).sqrt()
            ax = 1 + sc * x[..., 0]
            ay = 1 + sc * y[..., 0]
            diff = x[..., 1:] / ax.unsqueeze(-1) - y[..., 1:] / ay.unsqueeze(-1)
            num = _safe_sqrt((diff * diff).sum(-1))
            return 2 / sc * _asinh(sc * num * (ax * ay).sqrt() / 2)

    def cdist(self, x: Tensor, y: Tensor) -> Tensor:
        """Pairwise distances (..., a, d + 1), (..., b, d + 1) -> (..., a, b): the same form,
        the ball difference from ``base._euclidean_cdist`` (close pairs from their difference)."""
        with _no_autocast():
            x, y = _upcast_pair(x, y)
            sc = self._c(x).sqrt()
            ax = 1 + sc * x[..., 0]
            ay = 1 + sc * y[..., 0]
            px = x[..., 1:] / ax.unsqueeze(-1)
            py = y[..., 1:] / ay.unsqueeze(-1)
            num = _euclidean_cdist(px, py)
            den = (ax.unsqueeze(-1) * ay.unsqueeze(-2)).sqrt()
            return 2 / sc * _asinh(sc * num * den / 2)

    def dist0(self, x: Tensor) -> Tensor:
        """Distance to the origin, asinh(sqrt(c)|x_s|)/sqrt(c): (..., d + 1) -> (...)."""
        with _no_autocast():
            x = _upcast(x)
            sc = self._c(x).sqrt()
            return _asinh(sc * _safe_sqrt((x[..., 1:] ** 2).sum(-1))) / sc
