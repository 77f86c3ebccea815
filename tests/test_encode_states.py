"""What SFT's step reuses instead of recomputing (``WorldModel.encode_states``).

- A fixed projection's EMA copy is itself: the target is the online result, computed once.
- A clipped tangent vector is the logmap0 of its exp₀ where the geometry's expmap0 caps
  nothing below the clip: the predictor reads it (``step_all(..., tangents=)``).

Both are the same functions: the loss and every gradient equal the path that recomputes
(float64, each objective and geometry), and ``inverts_clipped`` is checked by brute force.
"""

from __future__ import annotations

import math

import pytest
import torch
from test_losses import D, K, make_model

from geoworld_cli.geometry import Euclidean, PoincareBall
from geoworld_cli.geometry.lorentz import Lorentz
from geoworld_cli.models import WorldModel
from geoworld_cli.training import objectives as obj
from geoworld_cli.training.anticollapse import AntiCollapse
from geoworld_cli.training.losses import Batch, sft_loss


def _model(objective: str, geometry: str) -> WorldModel:
    return make_model(geometry, **obj.model_overrides(objective, D))


def _batch(scale: float) -> Batch:
    g = torch.Generator().manual_seed(1)
    feats = scale * (0.5 + torch.randn(3, 5, D, generator=g, dtype=torch.float64))
    return Batch(feats, torch.randint(0, K, (3, 4), generator=g))


def _loss_and_grads(model, batch, objective, recompute: bool):
    reg = AntiCollapse(**obj.PRESET_WEIGHTS[objective])
    opts = {
        k: v
        for k, v in obj.PRESET_OPTIONS[objective].items()
        if k in ("rollout_term", "target_grad")
    }
    if recompute:  # the path before: both projections run, the predictor takes logmap0

        def encode_states(features, target_grad=False):
            return model.encode(features), model.encode_target(features, grad=target_grad), None

        model.encode_states = encode_states
    try:
        loss, _ = sft_loss(model, batch, 0.5, reg, **opts)
    finally:
        model.__dict__.pop("encode_states", None)
    params = [p for p in model.parameters() if p.requires_grad]
    return loss, torch.autograd.grad(loss, params, allow_unused=True)


@pytest.mark.parametrize("geometry", ["hyperbolic", "lorentz", "euclidean"])
@pytest.mark.parametrize("objective", ["paper", "stable", "anticollapse"])
@pytest.mark.parametrize("scale", [1.0, 30.0])  # 30: raw features past the ball's cap
def test_sft_step_equals_the_recomputing_path(objective, geometry, scale):
    model = _model(objective, geometry)
    batch = _batch(scale)
    fast, g_fast = _loss_and_grads(model, batch, objective, recompute=False)
    slow, g_slow = _loss_and_grads(model, batch, objective, recompute=True)
    assert math.isclose(float(fast.detach()), float(slow.detach()), rel_tol=1e-10, abs_tol=1e-12)
    for a, b in zip(g_fast, g_slow, strict=True):
        if b is None or a is None:  # a path that carries no gradient in one of them is zero
            other = a if b is None else b
            assert other is None or float(other.abs().max()) < 1e-10
            continue
        # 1e-7: on the hyperboloid, raw features (|f| ~ 3) give x_0 ~ 500, and the curvature's
        # gradient sums terms that cancel by that much; one graph for both uses of the states
        # adds them in another order (float64 rounding: 2e-8 relative at worst here)
        assert float((a - b).abs().max()) <= 1e-7 * max(1.0, float(b.abs().max()))


def test_fixed_projection_target_is_the_online_result():
    model = _model("stable", "hyperbolic")
    f = _batch(1.0).features
    online, target = model.encode_pair(f)
    assert torch.equal(target, model.encode_target(f))
    assert target.data_ptr() == online.data_ptr() and not target.requires_grad
    _, target_g = model.encode_pair(f, target_grad=True)
    assert target_g.requires_grad  # the paper's targets carry gradient to c
    learned = _model("anticollapse", "hyperbolic")
    with torch.no_grad():  # an EMA copy that moved away from the online projection
        learned.target_projection.linear.weight.mul_(0.5)
    online, target = learned.encode_pair(f)
    assert torch.equal(target, learned.encode_target(f))
    assert not torch.equal(target, online)


def test_tangents_only_where_exact():
    for objective, expected in (("stable", True), ("paper", False)):
        model = _model(objective, "hyperbolic")
        _, _, tangent = model.encode_states(_batch(1.0).features)
        assert (tangent is not None) is expected


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_inverts_clipped_by_brute_force(dtype):
    """Where a geometry says its expmap0 inverts every clipped vector, logmap0(expmap0(u))
    returns u to float rounding for norms up to and past the clip; where it says not, some u
    does not come back."""
    torch.manual_seed(2)
    v = torch.randn(4096, 16, dtype=torch.float64) * torch.logspace(-3, 2, 4096)[:, None]
    v = v.to(dtype)
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    geometries = [
        (PoincareBall(c=0.7, clip_r=3.0), True),
        (PoincareBall(c=0.7, clip_r=3.2 if dtype == torch.float32 else 6.2), False),
        (Lorentz(c=0.7, clip_r=3.0), True),
        (Euclidean(), True),
    ]
    for geo, says in geometries:
        assert geo.inverts_clipped(dtype) is says, geo
        with torch.no_grad():
            u = geo.clip_tangent(v)
            back = geo.logmap0(geo.expmap0(u))
        err = float(((back - u).norm(dim=-1) / u.norm(dim=-1).clamp_min(1e-30)).max())
        assert (err < tol) is says, (geo, err)
