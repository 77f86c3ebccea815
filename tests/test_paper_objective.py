"""The paper's method term by term (docs/REFERENCES.md §5): each literal term of ``--objective
paper`` against a hand computation in float64, the deviations as named options, and the
``stable`` objective training as ``paper`` did before issue 23 (float64, to 1e-9).

Hand computations use an independent distance (the arcosh form of the Poincaré distance, where
the code uses the asinh form) and explicit per-step loops over the predictor (prefix calls of
``step_all``, where the code branches off one teacher-forced pass).
"""

from __future__ import annotations

import math

import pytest
import torch

from geoworld_cli.errors import ConfigError

C0 = 0.7  # a curvature other than 1, so that a missing √c shows


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def paper_model(geometry: str = "hyperbolic", d: int = 6, actions: int = 4, seed: int = 0):
    """A tiny float64 world model under the paper objective's overrides, head weights non-zero."""
    from geoworld_cli.models.config import preset_config
    from geoworld_cli.models.world_model import WorldModel
    from geoworld_cli.training.objectives import model_overrides

    torch.manual_seed(seed)
    over = model_overrides("paper", d)
    mcfg = preset_config("tiny", geometry=geometry, feature_dim=d, num_actions=actions, **over)
    if geometry == "hyperbolic":
        mcfg.curvature = C0
    model = WorldModel(mcfg)
    with torch.no_grad():
        torch.nn.init.normal_(model.predictor.head.weight, std=0.3 * model.config.width**-0.5)
    return model.double().eval()


def hand_dist(x, y, c):
    """Poincaré distance, arcosh form, float64: acosh(1 + 2c|x-y|²/((1-c|x|²)(1-c|y|²)))/√c."""
    num = 2 * c * ((x - y) ** 2).sum(-1)
    den = (1 - c * (x**2).sum(-1)) * (1 - c * (y**2).sum(-1))
    return torch.acosh(1 + num / den) / math.sqrt(c)


def hand_exp0(v, c):
    n = v.norm(dim=-1, keepdim=True)
    return torch.tanh(math.sqrt(c) * n) * v / (math.sqrt(c) * n)


def episode(b=3, n=5, d=6, actions=4, seed=1):
    """features (B, n+1, D) of moderate norm (exp0 stays off the boundary), actions, a mask
    with the last step of episode 0 padding."""
    g = torch.Generator().manual_seed(seed)
    feats = (0.4 * torch.randn(b, n + 1, d, generator=g)).double()
    acts = torch.randint(0, actions, (b, n), generator=g)
    mask = torch.ones(b, n, dtype=torch.bool)
    mask[0, -1] = False
    return feats, acts, mask


# ------------------------------------------------------------------ Eq. 2: s = exp0(E(x))
def test_eq2_projection_is_exp0_of_the_raw_feature():
    model = paper_model()
    c = model.curvature
    f = 0.5 * torch.randn(5, 6, dtype=torch.float64)
    torch.testing.assert_close(model.encode(f), hand_exp0(f, c), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(model.encode_target(f), hand_exp0(f, c), rtol=1e-12, atol=1e-12)
    # long features saturate tanh: the point lands on the projection sphere (finite, direction
    # kept, length lost) — in float64 at (1 - 1e-5)/√c
    big = 40 * torch.randn(5, 6, dtype=torch.float64)
    s = model.encode(big)
    assert bool(torch.isfinite(s).all())
    torch.testing.assert_close(
        s.norm(dim=-1), torch.full((5,), (1 - 1e-5) / math.sqrt(c), dtype=torch.float64)
    )
    torch.testing.assert_close(
        s / s.norm(dim=-1, keepdim=True), big / big.norm(dim=-1, keepdim=True)
    )
    # and in float32 at (1 - 4e-3)/√c: a raw 256-d feature of norm ~10 (the demo's) is there
    s32 = model.float().encode(10 * torch.nn.functional.normalize(torch.randn(5, 6), dim=-1))
    torch.testing.assert_close(s32.norm(dim=-1), torch.full((5,), (1 - 4e-3) / math.sqrt(c)))
    # Euclidean: exp0 is the identity, s = f
    euc = paper_model("euclidean")
    torch.testing.assert_close(euc.encode(big), big)


def test_scaled_projection_is_exp0_of_a_fixed_multiple_of_the_feature():
    """``--projection scaled``: s = exp0(k * E(x)) with a fixed k (0.01 unless --tangent-scale);
    nothing trains in it, the checkpoint keeps k, and the option hashes only when used."""
    from geoworld_cli.models.config import preset_config
    from geoworld_cli.models.world_model import WorldModel
    from geoworld_cli.run.fingerprint import config_hash
    from geoworld_cli.training.objectives import model_overrides
    from geoworld_cli.training.sft import SFTConfig

    assert model_overrides("paper", 6, "scaled") == {
        "projection": "scaled", "state_dim": 6, "tangent_scale": 0.01
    }  # fmt: skip
    for k in (0.01, 0.25):
        over = model_overrides("paper", 6, "scaled", k)
        mcfg = preset_config("tiny", feature_dim=6, num_actions=4, **over)
        mcfg.curvature = C0
        model = WorldModel(mcfg).double().eval()
        assert not [n for n, p in model.projection.named_parameters()]  # only c learns
        f = (0.4 / k) * torch.randn(5, 6, dtype=torch.float64)  # raw exp0 saturates these
        want = hand_exp0(k * f, model.curvature)
        torch.testing.assert_close(model.encode(f), want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(model.encode_target(f), want, rtol=1e-12, atol=1e-12)
        again = WorldModel(mcfg).double()
        again.load_state_dict(model.state_dict())
        torch.testing.assert_close(again.encode(f), want, rtol=1e-12, atol=1e-12)
    # the default config keeps its hash (tangent_scale None is left out); using it changes it
    assert "tangent_scale" not in __import__("json").dumps(
        __import__("geoworld_cli.run.fingerprint", fromlist=["x"]).to_jsonable(SFTConfig())
    )
    scaled = SFTConfig(projection="scaled", tangent_scale=0.05)
    scaled.validate()
    assert config_hash(scaled) != config_hash(SFTConfig(projection="scaled"))
    with pytest.raises(ConfigError, match="tangent_scale"):
        SFTConfig(tangent_scale=0.05).validate()  # the paper's exp0 has no factor
    with pytest.raises(ConfigError, match="tangent_scale"):
        SFTConfig(projection="scaled", tangent_scale=0.0).validate()


# ---------------------------------------------------- Eqs. 5–7: teacher forcing, targets
def hand_tf(model, feats, acts, mask):
    c = model.curvature
    s = hand_exp0(feats, c)
    total, count = 0.0, 0
    for k in range(acts.shape[1]):
        pred = model.step_all(model.encode(feats[:, : k + 1]), acts[:, : k + 1])[:, -1]
        d = hand_dist(pred, s[:, k + 1], c)
        total = total + (d * mask[:, k]).sum()
        count += int(mask[:, k].sum())
    return total / count


def test_eq7_teacher_forcing_term_against_a_per_step_loop():
    from geoworld_cli.training.losses import Batch, sft_terms

    model = paper_model()
    feats, acts, mask = episode()
    terms = sft_terms(model, Batch(feats, acts, mask), lam=1.0, rollout_term="paper")
    torch.testing.assert_close(
        terms.prediction, hand_tf(model, feats, acts, mask), rtol=1e-10, atol=0
    )


def test_eqs5_10_targets_carry_gradient_to_c_with_target_grad():
    """∂L/∂log c through inputs *and* targets equals the finite difference of the whole loss;
    with stop-gradient targets it misses the targets' part."""
    from geoworld_cli.training.losses import Batch, sft_terms

    model = paper_model()
    feats, acts, mask = episode()
    batch = Batch(feats, acts, mask)
    log_c = model.geometry.log_c

    def loss(grad):
        return sft_terms(model, batch, 0.5, rollout_term="paper", target_grad=grad).prediction

    grads = {}
    for grad in (True, False):
        model.zero_grad()
        loss(grad).backward()
        grads[grad] = float(log_c.grad)
    h, base = 1e-6, float(log_c.detach())
    with torch.no_grad():
        log_c.fill_(base + h)
        up = float(loss(True))
        log_c.fill_(base - h)
        down = float(loss(True))
        log_c.fill_(base)
    fd = (up - down) / (2 * h)
    assert grads[True] == pytest.approx(fd, rel=1e-6)
    assert abs(grads[False] - fd) > 1e-3 * abs(fd)  # the targets' share is real


# -------------------------------------------------------------- Eq. 8: the rollout term
def hand_rollout(model, feats, acts, mask):
    """Σ_t d(ŝ_{t+2}, s_{t+2}), ŝ_{t+2} = P([s_1..s_t, ŝ_{t+1}]), averaged over episodes."""
    c = model.curvature
    s = model.encode(feats)
    target = hand_exp0(feats, c)
    total = torch.zeros(feats.shape[0], dtype=torch.float64)
    for t in range(1, acts.shape[1]):  # t = 1..L-1 (1-based), prefix s_1..s_t
        prefix = s[:, :t]
        nxt = model.step_all(prefix, acts[:, :t])[:, -1]  # ŝ_{t+1}
        two = model.step_all(torch.cat([prefix, nxt[:, None]], 1), acts[:, : t + 1])[:, -1]
        total = total + hand_dist(two, target[:, t + 1], c) * mask[:, t]
    return total.mean()


def test_eq8_rollout_term_is_the_two_step_term_summed_over_every_t():
    from geoworld_cli.training.losses import Batch, sft_terms

    model = paper_model()
    feats, acts, mask = episode()
    terms = sft_terms(model, Batch(feats, acts, mask), lam=0.0, rollout_term="paper")
    ref = hand_rollout(model, feats, acts, mask)
    torch.testing.assert_close(terms.prediction, ref, rtol=1e-10, atol=0)
    mixed = sft_terms(model, Batch(feats, acts, mask), lam=0.3, rollout_term="paper")
    expected = 0.3 * hand_tf(model, feats, acts, mask) + 0.7 * ref
    torch.testing.assert_close(mixed.prediction, expected, rtol=1e-10, atol=0)
    averaged = sft_terms(model, Batch(feats, acts, mask), lam=0.0, rollout_term="averaged")
    assert (
        abs(float(averaged.prediction.detach()) - float(ref.detach())) > 1e-3
    )  # the options differ


# ------------------------------------------------- Eqs. 9–14: the GRL cost (one-step)
def hand_grl_geo(model, feats, acts, mask, gamma):
    c = model.curvature
    s = model.encode(feats)
    target = hand_exp0(feats, c)
    total = torch.zeros(feats.shape[0], dtype=torch.float64)
    for t in range(acts.shape[1]):
        pred = model.step_all(s[:, : t + 1], acts[:, : t + 1])[:, -1]  # from true s_1..s_t
        total = total + gamma**t * hand_dist(pred, target[:, t + 1], c) * mask[:, t]
    return total.mean()


def test_eqs9_10_grl_cost_is_discounted_one_step_distances_from_true_states():
    from geoworld_cli.training.losses import grl_terms

    model = paper_model()
    feats, acts, mask = episode()
    s1, targets = model.encode(feats[:, 0]), model.encode_target(feats[:, 1:])
    gamma = 0.9
    terms = grl_terms(
        model, s1, acts, targets, gamma, 0.0, mask=mask, features=feats, cost="one-step"
    )
    ref = hand_grl_geo(model, feats, acts, mask, gamma)
    torch.testing.assert_close(terms.prediction, ref, rtol=1e-10, atol=0)
    rolled = grl_terms(model, s1, acts, targets, gamma, 0.0, mask=mask, features=feats)
    assert (
        abs(float(rolled.prediction.detach()) - float(ref.detach())) > 1e-4
    )  # "rollout" is another cost
    with pytest.raises(ValueError, match="features"):
        grl_terms(model, s1, acts, targets, gamma, 0.0, mask=mask, cost="one-step")


# ------------------------------------------------------ Eq. 15: the triangle regulariser
def test_eq15_literal_hinge_over_the_predictions_triples():
    from geoworld_cli.training.losses import grl_terms

    model = paper_model()
    feats, acts, mask = episode(n=5)
    s1, targets = model.encode(feats[:, 0]), model.encode_target(feats[:, 1:])
    kw = dict(mask=mask, features=feats, cost="one-step")
    base = grl_terms(model, s1, acts, targets, 0.9, 0.0, **kw)
    lit = grl_terms(model, s1, acts, targets, 0.9, 2.0, "literal", **kw)
    # for a metric the printed hinge is identically 0 (the triangle inequality)
    assert float(lit.logs["triangle"]) == 0.0
    torch.testing.assert_close(lit.prediction, base.prediction)
    # on a non-metric "distance" (squared geodesic) it is not, and it runs over the T-2 triples
    # of the predictions ŝ_2..ŝ_{T+1} whose last point is real
    geometry = model.geometry
    real = geometry.dist
    object.__setattr__(geometry, "dist", lambda x, y: real(x, y) ** 2)
    try:
        lit = grl_terms(model, s1, acts, targets, 0.9, 2.0, "literal", **kw)
        preds = model.step_all(model.encode(feats[:, :-1]), acts)
    finally:
        object.__delattr__(geometry, "dist")
    c = model.curvature
    vals, count = 0.0, 0
    for k in range(acts.shape[1] - 2):
        a, b, cc = preds[:, k], preds[:, k + 1], preds[:, k + 2]
        d = lambda x, y: hand_dist(x, y, c) ** 2  # noqa: E731
        hinge = torch.relu(d(a, cc) - d(a, b) - d(b, cc))
        vals = vals + (hinge * mask[:, k + 2]).sum()
        count += int(mask[:, k + 2].sum())
    torch.testing.assert_close(torch.as_tensor(lit.logs["triangle"]).double(), vals / count)
    assert float(vals.detach()) > 0


# ------------------------------------------------------------- options and presets
def test_each_deviation_is_one_option_resolved_from_the_preset():
    from geoworld_cli.run.fingerprint import config_hash
    from geoworld_cli.training.grl import GRLConfig
    from geoworld_cli.training.objectives import PRESET_OPTIONS, model_overrides, option_for
    from geoworld_cli.training.sft import SFTConfig, loss_options

    assert SFTConfig().options() == {
        "projection": "exp0", "target_grad": True, "rollout_term": "paper"
    }  # fmt: skip
    assert SFTConfig(objective="stable").options() == {
        "projection": "normalised", "target_grad": False, "rollout_term": "averaged"
    }  # fmt: skip
    assert option_for(GRLConfig(), "paper", "grl_cost") == "one-step"
    assert option_for(GRLConfig(), "stable", "grl_cost") == "rollout"
    assert option_for(GRLConfig(grl_cost="one-step"), "stable", "grl_cost") == "one-step"
    for key, value in (("projection", "exp0"), ("target_grad", True), ("rollout_term", "paper")):
        cfg = SFTConfig(objective="stable", **{key: value})
        cfg.validate()
        assert cfg.options()[key] == value
        others = {k: v for k, v in cfg.options().items() if k != key}
        assert others == {k: PRESET_OPTIONS["stable"][k] for k in others}  # one switched on
        assert config_hash(cfg) != config_hash(SFTConfig(objective="stable"))
    assert loss_options(SFTConfig(objective="stable", rollout_term="paper"))["rollout_term"] == (
        "paper"
    )
    assert model_overrides("paper", 8) == {"projection": "exp0", "state_dim": 8}
    assert model_overrides("stable", 8) == {"projection": "fixed", "state_dim": 8}
    assert model_overrides("stable", 8, "exp0") == {"projection": "exp0", "state_dim": 8}
    with pytest.raises(ConfigError, match="projection"):
        SFTConfig(objective="anticollapse", projection="exp0").validate()
    with pytest.raises(ConfigError, match="non-contrastive"):
        SFTConfig(objective="stable", instance_weight=0.5).validate()
    with pytest.raises(ConfigError, match="negatives"):
        GRLConfig(objective="stable", negatives=4).validate()


def pinned_training(objective: str) -> list[tuple[str, str, float, float]]:
    """5 SFT + 5 GRL AdamW steps of a tiny model on random data, per geometry, in float64 ->
    (geometry, phase, final loss, c) and (geometry, "params_sq", sum of every squared parameter
    and buffer, 0).

    float64, not float32: a float32 run (and a hash of its parameters) depends on the CPU's
    kernels (last release's float32 pins failed on another CPU with last release's own code:
    losses 3e-7 to 3e-3 apart after 10 steps), while float64 runs agree across them far below
    the tolerance of the test."""
    from geoworld_cli.models.world_model import WorldModel
    from geoworld_cli.training.grl import GRLConfig, _grl_step_loss
    from geoworld_cli.training.losses import Batch
    from geoworld_cli.training.objectives import freeze_for_grl, option_for
    from geoworld_cli.training.sft import (
        SFTConfig,
        _sft_step_loss,
        build_model_config,
        loss_options,
    )

    out = []
    default = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        for geometry in ("hyperbolic", "euclidean"):
            g = torch.Generator().manual_seed(0)
            feats = 3.0 * torch.randn(8, 5, 16, generator=g) + 1.0
            acts = torch.randint(0, 5, (8, 4), generator=g)
            mask = torch.ones(8, 4, dtype=torch.bool)
            mask[0, 3] = False
            batch = Batch(feats, acts, mask)
            cfg = SFTConfig(objective=objective, geometry=geometry, preset="tiny", seed=0)
            cfg.validate()
            torch.manual_seed(0)
            model = WorldModel(build_model_config(cfg, 16, 5)).double().eval()
            reg = cfg.anti_collapse()
            opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
            for _ in range(5):
                loss, _ = _sft_step_loss(model, batch, cfg.lam, reg, **loss_options(cfg))
                opt.zero_grad()
                loss.backward()
                opt.step()
                model.clamp_()
                model.update_target()
            out.append((geometry, "sft", float(loss.detach()), float(model.curvature)))
            gcfg = GRLConfig(objective=objective, horizon=4)
            gcfg.validate()
            freeze_for_grl(model, objective)
            greg = gcfg.anti_collapse(objective)
            cost = option_for(gcfg, objective, "grl_cost")
            opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
            for _ in range(5):
                loss, _ = _grl_step_loss(model, batch, gcfg, greg, cost)
                opt.zero_grad()
                loss.backward()
                opt.step()
                model.clamp_()
                model.update_target()
            out.append((geometry, "grl", float(loss.detach()), float(model.curvature)))
            sq = sum(
                float(v.detach().double().pow(2).sum())
                for _, v in sorted(model.state_dict().items())
                if v.is_floating_point()
            )
            out.append((geometry, "params_sq", sq, 0.0))
    finally:
        torch.set_default_dtype(default)
    return out


#: The same 5 + 5 steps run by main at 7daa890 (before issue 23 changed ``paper``) under its
#: ``paper`` objective, in float64 (that release's SFT/GRL step functions and arguments;
#: computed on an AMD EPYC, family 26, where last release's code gives the same digits).
PAPER_BEFORE = [
    ("hyperbolic", "sft", 3.7149141076554137, 0.9511460148402148),
    ("hyperbolic", "grl", 19.851163535597788, 0.9511460148402148),
    ("hyperbolic", "params_sq", 1148.3513647032064, 0.0),
    ("euclidean", "sft", 2.8611697711956765, 0.0),
    ("euclidean", "grl", 10.325254199434546, 0.0),
    ("euclidean", "params_sq", 1160.5190344978298, 0.0),
]


def test_stable_trains_as_the_paper_objective_of_before():
    got = pinned_training("stable")
    assert [g[:2] for g in got] == [p[:2] for p in PAPER_BEFORE]
    for g, p in zip(got, PAPER_BEFORE, strict=True):
        assert g[2] == pytest.approx(p[2], rel=1e-9), g[:2]
        assert g[3] == pytest.approx(p[3], rel=1e-12, abs=1e-15), g[:2]
    # the pin can fail: today's paper objective is another function
    assert pinned_training("paper")[0][2] != pytest.approx(PAPER_BEFORE[0][2], rel=1e-6)
