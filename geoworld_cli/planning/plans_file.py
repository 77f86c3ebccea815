"""``plans.parquet``: the plans of one plan stage, one row per episode.

Columns: episode_id, video_id, task_id, horizon, pred (list<int32>), gt (list<int32>),
energy_pred, energy_gt (float64; null for methods without a model), then method-specific
columns (exhaustive: ``sequences`` searched; oracle: ``valid_sequences`` = number of length-T
sequences reaching the true goal, ``reached``; retrieval: ``retrieved`` episode id,
``retrieval_distance``; CEM with a step prior: ``score_pred``, ``score_gt`` = the score the
search minimised, energy + weight · d(s1, goal) · prior cost, of the plan and of the ground
truth). The schema metadata key ``geoworld`` holds a JSON object: the stage
key, its config, its ``identity`` (``evaluation/identity.py``) and the planner's information.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from geoworld_cli.run import atomic_path


def write_plans(
    path: Path,
    episodes: Sequence,
    pred: Tensor,
    gt: Tensor,
    energy_pred: Tensor | None,
    energy_gt: Tensor | None,
    extra: dict[str, Any],
    meta: dict[str, Any],
) -> None:
    """Write ``plans.parquet`` atomically (columns in the module docstring).

    pred, gt: (E, T) int64; energies: (E,) float, every value finite (FloatingPointError
    otherwise); extra: column name -> (E,) tensor or list; meta: the JSON metadata.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(episodes)

    def energy_col(e: Tensor | None) -> pa.Array:
        if e is None:
            return pa.nulls(n, pa.float64())
        vals = e.double().tolist()
        if not all(math.isfinite(v) for v in vals):
            raise FloatingPointError(f"non-finite energy in the plans of {path}")
        return pa.array(vals, pa.float64())

    cols: dict[str, pa.Array] = {
        "episode_id": pa.array([e.episode_id for e in episodes], pa.string()),
        "video_id": pa.array([e.video_id for e in episodes], pa.string()),
        "task_id": pa.array([e.task_id for e in episodes], pa.string()),
        "horizon": pa.array([e.horizon for e in episodes], pa.int32()),
        "pred": pa.array(pred.tolist(), pa.list_(pa.int32())),
        "gt": pa.array(gt.tolist(), pa.list_(pa.int32())),
        "energy_pred": energy_col(energy_pred),
        "energy_gt": energy_col(energy_gt),
    }
    for name, col in extra.items():
        if isinstance(col, Tensor):
            if col.dtype == torch.bool:
                cols[name] = pa.array(col.tolist(), pa.bool_())
            elif col.is_floating_point():
                cols[name] = pa.array(col.double().tolist(), pa.float64())
            else:
                cols[name] = pa.array(col.tolist(), pa.int64())
        else:
            cols[name] = pa.array(list(col))
    table = pa.table(cols)
    blob = json.dumps(meta, sort_keys=True, default=str).encode()
    table = table.replace_schema_metadata({b"geoworld": blob})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_plans(path: Path) -> dict[str, Any]:
    """A plans.parquet as ``{column: list}`` plus ``meta`` (the JSON metadata)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    out: dict[str, Any] = table.to_pydict()
    raw = (table.schema.metadata or {}).get(b"geoworld")
    out["meta"] = json.loads(raw) if raw else {}
    return out
