"""The ``precomputed`` options of ``ExtractConfig`` and the work they resolve to."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from geoworld_cli.config import check
from geoworld_cli.errors import ConfigError
from geoworld_cli.features_import.observations import POOLINGS
from geoworld_cli.features_import.readers import FORMATS


def validate_precomputed(cfg: Any) -> None:
    """Check ``features_dir``, ``features_format``, ``feature_window``, ``feature_pooling``."""
    if cfg.features_dir is None:
        raise ConfigError(
            "--encoder precomputed needs --features-dir (the folder of per-video feature "
            "files, e.g. the unpacked CrossTask_s3d.zip, or one Parquet table)"
        )
    check(
        cfg.features_format in FORMATS,
        "features_format",
        cfg.features_format,
        f"one of {', '.join(FORMATS)}",
    )
    window = cfg.feature_window
    check(
        isinstance(window, int) and not isinstance(window, bool) and window >= 1,
        "feature_window",
        window,
        "an integer >= 1 (seconds per observation; PDPP's M = 3)",
    )
    check(
        cfg.feature_pooling in POOLINGS,
        "feature_pooling",
        cfg.feature_pooling,
        f"one of {', '.join(POOLINGS)}",
    )


def precomputed_work(cfg: Any, ds) -> tuple[Any, int, Any]:
    """(feature source, per-second dimension D, the store's EncoderInfo) for ``ds``."""
    from geoworld_cli.features_import.importer import encoder_info, open_features, reference_dim

    source = open_features(Path(cfg.features_dir), cfg.features_format, ds)
    dim, kind = reference_dim(ds, source, cfg.features_format)
    info = encoder_info(
        int(cfg.feature_window), cfg.feature_pooling, cfg.features_format, dim, kind
    )
    return source, dim, info
