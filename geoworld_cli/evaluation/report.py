"""The results report of ``geoworld evaluate``: rows, seed groups, comparisons, Markdown/JSON.

The work is split by job: ``gather.py`` (plan stages → labelled rows), ``aggregate.py``
(settings, setting columns, seed groups, metrics), ``bootstrap.py`` (paired bootstrap
intervals), ``render.py`` (Markdown). This module builds the whole report and re-exports the
names other modules use.

``results.json``::

    {"miou_mode", "miou_description", "batch_size", "macc_mode", "macc_description",
     "horizons": [3, 4], "metrics": ["sr", "macc", "miou"], "units": "percent",
     "runs": [{"name", "path"}], "setting_columns": ["sft.lam", ...],
     "bootstrap": {"resamples": 10000, "seed": 0, "level": 0.95},
     "rows": [<entry>], "comparisons": [<comparison>], "bounds": <bounds.table_bounds>}

An entry (``aggregate.group_entry``) has ``label``, ``run`` (its first run), ``runs``,
``method``, ``checkpoint``, ``geometry``, ``objective``, ``restrict_to_task``, ``prior``,
``seeds`` (how many), ``seed_values`` (per seed: ``{"sft.seed": 0, "plan.seed": 0}``),
``settings`` (all non-seed settings), ``horizons`` {"3": metrics}, ``per_task``, ``errors``.
Metrics of a one-seed entry: ``sr``, ``macc``, ``miou``, ``episodes``, ``plan_key``, ``plans``;
of a seed group: ``sr``/``macc``/``miou`` (means), ``sr_std``/``macc_std``/``miou_std``
(ddof 1), ``seeds``, ``episodes`` (per seed), ``episodes_per_seed``, ``per_seed``
{"sr": [...], ...}, ``plan_keys``, ``plans``. A comparison: ``a``, ``b`` (labels),
``horizon``, ``default`` (true for the automatic hyperbolic − Euclidean pairs), ``episodes``
(common), ``seeds_a``, ``seeds_b``, ``resamples``, ``level``, ``bootstrap_seed``, ``metrics``
{"sr": {"diff", "ci": [lo, hi], "per_seed": {"mean", "std", "n", "values"} | null, "power"
(per-episode metrics), "seed_level": {"diff", "ci", "half_width", "df", "seeds", "seed_var",
"seed_var_observed", "floored", "seeds_for"} | null (paired seeds, at least 2)}, ...}.
"""

from __future__ import annotations

from typing import Any

from geoworld_cli.errors import ConfigError, RunError
from geoworld_cli.evaluation.aggregate import (
    Group,
    cached_plans,
    compute_metrics,
    error_split,
    group_entry,
    group_rows,
    label_groups,
    setting_columns,
)
from geoworld_cli.evaluation.bootstrap import LEVEL, RESAMPLES, SEED, compare_tables
from geoworld_cli.evaluation.bounds import table_bounds
from geoworld_cli.evaluation.gather import (
    CHECKPOINT_NAMES,
    GEOMETRY_NAMES,
    MACC_DESCRIPTIONS,
    METRICS,
    MIOU_DESCRIPTIONS,
    PlanSet,
    PlanTable,
    Row,
    build_rows,
    find_plan_sets,
    load_plans,
    row_label,
    run_name,
)
from geoworld_cli.evaluation.render import render_markdown
from geoworld_cli.geometry.registry import GEOMETRIES
from geoworld_cli.progress import NULL_PROGRESS, Progress
from geoworld_cli.run.artifacts import checkpoint_path
from geoworld_cli.run.rundir import RunDir

__all__ = [
    "CHECKPOINT_NAMES",
    "GEOMETRY_NAMES",
    "METRICS",
    "PlanSet",
    "PlanTable",
    "Row",
    "build_report",
    "build_rows",
    "checkpoint_path",
    "compute_metrics",
    "error_split",
    "find_plan_sets",
    "load_plans",
    "render_markdown",
    "resolve_selector",
    "row_label",
    "run_name",
]


def resolve_selector(groups: list[Group], selector: str) -> Group:
    """A row by its label as printed (exact, or case-insensitive when that is unique) or by its
    1-based position in the table (``3`` or ``#3``)."""
    text = selector.strip()
    number = text[1:] if text.startswith("#") else text
    if number.isdigit():
        i = int(number)
        if 1 <= i <= len(groups):
            return groups[i - 1]
        raise ConfigError(f"--compare {selector!r}: the table has rows 1..{len(groups)}")
    exact = [g for g in groups if g.label == text]
    if len(exact) == 1:
        return exact[0]
    folded = [g for g in groups if g.label.lower() == text.lower()]
    if len(folded) == 1:
        return folded[0]
    labels = "; ".join(g.label for g in groups)
    raise ConfigError(f"--compare {selector!r}: no row has this label (rows: {labels})")


def default_pairs(groups: list[Group]) -> list[tuple[Group, Group]]:
    """Each geometry − its registry baseline (hyperbolic − Euclidean, Lorentz − Euclidean):
    entries alike in all but the geometry, one of each."""
    buckets: dict[tuple, dict[str, list[Group]]] = {}
    for g in groups:
        if g.first.geometry not in GEOMETRIES:
            continue
        shared = tuple(
            sorted(
                (k, repr(v)) for k, v in g.settings.items() if k.rsplit(".", 1)[-1] != "geometry"
            )
        )
        f = g.first
        key = (f.method, f.checkpoint, f.objective, f.restricted, f.prior, f.proposals, shared)
        buckets.setdefault(key, {}).setdefault(f.geometry, []).append(g)
    pairs = []
    for by_geometry in buckets.values():
        for name, spec in GEOMETRIES.items():
            if spec.baseline is None:
                continue
            a, b = by_geometry.get(name, []), by_geometry.get(spec.baseline, [])
            if len(a) == 1 and len(b) == 1:
                pairs.append((a[0], b[0]))
    return pairs


def _training_seeds(a: Group, b: Group) -> tuple[list[Any], list[Any]]:
    """Each member's seeds, as the pairing of A's and B's members reads them: on the seed
    fields both rows record (an SFT row has no ``grl.seed``, so its SFT+GRL continuation pairs
    with it by the SFT and plan seeds), where that still tells every member of each row apart;
    else on all of each row's fields (which pairs nothing when the rows record different ones)."""
    common = set.intersection(*(set(s) for s in (*a.seeds, *b.seeds)))
    on = [[tuple((k, s[k]) for k in sorted(common)) for s in g.seeds] for g in (a, b)]
    if common and all(len(set(x)) == len(x) for x in on):
        return on[0], on[1]
    return [tuple(sorted(s.items())) for s in a.seeds], [tuple(sorted(s.items())) for s in b.seeds]


def compare_groups(
    a: Group, b: Group, miou: str, macc: str, batch_size: int | None, cache: dict, **kw: Any
) -> list[dict[str, Any]]:
    """One comparison per horizon both entries planned."""
    out = []
    for h in sorted(set(a.horizons) & set(b.horizons)):
        ta = [cached_plans(m.plan_sets[h], cache) for m in a.members]
        tb = [cached_plans(m.plan_sets[h], cache) for m in b.members]
        res = compare_tables(ta, tb, miou, macc, batch_size, *_training_seeds(a, b), **kw)
        out.append({"a": a.label, "b": b.label, "horizon": h, **res})
    return out


def build_report(
    runs: list[RunDir],
    miou: str = "sequence",
    batch_size: int | None = None,
    macc: str = "micro",
    compare: list[tuple[str, str]] | None = None,
    default_compare: bool = True,
    resamples: int = RESAMPLES,
    bootstrap_seed: int = SEED,
    split: str = "test",
    progress: Progress = NULL_PROGRESS,
) -> dict[str, Any]:
    """The whole evaluation of the ``split`` plans as a JSON-able dict (``results.json``);
    ``progress`` counts the rows, then the comparisons (bootstrapped)."""
    rows = build_rows(runs, split)
    if not rows:
        names = ", ".join(str(r.root) for r in runs)
        raise RunError(
            f"no completed plan stage of split '{split}' in {names}; run `geoworld plan` first"
        )
    groups = group_rows(rows)
    columns = setting_columns(groups)
    label_groups(groups, columns)
    cache: dict = {}
    with progress.task("evaluate rows", len(groups), unit="rows") as task:
        entries = []
        for g in groups:
            entries.append(group_entry(g, miou, batch_size, macc, cache))
            task.advance()
    horizons = sorted({int(h) for e in entries for h in e["horizons"]})
    kw = {"resamples": resamples, "seed": bootstrap_seed, "level": LEVEL}
    comparisons = []
    pairs = [(resolve_selector(groups, a), resolve_selector(groups, b)) for a, b in compare or []]
    for a, b in pairs:
        if a is b:
            raise ConfigError(f"--compare: both selectors name the row {a.label!r}")
    todo = [(a, b, False) for a, b in pairs]
    if default_compare:
        requested = {(id(a), id(b)) for a, b in pairs}
        todo += [(a, b, True) for a, b in default_pairs(groups) if (id(a), id(b)) not in requested]
    with progress.task("evaluate comparisons", len(todo), unit="pairs") as task:
        for a, b, default in todo:
            for c in compare_groups(a, b, miou, macc, batch_size, cache, **kw):
                comparisons.append({**c, "default": default})
            task.advance()
    return {
        "miou_mode": miou,
        "miou_description": MIOU_DESCRIPTIONS.get(miou, miou),
        "batch_size": batch_size,
        "macc_mode": macc,
        "macc_description": MACC_DESCRIPTIONS.get(macc, macc),
        "horizons": horizons,
        "metrics": list(METRICS),
        "units": "percent",
        "runs": [{"name": run_name(r), "path": str(r.root)} for r in runs],
        "setting_columns": columns,
        "bootstrap": {"resamples": resamples, "seed": bootstrap_seed, "level": LEVEL},
        "rows": entries,
        "comparisons": comparisons,
        "bounds": table_bounds(groups, entries, horizons),
    }
