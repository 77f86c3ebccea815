"""Rows → table entries: each row's settings, the setting columns, seed groups, metrics.

* **Settings** of a row: the resolved configs in the manifest of its plan stage (``plan.*``)
  and, for a row over a model, of the training stages behind the checkpoint (``sft.*``, and
  ``grl.*`` for an SFT+GRL row), flattened to ``<stage>.<field>`` (nested: ``a.b.c``).
* **Setting columns**: the settings whose value differs between rows (among the rows that have
  them), less the seeds, the fields the label already shows (method, checkpoint, geometry,
  objective, task restriction, horizon) and the speed-only fields (:data:`IGNORED_FIELDS`).
* **Seed groups**: rows with the same method, checkpoint, geometry, objective, restriction,
  prior, prior proposals and settings that differ only in their seeds (:data:`SEED_FIELDS`,
  all distinct) form one entry: per horizon the mean and the sample standard deviation
  (ddof 1) over the seeds of SR / mAcc / mIoU (``sr``, ``sr_std``, ...), the per-seed values,
  ``seeds`` and ``episodes``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geoworld_cli.errors import RunError
from geoworld_cli.evaluation.gather import (
    METRICS,
    PlanTable,
    Row,
    load_plans,
    row_label,
    run_name,
)
from geoworld_cli.run.rundir import RunDir

#: Config fields that are seeds: rows that differ only in them are one seed group.
SEED_FIELDS = frozenset({"sft.seed", "grl.seed", "plan.seed"})
#: Fields that never become columns: shown by the label, the horizon columns, or speed only.
LABEL_FIELDS = frozenset(
    {"plan.method", "plan.checkpoint", "plan.restrict_to_task", "plan.horizon", "plan.label"}
)
IGNORED_FIELDS = frozenset(
    {
        "device",
        "log_every",
        "checkpoint_every",
        "nonfinite_retries",
        "max_batch",
        "sharing",
        "episode_block",
        "amp",
    }
)


@dataclass
class Group:
    """One table entry: one row, or the rows of several seeds of the same setting."""

    label: str
    members: list[Row]
    settings: dict[str, Any]  # the shared non-seed settings
    seeds: list[dict[str, Any]] = field(default_factory=list)  # per member: its seed fields

    @property
    def first(self) -> Row:
        return self.members[0]

    @property
    def run(self) -> RunDir:
        return self.first.run

    @property
    def horizons(self) -> list[int]:
        return sorted(set.intersection(*(set(m.plan_sets) for m in self.members)))


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}", v, out)
    elif isinstance(value, list):
        out[prefix] = tuple(value)
    else:
        out[prefix] = value


def _stage_config(run: RunDir, stage: str) -> dict[str, Any]:
    try:
        owner = run.find(stage)
    except RunError:
        return {}
    config = (owner.record(stage) or {}).get("config")
    return config if isinstance(config, dict) else {}


def row_settings(row: Row) -> dict[str, Any]:
    """The flattened resolved configs behind ``row`` (see the module docstring)."""
    out: dict[str, Any] = {}
    ps = row.plan_sets[min(row.plan_sets)]
    plan_config = (row.run.record(ps.key) or {}).get("config")
    if isinstance(plan_config, dict):
        _flatten("plan", {k: v for k, v in plan_config.items() if k != "horizon"}, out)
    stages = {"sft": ("sft",), "grl": ("sft", "grl")}.get(row.checkpoint, ())
    for stage in stages:
        _flatten(stage, _stage_config(row.run, stage), out)
    return out


def _is_column_candidate(key: str) -> bool:
    last = key.rsplit(".", 1)[-1]
    return (
        key not in SEED_FIELDS
        and key not in LABEL_FIELDS
        and last not in IGNORED_FIELDS
        and last not in ("geometry", "objective")
    )


def setting_columns(groups: list[Group]) -> list[str]:
    """Settings whose value differs between groups (among the groups that have them)."""
    values: dict[str, set] = {}
    for g in groups:
        for k, v in g.settings.items():
            if _is_column_candidate(k):
                values.setdefault(k, set()).add(repr(v))
    order = {"sft": 0, "grl": 1, "plan": 2}
    return sorted(
        (k for k, vs in values.items() if len(vs) > 1),
        key=lambda k: (order.get(k.split(".")[0], 3), k),
    )


def group_rows(rows: list[Row]) -> list[Group]:
    """Seed groups (see the module docstring), in the order of their first row."""
    buckets: dict[tuple, list[tuple[Row, dict[str, Any]]]] = {}
    for row in rows:
        settings = row_settings(row)
        shared = tuple(sorted((k, repr(v)) for k, v in settings.items() if k not in SEED_FIELDS))
        key = (
            row.method,
            row.checkpoint,
            row.geometry,
            row.objective,
            row.restricted,
            row.prior,
            row.proposals,
            shared,
        )
        buckets.setdefault(key, []).append((row, settings))
    groups = []
    for members in buckets.values():
        seeds = [{k: s[k] for k in sorted(SEED_FIELDS) if k in s} for _, s in members]
        distinct = len({tuple(sorted(x.items())) for x in seeds}) == len(seeds)
        parts = [members] if len(members) > 1 and distinct else [[m] for m in members]
        for part in parts:
            row, settings = part[0]
            shared = {k: v for k, v in settings.items() if k not in SEED_FIELDS}
            group = Group(row.label, [r for r, _ in part], shared)
            group.seeds = [{k: s[k] for k in sorted(SEED_FIELDS) if k in s} for _, s in part]
            groups.append(group)
    return groups


def label_groups(groups: list[Group], columns: list[str]) -> None:
    """Unique labels: the paper label, then the differing settings, then run names or paths."""
    for g in groups:
        g.label = row_label(
            g.first.method,
            g.first.checkpoint,
            g.first.geometry,
            g.first.restricted,
            g.first.prior,
            objective=g.first.objective,
            proposals=g.first.proposals,
        )
    by_label: dict[str, list[Group]] = {}
    for g in groups:
        by_label.setdefault(g.label, []).append(g)
    for same in by_label.values():
        if len(same) < 2:
            continue
        tags = [
            ", ".join(f"{c}={_short(g.settings[c])}" for c in columns if c in g.settings)
            for g in same
        ]
        if all(tags) and len(set(tags)) == len(tags):
            for g, tag in zip(same, tags, strict=True):
                g.label = f"{g.label} [{tag}]"
            continue
        names = [run_name(g.run) for g in same]
        unique = len(set(names)) == len(names)
        for g, name in zip(same, names, strict=True):
            g.label = f"{g.label} [{name if unique else g.run.root}]"


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return "/".join(_short(v) for v in value)
    return str(value)


# ----------------------------------------------------------------------------------- metrics
def compute_metrics(
    plans: PlanTable, miou: str, batch_size: int | None, macc: str = "micro"
) -> dict[str, float | int]:
    """SR / mAcc / mIoU in percent plus the episode count, via ``evaluation.metrics``."""
    from geoworld_cli.evaluation.metrics import plan_metrics

    m = plan_metrics(plans.pred, plans.gt, miou=miou, batch_size=batch_size, macc=macc)
    out: dict[str, float | int] = {}
    for name in METRICS:
        value = float(m[name])
        if not math.isfinite(value):
            raise RunError(f"metric {name} is {value} on {len(plans)} episodes (a bug in metrics)")
        out[name] = value
    out["episodes"] = len(plans)
    return out


def error_split(plans: PlanTable) -> dict[str, Any] | None:
    """Model vs search errors over the failed episodes with both energies (None if no energies).

    The planner minimises energy, so E(gt) < E(pred) means the search missed a better sequence
    (**search error**), E(gt) > E(pred) that the model scores the wrong plan better (**model
    error**); equal energies are ties. Fractions are of the failed episodes with both energies.
    Where the search minimised a score (energy + step prior: ``plans.score_pred``), the split
    compares that score, the objective the search actually had; a prior plan without scores
    (written before they were recorded) has no split.
    """
    if plans.score_pred is not None and plans.score_gt is not None:
        v_pred, v_gt = plans.score_pred, plans.score_gt
    else:
        v_pred, v_gt = plans.energy_pred, plans.energy_gt
    known = np.isfinite(v_pred) & np.isfinite(v_gt)
    if not known.any():
        return None
    failed = (plans.pred != plans.gt).any(axis=1)
    use = failed & known
    e_pred, e_gt = v_pred[use], v_gt[use]
    counts = {
        "model_error": int((e_gt > e_pred).sum()),
        "search_error": int((e_gt < e_pred).sum()),
        "tie": int((e_gt == e_pred).sum()),
    }
    return _error_entry(int(failed.sum()), int((failed & ~known).sum()), counts)


def _error_entry(failures: int, without: int, counts: dict[str, int]) -> dict[str, Any]:
    n = sum(counts.values())
    out: dict[str, Any] = {
        "failures": failures,
        "failures_with_energy": n,
        "failures_without_energy": without,
        "counts": counts,
    }
    for name, count in counts.items():
        out[name] = 100.0 * count / n if n else None
    return out


def _sum_errors(entries: list[dict[str, Any] | None]) -> dict[str, Any] | None:
    known = [e for e in entries if e is not None]
    if not known:
        return None
    counts = {k: sum(e["counts"][k] for e in known) for k in known[0]["counts"]}
    failures = sum(e["failures"] for e in known)
    return _error_entry(failures, sum(e["failures_without_energy"] for e in known), counts)


def _mean_std(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, sample std (ddof 1) and the per-seed values of each metric; episodes per seed."""
    out: dict[str, Any] = {}
    for k in METRICS:
        values = np.array([m[k] for m in per_seed], dtype=np.float64)
        out[k] = float(values.mean())
        out[f"{k}_std"] = float(values.std(ddof=1)) if len(values) > 1 else 0.0
    episodes = [int(m["episodes"]) for m in per_seed]
    out["episodes"] = episodes[0] if len(set(episodes)) == 1 else min(episodes)
    out["episodes_per_seed"] = episodes
    out["seeds"] = len(per_seed)
    out["per_seed"] = {k: [m[k] for m in per_seed] for k in METRICS}
    return out


def group_entry(
    g: Group, miou: str, batch_size: int | None, macc: str, cache: dict
) -> dict[str, Any]:
    """The JSON entry of a group (the shape ``results.json`` holds; README of evaluate)."""
    first = g.first
    entry: dict[str, Any] = {
        "label": g.label,
        "run": str(first.run.root),
        "runs": [str(m.run.root) for m in g.members],
        "method": first.method,
        "checkpoint": first.checkpoint,
        "geometry": first.geometry,
        "objective": first.objective,
        "restrict_to_task": first.restricted,
        "prior": first.prior,
        "prior_proposals": first.proposals,
        "seeds": len(g.members),
        "seed_values": g.seeds,
        "settings": {k: list(v) if isinstance(v, tuple) else v for k, v in g.settings.items()},
        "horizons": {},
        "per_task": {},
        "errors": {},
    }
    horizons = g.horizons if len(g.members) > 1 else sorted(first.plan_sets)
    for h in horizons:
        tables = [cached_plans(m.plan_sets[h], cache) for m in g.members]
        per_seed = [compute_metrics(t, miou, batch_size, macc) for t in tables]
        keys = [m.plan_sets[h].key for m in g.members]
        paths = [str(m.plan_sets[h].plans_path) for m in g.members]
        if len(g.members) == 1:
            metrics = {**per_seed[0], "plan_key": keys[0], "plans": paths[0]}
        else:
            metrics = {**_mean_std(per_seed), "plan_keys": keys, "plans": paths}
        entry["horizons"][str(h)] = metrics
        tasks = sorted(set().union(*(t.task_id for t in tables)))
        per_task = {}
        for task in tasks:
            subs = [t.subset(np.array(t.task_id) == task) for t in tables]
            ms = [compute_metrics(s, miou, batch_size, macc) for s in subs if len(s)]
            per_task[task] = ms[0] if len(ms) == 1 else _mean_std(ms)
        entry["per_task"][str(h)] = per_task
        entry["errors"][str(h)] = _sum_errors([error_split(t) for t in tables])
    return entry


def cached_plans(ps: Any, cache: dict) -> PlanTable:
    """``load_plans`` once per plan set (the table and the bootstrap read the same files)."""
    key = str(ps.plans_path)
    if key not in cache:
        cache[key] = load_plans(ps)
    return cache[key]
