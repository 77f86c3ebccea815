"""Gather plan stages from one or more runs and build the paper's results table.

A plan stage ``plan.<method>-<checkpoint>-T<h>`` wrote ``plans.parquet`` (one row per test
episode: episode_id, video_id, task_id, horizon, pred, gt, energy_pred, energy_gt). This module
turns those into *rows* (one per method × checkpoint × model geometry × run) with SR / mAcc /
mIoU per horizon, a per-task breakdown, and a model-vs-search error split, and renders them as
Markdown and JSON.

Row labels follow the paper: the run's model geometry names the model ("GeoWorld" for the
Poincaré ball, "Euclidean" for the V-JEPA 2 baseline), checkpoint ``sft`` is "SFT" and ``grl``
is "SFT+GRL" (GRL starts from the SFT checkpoint). Model-free baselines are "Random",
"Retrieval", "Oracle"; a non-CEM method that uses a checkpoint carries both, e.g.
"GeoWorld SFT (Exhaustive)", and a plan restricted to the episode's task actions (stage label
``<method>_task``) adds "task", e.g. "GeoWorld SFT (task)", and a CEM plan scored with the
train-split step-transition prior (stage label ``<method>_prior`` or ``<method>_task_prior``)
adds "prior", e.g. "GeoWorld SFT+GRL (prior)", "GeoWorld SFT (task, prior)". A label that
occurs in several runs gets the run name appended.

Model vs search error, over the *failed* episodes (pred != gt) whose two energies are known:
the planner minimises energy, so E(gt) < E(pred) means a better sequence existed under the model
and the search missed it (**search error**), while E(gt) > E(pred) means the model itself scores
the wrong plan better than the truth (**model error**); equal energies are counted as ties.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geoworld_cli.errors import DataError, RunError
from geoworld_cli.run.rundir import RunDir

#: ``plan.<method>-<checkpoint>-T<h>``; method and checkpoint are lower-case words; a method
#: ending in ``_task`` had its candidates restricted to the episode's task, one ending in
#: ``_prior`` (after any ``_task``) scored its plans with a step-transition prior.
PLAN_KEY = re.compile(r"^plan\.(?P<method>[a-z0-9_]+)-(?P<checkpoint>[a-z0-9_]+)-T(?P<h>\d+)$")

#: The model file the sft and grl stages write (``training/trainer.py`` MODEL_FILE).
MODEL_FILE = "model.safetensors"

TASK_SUFFIX = "_task"
PRIOR_SUFFIX = "_prior"

PLAN_COLUMNS = ("episode_id", "task_id", "horizon", "pred", "gt", "energy_pred", "energy_gt")
METRICS = ("sr", "macc", "miou")
METRIC_NAMES = {"sr": "SR", "macc": "mAcc", "miou": "mIoU"}

METHOD_NAMES = {
    "random": "Random",
    "retrieval": "Retrieval",
    "oracle": "Oracle",
    "exhaustive": "Exhaustive",
    "cem": "CEM",
}
CHECKPOINT_NAMES = {"sft": "SFT", "grl": "SFT+GRL"}
GEOMETRY_NAMES = {"hyperbolic": "GeoWorld", "euclidean": "Euclidean"}
MIOU_DESCRIPTIONS = {
    "sequence": "per-sequence set IoU (PDPP MIoU2)",
    "batch": "batch-level set IoU (PDPP MIoU1)",
    "cumulative": "cumulative never-cleared set IoU (SCHEMA / ViterbiPlanNet)",
    "bitwise": "bitwise integer IoU (P3IV acc_iou)",
}

MACC_DESCRIPTIONS = {
    "micro": "micro per-step accuracy",
    "macro_precision": "macro-averaged precision over classes (P3IV)",
}

# Row order as in the paper: baselines, then the models (Euclidean before GeoWorld, SFT before
# SFT+GRL), then other searches over a model, then the oracle.
_METHOD_RANK = {"random": 0, "retrieval": 1, "cem": 2, "exhaustive": 3, "oracle": 4}
_GEOMETRY_RANK = {None: 0, "euclidean": 1, "hyperbolic": 2}
_CHECKPOINT_RANK = {"none": 0, "sft": 1, "grl": 2}


@dataclass
class PlanSet:
    """One completed plan stage of one run."""

    run: RunDir
    key: str  # manifest key, e.g. "plan.cem-sft-T3"
    method: str
    checkpoint: str  # "sft" | "grl" | "none"
    horizon: int
    folder: Path  # RUN/plans/<method>-<checkpoint>-T<h>
    geometry: str | None = None  # "hyperbolic" | "euclidean" | None (no model involved)
    restricted: bool = False  # candidates restricted to the episode's task (label "<m>_task")
    prior: bool = False  # CEM score with the step prior (label "<m>_prior" / "<m>_task_prior")

    @property
    def plans_path(self) -> Path:
        return self.folder / "plans.parquet"

    @property
    def uses_model(self) -> bool:
        return self.checkpoint != "none"


@dataclass
class PlanTable:
    """A plans.parquet in memory. pred, gt: (N, T) int64; energies: (N,) float64, NaN = null."""

    episode_id: list[str]
    task_id: list[str]
    pred: np.ndarray
    gt: np.ndarray
    energy_pred: np.ndarray
    energy_gt: np.ndarray

    def __len__(self) -> int:
        return len(self.episode_id)

    def subset(self, mask: np.ndarray) -> PlanTable:
        idx = np.flatnonzero(mask)
        return PlanTable(
            [self.episode_id[i] for i in idx],
            [self.task_id[i] for i in idx],
            self.pred[idx],
            self.gt[idx],
            self.energy_pred[idx],
            self.energy_gt[idx],
        )


@dataclass
class Row:
    """One table row: a method × checkpoint × geometry of one run, over its horizons."""

    label: str
    run: RunDir
    method: str
    checkpoint: str
    geometry: str | None
    restricted: bool = False
    prior: bool = False
    plan_sets: dict[int, PlanSet] = field(default_factory=dict)  # horizon -> plan set


# --------------------------------------------------------------------------------- gathering
def run_name(run: RunDir) -> str:
    return run.root.name or str(run.root)


def find_plan_sets(run: RunDir) -> list[PlanSet]:
    """The completed plan stages recorded in ``run``'s manifest, in key order.

    A stage that failed or is still running is left out (its plans are incomplete); a completed
    stage whose plans.parquet has gone missing is a RunError (the run is damaged).
    """
    found = []
    for key, rec in sorted(run.read_manifest()["stages"].items()):
        m = PLAN_KEY.match(key)
        if m is None or rec.get("status") != "done":
            continue
        folder = run.path(rec.get("out_dir") or f"plans/{key[len('plan.') :]}")
        method = m["method"]
        prior = method.endswith(PRIOR_SUFFIX)
        if prior:
            method = method[: -len(PRIOR_SUFFIX)]
        restricted = method.endswith(TASK_SUFFIX)
        ps = PlanSet(
            run=run,
            key=key,
            method=method[: -len(TASK_SUFFIX)] if restricted else method,
            checkpoint=m["checkpoint"],
            horizon=int(m["h"]),
            folder=folder,
            restricted=restricted,
            prior=prior,
        )
        if not ps.plans_path.is_file():
            raise RunError(
                f"{run.manifest_path}: stage '{key}' is recorded as done but {ps.plans_path} is "
                f"missing; rerun `geoworld plan --run {run.root} --force`"
            )
        found.append(ps)
    return found


def run_geometry(run: RunDir, plan_set: PlanSet | None = None) -> str:
    """The model geometry of a run: "hyperbolic" or "euclidean".

    Looked up, cheapest first, in the plan's ``summary.json`` (key ``geometry``), the plan
    stage's recorded config, the recorded config of the run's sft/grl stage (also through
    ``--from`` sources), and finally the checkpoint itself.
    """
    candidates: list[tuple[str, Any]] = []
    if plan_set is not None:
        summary = plan_set.folder / "summary.json"
        if summary.is_file():
            try:
                candidates.append((str(summary), json.loads(summary.read_text()).get("geometry")))
            except (json.JSONDecodeError, AttributeError) as e:
                raise DataError(summary, None, f"not a JSON object ({e})") from e
        rec = run.record(plan_set.key) or {}
        candidates.append((f"manifest {plan_set.key}", _config_geometry(rec.get("config"))))
    for stage in ("grl", "sft"):
        try:
            owner = run.find(stage)
        except RunError:
            continue
        rec = owner.record(stage) or {}
        candidates.append((f"{owner.manifest_path} [{stage}]", _config_geometry(rec.get("config"))))
    for where, value in candidates:
        if value is None:
            continue
        if value not in GEOMETRY_NAMES:
            raise DataError(
                where, "geometry", f"got {value!r}, expected 'hyperbolic' or 'euclidean'"
            )
        return value
    return _checkpoint_geometry(run)


def _config_geometry(config: Any) -> Any:
    """``geometry`` of a recorded stage config, at the top level or under ``model``."""
    if not isinstance(config, dict):
        return None
    if config.get("geometry") is not None:
        return config["geometry"]
    model = config.get("model")
    return model.get("geometry") if isinstance(model, dict) else None


def checkpoint_path(run: RunDir, stage: str) -> Path | None:
    """``RUN/<stage>/model.safetensors`` of the run where ``stage`` completed (this run or its
    --from source), or None when the stage has not completed or left no model file."""
    try:
        owner = run.find(stage)
    except RunError:
        return None
    path = owner.path(stage, MODEL_FILE)
    return path if path.is_file() else None


def _checkpoint_geometry(run: RunDir) -> str:
    from geoworld_cli.models.checkpoint import read_model_config

    for stage in ("grl", "sft"):
        path = checkpoint_path(run, stage)
        if path is not None:
            return read_model_config(path).geometry  # reads the header only
    raise RunError(
        f"cannot tell the model geometry of run {run.root}: no sft/grl stage records a "
        "'geometry' and no checkpoint was found; train the model in this run (or --from)"
    )


def row_label(
    method: str,
    checkpoint: str,
    geometry: str | None,
    restricted: bool = False,
    prior: bool = False,
) -> str:
    """Paper-style label, e.g. ("cem", "grl", "hyperbolic") -> "GeoWorld SFT+GRL".

    A non-CEM search over a model names the method, a task-restricted plan says so:
    ("exhaustive", "sft", "euclidean", True) -> "Euclidean SFT (Exhaustive, task)", and so does
    a plan with the step prior: ("cem", "grl", "hyperbolic", prior=True) ->
    "GeoWorld SFT+GRL (prior)".
    """
    method_name = METHOD_NAMES.get(method, method.capitalize())
    extras = []
    if checkpoint == "none":
        base = method_name
    else:
        ckpt = CHECKPOINT_NAMES.get(checkpoint, checkpoint.upper())
        base = f"{GEOMETRY_NAMES[geometry]} {ckpt}"
        if method != "cem":
            extras.append(method_name)
    if restricted:
        extras.append("task")
    if prior:
        extras.append("prior")
    return f"{base} ({', '.join(extras)})" if extras else base


def build_rows(runs: list[RunDir]) -> list[Row]:
    """Group every completed plan stage of ``runs`` into labelled, ordered rows."""
    rows: dict[tuple[int, str, str, str | None, bool, bool], Row] = {}
    for run_index, run in enumerate(runs):
        for ps in find_plan_sets(run):
            if ps.uses_model:
                ps.geometry = run_geometry(run, ps)
            label = row_label(ps.method, ps.checkpoint, ps.geometry, ps.restricted, ps.prior)
            key = (run_index, ps.method, ps.checkpoint, ps.geometry, ps.restricted, ps.prior)
            row = rows.setdefault(
                key,
                Row(label, run, ps.method, ps.checkpoint, ps.geometry, ps.restricted, ps.prior),
            )
            row.plan_sets[ps.horizon] = ps
    ordered = sorted(
        rows.items(),
        key=lambda kv: (
            _METHOD_RANK.get(kv[1].method, 5),
            kv[1].method,
            _GEOMETRY_RANK.get(kv[1].geometry, 3),
            _CHECKPOINT_RANK.get(kv[1].checkpoint, 3),
            kv[1].checkpoint,
            kv[1].restricted,
            kv[1].prior,
            kv[0][0],
        ),
    )
    out = [row for _, row in ordered]
    _disambiguate(out)
    return out


def _disambiguate(rows: list[Row]) -> None:
    """Append the run name to labels that occur in several runs (the full path if names clash)."""
    by_label: dict[str, list[Row]] = {}
    for row in rows:
        by_label.setdefault(row.label, []).append(row)
    for same in by_label.values():
        if len(same) < 2:
            continue
        names = [run_name(r.run) for r in same]
        unique = len(set(names)) == len(names)
        for row, name in zip(same, names, strict=True):
            row.label = f"{row.label} [{name if unique else row.run.root}]"


# ----------------------------------------------------------------------------------- loading
def load_plans(ps: PlanSet) -> PlanTable:
    """Read and check a plans.parquet: every pred/gt has ``horizon`` ids, energies are numbers."""
    import pyarrow.parquet as pq

    path = ps.plans_path
    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises several types for a damaged file
        raise DataError(path, None, f"cannot read Parquet ({e})") from e
    missing = [c for c in PLAN_COLUMNS if c not in table.column_names]
    if missing:
        raise DataError(
            path, None, f"missing column(s) {', '.join(missing)}; expected {PLAN_COLUMNS}"
        )
    cols = table.select(list(PLAN_COLUMNS)).to_pydict()
    n = table.num_rows
    if n == 0:
        raise DataError(path, None, "no episodes (0 rows)")
    horizon = ps.horizon
    pred = np.empty((n, horizon), dtype=np.int64)
    gt = np.empty((n, horizon), dtype=np.int64)
    for i in range(n):
        if cols["horizon"][i] != horizon:
            raise DataError(
                path, f"row {i}", f"horizon {cols['horizon'][i]} but the stage is T{horizon}"
            )
        for name, dest in (("pred", pred), ("gt", gt)):
            seq = cols[name][i]
            if seq is None or len(seq) != horizon or any(a is None for a in seq):
                raise DataError(
                    path, f"row {i} column {name}", f"got {seq!r}, expected {horizon} ids"
                )
            dest[i] = seq
    episode_ids = [str(e) for e in cols["episode_id"]]
    if len(set(episode_ids)) != n:
        raise DataError(path, "episode_id", "episode ids are not unique")
    return PlanTable(
        episode_id=episode_ids,
        task_id=[str(t) for t in cols["task_id"]],
        pred=pred,
        gt=gt,
        energy_pred=_float_column(cols["energy_pred"]),
        energy_gt=_float_column(cols["energy_gt"]),
    )


def _float_column(values: list[Any]) -> np.ndarray:
    return np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)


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

    Fractions are of the failed episodes that have both energies and sum to 1; the counts and
    the number of failed episodes lacking an energy are reported as well.
    """
    known = np.isfinite(plans.energy_pred) & np.isfinite(plans.energy_gt)
    if not known.any():
        return None
    failed = (plans.pred != plans.gt).any(axis=1)
    use = failed & known
    e_pred, e_gt = plans.energy_pred[use], plans.energy_gt[use]
    n = int(use.sum())
    counts = {
        "model_error": int((e_gt > e_pred).sum()),
        "search_error": int((e_gt < e_pred).sum()),
        "tie": int((e_gt == e_pred).sum()),
    }
    out: dict[str, Any] = {
        "failures": int(failed.sum()),
        "failures_with_energy": n,
        "failures_without_energy": int((failed & ~known).sum()),
        "counts": counts,
    }
    for name, count in counts.items():
        out[name] = 100.0 * count / n if n else None
    return out


def build_report(
    runs: list[RunDir],
    miou: str = "sequence",
    batch_size: int | None = None,
    macc: str = "micro",
) -> dict[str, Any]:
    """The whole evaluation as a JSON-able dict (what ``results.json`` holds)."""
    rows = build_rows(runs)
    if not rows:
        names = ", ".join(str(r.root) for r in runs)
        raise RunError(f"no completed plan stage in {names}; run `geoworld plan` first")
    horizons = sorted({h for row in rows for h in row.plan_sets})
    out_rows = []
    for row in rows:
        entry: dict[str, Any] = {
            "label": row.label,
            "run": str(row.run.root),
            "method": row.method,
            "checkpoint": row.checkpoint,
            "geometry": row.geometry,
            "restrict_to_task": row.restricted,
            "prior": row.prior,
            "horizons": {},
            "per_task": {},
            "errors": {},
        }
        for h, ps in sorted(row.plan_sets.items()):
            plans = load_plans(ps)
            metrics = compute_metrics(plans, miou, batch_size, macc)
            metrics["plan_key"] = ps.key
            metrics["plans"] = str(ps.plans_path)
            entry["horizons"][str(h)] = metrics
            tasks = np.array(plans.task_id)
            entry["per_task"][str(h)] = {
                task: compute_metrics(plans.subset(tasks == task), miou, batch_size, macc)
                for task in sorted(set(plans.task_id))
            }
            entry["errors"][str(h)] = error_split(plans)
        out_rows.append(entry)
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
        "rows": out_rows,
    }


# ---------------------------------------------------------------------------------- markdown
def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}"


def render_markdown(report: dict[str, Any]) -> str:
    """results.md: the main table (T=h SR | mAcc | mIoU per horizon), errors, per-task tables."""
    horizons = report["horizons"]
    rows = report["rows"]
    lines = ["# Procedure planning results", ""]
    mode = report["miou_mode"]
    bs = f", batch size {report['batch_size']}" if report.get("batch_size") else ""
    lines.append(
        f"SR, mAcc and mIoU in percent; mIoU = {report['miou_description']} "
        f"(`--miou {mode}`{bs}); mAcc = {report['macc_description']} "
        f"(`--macc {report['macc_mode']}`)."
    )
    lines.append("")
    header = ["Method"]
    for h in horizons:
        header += [f"T={h} SR", "mAcc", "mIoU"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" + "---:|" * (3 * len(horizons)))
    for row in rows:
        cells = [row["label"]]
        for h in horizons:
            m = row["horizons"].get(str(h))
            cells += [_fmt(m[k]) if m else "–" for k in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Episodes: " + "; ".join(_episode_note(rows, h) for h in horizons) + ".")

    err_rows = [
        (row["label"], h, e)
        for row in rows
        for h in horizons
        if (e := row["errors"].get(str(h))) is not None
    ]
    if err_rows:
        lines += [
            "",
            "## Model vs search errors",
            "",
            "Over failed episodes with both energies: search error = the ground truth has lower "
            "energy than the plan (the search missed it); model error = the ground truth has "
            "higher energy (the model prefers the wrong plan). Percent of those episodes.",
            "",
            "| Method | T | failed | with energy | model error | search error | tie |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for label, h, e in err_rows:
            lines.append(
                f"| {label} | {h} | {e['failures']} | {e['failures_with_energy']} | "
                f"{_fmt(e['model_error'])} | {_fmt(e['search_error'])} | {_fmt(e['tie'])} |"
            )

    lines += ["", "## Per task", "", "| Method | T | task | episodes | SR | mAcc | mIoU |"]
    lines.append("|---|---:|---|---:|---:|---:|---:|")
    for row in rows:
        for h in horizons:
            for task, m in row["per_task"].get(str(h), {}).items():
                cells = [row["label"], str(h), task, str(m["episodes"])]
                cells += [_fmt(m[k]) for k in METRICS]
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _episode_note(rows: list[dict[str, Any]], h: int) -> str:
    counts = {
        row["label"]: row["horizons"][str(h)]["episodes"]
        for row in rows
        if str(h) in row["horizons"]
    }
    distinct = sorted(set(counts.values()))
    if len(distinct) == 1:
        return f"T={h}: {distinct[0]}"
    return f"T={h}: " + ", ".join(f"{label} {n}" for label, n in counts.items())
