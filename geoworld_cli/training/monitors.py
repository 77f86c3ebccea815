"""What the training loop measures besides the training loss: the validation loss and the
prediction terms' share of the gradient (``pred_grad_share``), both without touching the
training stream (no draw from the sampler's generator, model mode restored)."""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager

import torch
from torch import Tensor, nn

from geoworld_cli.training.distributed import DistContext
from geoworld_cli.training.loop_api import NonFiniteError, Objective
from geoworld_cli.training.settings import TrainerSettings

#: Items per process in the fixed batch on which ``pred_grad_share`` is measured (at most).
SHARE_BATCH = 32

Autocast = Callable[[], AbstractContextManager]


def validation_loss(
    model: nn.Module,
    objective: Objective,
    batch_size: int,
    dist: DistContext,
    autocast: Autocast,
    step: int,
) -> float | None:
    """Mean validation loss over all validation items of all ranks (each batch's loss weighted
    by its number of items), None without any; NonFiniteError naming ``step`` when the loss
    refuses a NaN/inf."""
    was_training = model.training
    model.eval()
    total = torch.zeros(2, dtype=torch.float64)  # (sum of loss × items, items)
    with torch.no_grad(), autocast():
        for batch, weight in objective.validation(
            batch_size, dist.rank, dist.world_size, dist.device
        ):
            try:
                loss, _ = objective.loss(model, batch)
            except FloatingPointError as e:
                raise NonFiniteError(
                    f"non-finite validation loss at step {step} ({e}); check the "
                    "extract's features for NaN/inf"
                ) from None
            total[0] += float(loss) * weight
            total[1] += weight
    model.train(was_training)
    total = dist.all_reduce_sum(total)
    if total[1] == 0:
        return None
    return float(total[0] / total[1])


def pred_grad_share(
    model: nn.Module,
    objective: Objective,
    settings: TrainerSettings,
    dist: DistContext,
    autocast: Autocast,
    params: list[nn.Parameter],
) -> float | None:
    """``pred_grad_share`` in [0, 1]: the share of the gradient norm from the prediction terms
    (:func:`prediction_grad_share`) on a fixed batch (drawn with its own generator seeded
    from ``settings.seed``, so the training stream and resume are untouched); None when the
    objective cannot split its loss (no ``terms`` method)."""

    terms_fn = getattr(objective, "terms", None)
    if terms_fn is None:
        return None
    gen = torch.Generator().manual_seed(settings.seed + 7919)
    n = min(settings.batch_size, SHARE_BATCH) * dist.world_size
    batch = objective.sample(gen, n, dist.rank, dist.world_size, dist.device)
    with autocast():
        terms = terms_fn(model, batch)
    return prediction_grad_share(terms, params)


def prediction_grad_share(terms, params: list[Tensor]) -> float:
    """‖∇ prediction‖ / (‖∇ prediction‖ + ‖∇ regulariser‖) over ``params``: the share of the
    gradient that the prediction terms (TF + rollout in SFT, discounted distances + triangle in
    GRL) carry, for ``terms`` a ``losses.LossTerms``. 1 without regulariser terms. The graph is
    kept (``retain_graph``)."""
    params = [p for p in params if p.requires_grad]

    def norm(loss: Tensor) -> float:
        if not loss.requires_grad:
            return 0.0
        grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
        sq = sum(float(g.double().pow(2).sum()) for g in grads if g is not None)
        return sq**0.5

    p, r = norm(terms.prediction), norm(terms.regulariser)
    return p / (p + r) if p + r > 0 else 1.0
