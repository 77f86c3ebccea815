"""The seed-level interval of a paired comparison: training seeds as a random sample.

The paired bootstrap (``bootstrap.py``) resamples *episodes* with the trained models held
fixed: it says whether these models' difference would hold on other episodes. A claim about a
method ("hyperbolic beats Euclidean at this level") is about *new training runs* too, and a
seed can shift a model's success on every episode at once (a seed main effect), which no number
of episodes averages away. With S paired seeds (seed s of rows A and B shares the training seed)
and n common episodes, let D_s = mean_i (a_is − b_is) be seed s's difference. Then

    Var(mean_s D_s) ≈ Var_s(D_s) / S + σ²_between / n

(Var_s(D_s), ddof 1, holds the seed main effect σ²_seed and the seed × episode noise
σ²_pair / n; σ²_between and σ²_pair are ``power.variance_components``'s, the episode part that
more seeds cannot remove and the per-episode spread of the per-seed differences). Since
σ²_seed >= 0, Var_s(D_s) is floored at σ²_pair / n (the ANOVA estimator truncated at zero):
with few seeds Var_s(D_s) can by chance fall below what the episodes alone show, and the
interval must not then be narrower than the one with the models held fixed. The interval is
mean ± t_{q, ν} · sqrt(that), ν by Welch–Satterthwaite from the parts' degrees of freedom
(S − 1 for the seed part, floored or not: a few seeds cannot show that σ²_seed is 0; n − 1 for
the episode part): with few seeds ν ≈ S − 1 and the t quantile is large (4.30 at 3 seeds, 2.57
at 6), the honest price of few training runs.

``seeds_for`` is the fewest paired seeds whose interval would be at most ±h at the same
episodes, if the per-seed differences kept the spread measured here (an estimate: with 3 seeds
Var_s(D_s) is itself uncertain by a factor of several).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from geoworld_cli.evaluation.student_t import t_quantile

#: The largest seed count ``seeds_for`` searches.
MAX_SEEDS = 1000


def _half_width(
    seed_var: float, seed_df: float, seeds: int, between: float, episodes: int, level: float
) -> tuple[float, float]:
    """(half-width, ν) of the seed-level interval: seed part ``seed_var / seeds`` with
    ``seed_df`` degrees of freedom, episode part ``between / episodes`` with episodes − 1."""
    seed_part, ep_part = seed_var / seeds, between / episodes
    den = 0.0
    if seed_part > 0:
        den += seed_part**2 / seed_df
    if ep_part > 0 and episodes > 1:
        den += ep_part**2 / (episodes - 1)
    df = (seed_part + ep_part) ** 2 / den if den > 0 else seed_df  # Welch–Satterthwaite
    q = t_quantile(0.5 + level / 2.0, df)
    return q * math.sqrt(seed_part + ep_part), df


def seeds_for(
    half_width: float,
    seed_var: float,
    between: float,
    episodes: int,
    level: float = 0.95,
) -> int | None:
    """The fewest paired seeds (>= 2) whose seed-level half-width is at most ``half_width`` at
    ``episodes`` common episodes if Var_s(D_s) stayed ``seed_var`` (with S − 1 degrees of
    freedom), or None when even :data:`MAX_SEEDS` seeds do not reach it (the episode part
    alone is too wide: more episodes are needed)."""
    if not half_width > 0:
        raise ValueError(f"half_width must be > 0, got {half_width}")

    def meets(s: int) -> bool:
        return _half_width(seed_var, s - 1, s, between, episodes, level)[0] <= half_width

    if not meets(MAX_SEEDS):
        return None
    lo, hi = 1, MAX_SEEDS  # the half-width falls with s: bisect for the first s that meets
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if meets(mid):
            hi = mid
        else:
            lo = mid
    return hi


def seed_level_interval(
    per_seed: np.ndarray,
    between: float,
    episodes: int,
    within_pair: float | None = None,
    level: float = 0.95,
    targets: tuple[float, ...] = (1.0,),
) -> dict[str, Any] | None:
    """The seed-level interval of the mean of the per-seed differences ``per_seed`` (S,)
    (percent), with the episode part ``between`` (σ²_between, percent²) over ``episodes``
    common episodes and the floor σ²_pair (``within_pair``, percent²; None: no floor); None
    with fewer than 2 seeds (no spread to measure).

    Returns ``{"diff", "ci": [lo, hi], "half_width", "df", "seeds", "seed_var" (Var_s(D_s)
    as used), "seed_var_observed", "floored", "seeds_for": {"<h>": S or None}}``.
    """
    d = np.asarray(per_seed, dtype=np.float64)
    s = len(d)
    if s < 2:
        return None
    if not np.isfinite(d).all():
        raise FloatingPointError("non-finite per-seed difference")
    if episodes < 1 or not between >= 0:
        raise ValueError(f"need episodes >= 1 and between >= 0, got {episodes}, {between}")
    observed = float(d.var(ddof=1))
    floor = within_pair / episodes if within_pair is not None else 0.0
    seed_var = max(observed, floor)
    half, df = _half_width(seed_var, s - 1, s, between, episodes, level)
    mean = float(d.mean())
    return {
        "diff": mean,
        "ci": [mean - half, mean + half],
        "half_width": half,
        "df": df,
        "seeds": s,
        "seed_var": seed_var,
        "seed_var_observed": observed,
        "floored": seed_var > observed,
        "seeds_for": {f"{h:g}": seeds_for(h, seed_var, between, episodes, level) for h in targets},
    }
