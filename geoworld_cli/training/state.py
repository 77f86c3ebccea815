"""``trainer_state.safetensors``: the self-contained snapshot a training stage resumes from.

It holds the model state (``model.<name>``), the optimiser tensors (``optim.<param>.<key>``)
and the RNG states as tensors (``rng.sampler``: the batch sampler's generator state;
``rng.torch.<rank>`` / ``rng.cuda.<rank>``: every rank's torch and CUDA states, uint8), and as
JSON metadata the step, the resume key and the rest (optimiser hyper-parameters and counters,
stage, world size, retries, the loop's unlogged metrics window) — never pickle. Written
atomically; the trainer writes it *after* ``model.safetensors``, and it holds the weights
itself, so a kill between the two writes still resumes from one consistent step.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from geoworld_cli.errors import RunError
from geoworld_cli.run.atomic import atomic_write_bytes
from geoworld_cli.training.distributed import DistContext

#: ``format`` in the metadata; a file without it is refused (rerun with --force).
STATE_FORMAT = "geoworld-trainer-state/1"


def _flatten_optimizer(state: dict[str, Any]) -> tuple[dict[str, Tensor], dict[str, Any]]:
    """Optimiser state dict -> (tensors named ``optim.<param>.<key>``, JSON-able rest)."""
    tensors: dict[str, Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, entries in state["state"].items():
        for name, value in entries.items():
            if isinstance(value, Tensor):
                tensors[f"optim.{pid}.{name}"] = value
            else:
                scalars.setdefault(str(pid), {})[name] = value
    groups = [
        {k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()}
        for g in state["param_groups"]
    ]
    return tensors, {"param_groups": groups, "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`_flatten_optimizer`: an optimiser state dict to load."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        if name.startswith("optim."):
            _, pid, key = name.split(".", 2)
            state.setdefault(int(pid), {})[key] = value
    for pid, entries in meta["scalars"].items():
        state.setdefault(int(pid), {}).update(entries)
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


@dataclass
class TrainerState:
    """A loaded ``trainer_state.safetensors``.

    ``step``: optimiser steps completed; ``resume_key``: the hash it was written under
    (``training/stage.py``); ``meta``: the JSON metadata (``optimizer``, ``world_size``,
    ``retries``, ``log_window``, ...); ``tensors``: every tensor by its flat name.
    """

    step: int
    resume_key: str
    meta: dict[str, Any]
    tensors: dict[str, Tensor]

    def model_state(self) -> dict[str, Tensor]:
        """The model's state dict (the ``model.`` tensors, prefix removed)."""
        n = len("model.")
        return {k[n:]: v for k, v in self.tensors.items() if k.startswith("model.")}

    def optimizer_state(self) -> dict[str, Any]:
        """The optimiser's state dict, ready for ``optimizer.load_state_dict``."""
        return _unflatten_optimizer(self.tensors, self.meta["optimizer"])


def save_trainer_state(
    path: Path,
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    step: int,
    resume_key: str,
    rng: dict[str, Tensor],
    meta: dict[str, Any],
) -> None:
    """Write the full training snapshot atomically (safetensors; JSON metadata, no pickle)."""
    from geoworld_cli.models.checkpoint import safetensors_bytes

    tensors: dict[str, Tensor] = {}
    for name, value in model.state_dict().items():
        tensors[f"model.{name}"] = value
    opt_tensors, opt_meta = _flatten_optimizer(optimizer.state_dict())
    tensors.update(opt_tensors)
    tensors.update(rng)
    # safetensors refuses shared storage: give every tensor its own contiguous CPU copy.
    tensors = {k: v.detach().to("cpu", copy=True).contiguous() for k, v in tensors.items()}
    metadata = {
        "format": STATE_FORMAT,
        "step": str(step),
        "resume_key": resume_key,
        "meta": json.dumps({**meta, "optimizer": opt_meta}, sort_keys=True),
    }
    atomic_write_bytes(path, safetensors_bytes(tensors, metadata))  # same state, same bytes


def load_trainer_state(path: Path) -> TrainerState:
    """Read a trainer state; a file that is not one is a RunError naming it."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
        tensors = load_file(str(path))
    except Exception as e:  # safetensors raises its own error types for damaged files
        raise RunError(f"{path}: not a readable trainer state ({e}); rerun with --force") from e
    if metadata.get("format") != STATE_FORMAT:
        raise RunError(
            f"{path}: format {metadata.get('format')!r}, expected {STATE_FORMAT!r}; "
            "rerun with --force"
        )
    meta = json.loads(metadata["meta"])
    return TrainerState(int(metadata["step"]), metadata["resume_key"], meta, tensors)


def check_state_matches(model: nn.Module, state: dict[str, Tensor], source: Path) -> None:
    """Missing/unexpected keys or shape mismatches -> RunError listing the first few."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    shapes = [
        f"{k} {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
        for k in sorted(set(own) & set(state))
        if tuple(own[k].shape) != tuple(state[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing {', '.join(missing[:3])}")
    if extra:
        problems.append(f"unexpected {', '.join(extra[:3])}")
    if shapes:
        problems.append(f"shape mismatch {'; '.join(shapes[:3])}")
    if problems:
        raise RunError(
            f"{source}: checkpoint does not fit this model ({'; '.join(problems)}); "
            "it was written for another model config — rerun with --force"
        )


def nonfinite_tensors(model: nn.Module) -> list[str]:
    """Names of state-dict entries holding NaN or inf (empty when all are finite)."""
    return [
        name
        for name, t in model.state_dict().items()
        if t.is_floating_point() and not bool(torch.isfinite(t).all())
    ]


def rng_tensors(dist_ctx: DistContext, generator: torch.Generator) -> dict[str, Tensor]:
    """Every rank's torch (and CUDA) RNG state plus the shared sampler state, as tensors."""
    out = {"rng.sampler": generator.get_state()}
    for r, s in enumerate(dist_ctx.gather(torch.get_rng_state())):
        out[f"rng.torch.{r}"] = s
    if dist_ctx.device.type == "cuda":
        for r, s in enumerate(dist_ctx.gather(torch.cuda.get_rng_state(dist_ctx.device))):
            out[f"rng.cuda.{r}"] = s
    return out
