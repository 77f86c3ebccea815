"""The seed-level interval of a paired comparison (``evaluation/seed_level.py``) and the t
distribution under it (``evaluation/student_t.py``): against tabulated quantiles, a numerical
integral of the density, a hand computation, and simulated repeated experiments in which the
training seed shifts a model's success on every episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

from geoworld_cli.evaluation.bootstrap import compare_tables
from geoworld_cli.evaluation.gather import PlanTable
from geoworld_cli.evaluation.power import variance_components
from geoworld_cli.evaluation.render import render_comparisons
from geoworld_cli.evaluation.seed_level import seed_level_interval, seeds_for
from geoworld_cli.evaluation.student_t import t_cdf, t_quantile

# two-sided 95 % and 99 % critical values (one-sided 0.975 / 0.995 quantiles), standard tables
TABLE_975 = {1: 12.706205, 2: 4.302653, 3: 3.182446, 4: 2.776445, 5: 2.570582, 10: 2.228139,
             30: 2.042272, 120: 1.979930}  # fmt: skip
TABLE_995 = {1: 63.656741, 2: 9.924843, 5: 4.032143, 20: 2.845340}


@pytest.mark.parametrize(("df", "q"), sorted(TABLE_975.items()))
def test_t_quantile_matches_the_table(df, q):
    assert t_quantile(0.975, df) == pytest.approx(q, abs=2e-6)
    assert t_quantile(0.025, df) == pytest.approx(-q, abs=2e-6)


@pytest.mark.parametrize(("df", "q"), sorted(TABLE_995.items()))
def test_t_quantile_matches_the_table_in_the_far_tail(df, q):
    assert t_quantile(0.995, df) == pytest.approx(q, abs=2e-6)


def _density(x: np.ndarray, df: float) -> np.ndarray:
    c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    return np.exp(c - (df + 1) / 2 * np.log1p(x * x / df))


@pytest.mark.parametrize("df", [0.7, 2.5, 7.3, 41.9])
def test_t_cdf_is_the_integral_of_the_density(df):
    """Non-integer degrees of freedom (Welch–Satterthwaite): Simpson's rule on [0, t] in
    float64 against the incomplete-beta CDF."""
    for t in (0.3, 1.0, 2.2, 6.0):
        x = np.linspace(0.0, t, 20_001)
        h = x[1] - x[0]
        f = _density(x, df)
        integral = h / 3 * (f[0] + f[-1] + 4 * f[1:-1:2].sum() + 2 * f[2:-1:2].sum())
        assert t_cdf(t, df) == pytest.approx(0.5 + integral, abs=1e-10)
        assert t_cdf(-t, df) == pytest.approx(0.5 - integral, abs=1e-10)


def test_t_quantile_inverts_the_cdf_and_rejects_bad_arguments():
    for df in (1.0, 3.7, 250.0):
        for p in (0.6, 0.9, 0.999):
            assert t_cdf(t_quantile(p, df), df) == pytest.approx(p, abs=1e-12)
    assert t_quantile(0.975, 1e7) == pytest.approx(1.959964, abs=1e-5)  # → normal
    for bad in ((0.0, 3), (1.0, 3), (0.5, 0), (0.5, -1)):
        with pytest.raises(ValueError):
            t_quantile(*bad)


def test_interval_matches_a_hand_computation():
    d = np.array([1.0, -0.5, 2.5])
    between, n, pair = 900.0, 400, 1200.0
    res = seed_level_interval(d, between, n, within_pair=pair)
    var_s = np.var(d, ddof=1)  # 2.25, below the floor pair / n = 3.0
    assert pair / n > var_s and res["floored"]
    seed_part, ep_part = (pair / n) / 3, between / n
    df = (seed_part + ep_part) ** 2 / (seed_part**2 / 2 + ep_part**2 / (n - 1))
    half = t_quantile(0.975, df) * math.sqrt(seed_part + ep_part)
    assert res["df"] == pytest.approx(df) and res["half_width"] == pytest.approx(half)
    assert res["ci"] == pytest.approx([d.mean() - half, d.mean() + half])
    # a spread above the floor: Var_s(D_s) with S - 1 degrees of freedom
    d = np.array([3.0, -2.0, 0.5])
    res = seed_level_interval(d, between, n, within_pair=pair)
    var_s = np.var(d, ddof=1)
    assert not res["floored"] and res["seed_var"] == pytest.approx(var_s)
    seed_part = var_s / 3
    df = (seed_part + ep_part) ** 2 / (seed_part**2 / 2 + ep_part**2 / (n - 1))
    half = t_quantile(0.975, df) * math.sqrt(seed_part + ep_part)
    assert res["half_width"] == pytest.approx(half)
    assert seed_level_interval(np.array([1.0]), between, n) is None


def test_seeds_for_is_the_smallest_count_that_meets_the_half_width():
    var_s, between, n = 2.0, 200.0, 2000
    for h in (0.8, 1.0, 2.0):
        s = seeds_for(h, var_s, between, n)
        width = seed_level_interval(np.sqrt(var_s) * _unit_spread(s), between, n, targets=(h,))[
            "half_width"
        ]
        assert width <= h
        if s > 2:
            narrower = seed_level_interval(np.sqrt(var_s) * _unit_spread(s - 1), between, n)
            assert narrower["half_width"] > h
    # the episode part alone is wider than ±0.4: no seed count reaches it
    assert 1.96 * math.sqrt(between / n) > 0.4 and seeds_for(0.4, var_s, between, n) is None


def _unit_spread(s: int) -> np.ndarray:
    """s values of sample variance exactly 1."""
    x = np.arange(s, dtype=np.float64)
    return (x - x.mean()) / x.std(ddof=1)


def _experiment(rng, seeds, n, sd_seed, sd_between=20.0, sd_pair=30.0, delta=0.5):
    """Per-seed, per-episode paired differences d_is = δ + b_i + g_s + e_is (percent)."""
    b = rng.normal(0, sd_between, n)
    g = rng.normal(0, sd_seed, seeds)
    return delta + b[None, :] + g[:, None] + rng.normal(0, sd_pair, (seeds, n))


@pytest.mark.parametrize("sd_seed", [4.0, 0.0])
def test_seed_level_interval_covers_the_method_difference(sd_seed):
    """Repeated experiments (3 paired seeds, 300 episodes): the seed-level interval covers the
    population difference δ about 95 % of the time; with a seed main effect the interval
    that holds the models fixed covers far less (what a claim about the method must not rest
    on), and without one the floor keeps the seed-level interval from being too narrow."""
    rng = np.random.default_rng(0)
    delta, hits_seed, hits_fixed = 0.5, 0, 0
    sims = 800
    for _ in range(sims):
        d = _experiment(rng, 3, 300, sd_seed, delta=delta)
        comp = variance_components(d, np.zeros_like(d), paired=True)
        res = seed_level_interval(d.mean(axis=1), comp.between, 300, comp.within_pair)
        hits_seed += res["ci"][0] <= delta <= res["ci"][1]
        half = comp.half_width()
        hits_fixed += abs(d.mean() - delta) <= half
    cover_seed, cover_fixed = hits_seed / sims, hits_fixed / sims
    assert 0.92 <= cover_seed <= 0.99
    if sd_seed > 0:
        assert cover_fixed < 0.85
    else:
        assert cover_fixed > 0.92


def _tables(rng, seeds, n, shift):
    gt = rng.integers(0, 5, (n, 3))
    ids = [f"e{i}" for i in range(n)]
    out = []
    for s in range(seeds):
        ok = rng.random(n) < 0.3 + shift + 0.02 * s
        pred = np.where(ok[:, None], gt, (gt + 1) % 5)
        zeros = np.zeros(n)
        out.append(PlanTable(ids, ["t"] * n, pred, gt, zeros, zeros))
    return out


def test_compare_tables_reports_it_for_paired_seeds_only():
    rng = np.random.default_rng(3)
    a, b = _tables(rng, 3, 200, 0.1), _tables(rng, 3, 200, 0.0)
    res = compare_tables(a, b, "sequence", "micro", None, [0, 1, 2], [0, 1, 2], resamples=500)
    sr = res["metrics"]["sr"]
    sl = sr["seed_level"]
    assert sl["seeds"] == 3 and sl["diff"] == pytest.approx(sr["per_seed"]["mean"])
    assert sl["diff"] == pytest.approx(sr["diff"])  # the same episodes in every seed
    expected = seed_level_interval(
        np.array(sr["per_seed"]["values"]),
        sr["power"]["between"],
        200,
        sr["power"]["within_pair"],
    )
    assert sl["ci"] == pytest.approx(expected["ci"])
    lines = "\n".join(render_comparisons({"comparisons": [{"a": "A", "b": "B", "horizon": 3,
                                                           **res}]}))  # fmt: skip
    lo, hi = sl["ci"]
    assert f"[{lo:+.2f}, {hi:+.2f}]" in lines and "seeds random" in lines
    unpaired = compare_tables(a, b, "sequence", "micro", None, [0, 1, 2], [5, 6, 7], resamples=500)
    assert unpaired["metrics"]["sr"]["seed_level"] is None
    single = compare_tables(a[:1], b[:1], "sequence", "micro", None, [0], [0], resamples=500)
    assert single["metrics"]["sr"]["seed_level"] is None
