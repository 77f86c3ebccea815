"""Objective presets of ``geoworld sft`` / ``geoworld grl``: the paper's method and ours.

Both presets train both geometries alike (same terms, same weights; the Euclidean energy is
scale-matched to the ball's, ``geometry/euclidean.py``), so a difference between a hyperbolic
and a Euclidean run under one preset is a difference of geometry.

``paper`` — GeoWorld as written:
  * projection: exp₀ of the frozen feature after a fixed, non-trained normalisation (LayerNorm
    without affine, × D^(-1/2); ``models/projection.py``); only the curvature c is learnable,
    and the latent dimension is the feature dimension;
  * SFT: λ·L_TF + (1-λ)·L_rollout, non-contrastive (no InfoNCE, no variance term);
  * GRL: Σ γ^{t-1} d(ŝ_{t+1}, s_{t+1}) + β·L_Δ, updating the **predictor only** (projection and
    c frozen at their SFT values);
  * targets: the projection of the frozen features, computed without gradient (stop-gradient,
    as in JEPA; the "EMA" copy of a parameter-free projection is the projection itself), so c
    learns only through the predictor's inputs s_t = exp₀(f_t) and its predictions, never
    through the targets.

``paper`` is the default: on the demo world's validation episodes it plans better than
``anticollapse`` in both geometries (docs/RESULTS.md).

``anticollapse`` — the project's variant (the defaults before the presets existed):
  * projection: LayerNorm → Linear → × α → exp₀, trainable, with an EMA target copy;
  * SFT and GRL add a predictive InfoNCE (each prediction must pick its own target among the
    batch's) and an instance InfoNCE (online vs EMA encodings), weight 0.5 each, τ = 0.5;
  * GRL updates projection, c and predictor.

Explicit weights (``--predictive-weight`` ...) override the anticollapse preset; with
``paper`` they must stay unset or 0 (a contrastive term would no longer be the paper's method).
"""

from __future__ import annotations

from typing import Any, Literal

from geoworld_cli.errors import ConfigError

ObjectiveName = Literal["paper", "anticollapse"]
OBJECTIVES: tuple[str, ...] = ("paper", "anticollapse")

#: Anti-collapse weights per preset (None in a stage config = this value).
PRESET_WEIGHTS: dict[str, dict[str, float]] = {
    "paper": {"predictive_weight": 0.0, "instance_weight": 0.0, "variance_weight": 0.0},
    "anticollapse": {"predictive_weight": 0.5, "instance_weight": 0.5, "variance_weight": 0.0},
}


def check_objective(name: Any) -> str:
    if name not in OBJECTIVES:
        raise ConfigError(f"invalid objective = {name!r}: expected one of {', '.join(OBJECTIVES)}")
    return name


def anti_collapse_for(cfg: Any, objective: str):
    """The :class:`AntiCollapse` of a stage config under ``objective``: unset (None) weights
    take the preset's value; a non-zero weight under ``paper`` is a ConfigError."""
    from geoworld_cli.training.losses import AntiCollapse

    check_objective(objective)
    weights = {}
    for key, default in PRESET_WEIGHTS[objective].items():
        value = getattr(cfg, key)
        if objective == "paper" and value not in (None, 0, 0.0):
            raise ConfigError(
                f"invalid {key} = {value!r} with objective 'paper': the paper's objective is "
                "non-contrastive; leave it unset or use --objective anticollapse"
            )
        weights[key] = default if value is None else value
    reg = AntiCollapse(temperature=cfg.temperature, variance_floor=cfg.variance_floor, **weights)
    reg.validate()
    return reg


def model_overrides(objective: str, feature_dim: int) -> dict[str, Any]:
    """ModelConfig fields the objective fixes: the paper's projection keeps the feature space."""
    check_objective(objective)
    if objective == "paper":
        return {"projection": "fixed", "state_dim": feature_dim}
    return {"projection": "learned"}


def freeze_for_grl(model, objective: str) -> None:
    """``paper``: GRL refines the predictor only (projection and curvature frozen)."""
    check_objective(objective)
    if objective == "paper":
        model.projection.requires_grad_(False)
        model.geometry.requires_grad_(False)
