"""Importing precomputed per-second features (``geoworld extract --encoder precomputed``).

Modules: ``safe_pickle`` (a restricted unpickler for PDPP's pickled S3D files), ``readers``
(one file → a (seconds, D) array, container detected by content), ``sources`` (which file or
table rows belong to which video), ``observations`` (PDPP's observation windows), ``importer``
(the extract stage's parts), ``config`` (the options).
"""
