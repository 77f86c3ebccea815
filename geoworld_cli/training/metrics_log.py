"""``metrics.jsonl``: the training log, one JSON object per line, appended with flush + fsync.

Train records every ``log_every`` steps (``split: "train"``: step, epoch, lr, the window means
of the losses and monitors, c, grad norm, target spread, samples/s), one validation record
per epoch and at the end (``split: "val"``) and one ``split: "init"`` record at step 0.
Reading goes through :func:`geoworld_cli.analysis.curves.read_metrics` (a line cut by a kill
is dropped), the one reader of this file.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geoworld_cli.run.atomic import atomic_write_text


class MetricsLog:
    """``metrics.jsonl``: one JSON object per line, each appended with flush + fsync."""

    def __init__(self, path: Path, enabled: bool = True):
        self.path = path
        self.enabled = enabled

    def append(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        line = json.dumps(record, sort_keys=True, allow_nan=True) + "\n"
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def records(self) -> list[dict[str, Any]]:
        """The complete, parseable lines (a line cut by a kill is dropped)."""
        from geoworld_cli.analysis.curves import read_metrics

        return read_metrics(self.path) if self.path.exists() else []

    def truncate(self, step: int) -> None:
        """Keep only records with ``step <= step`` (atomic rewrite); 0 removes the file."""
        if not self.enabled:
            return
        kept = [r for r in self.records() if r["step"] <= step]
        if not kept:
            self.path.unlink(missing_ok=True)
            return
        atomic_write_text(self.path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in kept))


@dataclass
class LogWindow:
    """The running sums behind the next train record: the steps since the last one.

    ``sums`` maps each logged quantity (``loss``, ``grad_norm``, the objective's terms and
    monitors) to its sum over the window's ``steps`` optimiser steps; ``seconds`` is the time
    spent inside those steps (no validation, no checkpoints). The trainer checkpoints it
    (:meth:`to_meta`, in the trainer state's JSON metadata), so a run resumed inside a window
    logs the same record as an uninterrupted one.
    """

    sums: dict[str, float] = field(default_factory=dict)
    steps: int = 0
    seconds: float = 0.0

    def add(self, logs: dict[str, float], seconds: float) -> None:
        """Count one optimiser step: its float logs and its duration in seconds."""
        for k, v in logs.items():
            self.sums[k] = self.sums.get(k, 0.0) + v
        self.steps += 1
        self.seconds += seconds

    def mean_loss(self) -> float:
        """The window's mean ``loss`` so far (0.0 for an empty window), for the progress bar."""
        return self.sums.get("loss", 0.0) / max(self.steps, 1)

    def record(self, batch_size: int) -> dict[str, float]:
        """The means of the logged quantities plus ``samples_per_s`` and ``ms_per_step``
        (``batch_size``: the global batch). Call only on a window holding a step."""
        elapsed = max(self.seconds, 1e-9)
        return {
            **{k: v / self.steps for k, v in self.sums.items()},
            "samples_per_s": self.steps * batch_size / elapsed,
            "ms_per_step": 1000 * elapsed / self.steps,
        }

    def to_meta(self) -> dict[str, Any]:
        """JSON-able form (floats round-trip exactly through ``json``)."""
        return {"sums": dict(self.sums), "steps": self.steps, "seconds": self.seconds}

    @classmethod
    def from_meta(cls, meta: dict[str, Any] | None) -> LogWindow:
        """Inverse of :meth:`to_meta`; None (a trainer state written before the window was
        checkpointed) gives an empty window, as those versions started one on resume."""
        if meta is None:
            return cls()
        sums = {str(k): float(v) for k, v in meta["sums"].items()}
        return cls(sums, int(meta["steps"]), float(meta["seconds"]))
