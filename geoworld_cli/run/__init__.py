"""Run directory: layout, manifest, atomic writes, locks, fingerprints, resume."""

from geoworld_cli.run.atomic import (
    atomic_path,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
)
from geoworld_cli.run.fingerprint import config_hash, path_fingerprint
from geoworld_cli.run.rundir import STAGES, RunDir
from geoworld_cli.run.stage import StageContext, StageOutcome, execute_stage

__all__ = [
    "STAGES",
    "RunDir",
    "StageContext",
    "StageOutcome",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "config_hash",
    "execute_stage",
    "path_fingerprint",
]
