"""Geometry: one interface for the Poincaré ball and Euclidean space, plus Gromov δ."""

from geoworld_cli.geometry.euclidean import Euclidean
from geoworld_cli.geometry.poincare import PoincareBall

__all__ = ["Euclidean", "PoincareBall", "make_geometry"]


def make_geometry(kind: str, c: float = 1.0, learnable: bool = True, **kwargs):
    """``"hyperbolic"`` -> PoincareBall(c, learnable); ``"euclidean"`` -> Euclidean("l1")."""
    if kind == "hyperbolic":
        return PoincareBall(c=c, learnable=learnable, **kwargs)
    if kind == "euclidean":
        return Euclidean(kwargs.get("distance", "l1"))
    raise ValueError(f"unknown geometry {kind!r}; expected 'hyperbolic' or 'euclidean'")
