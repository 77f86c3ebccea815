"""Run one stage under the run's contract: lock, skip-if-up-to-date, manifest, failure record.

Every ``run_<stage>`` function calls :func:`execute_stage` with its resolved config, the input
paths it reads, and a body that does the work. The body writes its artifacts atomically into
``ctx.out`` and returns a JSON-able result summary.
"""

from __future__ import annotations

import dataclasses
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geoworld_cli import __version__
from geoworld_cli.errors import GeoWorldError, RunError, StageFailed
from geoworld_cli.run.allocator import release_free_memory, tune_allocator
from geoworld_cli.run.atomic import atomic_write_json
from geoworld_cli.run.fingerprint import config_hash, path_fingerprint, to_jsonable
from geoworld_cli.run.memory import peak_rss_mb, reset_peak
from geoworld_cli.run.provenance import code_version, input_record, keep_stale_code, provenance
from geoworld_cli.run.rundir import READ_ONLY_ERRNOS, RunDir, now_iso


@dataclass
class StageContext:
    """What a stage body gets: the run, its output folder, its config, and its record key."""

    run: RunDir
    key: str
    out: Path
    cfg: Any
    previous: dict[str, Any] | None = None  # the manifest record before this execution
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class StageOutcome:
    key: str
    skipped: bool
    result: dict[str, Any]
    record: dict[str, Any]


def inputs_fingerprints(
    inputs: dict[str, Path], root: Path | None = None
) -> dict[str, dict[str, Any]]:
    """Fingerprint of every input; a path inside the run ``root`` is kept relative to it
    (``"in_run": true``) so that a copied or moved run still matches its record."""
    return {name: input_record(p, root) for name, p in inputs.items()}


def _in_run(path: Path, root: Path) -> str:
    """``path`` relative to the run root, or absolute when it lies outside (``--out``)."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return str(path.resolve())


def _config_device(config: Any) -> str | None:
    device = config.get("device") if isinstance(config, dict) else None
    return device if isinstance(device, str) else None


def execute_stage(
    run: RunDir,
    key: str,
    cfg: Any,
    inputs: dict[str, Path],
    body: Callable[[StageContext], dict[str, Any]],
    force: bool = False,
    out_dir: str | None = None,
) -> StageOutcome:
    """Execute ``body`` as stage ``key`` of ``run`` unless it is up to date.

    ``out_dir`` is the folder the stage owns inside the run (defaults to ``key``). A stage is up
    to date when its last execution finished, with the same config hash, the same input
    fingerprints, the same code version (``run/provenance.py``; ``GEOWORLD_KEEP_STALE_CODE=1``
    waives that), and its output folder unchanged since. The record keeps the provenance.
    Raises ``RunBusyError`` if another process runs the same key, ``GeoWorldError`` for user
    mistakes (the record says failed), and ``StageFailed`` (chained to the original exception)
    for anything else.
    """
    try:
        out = run.stage_dir(out_dir or key)
        with run.stage_lock(key):
            return _execute_locked(run, key, cfg, inputs, body, force, out)
    except OSError as e:  # the run's own files (lock, config, manifest) could not be written
        raise write_failure(run, key, e) from e


def write_failure(run: RunDir, key: str, e: OSError) -> GeoWorldError | StageFailed:
    """The one-line error for a run directory that cannot be written: read-only → exit 2,
    anything else (disk full, file too large, I/O error) → stage failed, exit 1."""
    where = f" ({e.filename})" if e.filename else ""
    if e.errno in READ_ONLY_ERRNOS:
        return RunError(
            f"run directory {run.root} cannot be written{where}: {e.strerror}; stage '{key}' "
            "is not up to date and needs to write its artifacts there"
        )
    return StageFailed(f"stage '{key}' failed: cannot write the run directory{where}: {e.strerror}")


def _execute_locked(
    run: RunDir,
    key: str,
    cfg: Any,
    inputs: dict[str, Path],
    body: Callable[[StageContext], dict[str, Any]],
    force: bool,
    out: Path,
) -> StageOutcome:
    chash = config_hash(cfg)
    fps = inputs_fingerprints(inputs, run.root)
    prev = run.record(key)
    if (
        not force
        and prev is not None
        and prev.get("status") == "done"
        and prev.get("config_hash") == chash
        and prev.get("inputs") == fps
        and prev.get("outputs_fingerprint") == path_fingerprint(out)
        and (keep_stale_code() or prev.get("code_version") == code_version())
    ):
        return StageOutcome(key, True, prev.get("result", {}), prev)
    if run.read_only:
        raise RunError(
            f"run directory {run.root} is read-only; stage '{key}' is not up to date and "
            "needs to write its artifacts there"
        )

    out.mkdir(parents=True, exist_ok=True)
    resolved = to_jsonable(cfg) if dataclasses.is_dataclass(cfg) else cfg
    atomic_write_json(run.path("config", f"{key}.json"), resolved)
    started = time.time()
    tune_allocator()  # freed tensor buffers stay in the heap (run/allocator.py)
    release_free_memory()  # ... but not across stages: the peak below is this stage's own
    stage_scope = reset_peak()
    run.update_record(
        key,
        status="running",
        started_at=now_iso(),
        ended_at=None,
        duration_s=None,
        peak_rss_mb=None,
        peak_rss_scope="stage" if stage_scope else "process",
        config_hash=chash,
        config=resolved,
        inputs=fps,
        version=__version__,
        code_version=code_version(),
        provenance=provenance(_config_device(resolved)),
        error=None,
    )
    ctx = StageContext(run=run, key=key, out=out, cfg=cfg, previous=prev)
    try:
        result = body(ctx)
    except BaseException as e:
        is_user = isinstance(e, GeoWorldError)
        interrupted = isinstance(e, KeyboardInterrupt)
        try:
            run.update_record(
                key,
                status="interrupted" if interrupted else "failed",
                ended_at=now_iso(),
                duration_s=round(time.time() - started, 3),
                peak_rss_mb=peak_rss_mb(stage_scope),
                error=None if interrupted else (str(e) if is_user else f"{type(e).__name__}: {e}"),
                traceback=None if is_user or interrupted else traceback.format_exc(limit=8),
            )
        except OSError:  # disk still full: the record stays "running" (status: interrupted)
            pass
        if is_user or isinstance(e, KeyboardInterrupt | SystemExit):
            raise
        raise StageFailed(f"stage '{key}' failed: {type(e).__name__}: {e}") from e
    result = to_jsonable(result or {})
    rec = run.update_record(
        key,
        status="done",
        ended_at=now_iso(),
        duration_s=round(time.time() - started, 3),
        peak_rss_mb=peak_rss_mb(stage_scope),
        outputs=sorted(
            _in_run(p, run.root)
            for p in out.rglob("*")
            if p.is_file() and not p.name.startswith(".")
        ),
        out_dir=_in_run(out, run.root),
        outputs_fingerprint=path_fingerprint(out),
        result=result,
        traceback=None,
    )
    return StageOutcome(key, False, result, rec)
