"""The training loop shared by ``sft`` and ``grl``: optimiser, schedule, checkpoints, resume, DDP.

One :class:`Trainer` runs an :class:`Objective` (what a batch is, how its loss is computed) on a
:class:`~geoworld_cli.models.world_model.WorldModel`:

* AdamW (``fused=True`` when the device supports it: on CPU the default foreach AdamW was
  several times slower for small models) over ``model.param_groups(weight_decay)`` (no decay on
  biases, norms, ``log_c``, ``log α``), the learning rate set from a :class:`WSDSchedule` before
  every step, gradient-norm clipping, then ``model.clamp_()`` and ``model.update_target()``.
* Non-finite loss or gradients stop the run with :class:`NonFiniteError` naming the step (after
  ``nonfinite_retries`` restarts from the last checkpoint, each drawing different batches);
  weights are checked before every write, so no checkpoint ever holds a NaN.
* ``metrics.jsonl``: one JSON object per line, appended with flush + fsync — train records every
  ``log_every`` steps (``split: "train"``: step, epoch, lr, losses, c, grad norm, target spread,
  samples/s) and one validation record per epoch and at the end (``split: "val"``).
* Checkpoints every ``checkpoint_every`` steps and at the end: ``model.safetensors`` (through
  ``save_world_model``, config in its metadata) and ``trainer_state.safetensors``, a
  self-contained snapshot (model state, optimiser tensors, RNG states as tensors; step, resume
  key, optimiser hyper-parameters and counters as JSON metadata — never pickle), both written
  atomically. The trainer state is written *after* the model, and holds the model weights
  itself, so a kill between the two writes still resumes from one consistent step.
* Resume: when ``trainer_state.safetensors`` exists and its resume key (config + input
  fingerprints) matches, training continues from its step; ``metrics.jsonl`` is truncated to
  that step. Sampling is a pure function of the checkpointed generator state, so on CPU with a
  fixed seed a resumed run ends with exactly the weights of an uninterrupted one.
* Data parallel: with ``WORLD_SIZE > 1`` (``torchrun``) the model is wrapped in
  ``DistributedDataParallel`` (gloo on CPU, nccl on CUDA). Every rank draws the same *global*
  batch indices and takes its slice, so the run sees the same global batches as one process;
  only rank 0 writes files.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as _dt
import json
import math
import os
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from geoworld_cli.device import resolve_device
from geoworld_cli.errors import ConfigError, GeoWorldError, RunError
from geoworld_cli.run.artifacts import MODEL_FILE
from geoworld_cli.run.atomic import atomic_path, atomic_write_text
from geoworld_cli.run.rundir import RunDir
from geoworld_cli.run.stage import StageContext, StageOutcome, execute_stage
from geoworld_cli.training.schedule import WSDSchedule
from geoworld_cli.training.settings import TrainerSettings

STATE_FILE = "trainer_state.safetensors"
METRICS_FILE = "metrics.jsonl"
SUMMARY_FILE = "summary.json"
STATE_FORMAT = "geoworld-trainer-state/1"
#: Test hook: SIGKILL this process right after it completes (and checkpoints) this step.
KILL_ENV = "GEOWORLD_TRAIN_KILL_AT_STEP"


class NonFiniteError(GeoWorldError):
    """The loss, the gradients or the weights became NaN/inf (names the step; exit 1)."""

    exit_code = 1


# ------------------------------------------------------------------------------ settings
# --------------------------------------------------------------------------- objective
class Objective(Protocol):
    """What the loop trains: a sampler over training items plus the loss of a batch."""

    #: Number of training items (windows or episodes); an epoch is ceil(items / batch) steps.
    num_train_items: int

    def sample(
        self, generator: torch.Generator, global_batch: int, rank: int, world: int, device
    ) -> Any:
        """Draw a global batch from ``generator`` and return this rank's slice, on ``device``."""

    def loss(self, model: nn.Module, batch: Any) -> tuple[Tensor, dict[str, float]]:
        """Scalar loss and float logs. ``model`` is the WorldModel or its DDP wrapper."""

    def validation(
        self, batch_size: int, rank: int, world: int, device
    ) -> Iterator[tuple[Any, int]]:
        """This rank's share of the validation set as (batch, number of items) pairs."""


# ------------------------------------------------------------------------- distributed
@dataclass
class DistContext:
    """Process-group facts for this process (world_size 1: a plain single process)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    backend: str | None = None
    owns_group: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def all_reduce_sum(self, t: Tensor) -> Tensor:
        """Sum ``t`` over ranks (in place on a copy on the communication device)."""
        if not self.enabled:
            return t
        import torch.distributed as dist

        buf = t.detach().to(self.device, torch.float64 if t.is_floating_point() else t.dtype)
        dist.all_reduce(buf)
        return buf.to(t.device)

    def broadcast_int(self, value: int | None) -> int:
        """Rank 0's ``value`` on every rank."""
        if not self.enabled:
            assert value is not None
            return value
        import torch.distributed as dist

        buf = torch.tensor([value if value is not None else 0], dtype=torch.int64)
        buf = buf.to(self.device)
        dist.broadcast(buf, src=0)
        return int(buf.item())

    def gather(self, t: Tensor) -> list[Tensor]:
        """Every rank's ``t`` (same shape and dtype on all ranks), on the CPU."""
        if not self.enabled:
            return [t.detach().cpu()]
        import torch.distributed as dist

        buf = t.detach().to(self.device)
        out = [torch.empty_like(buf) for _ in range(self.world_size)]
        dist.all_gather(out, buf)
        return [o.cpu() for o in out]

    def barrier(self) -> None:
        if self.enabled:
            import torch.distributed as dist

            if self.device.type == "cuda":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()

    def close(self) -> None:
        if self.owns_group:
            import torch.distributed as dist

            dist.destroy_process_group()
            self.owns_group = False


def init_distributed(device: str) -> DistContext:
    """Join the torchrun process group when ``WORLD_SIZE > 1`` (gloo on CPU, nccl on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext(device=resolve_device(device))
    import torch.distributed as dist

    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", str(rank)))
    dev = resolve_device(device, local)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    owns = False
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=_dt.timedelta(minutes=30))
        owns = True
    return DistContext(world, dist.get_rank(), local, dev, backend, owns)


def run_stage_on_ranks(
    dist_ctx: DistContext,
    run: RunDir,
    key: str,
    cfg: Any,
    inputs: dict[str, Path],
    body: Callable[[StageContext], dict[str, Any]],
    force: bool = False,
) -> StageOutcome:
    """:func:`execute_stage` on rank 0 (lock, skip check, manifest); other ranks run ``body``
    alongside it when rank 0 does, and write nothing.

    Rank 0 broadcasts 1 when its body starts, 0 when the stage was up to date, 2 when it
    failed before training began (the other ranks then raise too).
    """
    if not dist_ctx.enabled:
        return execute_stage(run, key, cfg, inputs, body, force=force)
    if dist_ctx.is_main:
        started = False

        def announced(ctx: StageContext) -> dict[str, Any]:
            nonlocal started
            started = True
            dist_ctx.broadcast_int(1)
            return body(ctx)

        try:
            outcome = execute_stage(run, key, cfg, inputs, announced, force=force)
        except BaseException:
            if not started:
                dist_ctx.broadcast_int(2)
            raise
        if not started:
            dist_ctx.broadcast_int(0)
        return outcome
    signal = dist_ctx.broadcast_int(None)
    if signal == 2:
        raise RunError(f"rank 0 failed to start stage '{key}'; see its error above")
    if signal == 0:
        return StageOutcome(key, True, {}, {})
    ctx = StageContext(run=run, key=key, out=run.path(key), cfg=cfg, previous=None)
    return StageOutcome(key, False, body(ctx), {})


# ------------------------------------------------------------------------ trainer state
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
    """A loaded ``trainer_state.safetensors``."""

    step: int
    resume_key: str
    meta: dict[str, Any]
    tensors: dict[str, Tensor]

    def model_state(self) -> dict[str, Tensor]:
        n = len("model.")
        return {k[n:]: v for k, v in self.tensors.items() if k.startswith("model.")}

    def optimizer_state(self) -> dict[str, Any]:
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
    from safetensors.torch import save_file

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
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)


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


# ------------------------------------------------------------------------------ metrics
class MetricsLog:
    """``metrics.jsonl``: one JSON object per line, each appended with flush + fsync."""

    def __init__(self, path: Path, enabled: bool = True):
        self.path = path
        self.enabled = enabled

    def append(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        line = json.dumps(record, sort_keys=True, allow_nan=True) + "\n"
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())

    def records(self) -> list[dict[str, Any]]:
        """The complete, parseable lines (a line cut by a kill is dropped)."""
        from geoworld_cli.analysis.curves import read_metrics

        return read_metrics(self.path) if self.path.exists() else []

    def truncate(self, step: int) -> None:
        """Keep only records with ``step <= step`` (atomic rewrite); 0 removes the file."""
        if not self.enabled:
            return
        kept = [r for r in self.records() if r["step"] <= step]
        if not kept:
            self.path.unlink(missing_ok=True)
            return
        atomic_write_text(self.path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in kept))


# ------------------------------------------------------------------------------- trainer
@dataclass
class TrainResult:
    """What a finished training loop reports (floats are None when not measured).

    ``samples_per_s``/``steps_per_s`` count only time inside optimiser steps of this process
    (not validation, checkpoints or start-up); ``wall_s`` is the whole loop.
    """

    steps: int
    epochs: float
    resumed_from: int | None
    final_train_loss: float | None
    final_val_loss: float | None
    best_val_loss: float | None
    curvature: float
    target_spread: float | None
    samples_per_s: float | None
    steps_per_s: float | None
    wall_s: float
    retries: int
    checkpoint: str
    device: str
    world_size: int


def make_optimizer(model: nn.Module, weight_decay: float, lr: float) -> torch.optim.AdamW:
    """AdamW over ``model.param_groups(weight_decay)``, fused where this torch supports it."""
    groups = model.param_groups(weight_decay)
    try:
        return torch.optim.AdamW(groups, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):  # device/dtype without a fused kernel
        return torch.optim.AdamW(groups, lr=lr)


def _rng_tensors(dist_ctx: DistContext, generator: torch.Generator) -> dict[str, Tensor]:
    """Every rank's torch (and CUDA) RNG state plus the shared sampler state, as tensors."""
    out = {"rng.sampler": generator.get_state()}
    for r, s in enumerate(dist_ctx.gather(torch.get_rng_state())):
        out[f"rng.torch.{r}"] = s
    if dist_ctx.device.type == "cuda":
        for r, s in enumerate(dist_ctx.gather(torch.cuda.get_rng_state(dist_ctx.device))):
            out[f"rng.cuda.{r}"] = s
    return out


class Trainer:
    """Runs ``objective`` on ``model`` for ``settings.total_steps`` steps, writing into ``out``.

    Args:
        model: the WorldModel (already on ``dist_ctx.device``, seeded identically on all ranks).
        objective: sampler + loss (see :class:`Objective`).
        settings: loop settings.
        out: the stage folder (rank 0 writes model/state/metrics there).
        resume_key: hash of everything that must match for a checkpoint to be resumed.
        dist_ctx: process group facts.
        label: stage name for messages ("sft", "grl").
        fresh: ignore (and replace) an existing checkpoint.
        progress: show a progress bar with the live loss on stderr (rank 0).
        save_model: an atomic writer ``(model, path)``, i.e. ``save_world_model``.
    """

    def __init__(
        self,
        model: nn.Module,
        objective: Objective,
        settings: TrainerSettings,
        out: Path,
        resume_key: str,
        dist_ctx: DistContext,
        label: str,
        save_model: Callable[[nn.Module, Path], None],
        fresh: bool = False,
        progress: bool = True,
        extra_meta: dict[str, Any] | None = None,
    ):
        self.model = model
        self.objective = objective
        self.s = settings
        self.out = out
        self.resume_key = resume_key
        self.dist = dist_ctx
        self.label = label
        self.save_model = save_model
        self.fresh = fresh
        self.progress = progress and dist_ctx.is_main
        self.extra_meta = extra_meta or {}
        self.device = dist_ctx.device
        self.metrics = MetricsLog(out / METRICS_FILE, enabled=dist_ctx.is_main)
        self.generator = torch.Generator()
        self.generator.manual_seed(settings.seed)
        self.optimizer = make_optimizer(model, settings.weight_decay, settings.schedule.lr_at(0))
        self.params = [p for p in model.parameters() if p.requires_grad]
        self.step = 0
        self.retries = 0
        self.last_checkpoint = 0  # step of the newest checkpoint on disk (0: none)
        self._initial: dict[str, Tensor] | None = None
        global_batch = settings.batch_size
        if global_batch % dist_ctx.world_size:
            raise ConfigError(
                f"invalid batch_size = {global_batch}: expected a multiple of the "
                f"{dist_ctx.world_size} processes (the batch size is global)"
            )
        self.steps_per_epoch = max(1, math.ceil(objective.num_train_items / global_batch))
        if settings.amp and self.device.type != "cuda":
            raise ConfigError("invalid amp = true: bf16 autocast needs a CUDA device")

    # ------------------------------------------------------------------ state I/O
    def _restore(self, state: TrainerState) -> None:
        check_state_matches(self.model, state.model_state(), self.out / STATE_FILE)
        with torch.no_grad():
            self.model.load_state_dict(state.model_state(), strict=True)
        self.optimizer = make_optimizer(
            self.model, self.s.weight_decay, self.s.schedule.lr_at(state.step)
        )
        self.optimizer.load_state_dict(state.optimizer_state())
        self.generator.set_state(state.tensors["rng.sampler"])
        if state.meta.get("world_size") == self.dist.world_size:
            torch.set_rng_state(state.tensors[f"rng.torch.{self.dist.rank}"])
            cuda_key = f"rng.cuda.{self.dist.rank}"
            if self.device.type == "cuda" and cuda_key in state.tensors:
                torch.cuda.set_rng_state(state.tensors[cuda_key], self.device)
        else:  # a different process count: per-rank RNG streams cannot carry over
            torch.manual_seed(self.s.seed * 7919 + state.step * 31 + self.dist.rank)
        self.step = state.step
        self.retries = int(state.meta.get("retries", 0))
        self.last_checkpoint = state.step

    def _try_resume(self) -> int | None:
        """Restore from the stage folder's trainer state when it matches; its step, or None."""
        path = self.out / STATE_FILE
        if self.fresh or not path.exists():
            return None
        state = load_trainer_state(path)
        if state.resume_key != self.resume_key:
            return None
        if state.step > self.s.total_steps:
            return None
        self._restore(state)
        return state.step

    def _clear_outputs(self) -> None:
        if self.dist.is_main:
            for name in (MODEL_FILE, STATE_FILE, METRICS_FILE, SUMMARY_FILE):
                (self.out / name).unlink(missing_ok=True)

    def _checkpoint(self) -> None:
        """Write model + trainer state for ``self.step`` (rank 0), refusing non-finite weights."""
        rng = _rng_tensors(self.dist, self.generator)  # collective: every rank takes part
        bad = nonfinite_tensors(self.model)
        if bad:
            self._nonfinite(f"weights became non-finite ({', '.join(bad[:3])})", self.step)
            return
        if self.dist.is_main:
            self.save_model(self.model, self.out / MODEL_FILE)  # atomic itself
            meta = {
                "stage": self.label,
                "world_size": self.dist.world_size,
                "retries": self.retries,
                "total_steps": self.s.total_steps,
                "saved_at": time.time(),
                **self.extra_meta,
            }
            save_trainer_state(
                self.out / STATE_FILE,
                model=self.model,
                optimizer=self.optimizer,
                step=self.step,
                resume_key=self.resume_key,
                rng=rng,
                meta=meta,
            )
        self.last_checkpoint = self.step
        self.dist.barrier()

    # --------------------------------------------------------------- non-finite
    class _Retry(Exception):
        pass

    def _nonfinite(self, what: str, step: int) -> None:
        """Retry from the last checkpoint if allowed (raises _Retry), else NonFiniteError."""
        where = (
            f"the last checkpoint (step {self.last_checkpoint}) is intact"
            if self.last_checkpoint
            else "no checkpoint had been written yet"
        )
        if self.retries < self.s.nonfinite_retries:
            self.retries += 1
            raise Trainer._Retry(f"{what} at step {step}; {where}")
        raise NonFiniteError(
            f"{self.label}: {what} at step {step}; stopped without writing those weights "
            f"({where}); lower --lr or --grad-clip, or check the features for NaN"
        )

    def _retry_from_checkpoint(self, reason: str) -> None:
        retries = self.retries  # the checkpoint holds an older count; keep this run's
        if self.last_checkpoint and (self.out / STATE_FILE).exists():
            self._restore(load_trainer_state(self.out / STATE_FILE))
            self.retries = retries
        else:
            assert self._initial is not None
            with torch.no_grad():
                self.model.load_state_dict(self._initial)
            self.optimizer = make_optimizer(
                self.model, self.s.weight_decay, self.s.schedule.lr_at(0)
            )
            self.step = 0
        # Draw different batches than the ones that diverged.
        self.generator.manual_seed(self.s.seed * 1_000_003 + self.step * 101 + self.retries)
        self.metrics.truncate(self.step)
        if self.dist.is_main:
            import sys

            print(
                f"warning: {self.label}: {reason}; retry {self.retries}/"
                f"{self.s.nonfinite_retries} from step {self.step} with different batches",
                file=sys.stderr,
            )

    # -------------------------------------------------------------------- loop
    def _autocast(self):
        if self.s.amp:
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def validate(self) -> float | None:
        """Mean validation loss over all validation items (all ranks), None without any."""
        model = self.model
        was_training = model.training
        model.eval()
        total = torch.zeros(2, dtype=torch.float64)
        with torch.no_grad(), self._autocast():
            for batch, weight in self.objective.validation(
                self.s.batch_size, self.dist.rank, self.dist.world_size, self.device
            ):
                try:
                    loss, _ = self.objective.loss(model, batch)
                except FloatingPointError as e:
                    raise NonFiniteError(
                        f"non-finite validation loss at step {self.step} ({e}); check the "
                        "extract's features for NaN/inf"
                    ) from None
                total[0] += float(loss) * weight
                total[1] += weight
        model.train(was_training)
        total = self.dist.all_reduce_sum(total)
        if total[1] == 0:
            return None
        return float(total[0] / total[1])

    #: Items in the fixed batch on which ``pred_grad_share`` is measured.
    SHARE_BATCH = 32

    def grad_share(self) -> float | None:
        """``pred_grad_share``: the share of the gradient norm from the prediction terms
        (``losses.prediction_grad_share``) on a fixed batch (drawn with its own generator, so
        the training stream and resume are untouched); None when the objective cannot split
        its loss."""
        from geoworld_cli.training.losses import prediction_grad_share

        terms_fn = getattr(self.objective, "terms", None)
        if terms_fn is None:
            return None
        gen = torch.Generator().manual_seed(self.s.seed + 7919)
        n = min(self.s.batch_size, self.SHARE_BATCH) * self.dist.world_size
        batch = self.objective.sample(gen, n, self.dist.rank, self.dist.world_size, self.device)
        with self._autocast():
            terms = terms_fn(self.model, batch)
        return prediction_grad_share(terms, self.params)

    def _wrapped(self) -> nn.Module:
        if not self.dist.enabled:
            return self.model
        from torch.nn.parallel import DistributedDataParallel

        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(self.model, device_ids=ids)

    def _grad_norm(self) -> Tensor:
        grads = [p.grad for p in self.params if p.grad is not None]
        if not grads:
            return torch.zeros(())
        if self.s.grad_clip > 0:
            return torch.nn.utils.clip_grad_norm_(self.params, self.s.grad_clip, foreach=True)
        return torch.nn.utils.get_total_norm(grads, foreach=True)

    def fit(self) -> TrainResult:
        started = time.time()
        resumed = self._try_resume()
        self.dist.barrier()  # every rank has read the old state before rank 0 replaces it
        if resumed is None:
            self._clear_outputs()
            if self.s.nonfinite_retries > 0:
                self._initial = copy.deepcopy(self.model.state_dict())
        else:
            self.metrics.truncate(resumed)
        wrapped = self._wrapped()
        total = self.s.total_steps
        B = self.s.batch_size
        window: dict[str, float] = {}
        window_steps = 0
        window_time = 0.0  # seconds inside optimiser steps (no validation or checkpoints)
        run_steps = 0
        step_time = 0.0
        last_train: float | None = None
        last_spread: float | None = None
        last_val: float | None = None
        kill_at = int(os.environ.get(KILL_ENV, "0") or 0)
        bar = _ProgressBar(self.label, total, self.step, enabled=self.progress)
        if self.step == 0:
            self.metrics.append(
                {
                    "split": "init",
                    "step": 0,
                    "pred_grad_share": self.grad_share(),
                    "c": self.model.curvature,
                    "time": time.time(),
                }
            )
        with bar:
            while self.step < total:
                t0 = time.perf_counter()
                try:
                    self._one_step(wrapped, B, window)
                except Trainer._Retry as e:
                    self._retry_from_checkpoint(str(e))
                    window, window_steps, window_time = {}, 0, 0.0
                    bar.reset(self.step)
                    continue
                self.step += 1
                run_steps += 1
                dt = time.perf_counter() - t0
                window_time += dt
                step_time += dt
                window_steps += 1
                bar.update(self.step, window.get("loss", 0.0) / max(window_steps, 1))
                if self.step % self.s.log_every == 0 or self.step == total:
                    elapsed = max(window_time, 1e-9)
                    rec = {k: v / window_steps for k, v in window.items()}
                    last_train = rec.get("loss")
                    last_spread = rec.get("spread", last_spread)
                    self.metrics.append(
                        {
                            "split": "train",
                            "step": self.step,
                            "epoch": round(self.step / self.steps_per_epoch, 4),
                            "lr": self.s.schedule.lr_at(self.step - 1),
                            **rec,
                            "c": self.model.curvature,
                            "samples_per_s": window_steps * B / elapsed,
                            "ms_per_step": 1000 * elapsed / window_steps,
                            "time": time.time(),
                        }
                    )
                    window, window_steps, window_time = {}, 0, 0.0
                if self.step % self.steps_per_epoch == 0 or self.step == total:
                    last_val = self.validate()
                    self.metrics.append(
                        {
                            "split": "val",
                            "step": self.step,
                            "epoch": round(self.step / self.steps_per_epoch, 4),
                            "loss": last_val,
                            "pred_grad_share": self.grad_share(),
                            "c": self.model.curvature,
                            "time": time.time(),
                        }
                    )
                    bar.note(last_val)
                if self.step % self.s.checkpoint_every == 0 or self.step == total:
                    try:
                        self._checkpoint()
                    except Trainer._Retry as e:
                        self._retry_from_checkpoint(str(e))
                        window, window_steps, window_time = {}, 0, 0.0
                        bar.reset(self.step)
                if self.step == kill_at:
                    os.kill(os.getpid(), signal.SIGKILL)
        if self.last_checkpoint != total:  # resumed at the end: the files are there already
            self._checkpoint()
        wall = time.time() - started
        records = self.metrics.records() if self.dist.is_main else []
        vals = [r["loss"] for r in records if r.get("split") == "val" and r.get("loss") is not None]
        trains = [r for r in records if r.get("split") == "train"]
        if last_val is None:
            last_val = next((r["loss"] for r in reversed(records) if r.get("split") == "val"), None)
        if last_train is None and trains:
            last_train = trains[-1].get("loss")
            last_spread = trains[-1].get("spread")
        train_time = step_time if run_steps else None
        return TrainResult(
            steps=self.step,
            epochs=round(self.step / self.steps_per_epoch, 4),
            resumed_from=resumed,
            final_train_loss=last_train,
            final_val_loss=last_val,
            best_val_loss=min(vals) if vals else last_val,
            curvature=self.model.curvature,
            target_spread=last_spread,
            samples_per_s=run_steps * B / train_time if train_time else None,
            steps_per_s=run_steps / train_time if train_time else None,
            wall_s=round(wall, 3),
            retries=self.retries,
            checkpoint=str(self.out / MODEL_FILE),
            device=str(self.device),
            world_size=self.dist.world_size,
        )

    def _one_step(self, wrapped: nn.Module, B: int, window: dict[str, float]) -> None:
        """One optimiser step (self.step -> self.step + 1 once the caller increments it)."""
        lr = self.s.schedule.lr_at(self.step)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        batch = self.objective.sample(
            self.generator, B, self.dist.rank, self.dist.world_size, self.device
        )
        self.model.train()
        failure = ""
        try:
            with self._autocast():
                loss, logs = self.objective.loss(wrapped, batch)
        except FloatingPointError as e:  # the loss refused a NaN/inf value itself
            failure = str(e).split(":")[0]
        # Every rank must learn of a failure on any rank, or the others would wait in backward.
        if self.dist.all_reduce_sum(torch.tensor([float(bool(failure))])).item() > 0:
            self._nonfinite(failure or "non-finite loss on another process", self.step + 1)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        loss_value = self.dist.all_reduce_sum(loss.detach().float().cpu()) / self.dist.world_size
        grad_norm = self._grad_norm()
        lv, gv = float(loss_value), float(grad_norm)
        if not (math.isfinite(lv) and math.isfinite(gv)):
            what = "non-finite loss" if not math.isfinite(lv) else "non-finite gradients"
            self._nonfinite(f"{what} (loss {lv}, grad norm {gv})", self.step + 1)
        self.optimizer.step()
        self.model.clamp_()
        self.model.update_target()
        logs = {k: float(v) for k, v in logs.items() if k not in ("c",)}
        logs["loss"] = lv
        logs["grad_norm"] = gv
        for k, v in logs.items():
            window[k] = window.get(k, 0.0) + v


class _ProgressBar:
    """A rich progress bar on stderr with the live loss (a no-op when disabled)."""

    def __init__(self, label: str, total: int, done: int, enabled: bool):
        self.enabled = enabled
        self.total = total
        self.val: float | None = None
        if not enabled:
            return
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.progress = Progress(
            TextColumn(f"[bold]{label}[/]"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("loss {task.fields[loss]}"),
            TextColumn("val {task.fields[val]}"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
            transient=False,
        )
        self.task = self.progress.add_task(label, total=total, completed=done, loss="-", val="-")

    def __enter__(self) -> _ProgressBar:
        if self.enabled:
            self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self.enabled:
            self.progress.stop()

    def update(self, done: int, loss: float) -> None:
        if self.enabled:
            self.progress.update(self.task, completed=done, loss=f"{loss:.4f}")

    def note(self, val: float | None) -> None:
        if self.enabled and val is not None:
            self.progress.update(self.task, val=f"{val:.4f}")

    def reset(self, done: int) -> None:
        if self.enabled:
            self.progress.update(self.task, completed=done)


# ---------------------------------------------------------------------- stage plumbing
#: Config fields that do not change what is computed: a checkpoint written under other values
#: of these still resumes.
NOT_IN_RESUME_KEY = ("device", "checkpoint_every", "log_every", "nonfinite_retries")


def resume_key(cfg: Any, inputs: dict[str, Path]) -> str:
    """Hash of the config (less :data:`NOT_IN_RESUME_KEY`), the inputs' fingerprints (not
    their paths, so ``--from ./a`` and ``--from /abs/a`` resume the same checkpoint) and the
    code version (a checkpoint of other code is not resumed: the stage retrains)."""
    from geoworld_cli.run.fingerprint import config_hash, path_fingerprint, to_jsonable
    from geoworld_cli.run.provenance import code_version

    values = {k: v for k, v in to_jsonable(cfg).items() if k not in NOT_IN_RESUME_KEY}
    prints = {name: path_fingerprint(p) for name, p in inputs.items()}
    return config_hash({"config": values, "inputs": prints, "code": code_version()})


@dataclass
class TrainingStageResult:
    """What ``run_sft``/``run_grl`` return (also the stage's manifest result and summary.json).

    ``summary`` holds everything (data counts, model config, schedule); the attributes are the
    numbers the CLI's summary table shows.
    """

    stage: str
    skipped: bool
    steps: int
    final_train_loss: float | None
    final_val_loss: float | None
    curvature: float | None
    target_spread: float | None
    samples_per_s: float | None
    wall_s: float | None
    checkpoint: str
    summary: dict[str, Any]

    @classmethod
    def from_summary(cls, stage: str, summary: dict[str, Any], skipped: bool):
        train = summary.get("training", {})
        return cls(
            stage=stage,
            skipped=skipped,
            steps=int(train.get("steps", 0)),
            final_train_loss=train.get("final_train_loss"),
            final_val_loss=train.get("final_val_loss"),
            curvature=train.get("curvature"),
            target_spread=train.get("target_spread"),
            samples_per_s=train.get("samples_per_s"),
            wall_s=train.get("wall_s"),
            checkpoint=str(train.get("checkpoint", "")),
            summary=summary,
        )

    def to_dict(self) -> dict[str, Any]:
        import dataclasses

        return dataclasses.asdict(self)


def write_summary(out: Path, summary: dict[str, Any], dist_ctx: DistContext) -> None:
    """``summary.json`` and the stage's ``curves.png`` (rank 0, atomic)."""
    from geoworld_cli.run.atomic import atomic_write_json

    if dist_ctx.is_main:
        atomic_write_json(out / SUMMARY_FILE, summary)
        from geoworld_cli.analysis.curves import write_stage_curves

        write_stage_curves(out)  # curves.png (+ TensorBoard events with --tensorboard)


def schedule_dict(schedule: WSDSchedule) -> dict[str, Any]:
    import dataclasses

    return {**dataclasses.asdict(schedule), "total_steps": schedule.total_steps}
