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
