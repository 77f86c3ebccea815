"""The plan stage and ``geoworld plan`` on a small synthetic world, end to end.

The fixture writes a real synthetic dataset folder (``world.json`` + ``states.json`` read by
``World.load``), a feature store with the feature-store writers (each observation is a fixed
random map of the true world state plus noise), and a ``tiny`` world model saved with
``save_world_model`` as the run's ``sft`` checkpoint.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.config import build_config
from geoworld_cli.data import features as fs
from geoworld_cli.data.episodes import build_episodes
from geoworld_cli.data.types import ProcedureDataset, Segment, Task, Video
from geoworld_cli.errors import ConfigError, RunError
from geoworld_cli.evaluation.metrics import plan_metrics
from geoworld_cli.planning.config import PlanConfig
from geoworld_cli.planning.plans_file import read_plans
from geoworld_cli.planning.registry import oracle_planner as _oracle_planner
from geoworld_cli.planning.stage import run_plan, search_gap_report
from geoworld_cli.run import RunDir, execute_stage
from geoworld_cli.world.world import (
    EMPTY_SLOT,
    STATES_FORMAT,
    WORLD_FORMAT,
    World,
    initial_state,
    state_to_json,
)

D = 16
MODEL = "model.safetensors"
EFFECTS = [
    {"op": "place", "slot": 0, "shape": 1},
    {"op": "paint", "slot": 0, "colour": 1},
    {"op": "fill", "slot": 0},
    {"op": "place", "slot": 1, "shape": 2},
    {"op": "paint", "slot": 1, "colour": 3},
    {"op": "lift", "slot": 0},
    {"op": "remove", "slot": 1},
]
TASKS = {"t0": [0, 1, 2, 3, 4], "t1": [0, 3, 5, 6]}
SCRIPTS = {
    "t0": [[0, 1, 2, 3, 4], [3, 4, 0, 1, 2], [0, 3, 1, 4, 2]],
    "t1": [[0, 5, 3, 6], [3, 6, 0, 5]],
}


def encode_state(state, proj: np.ndarray) -> np.ndarray:
    slots, hand, _marks = state
    onehot = []
    for k, c, f, r in slots:
        onehot += [k == i for i in range(6)] + [c == i for i in range(7)] + [f, r]
    onehot += [hand == h for h in (-1, 0, 1)]
    return np.tanh(np.asarray(onehot, dtype=np.float64) @ proj)


def build_dataset(root: Path, n_videos: int = 20, seed: int = 0):
    """(dataset, features by key, world) of a two-slot world; the last 6 videos are test."""
    rng = np.random.default_rng(seed)
    spec = {
        "format": WORLD_FORMAT,
        "kind": "procedural",
        "layout": "crosstask",
        "state_space": {"slots": [{"name": "left"}, {"name": "right"}]},
        "actions": [{"name": f"a{i}", "effect": e} for i, e in enumerate(EFFECTS)],
        "tasks": [
            {"task_id": t, "index": i, "name": t, "actions": a}
            for i, (t, a) in enumerate(TASKS.items())
        ],
    }
    world = World(spec, {}, root)
    proj = rng.normal(size=(2 * 15 + 3, D)) / 3
    start = initial_state([EMPTY_SLOT, EMPTY_SLOT])
    videos, recorded, feats = {}, {}, {}
    for v in range(n_videos):
        task = "t0" if v % 2 == 0 else "t1"
        script = SCRIPTS[task][v % len(SCRIPTS[task])]
        states = world.rollout(start, script)
        assert states is not None
        vid = f"vid{v:02d}"
        split = "test" if v >= n_videos - 6 else "train"
        segs = [Segment(i + 1, a, 2.0 * i, 2.0 * i + 1.5, i) for i, a in enumerate(script)]
        videos[vid] = Video(vid, task, segs, split=split, duration=2.0 * len(segs))
        recorded[vid] = {
            "task_id": task,
            "split": split,
            "actions": script,
            "states": [state_to_json(s) for s in states],
        }
        for i in range(len(script)):
            feats[(vid, i, "pre")] = encode_state(states[i], proj) + 0.05 * rng.normal(size=D)
            feats[(vid, i, "post")] = encode_state(states[i + 1], proj) + 0.05 * rng.normal(size=D)
    root.mkdir(parents=True, exist_ok=True)
    (root / "world.json").write_text(json.dumps(spec))
    (root / "states.json").write_text(json.dumps({"format": STATES_FORMAT, "videos": recorded}))
    tasks = {t: Task(t, t, [f"a{a}" for a in acts]) for t, acts in TASKS.items()}
    vocab = [f"a{i}" for i in range(len(EFFECTS))]
    ds = ProcedureDataset("synthetic", root, tasks, vocab, "synthetic", videos)
    return ds, feats, World.load(root)


def write_store(out: Path, ds: ProcedureDataset, feats: dict) -> None:
    from geoworld_cli.data.table import save_dataset_table

    keys = sorted(feats)
    rows: dict[str, list] = {c: [] for c in fs.FEATURE_COLUMNS if c != "feature"}
    for vid, i, kind in keys:
        video = ds.videos[vid]
        seg = video.segments[i]
        values = [vid, video.task_id, video.split, i, kind, seg.step, seg.action, seg.start,
                  seg.end, [0], "synthetic"]  # fmt: skip
        for col, value in zip(rows, values, strict=True):
            rows[col].append(value)
    matrix = np.stack([feats[k] for k in keys]).astype(np.float32)
    meta = {"format": fs.FORMAT, "work_id": "test", "part": 0, "rows": len(keys), "videos": []}
    fs.write_part(out / fs.FEATURES_DIR / fs.part_name(0), rows, matrix, D, meta)
    records = [
        {"video_id": v.video_id, "task_id": v.task_id, "split": v.split, "status": "ok",
         "segments": len(v.segments), "clips": 2 * len(v.segments), "part": 0}
        for v in ds.videos.values()
    ]  # fmt: skip
    fs.write_video_table(out / "videos.parquet", records)
    fs.write_failures_table(out / "failures.parquet", records)
    save_dataset_table(ds, out / "dataset.parquet")
    fs.write_info(
        out,
        {
            "work_id": "test",
            "dataset": "synthetic",
            "encoder": {"name": "synthetic", "dim": D},
            "dim": D,
            "observation": {"mode": "test"},
            "parts": [fs.part_name(0)],
            "rows": len(keys),
        },
    )


def make_model(geometry: str = "hyperbolic"):
    from geoworld_cli.models.config import ModelConfig
    from geoworld_cli.models.world_model import WorldModel

    torch.manual_seed(0)
    model = WorldModel(
        ModelConfig(preset="tiny", geometry=geometry, feature_dim=D, num_actions=len(EFFECTS))
    )
    with torch.no_grad():  # the untrained head is zero: give it weights so actions matter
        torch.nn.init.normal_(model.predictor.head.weight, std=0.5 * model.config.width**-0.5)
        torch.nn.init.normal_(model.predictor.action_encoder.weight, std=1.0)
    return model.eval()


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """(base run with extract + sft done, dataset, world, model)."""
    from geoworld_cli.models.checkpoint import save_world_model

    root = tmp_path_factory.mktemp("plan")
    ds, feats, world = build_dataset(root / "dataset")
    run = RunDir(root / "base")
    execute_stage(run, "extract", {"t": 1}, {}, lambda ctx: write_store(ctx.out, ds, feats) or {})
    model = make_model()
    execute_stage(
        run, "sft", {"t": 1}, {}, lambda ctx: save_world_model(model, ctx.out / MODEL) and {}
    )
    return run.root, ds, world, model


def new_run(tmp_path: Path, base_root: Path) -> RunDir:
    return RunDir(tmp_path / "run", source=RunDir(base_root, create=False))


def split_episodes(ds, horizon):
    return build_episodes(ds, horizon, convention="pdpp", split="test")


# ------------------------------------------------------------------------------ tests
def test_cem_stage_writes_plans_that_match_an_independent_recomputation(tmp_path, base):
    from geoworld_cli.data.features import FeatureStore

    base_root, ds, _, model = base
    run = new_run(tmp_path, base_root)
    cfg = PlanConfig(method="cem", horizons=[2, 3], samples=32, elites=4, iterations=3)
    res = run_plan(run, cfg)
    assert [s.key for s in res.sets] == ["plan.cem-sft-T2", "plan.cem-sft-T3"]
    store = FeatureStore.open(RunDir(base_root, create=False).path("extract"))
    for s in res.sets:
        eps = split_episodes(ds, s.horizon)
        table = pq.read_table(s.plans_path)
        assert table.column_names[:8] == [
            "episode_id", "video_id", "task_id", "horizon", "pred", "gt", "energy_pred", "energy_gt"
        ]  # fmt: skip
        plans = read_plans(s.plans_path)
        assert plans["episode_id"] == [e.episode_id for e in eps]
        assert plans["gt"] == [list(e.actions) for e in eps]
        assert plans["meta"]["config"]["samples"] == 32
        pred = torch.tensor(plans["pred"])
        assert pred.shape == (len(eps), s.horizon) and int(pred.max()) < len(EFFECTS)
        x = torch.from_numpy(store.episode_states(eps))
        with torch.no_grad():
            s1, goal = model.encode(x[:, 0]), model.encode_target(x[:, -1])
            for col, acts in (("energy_pred", pred), ("energy_gt", torch.tensor(plans["gt"]))):
                ref = model.energy(model.rollout_reference(s1, acts)[:, -1], goal)
                np.testing.assert_allclose(plans[col], ref.numpy(), rtol=1e-4, atol=1e-5)
        summary = json.loads((s.out_dir / "summary.json").read_text())
        assert summary["episodes"] == len(eps) and summary["geometry"] == "hyperbolic"
        expected = plan_metrics(np.array(plans["pred"]), np.array(plans["gt"]))
        assert summary["metrics"] == pytest.approx(expected)
        assert summary["episodes_per_s"] > 0


def test_stage_skips_when_up_to_date_and_reruns_on_relevant_changes(tmp_path, base):
    base_root = base[0]
    run = new_run(tmp_path, base_root)
    cfg = PlanConfig(method="cem", horizons=[2], samples=16, elites=4, iterations=2)
    first = run_plan(run, cfg).sets[0]
    assert not first.skipped
    plans_first = read_plans(first.plans_path)
    again = run_plan(run, cfg).sets[0]
    assert again.skipped and again.summary["episodes"] == first.summary["episodes"]
    perf = PlanConfig(method="cem", horizons=[2], samples=16, elites=4, iterations=2, max_batch=7)
    assert run_plan(run, perf).sets[0].skipped  # a performance knob: same plans
    changed = PlanConfig(method="cem", horizons=[2], samples=20, elites=4, iterations=2)
    assert not run_plan(run, changed).sets[0].skipped
    assert not run_plan(run, changed, force=True).sets[0].skipped
    # plans are deterministic: a forced rerun with max_batch=7 gives the same plans
    run_plan(run, perf, force=True)
    assert read_plans(first.plans_path)["pred"] == plans_first["pred"]


def test_exhaustive_stage_bounds_cem_and_reports_the_search_gap(tmp_path, base):
    base_root = base[0]
    run = new_run(tmp_path, base_root)
    run_plan(run, PlanConfig(method="cem", horizons=[2], samples=16, elites=4, iterations=2))
    run_plan(run, PlanConfig(method="exhaustive", horizons=[2], max_batch=50))
    cem = read_plans(run.path("plans", "cem-sft-T2", "plans.parquet"))
    exact = read_plans(run.path("plans", "exhaustive-sft-T2", "plans.parquet"))
    assert exact["sequences"] == [len(EFFECTS) ** 2] * len(exact["pred"])
    assert all(x <= c + 1e-5 for x, c in zip(exact["energy_pred"], cem["energy_pred"], strict=True))
    assert all(x <= g + 1e-5 for x, g in zip(exact["energy_pred"], exact["energy_gt"], strict=True))
    gap = search_gap_report(run, "sft", 2)
    found = np.mean(
        [c <= x + 1e-5 for x, c in zip(exact["energy_pred"], cem["energy_pred"], strict=True)]
    )
    assert gap is not None and gap["found"] == pytest.approx(found)
    assert gap["energy_ratio"] >= 1.0 - 1e-6


def test_exhaustive_over_the_limit_is_refused_before_any_work(tmp_path, base):
    run = new_run(tmp_path, base[0])
    with pytest.raises(ConfigError, match="7\\^3 = 343 sequences exceeds the limit of 100"):
        run_plan(run, PlanConfig(method="exhaustive", horizons=[3], exhaustive_limit=100))
    assert run.record("plan.exhaustive-sft-T3")["status"] == "failed"


def test_model_free_baselines_through_the_stage(tmp_path, base):
    base_root, ds, world, _ = base
    run = new_run(tmp_path, base_root)
    for method in ("random", "retrieval", "oracle"):
        res = run_plan(run, PlanConfig(method=method, horizons=[3]))
        assert res.sets[0].key == f"plan.{method}-none-T3"
    eps = split_episodes(ds, 3)
    rnd = read_plans(run.path("plans", "random-none-T3", "plans.parquet"))
    assert rnd["energy_pred"] == [None] * len(eps) and rnd["energy_gt"] == [None] * len(eps)
    ret = read_plans(run.path("plans", "retrieval-none-T3", "plans.parquet"))
    train = {e.episode_id: list(e.actions) for e in build_episodes(ds, 3, split="train")}
    for pred, rid in zip(ret["pred"], ret["retrieved"], strict=True):
        assert train[rid] == pred
    orc = read_plans(run.path("plans", "oracle-none-T3", "plans.parquet"))
    for ep, pred, n in zip(eps, orc["pred"], orc["valid_sequences"], strict=True):
        states = world.boundary_states(ep.video_id)
        goal = states[ep.segment_indices[-1] + 1]
        assert world.rollout(states[ep.segment_indices[0]], pred)[-1] == goal
        assert n >= 1
    assert all(orc["reached"])
    summary = json.loads(run.path("plans", "oracle-none-T3", "summary.json").read_text())
    assert summary["oracle_reached"] == 1.0 and summary["metrics"]["sr"] > 0


def test_task_restricted_cem_is_its_own_stage(tmp_path, base):
    base_root, ds, _, _ = base
    run = new_run(tmp_path, base_root)
    cfg = PlanConfig(
        method="cem", horizons=[2], samples=16, elites=4, iterations=2, restrict_to_task=True
    )
    res = run_plan(run, cfg)
    assert res.sets[0].key == "plan.cem_task-sft-T2"
    plans = read_plans(res.sets[0].plans_path)
    for task, pred in zip(plans["task_id"], plans["pred"], strict=True):
        assert set(pred) <= set(TASKS[task])


def test_config_and_input_errors_are_clear(tmp_path, base):
    with pytest.raises(ConfigError, match="checkpoint"):
        build_config(PlanConfig, {"method": "random", "checkpoint": "sft"})
    with pytest.raises(ConfigError, match="checkpoint"):
        build_config(PlanConfig, {"method": "cem", "checkpoint": "none"})
    with pytest.raises(ConfigError, match="unknown key 'sample'"):
        build_config(PlanConfig, {"sample": 3})
    ds = base[1]
    fake = ProcedureDataset("crosstask", tmp_path, ds.tasks, ds.vocabulary, "merged", ds.videos)
    with pytest.raises(ConfigError, match="needs a synthetic dataset"):
        _oracle_planner(PlanConfig(method="oracle"), fake, len(ds.vocabulary))
    lone = RunDir(tmp_path / "lone", source=RunDir(base[0], create=False))
    with pytest.raises(RunError, match="stage 'grl' has not completed"):
        run_plan(lone, PlanConfig(method="cem", checkpoint="grl", horizons=[2]))


def test_cli_plan_json_table_and_errors(tmp_path, base):
    runner = CliRunner()
    run = tmp_path / "cli"
    args = ["plan", "--run", str(run), "--from", str(base[0]), "-T", "2", "-T", "3"]
    out = runner.invoke(app, [*args, "--method", "random", "--method", "retrieval", "--json"])
    assert out.exit_code == 0, out.output
    doc = json.loads(out.stdout)
    assert [p["key"] for p in doc["plans"]] == [
        "plan.random-none-T2", "plan.random-none-T3",
        "plan.retrieval-none-T2", "plan.retrieval-none-T3",
    ]  # fmt: skip
    table = runner.invoke(app, [*args, "--method", "random", "--no-progress"])
    assert table.exit_code == 0, table.output
    rows = [line for line in table.stdout.splitlines() if "random" in line]
    assert len(rows) == 2 and all("none" in r for r in rows)  # T=2 and T=3, both up to date
    assert "is up to date" in table.output
    bad = runner.invoke(app, [*args, "--method", "exhaustive", "--exhaustive-limit", "10"])
    assert bad.exit_code == 2 and "exceeds the limit of 10" in bad.output
    bad = runner.invoke(app, [*args, "--method", "cem", "--elites", "900"])
    assert bad.exit_code == 2 and "elites" in bad.output
    bad = runner.invoke(app, [*args, "--method", "random", "--checkpoint", "sft"])
    assert bad.exit_code == 2 and "uses no world model" in bad.output


def test_task_vocabulary_uses_training_annotations_only():
    from pathlib import Path

    from geoworld_cli.data.types import ProcedureDataset, Segment, Task, Video
    from geoworld_cli.planning.episodes import task_vocabulary

    def video(vid, task, actions, split):
        segs = [Segment(step=a + 1, action=a, start=i, end=i + 0.5) for i, a in enumerate(actions)]
        return Video(vid, task, segs, split=split)

    ds = ProcedureDataset(
        name="synthetic",
        root=Path("."),
        tasks={"A": Task("A", "a", []), "B": Task("B", "b", [])},
        vocabulary=["s0", "s1", "s2", "s3"],
        vocabulary_name="merged",
        videos={
            "v1": video("v1", "A", [0, 1], "train"),
            "v2": video("v2", "A", [3], "test"),  # a test-only step never becomes a candidate
            "v3": video("v3", "B", [2], "test"),  # no training video: the whole vocabulary
        },
    )
    assert task_vocabulary(ds) == {"A": [0, 1], "B": [0, 1, 2, 3]}
