"""World model: config, projection, block-causal predictor, KV cache, heads, checkpoints."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import save_file

from geoworld_cli.errors import ConfigError, RunError
from geoworld_cli.models import (
    ModelConfig,
    WorldModel,
    count_parameters,
    load_world_model,
    preset_config,
    save_world_model,
)
from geoworld_cli.models.checkpoint import read_model_config
from geoworld_cli.models.predictor import block_causal_mask

D, K, A = 12, 5, 3  # feature dim, step labels, continuous action dim


def small_config(**kw) -> ModelConfig:
    base = dict(feature_dim=D, state_dim=8, depth=2, width=16, heads=2, max_steps=8)
    if "action_dim" not in kw:
        base["num_actions"] = K
    return preset_config("tiny", **{**base, **kw})


def make_model(seed: int = 0, dtype=torch.float64, **kw) -> WorldModel:
    torch.manual_seed(seed)
    model = WorldModel(small_config(**kw)).to(dtype)
    with torch.no_grad():  # a trained-looking head (the zero init would hide head bugs)
        model.predictor.head.weight.normal_(0, 0.5)
    return model


def actions_for(model: WorldModel, b: int, t: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    if model.config.discrete:
        return torch.randint(0, model.config.num_actions, (b, t), generator=g)
    return torch.randn(b, t, model.config.action_dim, generator=g, dtype=torch.float64)


def features(b: int, n: int, seed: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 3.0 + 2.0 * torch.randn(b, n, D, generator=g, dtype=torch.float64)


# ------------------------------------------------------------------------- config
def test_presets_fill_sizes_and_overrides_win():
    assert (ModelConfig(preset="small").depth, ModelConfig(preset="small").width) == (4, 256)
    cfg = preset_config("base", depth=3, feature_dim=7, num_actions=2)
    assert (cfg.depth, cfg.width, cfg.heads, cfg.state_dim) == (3, 512, 8, 256)
    paper = preset_config("paper")
    assert (paper.depth, paper.heads, paper.width) == (24, 16, 1024)


@pytest.mark.parametrize(
    "kw, key",
    [
        ({"heads": 3}, "heads"),
        ({"curvature": 20.0}, "curvature"),
        ({"dropout": 1.0}, "dropout"),
        ({"num_actions": 3, "action_dim": 2}, "action_dim"),
        ({"ema_decay": 1.5}, "ema_decay"),
    ],
)
def test_config_validation_names_the_key(kw, key):
    with pytest.raises(ConfigError, match=key):
        preset_config("tiny", **kw)


def test_config_complete_needs_data_dims_and_round_trips():
    cfg = preset_config("tiny")  # fine while parsing a recipe
    with pytest.raises(ConfigError, match="feature_dim"):
        WorldModel(cfg)
    full = small_config(head="expmap0", positional="sinusoidal")
    again = ModelConfig.from_dict(json.loads(json.dumps(full.to_dict())))
    assert again == full
    with pytest.raises(ConfigError, match="unknown key 'depthh'"):
        ModelConfig.from_dict({**full.to_dict(), "depthh": 3})
    with pytest.raises(ConfigError, match="preset"):
        preset_config("huge")


# --------------------------------------------------------------------- projection
def test_projection_matches_hand_computation_and_stays_inside():
    model = make_model()
    f = features(3, 4) * 50.0  # raw, huge features: the clip must keep points off the boundary
    p = model.projection
    c = float(model.geometry.c.detach())
    v = torch.nn.functional.layer_norm(f, (D,), p.norm.weight, p.norm.bias, 1e-5)
    v = (v @ p.linear.weight.T + p.linear.bias) * p.log_alpha.exp()
    assert math.isclose(float(p.log_alpha.detach()), -0.5 * math.log(8), rel_tol=1e-6)
    n = v.norm(dim=-1, keepdim=True)
    v = v * torch.clamp(3.0 / (math.sqrt(c) * n + 1e-5), max=1.0)
    n = v.norm(dim=-1, keepdim=True)
    expect = torch.tanh(math.sqrt(c) * n) * v / (math.sqrt(c) * n)
    got = model.encode(f)
    torch.testing.assert_close(got, expect, rtol=1e-12, atol=1e-12)
    assert float(got.detach().norm(dim=-1).max()) * math.sqrt(c) <= math.tanh(3.0) + 1e-9
    # EMA target projection starts as an exact copy and carries no gradient.
    assert torch.equal(model.encode_target(f), got.detach())
    assert not model.encode_target(f).requires_grad


def test_euclidean_projection_is_linear_map_without_ball():
    model = make_model(geometry="euclidean")
    f = features(2, 3)
    p = model.projection
    v = torch.nn.functional.layer_norm(f, (D,), p.norm.weight, p.norm.bias, 1e-5)
    expect = (v @ p.linear.weight.T + p.linear.bias) * p.log_alpha.exp()
    torch.testing.assert_close(model.encode(f), expect)
    assert float(model.geometry.c) == 0.0


# ---------------------------------------------------------------------- predictor
def test_block_causal_mask_by_hand():
    m = block_causal_mask(3)
    expect = torch.tensor(
        [
            [1, 1, 0, 0, 0, 0],
            [1, 1, 0, 0, 0, 0],
            [1, 1, 1, 1, 0, 0],
            [1, 1, 1, 1, 0, 0],
            [1, 1, 1, 1, 1, 1],
            [1, 1, 1, 1, 1, 1],
        ],
        dtype=torch.bool,
    )
    assert torch.equal(m, expect)


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_shapes(kind):
    kw = {} if kind == "discrete" else {"action_dim": A}
    model = make_model(**kw)
    b, t = 3, 5
    s = model.encode(features(b, t + 1))
    a = actions_for(model, b, t)
    assert s.shape == (b, t + 1, 8)
    assert model.step_all(s[:, :-1], a).shape == (b, t, 8)
    assert model.rollout(s[:, 0], a).shape == (b, t, 8)
    assert model.energy(model.rollout(s[:, 0], a)[:, -1], s[:, -1]).shape == (b,)
    assert model.energy(s[:, None], s[None, :]).shape == (b, b, t + 1)  # broadcasting


@pytest.mark.parametrize("kind", ["discrete", "continuous"])
def test_mask_perturbing_later_steps_leaves_earlier_outputs(kind):
    kw = {} if kind == "discrete" else {"action_dim": A}
    model = make_model(**kw)
    s = model.encode(features(2, 6))[:, :5].detach()
    a = actions_for(model, 2, 5)
    base = model.step_all(s, a)
    t = 2  # perturb steps t+1.. (0-based index t) in both the state and the action
    s2 = s.clone()
    s2[:, t:] = model.encode(features(2, 6, seed=9))[:, t:5].detach()
    a2 = a.clone()
    a2[:, t:] = (a[:, t:] + 1) % K if kind == "discrete" else a[:, t:] + 1.0
    out = model.step_all(s2, a2)
    assert torch.equal(out[:, :t], base[:, :t])  # masked keys get exactly zero weight
    assert (out[:, t:] - base[:, t:]).abs().max() > 1e-3  # and later outputs do change


@pytest.mark.parametrize(
    "kw",
    [{}, {"action_dim": A}, {"positional": "sinusoidal"}, {"head": "expmap0"}],
    ids=["discrete", "continuous", "sinusoidal", "expmap0-head"],
)
def test_kv_cache_rollout_equals_full_recomputation(kw):
    model = make_model(**kw)
    s1 = model.encode(features(4, 1))[:, 0]
    a = actions_for(model, 4, 7)
    fast, ref = model.rollout(s1, a), model.rollout_reference(s1, a)
    assert (fast - ref).abs().max() < 1e-10
    # The rollout really is autoregressive: not the same as feeding s1 at every step.
    assert (
        fast[:, 1:] - model.step_all(s1[:, None].expand(-1, 7, -1), a)[:, 1:]
    ).abs().max() > 1e-3


def test_cached_steps_equal_teacher_forced_forward():
    model = make_model()
    s = model.encode(features(3, 6))[:, :6]
    a = actions_for(model, 3, 6)
    tangent = model.geometry.logmap0(s)
    full = model.predictor(tangent, a)
    cache = model.predictor.new_cache()
    steps = [model.predictor.step(tangent[:, k], a[:, k], cache) for k in range(6)]
    assert cache.steps == 6 and cache.keys[0].shape == (3, 2, 12, 8)
    assert (torch.stack(steps, 1) - full).abs().max() < 1e-10


def test_prefix_keys_and_values_are_the_cached_steps():
    model = make_model()
    s = model.encode(features(3, 6))[:, :6]
    a = actions_for(model, 3, 6)
    tangent = model.geometry.logmap0(s)
    w, prefix = model.predictor(tangent, a, keep_prefix=True)
    cache = model.predictor.new_cache()
    for k in range(6):
        model.predictor.step(tangent[:, k], a[:, k], cache)
    assert prefix.steps == 6 and torch.equal(w, model.predictor(tangent, a))
    for mine, theirs in zip(prefix.keys + prefix.values, cache.keys + cache.values, strict=True):
        assert mine.shape == theirs.shape == (3, 2, 12, 8)
        assert (mine - theirs).abs().max() < 1e-12


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"action_dim": A},
        {"positional": "sinusoidal"},
        {"head": "expmap0"},
        {"geometry": "euclidean"},
        {"geometry": "lorentz"},
        {"depth": 1},
        {"depth": 3},
    ],
    ids=[
        "ball",
        "continuous",
        "sinusoidal",
        "expmap0-head",
        "euclidean",
        "lorentz",
        "1-block",
        "3-blocks",
    ],
)
def test_branch_steps_equal_a_pass_over_each_branched_sequence(kw):
    """Row j of branch_steps = the last row of step_all over [s_1..s_{j+1}, x_j] with actions
    [a_1..a_{j+1}, b_j]: computed here by one full pass per j (float64)."""
    model = make_model(**kw)
    b, t = 3, 6
    s = model.encode(features(b, t))
    a = actions_for(model, b, t)
    x = model.encode(features(b, t - 1, seed=5))  # the branched states, one per j
    acts = actions_for(model, b, t - 1, seed=6)
    preds, prefix = model.step_all(s, a, keep_prefix=True)
    assert torch.equal(preds, model.step_all(s, a))
    out = model.branch_steps(x, acts, prefix)
    assert out.shape == x.shape
    for j in range(t - 1):
        seq = torch.cat([s[:, : j + 1], x[:, j : j + 1]], 1)
        seq_a = torch.cat([a[:, : j + 1], acts[:, j : j + 1]], 1)
        ref = model.step_all(seq, seq_a)[:, -1]
        assert (out[:, j] - ref).abs().max() < 1e-12, j
    # A branch sees only steps 0..j of the prefix: changing later steps leaves it alone.
    s2 = s.clone()
    s2[:, 3:] = model.encode(features(b, t, seed=8))[:, 3:]
    _, prefix2 = model.step_all(s2, a, keep_prefix=True)
    out2 = model.branch_steps(x, acts, prefix2)
    assert (out2[:, :3] - out[:, :3]).abs().max() < 1e-12
    assert (out2[:, 3:] - out[:, 3:]).abs().max() > 1e-6


def test_branch_steps_cost_a_step_each_not_a_pass():
    """The point of branching: k branch steps cost about one teacher-forced pass over k steps
    (2 tokens each, attending to the prefix), not k passes over j + 2 steps (FLOPs counted)."""
    from torch.utils.flop_counter import FlopCounterMode

    model = make_model(width=64, heads=4)
    b, t = 4, 8
    s = model.encode(features(b, t))
    a = actions_for(model, b, t)
    x = model.encode(features(b, t - 1, seed=5))
    acts = actions_for(model, b, t - 1, seed=6)
    _, prefix = model.step_all(s, a, keep_prefix=True)
    with FlopCounterMode(display=False) as branched:
        model.branch_steps(x, acts, prefix)
    with FlopCounterMode(display=False) as passes:
        for j in range(t - 1):
            seq = torch.cat([s[:, : j + 1], x[:, j : j + 1]], 1)
            model.step_all(seq, torch.cat([a[:, : j + 1], acts[:, j : j + 1]], 1))
    with FlopCounterMode(display=False) as one_pass:
        model.step_all(s[:, : t - 1], a[:, : t - 1])
    assert branched.get_total_flops() <= 1.1 * one_pass.get_total_flops()
    assert branched.get_total_flops() * 4 < passes.get_total_flops()


def test_branch_steps_need_a_long_enough_prefix():
    model = make_model()
    s = model.encode(features(2, 3))
    a = actions_for(model, 2, 3)
    _, prefix = model.step_all(s[:, :2], a[:, :2], keep_prefix=True)
    with pytest.raises(ValueError, match="prefix of >= 3 steps"):
        model.branch_steps(s, a, prefix)


def test_geodesic_head_is_parallel_transported_expmap():
    model = make_model()
    g = model.geometry
    s = model.encode(features(5, 1))[:, 0]
    w = 0.3 * torch.randn(5, 8, dtype=torch.float64)
    nxt = model.next_state(s, w)
    # expmap(s, P_{0->s}(w)) with P_{0->s}(w) = (λ_0/λ_s)·w, λ_0 = 2.
    torch.testing.assert_close(nxt, g.expmap(s, 2.0 / g.lambda_x(s) * w), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g.dist(s, nxt), 2 * w.norm(dim=-1), rtol=1e-9, atol=1e-12)


def test_geodesic_head_stays_inside_the_ball():
    model = make_model(dtype=torch.float32, curvature=2.0)
    with torch.no_grad():
        model.predictor.head.weight.normal_(0, 100.0)  # wild outputs
    s1 = model.encode(features(6, 1).float())[:, 0]
    with torch.no_grad():
        out = model.rollout(s1, actions_for(model, 6, 8))
    radius = out.norm(dim=-1) * math.sqrt(2.0)  # sqrt(c)·|x|, must stay <= 1 - eps (float32)
    assert torch.isfinite(out).all() and float(radius.max()) <= 1 - 4e-3 + 1e-6
    assert float(radius.max()) > 0.99  # the outputs really were wild (pushed to the margin)
    # ...and logmap0 of every predicted state is finite (they are fed back as tokens).
    assert torch.isfinite(model.geometry.logmap0(out)).all()


def test_euclidean_head_adds_and_energy_is_mean_l1():
    model = make_model(geometry="euclidean")
    s, w = torch.randn(4, 8, dtype=torch.float64), torch.randn(4, 8, dtype=torch.float64)
    torch.testing.assert_close(model.next_state(s, w), s + w)
    S = model.config.state_dim
    # mean L1, scale-matched to the ball's flat limit 2|x - y|_2: sqrt(2π·S)
    want = (s - w).abs().mean(-1) * math.sqrt(2 * math.pi * S)
    torch.testing.assert_close(model.energy(s, w), want)
    unscaled = make_model(geometry="euclidean", match_scale=False)
    torch.testing.assert_close(unscaled.energy(s, w), (s - w).abs().mean(-1))


def test_matched_euclidean_scale_equals_the_ball_near_the_origin():
    """For small isotropic differences the matched mean-L1 distance has the magnitude of the
    Poincaré distance (whose flat limit is 2|x - y|_2): ratio -> 1 over many pairs."""
    from geoworld_cli.geometry import Euclidean, PoincareBall
    from geoworld_cli.geometry.euclidean import matched_scale

    S = 64
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(4000, S, generator=gen, dtype=torch.float64) * 1e-3
    y = torch.randn(4000, S, generator=gen, dtype=torch.float64) * 1e-3
    ball = PoincareBall(c=1.0).double()
    flat = Euclidean("l1", matched_scale("l1", S))
    ratio = float(flat.dist(x, y).mean() / ball.dist(x, y).mean())
    assert abs(ratio - 1) < 0.02
    assert abs(float(Euclidean("l1").dist(x, y).mean() / ball.dist(x, y).mean()) - 1) > 0.9


def test_rollout_checks_horizon_and_action_ids():
    model = make_model()
    s1 = model.encode(features(2, 1))[:, 0]
    with pytest.raises(ConfigError, match="max_steps = 8"):
        model.rollout(s1, torch.zeros(2, 9, dtype=torch.long))
    with pytest.raises(ConfigError, match=r"\[0, 5\)"):
        model.rollout(s1, torch.full((2, 3), 5))


def test_rollout_is_differentiable_to_curvature():
    model = make_model()
    s1 = model.encode(features(3, 1))[:, 0]
    out = model.rollout(s1, actions_for(model, 3, 4))
    out.norm(dim=-1).sum().backward()
    assert model.geometry.log_c.grad is not None and model.geometry.log_c.grad.abs() > 0
    assert model.predictor.state_encoder.weight.grad.abs().sum() > 0


# ------------------------------------------------------------------ training API
def test_param_groups_clamp_and_ema():
    model = make_model()
    groups = model.param_groups(0.05)
    ids = [id(p) for grp in groups for p in grp["params"]]
    trainable = [p for p in model.parameters() if p.requires_grad]
    assert sorted(ids) == sorted(id(p) for p in trainable)  # each once, no EMA params
    no_decay = {id(p) for p in groups[1]["params"]}
    for p in (model.geometry.log_c, model.projection.log_alpha, model.predictor.pos_embed):
        assert id(p) in no_decay
    assert all(p.ndim >= 2 for p in groups[0]["params"]) and groups[1]["weight_decay"] == 0.0
    opt = torch.optim.AdamW(groups, lr=1e-3)  # AdamW accepts the groups as they are
    assert len(opt.param_groups) == 2

    with torch.no_grad():
        model.geometry.log_c.fill_(5.0)
        model.projection.log_alpha.fill_(0.7)
    model.clamp_()
    assert math.isclose(model.curvature, 10.0, rel_tol=1e-6)
    assert float(model.projection.log_alpha.detach()) == 0.0

    online = [p.detach().clone() for p in model.projection.parameters()]
    old = [p.detach().clone() for p in model.target_projection.parameters()]
    with torch.no_grad():
        for p in model.projection.parameters():
            p.add_(1.0)
    model.update_target()
    for t, o, new in zip(old, online, model.target_projection.parameters(), strict=True):
        torch.testing.assert_close(new, 0.99 * t + 0.01 * (o + 1.0))


def test_geometry_is_shared_once_even_after_deepcopy():
    import copy

    model = make_model()
    assert [k for k in model.state_dict() if k.endswith("log_c")] == ["geometry.log_c"]
    clone = copy.deepcopy(model)
    assert clone.projection.geometry is clone.geometry is clone.target_projection.geometry
    assert clone.geometry is not model.geometry


def test_paper_preset_is_about_300m_counted_on_meta():
    cfg = preset_config("paper", feature_dim=1408, num_actions=105)
    w, s, f, k, depth, steps = 1024, 1024, 1408, 105, 24, 16
    block = 3 * w * w + 3 * w + w * w + w + 4 * w * w + 4 * w + 4 * w * w + w + 4 * w
    predictor = k * w + (s * w + w) + steps * w + depth * block + 2 * w + (w * s + s)
    projection = 2 * f + f * s + s + 1
    assert count_parameters(cfg) == predictor + projection + 1  # + log c
    assert 290e6 < count_parameters(cfg) < 320e6
    assert count_parameters(cfg, trainable_only=False) == count_parameters(cfg) + projection


# -------------------------------------------------------------------- checkpoint
def test_checkpoint_round_trip_is_exact(tmp_path):
    model = make_model(action_dim=A, head="expmap0")
    with torch.no_grad():
        model.geometry.log_c.fill_(0.3)
        model.target_projection.linear.weight.mul_(0.5)
    path = save_world_model(model, tmp_path / "m.safetensors")
    assert read_model_config(path) == model.config
    again = load_world_model(path)
    assert again.config == model.config
    for (k1, v1), (k2, v2) in zip(
        model.state_dict().items(), again.state_dict().items(), strict=True
    ):
        assert k1 == k2 and v1.dtype == v2.dtype and torch.equal(v1, v2)
    s1 = model.encode(features(2, 1))[:, 0]
    a = actions_for(model, 2, 4)
    assert torch.equal(model.rollout(s1, a), again.rollout(s1, a))
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left no temp file


def test_identical_saves_are_byte_identical(tmp_path):
    """Issue 24 row 21: safetensors orders the metadata by a per-call hash; the files of the
    same model (and of the same trainer state) must not depend on it."""
    from safetensors import safe_open

    from geoworld_cli.models.checkpoint import safetensors_bytes

    model = make_model(action_dim=A, head="expmap0")
    blobs = {save_world_model(model, tmp_path / f"m{i}.safetensors").read_bytes() for i in range(8)}
    assert len(blobs) == 1
    tensors = {"b": torch.ones(3, dtype=torch.float64), "a": torch.zeros(2, 2)}
    meta = {"z": "1", "format": "x", "step": "4", "meta": "{}", "resume_key": "k"}
    assert len({safetensors_bytes(tensors, dict(meta)) for _ in range(8)}) == 1
    (tmp_path / "t.safetensors").write_bytes(safetensors_bytes(tensors, meta))
    with safe_open(str(tmp_path / "t.safetensors"), "pt") as f:  # still a valid file
        assert f.metadata() == meta and sorted(f.keys()) == ["a", "b"]
        assert torch.equal(f.get_tensor("b"), tensors["b"])
        assert torch.equal(f.get_tensor("a"), tensors["a"])


def test_checkpoint_errors(tmp_path):
    with pytest.raises(RunError, match="not found"):
        load_world_model(tmp_path / "missing.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00not json")
    with pytest.raises(RunError, match="not a safetensors"):
        load_world_model(bad)
    plain = tmp_path / "plain.safetensors"
    save_file({"x": torch.zeros(2)}, str(plain))
    with pytest.raises(RunError, match="metadata"):
        load_world_model(plain)
    # Tensors of one model under the config of another: shape mismatch, named.
    small, big = make_model(), make_model(state_dim=16)
    path = tmp_path / "mixed.safetensors"
    tensors = {k: v.contiguous() for k, v in small.state_dict().items()}
    meta = {
        "format": "geoworld-world-model",
        "format_version": "1",
        "model_config": json.dumps(big.config.to_dict()),
    }
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(RunError, match="shape"):
        load_world_model(path)
    meta["model_config"] = json.dumps({**big.config.to_dict(), "depth": "two"})
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(ConfigError, match="depth"):
        load_world_model(path)
