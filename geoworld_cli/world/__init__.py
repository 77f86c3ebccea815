"""The procedural world and ``geoworld synth``: synthetic video datasets in the CrossTask or
COIN layout, with the true transition function (``world.json``) and true states
(``states.json``) for oracle planners.

Modules: ``presets`` (config, presets, difficulty), ``world`` (state semantics, the
:class:`World` API), ``catalog`` (the actions of a scene), ``grammar`` (hierarchical branching
task grammars), ``templates`` (sub-procedure templates), ``tasks`` (task families, per-video
initial scenes), ``timeline`` (steps as frame spans), ``scene`` (slot geometry, per-video
look), ``draw`` (drawing primitives and slots), ``render`` (numpy renderer), ``encode``
(H.264 MP4), ``procedural`` / ``stand_in`` / ``stand_in_source`` (dataset plans), ``writer``
(layout files), ``workers`` (render worker processes), ``pipeline`` (:func:`run_synth`),
``difficulty`` (ambiguity, oracle vs. retrieval).

Reading a generated dataset back is not done here: its annotations are in the real layouts, so
``geoworld_cli.data.loader.load_dataset("synthetic", folder)`` reads them with the CrossTask or
COIN reader like any dataset; only the true world (``world.World.load``) is read by this package.

This file imports nothing, so reading a config (``presets.SynthConfig``) stays light.
"""
