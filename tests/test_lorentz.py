"""The Lorentz (hyperboloid) model: against an independent float64 / mpmath reference, through
the isometry onto the Poincaré ball, gradchecks, stability, and the model built on it."""

from __future__ import annotations

import math
import typing

import mpmath
import pytest
import torch

from geoworld_cli.errors import ConfigError
from geoworld_cli.geometry import GEOMETRIES, GeometryName, Lorentz, PoincareBall, make_geometry

F64 = torch.float64


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


# ------------------------------------------------------------ independent reference (float64)
def ref_inner(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return -u[..., 0] * v[..., 0] + (u[..., 1:] * v[..., 1:]).sum(-1)


def ref_exp(x: torch.Tensor, u: torch.Tensor, c: float) -> torch.Tensor:
    """cosh(√c|u|)·x + sinh(√c|u|)·u/(√c|u|) (Nickel & Kiela 2018, eq. 9 with curvature)."""
    n = ref_inner(u, u).clamp_min(0).sqrt()[..., None]
    sc = math.sqrt(c)
    return torch.cosh(sc * n) * x + torch.sinh(sc * n) * u / (sc * n)


def ref_origin(d: int, c: float) -> torch.Tensor:
    o = torch.zeros(d + 1, dtype=F64)
    o[0] = 1 / math.sqrt(c)
    return o


def ref_expmap0(v: torch.Tensor, c: float) -> torch.Tensor:
    """The ball's origin convention: exp_o((0, 2v))."""
    u = torch.cat([torch.zeros_like(v[..., :1]), 2 * v], -1)
    return ref_exp(ref_origin(v.shape[-1], c).expand_as(u), u, c)


def ref_dist(x: torch.Tensor, y: torch.Tensor, c: float) -> torch.Tensor:
    """(1/√c)·arccosh(-c⟨x, y⟩_L), the textbook form (fine in float64 for distant pairs)."""
    return torch.acosh((-c * ref_inner(x, y)).clamp_min(1)) / math.sqrt(c)


def mp_dist_from_origin_coords(v, w, c: float) -> float:
    """mpmath (60 digits): the exact points expmap0(v), expmap0(w), then arccosh."""
    mpmath.mp.dps = 60
    c = mpmath.mpf(c)
    sc = mpmath.sqrt(c)

    def point(vec):
        vec = [mpmath.mpf(float(t)) for t in vec]
        n = mpmath.sqrt(sum(t * t for t in vec))
        xs = [mpmath.sinh(2 * sc * n) * t / (sc * n) for t in vec]
        return [mpmath.sqrt(1 / c + sum(t * t for t in xs)), *xs]

    p, q = point(v), point(w)
    ip = -p[0] * q[0] + sum(a * b for a, b in zip(p[1:], q[1:], strict=True))
    return float(mpmath.acosh(-c * ip) / sc)


def _points(n: int, d: int, scale: float, c: float, seed: int = 0) -> torch.Tensor:
    return ref_expmap0(scale * torch.randn(n, d, dtype=F64, generator=_gen(seed)), c)


# ------------------------------------------------------------------------ maps and distances
@pytest.mark.parametrize("c", [0.1, 1.0, 3.0])
def test_maps_match_the_float64_reference_and_stay_on_the_hyperboloid(c):
    g = Lorentz(c=c)
    v = 0.8 * torch.randn(20, 6, dtype=F64, generator=_gen(1))
    x = g.expmap0(v)
    assert x.shape == (20, 7)
    torch.testing.assert_close(x, ref_expmap0(v, c), rtol=1e-12, atol=1e-12)
    # on the sheet up to the rounding of x_0² (the two terms of ⟨x, x⟩_L are ~x_0²)
    assert ((ref_inner(x, x) + 1 / c).abs() <= 1e-15 * x[:, 0] ** 2 + 1e-15).all()
    assert (x[:, 0] > 0).all()
    torch.testing.assert_close(g.logmap0(x), v, rtol=1e-12, atol=1e-12)
    y = _points(20, 6, 0.8, c, seed=2)
    torch.testing.assert_close(g.dist(x, y), ref_dist(x, y, c), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g.cdist(x, y), ref_dist(x[:, None], y[None], c), rtol=1e-10, atol=0)
    o = ref_origin(6, c)
    torch.testing.assert_close(g.origin(6, F64), o)
    torch.testing.assert_close(g.dist0(x), ref_dist(o, x, c), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g.dist0(x), 2 * v.norm(dim=-1), rtol=1e-12, atol=0)


@pytest.mark.parametrize("c", [0.3, 1.0, 4.0])
def test_exp_and_log_at_general_points_are_inverse_and_match_the_reference(c):
    g = Lorentz(c=c)
    # √c·d <~ 4: far apart points in ambient coordinates are ill-conditioned (cosh(√c·d)·x
    # and sinh(√c·d)·u cancel), whatever the formula
    r = 0.4 / math.sqrt(c)
    x, y = _points(16, 5, r, c, seed=3), _points(16, 5, r, c, seed=4)
    u = g.logmap(x, y)

    def tangent(x, u):  # ⟨x, u⟩_L = 0 up to the rounding of its two terms
        return ((ref_inner(x, u)).abs() <= 1e-14 * (x * u).abs().sum(-1)).all()

    assert tangent(x, u)
    torch.testing.assert_close(g.norm_tangent(x, u), ref_dist(x, y, c), rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(g.expmap(x, u), y, rtol=1e-9, atol=1e-10)
    # an arbitrary ambient vector made tangent, then exp against the textbook formula
    raw = torch.randn(16, 6, dtype=F64, generator=_gen(5))
    t = g.proju(x, raw)
    t = 0.8 * t / g.norm_tangent(x, t)[:, None]  # a geodesic step of 0.8
    assert tangent(x, t)
    torch.testing.assert_close(g.expmap(x, t), ref_exp(x, t, c), rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(g.logmap(x, g.expmap(x, t)), t, rtol=1e-8, atol=1e-9)
    torch.testing.assert_close(g.inner(x, t, u), ref_inner(t, u))


def test_isometry_onto_the_poincare_ball_maps_every_operation():
    """p = x_s/(1 + √c·x_0): distances, exp₀/log₀, the head step and the frame metric agree."""
    c = 0.7
    g, ball = Lorentz(c=c), PoincareBall(c=c).double()
    v = 0.7 * torch.randn(12, 4, dtype=F64, generator=_gen(6))
    w = 0.5 * torch.randn(12, 4, dtype=F64, generator=_gen(7))
    x, y = g.expmap0(v), g.expmap0(w)
    p = x[:, 1:] / (1 + math.sqrt(c) * x[:, :1])  # written here, not through to_poincare
    q = y[:, 1:] / (1 + math.sqrt(c) * y[:, :1])
    torch.testing.assert_close(g.to_poincare(x), p)
    torch.testing.assert_close(p, ball.expmap0(v), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(g.from_poincare(p), x, rtol=1e-11, atol=1e-12)
    torch.testing.assert_close(g.dist(x, y), ball.dist(p, q), rtol=1e-11, atol=1e-13)
    torch.testing.assert_close(g.cdist(x, y), ball.cdist(p, q), rtol=1e-11, atol=1e-13)
    torch.testing.assert_close(g.logmap0(x), ball.logmap0(p), rtol=1e-11, atol=1e-13)
    # the world model's head: x ⊕ expmap0(w) on the ball
    torch.testing.assert_close(g.to_poincare(g.step(x, w)), ball.step(p, w), rtol=1e-10, atol=1e-12)
    # parallel transport keeps lengths: |P_{0→x}(w)|_x = 2|w| (the ball's λ_0 = 2)
    t = g.transp0(x, w)
    torch.testing.assert_close(g.norm_tangent(x, t), 2 * w.norm(dim=-1), rtol=1e-11, atol=0)
    torch.testing.assert_close(ref_inner(x, t), torch.zeros(12, dtype=F64), atol=1e-11, rtol=0)


def test_close_pairs_in_float32_are_accurate_where_the_arccosh_form_is_not():
    """Against mpmath on the exact points: the asinh form through the isometry keeps ~1e-3 at
    d ~ 1e-5 (float32's representation of the points), the clamped arccosh form reads 0."""
    g = Lorentz(c=1.0)
    v = torch.randn(12, 8, dtype=F64, generator=_gen(8))
    v = v / v.norm(dim=-1, keepdim=True) * 1.5  # 3 from the origin
    w = v + 1e-5 * torch.randn(12, 8, dtype=F64, generator=_gen(9))
    ref = torch.tensor([mp_dist_from_origin_coords(v[i], w[i], 1.0) for i in range(12)], dtype=F64)
    x, y = g.expmap0(v.float()), g.expmap0(w.float())
    got = g.dist(x, y).double()
    assert got.dtype == F64 and ((got - ref).abs() / ref).median() < 1e-2
    arccosh = torch.acosh((-ref_inner(x, y)).clamp_min(1)).double()
    assert ((arccosh - ref).abs() / ref).median() > 0.5  # the form the module avoids
    far = v * 5  # 15 from the origin: beyond the ball's float32 radius limit (6.2)
    ref = torch.tensor([mp_dist_from_origin_coords(far[i], v[i], 1.0) for i in range(12)])
    got = g.dist(g.expmap0(far.float()), g.expmap0(v.float())).double()
    torch.testing.assert_close(got, ref.double(), rtol=1e-5, atol=0)


def test_no_nan_near_the_origin_and_far_out_with_finite_gradients():
    g = Lorentz(c=1.0, learnable=True)
    for dtype in (torch.float32, torch.float64):
        v = torch.tensor([[0.0] * 4, [1e-30] * 4, [1e3] * 4, [1e15] * 4], dtype=dtype)
        v.requires_grad_(True)
        x = g.expmap0(v)
        y = g.step(x, v.flip(0))
        d = g.dist(x, y) + g.cdist(x, y).sum(-1) + g.dist0(x) + g.logmap0(y).sum(-1)
        d = d + g.dist(x, x.detach().clone())
        assert torch.isfinite(x).all() and torch.isfinite(y).all() and torch.isfinite(d).all()
        d.sum().backward()
        assert torch.isfinite(v.grad).all() and torch.isfinite(g.log_c.grad)
        g.log_c.grad = None
        # far points are capped at R_MAX from the origin, still on the hyperboloid
        r_max = {torch.float32: 40.0, torch.float64: 300.0}[dtype]
        assert float(g.dist0(x).max().detach()) == pytest.approx(r_max, rel=1e-5)
    x = g.expmap0(torch.zeros(3, dtype=F64))
    assert torch.equal(g.dist(x, x), torch.zeros((), dtype=F64))


def test_gradcheck_dist_and_expmap0_in_inputs_and_curvature():
    g = Lorentz(c=0.8)  # log c a buffer, so the check can substitute its own tensor

    def with_log_c(fn):
        def call(log_c, *args):
            g.log_c = log_c
            return fn(*args)

        return call

    log_c = torch.tensor(math.log(0.8), dtype=F64, requires_grad=True)
    v = (0.5 * torch.randn(3, 4, dtype=F64, generator=_gen(10))).requires_grad_(True)
    x = g.expmap0(torch.randn(3, 4, dtype=F64, generator=_gen(11)) * 0.4).requires_grad_(True)
    y = g.expmap0(torch.randn(3, 4, dtype=F64, generator=_gen(12)) * 0.4).requires_grad_(True)
    assert torch.autograd.gradcheck(with_log_c(g.dist), (log_c, x, y))
    assert torch.autograd.gradcheck(with_log_c(g.cdist), (log_c, x, y))
    assert torch.autograd.gradcheck(with_log_c(g.expmap0), (log_c, v))
    assert torch.autograd.gradcheck(with_log_c(g.step), (log_c, x, v))
    assert torch.autograd.gradcheck(with_log_c(g.logmap0), (log_c, x))
    # ∂d/∂c of two fixed origin-coordinate vectors against the closed form of the reference
    a = torch.randn(4, dtype=F64, generator=_gen(13))
    b = torch.randn(4, dtype=F64, generator=_gen(14))
    lc = torch.tensor(0.1, dtype=F64, requires_grad=True)
    g.log_c = lc
    g.dist(g.expmap0(a), g.expmap0(b)).backward()
    h = 1e-6

    def d_of(log_c: float) -> torch.Tensor:
        cc = math.exp(log_c)
        return ref_dist(ref_expmap0(a, cc), ref_expmap0(b, cc), cc)

    num = (d_of(0.1 + h) - d_of(0.1 - h)) / (2 * h)
    assert float(lc.grad) == pytest.approx(float(num), rel=1e-6)


def test_learnable_curvature_is_float64_clamped_in_place_and_checked():
    g = Lorentz(c=1.0, learnable=True, c_min=0.5, c_max=2.0)
    assert isinstance(g.log_c, torch.nn.Parameter) and g.log_c.dtype == F64
    with torch.no_grad():
        g.log_c.fill_(5.0)
    g.clamp_()
    assert float(g.c.detach()) == pytest.approx(2.0)
    x = g.expmap0(torch.full((2, 3), 0.3))
    assert x.dtype == torch.float32
    torch.testing.assert_close(
        ref_inner(x.double(), x.double()), torch.full((2,), -0.5, dtype=F64), atol=1e-6, rtol=0
    )
    with pytest.raises(ConfigError, match="c_min <= c <= c_max"):
        Lorentz(c=20.0)
    with pytest.raises(ConfigError, match="clip_r"):
        Lorentz(clip_r=0.0)
    assert isinstance(make_geometry("lorentz", c=2.0), Lorentz)
    # the clip bounds the distance to the origin as on the ball: 2·clip_r/√c
    big = g.clip_tangent(torch.full((5,), 100.0))
    assert float(g.dist0(g.expmap0(big)).detach()) == pytest.approx(
        2 * 3.0 / math.sqrt(2.0), rel=1e-4
    )


def test_geoopt_agrees_when_installed():
    geoopt = pytest.importorskip("geoopt")
    c = 0.5
    x, y = _points(8, 3, 0.5, c, seed=15), _points(8, 3, 0.5, c, seed=16)
    manifold = geoopt.Lorentz(k=1 / c)  # ⟨x, x⟩_L = -k
    torch.testing.assert_close(Lorentz(c=c).dist(x, y), manifold.dist(x, y), rtol=1e-7, atol=1e-9)


# ------------------------------------------------------------------------- registry and model
def test_registry_names_match_the_literal_and_load_protocol_classes():
    from geoworld_cli.geometry.base import Geometry

    assert typing.get_args(GeometryName) == tuple(GEOMETRIES)
    for name, spec in GEOMETRIES.items():
        assert issubclass(spec.load(), Geometry), name
        assert spec.baseline is None or spec.baseline in GEOMETRIES
    assert GEOMETRIES["lorentz"].label == "Lorentz"


def test_a_lorentz_world_model_is_the_poincare_model_through_the_isometry():
    """Same weights, states on the hyperboloid (S + 1 coordinates): encodings, rollouts,
    energies and the training losses equal the ball model's in float64."""
    from geoworld_cli.models.config import ModelConfig
    from geoworld_cli.models.world_model import WorldModel
    from geoworld_cli.training.anticollapse import contrast_distances

    kw = dict(preset="tiny", feature_dim=8, num_actions=5, clip_r=1.0, curvature=0.6)
    torch.manual_seed(0)
    ball = WorldModel(ModelConfig(geometry="hyperbolic", **kw)).double()
    hyp = WorldModel(ModelConfig(geometry="lorentz", **kw)).double()
    hyp.load_state_dict(ball.state_dict())
    f = torch.randn(6, 8, dtype=F64, generator=_gen(17))
    a = torch.randint(0, 5, (6, 3), generator=_gen(18))
    sb, sl = ball.encode(f), hyp.encode(f)
    assert sl.shape == (6, ball.config.state_dim + 1)
    torch.testing.assert_close(hyp.geometry.to_poincare(sl), sb, rtol=1e-11, atol=1e-13)
    rb, rl = ball.rollout(sb, a), hyp.rollout(sl, a)
    torch.testing.assert_close(hyp.geometry.to_poincare(rl), rb, rtol=1e-9, atol=1e-11)
    gb, gl = ball.encode_target(f.flip(0)), hyp.encode_target(f.flip(0))
    torch.testing.assert_close(
        hyp.energy(rl[:, -1], gl), ball.energy(rb[:, -1], gb), rtol=1e-9, atol=0
    )
    torch.testing.assert_close(
        contrast_distances(hyp.geometry, sl, gl), contrast_distances(ball.geometry, sb, gb),
        rtol=1e-9, atol=1e-12,
    )  # fmt: skip


def test_landscape_frame_on_the_hyperboloid_has_geodesic_grid_coordinates():
    """tangent_frame/grid_points with the Minkowski metric: orthonormal frame, grid point
    (α, β) at distance sqrt(α² + β²) from s, the goal at (d(s, g), 0) — checked by distances."""
    from geoworld_cli.analysis.surfaces import grid_coordinates, grid_points, tangent_frame

    c = 1.3
    g = Lorentz(c=c)
    s, goal, a, b = _points(4, 5, 0.5, c, seed=19)
    frame = tangent_frame(g, s, goal, [(a, a)], seed=0)  # a degenerate other: random u2
    assert frame.u2_source == "random"
    for u, w, want in (
        (frame.u1, frame.u1, 1.0),
        (frame.u2, frame.u2, 1.0),
        (frame.u1, frame.u2, 0),
    ):
        assert float(ref_inner(u, w)) == pytest.approx(want, abs=1e-12)
        assert abs(float(ref_inner(s, u))) < 1e-12  # tangent at s
    assert frame.goal_distance == pytest.approx(float(ref_dist(s, goal, c)), rel=1e-12)
    coords = grid_coordinates(5, 1.2)
    pts = grid_points(g, s, frame, coords)
    want = (coords[:, None] ** 2 + coords[None, :] ** 2).sqrt()
    # atol: the resolution floor of the float64 arccosh reference at d = 0 (~1e-7 here)
    torch.testing.assert_close(ref_dist(s.expand_as(pts), pts, c), want, rtol=1e-9, atol=2e-7)
    at_goal = g.expmap(s, frame.goal_distance * frame.u1)
    assert float(ref_dist(at_goal, goal, c)) < 1e-7
    frame = tangent_frame(g, s, goal, [(a, b)])
    assert frame.u2_source == 0 and float(ref_inner(frame.u1, frame.u2)) == pytest.approx(
        0, abs=1e-12
    )


def test_evaluate_labels_lorentz_rows_and_compares_each_geometry_with_its_baseline(tmp_path):
    from test_report import CASE, record_model, write_plan

    from geoworld_cli.evaluation.report import build_report
    from geoworld_cli.run import RunDir

    runs = []
    for name in ("lorentz", "euclidean", "hyperbolic"):
        run = RunDir(tmp_path / name)
        record_model(run, name)
        write_plan(run, "cem", "sft", 3, CASE)
        runs.append(run)
    report = build_report(runs, resamples=50)
    assert [r["label"] for r in report["rows"]] == ["Euclidean SFT", "GeoWorld SFT", "Lorentz SFT"]
    pairs = [(c["a"], c["b"]) for c in report["comparisons"] if c["default"]]
    assert pairs == [("GeoWorld SFT", "Euclidean SFT"), ("Lorentz SFT", "Euclidean SFT")]


@pytest.mark.slow
def test_lorentz_end_to_end_synth_sft_grl_plan_evaluate_landscape(tmp_path):
    """The smallest whole pipeline on --geometry lorentz: a procedural world, pixels features,
    a few SFT and GRL steps, CEM plans, an evaluate row named Lorentz and a landscape."""
    import json

    from geoworld_cli.analysis.config import LandscapeConfig
    from geoworld_cli.analysis.landscape import run_landscape
    from geoworld_cli.evaluation.evaluate import EvaluateConfig, run_evaluate
    from geoworld_cli.extraction.config import ExtractConfig
    from geoworld_cli.extraction.stage import run_extract
    from geoworld_cli.models.checkpoint import load_world_model
    from geoworld_cli.planning.config import PlanConfig
    from geoworld_cli.planning.plans_file import read_plans
    from geoworld_cli.planning.stage import run_plan
    from geoworld_cli.run import RunDir
    from geoworld_cli.training.grl import GRLConfig, run_grl
    from geoworld_cli.training.sft import SFTConfig, run_sft
    from geoworld_cli.world.pipeline import run_synth
    from geoworld_cli.world.presets import make_config

    world = make_config(
        overrides={"preset": "test", "out": tmp_path / "world", "videos_per_task": 6, "workers": 1}
    )
    run_synth(world)
    ecfg = ExtractConfig(dataset="synthetic", data_root=tmp_path / "world", encoder="pixels")
    ecfg.validate()
    run = RunDir(tmp_path / "run")
    run_extract(run, ecfg)
    common = dict(max_steps=3, batch_size=8, log_every=1, device="cpu")
    # the paper objective with the scaled projection (the hierarchy study's): the raw one puts
    # every state at the hyperboloid's cap (x_0 ~ cosh(40)), where no float64 landscape frame
    # exists (tests/test_landscape.py: the error says so)
    sft = SFTConfig(geometry="lorentz", preset="tiny", projection="scaled", **common)
    run_sft(run, sft)
    run_grl(run, GRLConfig(horizon=3, **common))
    model = load_world_model(run.path("grl", "model.safetensors"))
    assert model.config.geometry == "lorentz" and isinstance(model.geometry, Lorentz)
    c = float(model.geometry.c.detach())
    d = model.config.feature_dim
    x = model.encode(torch.randn(5, d)).detach().double()
    assert x.shape[-1] == model.config.state_dim + 1
    # raw features (|f| ~ sqrt(D)) land far out under the paper objective (x_0 ~ cosh(40)),
    # where <x, x>_L cancels at x_0²·1e-7: check x_0 = sqrt(1/c + |x_s|²) to float32 rounding
    torch.testing.assert_close(
        x[:, 0], (1 / c + x[:, 1:].square().sum(-1)).sqrt(), rtol=1e-6, atol=0
    )
    near = model.encode(torch.randn(5, d) / d).detach().double()  # |f| ~ D^-1/2
    torch.testing.assert_close(
        ref_inner(near, near), torch.full((5,), -1 / c, dtype=F64), atol=1e-4, rtol=0
    )

    cfg = PlanConfig(
        method="cem", checkpoint="grl", horizons=[3], samples=16, elites=4, iterations=2
    )
    res = run_plan(run, cfg)
    plans = read_plans(res.sets[0].plans_path)
    assert plans["energy_pred"] and all(math.isfinite(e) for e in plans["energy_pred"])
    report = run_evaluate([run], EvaluateConfig()).report
    assert [r["label"] for r in report["rows"]] == ["Lorentz SFT+GRL (paper)"]
    cfg = LandscapeConfig(grid=5, episodes=2, delta_subsets=2, delta_size=50)
    summary = run_landscape([run], cfg).summary
    (entry,) = summary["models"]
    assert entry["geometry"] == "lorentz" and entry["label"] == "Lorentz SFT+GRL"
    assert math.isfinite(entry["start_energy"]) and entry["start_energy"] > 0
    (delta, _features) = summary["delta"]
    assert 0 <= delta["mean"] <= 1
    data = json.loads(run.path("landscape", "landscape.json").read_text())
    energies = torch.tensor(data["models"][0]["episodes"][0]["distance"])
    assert torch.isfinite(energies).all() and energies.shape == (5, 5)
