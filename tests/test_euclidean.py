"""Euclidean: same interface as PoincareBall, distances against numpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geoworld_cli.errors import ConfigError
from geoworld_cli.geometry import Euclidean, PoincareBall, make_geometry

INTERFACE = [
    "expmap0", "logmap0", "expmap", "logmap", "mobius_add", "dist", "cdist", "project",
    "clip_tangent", "clamp_", "dist0", "dist_tangent", "lambda_x",
]  # fmt: skip


def test_same_method_names_as_the_ball():
    ball, flat = PoincareBall(), Euclidean()
    for name in INTERFACE:
        assert callable(getattr(ball, name)) and callable(getattr(flat, name)), name
    assert float(flat.c) == 0.0 and not flat.learnable and list(flat.parameters()) == []


def test_l1_is_the_mean_absolute_difference_and_l2_the_norm():
    rng = np.random.default_rng(0)
    x, y = rng.standard_normal((9, 6)), rng.standard_normal((9, 6))
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    l1, l2 = Euclidean("l1"), Euclidean("l2")
    np.testing.assert_allclose(l1.dist(xt, yt).numpy(), np.abs(x - y).mean(1), rtol=1e-13)
    np.testing.assert_allclose(l2.dist(xt, yt).numpy(), np.linalg.norm(x - y, axis=1), rtol=1e-13)
    ref_l1 = np.abs(x[:4, None] - y[None, :5]).mean(-1)
    ref_l2 = np.linalg.norm(x[:4, None] - y[None, :5], axis=-1)
    np.testing.assert_allclose(l1.cdist(xt[:4], yt[:5]).numpy(), ref_l1, rtol=1e-12)
    np.testing.assert_allclose(l2.cdist(xt[:4], yt[:5]).numpy(), ref_l2, rtol=1e-12)
    np.testing.assert_allclose(l2.dist0(xt).numpy(), np.linalg.norm(x, axis=1), rtol=1e-13)
    np.testing.assert_allclose(l1.dist_tangent(xt, yt).numpy(), np.abs(x - y).mean(1), rtol=1e-13)
    # Batched cdist and broadcasting dist agree.
    xb, yb = torch.randn(3, 4, 5), torch.randn(3, 6, 5)
    for g in (l1, l2):
        torch.testing.assert_close(g.cdist(xb, yb), g.dist(xb.unsqueeze(-2), yb.unsqueeze(-3)))


def test_maps_are_identities_and_translations():
    g = Euclidean()
    x, u = torch.randn(4, 3), torch.randn(4, 3)
    assert torch.equal(g.expmap0(u), u) and torch.equal(g.logmap0(u), u)
    assert torch.equal(g.project(x), x) and torch.equal(g.clip_tangent(u), u)
    torch.testing.assert_close(g.expmap(x, u), x + u)
    torch.testing.assert_close(g.logmap(x, g.expmap(x, u)), u)
    torch.testing.assert_close(g.mobius_add(x, u), x + u)
    assert torch.equal(g.lambda_x(x), torch.ones(4, 1))
    g.clamp_()  # a no-op that training code may call unconditionally


def test_gradients_finite_at_coincident_points():
    for dist in ("l1", "l2"):
        g = Euclidean(dist)
        x = torch.randn(5, 4, requires_grad=True)
        d = g.dist(x, x.detach().clone())
        assert torch.equal(d, torch.zeros(5))
        d.sum().backward()
        assert torch.isfinite(x.grad).all()


def test_bad_distance_is_a_config_error_and_factory():
    with pytest.raises(ConfigError, match="'l1' or 'l2'"):
        Euclidean("cosine")
    g = make_geometry("euclidean", distance="l2")
    assert isinstance(g, Euclidean) and g.distance == "l2"
    assert make_geometry("euclidean").distance == "l1"
