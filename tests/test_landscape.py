"""Analysis: energy landscapes (closed forms), Gromov δ, curvature series, PNGs, the stage, CLI.

Closed forms used:
- flat L2 space: p(α, β) = s + α u1 + β u2 with u1 = (g − s)/|g − s| and u2 ⟂ u1 unit, so
  |p − g| = sqrt((α − D)² + β²), D = |g − s|;
- Poincaré ball of curvature −c: (α, β) is a tangent vector of Riemannian length r = √(α²+β²)
  at angle θ to the geodesic s→g (cos θ = α/r), so by the hyperbolic law of cosines
  cosh(√c d) = cosh(√c r)·cosh(√c D) − sinh(√c r)·sinh(√c D)·cos θ.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from geoworld_cli.analysis.surfaces import (
    EpisodeStates,
    distance_landscape,
    episode_landscape,
    grid_coordinates,
    grid_points,
    one_step_landscape,
    tangent_frame,
)
from geoworld_cli.analysis.trends import curvature_series, latent_delta, unique_rows
from geoworld_cli.errors import DataError
from geoworld_cli.geometry import Euclidean, PoincareBall
from geoworld_cli.geometry.hyperbolicity import relative_delta

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class TranslationModel:
    """Stand-in world model in flat space: action a moves a state by ``shifts[a]``."""

    def __init__(self, geometry, shifts: torch.Tensor):
        self.geometry = geometry
        self.shifts = shifts

    def energy(self, states, goal):
        return self.geometry.dist(states, goal)

    def rollout(self, s1, actions):
        out, state = [], s1
        for t in range(actions.shape[1]):
            state = state + self.shifts[actions[:, t]].to(state.dtype)
            out.append(state)
        return torch.stack(out, 1)


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _ball_point(ball, dim, scale, seed):
    v = torch.randn(dim, generator=_gen(seed), dtype=torch.float64) * scale
    return ball.expmap0(v)


def test_flat_l2_energy_matches_closed_form():
    geo = Euclidean("l2")
    model = TranslationModel(geo, torch.zeros(1, 5))
    g = _gen(1)
    s, goal, s2, g2 = (torch.randn(5, generator=g, dtype=torch.float64) for _ in range(4))
    frame = tangent_frame(geo, s, goal, [(s2, g2)])
    D = float((goal - s).norm())
    assert frame.goal_distance == pytest.approx(D, rel=1e-12)
    assert frame.u2_source == 0
    coords = grid_coordinates(9, 2.0)
    e = distance_landscape(model, grid_points(geo, s, frame, coords), goal).numpy()
    a, b = np.meshgrid(coords.numpy(), coords.numpy(), indexing="ij")
    np.testing.assert_allclose(e, np.sqrt((a - D) ** 2 + b**2), rtol=1e-12, atol=1e-12)
    # u2 is the other trajectory's displacement g2 - s2, orthogonalised against u1.
    w = (g2 - s2).numpy()
    u1 = ((goal - s) / D).numpy()
    w = w - (w @ u1) * u1
    np.testing.assert_allclose(frame.u2.numpy(), w / np.linalg.norm(w), atol=1e-12)


@pytest.mark.parametrize("c", [0.5, 2.0])
def test_ball_energy_matches_hyperbolic_law_of_cosines(c):
    ball = PoincareBall(c=c)
    model = TranslationModel(ball, torch.zeros(1, 6))
    s = _ball_point(ball, 6, 0.4, 2)
    goal = _ball_point(ball, 6, 0.4, 3)
    others = [(_ball_point(ball, 6, 0.4, 4), _ball_point(ball, 6, 0.4, 5))]
    frame = tangent_frame(ball, s, goal, others)
    lam = float(ball.lambda_x(s))
    # Orthonormal in the Riemannian metric at s: <u, v>_s = λ_s² <u, v>.
    assert lam**2 * float(frame.u1 @ frame.u2) == pytest.approx(0.0, abs=1e-12)
    assert lam * float(frame.u1.norm()) == pytest.approx(1.0, rel=1e-12)
    assert lam * float(frame.u2.norm()) == pytest.approx(1.0, rel=1e-12)
    D = float(ball.dist(s, goal))
    assert frame.goal_distance == pytest.approx(D, rel=1e-9)
    coords = grid_coordinates(11, 1.2 * D)
    points = grid_points(ball, s, frame, coords)
    e = distance_landscape(model, points, goal).numpy()
    sc = math.sqrt(c)
    a, b = np.meshgrid(coords.numpy(), coords.numpy(), indexing="ij")
    r = np.sqrt(a**2 + b**2)
    cos_t = np.divide(a, r, out=np.ones_like(a), where=r > 0)
    cosh_d = np.cosh(sc * r) * np.cosh(sc * D) - np.sinh(sc * r) * np.sinh(sc * D) * cos_t
    expected = np.arccosh(np.maximum(cosh_d, 1.0)) / sc
    np.testing.assert_allclose(e, expected, rtol=1e-7, atol=1e-7)
    # Grid points lie at geodesic distance r from s.
    np.testing.assert_allclose(ball.dist(points, s).numpy(), r, rtol=1e-7, atol=1e-9)


def test_ball_energy_decreases_along_u1_up_to_the_goal():
    ball = PoincareBall(c=1.0)
    model = TranslationModel(ball, torch.zeros(1, 4))
    s = _ball_point(ball, 4, 0.5, 7)
    goal = _ball_point(ball, 4, 0.5, 8)
    frame = tangent_frame(ball, s, goal, [(_ball_point(ball, 4, 0.5, 9), s)])
    D = frame.goal_distance
    alphas = torch.linspace(0.0, D, 25, dtype=torch.float64)
    pts = ball.expmap(s.expand(25, -1), alphas[:, None] * frame.u1)
    e = model.energy(pts, goal.expand(25, -1)).numpy()
    assert np.all(np.diff(e) < 0)  # strictly decreasing up to the goal
    np.testing.assert_allclose(e, D - alphas.numpy(), atol=1e-7)
    assert e[-1] == pytest.approx(0.0, abs=1e-6)  # reaches the goal at α = D


def test_parallel_other_falls_back_to_random_direction():
    geo = Euclidean("l2")
    s = torch.zeros(3, dtype=torch.float64)
    goal = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    frame = tangent_frame(geo, s, goal, [(s, 2 * goal)], seed=3)
    assert frame.u2_source == "random"
    assert float(frame.u1 @ frame.u2) == pytest.approx(0.0, abs=1e-12)
    assert float(frame.u2.norm()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="coincides"):
        tangent_frame(geo, s, s.clone(), [])


def test_a_frame_too_far_out_says_where_the_state_is_and_what_to_do():
    """On the hyperboloid, states 60 from the origin (x_0 ~ 1e13) lose their tangent
    directions to float64 rounding: the error names the distance and the scaled projection
    (what a raw projection of unnormalised features under the paper objective gives);
    10 from the origin the frame is found and its message would not mention it."""
    from geoworld_cli.geometry.lorentz import Lorentz

    geo = Lorentz(c=0.9)
    torch.manual_seed(0)
    v = torch.randn(4, 16, dtype=torch.float64)
    v = v / v.norm(dim=-1, keepdim=True)
    near = geo.expmap0(v * 5.0)  # d(o, x) = 2|v| = 10
    frame = tangent_frame(geo, near[0], near[1], [(near[2], near[3])])
    assert frame.u2_source == 0
    far = geo.expmap0(v * 30.0)  # d(o, x) = 60
    with pytest.raises(ValueError, match=r"distance 60 from the origin.*--projection scaled"):
        tangent_frame(geo, far[0], far[1], [(far[2], far[3])])


def test_one_step_landscape_closed_form():
    geo = Euclidean("l2")
    shifts = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.2, 0.5]], dtype=torch.float64)
    model = TranslationModel(geo, shifts)
    g = _gen(11)
    states = torch.randn(4, 3, generator=g, dtype=torch.float64)  # x1, x2, x3, goal
    other = torch.randn(4, 3, generator=g, dtype=torch.float64)
    ep = EpisodeStates("e", "t", states, torch.tensor([1, 0, 0]))
    oth = EpisodeStates("o", "t", other, torch.tensor([0, 0, 0]))
    coords = grid_coordinates(7, 1.5)
    out = episode_landscape(model, ep, [oth], coords)
    frame = tangent_frame(geo, states[0], states[-1], [(other[0], other[-1])])
    a, b = np.meshgrid(coords.numpy(), coords.numpy(), indexing="ij")
    p = (
        states[0].numpy()
        + a[..., None] * frame.u1.numpy()
        + b[..., None] * frame.u2.numpy()
        + shifts[1].numpy()
    )
    expected = np.linalg.norm(p - states[1].numpy(), axis=-1)
    np.testing.assert_allclose(np.array(out["one_step"]), expected, atol=1e-6)
    assert out["u2_source"] == "o"
    assert out["goal_coords"][0] == pytest.approx(float((states[-1] - states[0]).norm()))
    direct = one_step_landscape(
        model, grid_points(geo, states[0], frame, coords), torch.tensor(1), states[1]
    )
    np.testing.assert_allclose(direct.numpy(), expected, atol=1e-6)


def test_delta_matches_relative_delta_on_the_same_points():
    ball = PoincareBall(c=1.0)
    pts = ball.expmap0(torch.randn(30, 5, generator=_gen(5), dtype=torch.float64) * 0.7)
    out = latent_delta(pts, ball, subsets=2, size=30, seed=0, base_points=30)
    ref = relative_delta(ball.cdist(pts, pts).double(), exact=True)
    assert out["values"] == pytest.approx([ref, ref], rel=1e-5)
    assert out["mean"] == pytest.approx(ref, rel=1e-5)
    assert 0.0 <= ref <= 1.0


def test_unique_rows_keeps_first_seen_order():
    x = torch.tensor([[3.0, 1.0], [1.0, 2.0], [3.0, 1.0], [0.0, 0.0], [1.0, 2.0]])
    assert unique_rows(x).tolist() == [[3.0, 1.0], [1.0, 2.0], [0.0, 0.0]]


def test_curvature_series_offsets_grl_and_checks_lines(tmp_path):
    sft = tmp_path / "sft.jsonl"
    grl = tmp_path / "grl.jsonl"
    sft.write_text(
        "\n".join(
            json.dumps(r)
            for r in [
                {"step": 1, "lr": 1e-3, "loss": 2.0, "c": 1.0, "spread": 0.1},
                {"step": 2, "lr": 1e-3, "loss": 1.5, "c": 1.2, "spread": 0.1},
                {"step": 2, "eval_loss": 1.7},  # no c: skipped and counted
                {"step": 2, "split": "val", "loss": 1.8, "c": 1.2},  # validation: skipped
                {"step": 3, "lr": 1e-3, "loss": 1.2, "c": 1.5, "spread": 0.1},
            ]
        )
        + "\n\n"
    )
    grl.write_text(
        json.dumps({"step": 1, "lr": 1e-4, "loss": 0.9, "c": 1.6, "spread": 0.2})
        + "\n"
        + json.dumps({"step": 2, "lr": 1e-4, "loss": 0.8, "c": 1.7, "spread": 0.2})
        + "\n"
    )
    out = curvature_series(sft, grl)
    sft_p, grl_p = out["phases"]
    assert sft_p["steps"] == [1, 2, 3] and sft_p["c"] == [1.0, 1.2, 1.5]
    assert sft_p["lines_skipped"] == 2
    assert grl_p["step_offset"] == 3
    assert grl_p["steps"] == [4, 5] and grl_p["c"] == [1.6, 1.7]
    assert curvature_series(None, grl)["phases"][0]["steps"] == [1, 2]

    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"step": 1, "c": 1.0}\n{"step": 2, "c": \n')
    with pytest.raises(DataError, match=r"bad\.jsonl:line 2"):
        curvature_series(bad, None)
    bad.write_text('{"step": 1, "c": "high"}\n')
    with pytest.raises(DataError, match="expected a number"):
        curvature_series(bad, None)


def _png_size(path):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_plots_are_valid_pngs(tmp_path):
    from geoworld_cli.analysis import plots

    coords = np.linspace(-1, 1, 5)
    grid = (coords[:, None] ** 2 + coords[None, :] ** 2).tolist()
    panel = {"title": "m", "coords": coords.tolist(), "grid": grid, "goal": [0.5, 0.0]}
    files = [
        plots.plot_landscapes([panel, panel], tmp_path / "l.png", "t"),
        plots.plot_delta_histogram(
            [{"label": "a", "values": [0.1, 0.2, 0.15], "mean": 0.15}], tmp_path / "d.png"
        ),
        plots.plot_curvature(
            [
                {
                    "label": "GeoWorld",
                    "phases": [
                        {"phase": "sft", "steps": [1, 2], "c": [1.0, 1.1], "step_offset": 0},
                        {"phase": "grl", "steps": [3, 4], "c": [1.1, 1.3], "step_offset": 2},
                    ],
                }
            ],
            tmp_path / "c.png",
        ),
        plots.plot_sr_vs_horizon(
            [{"label": "GeoWorld SFT", "sr": {"3": 20.0, "4": 10.0}}], tmp_path / "s.png"
        ),
    ]
    for f in files:
        w, h = _png_size(f)
        assert w > 100 and h > 100
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temp files


# ------------------------------------------------------------------------------ the stage

FEATURE_DIM, NUM_ACTIONS, HORIZON = 8, 5, 3
SEGMENTS = 4  # per video: pdpp T=3 gives 2 episodes per video


def build_store(out, seed: int = 0):
    """A real feature store (``data/features.py`` format) of 2 train + 4 test videos.

    Returns (dataset, features by (video_id, segment index, kind)).
    """
    from geoworld_cli.data import features as fs
    from geoworld_cli.data.table import save_dataset_table
    from geoworld_cli.data.types import ProcedureDataset, Segment, Task, Video

    rng = np.random.default_rng(seed)
    vocab = [f"a{i}" for i in range(NUM_ACTIONS)]
    videos, feats = {}, {}
    for v in range(6):
        vid = f"v{v}"
        acts = rng.integers(0, NUM_ACTIONS, SEGMENTS).tolist()
        segs = [Segment(i + 1, a, 2.0 * i, 2.0 * i + 1.5, i) for i, a in enumerate(acts)]
        split = "train" if v < 2 else "test"
        videos[vid] = Video(vid, "t1", segs, split=split, duration=2.0 * SEGMENTS)
        for i in range(SEGMENTS):
            for kind in ("pre", "post"):
                feats[(vid, i, kind)] = rng.normal(size=FEATURE_DIM).astype(np.float32)
    ds = ProcedureDataset("synthetic", out, {"t1": Task("t1", "t1", vocab)}, vocab, "x", videos)
    keys = sorted(feats)
    rows: dict[str, list] = {c: [] for c in fs.FEATURE_COLUMNS if c != "feature"}
    for vid, i, kind in keys:
        seg = videos[vid].segments[i]
        values = [vid, "t1", videos[vid].split, i, kind, seg.step, seg.action, seg.start,
                  seg.end, [0], "test"]  # fmt: skip
        for col, value in zip(rows, values, strict=True):
            rows[col].append(value)
    meta = {"format": fs.FORMAT, "work_id": "w", "part": 0, "rows": len(keys), "videos": []}
    matrix = np.stack([feats[k] for k in keys])
    fs.write_part(out / fs.FEATURES_DIR / fs.part_name(0), rows, matrix, FEATURE_DIM, meta)
    records = [
        {
            "video_id": v.video_id,
            "task_id": "t1",
            "split": v.split,
            "status": "ok",
            "segments": SEGMENTS,
            "clips": 2 * SEGMENTS,
            "part": 0,
        }
        for v in videos.values()
    ]
    fs.write_video_table(out / "videos.parquet", records)
    fs.write_failures_table(out / "failures.parquet", records)
    save_dataset_table(ds, out / "dataset.parquet")
    info = {"work_id": "w", "encoder": {"name": "test", "dim": FEATURE_DIM}, "dim": FEATURE_DIM}
    info |= {"observation": {"mode": "test"}, "parts": [fs.part_name(0)], "rows": len(keys)}
    fs.write_info(out, info)
    return ds, feats


def expected_episode(model, feats, episode_id: str):
    """(s, goal, x2 target) of a pdpp episode "<video>/T3/<k>" from the raw feature dict."""
    vid, _, k = episode_id.split("/")
    w = int(k)
    keys = [(vid, w, "pre")] + [(vid, w + t, "post") for t in range(HORIZON)]
    x = torch.as_tensor(np.stack([feats[key] for key in keys]))
    with torch.no_grad():
        return model.encode(x[0]).double(), model.encode_target(x).double()


def _train_record(run, stage: str, geometry: str, seed: int, cs: list[float]):
    """A completed sft/grl stage: a real WorldModel checkpoint and a metrics.jsonl."""
    from geoworld_cli.models.checkpoint import save_world_model
    from geoworld_cli.models.config import ModelConfig
    from geoworld_cli.models.world_model import WorldModel
    from geoworld_cli.run import execute_stage

    torch.manual_seed(seed)
    model = WorldModel(
        ModelConfig(
            preset="tiny", geometry=geometry, feature_dim=FEATURE_DIM, num_actions=NUM_ACTIONS
        )
    )
    with torch.no_grad():  # an EMA target that has drifted from the online projection
        w = model.target_projection.linear.weight
        w.add_(0.3 * torch.randn_like(w))
        torch.nn.init.normal_(model.predictor.head.weight, std=0.5 * model.config.width**-0.5)

    def body(ctx):
        save_world_model(model, ctx.out / "model.safetensors")
        lines = [
            json.dumps({"step": i + 1, "lr": 1e-3, "loss": 1.0, "c": c, "spread": 0.1})
            for i, c in enumerate(cs)
        ]
        (ctx.out / "metrics.jsonl").write_text("\n".join(lines) + "\n")
        return {}

    execute_stage(run, stage, {"geometry": geometry}, {}, body)
    return model.eval()


@pytest.fixture
def model_runs(tmp_path):
    """Two runs (hyperbolic with sft + grl, Euclidean with sft) sharing one extract (--from)."""
    from test_report import CASE, write_plan

    from geoworld_cli.run import RunDir, execute_stage

    base = RunDir(tmp_path / "base")
    built: dict = {}

    def extract(ctx):
        built["ds"], built["feats"] = build_store(ctx.out)
        return {}

    execute_stage(base, "extract", {}, {}, extract)
    hyp = RunDir(tmp_path / "hyp", source=RunDir(base.root, create=False))
    euc = RunDir(tmp_path / "euclid", source=RunDir(base.root, create=False))
    models = {
        "hyp": _train_record(hyp, "sft", "hyperbolic", 0, [1.0, 1.1, 1.3]),
        "euc": _train_record(euc, "sft", "euclidean", 1, [0.0, 0.0]),
        "hyp_grl": _train_record(hyp, "grl", "hyperbolic", 2, [1.4, 1.5]),
        "feats": built["feats"],
    }
    write_plan(hyp, "cem", "sft", 3, CASE)
    write_plan(hyp, "cem", "grl", 3, CASE[:2])
    write_plan(euc, "cem", "sft", 3, CASE[:4])
    write_plan(euc, "cem", "sft", 4, [("f0", "t1", [1, 2, 3, 4], [1, 2, 3, 4], 0.0, 0.0)])
    return hyp, euc, models


def _assert_same_weights(a, b):
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert na == nb and torch.equal(pa, pb)


def test_landscape_stage(model_runs):
    from geoworld_cli.analysis.config import LandscapeConfig
    from geoworld_cli.analysis.landscape import run_landscape
    from geoworld_cli.evaluation.evaluate import EvaluateConfig, run_evaluate
    from geoworld_cli.models.checkpoint import load_world_model

    hyp, euc, models = model_runs
    cfg = LandscapeConfig(grid=9, episodes=2, delta_subsets=2, delta_size=64, delta_base_points=64)
    res = run_landscape([hyp, euc], cfg)
    assert not res.skipped and res.out_dir == hyp.path("landscape")
    for name in (
        "energy_distance.png",
        "energy_one_step.png",
        "delta_hist.png",
        "curvature.png",
        "sr_vs_horizon.png",
    ):
        w, h = _png_size(res.out_dir / name)
        assert w > 100 and h > 100

    data = json.loads((res.out_dir / "landscape.json").read_text())
    by_label = {m["label"]: m for m in data["models"]}
    assert sorted(by_label) == ["Euclidean SFT", "GeoWorld SFT+GRL"]  # grl preferred
    hyp_model = load_world_model(hyp.path("grl", "model.safetensors"))
    _assert_same_weights(hyp_model, models["hyp_grl"])
    feats = models["feats"]
    m = by_label["GeoWorld SFT+GRL"]
    assert len(m["episodes"]) == 2 and m["radius"] > 0
    assert by_label["Euclidean SFT"]["episodes"][0]["episode_id"] == m["episodes"][0]["episode_id"]
    for e in m["episodes"]:
        assert e["episode_id"].split("/")[0] in {"v2", "v3", "v4", "v5"}  # test videos only
        s, targets = expected_episode(hyp_model, feats, e["episode_id"])
        with torch.no_grad():
            d = float(hyp_model.geometry.dist(s, targets[-1]))
        grid = np.array(e["distance"])
        assert grid.shape == (9, 9)
        assert grid[4, 4] == pytest.approx(d, rel=1e-6)  # the centre is s itself
        assert e["goal_distance"] == pytest.approx(d, rel=1e-6)
        assert e["start_energy"] == pytest.approx(d, rel=1e-6)
        assert m["radius"] >= d
        # Along u1 (β = 0) the distance to the goal is |d − α| exactly (a geodesic).
        alphas = np.array(m["coords"])
        np.testing.assert_allclose(grid[:, 4], np.abs(d - alphas), rtol=1e-5, atol=1e-5)
    # One-step landscape at s equals the model's own one-step prediction error.
    e0 = m["episodes"][0]
    s, targets = expected_episode(hyp_model, feats, e0["episode_id"])
    with torch.no_grad():
        a1 = torch.tensor([e0["first_action"]])
        nxt = hyp_model.rollout(s[None].float(), a1[None])[:, -1]
        ref = float(hyp_model.energy(nxt.double(), targets[1]))
    assert np.array(e0["one_step"])[4, 4] == pytest.approx(ref, rel=1e-5)

    # δ JSON equals relative_delta of the same (deduplicated) latent states.
    delta = json.loads((res.out_dir / "delta.json").read_text())
    lat = {d["label"]: d for d in delta["latent"]}["GeoWorld SFT+GRL"]
    # Test observations used by T=3 episodes: per video pre 0, pre 1, post 0..3 -> 6 x 4 = 24.
    test_keys = [
        (f"v{v}", i, kind) for v in range(2, 6) for i, kind in
        [(0, "pre"), (1, "pre"), (0, "post"), (1, "post"), (2, "post"), (3, "post")]
    ]  # fmt: skip
    with torch.no_grad():
        pts = hyp_model.encode(torch.as_tensor(np.stack([feats[k] for k in test_keys]))).double()
        ref = relative_delta(hyp_model.geometry.cdist(pts, pts).double(), exact=True)
    assert lat["points"] == 24 and lat["size"] == 24
    assert lat["values"] == pytest.approx([ref, ref], rel=1e-5)
    feat = delta["features"]
    assert len(feat) == 1 and feat[0]["points"] == 24  # one extract, shared through --from
    raw = torch.as_tensor(np.stack([feats[k] for k in test_keys])).double()
    assert feat[0]["mean"] == pytest.approx(relative_delta(torch.cdist(raw, raw), exact=True))

    curv = json.loads((res.out_dir / "curvature.json").read_text())
    runs = {r["label"]: r for r in curv["runs"]}
    assert sorted(runs) == ["Euclidean", "GeoWorld"]
    assert runs["Euclidean"]["phases"][0]["c"] == [0.0, 0.0]  # in the JSON, not plotted
    sft_p, grl_p = runs["GeoWorld"]["phases"]
    assert sft_p["steps"] == [1, 2, 3] and grl_p["steps"] == [4, 5]
    assert grl_p["c"] == [1.4, 1.5]

    sr = json.loads((res.out_dir / "sr_vs_horizon.json").read_text())
    assert sr["source"] == "plans"
    rows = {r["label"]: r["sr"] for r in sr["rows"]}
    assert rows["GeoWorld SFT"] == {"3": pytest.approx(20.0)}
    assert rows["Euclidean SFT"] == {"3": pytest.approx(25.0), "4": 100.0}

    again = run_landscape([hyp, euc], cfg)
    assert again.skipped and again.summary == res.summary

    # After `evaluate` of the same runs, SR comes from its results.json (and the stage reruns).
    run_evaluate([hyp, euc], EvaluateConfig())
    third = run_landscape([hyp, euc], cfg)
    assert not third.skipped
    sr = json.loads((third.out_dir / "sr_vs_horizon.json").read_text())
    assert sr["source"] == str(hyp.path("eval", "results.json"))
    assert {r["label"]: r["sr"] for r in sr["rows"]}["Euclidean SFT"]["4"] == 100.0


def test_landscape_cli(model_runs):
    from typer.testing import CliRunner

    from geoworld_cli.cli.app import app

    hyp, euc, _ = model_runs
    args = ["landscape", "--run", str(euc.root), "--run", str(hyp.root), "--grid", "5"]
    args += ["--from", str(hyp.source.root)]  # the shared extract
    args += ["--episodes", "1", "--delta-subsets", "1", "--delta-size", "16"]
    res = CliRunner().invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["out_dir"] == str(euc.path("landscape"))
    assert [m["label"] for m in out["models"]] == ["Euclidean SFT", "GeoWorld SFT+GRL"]
    res = CliRunner().invoke(app, args)  # same config and inputs: skipped, summary printed
    assert res.exit_code == 0, res.output
    assert "up to date" in res.output
    assert "GeoWorld SFT+GRL" in res.stdout and "relative Gromov" in res.stdout
    res = CliRunner().invoke(app, [*args, "--grid", "2"])
    assert res.exit_code == 2 and "grid" in res.output
    res = CliRunner().invoke(app, [*args, "--delta-base-points", "17"])
    assert res.exit_code == 2 and "delta_base_points" in res.output
    res = CliRunner().invoke(app, ["landscape", "--run", str(hyp.source.root)])  # extract only
    assert res.exit_code == 2 and "no trained model" in res.output
