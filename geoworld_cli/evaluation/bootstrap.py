"""Paired bootstrap confidence intervals of metric differences between two table entries.

For entries A and B at one horizon: the episodes both planned (paired by episode id; only the
common ones), and per metric the per-episode values — success (0/100), step accuracy, set IoU
(``sequence``) or bitwise IoU (``bitwise``), in percent — averaged over each entry's seeds.
The difference A − B of the means is resampled :data:`RESAMPLES` times (episodes drawn with
replacement by a seeded ``numpy`` generator, the same draws for every metric) and the 95 %
percentile interval is reported. Conventions that are not means of per-episode values
(``--miou batch`` / ``cumulative``, ``--macc macro_precision``) are recomputed on every resample
(the seed-mean of the metric of A minus that of B). When both entries have the same seeds, the
mean ± std (ddof 1) of the per-seed differences is reported as well (``per_seed``). Beside
each interval of a per-episode metric, ``power`` says how small a difference the comparison
could detect and how many episodes a ±1-point interval needs (``power.py``). With paired seeds
(at least 2), ``seed_level`` holds the interval that treats the training seeds as a random
sample (a t interval over the per-seed differences plus the episode part, ``seed_level.py``):
the one a claim about the method, rather than about these trained models, rests on.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from geoworld_cli.evaluation.gather import METRICS, PlanTable
from geoworld_cli.evaluation.power import power_summary
from geoworld_cli.evaluation.seed_level import seed_level_interval

RESAMPLES = 10_000
LEVEL = 0.95
SEED = 0
#: Most resampled episode indices held at once (resamples × episodes).
CHUNK_ELEMENTS = 4_000_000


def episode_values(plans: PlanTable, metric: str, miou: str, macc: str) -> np.ndarray | None:
    """Per-episode values (percent) whose mean is ``metric``, or None when the convention is
    not a mean over episodes (its convention has no ``episodes`` function,
    ``evaluation/conventions.py``). pred, gt: (N, T) -> (N,)."""
    from geoworld_cli.evaluation.metrics import convention_episodes

    pred, gt = plans.pred, plans.gt
    if metric == "sr":
        return 100.0 * (pred == gt).all(axis=1)
    return convention_episodes(metric, macc if metric == "macc" else miou, pred, gt)


def _draws(n: int, resamples: int, seed: int):
    """Blocks of resampled index arrays (b, n), the same sequence for a given seed."""
    rng = np.random.default_rng(seed)
    block = max(1, CHUNK_ELEMENTS // max(n, 1))
    done = 0
    while done < resamples:
        b = min(block, resamples - done)
        yield rng.integers(0, n, size=(b, n))
        done += b


def percentile_interval(stats: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    tail = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(stats, [tail, 100.0 - tail])
    return float(lo), float(hi)


def bootstrap_means(diff: np.ndarray, resamples: int = RESAMPLES, seed: int = SEED) -> np.ndarray:
    """The means of ``resamples`` resamples (with replacement) of ``diff`` (N,) -> (R,)."""
    diff = np.asarray(diff, dtype=np.float64)
    return np.concatenate([diff[idx].mean(axis=1) for idx in _draws(len(diff), resamples, seed)])


def paired_bootstrap(
    diff: np.ndarray, resamples: int = RESAMPLES, seed: int = SEED, level: float = LEVEL
) -> dict[str, Any]:
    """Mean of the paired differences ``diff`` (N,) and its percentile bootstrap interval."""
    stats = bootstrap_means(diff, resamples, seed)
    lo, hi = percentile_interval(stats, level)
    return {"diff": float(np.mean(diff)), "ci": [lo, hi]}


def bootstrap_statistic(
    stat: Callable[[np.ndarray | None], float],
    n: int,
    resamples: int = RESAMPLES,
    seed: int = SEED,
    level: float = LEVEL,
) -> dict[str, Any]:
    """A statistic recomputed on every resample: ``stat(idx)`` for index arrays (n,) drawn with
    replacement (``stat(None)`` is the observed value)."""
    stats = np.array([stat(row) for idx in _draws(n, resamples, seed) for row in idx])
    lo, hi = percentile_interval(stats, level)
    return {"diff": float(stat(None)), "ci": [lo, hi]}


def _align(tables: list[PlanTable], common: list[str]) -> list[PlanTable]:
    """Each table restricted to the episodes ``common``, in that order (rows pair up)."""
    out = []
    for t in tables:
        pos = {e: i for i, e in enumerate(t.episode_id)}
        idx = np.array([pos[e] for e in common], dtype=np.int64)
        out.append(
            PlanTable(
                list(common),
                [t.task_id[i] for i in idx],
                t.pred[idx],
                t.gt[idx],
                t.energy_pred[idx],
                t.energy_gt[idx],
            )
        )
    return out


def compare_tables(
    a: list[PlanTable],
    b: list[PlanTable],
    miou: str,
    macc: str,
    batch_size: int | None,
    a_seeds: list[Any] | None = None,
    b_seeds: list[Any] | None = None,
    resamples: int = RESAMPLES,
    seed: int = SEED,
    level: float = LEVEL,
) -> dict[str, Any]:
    """The paired comparison of entries A (its seeds' plan tables ``a``) and B at one horizon.

    ``a_seeds``/``b_seeds`` name each table's seed (any hashable); per-seed differences are
    reported when both lists hold the same seeds.
    """
    from geoworld_cli.evaluation.metrics import plan_metrics

    common = sorted(set.intersection(*(set(t.episode_id) for t in (*a, *b))))
    out: dict[str, Any] = {
        "episodes": len(common),
        "seeds_a": len(a),
        "seeds_b": len(b),
        "resamples": resamples,
        "level": level,
        "bootstrap_seed": seed,
        "metrics": {},
    }
    if not common:
        out["metrics"] = {k: None for k in METRICS}
        return out
    a, b = _align(a, common), _align(b, common)
    n = len(common)
    paired = (
        a_seeds is not None
        and b_seeds is not None
        and sorted(map(repr, a_seeds)) == sorted(map(repr, b_seeds))
    )

    def metric_of(t: PlanTable, k: str, idx: np.ndarray | None = None) -> float:
        pred, gt = (t.pred, t.gt) if idx is None else (t.pred[idx], t.gt[idx])
        return float(plan_metrics(pred, gt, miou=miou, batch_size=batch_size, macc=macc)[k])

    for k in METRICS:
        values_a = [episode_values(t, k, miou, macc) for t in a]
        if values_a[0] is not None:
            values_b = [episode_values(t, k, miou, macc) for t in b]
            va, vb = np.mean(values_a, axis=0), np.mean(values_b, axis=0)
            res = paired_bootstrap(va - vb, resamples, seed, level)
            if paired:  # b's seeds in a's order, so row s of both is one seed
                order = {repr(s): i for i, s in enumerate(b_seeds)}
                values_b = [values_b[order[repr(s)]] for s in a_seeds]
            res["power"] = power_summary(
                np.array(values_a), np.array(values_b), paired and len(a) > 1, level
            )
        else:

            def stat(idx: np.ndarray | None, k: str = k) -> float:
                ma = np.mean([metric_of(t, k, idx) for t in a])
                return float(ma - np.mean([metric_of(t, k, idx) for t in b]))

            res = bootstrap_statistic(stat, n, resamples, seed, level)
        res["per_seed"] = None
        if paired:
            by_b = {repr(s): t for s, t in zip(b_seeds, b, strict=True)}
            diffs = np.array(
                [
                    metric_of(t, k) - metric_of(by_b[repr(s)], k)
                    for s, t in zip(a_seeds, a, strict=True)
                ]
            )
            res["per_seed"] = {
                "mean": float(diffs.mean()),
                "std": float(diffs.std(ddof=1)) if len(diffs) > 1 else 0.0,
                "n": len(diffs),
                "values": diffs.tolist(),
            }
        res["seed_level"] = None
        if res["per_seed"] and res.get("power") and len(diffs) > 1:
            res["seed_level"] = seed_level_interval(
                diffs, res["power"]["between"], n, res["power"]["within_pair"], level
            )
        out["metrics"][k] = res
    return out
