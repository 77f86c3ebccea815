"""The geometry protocol: the operations the model, training, planning and analysis use.

A geometry is an ``nn.Module`` (it may own a learnable curvature) over *points* x of shape
(..., n) and *tangent vectors*. Two kinds of tangent vectors appear:

* origin coordinates v (..., d): the latent coordinates the projection produces and the
  predictor reads and writes. ``expmap0`` maps them to points, ``logmap0`` back,
  ``clip_tangent`` bounds them, and ``step(x, v)`` is the world model's head update: carry v
  from the origin to x (parallel transport) and follow the geodesic,
  expmap(x, P_{0→x}(v)). For the hyperbolic models dist(origin, expmap0(v)) = 2|v|
  (the ball's λ_0 = 2), so the same weights give the same function on every model of
  hyperbolic space;
* tangent vectors u at a point x, in the space's own coordinates (n components, for the
  hyperboloid ambient vectors with ⟨x, u⟩_L = 0): ``expmap``, ``logmap``, ``inner``,
  ``norm_tangent`` and ``proju`` (used by the energy landscapes).

n = d for the Poincaré ball and Euclidean space, n = d + 1 for the Lorentz model (ambient
coordinates of the hyperboloid). Nothing outside ``geometry/`` depends on n.

Distances broadcast over the leading dims: ``dist`` (..., n), (..., n) -> (...); ``cdist``
(..., a, n), (..., b, n) -> (..., a, b). Which geometries exist, their names and labels is
``geometry/registry.py``.

Shared numerical helpers (upcasting, safe square root, autocast off) live here too: hyperbolic
maths runs in float32 or float64 only (``docs/REFERENCES.md`` §1).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn

from geoworld_cli.errors import ConfigError

_MIN_NORM = 1e-15


def _upcast(x: Tensor) -> Tensor:
    return x if x.dtype in (torch.float32, torch.float64) else x.float()


def _upcast_pair(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    x, y = _upcast(x), _upcast(y)
    if x.dtype != y.dtype:
        x, y = x.double(), y.double()
    return x, y


def _norm(x: Tensor) -> Tensor:
    return x.norm(dim=-1, keepdim=True).clamp_min(_MIN_NORM)


def _safe_sqrt(sq: Tensor) -> Tensor:
    """sqrt with value and gradient 0 at exactly 0 (sqrt'(0) is infinite, 0·inf = NaN)."""
    zero = sq == 0
    return torch.where(zero, torch.zeros_like(sq), torch.where(zero, 1.0, sq).sqrt())


class _Asinh(torch.autograd.Function):
    """asinh with the cheap forward of :func:`_asinh` and the derivative 1/sqrt(1 + z²)."""

    @staticmethod
    def forward(ctx, z: Tensor) -> Tensor:
        ctx.save_for_backward(z)
        a = z.abs()
        s = a * a  # inf past 1.8e19 in float32: that branch is not taken there
        out = torch.log1p(a + s / (1 + (1 + s).sqrt()))
        return torch.where(a > 1e18, torch.log(2 * a), out).copysign(z)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        (z,) = ctx.saved_tensors
        return grad * torch.rsqrt(1 + z * z)  # z² = inf past 1.8e19 in float32: 0, the limit


#: Tensors of at most this many elements go to ``torch.asinh`` (one op: below about 8,000
#: elements its per-element cost is less than the log1p form's dozen ops; measured on CPU).
_ASINH_TORCH_MAX = 4096


def _asinh(z: Tensor) -> Tensor:
    """asinh(z) as sign(z)·log1p(|z| + z²/(1 + sqrt(1 + z²))), derivative 1/sqrt(1 + z²): the
    float error of ``torch.asinh`` (≤ 1.2e-7 relative in float32 from 1e-30 to 1e37, tested)
    at a quarter of its CPU time (1.7 against 7.0 ms on 512 × 512 on one core, with the stages'
    allocator settings). |z| > 1e18 uses log(2|z|) (the next term, 1/(4z²), is below float64
    rounding), so the overflow of z² there is never used. Small tensors
    (:data:`_ASINH_TORCH_MAX`) use ``torch.asinh`` itself (same error, fewer ops)."""
    if z.numel() <= _ASINH_TORCH_MAX:
        return torch.asinh(z)
    return _Asinh.apply(z)


#: Problems of at most this many pair-coordinates (n·m·D over the batch) use ``torch.cdist``'s
#: direct mode: below about 5e5 it is cheaper than the matmul form's dozen ops (measured on
#: CPU, forward + backward, D = 64..1024).
_DIRECT_MAX = 2**19
#: Share of pairs recomputed exactly above which :func:`_euclidean_cdist` computes every
#: pair directly instead (a batch of near-duplicates: the matmul form would not save time).
_CLOSE_PAIRS_MAX = 0.25
#: A pair is "close" when |x - y|² < this × (|x|² + |y|²) after centring: below it the
#: matmul form |x|² + |y|² - 2⟨x, y⟩ loses more than a few bits to cancellation.
_CLOSE_RATIO = 0.1


def _euclidean_cdist(x: Tensor, y: Tensor) -> Tensor:
    """Pairwise Euclidean distances (..., n, D), (..., m, D) -> (..., n, m), as accurate as
    ``torch.cdist``'s direct mode (the difference of every pair) at the cost of one matmul.

    Both sets are centred on their common mean (distances are translation invariant), the
    squared distances come from |x|² + |y|² - 2⟨x, y⟩, and every pair where that form
    cancels (|x - y|² < 0.1 (|x|² + |y|²)) is recomputed from its difference, so close pairs
    (positives, near-duplicates) are exact; when more than a quarter of the pairs are close
    the direct mode is used for all. Value and gradient are 0 at x == y (``_safe_sqrt``).
    On CPU the direct mode is 4-5× slower (forward and backward) for the InfoNCE batches; it
    is faster for small problems (n·m·D ≤ :data:`_DIRECT_MAX`), which use it.
    Runs in float32 or float64 with autocast off, as the geometry's other distances.
    """
    with _no_autocast():
        return _cdist_mm(*_upcast_pair(x, y))


def _cdist_mm(x: Tensor, y: Tensor) -> Tensor:
    n, m = x.shape[-2], y.shape[-2]
    batch = torch.broadcast_shapes(x.shape[:-2], y.shape[:-2])
    x, y = x.expand(*batch, *x.shape[-2:]), y.expand(*batch, *y.shape[-2:])  # views
    if n * m * x.shape[-1] * math.prod(batch) <= _DIRECT_MAX:  # small or empty
        return torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist")
    mu = (x.sum(-2, keepdim=True) + y.sum(-2, keepdim=True)) / (n + m)
    xc, yc = x - mu, y - mu
    xx = (xc * xc).sum(-1).unsqueeze(-1)  # (..., n, 1)
    yy = (yc * yc).sum(-1).unsqueeze(-2)  # (..., 1, m)
    scale = xx + yy
    sq = (scale - 2 * (xc @ yc.transpose(-1, -2))).clamp_min(0)
    close = sq.detach() < _CLOSE_RATIO * scale.detach()
    count = int(close.sum())
    if count > _CLOSE_PAIRS_MAX * close.numel():
        return torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist")
    if count:
        idx = close.nonzero(as_tuple=True)  # (batch..., i, j)
        lead, i, j = idx[:-2], idx[-2], idx[-1]
        diff = x[(*lead, i)] - y[(*lead, j)]  # not the centred copies: their rounding differs
        sq = sq.index_put(idx, (diff * diff).sum(-1))
    return _safe_sqrt(sq)


@contextmanager
def _no_autocast() -> Iterator[None]:
    """Disable CPU and CUDA autocast: hyperbolic maths never runs in half precision."""
    with torch.autocast(device_type="cpu", enabled=False):
        if torch.cuda.is_available():
            with torch.autocast(device_type="cuda", enabled=False):
                yield
        else:
            yield


class Geometry(nn.Module, ABC):
    """Abstract geometry (see the module docstring for shapes and conventions).

    Class attributes: ``name`` (the model's short name: poincare, lorentz, euclidean; the
    registry key that checkpoints store is ``geometry/registry.py``'s), ``distance`` (what
    ``dist`` is, for reports: "hyperbolic", "l1", "l2"), ``conformal`` (the metric at every
    point is a multiple of the Euclidean one, so orthogonality is Euclidean), and the instance
    attribute ``learnable`` (the curvature is trained).
    """

    name: str = ""
    distance: str = ""
    conformal: bool = True
    learnable: bool = False

    # ------------------------------------------------------------- construction
    @classmethod
    @abstractmethod
    def from_config(cls, config: Any) -> Geometry:
        """The geometry of a ``models/config.py:ModelConfig``."""

    @classmethod
    def make(cls, c: float = 1.0, learnable: bool = True, **kwargs: Any) -> Geometry:
        """``make_geometry``'s keyword form (curvature, learnable and the class's keywords)."""
        return cls(c=c, learnable=learnable, **kwargs)

    # ---------------------------------------------------------------- curvature
    @property
    @abstractmethod
    def c(self) -> Tensor:
        """Curvature magnitude (0-d tensor; 0 for flat space)."""

    @abstractmethod
    def clamp_(self) -> None:
        """Keep the curvature in range, in place; call after every optimiser step."""

    # ----------------------------------------------------- origin coordinates
    @abstractmethod
    def clip_tangent(self, v: Tensor) -> Tensor:
        """Bound origin coordinates (..., d) -> (..., d) (identity in flat space)."""

    @abstractmethod
    def expmap0(self, v: Tensor) -> Tensor:
        """Origin coordinates (..., d) -> points (..., n)."""

    @abstractmethod
    def logmap0(self, x: Tensor) -> Tensor:
        """Points (..., n) -> origin coordinates (..., d); inverse of :meth:`expmap0`."""

    def inverts_clipped(self, dtype: torch.dtype) -> bool:
        """True when ``logmap0(expmap0(u)) = u`` in exact arithmetic for every output u of
        :meth:`clip_tangent` in ``dtype`` (``expmap0`` caps nothing below the clip), so a caller
        holding u may use it for the logmap0 of the point. False unless a geometry says so."""
        return False

    @abstractmethod
    def transp0(self, x: Tensor, v: Tensor) -> Tensor:
        """Parallel transport of origin coordinates v (..., d) to a tangent vector at x
        (..., n)."""

    def step(self, x: Tensor, v: Tensor) -> Tensor:
        """The head update: points (..., n), origin coordinates (..., d) -> points (..., n),
        expmap(x, P_{0→x}(v)), a geodesic step of the length of v at the origin."""
        return self.expmap(x, self.transp0(x, v))

    # -------------------------------------------------------- tangent vectors
    @abstractmethod
    def project(self, x: Tensor) -> Tensor:
        """Pull (..., n) points back onto the manifold (within its float margin)."""

    @abstractmethod
    def expmap(self, x: Tensor, u: Tensor) -> Tensor:
        """Exponential map at x of a tangent vector u at x: (..., n), (..., n) -> (..., n)."""

    @abstractmethod
    def logmap(self, x: Tensor, y: Tensor) -> Tensor:
        """Logarithmic map at x: the tangent vector at x pointing to y, of length d(x, y)."""

    @abstractmethod
    def inner(self, x: Tensor, u: Tensor, v: Tensor) -> Tensor:
        """Riemannian inner product of tangent vectors u, v at x: (..., n) -> (...)."""

    @abstractmethod
    def norm_tangent(self, x: Tensor, u: Tensor) -> Tensor:
        """Riemannian length of a tangent vector u at x: (..., n) -> (...)."""

    def proju(self, x: Tensor, u: Tensor) -> Tensor:
        """Project an ambient vector onto the tangent space at x (identity when the tangent
        space is the whole coordinate space)."""
        return u

    def orthogonal(self, x: Tensor, w: Tensor, u: Tensor) -> Tensor:
        """w minus its component along u in the metric at x (tangent vectors (n,)). Conformal
        metrics: the Euclidean projection; otherwise through :meth:`inner`."""
        if self.conformal:
            return w - (w @ u) / (u @ u) * u
        return w - self.inner(x, w, u) / self.inner(x, u, u) * u

    # -------------------------------------------------------------- distances
    @abstractmethod
    def dist(self, x: Tensor, y: Tensor) -> Tensor:
        """Geodesic distance (the planning energy): (..., n), (..., n) -> (...)."""

    @abstractmethod
    def cdist(self, x: Tensor, y: Tensor) -> Tensor:
        """Pairwise distances (..., a, n), (..., b, n) -> (..., a, b)."""

    @abstractmethod
    def dist0(self, x: Tensor) -> Tensor:
        """Distance to the origin: (..., n) -> (...)."""


class CurvedGeometry(Geometry):
    """A geometry of curvature -c with c learnable in log space: what the Poincaré ball and the
    Lorentz model share (the check of the range, ``log_c`` held in float64, :meth:`clamp_`).

    Args:
        c: initial curvature magnitude (c_min <= c <= c_max).
        learnable: make ``log_c`` an ``nn.Parameter`` (exclude it from weight decay, and call
            :meth:`clamp_` after every optimiser step).
        c_min, c_max: the range :meth:`clamp_` keeps c in.
        clip_r: :meth:`clip_tangent`'s bound on sqrt(c)·|v|.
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
        if not (0 < c_min <= c <= c_max) or not math.isfinite(c_max):
            raise ConfigError(
                f"curvature: need 0 < c_min <= c <= c_max (finite), "
                f"got c={c}, c_min={c_min}, c_max={c_max}"
            )
        if not clip_r > 0:
            raise ConfigError(f"clip_r: expected a positive number, got {clip_r}")
        # float64 storage: a float32 log c would make float64 maps only float32-accurate
        # (c = 0.1 held as float32 log c is off by ~1e-8 relative); float32 callers get c
        # rounded once to float32, so training arithmetic is unchanged.
        log_c = torch.tensor(math.log(c), dtype=torch.float64)
        if learnable:
            self.log_c = nn.Parameter(log_c)
        else:
            self.register_buffer("log_c", log_c)
        self.learnable = learnable
        self.c_min, self.c_max, self.clip_r = float(c_min), float(c_max), float(clip_r)

    @classmethod
    def from_config(cls, config: Any) -> CurvedGeometry:
        """The geometry of a ``ModelConfig``: curvature, learn_curvature, c_min/c_max, clip_r."""
        return cls(
            c=config.curvature,
            learnable=config.learn_curvature,
            c_min=config.c_min,
            c_max=config.c_max,
            clip_r=config.clip_r,
        )

    def extra_repr(self) -> str:
        c = self.c.item()
        return f"c={c:.4g}, learnable={self.learnable}, range=[{self.c_min}, {self.c_max}]"

    @property
    def c(self) -> Tensor:
        """Curvature magnitude c = exp(log_c) (0-d tensor, carries the gradient)."""
        return self.log_c.exp()

    @torch.no_grad()
    def clamp_(self) -> None:
        """Keep c in [c_min, c_max] by clamping ``log_c`` in place; call after each step."""
        self.log_c.clamp_(math.log(self.c_min), math.log(self.c_max))

    def _c(self, like: Tensor) -> Tensor:
        """c in the working dtype of ``like``: exp of the float64 log c, then cast."""
        return self.log_c.to(device=like.device).exp().to(like.dtype)
