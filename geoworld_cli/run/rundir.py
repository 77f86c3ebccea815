"""The run directory: layout, ``manifest.json``, locks, and up-to-date/stale logic.

Layout of a run (each stage owns one folder)::

    RUN/
      manifest.json        per stage: status, config hash, inputs, outputs, times, version, error
      config/<stage>.json  the resolved config of the last execution of <stage>
      extract/ sft/ grl/ plans/ eval/ landscape/   stage outputs
      .locks/              advisory locks (one per stage key, one for the manifest)

A stage may read its inputs from another run (``--from DIR``): :meth:`RunDir.find` looks for a
completed stage in this run first, then in the source run (and its own source, recursively).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from geoworld_cli import __version__
from geoworld_cli.errors import RunBusyError, RunError
from geoworld_cli.run.atomic import atomic_write_json
from geoworld_cli.run.fingerprint import MISSING, path_fingerprint
from geoworld_cli.run.provenance import code_version, keep_stale_code, recorded_input_path

MANIFEST = "manifest.json"

#: Stages in pipeline order (``status`` lists them in this order).
STAGES = ("synth", "extract", "sft", "grl", "plan", "evaluate", "landscape", "demo")


def now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


class RunDir:
    """A run directory. ``source`` is the run named by ``--from`` (read-only for this run)."""

    def __init__(
        self, root: str | os.PathLike[str], source: RunDir | None = None, create: bool = True
    ):
        self.root = Path(root)
        self.source = source
        if self.root.exists() and not self.root.is_dir():
            raise RunError(f"run directory {self.root} exists but is not a folder")
        if create:
            self.root.mkdir(parents=True, exist_ok=True)
        elif not self.root.is_dir():
            raise RunError(f"run directory {self.root} does not exist")

    # ----------------------------------------------------------------- layout
    def path(self, *parts: str) -> Path:
        return self.root.joinpath(*parts)

    def stage_dir(self, stage: str) -> Path:
        d = self.root / stage
        d.mkdir(parents=True, exist_ok=True)
        return d

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    # --------------------------------------------------------------- manifest
    def read_manifest(self) -> dict[str, Any]:
        if not self.manifest_path.exists():
            return {"version": __version__, "stages": {}}
        try:
            data = json.loads(self.manifest_path.read_text())
        except json.JSONDecodeError as e:
            raise RunError(f"{self.manifest_path}: not valid JSON ({e}); the run is damaged") from e
        data.setdefault("stages", {})
        return data

    def record(self, key: str) -> dict[str, Any] | None:
        return self.read_manifest()["stages"].get(key)

    def update_record(self, key: str, **fields: Any) -> dict[str, Any]:
        """Read-modify-write one stage record under the manifest lock."""
        with self._flock("manifest", blocking=True):
            data = self.read_manifest()
            rec = data["stages"].setdefault(key, {})
            rec.update(fields)
            data["version"] = __version__
            atomic_write_json(self.manifest_path, data)
            return rec

    def recorded_source(self) -> Path | None:
        """The ``--from`` run recorded by this run's first stage that had one (or None)."""
        source = self.read_manifest().get("source")
        return Path(source) if isinstance(source, str) and source else None

    def record_source(self, source: RunDir) -> None:
        """Remember ``source`` as this run's ``--from`` unless one is recorded already."""
        with self._flock("manifest", blocking=True):
            data = self.read_manifest()
            if not data.get("source"):
                data["source"] = str(source.root.resolve())
                atomic_write_json(self.manifest_path, data)

    # ------------------------------------------------------------------ locks
    @contextlib.contextmanager
    def _flock(self, name: str, blocking: bool) -> Iterator[None]:
        lock_dir = self.root / ".locks"
        lock_dir.mkdir(exist_ok=True)
        with open(lock_dir / f"{name}.lock", "a+") as f:
            flags = fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB)
            try:
                fcntl.flock(f.fileno(), flags)
            except BlockingIOError:
                raise RunBusyError(
                    f"run {self.root} is busy: another process is running '{name}' "
                    f"(lock {lock_dir / (name + '.lock')}); wait for it or use another --run"
                ) from None
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def stage_lock(self, key: str) -> contextlib.AbstractContextManager[None]:
        """Exclusive, non-blocking lock for one stage key; raises RunBusyError when held."""
        return self._flock(f"stage-{key}", blocking=False)

    def is_locked(self, key: str) -> bool:
        try:
            with self.stage_lock(key):
                return False
        except RunBusyError:
            return True

    # ----------------------------------------------------------- resolution
    def find(self, stage: str) -> RunDir:
        """The run (this one or a ``--from`` source) whose ``stage`` completed; else RunError."""
        run: RunDir | None = self
        searched = []
        while run is not None:
            rec = run.record(stage)
            if rec and rec.get("status") == "done":
                return run
            searched.append(str(run.root))
            run = run.source
        where = " nor in ".join(searched)
        raise RunError(
            f"stage '{stage}' has not completed in {where}; run `geoworld {stage} --run ...` "
            f"first, or point --from at a run that has it"
        )

    # ---------------------------------------------------------------- status
    def stage_state(self, key: str) -> tuple[str, str]:
        """(state, detail) of a stage: up to date / stale / failed / running / interrupted."""
        rec = self.record(key)
        if rec is None:
            return "not run", ""
        status = rec.get("status")
        if status == "running":
            if self.is_locked(key):
                return "running", f"since {rec.get('started_at', '?')}"
            return "interrupted", "killed while running; rerun resumes it"
        if status == "failed":
            return "failed", str(rec.get("error", ""))
        changed = [
            name
            for name, inp in rec.get("inputs", {}).items()
            if path_fingerprint(recorded_input_path(inp, self.root)) != inp["fingerprint"]
        ]
        if changed:
            return "stale", "inputs changed: " + ", ".join(changed)
        recorded_code = rec.get("code_version")
        if recorded_code != code_version() and not keep_stale_code():
            was = recorded_code or "not recorded"
            return "stale", f"code changed since the stage ran (code {was} -> {code_version()})"
        out_dir = self.root / rec.get("out_dir", key)
        current = path_fingerprint(out_dir)
        if current == MISSING:
            return "stale", f"outputs missing ({out_dir})"
        if current != rec.get("outputs_fingerprint"):
            return "stale", f"outputs changed since the stage ran ({out_dir})"
        return "up to date", ""
