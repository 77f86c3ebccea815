"""The ball's hand-written backward passes (geometry/ball_autograd.py) against autograd.

Each map's Function must give the forward of its plain form bit for bit and the gradients
autograd computes through that plain form (float64: 1e-9 relative), on rows inside the ball,
on the radius cap and the clip, at the origin and at x == y, with broadcasting; a numerical
``gradcheck`` checks them independently; and in float32 the curvature gradient is at least
as close to the float64 truth as autograd's (the series below √c|v| = 0.1).
"""

from __future__ import annotations

import pytest
import torch

from geoworld_cli.geometry import ball_autograd as F
from geoworld_cli.geometry.poincare import PoincareBall

EPS = {torch.float32: 4e-3, torch.float64: 1e-5}
MIN = 1e-15


def _points(v: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    return F._expmap0_parts(v, c, EPS[v.dtype], MIN)[0]


def _cases(dtype):
    """(name, fused map, plain parts, args builder (v, w, c) -> args, number of tensor args)."""
    e = EPS[dtype]
    return [
        ("expmap0", F.expmap0, F._expmap0_parts, lambda v, w, c: (v, c, e, MIN), 2),
        ("logmap0", F.logmap0, F._logmap0_parts, lambda v, w, c: (_points(v, c), c, e, MIN), 2),
        (
            "mobius_add",
            F.mobius_add,
            F._mobius_add_parts,
            lambda v, w, c: (_points(v, c), _points(w, c), c, e, MIN),
            3,
        ),
        (
            "mobius_add, broadcast",
            F.mobius_add,
            F._mobius_add_parts,
            lambda v, w, c: (_points(v, c), _points(w[:, :1], c), c, e, MIN),
            3,
        ),
        (
            "dist",
            F.dist,
            F._dist_parts,
            lambda v, w, c: (_points(v, c), _points(w, c), c, MIN),
            3,
        ),
        (
            "dist, broadcast",
            F.dist,
            F._dist_parts,
            lambda v, w, c: (_points(v[:1], c), _points(w, c), c, MIN),
            3,
        ),
    ]


def _grads(fn, args, n_tensors, seed_grad=None):
    leaves = [a.detach().clone().requires_grad_(True) for a in args[:n_tensors]]
    out = fn(*leaves, *args[n_tensors:])
    out = out[0] if isinstance(out, tuple) else out
    g = torch.randn_like(out) if seed_grad is None else seed_grad
    return out.detach(), torch.autograd.grad(out, leaves, g), g


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-300))


# scales of |v|: near the origin (the series), the bulk, past the radius cap (√c|v| > 3.1)
SCALES = [0.003, 0.3, 1.0, 4.0, 40.0]


@pytest.mark.parametrize("scale", SCALES)
def test_fused_maps_equal_autograd_float64(scale):
    torch.manual_seed(int(scale * 1000))
    c = torch.tensor(0.7, dtype=torch.float64)
    v = torch.randn(4, 6, 32, dtype=torch.float64) * scale / 32**0.5
    w = torch.randn(4, 6, 32, dtype=torch.float64) * scale / 32**0.5
    v[0, 0] = 0.0  # a zero row: the clamped norm, no gradient through it
    for name, fused, parts, build, nt in _cases(torch.float64):
        args = build(v, w, c)
        out, grads, g = _grads(fused, args, nt)
        ref_out, ref_grads, _ = _grads(parts, args, nt, g)
        assert torch.equal(out, ref_out), name  # the same forward, bit for bit
        for i, (a, b) in enumerate(zip(grads, ref_grads, strict=True)):
            assert torch.isfinite(a).all(), (name, i)
            assert _rel(a, b) < 1e-9, (name, i, _rel(a, b))


def test_dist_at_equal_points_has_zero_finite_gradient():
    c = torch.tensor(1.3, dtype=torch.float64)
    x = _points(torch.randn(5, 16, dtype=torch.float64) * 0.2, c)
    y = x.clone()
    y[1:] = _points(torch.randn(4, 16, dtype=torch.float64) * 0.2, c)
    out, grads, g = _grads(F.dist, (x, y, c, MIN), 3)
    ref_out, ref_grads, _ = _grads(F._dist_parts, (x, y, c, MIN), 3, g)
    assert out[0] == 0
    for a, b in zip(grads, ref_grads, strict=True):
        assert torch.isfinite(a).all()
        assert _rel(a, b) < 1e-9


@pytest.mark.parametrize("scale", [0.3, 6.0])
def test_clip_tangent(scale):
    torch.manual_seed(3)
    c = torch.tensor(0.9, dtype=torch.float64, requires_grad=True)
    v = (torch.randn(8, 16, dtype=torch.float64) * scale).requires_grad_(True)
    out = F.clip_tangent(v, c, 3.0)
    ref = v * (3.0 / (c.sqrt() * v.norm(dim=-1, keepdim=True) + 1e-5)).clamp(max=1.0)  # plain
    assert torch.equal(out, ref)
    g = torch.randn_like(out)
    if scale < 1:  # no row clipped: the input itself, no gradient path to c
        assert out is v
        assert not out.grad_fn
        return
    assert (F._clip_scale(v.detach(), c.detach(), 3.0)[3] < 1).any()
    ga = torch.autograd.grad(out, (v, c), g)
    gb = torch.autograd.grad(ref, (v, c), g)
    for a, b in zip(ga, gb, strict=True):
        assert _rel(a, b) < 1e-9


def test_gradcheck_numerically():
    """Finite differences, independent of autograd's own derivatives (float64)."""
    torch.manual_seed(5)
    c = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
    v = (torch.randn(3, 8, dtype=torch.float64) * 0.4).requires_grad_(True)
    w = (torch.randn(3, 8, dtype=torch.float64) * 0.4).requires_grad_(True)
    big = (torch.randn(3, 8, dtype=torch.float64) * 3).requires_grad_(True)
    e = EPS[torch.float64]
    x = _points(v.detach(), c.detach()).requires_grad_(True)
    y = _points(w.detach(), c.detach()).requires_grad_(True)
    checks = [
        (lambda v, c: F.Expmap0.apply(v, c, e, MIN), (v, c)),
        (lambda x, c: F.Logmap0.apply(x, c, e, MIN), (x, c)),
        (lambda x, y, c: F.MobiusAdd.apply(x, y, c, e, MIN), (x, y, c)),
        (lambda x, y, c: F.Dist.apply(x, y, c, MIN), (x, y, c)),
        (lambda v, c: F.clip_tangent(v, c, 3.0), (big, c)),
    ]
    for fn, inputs in checks:
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5)


def test_float32_curvature_gradient_is_accurate_near_the_origin():
    """Near the origin d/dc of expmap0 and logmap0 is a difference of terms of size 1/z;
    the series keeps its float32 error at float32 rounding (autograd's: ~1e-3 relative)."""
    torch.manual_seed(7)
    v64 = torch.randn(16, 64, dtype=torch.float64) * 0.004
    c64 = torch.tensor(0.8, dtype=torch.float64)
    for fused, parts, pts in [
        (F.expmap0, F._expmap0_parts, False),
        (F.logmap0, F._logmap0_parts, True),
    ]:
        a64 = (_points(v64, c64) if pts else v64, c64, EPS[torch.float64], MIN)
        _, truth, g = _grads(parts, a64, 2)
        a32 = (a64[0].float(), c64.float(), EPS[torch.float32], MIN)
        _, ours, _ = _grads(fused, a32, 2, g.float())
        _, plain, _ = _grads(parts, a32, 2, g.float())
        assert _rel(ours[1], truth[1]) < 1e-5
        assert _rel(ours[1], truth[1]) <= _rel(plain[1], truth[1])


def test_double_backward_is_refused():
    c = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
    v = (torch.randn(3, 8, dtype=torch.float64) * 0.4).requires_grad_(True)
    out = F.expmap0(v, c, 1e-5, MIN).sum()
    (gv,) = torch.autograd.grad(out, v, create_graph=True)
    with pytest.raises(RuntimeError):
        torch.autograd.grad(gv.sum(), v)


def test_ball_uses_them_only_with_gradient():
    ball = PoincareBall(c=0.8, learnable=True)
    v = torch.randn(4, 16) * 0.5
    with torch.no_grad():
        plain = ball.expmap0(v)
    tracked = ball.expmap0(v)
    assert plain.grad_fn is None
    assert type(tracked.grad_fn).__name__ == "Expmap0Backward"
    assert torch.equal(plain, tracked.detach())
