"""Energy landscapes, Gromov δ of latent states, curvature trend, SR versus horizon.

**Energy landscape** (the paper's appendix). Around a reference state s (an encoded episode
start) with goal g, two tangent directions at s are swept:

- u1 = logmap_s(g), normalised;
- u2 = the direction of *another* trajectory (start s', goal g') seen from s,
  logmap_s(g') − logmap_s(s') (exactly g' − s' in flat space), made orthogonal to u1 by
  Gram–Schmidt and normalised.

On the Poincaré ball the tangent space at s carries the Riemannian metric
⟨u, v⟩_s = λ_s²·⟨u, v⟩ with λ_s = 2/(1 − c|s|²). Because it is a multiple of the Euclidean
inner product, orthogonality is the Euclidean one, and a unit vector has Euclidean norm 1/λ_s:
both directions are divided by λ_s·|u|. Then expmap_s(α u1 + β u2) lies at geodesic distance
√(α² + β²) from s, so the grid coordinates (α, β) ∈ [−R, R]² are geodesic lengths and the goal
sits at (d(s, g), 0). For the Euclidean model λ_s = 1 and the grid is s + α u1 + β u2 with
α, β L2 lengths (its energy, the mean L1, is not the length of the grid coordinates), and
the goal sits at (|g − s|₂, 0).

Two landscapes are evaluated on the grid points p(α, β):

- ``distance``: the planning energy ``model.energy(p, g)`` (the latent distance to the goal);
- ``one_step``: ``model.energy(rollout(p, [a1])[:, -1], x2)`` — one predictor step with the
  episode's ground-truth first action a1, scored against the encoded true next state x2.

As in ``geoworld plan``, s = ``encode(x_1)`` (online projection) while the goal g and x2 go
through ``encode_target`` (the EMA projection the predictions were trained to match), unless
``goal_projection = "online"``.

**Gromov δ**: δ_rel = 2δ/diam over random subsets of the encoded states of the test episodes,
with the model's own distance (hyperbolic for the ball, mean L1 for the Euclidean model), plus
the raw encoder features with the L2 distance as a reference.

**Curvature trend**: c against the global training step, from ``sft/metrics.jsonl`` then
``grl/metrics.jsonl`` (GRL steps are offset by the last SFT step).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from geoworld_cli.analysis.config import LandscapeConfig
from geoworld_cli.errors import DataError, RunError
from geoworld_cli.run import RunDir, atomic_write_json, execute_stage
from geoworld_cli.run.artifacts import METRICS_FILE, RESULTS_FILE

# ------------------------------------------------------------------------ tangent frame


@dataclass
class TangentFrame:
    """Two orthonormal (in the metric at s) tangent vectors at s, each (S,) float64.

    ``goal_distance`` = |logmap_s(g)|_s, the goal's α coordinate (= d(s, g) on the ball; the
    L2 length in flat space, where the energy is the mean L1); ``u2_source`` says
    where u2 came from: the index of the other trajectory used, or "random".
    """

    u1: Tensor
    u2: Tensor
    goal_distance: float
    u2_source: int | str


def metric_scale(geometry, s: Tensor) -> Tensor:
    """λ_s as a 0-d tensor: 2/(1 − c|s|²) on the ball, 1 in flat space."""
    return geometry.lambda_x(s).reshape(())


def riemannian_norm(geometry, s: Tensor, u: Tensor) -> Tensor:
    """|u|_s = λ_s·|u|: (S,) tangent vector at s -> 0-d tensor."""
    return metric_scale(geometry, s) * u.norm()


def tangent_frame(
    geometry,
    s: Tensor,
    goal: Tensor,
    others: list[tuple[Tensor, Tensor]],
    seed: int = 0,
    tol: float = 1e-6,
) -> TangentFrame:
    """The (u1, u2) frame at ``s`` (see the module docstring). All tensors (S,), float64.

    ``others`` lists (start, goal) of other trajectories, tried in order until one gives a
    direction that is not (numerically) parallel to u1; if none does, u2 is a seeded random
    direction. Raises ValueError when s and the goal coincide (u1 undefined).
    """
    raw = geometry.logmap(s, goal)
    goal_distance = float(riemannian_norm(geometry, s, raw))
    if not goal_distance > tol:
        raise ValueError(f"the goal coincides with the reference state (d = {goal_distance:.3g})")
    lam = metric_scale(geometry, s)
    u1 = raw / (lam * raw.norm())
    for j, (start_j, goal_j) in enumerate(others):
        w = geometry.logmap(s, goal_j) - geometry.logmap(s, start_j)
        u2 = _orthonormal(w, u1, lam, tol)
        if u2 is not None:
            return TangentFrame(u1, u2, goal_distance, j)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(8):
        w = torch.randn(s.shape, generator=gen, dtype=s.dtype)
        u2 = _orthonormal(w, u1, lam, tol)
        if u2 is not None:
            return TangentFrame(u1, u2, goal_distance, "random")
    raise ValueError("could not find a second direction (the latent space is 1-dimensional?)")


def _orthonormal(w: Tensor, u1: Tensor, lam: Tensor, tol: float) -> Tensor | None:
    """Gram–Schmidt of w against u1 (conformal metric: Euclidean projection), unit |·|_s."""
    norm_w = w.norm()
    if not norm_w > 0:
        return None
    w = w - (w @ u1) / (u1 @ u1) * u1
    if not w.norm() > tol * norm_w:
        return None
    return w / (lam * w.norm())


def grid_coordinates(grid: int, radius: float) -> Tensor:
    """(G,) float64: ``grid`` evenly spaced values in [−radius, radius]."""
    return torch.linspace(-radius, radius, grid, dtype=torch.float64)


def grid_points(geometry, s: Tensor, frame: TangentFrame, coords: Tensor) -> Tensor:
    """(G, G, S) points p[i, j] = expmap_s(coords[i]·u1 + coords[j]·u2) (i: α, j: β)."""
    a = coords[:, None, None]
    b = coords[None, :, None]
    tangents = a * frame.u1 + b * frame.u2  # (G, G, S)
    return geometry.expmap(s.expand_as(tangents), tangents)


# ------------------------------------------------------------------------ landscapes


@torch.no_grad()
def distance_landscape(model, points: Tensor, goal: Tensor) -> Tensor:
    """(G, G) float64 planning energy ``model.energy(p, goal)`` at every grid point."""
    e = model.energy(points, goal.expand_as(points)).double()
    _check_finite(e, "distance landscape")
    return e


@torch.no_grad()
def one_step_landscape(
    model, points: Tensor, action: Tensor, target: Tensor, chunk: int = 4096
) -> Tensor:
    """(G, G) float64 energy of one predictor step from every grid point.

    Args:
        points: (G, G, S) grid points; action: the first action, () int64 or (A,) float;
        target: (S,) the encoded true next state x2.
    """
    g1, g2, dim = points.shape
    flat = points.reshape(-1, dim)
    dtype = _model_dtype(model)
    out = []
    for lo in range(0, flat.shape[0], chunk):
        p = flat[lo : lo + chunk].to(dtype)
        acts = action.expand(p.shape[0], 1, *action.shape)
        nxt = model.rollout(p, acts)[:, -1]
        out.append(model.energy(nxt.double(), target.expand(p.shape[0], dim)).double())
    e = torch.cat(out).reshape(g1, g2)
    _check_finite(e, "one-step landscape")
    return e


def _model_dtype(model) -> torch.dtype:
    """The dtype the model computes in: its weight matrices' (the curvature's 0-d log c is
    float64 whatever the model's dtype)."""
    params = getattr(model, "parameters", None)
    if params is not None:
        for p in params():
            if p.ndim > 0:
                return p.dtype
    return torch.float32


def _check_finite(e: Tensor, what: str) -> None:
    if not torch.isfinite(e).all():
        bad = (~torch.isfinite(e)).nonzero()[0].tolist()
        raise FloatingPointError(f"{what}: non-finite energy at grid index {bad}")


@dataclass
class EpisodeStates:
    """The encoded states of one episode, as the planner sees them.

    ``states`` (T+1, S): x_1 .. x_{T+1} through the online projection (``encode``, what the
    predictor is fed); ``targets`` (T+1, S): the same through the goal projection (the EMA
    ``encode_target`` by default, what predictions are trained to match and what the planner
    uses as goal). None means "same as states".
    """

    episode_id: str
    task_id: str
    states: Tensor
    actions: Tensor  # (T,) int64 or (T, A) float
    targets: Tensor | None = None

    @property
    def start(self) -> Tensor:
        return self.states[0]

    @property
    def goal(self) -> Tensor:
        return (self.states if self.targets is None else self.targets)[-1]

    @property
    def next_target(self) -> Tensor:
        """x_2 as a target (what one step from x_1 should reach)."""
        return (self.states if self.targets is None else self.targets)[1]


@torch.no_grad()
def episode_landscape(
    model,
    episode: EpisodeStates,
    others: list[EpisodeStates],
    coords: Tensor,
    seed: int = 0,
) -> dict[str, Any]:
    """Both landscapes around one episode's start state (float64 geometry, JSON-able dict)."""
    geometry = model.geometry
    s, goal, x2 = episode.start.double(), episode.goal.double(), episode.next_target.double()
    frame = tangent_frame(
        geometry, s, goal, [(o.start.double(), o.goal.double()) for o in others], seed=seed
    )
    points = grid_points(geometry, s, frame, coords)
    distance = distance_landscape(model, points, goal)
    one_step = one_step_landscape(model, points, episode.actions[0], x2)
    return {
        "episode_id": episode.episode_id,
        "task_id": episode.task_id,
        "start_energy": float(model.energy(s, goal)),
        "goal_distance": frame.goal_distance,
        "goal_coords": [frame.goal_distance, 0.0],
        "u2_source": (
            others[frame.u2_source].episode_id
            if isinstance(frame.u2_source, int)
            else frame.u2_source
        ),
        "first_action": episode.actions[0].tolist(),
        "distance": distance.tolist(),
        "one_step": one_step.tolist(),
    }


def tangent_length(geometry, s: Tensor, goal: Tensor) -> float:
    """|logmap_s(goal)|_s: the goal's α coordinate, in grid units (= d(s, goal) on the ball;
    the L2 length |goal − s| in flat space, whose energy is the mean L1 instead)."""
    return float(riemannian_norm(geometry, s, geometry.logmap(s, goal)))


@torch.no_grad()
def auto_radius(geometry, episodes: list[EpisodeStates], factor: float = 1.5) -> float:
    """``factor`` × the largest goal α coordinate, so every goal lies inside the grid."""
    lengths = [tangent_length(geometry, e.start.double(), e.goal.double()) for e in episodes]
    radius = factor * max(lengths)
    if not radius > 0:
        raise ValueError("every selected episode has its goal equal to its start state")
    return radius


# ----------------------------------------------------------------------------- Gromov δ


def unique_rows(x: Tensor) -> Tensor:
    """(N, D) -> (M, D) distinct rows (episodes share observations), in first-seen order."""
    _, inverse = torch.unique(x, dim=0, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), x.shape[0], dtype=torch.long)
    first.scatter_reduce_(0, inverse, torch.arange(x.shape[0]), reduce="amin")
    return x[first.sort().values]


def latent_delta(
    points: Tensor, geometry, subsets: int, size: int, seed: int, base_points: int
) -> dict[str, Any]:
    """δ_rel distribution of ``points`` (N, S) under ``geometry``'s distance (see hyperbolicity)."""
    from geoworld_cli.geometry.hyperbolicity import delta_distribution

    return delta_distribution(
        points, geometry, subsets=subsets, size=size, seed=seed, base_points=base_points
    )


# ------------------------------------------------------------------------- curvature


def read_metrics(path: Path) -> list[tuple[int, dict[str, Any]]]:
    """(line number, object) of a metrics.jsonl; blank lines skipped, anything else DataError."""
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            raise DataError(path, f"line {lineno}", f"not valid JSON ({e.msg})") from e
        if not isinstance(obj, dict):
            raise DataError(path, f"line {lineno}", "expected a JSON object")
        rows.append((lineno, obj))
    return rows


def curvature_series(sft: Path | None, grl: Path | None) -> dict[str, Any]:
    """c against the global step: SFT lines as logged, GRL lines offset by the last SFT step.

    Only training records are used: lines without a "c" or with a "split" other than "train"
    (validation records) are skipped and counted. A "step" or "c" that is not a number is a
    DataError; non-finite c values are counted and left out of the series.
    """
    out: dict[str, Any] = {"phases": []}
    offset = 0
    for phase, path in (("sft", sft), ("grl", grl)):
        if path is None or not path.is_file():
            continue
        steps, cs = [], []
        skipped = non_finite = 0
        for lineno, obj in read_metrics(path):
            if "c" not in obj or obj.get("split", "train") != "train":
                skipped += 1  # validation records and lines without a curvature
                continue
            step, c = obj.get("step"), obj["c"]
            for key, value in (("step", step), ("c", c)):
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise DataError(
                        path, f"line {lineno} key '{key}'", f"got {value!r}, expected a number"
                    )
            if not math.isfinite(c):
                non_finite += 1
                continue
            steps.append(offset + step)
            cs.append(float(c))
        out["phases"].append(
            {
                "phase": phase,
                "path": str(path),
                "step_offset": offset,
                "steps": steps,
                "c": cs,
                "lines_skipped": skipped,
                "non_finite_c": non_finite,
            }
        )
        if steps:
            offset = max(steps)
    return out


# ----------------------------------------------------------------------------- the stage

STAGE_KEY = "landscape"
OUT_DIR = "landscape"


@dataclass
class LandscapeResult:
    skipped: bool
    out_dir: Path
    files: dict[str, str]  # artifact name -> path, e.g. "energy_distance.png"
    summary: dict[str, Any]  # the stage result (as recorded in the manifest)


@dataclass
class ModelRun:
    """A run with a trained model: which checkpoint, and its row label once loaded."""

    run: RunDir
    stage: str  # "sft" | "grl"
    checkpoint: Path
    label: str = ""
    geometry: str = ""


def model_runs(runs: list[RunDir], which: str) -> tuple[list[ModelRun], list[str]]:
    """The runs that have a checkpoint (``which``: auto/sft/grl), and notes on those without."""
    from geoworld_cli.run.artifacts import checkpoint_path

    found, notes = [], []
    for run in runs:
        stages = ("grl", "sft") if which == "auto" else (which,)
        for stage in stages:
            path = checkpoint_path(run, stage)
            if path is not None:
                found.append(ModelRun(run, stage, path))
                break
        else:
            notes.append(f"{run.root}: no {' or '.join(stages)} checkpoint; no landscape for it")
    return found, notes


def encode_episodes(model, run: RunDir, cfg: LandscapeConfig) -> tuple[list[EpisodeStates], Tensor]:
    """The run's ``cfg.split`` episodes in a seeded order, encoded, and their raw features.

    Returns the episodes (states (T+1, S)) and the raw features (E, T+1, D), same order.
    """
    from geoworld_cli.data.episodes import build_episodes
    from geoworld_cli.data.features import FeatureStore

    extract = run.find("extract").path("extract")
    store = FeatureStore.open(extract)
    built = build_episodes(store.dataset(), cfg.horizon, cfg.convention, split=cfg.split)
    episodes = store.available(built)  # drops episodes of videos whose extraction failed
    if len(episodes) < 2:
        raise RunError(
            f"{extract}: {len(episodes)} {cfg.split} episode(s) of horizon {cfg.horizon} "
            f"({cfg.convention}); the landscape needs at least 2 (the second gives u2)"
        )
    order = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(cfg.seed))
    episodes = [episodes[i] for i in order.tolist()]
    feats = torch.as_tensor(store.episode_states(episodes))
    states, targets = encode_states(model, feats, cfg.goal_projection)
    encoded = [
        EpisodeStates(e.episode_id, e.task_id, states[k], torch.as_tensor(e.actions), targets[k])
        for k, e in enumerate(episodes)
    ]
    return encoded, feats


@torch.no_grad()
def encode_states(model, feats: Tensor, goal_projection: str) -> tuple[Tensor, Tensor]:
    """(E, T+1, D) features -> online states and goal-projection states, each (E, T+1, S)."""
    x = feats.to(_model_dtype(model))
    states = model.encode(x)
    if goal_projection == "target" and hasattr(model, "encode_target"):
        return states, model.encode_target(x)
    return states, states


@torch.no_grad()
def model_landscapes(model, episodes: list[EpisodeStates], cfg: LandscapeConfig) -> dict[str, Any]:
    """Landscapes around the first ``cfg.episodes`` usable episodes of ``episodes``.

    An episode whose goal equals its start (u1 undefined) is skipped and listed. For each
    landscaped episode the following episodes of the list, in order, supply u2.
    """
    usable, degenerate = [], []
    for k, e in enumerate(episodes):
        d = tangent_length(model.geometry, e.start.double(), e.goal.double())
        (usable if d > 1e-9 else degenerate).append(k)
    chosen = usable[: cfg.episodes]
    if not chosen:
        raise RunError("every episode has its goal state equal to its start state")
    radius = cfg.radius or auto_radius(model.geometry, [episodes[k] for k in chosen])
    coords = grid_coordinates(cfg.grid, radius)
    results = [
        episode_landscape(
            model, episodes[k], episodes[k + 1 :] + episodes[:k], coords, seed=cfg.seed + k
        )
        for k in chosen
    ]
    return {
        "radius": radius,
        "coords": coords.tolist(),
        "episodes": results,
        "skipped_start_equals_goal": [episodes[k].episode_id for k in degenerate],
    }


def sr_by_horizon(runs: list[RunDir]) -> tuple[list[dict[str, Any]], str]:
    """Rows {label, sr: {horizon: SR}} and where they came from.

    From the first run's ``eval/results.json`` when its evaluate stage is up to date and
    covers exactly these runs; otherwise computed from the plans (SR does not depend on the
    mIoU convention).
    """
    from geoworld_cli.evaluation.report import build_report

    results = runs[0].path("eval", RESULTS_FILE)
    report = None
    if results.is_file() and runs[0].stage_state("evaluate")[0] == "up to date":
        saved = json.loads(results.read_text())
        if [r["path"] for r in saved.get("runs", [])] == [str(r.root) for r in runs]:
            report, source = saved, str(results)
    if report is None:
        report, source = build_report(runs), "plans"
    rows = [
        {"label": row["label"], "sr": {h: m["sr"] for h, m in row["horizons"].items()}}
        for row in report["rows"]
    ]
    return rows, source


def has_plans(runs: list[RunDir]) -> bool:
    from geoworld_cli.evaluation.report import find_plan_sets

    return any(find_plan_sets(r) for r in runs)


def metrics_paths(run: RunDir) -> dict[str, Path | None]:
    """``sft``/``grl`` -> metrics.jsonl of the run (or its --from source), None when absent."""
    out: dict[str, Path | None] = {}
    for stage in ("sft", "grl"):
        try:
            path = run.find(stage).path(stage, METRICS_FILE)
        except RunError:
            path = None
        out[stage] = path if path is not None and path.is_file() else None
    return out


def stage_inputs(runs: list[RunDir], models: list[ModelRun]) -> dict[str, Path]:
    """What the landscape reads: checkpoints, extracts, metrics, plans, the evaluation."""
    from geoworld_cli.evaluation.report import find_plan_sets

    inputs: dict[str, Path] = {}
    for m in models:
        inputs[f"{m.run.root}:checkpoint"] = m.checkpoint
        inputs[f"{m.run.root}:extract"] = m.run.find("extract").path("extract")
    for run in runs:
        for stage, path in metrics_paths(run).items():
            if path is not None:
                inputs[f"{run.root}:{stage}/{METRICS_FILE}"] = path
        for ps in find_plan_sets(run):
            inputs[f"{run.root}:{ps.key}"] = ps.folder
    inputs[f"{runs[0].root}:eval/{RESULTS_FILE}"] = runs[0].path("eval", RESULTS_FILE)
    return inputs


def run_landscape(runs: list[RunDir], cfg: LandscapeConfig, force: bool = False) -> LandscapeResult:
    """Energy landscapes, δ histograms, curvature trend, SR vs horizon into runs[0]/landscape/."""
    if not runs:
        raise RunError("landscape needs at least one --run")
    roots = [r.root.resolve() for r in runs]
    if len(set(roots)) != len(roots):
        raise RunError("the same run was given twice: " + ", ".join(str(r.root) for r in runs))
    for run in runs:
        run.read_manifest()  # a damaged run is an error, not "no trained model"
    models, notes = model_runs(runs, cfg.checkpoint)
    if not models:
        raise RunError(
            "no trained model in " + ", ".join(str(r.root) for r in runs) + "; run "
            "`geoworld sft` (and `geoworld grl`) first"
        )
    inputs = stage_inputs(runs, models)

    def body(ctx) -> dict[str, Any]:
        return _write_analysis(ctx.out, runs, models, notes, cfg)

    outcome = execute_stage(runs[0], STAGE_KEY, cfg, inputs, body, force=force, out_dir=OUT_DIR)
    result = outcome.result
    return LandscapeResult(
        skipped=outcome.skipped,
        out_dir=runs[0].path(OUT_DIR),
        files=dict(result.get("files", {})),
        summary=result,
    )


def _write_analysis(
    out: Path, runs: list[RunDir], models: list[ModelRun], notes: list[str], cfg: LandscapeConfig
) -> dict[str, Any]:
    """The stage body: every artifact into ``out``; returns the stage result."""
    from geoworld_cli.evaluation.report import run_name

    files: dict[str, str] = {}
    landscapes, deltas, feature_deltas = [], [], {}
    for m in models:
        entry, delta, extract, feats = _analyse_model(m, cfg)
        landscapes.append(entry)
        deltas.append(delta)
        if extract not in feature_deltas:
            feature_deltas[extract] = _feature_delta(extract, feats, cfg)
    _disambiguate(models, run_name)
    for m, entry, delta in zip(models, landscapes, deltas, strict=True):
        entry["label"] = delta["label"] = m.label
    feature_list = list(feature_deltas.values())
    for f in feature_list:
        suffix = f" [{Path(f['extract']).parent.name}]" if len(feature_list) > 1 else ""
        f["label"] = "encoder features (L2)" + suffix

    files |= _write_landscapes(out, landscapes)
    files |= _write_delta(out, deltas, feature_list)
    files |= _write_curvature(out, runs, models, notes)
    sr_files, sr_source = _write_sr(out, runs, notes)
    files |= sr_files
    return {
        "files": files,
        "models": [
            {
                "label": e["label"],
                "run": e["run"],
                "geometry": e["geometry"],
                "radius": e["radius"],
                "episodes": [x["episode_id"] for x in e["episodes"]],
                "start_energy": e["episodes"][0]["start_energy"],
            }
            for e in landscapes
        ],
        "delta": [
            {"label": d["label"], "mean": d["mean"], "std": d["std"], "size": d["size"]}
            for d in deltas + feature_list
        ],
        "sr_source": sr_source,
        "notes": notes,
    }


def _analyse_model(m: ModelRun, cfg: LandscapeConfig):
    """Load one model; its landscapes and latent δ. Returns (entry, delta, extract, features)."""
    from geoworld_cli.evaluation.report import CHECKPOINT_NAMES, GEOMETRY_NAMES
    from geoworld_cli.models.checkpoint import load_world_model

    model = load_world_model(m.checkpoint)
    model.eval()
    m.geometry = model.config.geometry
    m.label = f"{GEOMETRY_NAMES[m.geometry]} {CHECKPOINT_NAMES[m.stage]}"
    episodes, feats = encode_episodes(model, m.run, cfg)
    entry = {
        "run": str(m.run.root),
        "checkpoint": str(m.checkpoint),
        "stage": m.stage,
        "geometry": m.geometry,
        "curvature": float(model.geometry.c.detach()),
        **model_landscapes(model, episodes, cfg),
    }
    points = unique_rows(torch.stack([e.states for e in episodes]).flatten(0, 1).double())
    delta = {
        "run": str(m.run.root),
        "geometry": m.geometry,
        "distance": "hyperbolic" if m.geometry == "hyperbolic" else model.geometry.distance,
        "points": int(points.shape[0]),
        **latent_delta(
            points,
            model.geometry,
            cfg.delta_subsets,
            cfg.delta_size,
            cfg.seed,
            cfg.delta_base_points,
        ),
    }
    return entry, delta, str(m.run.find("extract").path("extract")), feats


def _feature_delta(extract: str, feats: Tensor, cfg: LandscapeConfig) -> dict[str, Any]:
    """δ of the raw encoder features (L2), the reference the latent spaces are compared to."""
    from geoworld_cli.geometry import Euclidean

    raw = unique_rows(feats.flatten(0, 1).double())
    return {
        "extract": extract,
        "distance": "l2",
        "points": int(raw.shape[0]),
        **latent_delta(
            raw, Euclidean("l2"), cfg.delta_subsets, cfg.delta_size, cfg.seed, cfg.delta_base_points
        ),
    }


def _write_landscapes(out: Path, landscapes: list[dict[str, Any]]) -> dict[str, str]:
    from geoworld_cli.analysis import plots

    atomic_write_json(out / "landscape.json", {"models": landscapes})
    files = {"landscape.json": str(out / "landscape.json")}
    titles = {
        "distance": ("latent distance to the goal around the start state", "energy to goal"),
        "one_step": (
            "energy after one predictor step (ground-truth first action) vs the next state",
            "one-step energy",
        ),
    }
    for kind, (title, zlabel) in titles.items():
        panels = [
            {
                "title": f"{e['label']} — {e['episodes'][0]['episode_id']}",
                "coords": e["coords"],
                "grid": e["episodes"][0][kind],
                "goal": e["episodes"][0]["goal_coords"],
                "zlabel": zlabel,
            }
            for e in landscapes
        ]
        path = plots.plot_landscapes(
            panels, out / f"energy_{kind}.png", title, source=str(out / "landscape.json")
        )
        files[path.name] = str(path)
    return files


def _write_delta(
    out: Path, deltas: list[dict[str, Any]], features: list[dict[str, Any]]
) -> dict[str, str]:
    from geoworld_cli.analysis import plots

    atomic_write_json(out / "delta.json", {"latent": deltas, "features": features})
    path = plots.plot_delta_histogram(
        deltas + features, out / "delta_hist.png", source=str(out / "delta.json")
    )
    return {"delta.json": str(out / "delta.json"), path.name: str(path)}


def _write_curvature(
    out: Path, runs: list[RunDir], models: list[ModelRun], notes: list[str]
) -> dict[str, str]:
    """curvature.json for every run with metrics; the PNG for the hyperbolic ones."""
    from geoworld_cli.analysis import plots
    from geoworld_cli.evaluation.report import GEOMETRY_NAMES, run_name

    curvature = []
    for run in runs:
        paths = metrics_paths(run)
        if not any(p is not None for p in paths.values()):
            continue
        model_run = next((m for m in models if m.run is run), None)
        geometry = model_run.geometry if model_run is not None else None
        curvature.append(
            {
                "run": str(run.root),
                "geometry": geometry,
                "label": GEOMETRY_NAMES.get(geometry, run_name(run)),
                **curvature_series(paths["sft"], paths["grl"]),
            }
        )
    names = [c["label"] for c in curvature]
    for c in curvature:
        if names.count(c["label"]) > 1:
            c["label"] += f" [{Path(c['run']).name}]"
    atomic_write_json(out / "curvature.json", {"runs": curvature})
    files = {"curvature.json": str(out / "curvature.json")}
    # Only the ball has a curvature to follow (the flat model logs c = 0 throughout).
    curved = [c for c in curvature if c["geometry"] != "euclidean"]
    if any(p["steps"] for c in curved for p in c["phases"]):
        path = plots.plot_curvature(
            curved, out / "curvature.png", source=str(out / "curvature.json")
        )
        files[path.name] = str(path)
    else:
        notes.append("no curvature values of a hyperbolic model in metrics.jsonl; no curvature.png")
    return files


def _write_sr(out: Path, runs: list[RunDir], notes: list[str]) -> tuple[dict[str, str], str | None]:
    from geoworld_cli.analysis import plots

    if not has_plans(runs):
        notes.append("no completed plan stage; no sr_vs_horizon.png")
        return {}, None
    rows, source = sr_by_horizon(runs)
    atomic_write_json(out / "sr_vs_horizon.json", {"source": source, "rows": rows})
    path = plots.plot_sr_vs_horizon(
        rows, out / "sr_vs_horizon.png", source=str(out / "sr_vs_horizon.json")
    )
    return {"sr_vs_horizon.json": str(out / "sr_vs_horizon.json"), path.name: str(path)}, source


def _disambiguate(models: list[ModelRun], run_name) -> None:
    """Append the run name to model labels that occur more than once."""
    counts: dict[str, int] = {}
    for m in models:
        counts[m.label] = counts.get(m.label, 0) + 1
    for m in models:
        if counts[m.label] > 1:
            m.label = f"{m.label} [{run_name(m.run)}]"
