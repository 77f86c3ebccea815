"""Planning with a world model: categorical and Gaussian CEM (``cem.py``), exhaustive search and
the CEM search gap (``exhaustive.py``), baselines (``baselines.py``: random, retrieval, oracle),
the step prior (``prior.py``), prefix-sharing rollouts (``rollout.py``), the shared protocol and
helpers (``types.py``); the ``plan`` stage (``stage.py``) with its options (``config.py``), the
planner registry (``registry.py``: method name -> builder), the searched model (``models.py``),
episodes and task candidates (``episodes.py``) and its ``plans.parquet`` (``plans_file.py``)."""
