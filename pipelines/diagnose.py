"""Diagnose a world-model checkpoint: model errors against search errors (docs/RESULTS.md).

    python pipelines/diagnose.py CHECKPOINT EXTRACT_DIR [--split val|test] [--episodes 60]
        [--oracle-plans DIR]

Prints one JSON object:

* ``k_step_err`` / ``k_step_nochange`` / ``k_step_rel``: mean distance d(ŝ_{k+1}, s̄_{k+1})
  after k = 1..6 rolled-out ground-truth steps, the same for "nothing changes" (s_1 as the
  prediction), and their ratio (1 = no better than predicting no change), on the split's T=6
  episodes.
* ``next_rank_top1`` / ``next_rank_mean``: with the true history teacher-forced, the rank of the
  true action's predicted next state among all actions' predictions, by distance to the true
  next state (steps 1..3 of the T=6 episodes).
* On a fixed random subset of T=3 episodes: ``exh_sr`` (exhaustive argmin of the energy over
  all A^3 sequences: the SR of a perfect search), ``cem_sr`` and ``cem_found_min`` (CEM at the
  demo budget 200/25/5, and how often it reaches the exhaustive minimum: the search gap),
  ``exh_task_sr`` (exhaustive within the task's steps).
* With ``--oracle-plans`` (a ``plans/oracle_task-none-T<h>[-val]`` folder): ``indifferent_bound``
  = E[1/n] over episodes, n = the number of sequences that truly reach the goal: the SR of a
  *perfect* model that is indifferent between them (terminal energy alone cannot prefer one).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from geoworld_cli.data.features import FeatureStore
from geoworld_cli.planning.cem import CategoricalCEMConfig, CEMPlanner
from geoworld_cli.planning.episodes import episodes_for, task_vocabulary
from geoworld_cli.planning.exhaustive import ExhaustivePlanner
from geoworld_cli.planning.models import ModelStates, load_model
from geoworld_cli.planning.types import task_mask
from geoworld_cli.training.data import validation_view


def rollout_errors(model, x: torch.Tensor, acts: torch.Tensor) -> dict:
    g = model.geometry
    s1, tg = model.encode(x[:, 0]), model.encode_target(x[:, 1:])
    err = g.dist(model.rollout(s1, acts), tg).mean(0)
    base = g.dist(s1[:, None], tg).mean(0)
    return {
        "k_step_err": [round(float(v), 4) for v in err],
        "k_step_nochange": [round(float(v), 4) for v in base],
        "k_step_rel": [round(float(a / b), 3) for a, b in zip(err, base, strict=True)],
    }


def next_state_ranks(model, x: torch.Tensor, acts: torch.Tensor, steps: int = 3) -> dict:
    g, num = model.geometry, model.config.num_actions
    online, tg = model.encode(x[:, :-1]), model.encode_target(x[:, 1:])
    ranks = []
    for t in range(steps):
        e = online.shape[0]
        hist = online[:, None, : t + 1].expand(e, num, t + 1, -1).reshape(e * num, t + 1, -1)
        a = acts[:, None, : t + 1].expand(e, num, t + 1).clone()
        a[:, :, t] = torch.arange(num)[None]
        pred = model.step_all(hist, a.reshape(e * num, t + 1))[:, -1].reshape(e, num, -1)
        d = g.dist(pred, tg[:, t][:, None])
        ranks.append((d < d.gather(1, acts[:, t][:, None])).sum(1).float())
    r = torch.cat(ranks)
    return {
        "next_rank_top1": round(float((r == 0).float().mean()), 4),
        "next_rank_mean": round(float(r.mean() + 1), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("extract", type=Path)
    ap.add_argument("--split", default="val", choices=("val", "test"))
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--oracle-plans", type=Path)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.checkpoint, torch.device("cpu"))
    store = FeatureStore.open(args.extract)
    ds = store.dataset()
    if args.split == "val":
        ds, _ = validation_view(ds, 0.1, 0)
    num = len(ds.vocabulary)
    states = ModelStates(model, store, torch.device("cpu"))
    out: dict = {"checkpoint": str(args.checkpoint), "c": model.curvature, "split": args.split}
    with torch.no_grad():
        eps6, _ = episodes_for(store, ds, 6, "pdpp", args.split)
        x = torch.from_numpy(np.ascontiguousarray(store.episode_states(eps6))).float()
        acts = torch.tensor([list(e.actions) for e in eps6])
        out.update(rollout_errors(model, x, acts))
        out.update(next_state_ranks(model, x, acts))
        eps3, _ = episodes_for(store, ds, 3, "pdpp", args.split)
        rng = np.random.default_rng(0)
        pick = rng.choice(len(eps3), min(args.episodes, len(eps3)), replace=False)
        sub = [eps3[i] for i in sorted(pick)]
        gt = torch.tensor([list(e.actions) for e in sub])
        t0 = time.time()
        ex = ExhaustivePlanner(model, states, num, 4096, 10**7, None).plan(sub)
        out["exh_s"] = round(time.time() - t0, 1)
        out["episodes"] = len(sub)
        out["exh_sr"] = round(float((ex.actions == gt).all(1).float().mean()), 4)
        cfg = CategoricalCEMConfig(samples=200, elites=25, iterations=5)
        cem = CEMPlanner(model, states, num, cfg, 0, None, None, 0.0).plan(sub)
        out["cem_sr"] = round(float((cem.actions == gt).all(1).float().mean()), 4)
        out["cem_found_min"] = round(float((cem.energy <= ex.energy + 1e-6).float().mean()), 4)
        voc = task_vocabulary(ds)

        def mask(episodes):
            return task_mask([e.task_id for e in episodes], lambda t: voc[t], num)

        ext = ExhaustivePlanner(model, states, num, 4096, 10**7, mask).plan(sub)
        out["exh_task_sr"] = round(float((ext.actions == gt).all(1).float().mean()), 4)
    if args.oracle_plans is not None:
        import pyarrow.parquet as pq

        n = np.asarray(pq.read_table(args.oracle_plans / "plans.parquet")["valid_sequences"])
        out["indifferent_bound"] = round(float(np.where(n > 0, 1 / np.maximum(n, 1), 0).mean()), 4)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
