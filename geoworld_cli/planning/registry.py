"""Planner registry: ``--method NAME`` -> how to build that planner for one plan stage.

| name | model | builds | notes |
|---|---|---|---|
| ``cem`` | sft / grl | ``cem.CEMPlanner`` | categorical CEM, optional step prior (``prior.py``) |
| ``exhaustive`` | sft / grl | ``exhaustive.ExhaustivePlanner`` | all A^T sequences |
| ``random`` | none | ``baselines.RandomPlanner`` | uniform over the candidates |
| ``retrieval`` | none | ``baselines.RetrievalPlanner`` | nearest training episode |
| ``oracle`` | none | ``baselines.OraclePlanner`` | the synthetic world's truth |

Adding a planner is one builder and one entry of :data:`PLANNERS`: a builder takes the
:class:`PlannerContext` of the stage (its config, the horizon, the feature store and dataset,
the candidate mask and, for ``uses_model`` entries, the loaded model and its states) and
returns an object with ``plan(episodes) -> Plans`` (``types.Planner``). Optional hooks the
stage uses when present: ``planner.check(horizon, episodes)`` (before planning),
``planner.evaluated`` (model steps, into the summary), the entry's ``inputs(extract_dir)``
(further files the stage's hash covers) and ``finish(planner, extra)`` (rewrites extra
columns in place, returns further summary fields). The method name must also be accepted by
``PlanConfig`` (``planning/config.py`` ``METHODS`` / ``MODEL_METHODS``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from geoworld_cli.errors import ConfigError, DataError
from geoworld_cli.run.artifacts import DATASET_TABLE_FILE


@dataclass
class PlannerContext:
    """What a builder gets. mask: ``episodes -> (E, A) bool`` candidate mask, or None (every
    action); model / states: the world model and its ``ModelStates`` (``uses_model`` entries
    only, else None); info: summary fields, a builder may add to it (e.g. the fitted prior)."""

    cfg: Any  # PlanConfig
    horizon: int
    store: Any  # data.features.FeatureStore
    ds: Any  # the dataset (with "val" labels for split val)
    inputs: dict[str, Path]
    num_actions: int
    mask: Callable[[Sequence], Tensor] | None = None
    model: Any = None
    states: Callable[[Sequence], tuple[Tensor, Tensor]] | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PlannerSpec:
    """One registry entry: ``build(ctx) -> planner``; ``uses_model``: searches a checkpoint
    (the stage loads it first); ``inputs(extract_dir)``: further stage inputs;
    ``finish(planner, extra)``: post-processing of the extra columns -> summary fields."""

    build: Callable[[PlannerContext], Any]
    uses_model: bool = False
    inputs: Callable[[Path], dict[str, Path]] | None = None
    finish: Callable[[Any, dict[str, Any]], dict[str, Any]] | None = None


# ---------------------------------------------------------------------------------- builders
def build_cem(ctx: PlannerContext):
    from geoworld_cli.planning.cem import CategoricalCEMConfig, CEMPlanner

    cfg = ctx.cfg
    ccfg = CategoricalCEMConfig(
        samples=cfg.samples,
        elites=cfg.elites,
        iterations=cfg.iterations,
        smoothing=cfg.smoothing,
        alpha=cfg.alpha,
        max_batch=cfg.max_batch,
        sharing=cfg.sharing,
        precision=cfg.precision,
    )
    prior_cost = proposal = None
    if cfg.uses_prior or cfg.uses_proposals:
        from geoworld_cli.planning.prior import fit_from_dataset

        prior = fit_from_dataset(ctx.ds, cfg.prior_smoothing, cfg.prior_start)
        prior_cost = prior.cost if cfg.uses_prior else None
        proposal = prior.sample if cfg.uses_proposals else None
        ctx.info["prior"] = prior.to_dict()
    return CEMPlanner(
        ctx.model,
        ctx.states,
        ctx.num_actions,
        ccfg,
        cfg.seed,
        ctx.mask,
        prior_cost,
        cfg.prior_weight,
        proposal,
        cfg.prior_proposals,
    )


def build_exhaustive(ctx: PlannerContext):
    from geoworld_cli.planning.exhaustive import ExhaustivePlanner

    cfg = ctx.cfg
    return ExhaustivePlanner(
        ctx.model, ctx.states, ctx.num_actions, cfg.max_batch, cfg.exhaustive_limit, ctx.mask
    )


def build_random(ctx: PlannerContext):
    from geoworld_cli.planning.baselines import RandomPlanner

    return RandomPlanner(ctx.num_actions, ctx.cfg.seed, ctx.mask)


def build_retrieval(ctx: PlannerContext):
    import numpy as np

    from geoworld_cli.planning.baselines import RetrievalPlanner
    from geoworld_cli.planning.episodes import episodes_for

    cfg, store, horizon = ctx.cfg, ctx.store, ctx.horizon
    train, _ = episodes_for(store, ctx.ds, horizon, cfg.convention, "train")
    if not train:
        raise DataError(
            store.root,
            None,
            f"retrieval needs training episodes of horizon {horizon} with features; the "
            f"split 'train' has none",
        )
    x = store.episode_states(train)
    actions = torch.tensor([list(e.actions) for e in train], dtype=torch.int64)

    def features(episodes: Sequence) -> tuple[Tensor, Tensor]:
        q = np.ascontiguousarray(store.episode_states(episodes))
        return torch.from_numpy(q[:, 0]), torch.from_numpy(q[:, -1])

    return RetrievalPlanner(
        torch.from_numpy(np.ascontiguousarray(x[:, 0])),
        torch.from_numpy(np.ascontiguousarray(x[:, -1])),
        actions,
        features,
        cfg.retrieval_metric,
        [e.episode_id for e in train],
    )


def finish_retrieval(planner, extra: dict[str, Any]) -> dict[str, Any]:
    """The ``retrieved`` column: training episode ids instead of their indices."""
    if "retrieved" in extra:
        ids = planner.train_ids
        extra["retrieved"] = [ids[i] for i in extra["retrieved"].tolist()]
    return {}


def world_folder(ds) -> Path:
    """The dataset folder (where a synthetic dataset keeps world.json and states.json)."""
    root = Path(ds.root)
    return root.parent if root.is_file() else root


def oracle_inputs(extract_dir: Path) -> dict[str, Path]:
    """The true world is an input of the oracle's stage too."""
    from geoworld_cli.data.table import load_dataset_table
    from geoworld_cli.world.world import STATES_FILE, WORLD_FILE

    folder = world_folder(load_dataset_table(extract_dir / DATASET_TABLE_FILE))
    return {"world": folder / WORLD_FILE, "states": folder / STATES_FILE}


def oracle_planner(cfg, ds, num_actions: int):
    """The oracle of ``ds``'s true world (ConfigError / DataError when it has none)."""
    from geoworld_cli.planning.baselines import OraclePlanner
    from geoworld_cli.world.world import WORLD_FILE, World

    folder = world_folder(ds)
    if ds.name != "synthetic":
        raise ConfigError(
            f"method 'oracle' needs a synthetic dataset (its {WORLD_FILE} holds the true "
            f"transitions); the extract's dataset is {ds.name!r} at {ds.root}"
        )
    if not (folder / WORLD_FILE).is_file():
        raise DataError(
            folder / WORLD_FILE,
            None,
            "the synthetic dataset's true world is missing (moved since the extract?); "
            "the oracle needs the folder written by geoworld synth",
        )
    world = World.load(folder)
    if world.num_actions != num_actions:
        raise DataError(
            folder / WORLD_FILE,
            "actions",
            f"{world.num_actions} actions, but the dataset vocabulary has {num_actions}",
        )
    return OraclePlanner(world, cfg.restrict_to_task, cfg.oracle_max_states)


def build_oracle(ctx: PlannerContext):
    return oracle_planner(ctx.cfg, ctx.ds, ctx.num_actions)


def finish_oracle(planner, extra: dict[str, Any]) -> dict[str, Any]:
    """How often the oracle reached the goal and how ambiguous the episodes are."""
    if "valid_sequences" not in extra:
        return {}
    valid = extra["valid_sequences"]
    return {
        "oracle_reached": float(extra["reached"].double().mean()),
        "oracle_mean_valid_sequences": float(valid.double().mean()),
        "oracle_ambiguous": float((valid > 1).double().mean()),
    }


#: method name -> how to build it (see the module docstring)
PLANNERS: dict[str, PlannerSpec] = {
    "cem": PlannerSpec(build_cem, uses_model=True),
    "exhaustive": PlannerSpec(build_exhaustive, uses_model=True),
    "random": PlannerSpec(build_random),
    "retrieval": PlannerSpec(build_retrieval, finish=finish_retrieval),
    "oracle": PlannerSpec(build_oracle, inputs=oracle_inputs, finish=finish_oracle),
}


def planner_names() -> list[str]:
    return list(PLANNERS)


def planner_spec(method: str) -> PlannerSpec:
    """The registry entry of ``method`` (ConfigError naming the registered ones)."""
    spec = PLANNERS.get(method)
    if spec is None:
        raise ConfigError(
            f"unknown method {method!r}; available planners: {', '.join(planner_names())}"
        )
    return spec
