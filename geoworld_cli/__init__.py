"""GeoWorld: geometric (hyperbolic) world models for procedure planning.

The library never imports the CLI. Heavy dependencies (torch, transformers) are imported by
the modules that need them, never here, so that ``geoworld --help`` stays fast.
"""

__version__ = "0.1.0"
