"""The ``plan`` stage: plans for every episode of a split, per method, checkpoint and horizon.

Each (method, checkpoint, horizon) is its own stage, key ``plan.<label>-<checkpoint>-T<h>``,
writing ``RUN/plans/<label>-<checkpoint>-T<h>/``:

- ``plans.parquet``: one row per episode — episode_id, video_id, task_id, horizon, pred
  (list<int32>), gt (list<int32>), energy_pred, energy_gt (float64; null for methods without a
  model), then method-specific columns (exhaustive: ``sequences`` searched; oracle:
  ``valid_sequences`` = number of length-T sequences reaching the true goal, ``reached``;
  retrieval: ``retrieved`` episode id, ``retrieval_distance``). The schema metadata key
  ``geoworld`` holds the stage config as JSON.
- ``summary.json``: counts, timings (``episodes_per_s`` counts the planner's time only: not
  loading, encoding or the ground truth's energy), SR/mAcc/mIoU, energies, model geometry.

``label`` is the method, with ``_task`` appended when candidates are restricted to the
episode's task and then ``_prior`` when CEM adds a step-transition prior to its score
(``prior_weight`` > 0; e.g. ``cem_task_prior``), each reported separately. Methods ``cem`` and
``exhaustive`` search a world model (checkpoint ``sft`` or ``grl``:
``RUN/<checkpoint>/model.safetensors`` of the run where that stage completed, this one or
``--from``); ``random``, ``retrieval`` and ``oracle`` use none (checkpoint ``none``).
Features come from the completed ``extract``.

States, in float32: s_1 = ``model.encode(x_1)`` (the online projection, what the predictor is
fed in training) and the goal = ``model.encode_target(x_{T+1})`` (the EMA target projection,
what predictions are trained to match); ``goal_projection = "online"`` encodes the goal with
the online projection instead. The ground-truth sequence's energy is computed the same way.

Task restriction: the candidate actions of an episode are the step classes annotated in any
video of its task (every split: the task's step list, not the test labels of that episode).

Step prior (cem only, off by default): with ``prior_weight`` w > 0, CEM minimises
``energy + w * prior.cost(sequence)`` where the prior is a first-order Markov chain over step
labels fitted on the *train* split's videos only (``prior.py``; Laplace pseudo-count
``prior_smoothing``, start distribution ``prior_start``). ``energy_pred`` stays the model's
terminal energy; ``summary.json`` records the weight and the fitted prior (key ``prior``).

Only fields that change the plans enter the stage's config hash: ``max_batch``, ``device``,
``sharing`` and ``episode_block`` are performance knobs (recorded in ``summary.json``); they
change plans at most through float rounding (a near-tie resolved the other way).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from geoworld_cli.device import resolve_device
from geoworld_cli.errors import ConfigError, DataError
from geoworld_cli.planning.config import (
    MODEL_METHODS,
    PERFORMANCE_FIELDS,
    PlanConfig,
)
from geoworld_cli.planning.types import Plans, task_mask, terminal_energy
from geoworld_cli.run import RunDir, atomic_path, atomic_write_json, execute_stage
from geoworld_cli.run.artifacts import DATASET_TABLE_FILE, PLANS_FILE, SUMMARY_FILE, checkpoint_path


@dataclass
class PlanSetResult:
    """One (method, checkpoint, horizon) stage: its key, folder, whether it was skipped, and the
    content of its summary.json."""

    key: str
    horizon: int
    out_dir: Path
    skipped: bool
    summary: dict[str, Any]

    @property
    def plans_path(self) -> Path:
        return self.out_dir / PLANS_FILE


@dataclass
class PlanResult:
    sets: list[PlanSetResult]


Progress = Callable[[str, int, int], None]


# ------------------------------------------------------------------------------ resolution
def load_model(path: Path, device: torch.device):
    """The world model of a checkpoint, in eval mode, float32, on ``device``."""
    from geoworld_cli.models.checkpoint import load_world_model

    model = load_world_model(path)
    return model.to(device=device, dtype=torch.float32).eval()


def check_model(model, path: Path, store, num_actions: int, horizon: int) -> None:
    """ConfigError when the checkpoint does not fit the features, vocabulary or horizon."""
    mc = model.config
    if mc.feature_dim != store.dim:
        raise ConfigError(
            f"{path}: model expects {mc.feature_dim}-d features but the extract {store.root} "
            f"has {store.dim}-d ones (another encoder?); train on this extract"
        )
    if mc.num_actions != num_actions:
        raise ConfigError(
            f"{path}: model has {mc.num_actions} step classes but the dataset has "
            f"{num_actions} (another vocabulary?)"
        )
    if getattr(mc, "positional", "learned") == "learned" and horizon > mc.max_steps:
        raise ConfigError(
            f"horizon {horizon} exceeds max_steps = {mc.max_steps} of the model {path}"
        )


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


def validation_dataset(ds, cfg: PlanConfig, checkpoint: Path | None):
    """``ds`` with the held-out training videos labelled "val" (``training/data.py``
    ``validation_view``); ConfigError when the checkpoint's training held out other videos."""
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


class ModelStates:
    """``episodes -> (s1, goal)``: encoded start and goal states (float32, on the model's
    device), see the module docstring for the projections used."""

    def __init__(self, model, store, device: torch.device, goal_projection: str = "target"):
        self.model = model
        self.store = store
        self.device = device
        self.goal_projection = goal_projection

    @torch.no_grad()
    def __call__(self, episodes: Sequence) -> tuple[Tensor, Tensor]:
        import numpy as np

        x = self.store.episode_states(episodes)  # (E, T+1, D)
        x = torch.from_numpy(np.ascontiguousarray(x)).to(self.device, torch.float32)
        s1 = self.model.encode(x[:, 0]).float()
        goal_enc = self.model.encode
        if self.goal_projection == "target" and hasattr(self.model, "encode_target"):
            goal_enc = self.model.encode_target
        goal = goal_enc(x[:, -1]).float()
        return s1, goal


# ----------------------------------------------------------------------------------- stage
def run_plan(
    run: RunDir, cfg: PlanConfig, force: bool = False, progress: Progress | None = None
) -> PlanResult:
    """Plan every episode of ``cfg.split`` for each horizon; one stage per horizon.

    ``progress(key, done, total)`` is called after each block of episodes.
    """
    cfg.validate()
    extract_dir = run.find("extract").path("extract")
    inputs: dict[str, Path] = {"extract": extract_dir}
    if cfg.method in MODEL_METHODS:
        inputs["checkpoint"] = checkpoint_path(run, cfg.checkpoint, required=True)
    if cfg.method == "oracle":  # the true world is an input too
        from geoworld_cli.data.synthetic.world import STATES_FILE, WORLD_FILE
        from geoworld_cli.data.table import load_dataset_table

        folder = world_folder(load_dataset_table(extract_dir / DATASET_TABLE_FILE))
        inputs["world"] = folder / WORLD_FILE
        inputs["states"] = folder / STATES_FILE
    from geoworld_cli.evaluation.identity import plan_identity

    identity = plan_identity(run, cfg)  # what the stage is, as data (summary.json "identity")
    sets = []
    for h in cfg.horizons:
        key = cfg.stage_key(h)
        out_dir = f"plans/{cfg.stage_name(h)}"

        def body(ctx, h=h, key=key) -> dict[str, Any]:
            ident = {**identity, "horizon": h}
            return _plan_horizon(ctx.out, cfg, h, key, inputs, progress, ident)

        outcome = execute_stage(
            run, key, cfg.stage_config(h), inputs, body, force=force, out_dir=out_dir
        )
        summary = outcome.result
        sets.append(PlanSetResult(key, h, run.path(out_dir), outcome.skipped, summary))
    return PlanResult(sets)


def _build_planner(cfg: PlanConfig, horizon: int, store, ds, inputs: dict[str, Path]):
    """(planner, model or None, states or None, extra summary fields)."""
    num_actions = len(ds.vocabulary)
    vocab = task_vocabulary(ds) if cfg.restrict_to_task else None

    def mask(episodes: Sequence) -> Tensor:
        return task_mask([e.task_id for e in episodes], lambda t: vocab[t], num_actions)

    mask_fn = mask if cfg.restrict_to_task else None
    info: dict[str, Any] = {"num_actions": num_actions}
    if cfg.method in MODEL_METHODS:
        device = resolve_device(cfg.device)
        path = inputs["checkpoint"]
        model = load_model(path, device)
        check_model(model, path, store, num_actions, horizon)
        states = ModelStates(model, store, device, cfg.goal_projection)
        info["geometry"] = model.config.geometry
        info["model_preset"] = getattr(model.config, "preset", None)
        info["checkpoint_path"] = str(path)
        if cfg.method == "cem":
            from geoworld_cli.planning.cem import CategoricalCEMConfig, CEMPlanner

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
            prior_cost = None
            if cfg.uses_prior:
                from geoworld_cli.planning.prior import fit_from_dataset

                prior = fit_from_dataset(ds, cfg.prior_smoothing, cfg.prior_start)
                prior_cost = prior.cost
                info["prior"] = prior.to_dict()
            planner = CEMPlanner(
                model, states, num_actions, ccfg, cfg.seed, mask_fn, prior_cost, cfg.prior_weight
            )
        else:
            from geoworld_cli.planning.exhaustive import ExhaustivePlanner

            planner = ExhaustivePlanner(
                model, states, num_actions, cfg.max_batch, cfg.exhaustive_limit, mask_fn
            )
        return planner, model, states, info
    if cfg.method == "random":
        from geoworld_cli.planning.baselines import RandomPlanner

        return RandomPlanner(num_actions, cfg.seed, mask_fn), None, None, info
    if cfg.method == "retrieval":
        return _retrieval_planner(cfg, horizon, store, ds), None, None, info
    return _oracle_planner(cfg, ds, num_actions), None, None, info


def _retrieval_planner(cfg: PlanConfig, horizon: int, store, ds):
    import numpy as np

    from geoworld_cli.planning.baselines import RetrievalPlanner

    train, _ = episodes_for(store, ds, horizon, cfg.convention, "train")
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


def world_folder(ds) -> Path:
    """The dataset folder (where a synthetic dataset keeps world.json and states.json)."""
    root = Path(ds.root)
    return root.parent if root.is_file() else root


def _oracle_planner(cfg: PlanConfig, ds, num_actions: int):
    from geoworld_cli.data.synthetic.world import WORLD_FILE, World
    from geoworld_cli.planning.baselines import OraclePlanner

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


def _plan_horizon(
    out: Path,
    cfg: PlanConfig,
    horizon: int,
    key: str,
    inputs: dict[str, Path],
    progress: Progress | None,
    identity: dict[str, Any] | None = None,
) -> dict[str, Any]:
    from geoworld_cli.data.features import FeatureStore

    t_start = time.perf_counter()
    store = FeatureStore.open(inputs["extract"])
    ds = store.dataset()
    if cfg.split == "val":
        ds = validation_dataset(ds, cfg, inputs.get("checkpoint"))
    episodes, dropped = episodes_for(store, ds, horizon, cfg.convention, cfg.split)
    if not episodes:
        raise DataError(
            store.root,
            None,
            f"no '{cfg.split}' episode of horizon {horizon} has features "
            f"({dropped} dropped for missing features); check the split and extract",
        )
    planner, model, states, info = _build_planner(cfg, horizon, store, ds, inputs)
    if hasattr(planner, "check"):
        planner.check(horizon, episodes)
    t_setup = time.perf_counter() - t_start

    preds, energies, energies_gt = [], [], []
    extras: dict[str, list[Tensor]] = {}
    t0 = time.perf_counter()
    plan_s = 0.0
    for lo in range(0, len(episodes), cfg.episode_block):
        block = episodes[lo : lo + cfg.episode_block]
        tp = time.perf_counter()
        plans: Plans = planner.plan(block)
        plan_s += time.perf_counter() - tp
        preds.append(plans.actions.cpu())
        if plans.energy is not None:
            energies.append(plans.energy.cpu())
        for name, col in plans.extra.items():
            extras.setdefault(name, []).append(torch.as_tensor(col).cpu())
        if model is not None:
            s1, goal = states(block)
            gt = torch.tensor([list(e.actions) for e in block], dtype=torch.int64)
            energies_gt.append(terminal_energy(model, s1, gt.to(s1.device), goal, cfg.max_batch))
        if progress is not None:
            progress(key, min(len(episodes), lo + len(block)), len(episodes))
    elapsed = time.perf_counter() - t0

    pred = torch.cat(preds)
    gt = torch.tensor([list(e.actions) for e in episodes], dtype=torch.int64)
    e_pred = torch.cat(energies) if energies else None
    e_gt = torch.cat(energies_gt) if energies_gt else None
    extra = {name: torch.cat(cols) for name, cols in extras.items()}
    if "retrieved" in extra:
        ids = planner.train_ids
        extra["retrieved"] = [ids[i] for i in extra["retrieved"].tolist()]
    meta = {"stage": key, "config": cfg.stage_config(horizon), "identity": identity, **info}
    write_plans(out / PLANS_FILE, episodes, pred, gt, e_pred, e_gt, extra, meta)

    summary: dict[str, Any] = {
        "stage": key,
        "method": cfg.method,
        "label": cfg.label,
        "checkpoint": cfg.checkpoint,
        "horizon": horizon,
        "split": cfg.split,
        "restrict_to_task": cfg.restrict_to_task,
        "prior_weight": cfg.prior_weight if cfg.uses_prior else 0.0,
        "episodes": len(episodes),
        "dropped_episodes": dropped,
        "elapsed_s": round(elapsed, 4),
        "setup_s": round(t_setup, 4),
        "plan_s": round(plan_s, 4),
        "episodes_per_s": len(episodes) / plan_s if plan_s > 0 else None,
        "config": cfg.stage_config(horizon),
        "performance": {k: getattr(cfg, k) for k in PERFORMANCE_FIELDS},
        **info,
        "identity": identity,
    }
    summary["metrics"] = quick_metrics(pred, gt)
    if e_pred is not None:
        summary["energy_pred_mean"] = float(e_pred.double().mean())
    if e_gt is not None:
        summary["energy_gt_mean"] = float(e_gt.double().mean())
    if e_pred is not None and e_gt is not None:
        summary["pred_energy_le_gt"] = float((e_pred <= e_gt).double().mean())
    if hasattr(planner, "evaluated"):
        summary["model_steps"] = int(planner.evaluated)
    if "valid_sequences" in extra:
        summary["oracle_reached"] = float(extra["reached"].double().mean())
        summary["oracle_mean_valid_sequences"] = float(extra["valid_sequences"].double().mean())
        summary["oracle_ambiguous"] = float((extra["valid_sequences"] > 1).double().mean())
    atomic_write_json(out / SUMMARY_FILE, summary)
    return summary


def quick_metrics(pred: Tensor, gt: Tensor) -> dict[str, float] | None:
    """SR / mAcc / mIoU (percent, default conventions) when ``evaluation.metrics`` exists."""
    try:
        from geoworld_cli.evaluation.metrics import plan_metrics
    except ImportError:
        return None
    return plan_metrics(pred.numpy(), gt.numpy())


def write_plans(
    path: Path,
    episodes: Sequence,
    pred: Tensor,
    gt: Tensor,
    energy_pred: Tensor | None,
    energy_gt: Tensor | None,
    extra: dict[str, Any],
    meta: dict[str, Any],
) -> None:
    """Write ``plans.parquet`` atomically (columns in the module docstring)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    n = len(episodes)

    def energy_col(e: Tensor | None) -> pa.Array:
        if e is None:
            return pa.nulls(n, pa.float64())
        vals = e.double().tolist()
        if not all(math.isfinite(v) for v in vals):
            raise FloatingPointError(f"non-finite energy in the plans of {path}")
        return pa.array(vals, pa.float64())

    cols: dict[str, pa.Array] = {
        "episode_id": pa.array([e.episode_id for e in episodes], pa.string()),
        "video_id": pa.array([e.video_id for e in episodes], pa.string()),
        "task_id": pa.array([e.task_id for e in episodes], pa.string()),
        "horizon": pa.array([e.horizon for e in episodes], pa.int32()),
        "pred": pa.array(pred.tolist(), pa.list_(pa.int32())),
        "gt": pa.array(gt.tolist(), pa.list_(pa.int32())),
        "energy_pred": energy_col(energy_pred),
        "energy_gt": energy_col(energy_gt),
    }
    for name, col in extra.items():
        if isinstance(col, Tensor):
            if col.dtype == torch.bool:
                cols[name] = pa.array(col.tolist(), pa.bool_())
            elif col.is_floating_point():
                cols[name] = pa.array(col.double().tolist(), pa.float64())
            else:
                cols[name] = pa.array(col.tolist(), pa.int64())
        else:
            cols[name] = pa.array(list(col))
    table = pa.table(cols)
    blob = json.dumps(meta, sort_keys=True, default=str).encode()
    table = table.replace_schema_metadata({b"geoworld": blob})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_plans(path: Path) -> dict[str, Any]:
    """A plans.parquet as ``{column: list}`` plus ``meta`` (the stage config)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    out: dict[str, Any] = table.to_pydict()
    raw = (table.schema.metadata or {}).get(b"geoworld")
    out["meta"] = json.loads(raw) if raw else {}
    return out


def search_gap_report(run: RunDir, checkpoint: str, horizon: int, task: bool = False):
    """Search gap of CEM against exhaustive search for one checkpoint and horizon, from their
    plans in ``run`` (None unless both completed). See ``exhaustive.search_gap``."""
    from geoworld_cli.planning.exhaustive import search_gap

    suffix = "_task" if task else ""
    paths = {}
    for method in ("cem", "exhaustive"):
        key = f"plan.{method}{suffix}-{checkpoint}-T{horizon}"
        rec = run.record(key)
        if not rec or rec.get("status") != "done":
            return None
        paths[method] = run.path(rec.get("out_dir", f"plans/{key[5:]}"), PLANS_FILE)
    cem, exact = read_plans(paths["cem"]), read_plans(paths["exhaustive"])
    order = {eid: i for i, eid in enumerate(exact["episode_id"])}
    if set(order) != set(cem["episode_id"]):
        return None  # planned on different episode sets (e.g. a changed extract)
    idx = [order[eid] for eid in cem["episode_id"]]
    gap = search_gap(
        torch.tensor(cem["energy_pred"], dtype=torch.float64),
        torch.tensor([exact["energy_pred"][i] for i in idx], dtype=torch.float64),
        torch.tensor(cem["pred"]),
        torch.tensor([exact["pred"][i] for i in idx]),
    )
    gap.update({"checkpoint": checkpoint, "horizon": horizon, "task": task})
    return gap
