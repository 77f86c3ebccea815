"""Gromov δ against a brute-force four-point computation, tree metrics and cycles."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from geoworld_cli.errors import ConfigError
from geoworld_cli.geometry import (
    Euclidean,
    PoincareBall,
    delta_distribution,
    gromov_delta,
    relative_delta,
)
from geoworld_cli.geometry.hyperbolicity import delta_at_base


def brute_force_delta(D: np.ndarray) -> float:
    """max over 4-subsets of (S1 - S2)/2 with S1 >= S2 >= S3 the three pair sums."""
    best = 0.0
    for x, y, z, w in itertools.combinations(range(len(D)), 4):
        s = sorted((D[x, y] + D[z, w], D[x, z] + D[y, w], D[x, w] + D[y, z]), reverse=True)
        best = max(best, (s[0] - s[1]) / 2)
    return best


def shortest_paths(n: int, edges: list[tuple[int, int, float]]) -> np.ndarray:
    D = np.full((n, n), np.inf)
    np.fill_diagonal(D, 0.0)
    for a, b, w in edges:
        D[a, b] = D[b, a] = min(D[a, b], w)
    for k in range(n):  # Floyd–Warshall
        D = np.minimum(D, D[:, k : k + 1] + D[k : k + 1, :])
    return D


def random_tree(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    edges = [(i, int(rng.integers(0, i)), float(rng.uniform(0.1, 2.0))) for i in range(1, n)]
    return shortest_paths(n, edges)


def cycle(n: int) -> np.ndarray:
    return shortest_paths(n, [(i, (i + 1) % n, 1.0) for i in range(n)])


def euclid(X: np.ndarray) -> np.ndarray:
    return np.linalg.norm(X[:, None] - X[None], axis=-1)


@pytest.mark.parametrize("n,seed", [(5, 0), (12, 1), (20, 2)])
def test_exact_delta_equals_brute_force(n, seed):
    rng = np.random.default_rng(seed)
    ball = PoincareBall(c=1.0).double()
    pts = ball.expmap0(torch.from_numpy(rng.standard_normal((n, 3)))).detach()
    chords = [(i, j, 1.0) for i in range(n) for j in range(i) if rng.random() < 0.3]
    spaces = {
        "euclidean": euclid(rng.standard_normal((n, 4))),
        "poincare": ball.cdist(pts, pts).numpy(),
        "graph": shortest_paths(n, chords + [(i, i - 1, 2.0) for i in range(1, n)]),
    }
    for name, D in spaces.items():
        D = 0.5 * (D + D.T)
        np.fill_diagonal(D, 0)
        ref = brute_force_delta(D)
        assert gromov_delta(D, exact=True) == pytest.approx(ref, rel=1e-12, abs=1e-12), name
        assert gromov_delta(D) == pytest.approx(ref, rel=1e-12, abs=1e-12), name  # auto exact
        one = gromov_delta(D, exact=False, base_points=1, seed=seed)
        assert ref / 2 - 1e-12 <= one <= ref + 1e-12, name  # δ_p <= δ <= 2 δ_p
        assert gromov_delta(D, exact=True, block=1) == pytest.approx(ref, rel=1e-12, abs=1e-12)


def test_tree_metric_has_zero_delta():
    D = random_tree(40, seed=3)
    assert gromov_delta(D, exact=True) < 1e-12
    assert gromov_delta(D, exact=False, base_points=5) < 1e-12
    assert relative_delta(D) < 1e-12
    assert brute_force_delta(D[:15, :15]) < 1e-12  # the reference agrees


def test_cycles_are_positive_and_c4_is_hand_computed():
    # C4 with unit edges: the quadruple in cyclic order has sums 2, 4, 2 -> δ = (4 - 2)/2 = 1.
    assert gromov_delta(cycle(4)) == pytest.approx(1.0)
    assert relative_delta(cycle(4)) == pytest.approx(1.0)  # 2·1 / diam 2
    for n in (6, 9, 12):
        D = cycle(n)
        d = gromov_delta(D)
        assert d > 0 and d == pytest.approx(brute_force_delta(D))


def test_relative_delta_is_scale_invariant_and_dtype_stable():
    rng = np.random.default_rng(4)
    D = euclid(rng.standard_normal((30, 8)))
    r = relative_delta(D)
    assert 0 < r < 1
    assert relative_delta(3.7 * D) == pytest.approx(r, rel=1e-12)
    assert relative_delta(torch.from_numpy(D).float()) == pytest.approx(r, rel=1e-5)
    assert relative_delta(np.zeros((5, 5))) == 0.0
    assert gromov_delta(D[:3, :3]) == 0.0  # three points are always a tree


def test_delta_at_base_matches_its_definition():
    rng = np.random.default_rng(5)
    D = euclid(rng.standard_normal((15, 3)))
    p = 4
    G = 0.5 * (D[:, p : p + 1] + D[p : p + 1, :] - D)
    ref = max(
        min(G[x, z], G[z, y]) - G[x, y] for x in range(15) for y in range(15) for z in range(15)
    )
    assert delta_at_base(torch.from_numpy(D), p, block=4) == pytest.approx(ref, rel=1e-12)


class TableGeometry:
    """A geometry whose "points" are row indices into a fixed distance table; records draws."""

    def __init__(self, table: np.ndarray):
        self.table = torch.from_numpy(table)
        self.drawn: list[list[int]] = []

    def cdist(self, x, y):
        i, j = x[:, 0].long(), y[:, 0].long()
        self.drawn.append(i.tolist())
        return self.table[i][:, j]


def test_delta_distribution_protocol():
    tree = TableGeometry(random_tree(50, seed=6))
    idx = torch.arange(50, dtype=torch.float64).unsqueeze(1)
    out = delta_distribution(idx, tree, subsets=4, size=20, seed=1)  # float32 max-min product
    assert out["mean"] < 1e-6 and out["std"] < 1e-6 and len(out["values"]) == 4
    assert out["size"] == 20 and out["subsets"] == 4
    for drawn in tree.drawn:  # without replacement, and the subsets differ
        assert len(drawn) == 20 and len(set(drawn)) == 20
    assert len({tuple(sorted(d)) for d in tree.drawn}) == 4
    # Same seed, same draw.
    again = delta_distribution(
        idx, TableGeometry(random_tree(50, seed=6)), subsets=4, size=20, seed=1
    )
    assert again["values"] == out["values"]

    rng = np.random.default_rng(7)
    X = torch.from_numpy(rng.standard_normal((30, 5)))
    full = delta_distribution(
        X, Euclidean("l2"), subsets=3, size=100, base_points=30, work_dtype=torch.float64
    )
    ref = relative_delta(euclid(X.numpy()), exact=True)
    assert full["size"] == 30
    assert full["values"] == pytest.approx([ref] * 3, rel=1e-12)
    assert full["std"] == pytest.approx(0.0, abs=1e-15)
    assert full["mean"] == pytest.approx(ref, rel=1e-12)
    assert full["delta"][0] == pytest.approx(ref * full["diameter"][0] / 2, rel=1e-12)

    # Points on one geodesic of the ball form a tree (a line): δ = 0 in hyperbolic distance.
    ball = PoincareBall(c=1.0)
    line = ball.expmap0(torch.linspace(-2.5, 2.5, 40).unsqueeze(1) * torch.tensor([[0.6, 0.8]]))
    on_line = delta_distribution(line, ball, subsets=2, size=40)
    assert on_line["mean"] < 1e-5


def test_bad_inputs_are_config_errors():
    with pytest.raises(ConfigError, match="square"):
        gromov_delta(np.zeros((3, 4)))
    with pytest.raises(ConfigError, match="symmetric"):
        gromov_delta(np.triu(np.ones((5, 5)), 1))
    with pytest.raises(ConfigError, match="NaN"):
        gromov_delta(np.full((5, 5), np.nan))
    with pytest.raises(ConfigError, match="negative"):
        gromov_delta(-np.ones((5, 5)))
    with pytest.raises(ConfigError, match="base_points"):
        gromov_delta(cycle(8), exact=False, base_points=0)
    with pytest.raises(ConfigError, match=r"\(N, D\)"):
        delta_distribution(torch.zeros(5), Euclidean())
    with pytest.raises(ConfigError, match="at least 4 points"):
        delta_distribution(torch.zeros(3, 2), Euclidean())
    with pytest.raises(ConfigError, match="size"):
        delta_distribution(torch.zeros(10, 2), Euclidean(), size=3)
    with pytest.raises(ConfigError, match="subsets"):
        delta_distribution(torch.zeros(10, 2), Euclidean(), subsets=0)
