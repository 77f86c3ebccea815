"""Which episodes a plan stage plans, and which actions are candidates for each.

Task restriction: the candidate actions of an episode are the step classes annotated in any
training video of its task (the task's step list, not the test labels of that episode).
Split ``val``: the held-out training videos of the checkpoint's training (``training/data.py``
``validation_view``), checked against what the checkpoint recorded.
Split ``novel`` (synthetic worlds): the *novel-composition* test episodes, those whose (true
start state, true goal state) pair occurs in no training episode of the same horizon. There
copying a training episode (retrieval) or decoding a memorised (start, goal) -> steps map
cannot succeed by recall; a model of the dynamics can. (In a procedural world whose videos
vary their initial scene, true states rarely repeat, so nearly every test episode is novel.)
Split ``unseen`` (any dataset): the test episodes whose *step sequence* occurs in no training
episode of the same horizon: retrieval, which copies a training sequence, cannot solve one, and
a planner must compose steps it has seen in other orders or contexts.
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


#: The split label of the novel-composition test episodes.
NOVEL_SPLIT = "novel"
#: The split label of the test episodes whose step sequence no training episode has.
UNSEEN_SPLIT = "unseen"


def episodes_for(store, ds, horizon: int, convention: str, split: str) -> tuple[list, int]:
    """The split's episodes whose features are all present, and how many were dropped
    (``novel``: the test episodes of :func:`novel_episodes`, ``unseen``: those whose step
    sequence no training episode has; the test episodes left out are not counted as
    dropped)."""
    from geoworld_cli.data.episodes import build_episodes

    if split in (NOVEL_SPLIT, UNSEEN_SPLIT):
        test, dropped = episodes_for(store, ds, horizon, convention, "test")
        train = build_episodes(ds, horizon, convention=convention, split="train")
        if split == UNSEEN_SPLIT:
            seen = {tuple(e.actions) for e in train}
            return [e for e in test if tuple(e.actions) not in seen], dropped
        return novel_episodes(ds, test, train), dropped
    candidates = build_episodes(ds, horizon, convention=convention, split=split)
    kept = store.available(candidates)
    return list(kept), len(candidates) - len(kept)


def world_folder(ds) -> Path:
    """The dataset folder (where a synthetic dataset keeps world.json and states.json)."""
    root = Path(ds.root)
    return root.parent if root.is_file() else root


def true_endpoints(world, episode) -> tuple:
    """(true start state, true goal state) of an episode of a synthetic world."""
    states = world.boundary_states(episode.video_id)
    return states[episode.segment_indices[0]], states[episode.segment_indices[-1] + 1]


def novel_episodes(ds, test: list, train: list) -> list:
    """The ``test`` episodes whose true (start, goal) pair is no ``train`` episode's.

    ConfigError for a dataset without true states (only synthetic worlds record them)."""
    from geoworld_cli.world.world import WORLD_FILE, World

    if ds.name != "synthetic" or not (world_folder(ds) / WORLD_FILE).is_file():
        raise ConfigError(
            f"split '{NOVEL_SPLIT}' needs the true states of a synthetic world (its "
            f"{WORLD_FILE}); the dataset is {ds.name!r} at {ds.root}"
        )
    world = World.load(world_folder(ds))
    seen = {true_endpoints(world, e) for e in train}
    return [e for e in test if true_endpoints(world, e) not in seen]
