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
import errno
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from geoworld_cli import __version__
from geoworld_cli.errors import RunBusyError, RunError, path_text
from geoworld_cli.run.artifacts import MANIFEST_FILE
from geoworld_cli.run.atomic import atomic_write_json
from geoworld_cli.run.fingerprint import MISSING, path_fingerprint
from geoworld_cli.run.provenance import code_version, keep_stale_code, recorded_input_path

#: errno values meaning "this run directory cannot be written" (not "the disk is full").
READ_ONLY_ERRNOS = (errno.EROFS, errno.EACCES, errno.EPERM)

#: Stages in pipeline order (``status`` lists them in this order).
STAGES = ("synth", "extract", "sft", "grl", "plan", "evaluate", "landscape", "demo")


def now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


#: Types of the record fields that status and the up-to-date check read.
_RECORD_FIELDS: dict[str, tuple[type, ...]] = {
    "status": (str,),
    "config_hash": (str,),
    "outputs_fingerprint": (str,),
    "out_dir": (str,),
    "inputs": (dict,),
    "outputs": (list,),
    "result": (dict,),
    "started_at": (str,),
    "ended_at": (str,),
    "duration_s": (int, float),
    "peak_rss_mb": (int, float),
    "peak_rss_scope": (str,),
    "error": (str,),
}


def check_manifest_shape(data: dict[str, Any], damaged: Any) -> None:
    """Raise ``damaged(why)`` unless ``data`` is a manifest the run can read.

    Shape: ``{"stages": {key: record}}``; a record is an object whose known fields have the
    types in ``_RECORD_FIELDS`` (null allowed), and whose ``inputs`` map names to
    ``{"path": str, "fingerprint": str}``.
    """
    stages = data["stages"]
    if not isinstance(stages, dict):
        raise damaged(f"'stages' must be an object, got {type(stages).__name__}")
    for key, rec in stages.items():
        if not isinstance(rec, dict):
            raise damaged(f"stage '{key}' must be an object, got {type(rec).__name__}")
        for name, types in _RECORD_FIELDS.items():
            value = rec.get(name)
            if value is not None and (not isinstance(value, types) or isinstance(value, bool)):
                raise damaged(f"stages.{key}.{name} has the wrong type ({type(value).__name__})")
        for name, inp in (rec.get("inputs") or {}).items():
            ok = isinstance(inp, dict) and all(
                isinstance(inp.get(k), str) for k in ("path", "fingerprint")
            )
            if not ok:
                raise damaged(f"stages.{key}.inputs.{name} must be {{path, fingerprint}}")


class RunDir:
    """A run directory. ``source`` is the run named by ``--from`` (read-only for this run)."""

    def __init__(
        self, root: str | os.PathLike[str], source: RunDir | None = None, create: bool = True
    ):
        self.root = Path(root)
        self.source = source
        self.read_only = False  # set once a lock could not be created (read-only run)
        if path_text(self.root.absolute()) != str(self.root.absolute()):
            raise RunError(
                f"run directory {path_text(self.root)}: its path is not UTF-8 text (the Parquet "
                "library cannot open such names); use a folder whose path is UTF-8"
            )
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
        return self.root / MANIFEST_FILE

    # --------------------------------------------------------------- manifest
    def read_manifest(self) -> dict[str, Any]:
        if not self.manifest_path.exists():
            return {"version": __version__, "stages": {}}
        try:
            data = json.loads(self.manifest_path.read_bytes().decode("utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            reason = "nested too deeply" if isinstance(e, RecursionError) else str(e)
            raise self._damaged(f"not valid JSON ({reason})") from None
        except OSError as e:
            raise RunError(
                f"{self.manifest_path}: cannot read the manifest ({e.strerror})"
            ) from None
        if not isinstance(data, dict):
            raise self._damaged(f"expected a JSON object, got {type(data).__name__}")
        data.setdefault("stages", {})
        check_manifest_shape(data, self._damaged)
        return data

    def _damaged(self, why: str) -> RunError:
        return RunError(
            f"run directory damaged: {self.manifest_path}: {why}; move the run aside or "
            "delete the broken stage records to start them again"
        )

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
        f = self._open_lock(lock_dir, name)
        if f is None:  # a read-only run that has no lock file: nobody can write it either
            yield
            return
        with f:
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

    def _open_lock(self, lock_dir: Path, name: str):
        """The lock file, opened for writing; read-only when the run cannot be written (then
        ``self.read_only`` is set), None when it cannot be opened at all in a read-only run."""
        try:
            lock_dir.mkdir(exist_ok=True)
            return open(lock_dir / f"{name}.lock", "a+")
        except OSError as e:
            if e.errno not in READ_ONLY_ERRNOS:
                raise
        self.read_only = True
        try:
            return open(lock_dir / f"{name}.lock")
        except OSError:
            return None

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
        if status == "interrupted":
            return "interrupted", "interrupted (Ctrl-C); rerun resumes it"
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
