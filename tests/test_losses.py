"""Losses: SFT / GRL against hand computations, the triangle terms, and collapse on training."""

from __future__ import annotations

import math

import pytest
import torch

from geoworld_cli.geometry import Euclidean, PoincareBall
from geoworld_cli.models import WorldModel, preset_config
from geoworld_cli.training.anticollapse import (
    AntiCollapse,
    infonce_loss,
    target_spread,
    variance_loss,
)
from geoworld_cli.training.losses import (
    Batch,
    grl_batch_loss,
    grl_loss,
    paper_rollout_loss,
    rollout_loss,
    sft_loss,
    teacher_forcing_loss,
    triangle_distances,
    triangle_hinge,
    triangle_slack,
)

D, K = 10, 4


def num(t) -> float:
    """A tensor (maybe requiring grad) or number as a Python float."""
    return float(t.detach()) if isinstance(t, torch.Tensor) else float(t)


NO_REG = AntiCollapse(predictive_weight=0.0, instance_weight=0.0, variance_weight=0.0)


def make_model(geometry: str = "hyperbolic", seed: int = 0, **overrides) -> WorldModel:
    """A small float64 model (state_dim 6 unless ``overrides`` set it) with a random head."""
    torch.manual_seed(seed)
    cfg = preset_config(
        "tiny",
        **{
            "geometry": geometry,
            "feature_dim": D,
            "num_actions": K,
            "state_dim": 6,
            "depth": 2,
            "width": 16,
            "heads": 2,
            "max_steps": 8,
            **overrides,
        },
    )
    model = WorldModel(cfg).double()
    with torch.no_grad():
        model.predictor.head.weight.normal_(0, 0.5)
    return model


def make_batch(b: int = 3, n: int = 4, seed: int = 1, mask: bool = False) -> Batch:
    g = torch.Generator().manual_seed(seed)
    feats = 1.0 + torch.randn(b, n + 1, D, generator=g, dtype=torch.float64)
    acts = torch.randint(0, K, (b, n), generator=g)
    m = None
    if mask:
        m = torch.ones(b, n, dtype=torch.bool)
        m[0, 2:] = False
        m[1, 3:] = False
    return Batch(feats, acts, m)


def random_ball_points(ball: PoincareBall, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    v = torch.randn(n, 5, generator=g, dtype=torch.float64)
    v = v / v.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=g, dtype=torch.float64) * 3
    return ball.expmap0(v / ball.c.detach().double().sqrt())  # sqrt(c)|v| up to 3


# ------------------------------------------------------------------- triangle terms
@pytest.mark.parametrize("c", [0.1, 1.0, 10.0])
def test_hinge_is_zero_for_every_poincare_triple_and_slack_is_not(c):
    ball = PoincareBall(c=c).double()
    p = random_ball_points(ball, 3 * 400, seed=int(c * 10)).view(400, 3, 5)
    d = triangle_distances(ball, p)
    assert torch.equal(triangle_hinge(d), torch.zeros(400, 1, dtype=torch.float64))
    slack = triangle_slack(d)
    assert num(slack.min()) > 0 and num(slack.mean()) > 0.1


def test_hinge_is_zero_for_euclidean_triples_and_has_no_gradient():
    flat = Euclidean("l1")
    # Generic triples: 16 dims, so no b lies coordinate-wise between a and c (L1 geodesics).
    p = torch.randn(500, 3, 16, dtype=torch.float64, requires_grad=True)
    hinge = triangle_hinge(triangle_distances(flat, p))
    assert torch.equal(hinge, torch.zeros_like(hinge))
    hinge.sum().backward()
    assert torch.equal(p.grad, torch.zeros_like(p))  # the literal L_Δ cannot train anything
    assert num(triangle_slack(triangle_distances(flat, p.detach())).min()) > 0


@pytest.mark.parametrize("c", [0.5, 2.0])
def test_slack_vanishes_on_geodesics_closed_form(c):
    ball = PoincareBall(c=c).double()
    c = float(ball.c.detach())  # the float32-stored log c, exactly as the ball uses it
    r = 1 / math.sqrt(c)
    u = torch.tensor([0.6, -0.8, 0.0], dtype=torch.float64)
    t = torch.tensor([-0.7, 0.2, 0.9], dtype=torch.float64) * r  # a diameter, origin inside
    path = (t[:, None] * u)[None]  # (1, 3, 3)
    d_ab, d_bc, d_ac = triangle_distances(ball, path)
    # closed form along a diameter: d(t1 u, t2 u) = (2/sqrt(c))·|artanh(sqrt(c) t2) - artanh(..)|
    at = torch.atanh(math.sqrt(c) * t) * 2 / math.sqrt(c)
    torch.testing.assert_close(d_ab[0, 0], at[1] - at[0], rtol=1e-12, atol=0)
    torch.testing.assert_close(d_ac[0, 0], at[2] - at[0], rtol=1e-12, atol=0)
    assert abs(num(triangle_slack((d_ab, d_bc, d_ac)))) < 1e-12
    # Left Möbius translation is an isometry: a geodesic that misses the origin, slack still 0.
    m = torch.tensor([0.1, 0.3, -0.4], dtype=torch.float64) * r
    moved = ball.mobius_add(m.expand(1, 3, 3), path)
    assert abs(num(triangle_slack(triangle_distances(ball, moved)))) < 1e-10
    assert num(triangle_hinge(triangle_distances(ball, moved))) < 1e-12
    # Off the geodesic the slack is clearly positive.
    off = path.clone()
    off[0, 1, 2] = 0.3 * r
    assert num(triangle_slack(triangle_distances(ball, off))) > 0.05


def test_euclidean_slack_vanishes_on_a_segment():
    flat = Euclidean("l1")
    a, b = torch.randn(4, dtype=torch.float64), torch.randn(4, dtype=torch.float64)
    path = torch.stack([a, a + 0.3 * (b - a), b])[None]
    assert abs(num(triangle_slack(triangle_distances(flat, path)))) < 1e-14


# ---------------------------------------------------------------- SFT by hand
@pytest.mark.parametrize("geometry", ["hyperbolic", "euclidean"])
@torch.no_grad()
def test_teacher_forcing_and_rollout_by_hand(geometry):
    model = make_model(geometry)
    batch = make_batch(mask=True)
    g = model.geometry
    s = model.encode(batch.features)[:, :-1]
    tg = model.encode_target(batch.features)[:, 1:]
    a, m = batch.actions, batch.mask
    # L_TF: prediction for s_{k+1} from the prefix 1..k only, one predictor run per k.
    total = count = 0.0
    for i in range(3):
        for k in range(4):
            if m[i, k]:
                pred = model.step_all(s[i : i + 1, : k + 1], a[i : i + 1, : k + 1])[0, -1]
                total += num(g.dist(pred, tg[i, k]))
                count += 1
    got = num(teacher_forcing_loss(model, s, a, tg, m))
    assert math.isclose(got, total / count, rel_tol=1e-10)
    # L_rollout: [ŝ_2 (teacher forced), ŝ_3 from [s_1, ŝ_2]].
    s2 = model.step_all(s[:, :1], a[:, :1])[:, 0]
    s3 = model.step_all(torch.stack([s[:, 0], s2], 1), a[:, :2])[:, 1]
    expect = (g.dist(s2, tg[:, 0]).sum() + g.dist(s3, tg[:, 1]).sum()) / 6
    assert math.isclose(num(rollout_loss(model, s, a, tg, m)), num(expect), rel_tol=1e-10)
    # ...which differs from teacher forcing at step 2 (the prediction really is fed back).
    tf3 = model.step_all(s[:, :2], a[:, :2])[:, 1]
    assert num((tf3 - s3).abs().max()) > 1e-4


def test_rollout_first_prediction_is_not_detached():
    model = make_model()
    batch = make_batch()
    s = model.encode(batch.features)[:, :-1]
    tg = model.encode_target(batch.features)[:, 1:]
    first = model.step_all(s[:, :1], batch.actions[:, :1])[:, 0]
    w = model.predictor.head.weight
    g_live = torch.autograd.grad(rollout_loss(model, s, batch.actions, tg, first=first), w)[0]
    g_det = torch.autograd.grad(rollout_loss(model, s, batch.actions, tg, first=first.detach()), w)[
        0
    ]
    assert num((g_live - g_det).abs().max()) > 1e-6


@pytest.mark.parametrize("geometry", ["hyperbolic", "euclidean", "lorentz"])
def test_rollout_terms_off_the_prefix_equal_their_full_passes(geometry):
    """The rollout terms through branch steps off the teacher-forced pass (what sft_terms
    runs) equal the terms by full predictor passes: values and every gradient (float64)."""
    model = make_model(geometry)
    batch = make_batch(b=4, n=5, mask=True)
    s = model.encode(batch.features)[:, :-1]
    tg = model.encode_target(batch.features)[:, 1:]
    a, m = batch.actions, batch.mask
    params = [p for p in model.parameters() if p.requires_grad]

    def averaged(preds, prefix):
        return rollout_loss(model, s, a, tg, m, first=preds[:, 0], prefix=prefix)

    def paper(preds, prefix):
        return paper_rollout_loss(model, s, a, tg, preds, m, prefix=prefix)

    for term in (averaged, paper):
        preds, prefix = model.step_all(s, a, keep_prefix=True)
        fast = term(preds, prefix)
        g_fast = torch.autograd.grad(fast, params, retain_graph=True, allow_unused=True)
        slow = term(preds, None)  # full passes
        g_slow = torch.autograd.grad(slow, params, retain_graph=True, allow_unused=True)
        assert math.isclose(num(fast), num(slow), rel_tol=1e-10)
        for x, y in zip(g_fast, g_slow, strict=True):
            assert (x is None) == (y is None)
            if x is not None:
                assert num((x - y).abs().max()) <= 1e-10 * max(1.0, num(y.abs().max()))


def test_sft_loss_combines_terms_and_reaches_log_c():
    model = make_model()
    batch = make_batch(mask=True)
    lam = 0.3
    loss, logs = sft_loss(model, batch, lam, NO_REG)
    s = model.encode(batch.features)[:, :-1]
    tg = model.encode_target(batch.features)[:, 1:]
    tf = teacher_forcing_loss(model, s, batch.actions, tg, batch.mask)
    ro = rollout_loss(model, s, batch.actions, tg, batch.mask)
    expect = lam * tf + (1 - lam) * ro
    assert math.isclose(num(loss.detach()), num(expect.detach()), rel_tol=1e-10)
    assert {"tf", "rollout", "spread", "c", "alpha", "prediction", "regulariser"} <= set(logs)
    assert "predictive_nce" not in logs and logs["regulariser"] == 0.0  # weight 0: not computed
    full, _ = sft_loss(model, batch, lam)  # default anti-collapse terms on
    full.backward()
    grad = model.geometry.log_c.grad
    assert grad is not None and torch.isfinite(grad) and num(grad.abs()) > 0
    assert num(model.projection.log_alpha.grad.abs()) > 0


# ---------------------------------------------------------------- GRL by hand
def test_grl_loss_by_hand_and_hinge_changes_nothing():
    model = make_model()
    batch = make_batch(mask=True)
    g, gamma, beta = model.geometry, 0.9, 2.0
    tg = model.encode_target(batch.features[:, 1:])

    def run(b, **kw):  # a fresh graph each time (s1 comes from the trainable projection)
        s1 = model.encode(batch.features[:, 0])
        return grl_loss(model, s1, batch.actions, tg, gamma, b, mask=batch.mask, reg=NO_REG, **kw)

    loss0, _ = run(0.0)
    with torch.no_grad():
        s1 = model.encode(batch.features[:, 0])
        ref = model.rollout_reference(s1, batch.actions)
    geo = sum(
        gamma**t * num(g.dist(ref[i, t], tg[i, t]))
        for i in range(3)
        for t in range(4)
        if batch.mask[i, t]
    )
    assert math.isclose(num(loss0), geo / 3, rel_tol=1e-10)
    # Literal hinge: the loss and every gradient are those of beta = 0.
    loss_h, logs_h = run(beta, triangle="hinge")
    assert num(loss_h) == num(loss0) and logs_h["triangle_hinge"] == 0.0
    params = [p for p in model.parameters() if p.requires_grad]
    g0 = torch.autograd.grad(run(0.0)[0], params)
    gh = torch.autograd.grad(run(beta, triangle="hinge")[0], params)
    assert all(torch.equal(x, y) for x, y in zip(g0, gh, strict=True))
    gs = torch.autograd.grad(run(beta, triangle="slack")[0], params)
    assert any(not torch.equal(x, y) for x, y in zip(g0, gs, strict=True))
    # Slack: beta · mean slack over triples of [s1, ŝ2..] whose last point is real.
    loss_s, logs_s = run(beta, triangle="slack")
    path = torch.cat([s1[:, None], ref], 1)
    sl = [
        num(g.dist(path[i, k], path[i, k + 1]) + g.dist(path[i, k + 1], path[i, k + 2]))
        - num(g.dist(path[i, k], path[i, k + 2]))
        for i in range(3)
        for k in range(3)
        if batch.mask[i, k + 1]
    ]
    assert math.isclose(logs_s["triangle_slack"], sum(sl) / len(sl), rel_tol=1e-8)
    assert math.isclose(num(loss_s), num(loss0) + beta * sum(sl) / len(sl), rel_tol=1e-8)


def test_grl_ignores_padding_and_reaches_log_c():
    model = make_model()
    batch = make_batch(mask=True)
    loss, logs = grl_batch_loss(model, batch, 0.9, 1.0)
    feats, acts = batch.features.clone(), batch.actions.clone()
    feats[0, 3:] += 5.0  # x_4, x_5 of episode 0 are padding (steps 3, 4 masked)
    acts[0, 2:] = (acts[0, 2:] + 1) % K
    loss2, _ = grl_batch_loss(model, Batch(feats, acts, batch.mask), 0.9, 1.0, reg=NO_REG)
    loss1, _ = grl_batch_loss(model, batch, 0.9, 1.0, reg=NO_REG)
    assert math.isclose(num(loss1), num(loss2), rel_tol=1e-12)
    loss.backward()
    assert num(model.geometry.log_c.grad.abs()) > 0
    assert {"geo", "triangle", "instance_nce", "spread", "c"} <= set(logs)
    with pytest.raises(Exception, match="triangle"):
        grl_batch_loss(model, batch, 0.9, 1.0, triangle="both")


# ---------------------------------------------------------- anti-collapse pieces
def test_infonce_spread_and_variance_by_hand():
    ball = PoincareBall(c=0.7).double()
    q = random_ball_points(ball, 5, seed=3)
    k = random_ball_points(ball, 5, seed=4)
    tau = 0.3
    expect = 0.0
    for i in range(5):
        logits = [-num(ball.dist(q[i], k[j])) / tau for j in range(5)]
        expect += -logits[i] + math.log(sum(math.exp(x) for x in logits))
    assert math.isclose(num(infonce_loss(q, k, ball, tau)), expect / 5, rel_tol=1e-10)
    pairs = [num(ball.dist(q[i], q[j])) for i in range(5) for j in range(5) if i != j]
    assert math.isclose(num(target_spread(q, ball)), sum(pairs) / 20, rel_tol=1e-10)
    v = ball.logmap0(q)
    std = v.std(dim=0)
    expect_var = torch.relu(0.4 - std).mean()
    assert math.isclose(num(variance_loss(q, ball, 0.4)), num(expect_var), rel_tol=1e-6)


# ------------------------------------------------------ collapse in a short training run
class World:
    """Synthetic 'real-looking' features: a hidden Gaussian state z in R^8 moved by one of K
    action-dependent nonlinear maps (z' = 0.5·tanh(A_a z) + μ_a + noise), observed through a
    fixed random GELU network into R^48 with a common offset (encoder features share a large
    mean) and observation noise."""

    def __init__(self, seed: int = 1, k: int = 6, dim: int = 8, feat: int = 48):
        g = torch.Generator().manual_seed(seed)
        self.k, self.dim = k, dim
        self.A = torch.randn(k, dim, dim, generator=g) / math.sqrt(dim)
        self.mu = torch.randn(k, dim, generator=g)
        self.W1 = torch.randn(dim, 64, generator=g) / math.sqrt(dim)
        self.b1 = 0.3 * torch.randn(64, generator=g)
        self.W2 = torch.randn(64, feat, generator=g) / 8
        self.offset = 2.0 * torch.randn(feat, generator=g)

    def batch(self, b: int, steps: int, g: torch.Generator) -> Batch:
        z = torch.randn(b, self.dim, generator=g)
        acts = torch.randint(0, self.k, (b, steps), generator=g)
        zs = [z]
        for t in range(steps):
            a = acts[:, t]
            z = 0.5 * torch.tanh(torch.einsum("bij,bj->bi", self.A[a], z)) + self.mu[a]
            z = z + 0.1 * torch.randn(z.shape, generator=g)
            zs.append(z)
        h = torch.nn.functional.gelu(torch.stack(zs, 1) @ self.W1 + self.b1)
        x = h @ self.W2 + self.offset
        return Batch(x + 0.05 * torch.randn(x.shape, generator=g), acts)


@pytest.fixture
def one_thread():
    """Tiny matmuls: one thread is as fast and immune to a busy machine's oversubscription."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def train(mode: str, steps: int = 200) -> dict:
    """200 AdamW steps of the tiny preset; returns spread/c histories and a held-out check."""
    torch.manual_seed(0)
    world, g = World(), torch.Generator().manual_seed(2)
    model = WorldModel(preset_config("tiny", feature_dim=48, num_actions=6))
    opt = torch.optim.AdamW(model.param_groups(0.04), lr=3e-3, fused=True)
    spread, curv = [], []
    for _ in range(steps):
        batch = world.batch(16, 4, g)
        if mode == "design":
            loss, logs = sft_loss(model, batch, 0.5)
        elif mode == "ema_only":  # stop-gradient EMA targets but no negatives
            loss, logs = sft_loss(model, batch, 0.5, NO_REG)
        else:  # attraction only: targets from the online projection, with gradient
            s = model.encode(batch.features)
            loss = teacher_forcing_loss(model, s[:, :-1], batch.actions, s[:, 1:])
            logs = {"spread": num(target_spread(s[:, 1:], model.geometry)), "c": model.curvature}
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.clamp_()
        model.update_target()
        spread.append(logs["spread"])
        curv.append(logs["c"])
    with torch.no_grad():  # held-out: how far is a prediction from its target vs other targets
        batch = world.batch(64, 4, g)
        s, tg = model.encode(batch.features)[:, :-1], model.encode_target(batch.features)[:, 1:]
        pred = model.step_all(s, batch.actions).reshape(-1, 64)
        tg = tg.reshape(-1, 64)
        rel = num(model.geometry.dist(pred, tg).mean() / target_spread(tg, model.geometry))
    return {"spread": spread, "c": curv, "relative_error": rel}


def test_design_keeps_spread_and_curvature_while_attraction_only_collapses(one_thread):
    design = train("design")
    start = design["spread"][0]
    # Floor: the target spread never falls below 80 % of its initial value.
    assert min(design["spread"]) >= 0.8 * start, design["spread"][::20]
    # c moves (it is learned) but is not driven to its lower bound 0.1.
    assert 0.8 < min(design["c"]) and 0.9 < design["c"][-1] < 10.0, design["c"][::20]
    # And the model learned something: predictions are much nearer their own targets.
    assert design["relative_error"] < 0.6

    attraction = train("attraction")
    assert attraction["spread"][0] == pytest.approx(start, rel=1e-5)
    assert attraction["spread"][-1] < 0.15 * start, attraction["spread"][::20]


def test_ema_alone_lets_spread_and_curvature_sink(one_thread):
    ema = train("ema_only", steps=120)
    assert ema["spread"][-1] < 0.5 * ema["spread"][0], ema["spread"][::20]
    # Without negatives the attraction pulls c steadily down (notes/hyperbolic.md §3.5).
    assert ema["c"][-1] < 0.85 and max(ema["c"][10:]) < 1.0, ema["c"][::20]
