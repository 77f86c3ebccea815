"""Which episodes a plan stage plans, and which actions are candidates for each.

Task restriction: the candidate actions of an episode are the step classes annotated in any
training video of its task (the task's step list, not the test labels of that episode).
Split ``val``: the held-out training videos of the checkpoint's training (``training/data.py``
``validation_view``), checked against what the checkpoint recorded.
"""

from __future__ import annotations

import json
from pathlib import Path

from geoworld_cli.errors import ConfigError
from geoworld_cli.run.artifacts import SUMMARY_FILE


def task_vocabulary(ds) -> dict[str, list[int]]:
    """Task id -> sorted step classes annotated in the task's TRAINING videos.

    Test annotations never enter the candidate set; a task without training videos (PDPP's
    COIN split has 13) gets the whole vocabulary.
    """
    vocab: dict[str, set[int]] = {}
    for v in ds.videos.values():
        steps = vocab.setdefault(v.task_id, set())
        if v.split == "train":
            steps.update(s.action for s in v.segments)
    everything = list(range(len(ds.vocabulary)))
    return {t: sorted(a) if a else everything for t, a in vocab.items()}


def validation_dataset(ds, cfg, checkpoint: Path | None):
    """``ds`` with the held-out training videos labelled "val" (``training/data.py``
    ``validation_view``); ConfigError when the checkpoint's training held out other videos.
    ``cfg``: the PlanConfig (``val_fraction``, ``val_seed``)."""
    from geoworld_cli.training.data import validation_view

    view, val_ids = validation_view(ds, cfg.val_fraction, cfg.val_seed)
    if checkpoint is not None:
        try:
            recorded = json.loads((checkpoint.parent / SUMMARY_FILE).read_text())
        except (OSError, ValueError):
            recorded = {}
        trained = recorded.get("val_video_ids") if isinstance(recorded, dict) else None
        if trained is None:
            raise ConfigError(
                f"{checkpoint}: this checkpoint does not record its held-out videos (trained "
                "before `--split val` existed); retrain it to plan validation episodes"
            )
        if sorted(trained) != sorted(val_ids):
            raise ConfigError(
                f"{checkpoint}: the checkpoint was validated on other held-out videos than "
                f"--val-fraction {cfg.val_fraction} --val-seed {cfg.val_seed} give; pass the "
                "training stages' values"
            )
    return view


def episodes_for(store, ds, horizon: int, convention: str, split: str) -> tuple[list, int]:
    """The split's episodes whose features are all present, and how many were dropped."""
    from geoworld_cli.data.episodes import build_episodes

    candidates = build_episodes(ds, horizon, convention=convention, split=split)
    kept = store.available(candidates)
    return list(kept), len(candidates) - len(kept)
