"""File names of the artifacts stages write in their folder of a run (``RUN/<stage>/...``)."""

#: A training stage's final world model (``RUN/sft/`` and ``RUN/grl/``), safetensors.
MODEL_FILE = "model.safetensors"
