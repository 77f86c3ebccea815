"""Benchmark of CEM planning: planned episodes/s with the paper's budget (800 / 80 / 10).

Prints one JSON object:

- ``matmul``: the CPU's fp32 matmul FLOP per CPU-second (best of a few GEMM shapes; the
  "FLOP limit");
- ``cem``: per horizon (T = 3 and T = 6):

  - ``optimised``: ``categorical_cem`` (all episodes × samples batched, KV-cached rollouts, one
    model step per distinct prefix, no sequence scored twice across iterations);
  - ``optimised_bfloat16``: the same with the search in bfloat16 autocast (its FLOP fraction
    is of the bfloat16 matmul number);
  - ``optimised_prior_proposals``: the optimised planner with a step prior in the score
    (weight 0.1) that also proposes 0.9 of the samples (``plan --prior-proposals``; a chain
    fitted on random sequences), and ``proposals_cost_ratio``, its CPU time per episode over
    the optimised planner's;
  - ``kv_cache_only``: batched and KV-cached, every sample rolled out;
  - ``reference``: the straightforward planner, one episode at a time, ``rollout_reference``
    recomputing the whole prefix at every step.

  Each entry: wall and CPU seconds, episodes per second of each, model FLOPs per episode
  (counted with ``torch.utils.flop_counter``), FLOP per CPU-second and its fraction of the
  matmul number, ``mean_energy`` (float32 energy of the plans, over the episodes the reference
  also planned: the search quality to compare). ``speedup_vs_reference`` compares episodes per
  CPU-second (robust on a shared machine), ``speedup_vs_reference_wall`` wall time.
  ``plans_equal_reference``: fraction of those episodes whose plan equals the reference's
  (float rounding differs between the two, and CEM amplifies a flipped near-tie into another
  trajectory);
- ``today_vs_new`` (issue 25): today's planner (``benchmarks/_reference_cem.py``, a verbatim copy
  of ``categorical_cem`` before the speed-ups: prefix tree through ``predictor.step``) and the
  current one side by side, per preset (``--compare-presets``, default tiny and small), budget
  (200 / 25 / 5 and 800 / 80 / 10) and horizon (T = 3..6), on the same episodes, each run
  ``--compare-repeats`` times alternating (today, new, today, new, ...; their CPU times
  summed), so the machine's load hits both alike. Each entry: ``today`` / ``new`` with
  episodes per CPU-second, FLOPs per episode (``FlopCounterMode``), FLOP per CPU-second and
  its ``fraction_of_matmul`` (of ``matmul.best``); ``ratio`` (new over today, episodes per
  CPU-second); ``plans_equal`` (fraction of episodes with the same plan) and
  ``max_energy_diff``. ``--side-by-side-only`` prints only this and ``matmul``;
- ``allocator`` (``--allocator-budgets``): the C allocator's settings (``run/allocator.py``,
  which every ``geoworld`` stage applies) are a property of the process, so they are measured
  in fresh child processes, alternating, on the same episodes: ``today_default`` (today's
  planner, glibc's defaults: how it ran before), ``new_default`` and ``new_tuned`` (the
  current planner without and with the settings). ``allocator_ratio`` = new_tuned /
  new_default, ``before_after_ratio`` = new_tuned / today_default (what a user sees). The
  ``today_vs_new`` entries above run in this process, with the settings applied to both
  planners: their ratio is the planners' alone;
- ``growth``: seconds per episode of the optimised planner vs T (N = 800) and vs N (T = 3);
- ``memory``: RSS before planning and peak RSS (fresh process each) for two ``max_batch``
  values at T = 3 and 6: ``max_batch`` bounds the memory.

The model is the ``small`` preset (4 blocks, width 256, S = 128) on the Poincaré ball with 105
step classes (CrossTask), random weights; its output head (zero at initialisation) and action
embeddings are re-drawn so that the energy depends on the actions. Features are random. The
numbers depend on the machine and its load: compare entries of one run only. Default: one
torch thread (``--threads``), the most repeatable setting on a shared machine. No assertion on
time: run ``python benchmarks/plan.py`` and read the numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from geoworld_cli.models.config import ModelConfig  # noqa: E402
from geoworld_cli.models.world_model import WorldModel  # noqa: E402
from geoworld_cli.planning.cem import CategoricalCEMConfig, categorical_cem  # noqa: E402
from geoworld_cli.planning.prior import TransitionPrior  # noqa: E402
from geoworld_cli.planning.types import episode_seeds  # noqa: E402

NUM_ACTIONS = 105
FEATURE_DIM = 64


def make_model(preset: str, geometry: str, seed: int = 0) -> WorldModel:
    torch.manual_seed(seed)
    cfg = ModelConfig(
        preset=preset, geometry=geometry, feature_dim=FEATURE_DIM, num_actions=NUM_ACTIONS
    )
    model = WorldModel(cfg).eval()
    with torch.no_grad():
        torch.nn.init.normal_(model.predictor.head.weight, std=0.5 * cfg.width**-0.5)
        torch.nn.init.normal_(model.predictor.action_encoder.weight, std=1.0)
    return model


class ReferenceModel:
    """The world model seen through ``rollout_reference`` (whole prefix recomputed per step)."""

    def __init__(self, model: WorldModel):
        self.model = model

    def rollout(self, s1, actions):
        return self.model.rollout_reference(s1, actions)

    def energy(self, states, goal):
        return self.model.energy(states, goal)

    def encode(self, features):
        return self.model.encode(features)

    def encode_target(self, features):
        return self.model.encode_target(features)


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_rss_bytes() -> int:
    """VmHWM: this process's peak resident memory (reset by exec, unlike ru_maxrss)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def memory_child(horizon: int, max_batch: int, episodes: int, preset: str, geometry: str):
    """In a fresh process: RSS before planning and the peak RSS (VmHWM) after, in MiB."""
    model = make_model(preset, geometry)
    s1, goal, seeds = problem(model, episodes)
    cfg = CategoricalCEMConfig(samples=800, elites=80, iterations=10, max_batch=max_batch)
    categorical_cem(model, s1[:1], goal[:1], 1, NUM_ACTIONS, cfg, seeds[:1])  # warm up
    before = rss_bytes() / 2**20
    categorical_cem(model, s1, goal, horizon, NUM_ACTIONS, cfg, seeds)
    peak = peak_rss_bytes() / 2**20
    print(json.dumps({"rss_before_mib": before, "peak_mib": peak, "growth_mib": peak - before}))


def memory(horizon: int, max_batch: int, episodes: int, preset: str, geometry: str) -> dict:
    cmd = [sys.executable, __file__, "--memory-child", str(horizon), str(max_batch),
           str(episodes), "--preset", preset, "--geometry", geometry,
           "--threads", str(torch.get_num_threads())]  # fmt: skip
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return {k: round(v, 1) for k, v in json.loads(out.strip().splitlines()[-1]).items()}


def matmul_flops(bfloat16: bool = True) -> dict:
    """Best fp32 GEMM FLOP per CPU-second over a few shapes (with the predictor's MLP shapes).

    CPU time (``process_time``), not wall time: on a shared machine wall time includes the
    time other processes hold the cores. With ``threads`` threads, FLOP/s of the machine's
    share = this number x threads at most.
    """
    out = {}
    shapes = [(2048, 2048, 2048), (8192, 256, 1024), (8192, 1024, 256)]
    for m, k, n in shapes:
        a, b = torch.randn(m, k), torch.randn(k, n)
        a @ b
        best = float("inf")
        for _ in range(5):
            t0 = time.process_time()
            for _ in range(3):
                a @ b
            best = min(best, (time.process_time() - t0) / 3)
        out[f"{m}x{k}x{n}"] = 2 * m * k * n / best
    out["best"] = max(out.values())
    if not bfloat16:
        out["unit"] = "FLOP per CPU-second (fp32 shapes)"
        return out
    a, b = (
        torch.randn(2048, 2048, dtype=torch.bfloat16),
        torch.randn(2048, 2048, dtype=torch.bfloat16),
    )
    a @ b
    best = float("inf")
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(3):
            a @ b
        best = min(best, (time.process_time() - t0) / 3)
    out["best_bfloat16"] = 2 * 2048**3 / best
    out["unit"] = "FLOP per CPU-second (fp32 shapes, and bfloat16 2048^3)"
    return out


def problem(model: WorldModel, episodes: int, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(episodes, 2, FEATURE_DIM, generator=g)
    with torch.no_grad():
        s1 = model.encode(x[:, 0])
        goal = model.encode_target(x[:, 1])
    seeds = episode_seeds(0, [f"bench/{i}" for i in range(episodes)])
    return s1, goal, seeds


def count_flops(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as fc:
        fn()
    return float(fc.get_total_flops())


def random_prior(seed: int = 2) -> TransitionPrior:
    """A step chain fitted on 200 random sequences of 8 steps (for the proposal timing)."""
    g = torch.Generator().manual_seed(seed)
    return TransitionPrior.fit(torch.randint(NUM_ACTIONS, (200, 8), generator=g), NUM_ACTIONS)


def plan_once(model, s1, goal, horizon, cfg, seeds, one_at_a_time: bool, **kw):
    """(actions (E, T), float32 energies (E,)) of CEM on all episodes, or one at a time."""
    if not one_at_a_time:
        res = categorical_cem(model, s1, goal, horizon, NUM_ACTIONS, cfg, seeds, **kw)
        return res.actions, res.energy
    results = [
        categorical_cem(
            model, s1[i : i + 1], goal[i : i + 1], horizon, NUM_ACTIONS, cfg, seeds[i : i + 1]
        )
        for i in range(len(seeds))
    ]
    return torch.cat([r.actions for r in results]), torch.cat([r.energy for r in results])


def measure(model, horizon, episodes, cfg, one_at_a_time=False, flops=True, **kw) -> dict:
    """Time one planner on ``episodes`` episodes; its FLOPs are counted on the first one.
    ``kw``: more arguments of ``categorical_cem`` (e.g. a prior)."""
    s1, goal, seeds = problem(model, episodes)
    w0, c0 = time.perf_counter(), time.process_time()
    res = plan_once(model, s1, goal, horizon, cfg, seeds, one_at_a_time, **kw)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    out = {
        "episodes": episodes,
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "episodes_per_s": episodes / wall,
        "episodes_per_cpu_s": episodes / cpu,
        "_actions": res[0],
        "_energy": res[1],
    }
    if flops:
        per_episode = count_flops(
            lambda: plan_once(model, s1[:1], goal[:1], horizon, cfg, seeds[:1], one_at_a_time, **kw)
        )
        out["flops_per_episode"] = per_episode
        out["flops_per_cpu_s"] = per_episode * episodes / cpu
    return out


def side_by_side(
    preset: str, geometry: str, episodes: int, repeats: int, horizons, mm, budgets
) -> dict:
    """Today's planner against the current one (see the module docstring, ``today_vs_new``)."""
    import _reference_cem as today

    model = make_model(preset, geometry)
    s1, goal, seeds = problem(model, episodes)
    planners = {"today": today.categorical_cem, "new": categorical_cem}
    out: dict = {}
    for n, k, it in budgets:
        cfg = CategoricalCEMConfig(samples=n, elites=k, iterations=it)
        for h in horizons:
            for fn in planners.values():  # warm up (first-call allocations)
                fn(model, s1[:1], goal[:1], h, NUM_ACTIONS, cfg, seeds[:1])
            cpu = dict.fromkeys(planners, 0.0)
            res = {}
            for _ in range(repeats):
                for name, fn in planners.items():
                    c0 = time.process_time()
                    res[name] = fn(model, s1, goal, h, NUM_ACTIONS, cfg, seeds)
                    cpu[name] += time.process_time() - c0
            entry: dict = {}
            for name, fn in planners.items():
                flops = count_flops(
                    lambda fn=fn, h=h, cfg=cfg: fn(
                        model, s1[:1], goal[:1], h, NUM_ACTIONS, cfg, seeds[:1]
                    )
                )
                rate = episodes * repeats / cpu[name]
                entry[name] = {
                    "cpu_s": round(cpu[name], 3),
                    "episodes_per_cpu_s": rate,
                    "flops_per_episode": flops,
                    "flops_per_cpu_s": flops * rate,
                    "fraction_of_matmul": flops * rate / mm["best"],
                    "model_steps": res[name].evaluated,
                }
            a, b = res["today"], res["new"]
            entry["ratio"] = (
                entry["new"]["episodes_per_cpu_s"] / entry["today"]["episodes_per_cpu_s"]
            )
            entry["plans_equal"] = float((a.actions == b.actions).all(1).double().mean())
            entry["max_energy_diff"] = float((a.energy - b.energy).abs().max())
            out[f"{n}/{k}/{it} T{h}"] = entry
            line = {"preset": preset, "budget": f"{n}/{k}/{it}", "T": h, **entry}
            print(json.dumps(line, default=float), file=sys.stderr, flush=True)  # as it goes
    return {
        "episodes": episodes,
        "repeats": repeats,
        "load_average_after": os.getloadavg(),
        "runs": out,
    }


def plan_child(
    planner: str,
    preset: str,
    geometry: str,
    budget: str,
    horizon: int,
    episodes: int,
    repeats: int,
    tuned: bool,
) -> None:
    """In a fresh process: episodes per CPU-second of one planner (``today`` or ``new``), with
    or without the allocator settings; prints one JSON line."""
    if tuned:
        from geoworld_cli.run.allocator import tune_allocator

        if not tune_allocator():
            raise SystemExit("the allocator settings need glibc")
    import _reference_cem as today

    fn = today.categorical_cem if planner == "today" else categorical_cem
    model = make_model(preset, geometry)
    s1, goal, seeds = problem(model, episodes)
    n, k, it = (int(x) for x in budget.split("/"))
    cfg = CategoricalCEMConfig(samples=n, elites=k, iterations=it)
    fn(model, s1[:1], goal[:1], horizon, NUM_ACTIONS, cfg, seeds[:1])  # warm up
    cpu = 0.0
    for _ in range(repeats):
        c0 = time.process_time()
        res = fn(model, s1, goal, horizon, NUM_ACTIONS, cfg, seeds)
        cpu += time.process_time() - c0
    print(json.dumps({"episodes_per_cpu_s": episodes * repeats / cpu,
                      "actions": res.actions.tolist()}))  # fmt: skip


def allocator_compare(args, budgets: list[str], horizons: list[int]) -> dict:
    """The ``allocator`` entry (module docstring): three child processes per case, their
    order rotated over ``--compare-repeats`` rounds so that load drifts hit all alike."""
    variants = {"today_default": ("today", False), "new_default": ("new", False),
                "new_tuned": ("new", True)}  # fmt: skip
    out: dict = {}
    for preset in args.compare_presets:
        for budget in budgets:
            for h in horizons:
                rates = {v: [] for v in variants}
                plans = {}
                names = list(variants)
                for r in range(args.compare_repeats):
                    for name in names[r % 3 :] + names[: r % 3]:
                        planner, tuned = variants[name]
                        cmd = [sys.executable, __file__, "--plan-child", planner, preset,
                               budget, str(h), str(args.compare_episodes), "1",
                               "tuned" if tuned else "default", "--geometry", args.geometry,
                               "--threads", str(args.threads)]  # fmt: skip
                        done = subprocess.run(cmd, check=True, capture_output=True, text=True)
                        line = json.loads(done.stdout.strip().splitlines()[-1])
                        rates[name].append(line["episodes_per_cpu_s"])
                        plans[name] = line["actions"]
                entry = {
                    name: {"episodes_per_cpu_s": len(v) / sum(1 / x for x in v), "runs": v}
                    for name, v in rates.items()
                }  # harmonic mean = total episodes over total CPU time
                rate = {name: e["episodes_per_cpu_s"] for name, e in entry.items()}
                entry["allocator_ratio"] = rate["new_tuned"] / rate["new_default"]
                entry["before_after_ratio"] = rate["new_tuned"] / rate["today_default"]
                entry["plans_equal_tuned_default"] = plans["new_tuned"] == plans["new_default"]
                out[f"{preset} {budget} T{h}"] = entry
                line = {"allocator": f"{preset} {budget} T{h}",
                        **{k: v for k, v in entry.items() if "ratio" in k}}  # fmt: skip
                print(json.dumps(line), file=sys.stderr, flush=True)
    return {"episodes": args.compare_episodes, "rounds": args.compare_repeats, "runs": out}


def add_flop_bounds(report: dict) -> None:
    """``flop_bound_before_after`` per allocator entry: the before → after ratio if the current
    planner did nothing but its matmuls, at the run's best GEMM rate (``matmul.best``):
    (best / FLOPs per episode of the current planner) / today's rate at glibc's defaults. The
    sequences scored (and so the FLOPs) are fixed by the equal-plans requirement; attention,
    GELU, LayerNorm and the tree's bookkeeping are real work, so the reachable ratio is lower."""
    best = report["matmul"]["best"]
    for key, entry in report["allocator"]["runs"].items():
        preset, budget, horizon = key.split()
        side = report["today_vs_new"].get(preset, {}).get("runs", {}).get(f"{budget} {horizon}")
        if side is None:
            continue
        limit = best / side["new"]["flops_per_episode"]
        entry["flop_bound_before_after"] = limit / entry["today_default"]["episodes_per_cpu_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--geometry", default="hyperbolic", choices=["hyperbolic", "euclidean"])
    parser.add_argument("--episodes", type=int, default=8, help="episodes of the optimised runs")
    parser.add_argument("--reference-episodes", type=int, default=2)
    parser.add_argument("--horizons", type=int, nargs="+", default=[3, 6])
    parser.add_argument("--max-batch", type=int, default=4096)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--quick", action="store_true", help="fewer episodes, no growth sweep")
    parser.add_argument("--compare-presets", nargs="*", default=["tiny", "small"])
    parser.add_argument("--compare-episodes", type=int, default=4)
    parser.add_argument("--compare-repeats", type=int, default=2)
    parser.add_argument("--compare-horizons", type=int, nargs="+", default=[3, 4, 5, 6])
    parser.add_argument(
        "--compare-budgets", nargs="+", default=["200/25/5", "800/80/10"], help="N/K/I each"
    )
    parser.add_argument(
        "--allocator-budgets", nargs="*", default=["200/25/5", "800/80/10"],
        help="N/K/I budgets of the allocator entry (none: skip it)",
    )  # fmt: skip
    parser.add_argument("--allocator-horizons", type=int, nargs="+", default=[3, 6])
    parser.add_argument("--side-by-side-only", action="store_true")
    parser.add_argument("--memory-child", type=int, nargs=3, help=argparse.SUPPRESS)
    parser.add_argument("--plan-child", nargs=7, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.plan_child:
        torch.set_num_threads(args.threads)
        planner, preset, budget, h, e, r, alloc = args.plan_child
        plan_child(planner, preset, args.geometry, budget, int(h), int(e), int(r), alloc == "tuned")
        return
    from geoworld_cli.run.allocator import tune_allocator

    tune_allocator()  # as every geoworld stage does (run/allocator.py)
    if args.memory_child:
        torch.set_num_threads(args.threads)
        memory_child(*args.memory_child, args.preset, args.geometry)
        return
    torch.set_num_threads(args.threads)
    if args.quick:
        args.episodes, args.reference_episodes = 2, 1
        args.compare_episodes, args.compare_repeats, args.compare_horizons = 1, 1, [3]

    model = make_model(args.preset, args.geometry)
    reference = ReferenceModel(model)
    paper = dict(samples=800, elites=80, iterations=10)
    fast = CategoricalCEMConfig(**paper, max_batch=args.max_batch, sharing="tree")
    fast_bf16 = CategoricalCEMConfig(**paper, max_batch=args.max_batch, precision="bfloat16")
    flat = CategoricalCEMConfig(**paper, max_batch=args.max_batch, sharing="none")
    ref_cfg = CategoricalCEMConfig(**paper, max_batch=paper["samples"], sharing="none")
    chain = random_prior()
    proposals = {
        "prior_cost": chain.cost,
        "prior_weight": 0.1,
        "proposal": chain.sample,
        "proposal_fraction": 0.9,
    }
    mm = matmul_flops(bfloat16=not args.side_by_side_only)
    report: dict = {
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpu": platform.processor() or platform.machine(),
            "load_average": os.getloadavg(),
        },
        "model": {
            "preset": args.preset,
            "geometry": args.geometry,
            "num_actions": NUM_ACTIONS,
            "parameters": sum(p.numel() for p in model.predictor.parameters()),
        },
        "budget": paper,
        "matmul": mm,
        "today_vs_new": {
            p: side_by_side(
                p,
                args.geometry,
                args.compare_episodes,
                args.compare_repeats,
                args.compare_horizons,
                mm,
                [tuple(int(x) for x in b.split("/")) for b in args.compare_budgets],
            )
            for p in args.compare_presets
        },
        "cem": {},
    }
    if args.allocator_budgets:
        report["allocator"] = allocator_compare(
            args, args.allocator_budgets, args.allocator_horizons
        )
        add_flop_bounds(report)
    if args.side_by_side_only:
        print(json.dumps(report, indent=2, default=float))
        return
    for h in args.horizons:
        entry = {
            "optimised": measure(model, h, args.episodes, fast),
            "optimised_bfloat16": measure(model, h, args.episodes, fast_bf16),
            "optimised_prior_proposals": measure(model, h, args.episodes, fast, **proposals),
            "kv_cache_only": measure(model, h, args.episodes, flat),
            "reference": measure(
                reference, h, args.reference_episodes, ref_cfg, one_at_a_time=True
            ),
        }
        k = args.reference_episodes
        ref_actions = entry["reference"]["_actions"]
        for name, v in entry.items():
            peak = mm["best_bfloat16"] if name.endswith("bfloat16") else mm["best"]
            v["fraction_of_matmul_peak"] = v["flops_per_cpu_s"] / peak
            v["mean_energy"] = float(v.pop("_energy")[:k].mean())
        opt_actions = entry["optimised"].pop("_actions")[:k]
        for v in entry.values():
            v.pop("_actions", None)
        ref = entry["reference"]
        names = ("optimised", "optimised_bfloat16", "kv_cache_only")
        entry["speedup_vs_reference"] = {
            n: entry[n]["episodes_per_cpu_s"] / ref["episodes_per_cpu_s"] for n in names
        }
        entry["speedup_vs_reference_wall"] = {
            n: entry[n]["episodes_per_s"] / ref["episodes_per_s"] for n in names
        }
        entry["plans_equal_reference"] = float((opt_actions == ref_actions).all(1).float().mean())
        entry["proposals_cost_ratio"] = (
            entry["optimised"]["episodes_per_cpu_s"]
            / entry["optimised_prior_proposals"]["episodes_per_cpu_s"]
        )
        report["cem"][f"T{h}"] = entry
        print(f"T={h}: {json.dumps(entry['speedup_vs_reference'])}", file=sys.stderr)

    if not args.quick:
        growth: dict = {"vs_T": {}, "vs_N": {}}
        for h in (1, 2, 3, 4, 6):
            m = measure(model, h, 2, fast, flops=False)
            growth["vs_T"][str(h)] = round(m["cpu_s"] / m["episodes"], 3)
        for n in (100, 200, 400, 800):
            cfg = CategoricalCEMConfig(samples=n, elites=n // 10, iterations=10)
            m = measure(model, 3, 2, cfg, flops=False)
            growth["vs_N"][str(n)] = round(m["cpu_s"] / m["episodes"], 3)
        growth["unit"] = "CPU seconds per episode (optimised planner, 2 episodes)"
        report["growth"] = growth
        mem = {}
        for h in (3, 6):
            for mb in (1024, 4096, 16384):
                mem[f"T{h} max_batch={mb}"] = memory(h, mb, 8, args.preset, args.geometry)
        mem["note"] = "fresh process per entry, 8 episodes; peak = VmHWM"
        report["memory"] = mem
    print(json.dumps(report, indent=2, default=float))


if __name__ == "__main__":
    main()
