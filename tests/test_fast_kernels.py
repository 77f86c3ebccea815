"""The geometry's fast kernels against float64 references: ``_asinh`` (log1p form with its own
derivative) and ``_euclidean_cdist`` (one matmul, close pairs recomputed from their
difference), which the distances of every hyperbolic model and the Euclidean L2 one use."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geoworld_cli.geometry import base
from geoworld_cli.geometry.base import _CLOSE_PAIRS_MAX, _Asinh, _asinh, _euclidean_cdist


@pytest.fixture
def mm_form(monkeypatch):
    """Every problem through the matmul form (small ones go to torch.cdist otherwise)."""
    monkeypatch.setattr(base, "_DIRECT_MAX", 0)


def _rel_err(got: torch.Tensor, ref: torch.Tensor) -> float:
    ref = ref.double()
    err = (got.double() - ref).abs()
    scale = ref.abs()
    return float(torch.where(scale > 0, err / scale.clamp_min(1e-300), err).max())


def test_asinh_matches_float64_over_the_whole_float32_range():
    mags = torch.logspace(-35, 37, 20001, dtype=torch.float64)
    z64 = torch.cat([mags, -mags, torch.zeros(1, dtype=torch.float64)])
    z32 = z64.float()
    ref = np.arcsinh(z32.double().numpy())  # numpy's float64 asinh of the float32 inputs
    got32 = _asinh(z32)
    assert got32.dtype == torch.float32
    # torch.asinh itself is 1.1e-7 here; the log1p form must be no worse than 2 ulp.
    assert _rel_err(got32, torch.from_numpy(ref)) < 2.4e-7
    assert _rel_err(_asinh(z64), torch.from_numpy(np.arcsinh(z64.numpy()))) < 1e-15
    assert torch.isfinite(got32).all()
    assert float(_asinh(torch.tensor(0.0))) == 0.0
    assert torch.equal(torch.signbit(_asinh(-z32[:100])), torch.ones(100, dtype=torch.bool))


@pytest.mark.parametrize("fn", [_asinh, _Asinh.apply], ids=["dispatch", "log1p-form"])
def test_asinh_gradient_is_one_over_sqrt_one_plus_z_squared(fn):
    z = torch.tensor([-3e20, -40.0, -1.0, -1e-9, 0.0, 1e-9, 0.3, 2.0, 1e10], dtype=torch.float64)
    z.requires_grad_()
    (g,) = torch.autograd.grad(fn(z).sum(), z)
    ref = 1 / np.sqrt(1 + z.detach().numpy() ** 2)
    np.testing.assert_allclose(g.numpy(), ref, rtol=1e-14, atol=1e-300)
    w = torch.randn(12, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 3
    assert torch.autograd.gradcheck(fn, (w.requires_grad_(),))
    assert torch.autograd.gradgradcheck(fn, (w,))


def test_small_problems_go_to_torch_and_large_ones_to_the_fast_forms(monkeypatch):
    """Below the measured crossovers the one-op torch kernels are cheaper: same values."""
    g = torch.Generator().manual_seed(8)
    z = torch.randn(base._ASINH_TORCH_MAX, generator=g) * 5
    assert torch.equal(_asinh(z), torch.asinh(z))
    big = torch.randn(base._ASINH_TORCH_MAX + 1, generator=g) * 5
    assert torch.equal(_asinh(big), _Asinh.apply(big))
    calls = []
    real = torch.cdist
    monkeypatch.setattr(torch, "cdist", lambda *a, **k: calls.append(k) or real(*a, **k))
    x, y = torch.randn(8, 9, 64, generator=g), torch.randn(8, 64, generator=g)
    assert 8 * 9 * 8 * 64 <= base._DIRECT_MAX
    assert torch.equal(
        _euclidean_cdist(x, y), real(x, y, compute_mode="donot_use_mm_for_euclid_dist")
    )
    assert calls == [{"compute_mode": "donot_use_mm_for_euclid_dist"}]
    calls.clear()
    x, y = torch.randn(100, 64, generator=g), torch.randn(90, 64, generator=g)
    assert 100 * 90 * 64 > base._DIRECT_MAX
    _euclidean_cdist(x, y)
    assert calls == []  # the matmul form (no close pair between these clouds)


def _clouds(dtype: torch.dtype):
    """(name, x, y): point sets the InfoNCE batches and δ estimates see, with close pairs."""
    g = torch.Generator().manual_seed(3)
    out = []
    for name, scale, offset in [
        ("centred", 0.05, 0.0),
        ("offset", 0.05, 0.5),
        ("wide", 1.0, 3.0),
        ("tight cluster far out", 1e-3, 1.0),
    ]:
        x = torch.randn(120, 32, generator=g, dtype=torch.float64) * scale + offset
        y = torch.randn(90, 32, generator=g, dtype=torch.float64) * scale + offset
        y[:20] = x[:20] + 1e-4 * scale * torch.randn(20, 32, generator=g, dtype=torch.float64)
        y[20] = x[20]  # a coincident pair
        out.append((name, x.to(dtype), y.to(dtype)))
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cdist_is_as_accurate_as_the_direct_difference(dtype, mm_form):
    for name, x, y in _clouds(dtype):
        ref = torch.cdist(x.double(), y.double(), compute_mode="donot_use_mm_for_euclid_dist")
        direct = torch.cdist(x, y, compute_mode="donot_use_mm_for_euclid_dist")
        got = _euclidean_cdist(x, y)
        assert got.dtype == dtype and got.shape == (120, 90)
        bound = max(2 * _rel_err(direct, ref), 1e-14 if dtype == torch.float64 else 1e-7)
        assert _rel_err(got, ref) <= bound, name
        assert float(got[20, 20]) == 0.0, name


def test_cdist_batched_broadcast_and_empty(mm_form):
    g = torch.Generator().manual_seed(4)
    x = torch.randn(3, 7, 5, generator=g, dtype=torch.float64)
    y = torch.randn(3, 6, 5, generator=g, dtype=torch.float64)
    y[1, 2] = x[1, 4] + 1e-9  # one close pair in one batch row
    ref = ((x[:, :, None] - y[:, None]) ** 2).sum(-1).sqrt()
    torch.testing.assert_close(_euclidean_cdist(x, y), ref, rtol=1e-12, atol=0)
    assert _euclidean_cdist(x[:, :0], y).shape == (3, 0, 6)
    # leading dims broadcast as in torch.cdist, close pairs included
    one = x[1:2]  # (1, 7, 5) against all three batch rows
    ref_b = ((one[:, :, None] - y[:, None]) ** 2).sum(-1).sqrt()
    torch.testing.assert_close(_euclidean_cdist(one, y), ref_b, rtol=1e-12, atol=0)


def test_cdist_of_mostly_close_pairs_computes_every_pair_directly(monkeypatch, mm_form):
    """Two tight clusters: every pair inside a cluster cancels in the matmul form (half of
    all pairs, over the threshold), so the direct difference is used for all; exact either way."""
    g = torch.Generator().manual_seed(5)
    centres = torch.tensor([[5.0] * 8, [-5.0] * 8], dtype=torch.float64)
    x = centres[torch.arange(40) % 2] + 1e-6 * torch.randn(40, 8, generator=g, dtype=torch.float64)
    y = centres[torch.arange(30) % 2] + 1e-6 * torch.randn(30, 8, generator=g, dtype=torch.float64)
    ref = ((x[:, None] - y[None]) ** 2).sum(-1).sqrt()
    calls = []
    real = torch.cdist
    monkeypatch.setattr(torch, "cdist", lambda *a, **k: calls.append(k) or real(*a, **k))
    torch.testing.assert_close(_euclidean_cdist(x, y), ref, rtol=1e-9, atol=0)
    assert calls == [{"compute_mode": "donot_use_mm_for_euclid_dist"}]
    assert 0.5 > _CLOSE_PAIRS_MAX  # half the pairs close is over the threshold
    calls.clear()
    torch.testing.assert_close(
        _euclidean_cdist(x[::2], y[1::2]), ref[::2, 1::2], rtol=1e-12, atol=0
    )
    assert calls == []  # no close pair across the clusters: the matmul form alone


def test_cdist_gradients_match_the_direct_form_including_close_and_coincident_pairs(mm_form):
    for _, x, y in _clouds(torch.float64)[:2]:
        x, y = x[:12].clone().requires_grad_(), y[:25].clone().requires_grad_()
        w = torch.randn(12, 25, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
        gx, gy = torch.autograd.grad((_euclidean_cdist(x, y) * w).sum(), (x, y))
        diff = x.detach()[:, None] - y.detach()[None]
        d = (diff**2).sum(-1).sqrt()
        coeff = torch.where(d > 0, w / d.clamp_min(1e-300), torch.zeros_like(d))[..., None]
        torch.testing.assert_close(gx, (coeff * diff).sum(1), rtol=1e-8, atol=1e-12)
        torch.testing.assert_close(gy, -(coeff * diff).sum(0), rtol=1e-8, atol=1e-12)
    g = torch.Generator().manual_seed(7)
    a = torch.randn(5, 4, generator=g, dtype=torch.float64).requires_grad_()
    b = torch.randn(6, 4, generator=g, dtype=torch.float64)
    b[0] = a.detach()[0] + 1e-3  # a close pair (recomputed from its difference)
    assert torch.autograd.gradcheck(lambda p, q: _euclidean_cdist(p, q), (a, b.requires_grad_()))
