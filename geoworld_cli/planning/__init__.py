"""Planning with a world model: categorical and Gaussian CEM (``cem.py``), exhaustive search and
the CEM search gap (``exhaustive.py``), baselines (``baselines.py``: random, retrieval, oracle),
prefix-sharing rollouts (``rollout.py``), the shared protocol and helpers (``types.py``), and the
``plan`` stage (``stage.py``)."""
