"""Training losses of GeoWorld: SFT (teacher forcing + 2-step rollout) and GRL.

Notation: B episodes, L steps per episode (padded), S = state_dim, D = feature_dim, and d the
geometry's distance (geodesic on the Poincaré ball, mean |x - y| for Euclidean; the same d is
the planning energy). For an episode with observations x_1..x_{L+1} and actions a_1..a_L:

* inputs  s_k = encode(x_k), k = 1..L (online projection, trainable),
* targets s̄_k = encode_target(x_k), k = 2..L+1 (EMA projection, stop-gradient).

SFT (V-JEPA 2-AC, docs/REFERENCES.md §3):

* L_TF = mean_k d(P(s_1..s_k, a_1..a_k), s̄_{k+1}) — one block-causal pass.
* L_rollout, two readings (``rollout_term``):
  "averaged" (V-JEPA 2-AC's auto_steps = 2; objectives ``stable``, ``anticollapse``):
  z = [ŝ_2, ŝ_3] with ŝ_2 the teacher-forced prediction (not detached) and
  ŝ_3 = P([s_1, ŝ_2], [a_1, a_2]); L_rollout = mean(d(ŝ_2, s̄_2), d(ŝ_3, s̄_3));
  "paper" (Eq. 8, objective ``paper``): the 2-step term from every t,
  Σ_t d(P([s_1..s_t, ŝ_{t+1}]), s̄_{t+2}) (:func:`paper_rollout_loss`).
* L_SFT = λ·L_TF + (1 - λ)·L_rollout (+ the anti-collapse terms below). With ``target_grad``
  the targets are computed with gradient (to c; objective ``paper``, Eqs. 5–10).

GRL, over the predictions ŝ_2..ŝ_{T+1} of the ground-truth actions: the full autoregressive
rollout from s_1 (``cost="rollout"``) or the one-step predictions from the encoded true states
(``cost="one-step"``, Eqs. 9–10, objective ``paper``):

* L_geo = Σ_{t=1..T} γ^{t-1} d(ŝ_{t+1}, s̄_{t+1}) (summed over steps, mean over episodes),
* L_Δ over consecutive triples (p_k, p_{k+1}, p_{k+2}) of the path p = [s_1, ŝ_2, .., ŝ_{T+1}].
  The paper writes L_Δ = [d(p_k, p_{k+2}) - d(p_k, p_{k+1}) - d(p_{k+1}, p_{k+2})]_+
  (:func:`triangle_hinge`). For *any* metric that is identically 0 by the triangle inequality,
  so it has no gradient and changes nothing (tests/test_losses.py shows it). The default is the
  **geodesic slack** d(p_k, p_{k+1}) + d(p_{k+1}, p_{k+2}) - d(p_k, p_{k+2}) >= 0
  (:func:`triangle_slack`), which is 0 exactly when p_{k+1} lies on a geodesic between its
  neighbours: it pulls the predicted path towards a geodesic. ``triangle="hinge"`` keeps the
  hinge over the same triples, ``triangle="literal"`` Eq. 15 as printed (the hinge over the
  T-2 triples of the predictions alone); both are 0 for a metric.
* L_GRL = L_geo + β·L_Δ (+ anti-collapse terms).

Collapse: the anti-collapse terms (``anticollapse.py``: EMA targets, predictive and instance
InfoNCE, a variance floor, the logged target spread) join the regulariser part.

Registered terms (:data:`LOSS_TERMS`). A further term is a function of :class:`TermInputs`
returning a scalar, one :class:`LossTerm` line in :data:`LOSS_TERMS` and its weight field
``<name>_weight = term_weight(...)`` in the stage config (``training/config.py``): the weight
is the option ``--<name>-weight`` and the recipe key, 0 (the default) is off under every
objective preset and leaves the stage hash as it was, and the term's value is logged under
``<name>`` (``metrics.jsonl``). ``weight · term`` joins the regulariser part of
:class:`LossTerms`. tests/test_extension_loss.py adds one that way.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from geoworld_cli.errors import ConfigError
from geoworld_cli.training.anticollapse import AntiCollapse, anti_collapse_terms


@dataclass
class Batch:
    """A batch of padded episodes.

    Attributes:
        features: (B, L+1, D) float32 observation features x_1..x_{L+1}.
        actions: (B, L) long step labels a_1..a_L, or (B, L, A) float continuous actions.
        mask: (B, L) bool, **True where step k is a real step**, False for padding (padding is
            only at the end of an episode; then x_{k+1} is padding too). ``None`` = all real.
    """

    features: Tensor
    actions: Tensor
    mask: Tensor | None = None

    def __post_init__(self) -> None:
        if self.features.ndim != 3 or self.features.shape[1] < 2:
            raise ValueError(f"features must be (B, L+1, D) with L >= 1, got {self.features.shape}")
        b, n = self.features.shape[:2]
        if tuple(self.actions.shape[:2]) != (b, n - 1):
            raise ValueError(
                f"actions must be ({b}, {n - 1}[, A]) for features {tuple(self.features.shape)}, "
                f"got {tuple(self.actions.shape)}"
            )
        if self.mask is not None and tuple(self.mask.shape) != (b, n - 1):
            raise ValueError(f"mask must be ({b}, {n - 1}), got {tuple(self.mask.shape)}")

    def to(self, device) -> Batch:
        mask = None if self.mask is None else self.mask.to(device)
        return Batch(self.features.to(device), self.actions.to(device), mask)


@dataclass
class LossTerms:
    """A loss split into the part that regresses predictions and the regulariser part.

    Attributes:
        prediction: () the prediction terms (SFT: λ·L_TF + (1-λ)·L_rollout; GRL: L_geo + β·L_Δ).
        regulariser: () the weighted anti-collapse terms (0 when all their weights are 0).
        logs: floats for metrics.jsonl (the terms, monitors, ``prediction``, ``regulariser``,
            ``loss``).
    """

    prediction: Tensor
    regulariser: Tensor
    logs: dict[str, float]

    @property
    def total(self) -> Tensor:
        return self.prediction + self.regulariser


# ------------------------------------------------------------------ registered terms
@dataclass(frozen=True)
class TermInputs:
    """What a registered loss term is computed from: one batch of one stage.

    Attributes:
        model: the world model (its ``geometry`` gives d, ``logmap0``, ...).
        preds: (B, T, S) the predictions ŝ_2..ŝ_{T+1} the stage's prediction terms score
            (SFT: teacher-forced; GRL: its ``cost``'s), with gradient.
        targets: (B, T, S) their targets s̄_2..s̄_{T+1}.
        mask: (B, T) bool, True for real steps, or None (all real).
        online: (B, T+1, S) online encodings of every observation, or None (GRL given no
            features).
        target_all: (B, T+1, S) EMA encodings of every observation, or None as ``online``.
        stage: "sft" or "grl".
    """

    model: Any
    preds: Tensor
    targets: Tensor
    mask: Tensor | None
    online: Tensor | None
    target_all: Tensor | None
    stage: str


@dataclass(frozen=True)
class LossTerm:
    """A loss term added, weighted, to the stages in ``stages``.

    ``name`` is its key in the logs (``metrics.jsonl``) and names its weight: the field
    ``<name>_weight`` of each of those stages' configs (declared with
    ``training/config.py:term_weight``); ``fn(TermInputs) -> ()`` is the unweighted term.
    A weight of 0 skips the term (neither computed nor logged).
    """

    name: str
    fn: Callable[[TermInputs], Tensor]
    stages: tuple[str, ...] = ("sft", "grl")

    @property
    def weight_key(self) -> str:
        return f"{self.name}_weight"


#: The registered loss terms (one line each; their weights default to 0 = off).
LOSS_TERMS: tuple[LossTerm, ...] = (
    # LossTerm("name", function_of_term_inputs, stages=("sft", "grl")),
)


def term_weights(cfg: Any, stage: str) -> dict[str, float]:
    """The non-zero weights of the registered terms of ``stage`` in stage config ``cfg``:
    name -> weight (the field ``<name>_weight``; TypeError when the config lacks it)."""
    weights = {}
    for term in LOSS_TERMS:
        if stage not in term.stages:
            continue
        if not hasattr(cfg, term.weight_key):
            raise TypeError(
                f"loss term {term.name!r} is registered for stage {stage!r} but "
                f"{type(cfg).__name__} has no field {term.weight_key!r} (training/config.py)"
            )
        weight = float(getattr(cfg, term.weight_key))
        if weight != 0:
            weights[term.name] = weight
    return weights


def registered_terms(
    inputs: TermInputs, weights: dict[str, float] | None
) -> tuple[Tensor | None, dict[str, float]]:
    """Σ weight · term over the registered terms named in ``weights`` -> (sum () or None when
    none is on, logs {name: term value})."""
    total: Tensor | None = None
    logs: dict[str, float] = {}
    for term in LOSS_TERMS:
        weight = (weights or {}).get(term.name, 0.0)
        if weight == 0 or inputs.stage not in term.stages:
            continue
        value = term.fn(inputs)
        total = weight * value if total is None else total + weight * value
        logs[term.name] = float(value.detach())
    return total, logs


# --------------------------------------------------------------------------- helpers
def masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of ``values`` (B, L) over entries where ``mask`` (B, L) is True (all if None)."""
    if mask is None:
        return values.mean()
    m = mask.to(values.dtype)
    return (values * m).sum() / m.sum().clamp_min(1.0)


def encode_batch(model, batch: Batch) -> tuple[Tensor, Tensor]:
    """-> (online (B, L+1, S) encodings of x_1..x_{L+1}, EMA targets (B, L+1, S) of the same).

    The predictor's inputs are ``online[:, :-1]`` and its targets ``targets[:, 1:]``."""
    return model.encode_pair(batch.features)


# ------------------------------------------------------------------------------- SFT
def teacher_forcing_loss(model, states, actions, targets, mask=None) -> Tensor:
    """L_TF. states (B, L, S) s_1..s_L, actions (B, L[, A]), targets (B, L, S) s̄_2..s̄_{L+1},
    mask (B, L) True for real steps -> ()."""
    preds = model.step_all(states, actions)
    return masked_mean(model.geometry.dist(preds, targets), mask)


def rollout_loss(
    model, states, actions, targets, mask=None, steps: int = 2, first=None, prefix=None
) -> Tensor:
    """L_rollout of V-JEPA 2-AC (``auto_steps`` = ``steps``), from s_1 of each episode.

    z = [ŝ_2, ..., ŝ_{steps+1}], where ŝ_2 is the teacher-forced prediction (pass it as
    ``first`` (B, S) when already computed; it is not detached) and each later prediction
    comes from running the predictor on [s_1, ŝ_2, ...] — predictions fed back as state tokens.
    ``prefix``: the keys and values of the teacher-forced pass over ``states`` and ``actions``
    (``step_all(..., keep_prefix=True)``, the pass ``first`` came from); then ŝ_3 is one
    branch step off it (``WorldModel.branch_steps``) instead of a pass over [s_1, ŝ_2], equal
    to float rounding. Returns mean_k d(z_k, s̄_{k+1}) over real steps; shapes as
    :func:`teacher_forcing_loss`.
    """
    n = min(steps, states.shape[1])
    if first is None:
        first = model.step_all(states[:, :1], actions[:, :1])[:, 0]
    seq = [states[:, 0], first]
    for k in range(1, n):
        if k == 1 and prefix is not None:
            seq.append(model.branch_steps(first[:, None], actions[:, 1:2], prefix)[:, 0])
            continue
        seq.append(model.step_all(torch.stack(seq, dim=1), actions[:, : k + 1])[:, -1])
    z = torch.stack(seq[1:], dim=1)  # (B, n, S)
    m = None if mask is None else mask[:, :n]
    return masked_mean(model.geometry.dist(z, targets[:, :n]), m)


def paper_rollout_loss(model, states, actions, targets, preds, mask=None, prefix=None) -> Tensor:
    """The paper's rollout term (Eq. 8): the 2-step prediction from every t, summed over t.

    For t = 1..L-1: ŝ_{t+2} = P([s_1..s_t, ŝ_{t+1}], a_1..a_{t+1}) with ŝ_{t+1} the
    teacher-forced prediction ``preds[:, t-1]`` (not detached); the term is
    Σ_t d(ŝ_{t+2}, s̄_{t+2}) over real steps, averaged over episodes. One batched predictor
    pass: sequence t holds ŝ_{t+1} in place of s_{t+1}, and the block-causal mask keeps the
    output at slot t+1 from seeing the later (true) states. Shapes as
    :func:`teacher_forcing_loss`, preds (B, L, S) ŝ_2..ŝ_{L+1}; 0 when L < 2.
    ``prefix``: the keys and values of the teacher-forced pass that gave ``preds``
    (``step_all(..., keep_prefix=True)``); then each sequence's last step is one branch step
    off it (``WorldModel.branch_steps``: L - 1 steps instead of L - 1 passes of L steps),
    equal to float rounding.
    """
    b, n, s = states.shape
    if n < 2:
        return states.new_zeros(())
    k = n - 1
    if prefix is not None:
        z = model.branch_steps(preds[:, :k], actions[:, 1:], prefix)  # (B, L-1, S): ŝ_3..
    else:
        seqs = states[None].repeat(k, 1, 1, 1)  # (k, B, L, S): sequence t-1 for t = 1..L-1
        idx = torch.arange(k, device=states.device)
        seqs[idx, :, idx + 1] = preds[:, :k].transpose(0, 1)
        acts = actions[None].expand(k, *actions.shape).reshape(k * b, *actions.shape[1:])
        out = model.step_all(seqs.reshape(k * b, n, s), acts).view(k, b, n, s)
        z = out[idx, :, idx + 1].transpose(0, 1)  # (B, L-1, S): ŝ_3..ŝ_{L+1}
    d = model.geometry.dist(z, targets[:, 1:])
    m = torch.ones_like(d, dtype=torch.bool) if mask is None else mask[:, 1:]
    return (d * m.to(d.dtype)).sum(1).mean()


def sft_terms(
    model,
    batch: Batch,
    lam: float,
    reg: AntiCollapse | None = None,
    rollout_term: Literal["averaged", "paper"] = "averaged",
    target_grad: bool = False,
    terms: dict[str, float] | None = None,
) -> LossTerms:
    """L_SFT split into prediction = λ·L_TF + (1-λ)·L_rollout and the anti-collapse part.

    ``rollout_term``: "averaged" (:func:`rollout_loss`, the 1- and 2-step terms from each
    window's first state, averaged) or "paper" (:func:`paper_rollout_loss`, Eq. 8).
    ``target_grad``: the targets carry gradient to c (``WorldModel.encode_target``).
    ``terms``: weights of registered terms (:func:`term_weights`; name -> weight).
    Logs (floats): loss, prediction, regulariser, tf, rollout, predictive_nce,
    predictive_acc, instance_nce, instance_acc, variance, spread (:func:`target_spread` of the
    targets), c, alpha, and each registered term that is on.
    """
    if rollout_term not in ("averaged", "paper"):
        raise ConfigError(
            f"invalid rollout_term = {rollout_term!r}: expected 'paper' or 'averaged'"
        )
    reg = reg or AntiCollapse()
    online, target_all, tangents = model.encode_states(batch.features, target_grad)
    states, targets = online[:, :-1], target_all[:, 1:]
    tangents = None if tangents is None else tangents[:, :-1]
    preds, prefix = model.step_all(states, batch.actions, keep_prefix=True, tangents=tangents)
    l_tf = masked_mean(model.geometry.dist(preds, targets), batch.mask)
    acts, mask = batch.actions, batch.mask
    if rollout_term == "paper":
        l_ro = paper_rollout_loss(model, states, acts, targets, preds, mask, prefix=prefix)
    else:
        l_ro = rollout_loss(model, states, acts, targets, mask, first=preds[:, 0], prefix=prefix)
    pred = lam * l_tf + (1 - lam) * l_ro
    extra, logs = anti_collapse_terms(model, preds, targets, batch.mask, online, target_all, reg)
    logs.update(tf=float(l_tf.detach()), rollout=float(l_ro.detach()))
    inputs = TermInputs(model, preds, targets, batch.mask, online, target_all, "sft")
    extra = _add_registered(extra, logs, inputs, terms)
    return _finish(pred, extra, logs)


def sft_loss(
    model, batch: Batch, lam: float, reg: AntiCollapse | None = None, **options
) -> tuple[Tensor, dict[str, float]]:
    """L_SFT = λ·L_TF + (1-λ)·L_rollout + anti-collapse terms -> (loss (), logs)
    (:func:`sft_terms`, summed; ``options`` its rollout_term, target_grad)."""
    terms = sft_terms(model, batch, lam, reg, **options)
    return terms.total, terms.logs


# ------------------------------------------------------------------------------- GRL
def triangle_distances(geometry, path: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """path (B, n, S) -> (d(p_k, p_{k+1}), d(p_{k+1}, p_{k+2}), d(p_k, p_{k+2})), each (B, n-2)."""
    a, b, c = path[:, :-2], path[:, 1:-1], path[:, 2:]
    return geometry.dist(a, b), geometry.dist(b, c), geometry.dist(a, c)


def triangle_slack(d: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """Geodesic slack d_ab + d_bc - d_ac: >= 0 for a metric, 0 iff b is on an a–c geodesic."""
    d_ab, d_bc, d_ac = d
    return d_ab + d_bc - d_ac


def triangle_hinge(d: tuple[Tensor, Tensor, Tensor]) -> Tensor:
    """The paper's literal [d_ac - d_ab - d_bc]_+: identically 0 for any metric."""
    d_ab, d_bc, d_ac = d
    return F.relu(d_ac - d_ab - d_bc)


#: L_Δ variants: the geodesic slack over [s_1, ŝ_2..ŝ_{T+1}] (T-1 triples, the default),
#: the literal hinge over the same triples, and Eq. 15 as printed: the hinge over the T-2
#: triples of the predictions ŝ_2..ŝ_{T+1} alone.
TRIANGLES = ("slack", "hinge", "literal")


def grl_loss(model, *args, **kwargs) -> tuple[Tensor, dict[str, float]]:
    """L_GRL = Σ_t γ^{t-1} d(ŝ_{t+1}, s̄_{t+1}) + β·L_Δ + anti-collapse -> (loss (), logs):
    :func:`grl_terms` (same arguments), summed."""
    terms = grl_terms(model, *args, **kwargs)
    return terms.total, terms.logs


def grl_terms(
    model,
    s1: Tensor,
    actions: Tensor,
    targets: Tensor,
    gamma: float,
    beta: float,
    triangle: Literal["slack", "hinge", "literal"] = "slack",
    mask: Tensor | None = None,
    reg: AntiCollapse | None = None,
    features: Tensor | None = None,
    negatives: int = 0,
    negative_weight: float = 0.0,
    cost: Literal["rollout", "one-step"] = "rollout",
    terms: dict[str, float] | None = None,
) -> LossTerms:
    """L_GRL split into prediction = Σ_t γ^{t-1} d(ŝ_{t+1}, s̄_{t+1}) + β·L_Δ and the
    regulariser part: the anti-collapse terms, plus ``negative_weight`` · L_seq over
    ``negatives`` corrupted sequences per episode when both are > 0
    (``training/sequence_contrast.py``).

    s1 (B, S) online start states, actions (B, T[, A]) ground-truth actions, targets (B, T, S)
    EMA targets s̄_2..s̄_{T+1}, mask (B, T) True for real steps. The discounted sum runs over
    real steps and is averaged over episodes; L_Δ (``triangle``) is the mean over the triples
    of [s_1, ŝ_2, .., ŝ_{T+1}] whose last point is real. The instance term needs the episode's
    ``features`` (B, T+1, D) and is skipped without them (:func:`grl_batch_loss` passes them).

    ``cost``: "rollout" — ŝ_2..ŝ_{T+1} is the autoregressive rollout of the true actions from
    s_1; "one-step" — the paper's Eqs. 9–10: ŝ_{t+1} = P(s_1..s_t, a_1..a_t), one-step
    predictions from the encoded true states s_t = encode(x_t) (one teacher-forced pass; needs
    ``features``). ``triangle``: one of :data:`TRIANGLES`. ``terms``: weights of registered
    terms (:func:`term_weights`), added to the regulariser part.
    Logs: loss, geo, triangle, triangle_slack, triangle_hinge, those of :func:`sft_loss`'s
    anti-collapse part and each registered term that is on.
    """
    if triangle not in TRIANGLES:
        raise ConfigError(
            f"invalid triangle = {triangle!r}: expected one of {', '.join(TRIANGLES)}"
        )
    if cost not in ("rollout", "one-step"):
        raise ConfigError(f"invalid grl_cost = {cost!r}: expected 'one-step' or 'rollout'")
    reg = reg or AntiCollapse()
    if cost == "one-step":
        if features is None:
            raise ValueError("the one-step GRL cost needs the episodes' features")
        preds = model.step_all(model.encode(features[:, :-1]), actions)  # (B, T, S)
    else:
        preds = model.rollout(s1, actions)  # (B, T, S)
    d = model.geometry.dist(preds, targets)  # (B, T)
    disc = gamma ** torch.arange(d.shape[1], device=d.device, dtype=d.dtype)
    m = torch.ones_like(d, dtype=torch.bool) if mask is None else mask
    l_geo = (d * disc * m.to(d.dtype)).sum(1).mean()
    if d.shape[1] >= 2:
        dd = triangle_distances(model.geometry, torch.cat([s1[:, None], preds], dim=1))
        slack = masked_mean(triangle_slack(dd), m[:, 1:])
        hinge = masked_mean(triangle_hinge(dd), m[:, 1:])
    else:
        slack = hinge = d.new_zeros(())
    if triangle == "literal":
        l_tri = d.new_zeros(())
        if d.shape[1] >= 3:
            lit = triangle_hinge(triangle_distances(model.geometry, preds))
            l_tri = masked_mean(lit, m[:, 2:])
    else:
        l_tri = slack if triangle == "slack" else hinge
    pred = l_geo + beta * l_tri
    online = target_all = None
    if features is not None:
        online, target_all = model.encode_pair(features)
    extra, logs = anti_collapse_terms(model, preds, targets, mask, online, target_all, reg)
    if negatives > 0 and negative_weight > 0:
        from geoworld_cli.training.sequence_contrast import contrast_to_last_target

        l_seq, seq_acc = contrast_to_last_target(model, s1, actions, targets, mask, negatives, reg)
        extra = extra + negative_weight * l_seq
        logs.update(sequence_nce=float(l_seq.detach()), sequence_acc=float(seq_acc))
    logs.update(
        geo=float(l_geo.detach()),
        triangle=float(l_tri.detach()),
        triangle_slack=float(slack.detach()),
        triangle_hinge=float(hinge.detach()),
    )
    inputs = TermInputs(model, preds, targets, mask, online, target_all, "grl")
    extra = _add_registered(extra, logs, inputs, terms)
    return _finish(pred, extra, logs)


def grl_batch_loss(
    model,
    batch: Batch,
    gamma: float,
    beta: float,
    triangle: Literal["slack", "hinge"] = "slack",
    reg: AntiCollapse | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """:func:`grl_loss` on a :class:`Batch`: s_1 = encode(x_1), targets = EMA(x_2..x_{T+1})."""
    s1 = model.encode(batch.features[:, 0])
    targets = model.encode_target(batch.features[:, 1:])
    return grl_loss(
        model, s1, batch.actions, targets, gamma, beta, triangle, batch.mask, reg, batch.features
    )


def _add_registered(extra: Tensor, logs: dict[str, float], inputs: TermInputs, weights):
    """``extra`` plus the registered terms that are on (unchanged when none is), their values
    logged into ``logs``; a term's name may not be a log key of the stage's own."""
    added, term_logs = registered_terms(inputs, weights)
    clash = sorted(set(term_logs) & (set(logs) | {"prediction", "regulariser", "loss"}))
    if clash:
        raise ValueError(f"loss term name {clash[0]!r} is already a log key of the stage")
    logs.update(term_logs)
    return extra if added is None else extra + added


def _finish(prediction: Tensor, regulariser: Tensor, logs: dict[str, float]) -> LossTerms:
    """Check finiteness and package the two parts (FloatingPointError on NaN/inf)."""
    total = prediction + regulariser
    if not torch.isfinite(total.detach()):
        raise FloatingPointError(f"non-finite loss {float(total.detach())}: {logs}")
    logs.update(
        prediction=float(prediction.detach()),
        regulariser=float(regulariser.detach()),
        loss=float(total.detach()),
    )
    return LossTerms(prediction, regulariser, logs)
