"""Encoder registry: ``get_encoder(name, **options)`` (the ``--encoder NAME`` choices).

| name | weights | dim | notes |
|---|---|---|---|
| ``pixels`` | none (seeded random projection) | ``dim`` (256) | test and CPU default |
| ``efficientnet-lite0`` | ImageNet, inside an optional wheel | 1280 | frame-wise, offline |
| ``vjepa2`` | ``path`` (local folder or hub id) | hidden size | default for real datasets |
| ``precomputed`` | none: reads feature files | M·D (or D) | ``geoworld_cli/features_import`` |

``precomputed`` is not a frame encoder (there is no class to build): the extract stage reads the
per-second features of ``--features-dir`` instead of decoding video.

Options not accepted by an encoder are a ConfigError naming the accepted ones; ``None`` values
are dropped, so callers can pass every CLI option unconditionally.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Any

from geoworld_cli.encoders.base import Encoder
from geoworld_cli.errors import ConfigError

#: name -> (module, class); modules are imported only when their encoder is asked for
ENCODERS: dict[str, tuple[str, str]] = {
    "pixels": ("geoworld_cli.encoders.pixels", "PixelsEncoder"),
    "efficientnet-lite0": ("geoworld_cli.encoders.efficientnet", "EfficientNetLite0Encoder"),
    "vjepa2": ("geoworld_cli.encoders.vjepa2", "VJEPA2Encoder"),
}


#: ``--encoder`` names that import features instead of encoding frames
IMPORTERS = ("precomputed",)


def encoder_class(name: str) -> type[Encoder]:
    check_name(name)
    if name in IMPORTERS:
        raise ConfigError(f"encoder {name!r} reads feature files; it does not encode frames")
    module, cls = ENCODERS[name]
    return getattr(importlib.import_module(module), cls)


def encoder_names() -> list[str]:
    return [*ENCODERS, *IMPORTERS]


def encoder_options(name: str) -> list[str]:
    """The keyword options ``get_encoder(name, ...)`` accepts."""
    params = inspect.signature(encoder_class(name).__init__).parameters
    return [p for p in params if p != "self"]


def check_name(name: str) -> None:
    if name not in ENCODERS and name not in IMPORTERS:
        raise ConfigError(
            f"unknown encoder {name!r}; available encoders: {', '.join(encoder_names())}"
        )


def get_encoder(name: str, **options: Any) -> Encoder:
    """Build encoder ``name`` with ``options`` (``None`` values are ignored)."""
    check_name(name)
    given = {k: v for k, v in options.items() if v is not None}
    allowed = encoder_options(name)
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ConfigError(
            f"encoder {name!r} does not take option(s) {', '.join(unknown)}; "
            f"it accepts: {', '.join(allowed)}"
        )
    return encoder_class(name)(**given)
