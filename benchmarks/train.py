"""Training-step throughput of the world-model presets, against this machine's matmul rate.

Prints one JSON object on stdout (no assertions on time). Run:

    .venv/bin/python benchmarks/train.py [--presets tiny,small,base] [--batch 8] [--steps 8]
        [--feature-dim 1024] [--actions 105] [--iters 10] [--device cpu] [--threads N]
        [--objectives anticollapse,stable,paper] [--floors] [--baseline SRC --rounds 3]

One training step = ``sft_loss`` of the objective + backward + AdamW (``fused=True``) +
``clamp_`` + ``update_target`` on a batch of ``batch`` episodes × ``steps`` steps
(``steps + 1`` random observation features each). The objective sets the model and the loss
as ``geoworld sft --objective`` does (``training/objectives.py``):

- ``anticollapse`` (the default here, what this benchmark always measured): the preset's
  trainable projection to ``state_dim``, EMA targets, teacher forcing + the averaged 2-step
  rollout, predictive and instance InfoNCE;
- ``stable``: the fixed normalised exp₀ projection (latent dim = feature dim), stop-gradient
  targets, the averaged rollout, no InfoNCE (before issue 23 this was the ``paper`` preset; a
  ``--baseline`` checkout without ``stable`` runs its ``paper``, tested equal in float64 by
  tests/test_paper_objective.py);
- ``paper`` (``geoworld sft``'s default): exp₀ of the raw feature, targets with gradient to c,
  the 2-step term from every t (Eq. 8), no InfoNCE.

- ``samples_per_s``: episodes per second (``transitions_per_s`` = episodes × steps).
- ``flops_per_step``: forward + backward FLOPs of one step counted by
  ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and attention; element-wise ops and
  the optimiser are not counted), so ``achieved_flops_per_s`` is a lower bound on work done.
- ``matmul``: the float32 FLOP/s of a square matmul (n = 2048 on CPU, 8192 on CUDA) measured in
  the same run; ``ratio_to_matmul`` = achieved / matmul is the figure of merit.
- ``objective``: the objective the step ran (one result per preset and objective).
- ``peak_rss_mib``: the peak resident memory of a fresh process that ran only that preset
  (each preset runs in its own subprocess); on CUDA also ``peak_cuda_mib`` (allocator peak).
- ``--floors``: what the step's own operations cost without the code around them. One step's
  ATen operations (forward, backward, optimiser; nested ones once, as the dispatcher sees them)
  are recorded with copies of their inputs and replayed back to back (``ms_aten_replay``: no
  Python model code, no autograd engine, no graph to build), and the matmul and attention
  operations alone (``ms_matmul_replay``: the floor if every other operation were fused away
  for free, at the step's own matrix shapes). ``aten_ops_per_step`` and
  ``matmul_ops_per_step`` count them; ``max_speedup_same_ops`` = ms_per_step / ms_aten_replay
  estimates what removing Python and autograd overhead can give with the same operations, and
  ``max_speedup_fused`` = ms_per_step / ms_matmul_replay what any fusion can. With
  ``--baseline`` both are also given against the baseline's median step
  (``speedup_bound_vs_baseline``). Estimates, not strict bounds: the replay keeps every
  operation's inputs resident, so where they outgrow the cache (large batches) it runs slower
  than the step (``max_speedup_same_ops`` < 1). Holds one step's operation inputs in memory
  (tens of MB for tiny at batch 8, GBs for base at large batches).
- ``--baseline SRC`` (a checkout of an earlier release, e.g. ``git worktree add /tmp/base
  <commit>``): each preset also runs with that checkout's ``geoworld_cli`` and glibc's default
  allocator (how it ran), alternating with the current code (which applies
  ``run/allocator.py``'s settings, as every stage does) over ``--rounds`` rounds;
  ``baseline`` holds its numbers and ``speedup_vs_baseline`` the ratio of median step times.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_flops(device: torch.device, repeats: int = 5) -> dict:
    """Best-of-``repeats`` float32 FLOP/s of an n×n @ n×n matmul (2n³ FLOPs)."""
    n = 8192 if device.type == "cuda" else 2048
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(n, n, generator=gen).to(device)
    b = torch.randn(n, n, generator=gen).to(device)
    a @ b
    _sync(device)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return {"n": n, "dtype": "float32", "seconds": best, "flops_per_s": 2 * n**3 / best}


def objective_setup(objective: str, feature_dim: int) -> tuple[dict, object, dict]:
    """-> (ModelConfig overrides, AntiCollapse, sft_loss options) of ``objective`` in the
    checkout being measured (an older one names today's ``stable`` ``paper``)."""
    from geoworld_cli.training import objectives
    from geoworld_cli.training.losses import AntiCollapse

    name = objective
    if "stable" not in objectives.OBJECTIVES:  # a checkout from before issue 23
        if name == "paper":
            raise SystemExit(
                "objective 'paper' (Eq. 8's rollout term) is not in this checkout: its "
                "'paper' preset is today's 'stable'"
            )
        name = "paper" if name == "stable" else name
    if name not in objectives.OBJECTIVES:
        raise SystemExit(
            f"objective {objective!r} is not in this checkout (it has "
            f"{', '.join(objectives.OBJECTIVES)})"
        )
    overrides = objectives.model_overrides(name, feature_dim)
    preset_options = getattr(objectives, "PRESET_OPTIONS", {}).get(name, {})
    options = {k: v for k, v in preset_options.items() if k in ("rollout_term", "target_grad")}
    return overrides, AntiCollapse(**objectives.PRESET_WEIGHTS[name]), options


#: ATen operations that are matrix products or attention (what ``ms_matmul_replay`` keeps).
MATMUL_OPS = frozenset(
    {
        "mm",
        "addmm",
        "bmm",
        "baddbmm",
        "_scaled_dot_product_flash_attention_for_cpu",
        "_scaled_dot_product_flash_attention_for_cpu_backward",
        "_scaled_dot_product_flash_attention",
        "_scaled_dot_product_flash_attention_backward",
        "_scaled_dot_product_efficient_attention",
        "_scaled_dot_product_efficient_attention_backward",
        "_scaled_dot_product_cudnn_attention",
        "_scaled_dot_product_cudnn_attention_backward",
    }
)
#: Profiler bookkeeping (``record_function`` in the optimiser): not replayed.
_SKIPPED_OPS = frozenset(
    {"_record_function_enter", "_record_function_enter_new", "_record_function_exit"}
)


def record_ops(fn) -> list[tuple]:
    """The ATen operations ``fn()`` dispatches, each as (name, op, args, kwargs) with copies of
    its tensor inputs taken when it ran (one copy per tensor and version, so a tensor read by
    many operations is copied once)."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils._pytree import tree_map

    copies: dict[tuple[int, int], torch.Tensor] = {}
    keep: list[torch.Tensor] = []  # the originals stay alive, so their ids stay unique

    def copy(x):
        if not isinstance(x, torch.Tensor):
            return x
        key = (id(x), x._version)
        if key not in copies:
            copies[key] = x.detach().clone()
            keep.append(x)
        return copies[key]

    calls: list[tuple] = []

    class Recorder(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            name = func.overloadpacket.__name__
            if name not in _SKIPPED_OPS:
                calls.append((name, func, tree_map(copy, args), tree_map(copy, kwargs)))
            return func(*args, **kwargs)

    with Recorder():
        fn()
    return calls


def replay_ms(calls: list[tuple], device: torch.device, iters: int) -> float:
    """Median wall time (ms) of running ``calls`` back to back, ``iters`` times."""
    times = []
    with torch.no_grad():
        for _ in range(iters + 1):  # the first pass warms the allocator
            _sync(device)
            t0 = time.perf_counter()
            for _, func, a, k in calls:
                func(*a, **k)
            _sync(device)
            times.append(time.perf_counter() - t0)
    return 1000 * statistics.median(times[1:])


def step_floors(step, device: torch.device, iters: int, ms_per_step: float) -> dict:
    """``--floors``: one step's ATen operations replayed, all and matmuls only (see the module
    docstring)."""
    calls = record_ops(step)
    matmuls = [c for c in calls if c[0] in MATMUL_OPS]
    all_ms = replay_ms(calls, device, iters)
    mm_ms = replay_ms(matmuls, device, iters)
    return {
        "aten_ops_per_step": len(calls),
        "matmul_ops_per_step": len(matmuls),
        "ms_aten_replay": all_ms,
        "ms_matmul_replay": mm_ms,
        "max_speedup_same_ops": ms_per_step / all_ms,
        "max_speedup_fused": ms_per_step / mm_ms,
    }


def bench_preset(args: argparse.Namespace, preset: str, objective: str) -> dict:
    from torch.utils.flop_counter import FlopCounterMode

    from geoworld_cli.models import WorldModel, count_parameters, preset_config
    from geoworld_cli.training.losses import Batch, sft_loss

    device = torch.device(args.device)
    if not args.baseline_child:
        from geoworld_cli.run.allocator import tune_allocator

        tune_allocator()  # as every geoworld stage does
    torch.manual_seed(0)
    overrides, reg, options = objective_setup(objective, args.feature_dim)
    cfg = preset_config(
        preset,
        feature_dim=args.feature_dim,
        num_actions=args.actions,
        max_steps=args.steps,
        **overrides,
    )
    model = WorldModel(cfg).to(device)
    opt = torch.optim.AdamW(model.param_groups(0.04), lr=1e-4, fused=True)
    gen = torch.Generator().manual_seed(1)
    feats = torch.randn(args.batch, args.steps + 1, args.feature_dim, generator=gen)
    acts = torch.randint(0, args.actions, (args.batch, args.steps), generator=gen)
    batch = Batch(feats.to(device), acts.to(device))

    def step() -> None:
        loss, _ = sft_loss(model, batch, 0.5, reg, **options)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        model.clamp_()
        model.update_target()

    with FlopCounterMode(display=False) as counter:
        loss, _ = sft_loss(model, batch, 0.5, reg, **options)
        loss.backward()
    flops = counter.get_total_flops()
    opt.zero_grad(set_to_none=True)
    for _ in range(args.warmup):
        step()
    _sync(device)
    times = []
    for _ in range(args.iters):
        t0 = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    import geoworld_cli

    out = {
        "preset": preset,
        "objective": objective,
        "code": str(Path(geoworld_cli.__file__).parent),
        "parameters": count_parameters(cfg),
        "depth": cfg.depth,
        "width": cfg.width,
        "state_dim": cfg.state_dim,
        "batch": args.batch,
        "steps": args.steps,
        "ms_per_step": 1000 * sec,
        "ms_per_step_min": 1000 * min(times),
        "samples_per_s": args.batch / sec,
        "transitions_per_s": args.batch * args.steps / sec,
        "flops_per_step": flops,
        "achieved_flops_per_s": flops / sec,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if device.type == "cuda":
        out["peak_cuda_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    if args.floors:
        out.update(step_floors(step, device, args.iters, out["ms_per_step"]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", default="tiny,small,base", help="comma-separated presets")
    ap.add_argument(
        "--objectives",
        default="anticollapse",
        help="comma-separated objectives (anticollapse, stable, paper): the model and loss of "
        "geoworld sft --objective",
    )
    ap.add_argument("--batch", type=int, default=8, help="episodes per batch")
    ap.add_argument("--steps", type=int, default=8, help="steps per episode (L)")
    ap.add_argument("--feature-dim", type=int, default=1024, help="encoder feature dim D")
    ap.add_argument("--actions", type=int, default=105, help="number of step labels K")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps")
    ap.add_argument("--iters", type=int, default=10, help="timed steps (median reported)")
    ap.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    ap.add_argument(
        "--floors",
        action="store_true",
        help="also replay one step's ATen operations, all and matmuls only (estimated floors)",
    )
    ap.add_argument("--baseline", default=None, help="an earlier checkout to compare with")
    ap.add_argument("--rounds", type=int, default=3, help="alternations with --baseline")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-objective", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--baseline-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child:  # one preset in a fresh process, so its peak RSS is its own
        print(json.dumps(bench_preset(args, args.child, args.child_objective)))
        return
    device = torch.device(args.device)
    matmul = matmul_flops(device)
    presets = []
    passed = []  # the options a child repeats (not the presets, the baseline or its rounds)
    skip = False
    for a in sys.argv[1:]:
        if skip:
            skip = False
            continue
        if a in ("--presets", "--baseline", "--rounds", "--objectives"):
            skip = True
            continue
        if not a.startswith(("--presets=", "--baseline=", "--rounds=", "--objectives=")):
            passed.append(a)

    def child(name: str, objective: str, baseline: bool) -> dict:
        cmd = [sys.executable, __file__, "--child", name, "--child-objective", objective, *passed]
        env = dict(os.environ)
        if baseline:
            cmd.append("--baseline-child")
            env["PYTHONPATH"] = os.pathsep.join([args.baseline, env.get("PYTHONPATH", "")])
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
        if proc.returncode != 0:
            raise SystemExit(f"preset {name} failed:\n{proc.stderr}")
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        res["ratio_to_matmul"] = res["achieved_flops_per_s"] / matmul["flops_per_s"]
        return res

    for name, objective in [
        (p, o) for p in args.presets.split(",") for o in args.objectives.split(",")
    ]:
        if not args.baseline:
            presets.append(child(name, objective, False))
            continue
        runs: dict = {"current": [], "baseline": []}
        for r in range(args.rounds):
            for which in ("current", "baseline") if r % 2 == 0 else ("baseline", "current"):
                runs[which].append(child(name, objective, which == "baseline"))
        res = min(runs["current"], key=lambda x: x["ms_per_step"])
        base = min(runs["baseline"], key=lambda x: x["ms_per_step"])
        res["rounds_ms_per_step"] = [x["ms_per_step"] for x in runs["current"]]
        base["rounds_ms_per_step"] = [x["ms_per_step"] for x in runs["baseline"]]
        cur_med = statistics.median(res["rounds_ms_per_step"])
        base_med = statistics.median(base["rounds_ms_per_step"])
        res["baseline"] = {"source": args.baseline, **base}
        res["speedup_vs_baseline"] = base_med / cur_med
        if args.floors:  # what the current operations allow against the baseline's step
            res["speedup_bound_vs_baseline"] = {
                "same_ops": base_med
                / statistics.median(x["ms_aten_replay"] for x in runs["current"]),
                "fused": base_med
                / statistics.median(x["ms_matmul_replay"] for x in runs["current"]),
            }
        presets.append(res)
    name = str(device) if device.type != "cuda" else f"cuda ({torch.cuda.get_device_name()})"
    result = {
        "torch": torch.__version__,
        "device": name,
        "threads": torch.get_num_threads(),
        "machine": platform.machine(),
        "matmul": matmul,
        "presets": presets,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
