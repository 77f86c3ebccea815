"""Geometry: one interface for the Poincaré ball and Euclidean space, plus Gromov δ."""

from geoworld_cli.errors import ConfigError
from geoworld_cli.geometry.euclidean import Euclidean
from geoworld_cli.geometry.hyperbolicity import delta_distribution, gromov_delta, relative_delta
from geoworld_cli.geometry.poincare import PoincareBall

__all__ = [
    "Euclidean",
    "PoincareBall",
    "delta_distribution",
    "gromov_delta",
    "make_geometry",
    "relative_delta",
]


def make_geometry(kind: str, c: float = 1.0, learnable: bool = True, **kwargs):
    """``"hyperbolic"`` -> PoincareBall(c, learnable, **kwargs); ``"euclidean"`` -> Euclidean.

    For ``"euclidean"`` only the ``distance`` ("l1" default, or "l2") and ``scale`` (default 1)
    keywords are used.
    """
    if kind == "hyperbolic":
        return PoincareBall(c=c, learnable=learnable, **kwargs)
    if kind == "euclidean":
        return Euclidean(kwargs.get("distance", "l1"), kwargs.get("scale", 1.0))
    raise ConfigError(f"geometry: expected 'hyperbolic' or 'euclidean', got {kind!r}")
