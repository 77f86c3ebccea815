"""The Poincaré ball's hot maps as autograd Functions with hand-written backward passes.

``PoincareBall.expmap0``, ``logmap0``, ``clip_tangent``, ``mobius_add`` and ``dist`` run over
(B, L, D) tensors in every training step. Their forward passes are a few element-wise ops
each, but autograd differentiates them op by op: every ``norm``, product and ``where``
becomes one to three passes over the D coordinates in the backward, most of them
memory-bound (a step's (64, 8, 1024) tensors do not fit the L2 cache). Here each map's
backward is written out from its per-row factors, so it touches the coordinates two to four
times, as few as its result needs.

The forward passes are the ones in ``poincare.py`` (the same ops in the same order: the same
values bit for bit); the gradients are the same functions (tested in float64 against
autograd through the plain forms, ``tests/test_ball_autograd.py``), differing by float
rounding. Conventions: every input is float32 or float64 with autocast off (the callers
upcast), ``c`` is the curvature as a 0-d tensor of the working dtype, and per-row factors
have shape (..., 1). Where ``torch.minimum`` / ``clamp`` / ``where`` pick a branch, the
gradient is the picked branch's (at an exact tie autograd would split it; here it goes to
one side).
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from geoworld_cli.geometry.base import _asinh, _safe_sqrt

#: Below this √c·|v| (per dtype) the derivatives of tanh(z)/z and artanh(z)/z come from their
#: series (four terms: truncation below 1e-8 relative at 0.1, 1e-16 at 0.01): the closed forms
#: cancel there (two terms of size 1/z whose difference is of size z).
_SERIES_Z = {torch.float32: 0.1, torch.float64: 0.01}


def _dot(x: Tensor, y: Tensor) -> Tensor:
    """⟨x, y⟩ over the last dim with broadcasting, (..., D), (..., D) -> (..., 1)."""
    return (x * y).sum(-1, keepdim=True)


def _reduce(grad: Tensor, like: Tensor) -> Tensor:
    """Sum a broadcast gradient back to the shape of ``like``."""
    return grad if grad.shape == like.shape else grad.sum_to_size(like.shape)


def _tanh_ratio_grad(z: Tensor, t: Tensor) -> Tensor:
    """d/dz (tanh z / z) given t = tanh z, z > 0: ((1 - t²)z - t)/z², or its series
    -2z/3 + 8z³/15 - 34z⁵/105 + 496z⁷/2835 below :data:`_SERIES_Z`."""
    small = z < _SERIES_Z[z.dtype]
    z2 = z * z
    series = z * (-2 / 3 + z2 * (8 / 15 + z2 * (-34 / 105 + z2 * (496 / 2835))))
    closed = ((1 - t * t) * z - t) / torch.where(small, 1.0, z2)
    return torch.where(small, series, closed)


def _atanh_ratio_grad(z: Tensor, a: Tensor) -> Tensor:
    """d/dz (artanh z / z) given a = artanh z, 0 < z < 1: (z/(1 - z²) - a)/z², or its series
    2z/3 + 4z³/5 + 6z⁵/7 + 8z⁷/9 below :data:`_SERIES_Z`."""
    small = z < _SERIES_Z[z.dtype]
    z2 = z * z
    series = z * (2 / 3 + z2 * (4 / 5 + z2 * (6 / 7 + z2 * (8 / 9))))
    closed = (z / (1 - z2) - a) / torch.where(small, 1.0, z2)
    return torch.where(small, series, closed)


# ------------------------------------------------------------------ forward passes
# Each returns (result, the tensors its backward reads). Without gradient the maps call these
# directly; with it, through the Functions below: the same ops either way.


def _expmap0_parts(v: Tensor, c: Tensor, eps: float, min_norm: float):
    sc = c.sqrt()
    raw = v.norm(dim=-1, keepdim=True)
    n = raw.clamp_min(min_norm)
    scn = sc * n
    maxnorm = (1 - eps) / sc
    t = torch.tanh(scn)
    ratio, cap = t / scn, maxnorm / n
    f = torch.minimum(ratio, cap)
    return v * f, (v, c, sc, raw, n, scn, t, f, ratio, cap)


def _logmap0_parts(y: Tensor, c: Tensor, eps: float, min_norm: float):
    sc = c.sqrt()
    raw = y.norm(dim=-1, keepdim=True)
    n = raw.clamp_min(min_norm)
    scn = sc * n
    z = scn.clamp(max=1 - eps)
    a = torch.atanh(z)
    f = a / scn
    return y * f, (y, c, sc, raw, n, scn, z, a, f)


def _clip_scale(v: Tensor, c: Tensor, clip_r: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """-> (√c, |v|, √c|v| + 1e-5, scale = min(1, clip_r/(√c|v| + 1e-5))), per row (..., 1)."""
    sc = c.sqrt()
    n = v.norm(dim=-1, keepdim=True)
    den = sc * n + 1e-5
    return sc, n, den, (clip_r / den).clamp(max=1.0)


def _mobius_add_parts(x: Tensor, y: Tensor, c: Tensor, eps: float, min_norm: float):
    xy, x2, y2 = _dot(x, y), _dot(x, x), _dot(y, y)
    den_raw = 1 + 2 * c * xy + c * c * x2 * y2
    den = den_raw.clamp_min(min_norm)
    # ((1 + 2c<x,y> + c|y|²)·x + (1 - c|x|²)·y) / den, the per-row factors divided first
    a = (1 + 2 * c * xy + c * y2) / den
    b = (1 - c * x2) / den
    u = torch.addcmul(x * a, y, b)
    # projection into the ball: |u| <= maxnorm = (1 - eps)/sqrt(c)
    maxnorm = (1 - eps) / c.sqrt()
    un = u.norm(dim=-1, keepdim=True).clamp_min(min_norm)
    outside = un > maxnorm
    p = torch.where(outside, maxnorm / un, 1.0)
    return u * p, (x, y, c, xy, x2, y2, den_raw, den, a, b, u, un, outside, p)


def _dist_parts(x: Tensor, y: Tensor, c: Tensor, min_norm: float):
    sc = c.sqrt()
    diff = x - y
    num = _safe_sqrt((diff * diff).sum(-1))
    x2, y2 = (x * x).sum(-1), (y * y).sum(-1)
    cx_raw, cy_raw = 1 - c * x2, 1 - c * y2
    cx, cy = cx_raw.clamp_min(min_norm), cy_raw.clamp_min(min_norm)
    root = (cx * cy).sqrt()
    z = sc * num / root
    out = 2 / sc * _asinh(z)
    return out, (x, y, diff, c, sc, num, x2, y2, cx_raw, cy_raw, cx, cy, root, z, out)


# ------------------------------------------------------------------ autograd Functions


def _radial_backward(ctx, g, x, c, sc, raw, n, f, capped, d_ratio):
    """Backward of x·f for expmap0 and logmap0: f = ratio(√c n) on free rows, K/(√c n) on
    capped rows (K a constant), n = max(|x|, min_norm) (raw = |x|); d_ratio = ratio'(√c n).
    -> gradients of (x, c, and the two float arguments)."""
    s = _dot(g, x)  # d loss / d f, per row
    gx = gc = None
    if ctx.needs_input_grad[0]:
        df_dn = torch.where(capped, -f / n, d_ratio * sc)
        # d n / d x = x/|x| where the norm is not clamped, else 0
        gx = torch.addcmul(g * f, x, torch.where(raw >= n, df_dn * s / n, 0.0))
    if ctx.needs_input_grad[1]:
        df_dc = torch.where(capped, -f / (2 * c), d_ratio * n / (2 * sc))
        gc = (s * df_dc).sum()
    return gx, gc, None, None


class Expmap0(torch.autograd.Function):
    """expmap0(v) = v·min(tanh(√c n)/(√c n), maxnorm/n), n = max(|v|, min_norm),
    maxnorm = (1 - eps)/√c. Inputs: v (..., D), c (), eps, min_norm (floats)."""

    @staticmethod
    def forward(ctx, v: Tensor, c: Tensor, eps: float, min_norm: float) -> Tensor:
        out, saved = _expmap0_parts(v, c, eps, min_norm)
        ctx.save_for_backward(*saved)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        v, c, sc, raw, n, scn, t, f, ratio, cap = ctx.saved_tensors
        capped = cap < ratio  # torch.minimum took the cap
        return _radial_backward(ctx, g, v, c, sc, raw, n, f, capped, _tanh_ratio_grad(scn, t))


class Logmap0(torch.autograd.Function):
    """logmap0(y) = y·artanh(z)/(√c n), z = min(√c n, 1 - eps), n = max(|y|, min_norm)."""

    @staticmethod
    def forward(ctx, y: Tensor, c: Tensor, eps: float, min_norm: float) -> Tensor:
        out, saved = _logmap0_parts(y, c, eps, min_norm)
        ctx.save_for_backward(*saved)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        y, c, sc, raw, n, scn, z, a, f = ctx.saved_tensors
        clamped = scn > z  # f = artanh(1 - eps)/(√c n) there
        return _radial_backward(ctx, g, y, c, sc, raw, n, f, clamped, _atanh_ratio_grad(z, a))


class ClipTangent(torch.autograd.Function):
    """v·scale, scale = min(1, r/(√c|v| + 1e-5)): tangent vectors scaled to √c|v| <= r.
    Inputs v (..., D), c (), and ``parts`` = :func:`_clip_scale`'s (√c, |v|, den, scale),
    computed by the caller without gradient (the backward differentiates them itself)."""

    @staticmethod
    def forward(ctx, v: Tensor, c: Tensor, sc: Tensor, n: Tensor, den: Tensor, scale: Tensor):
        ctx.save_for_backward(v, c, sc, n, den, scale)
        return v * scale

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        v, c, sc, n, den, scale = ctx.saved_tensors
        clipped = scale < 1  # clamp(max=1) passes no gradient where it holds at 1
        s = _dot(g, v)
        gv = gc = None
        if ctx.needs_input_grad[0]:
            # d scale / d v = -scale·√c/den · v/|v| on clipped rows (|v| > 0 there)
            k = torch.where(clipped, -scale * sc * s / (den * n.clamp_min(1e-30)), 0.0)
            gv = torch.addcmul(g * scale, v, k)
        if ctx.needs_input_grad[1]:
            dscale_dc = torch.where(clipped, -scale * n / (2 * sc * den), 0.0)
            gc = (s * dscale_dc).sum()
        return gv, gc, None, None, None, None


class MobiusAdd(torch.autograd.Function):
    """project(x ⊕ y): u = A·x + B·y with A = (1 + 2c⟨x,y⟩ + c|y|²)/den,
    B = (1 - c|x|²)/den, den = max(1 + 2c⟨x,y⟩ + c²|x|²|y|², min_norm), then
    u·where(|u| > maxnorm, maxnorm/|u|, 1) with |u| clamped at min_norm. x, y broadcast."""

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor, c: Tensor, eps: float, min_norm: float) -> Tensor:
        out, saved = _mobius_add_parts(x, y, c, eps, min_norm)
        ctx.save_for_backward(*saved)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        x, y, c, xy, x2, y2, den_raw, den, a, b, u, un, outside, p = ctx.saved_tensors
        gc = None
        # project: out = u·p, p = maxnorm/|u| on the rows outside (|u| >= min_norm there)
        if g.device.type != "cpu" or bool(outside.any()):  # CPU: skip it when none was outside
            gu_dot = _dot(g, u)
            gu = torch.addcmul(g * p, u, torch.where(outside, -p * gu_dot / (un * un), 0.0))
            gc_proj = torch.where(outside, gu_dot * (-p / (2 * c)), 0.0)
        else:
            gu, gc_proj = g, None
        ga, gb = _dot(gu, x), _dot(gu, y)  # d loss / d A, d loss / d B per row
        live = den_raw >= den  # den = max(den_raw, min_norm): no gradient where clamped
        g_den = torch.where(live, -(ga * a + gb * b) / den, 0.0)
        g_na, g_nb = ga / den, gb / den
        g_xy = 2 * c * (g_na + g_den)
        g_x2 = -c * g_nb + g_den * c * c * y2
        g_y2 = c * g_na + g_den * c * c * x2
        gx = gy = None
        if ctx.needs_input_grad[0]:
            gx = torch.addcmul(torch.addcmul(gu * a, x, 2 * g_x2), y, g_xy)
            gx = _reduce(gx, x)
        if ctx.needs_input_grad[1]:
            gy = torch.addcmul(torch.addcmul(gu * b, y, 2 * g_y2), x, g_xy)
            gy = _reduce(gy, y)
        if ctx.needs_input_grad[2]:
            row = g_na * (2 * xy + y2) - g_nb * x2 + g_den * (2 * xy + 2 * c * x2 * y2)
            gc = row.sum() if gc_proj is None else (row + gc_proj).sum()
        return gx, gy, gc, None, None


class Dist(torch.autograd.Function):
    """(2/√c)·asinh(√c·num/√(cx·cy)), num = |x - y| (0 with gradient 0 at x == y),
    cx = max(1 - c|x|², min_norm), cy likewise. x, y broadcast; -> (...)."""

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor, c: Tensor, min_norm: float) -> Tensor:
        out, saved = _dist_parts(x, y, c, min_norm)
        ctx.save_for_backward(*saved)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g: Tensor):
        x, y, diff, c, sc, num, x2, y2, cx_raw, cy_raw, cx, cy, root, z, out = ctx.saved_tensors
        g_z = g * (2 / sc) * torch.rsqrt(1 + z * z)  # d out / d z, times g
        g_num = g_z * sc / root
        g_cx = torch.where(cx_raw >= cx, -g_z * z / (2 * cx), 0.0)
        g_cy = torch.where(cy_raw >= cy, -g_z * z / (2 * cy), 0.0)
        # d num / d diff = diff/num (0 at num = 0: the safe sqrt)
        k_diff = torch.where(num > 0, g_num / torch.where(num > 0, num, 1.0), 0.0).unsqueeze(-1)
        gx = gy = gc = None
        if ctx.needs_input_grad[0]:
            gx = _reduce(torch.addcmul(diff * k_diff, x, (-2 * c * g_cx).unsqueeze(-1)), x)
        if ctx.needs_input_grad[1]:
            gy = _reduce(torch.addcmul(diff * -k_diff, y, (-2 * c * g_cy).unsqueeze(-1)), y)
        if ctx.needs_input_grad[2]:
            # out = (2/√c)·asinh(z(√c)): d/d√c = -out/√c + g_z-part z/√c; d√c/dc = 1/(2√c)
            d_sc = (-g * out + g_z * z) / sc
            row = d_sc / (2 * sc) - g_cx * x2 - g_cy * y2
            gc = row.sum()
        return gx, gy, gc, None


# ------------------------------------------------------------------ entry points


def _tracks(*tensors: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def expmap0(v: Tensor, c: Tensor, eps: float, min_norm: float) -> Tensor:
    if _tracks(v, c):
        return Expmap0.apply(v, c, eps, min_norm)
    return _expmap0_parts(v, c, eps, min_norm)[0]


def logmap0(y: Tensor, c: Tensor, eps: float, min_norm: float) -> Tensor:
    if _tracks(y, c):
        return Logmap0.apply(y, c, eps, min_norm)
    return _logmap0_parts(y, c, eps, min_norm)[0]


def clip_tangent(v: Tensor, c: Tensor, clip_r: float) -> Tensor:
    """v itself where no row needs clipping (the same values, and no gradient path to c, whose
    gradient there is 0); else v·scale. The check runs on the CPU only (on an accelerator it
    would synchronise every call; there v·scale is returned, the same values)."""
    with torch.no_grad():
        parts = _clip_scale(v, c, clip_r)
    scale = parts[3]
    if v.device.type == "cpu" and not bool((scale < 1).any()):
        return v
    if _tracks(v, c):
        return ClipTangent.apply(v, c, *parts)
    return v * scale


def mobius_add(x: Tensor, y: Tensor, c: Tensor, eps: float, min_norm: float) -> Tensor:
    if _tracks(x, y, c):
        return MobiusAdd.apply(x, y, c, eps, min_norm)
    return _mobius_add_parts(x, y, c, eps, min_norm)[0]


def dist(x: Tensor, y: Tensor, c: Tensor, min_norm: float) -> Tensor:
    if _tracks(x, y, c):
        return Dist.apply(x, y, c, min_norm)
    return _dist_parts(x, y, c, min_norm)[0]
