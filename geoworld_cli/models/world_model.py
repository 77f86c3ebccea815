"""The world model used by training and planning: projection + predictor + geometry.

Notation: B sequences, T (or t) steps, D = ``feature_dim``, S = ``state_dim``. States are
points of the geometry (inside the Poincaré ball, on the hyperboloid — S + 1 ambient
coordinates — or plain vectors for Euclidean; ``geometry/base.py``).

* ``encode(features)`` (online projection, trainable) gives the predictor's inputs;
  ``encode_target(features)`` (EMA copy, no grad) gives the regression targets, so the
  targets cannot follow the predictions into a collapsed solution (training/losses.py adds
  in-batch negatives on top).
* Transition: the predictor reads tangent coordinates logmap0(s_t) and returns a head vector
  w_t. The ``geodesic`` head treats w_t as a tangent vector at the origin, parallel-transports
  it to s_t (P_{0→s}(w) = (λ_0/λ_s)·w) and steps along the geodesic:
  ŝ_{t+1} = expmap(s_t, P_{0→s}(w_t)) = s_t ⊕ expmap0(w_t), a step of geodesic length
  2|w_t| wherever s_t is (w is clipped like the projection's tangents): the geometry's
  ``step(s_t, w_t)``, on the hyperboloid the same step through the isometry. Euclidean:
  ŝ_{t+1} = s_t + w_t. The ``expmap0`` head predicts ŝ_{t+1} = expmap0(clip(w_t)) directly.
* ``energy(states, goal)`` is the geometry's distance (geodesic on the ball, mean L1 for
  Euclidean, times sqrt(2π·S) when ``match_scale`` so both have one magnitude): what CEM
  minimises and what the losses regress.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from geoworld_cli.geometry.registry import geometry_for
from geoworld_cli.models.config import ModelConfig
from geoworld_cli.models.predictor import ACPredictor, KVCache, PrefixKV
from geoworld_cli.models.projection import HJEPAProjection


class WorldModel(nn.Module):
    """H-JEPA projection (online + EMA target) and action-conditioned predictor on one geometry.

    ``forward(fn, *args, **kwargs)`` returns ``fn(self, *args, **kwargs)``: wrap the model in
    ``DistributedDataParallel`` and call ``ddp(sft_loss, batch, lam)`` so the loss runs inside
    DDP's forward and gradients are all-reduced.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        config.validate(complete=True)
        self.config = config
        self.geometry = geometry_for(config)
        fixed = config.projection in ("fixed", "exp0", "scaled")
        raw = config.projection in ("exp0", "scaled")
        scale = config.tangent_scale if config.projection == "scaled" else 1.0
        self.projection = HJEPAProjection(
            config.feature_dim, config.state_dim, self.geometry, fixed, raw, scale
        )
        self.target_projection = HJEPAProjection(
            config.feature_dim, config.state_dim, self.geometry, fixed, raw, scale
        )
        self.target_projection.load_state_dict(self.projection.state_dict())
        self.target_projection.requires_grad_(False)
        self.predictor = ACPredictor(config)

    def forward(self, fn, *args, **kwargs):
        return fn(self, *args, **kwargs)

    # --------------------------------------------------------------- encoding
    def encode(self, features: Tensor) -> Tensor:
        """(..., D) -> (..., S) states from the online (trainable) projection."""
        return self.projection(features)

    def encode_target(self, features: Tensor, grad: bool = False) -> Tensor:
        """(..., D) -> (..., S) target states from the EMA projection, without gradient unless
        ``grad``: then the targets carry gradient to the curvature c (the EMA copy's own
        parameters stay frozen), as the paper's exp₀(E(x_{t+1})) do (Eqs. 5–10)."""
        if grad:
            return self.target_projection(features)
        with torch.no_grad():
            return self.target_projection(features)

    def encode_pair(self, features: Tensor, target_grad: bool = False) -> tuple[Tensor, Tensor]:
        """(..., D) -> (online, target) states, as (``encode``, ``encode_target(grad=
        target_grad)``). A fixed projection has no parameters, so its EMA copy is itself: the
        target is then the online result (detached unless ``target_grad``), computed once."""
        online, target, _ = self.encode_states(features, target_grad)
        return online, target

    def encode_states(
        self, features: Tensor, target_grad: bool = False
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """:meth:`encode_pair` plus the online states' ``logmap0`` where the projection knows
        it exactly (``HJEPAProjection.forward_with_tangent``; else None), for
        :meth:`step_all`'s ``tangents``."""
        online, tangent = self.projection.forward_with_tangent(features)
        if self._target_is_online():
            return online, (online if target_grad else online.detach()), tangent
        return online, self.encode_target(features, grad=target_grad), tangent

    def _target_is_online(self) -> bool:
        """Both projections fixed, with the same options and α: the EMA copy computes exactly
        what the online projection does (they share the geometry)."""
        p, t = self.projection, self.target_projection
        return (
            p.fixed
            and t.fixed
            and p.raw == t.raw
            and p.scale == t.scale
            and torch.equal(p.log_alpha, t.log_alpha)
        )

    # ------------------------------------------------------------- transition
    def next_state(self, states: Tensor, w: Tensor) -> Tensor:
        """Apply the head: current states (..., S) and head vectors (..., S) -> next states."""
        g = self.geometry
        w = g.clip_tangent(w)
        if self.config.head == "expmap0":
            return g.expmap0(w)
        return g.step(states, w)

    def step_all(
        self,
        states: Tensor,
        actions: Tensor,
        keep_prefix: bool = False,
        tangents: Tensor | None = None,
    ) -> Tensor | tuple[Tensor, PrefixKV]:
        """Teacher forcing: states (B, t, S) s_1..s_t, actions (B, t[, A]) -> (B, t, S), where
        row k is ŝ_{k+1} predicted from (s_1..s_k, a_1..a_k); with ``keep_prefix`` also the
        pass's keys and values, for :meth:`branch_steps`. ``tangents`` (B, t, S): the
        states' logmap0 when the caller has it exactly (:meth:`encode_states`); the predictor
        then reads it instead of recomputing it (with a fixed projection it carries no
        gradient, so the pass skips the state encoder's input gradient)."""
        if tangents is None:
            tangents = self.geometry.logmap0(states)
        out = self.predictor(tangents, actions, keep_prefix=keep_prefix)
        if keep_prefix:
            w, prefix = out
            return self.next_state(states, w), prefix
        return self.next_state(states, out)

    def branch_steps(self, states: Tensor, actions: Tensor, prefix: PrefixKV) -> Tensor:
        """Second steps off a teacher-forced pass over s_1..s_t (``prefix`` from
        ``step_all(..., keep_prefix=True)``): states (B, k, S) points, actions (B, k[, A]),
        k <= t -> (B, k, S), row j = P([s_1..s_{j+1}, states[:, j]], [a_1..a_{j+1},
        actions[:, j]]) (0-based j): what ``step_all`` on that sequence gives at its last
        row, at the cost of one step (``ACPredictor.branch``)."""
        w = self.predictor.branch(self.geometry.logmap0(states), actions, prefix)
        return self.next_state(states, w)

    def rollout(self, s1: Tensor, actions: Tensor) -> Tensor:
        """Autoregressive rollout with a KV cache. s1 (B, S), actions (B, T) long or (B, T, A)
        -> (B, T, S) = ŝ_2..ŝ_{T+1}, each fed back as the next state token. Any B (CEM uses
        episodes × samples); differentiable (GRL)."""
        cache = KVCache()
        state, out = s1, []
        for t in range(actions.shape[1]):
            w = self.predictor.step(self.geometry.logmap0(state), actions[:, t], cache)
            state = self.next_state(state, w)
            out.append(state)
        return torch.stack(out, dim=1) if out else s1.new_zeros(s1.shape[0], 0, s1.shape[-1])

    def rollout_reference(self, s1: Tensor, actions: Tensor) -> Tensor:
        """Same result as :meth:`rollout`, recomputing the whole prefix at every step (O(T²)
        predictor passes, the V-JEPA 2-AC way); kept for tests and the planning benchmark."""
        states = s1[:, None]
        for t in range(actions.shape[1]):
            nxt = self.step_all(states, actions[:, : t + 1])[:, -1]
            states = torch.cat([states, nxt[:, None]], dim=1)
        return states[:, 1:]

    def energy(self, states: Tensor, goal: Tensor) -> Tensor:
        """(..., S), (..., S) broadcasting -> (...): geodesic distance (ball) or mean L1."""
        return self.geometry.dist(states, goal)

    # -------------------------------------------------------------- training
    @torch.no_grad()
    def update_target(self) -> None:
        """EMA step: target <- decay·target + (1 - decay)·online (call after each step)."""
        decay = self.config.ema_decay
        for t, o in zip(
            self.target_projection.parameters(), self.projection.parameters(), strict=True
        ):
            t.lerp_(o.detach(), 1.0 - decay)

    @torch.no_grad()
    def clamp_(self) -> None:
        """Keep c in [c_min, c_max] and log α <= 0; call after every optimiser step."""
        self.geometry.clamp_()
        self.projection.clamp_()
        self.target_projection.clamp_()

    def param_groups(self, weight_decay: float) -> list[dict]:
        """AdamW groups: ``decay`` (weight matrices) and ``no_decay`` (biases, norms, every
        parameter with < 2 dims — log c, log α — and the embedding tables). Trainable only."""
        no_decay_names = {"predictor.pos_embed"}
        if self.config.discrete:
            no_decay_names.add("predictor.action_encoder.weight")
        decay, no_decay = [], []
        for name, p in self.named_parameters():
            if not p.requires_grad:
                continue
            (no_decay if p.ndim < 2 or name in no_decay_names else decay).append(p)
        return [
            {"params": decay, "weight_decay": weight_decay, "name": "decay"},
            {"params": no_decay, "weight_decay": 0.0, "name": "no_decay"},
        ]

    @property
    def curvature(self) -> float:
        """Current c (0 for Euclidean), for logging."""
        return float(self.geometry.c.detach())
