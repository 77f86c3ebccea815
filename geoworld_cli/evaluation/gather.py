"""Gather the completed plan stages of one or more runs into labelled rows.

A plan stage wrote ``plans.parquet`` (one row per episode: episode_id, video_id, task_id,
horizon, pred, gt, energy_pred, energy_gt) and ``summary.json``, whose ``identity``
(``evaluation/identity.py``) says what it is: method, checkpoint, horizon, task restriction,
prior, seeds, geometry, objective. Summaries written before ``identity`` existed are read
through their stage name ``plan.<method>-<checkpoint>-T<h>`` instead (a fallback only).

Row labels follow the paper: the run's model geometry names the model ("GeoWorld" for the
Poincaré ball, "Euclidean" for the V-JEPA 2 baseline), checkpoint ``sft`` is "SFT" and ``grl``
is "SFT+GRL" (GRL starts from the SFT checkpoint). Model-free baselines are "Random",
"Retrieval", "Oracle"; a non-CEM method that uses a checkpoint carries both, e.g.
"GeoWorld SFT (Exhaustive)"; a plan restricted to the episode's task actions adds "task", one
scored with the step prior adds "prior", e.g. "GeoWorld SFT (task, prior)"; the paper's
objective (``objective = "paper"``) adds "paper".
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
from geoworld_cli.run.artifacts import PLANS_FILE, SUMMARY_FILE, checkpoint_path
from geoworld_cli.run.rundir import RunDir

#: ``plan.<method>-<checkpoint>-T<h>``; method and checkpoint are lower-case words; a method
#: ending in ``_task`` had its candidates restricted to the episode's task, one ending in
#: ``_prior`` (after any ``_task``) scored its plans with a step-transition prior.
PLAN_KEY = re.compile(r"^plan\.(?P<method>[a-z0-9_]+)-(?P<checkpoint>[a-z0-9_]+)-T(?P<h>\d+)$")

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
    identity: dict[str, Any] = field(default_factory=dict)  # summary.json "identity" ({} if old)

    @property
    def objective(self) -> str | None:
        return self.identity.get("objective") if self.uses_model else None

    @property
    def plans_path(self) -> Path:
        return self.folder / PLANS_FILE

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
    objective: str | None = None  # "paper" / "anticollapse" for a model row (None: not recorded)


# --------------------------------------------------------------------------------- gathering
def run_name(run: RunDir) -> str:
    return run.root.name or str(run.root)


def _summary(folder: Path) -> dict[str, Any]:
    path = folder / SUMMARY_FILE
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DataError(path, None, f"not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise DataError(path, None, "expected a JSON object")
    return data


def find_plan_sets(run: RunDir, split: str = "test") -> list[PlanSet]:
    """The completed plan stages of ``split`` recorded in ``run``'s manifest, in key order.

    What each stage is comes from its summary's ``identity`` (the stage name is parsed only for
    summaries that lack it). A stage that failed or is still running is left out (its plans are
    incomplete); a completed stage whose plans.parquet has gone missing is a RunError.
    """
    found = []
    for key, rec in sorted(run.read_manifest()["stages"].items()):
        if not key.startswith("plan.") or rec.get("status") != "done":
            continue
        folder = run.path(rec.get("out_dir") or f"plans/{key[len('plan.') :]}")
        ident = _summary(folder).get("identity")
        if isinstance(ident, dict) and ident.get("split", "test") != split:
            continue
        if isinstance(ident, dict) and ident.get("method"):
            ps = PlanSet(
                run=run,
                key=key,
                method=str(ident["method"]),
                checkpoint=str(ident.get("checkpoint") or "none"),
                horizon=int(ident["horizon"]),
                folder=folder,
                geometry=ident.get("geometry"),
                restricted=bool(ident.get("restrict_to_task")),
                prior=float(ident.get("prior_weight") or 0.0) > 0,
                identity=ident,
            )
        else:
            m = PLAN_KEY.match(key)
            if m is None or split != "test":  # summaries without identity are test plans
                continue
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
        summary = plan_set.folder / SUMMARY_FILE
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
    objective: str | None = None,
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
    if objective == "paper":
        extras.append("paper")
    if restricted:
        extras.append("task")
    if prior:
        extras.append("prior")
    return f"{base} ({', '.join(extras)})" if extras else base


def build_rows(runs: list[RunDir], split: str = "test") -> list[Row]:
    """Group every completed plan stage of ``split`` in ``runs`` into labelled, ordered rows
    (one per run, method, checkpoint, geometry, objective, restriction and prior)."""
    rows: dict[tuple, Row] = {}
    for run_index, run in enumerate(runs):
        for ps in find_plan_sets(run, split):
            if ps.uses_model and ps.geometry is None:
                ps.geometry = run_geometry(run, ps)
            parts = (ps.method, ps.checkpoint, ps.geometry, ps.restricted, ps.prior, ps.objective)
            tag = str(ps.identity.get("tag") or "")
            label = row_label(*parts[:5], objective=ps.objective)
            row = rows.setdefault(
                (run_index, *parts, tag),
                Row(
                    label + (f" {{{tag}}}" if tag else ""),
                    run,
                    *parts[:5],
                    objective=ps.objective,
                ),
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
            kv[1].objective or "",
            kv[1].restricted,
            kv[1].prior,
            kv[0][0],
        ),
    )
    return [row for _, row in ordered]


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
