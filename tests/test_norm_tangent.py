"""``geometry.norm_tangent``: the Riemannian length of a tangent vector (float64).

Checked against independent facts of each geometry: on the Poincaré ball the length of
logmap_x(y) is the geodesic distance d(x, y) (closed form, ``dist``), and expmap_x of a tangent
vector of length t lands at distance t; in flat space it is the L2 norm whatever ``dist`` is.
"""

from __future__ import annotations

import math

import torch

from geoworld_cli.geometry import Euclidean, PoincareBall


def _points(n: int, dim: int, scale: float, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, dim, generator=gen, dtype=torch.float64) * scale


def test_ball_length_of_logmap_is_the_geodesic_distance():
    ball = PoincareBall(c=0.7, learnable=False)
    x, y = _points(64, 5, 0.35, 0), _points(64, 5, 0.35, 1)
    length = ball.norm_tangent(x, ball.logmap(x, y))
    assert length.shape == (64,) and length.dtype == torch.float64
    torch.testing.assert_close(length, ball.dist(x, y), rtol=1e-10, atol=1e-12)


def test_ball_length_is_lambda_times_euclidean_norm_and_expmap_goes_that_far():
    c = 1.3
    ball = PoincareBall(c=c, learnable=False)
    x, u = _points(32, 4, 0.3, 2), _points(32, 4, 1.0, 3)
    lam = 2 / (1 - c * (x * x).sum(-1))  # λ_x written out, not the geometry's lambda_x
    torch.testing.assert_close(ball.norm_tangent(x, u), lam * u.norm(dim=-1), rtol=1e-14, atol=0)
    t = torch.linspace(0.1, 2.0, 32, dtype=torch.float64)
    v = t[:, None] * u / ball.norm_tangent(x, u)[:, None]
    torch.testing.assert_close(ball.dist(x, ball.expmap(x, v)), t, rtol=1e-9, atol=1e-12)


def test_flat_length_is_l2_even_when_the_distance_is_mean_l1():
    flat = Euclidean("l1", scale=3.0)
    x, u = _points(8, 6, 1.0, 4), _points(8, 6, 1.0, 5)
    want = torch.tensor(
        [math.sqrt(sum(v * v for v in row)) for row in u.tolist()], dtype=torch.float64
    )
    torch.testing.assert_close(flat.norm_tangent(x, u), want, rtol=1e-14, atol=0)
