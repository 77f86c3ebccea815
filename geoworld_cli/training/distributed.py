"""The process group of a training stage: who this process is, the collectives the loop uses,
and running a stage on every rank of a ``torchrun`` job.

With ``WORLD_SIZE > 1`` (``torchrun``) the model is wrapped in ``DistributedDataParallel`` by
the trainer (gloo on CPU, nccl on CUDA); every rank draws the same *global* batch indices and
takes its slice, so the run sees the same global batches as one process; only rank 0 writes
files. With ``WORLD_SIZE`` 1 (or unset) every method here is a no-op on one process.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from geoworld_cli.device import resolve_device
from geoworld_cli.errors import RunError
from geoworld_cli.run.rundir import RunDir
from geoworld_cli.run.stage import StageContext, StageOutcome, execute_stage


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
        """True in a torchrun job of more than one process."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """True on rank 0, the one process that writes files."""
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
        """Wait until every rank gets here (no-op on one process)."""
        if self.enabled:
            import torch.distributed as dist

            if self.device.type == "cuda":
                dist.barrier(device_ids=[self.device.index])
            else:
                dist.barrier()

    def close(self) -> None:
        """Leave the process group when :func:`init_distributed` created it."""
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
