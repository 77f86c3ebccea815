"""Paired bootstrap intervals and seed aggregation in ``geoworld evaluate``.

The bootstrap is checked against independent computations: the normal approximation for many
episodes, exact enumeration of every resample on a tiny case, and a zero difference.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from test_report import CASE, write_plan  # the plan stage's exact format
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.evaluation.bootstrap import (
    bootstrap_means,
    compare_tables,
    paired_bootstrap,
)
from geoworld_cli.evaluation.gather import PlanTable
from geoworld_cli.evaluation.report import build_report, render_markdown
from geoworld_cli.run import RunDir, execute_stage

runner = CliRunner()


def test_large_n_matches_the_normal_approximation():
    rng = np.random.default_rng(1)
    n = 4000
    a = (rng.random(n) < 0.35).astype(float) * 100  # success of method A, percent
    b = (rng.random(n) < 0.30).astype(float) * 100
    d = a - b
    res = paired_bootstrap(d, resamples=10_000, seed=0)
    half = 1.96 * d.std(ddof=1) / np.sqrt(n)
    assert res["diff"] == pytest.approx(d.mean())
    lo, hi = res["ci"]
    assert lo == pytest.approx(d.mean() - half, abs=0.06 * half)
    assert hi == pytest.approx(d.mean() + half, abs=0.06 * half)


def test_tiny_case_matches_exact_enumeration():
    d = np.array([0.0, 1.0, 2.0, 6.0])
    n = len(d)
    means = np.array([d[list(i)].mean() for i in itertools.product(range(n), repeat=n)])
    atoms, counts = np.unique(means, return_counts=True)
    prob = counts / counts.sum()
    cdf = np.cumsum(prob)
    # the exact 2.5 % / 97.5 % quantiles, and a margin so that sampling cannot cross an atom
    q_lo = atoms[np.searchsorted(cdf, 0.025)]
    q_hi = atoms[np.searchsorted(cdf, 0.975)]
    assert np.min(np.abs(cdf - 0.025)) > 0.005 and np.min(np.abs(cdf - 0.975)) > 0.005
    stats = bootstrap_means(d, resamples=10_000, seed=3)
    assert paired_bootstrap(d, resamples=10_000, seed=3)["ci"] == [q_lo, q_hi]
    # the resampled distribution matches the exact one atom by atom (4 sigma)
    freq = np.array([(stats == x).mean() for x in atoms])
    assert np.all(np.abs(freq - prob) <= 4 * np.sqrt(prob * (1 - prob) / len(stats)) + 1e-12)


def test_zero_difference_gives_zero_interval_and_the_seed_is_reproducible():
    assert paired_bootstrap(np.zeros(50))["ci"] == [0.0, 0.0]
    d = np.random.default_rng(0).normal(size=30)
    assert paired_bootstrap(d, seed=7) == paired_bootstrap(d, seed=7)
    assert paired_bootstrap(d, seed=7) != paired_bootstrap(d, seed=8)


def _table(ids, pred, gt) -> PlanTable:
    n = len(ids)
    return PlanTable(
        list(ids), ["t"] * n, np.array(pred), np.array(gt), np.full(n, np.nan), np.full(n, np.nan)
    )


def test_compare_pairs_by_episode_id_and_averages_seeds():
    gt = [[1, 2], [3, 4], [5, 6], [7, 8]]
    # A, two seeds; the second lists its episodes in another order and lacks "e3".
    a1 = _table(["e0", "e1", "e2", "e3"], [[1, 2], [3, 0], [5, 6], [0, 0]], gt)
    a2 = _table(["e2", "e1", "e0"], [[5, 6], [3, 4], [1, 2]], [gt[2], gt[1], gt[0]])
    b = _table(["e0", "e1", "e2", "e3"], [[1, 2], [0, 0], [0, 6], [7, 8]], gt)
    res = compare_tables([a1, a2], [b], "sequence", "micro", None, resamples=2000)
    assert res["episodes"] == 3 and res["seeds_a"] == 2 and res["seeds_b"] == 1
    # common e0, e1, e2: success A = seed means (1, 0.5, 1), B = (1, 0, 0) -> diff (0, .5, 1)
    assert res["metrics"]["sr"]["diff"] == pytest.approx(100 * 1.5 / 3)
    # step accuracy A: e0 1, e1 (0.5 + 1)/2, e2 1; B: 1, 0, 0.5 -> diff 0, .75, .5
    assert res["metrics"]["macc"]["diff"] == pytest.approx(100 * 1.25 / 3)
    lo, hi = res["metrics"]["sr"]["ci"]
    assert 0.0 <= lo <= res["metrics"]["sr"]["diff"] <= hi <= 100.0
    # a convention that is not a per-episode mean is recomputed per resample; for the
    # sequence IoU both routes must agree exactly (same draws)
    per_episode = compare_tables([a1], [b], "sequence", "micro", None, resamples=500)
    cumul = compare_tables([a1], [b], "cumulative", "micro", None, resamples=500)
    assert per_episode["metrics"]["sr"] == cumul["metrics"]["sr"]
    assert cumul["metrics"]["miou"]["ci"][0] <= cumul["metrics"]["miou"]["diff"]


# ----------------------------------------------------------------------- seed aggregation
def _model_run(root, name, geometry, seed, lam=0.5):
    run = RunDir(root / name)
    sft = {"geometry": geometry, "lam": lam, "seed": seed, "device": "cpu"}
    execute_stage(run, "sft", sft, {}, lambda ctx: {})
    return run


def _flip(rows, k):
    """CASE with the first ``k`` successes made failures (other episodes unchanged)."""
    out = []
    for r in rows:
        pred = list(r[2])
        if k > 0 and pred == r[3]:
            pred[0] = 0
            k -= 1
        out.append((r[0], r[1], pred, r[3], r[4], r[5]))
    return out


def _perfect(rows):
    return [(r[0], r[1], list(r[3]), r[3], 0.0, 0.0) for r in rows]


def test_seeds_are_aggregated_and_hyperbolic_minus_euclidean_is_compared(tmp_path):
    runs = []
    for seed in (0, 1):
        hyp = _model_run(tmp_path, f"hyp-s{seed}", "hyperbolic", seed)
        write_plan(hyp, "cem", "sft", 3, _perfect(CASE) if seed == 0 else CASE)
        euc = _model_run(tmp_path, f"euc-s{seed}", "euclidean", seed)
        write_plan(euc, "cem", "sft", 3, CASE)
        runs += [hyp, euc]
    report = build_report(runs, resamples=1000)
    rows = {r["label"]: r for r in report["rows"]}
    assert set(rows) == {"GeoWorld SFT", "Euclidean SFT"}
    g = rows["GeoWorld SFT"]
    assert g["seeds"] == 2 and [s["sft.seed"] for s in g["seed_values"]] == [0, 1]
    m = g["horizons"]["3"]
    # seed 0 perfect (100), seed 1 CASE (SR 20): mean 60, sample std 56.57
    assert m["sr"] == pytest.approx(60.0) and m["sr_std"] == pytest.approx(
        np.std([100, 20], ddof=1)
    )
    assert m["per_seed"]["sr"] == [100.0, 20.0] and m["episodes"] == 5 and m["seeds"] == 2
    assert report["setting_columns"] == []  # only seeds and geometry differ
    (comp,) = report["comparisons"]
    assert comp["a"] == "GeoWorld SFT" and comp["b"] == "Euclidean SFT" and comp["default"]
    sr = comp["metrics"]["sr"]
    assert sr["diff"] == pytest.approx(40.0)  # (60 - 20)
    assert sr["per_seed"]["n"] == 2 and sr["per_seed"]["values"] == pytest.approx([80.0, 0.0])
    md = render_markdown(report)
    assert "## Paired comparisons (A − B)" in md
    assert "| GeoWorld SFT | Euclidean SFT | 3 | 5 | 2/2 | +40.00 [" in md
    assert "| GeoWorld SFT | 2 | 60.00 ± 56.57 |" in md


def test_an_sft_grl_row_pairs_with_the_sft_row_it_continues(tmp_path):
    """SFT+GRL records a grl seed that the SFT row lacks; the rows still pair seed by seed on
    the seeds both record (sft, plan), so the comparison has per-seed differences and the
    seed-level interval, as GeoWorld − Euclidean of the same seeds does."""
    runs = []
    for seed in (0, 1, 2):
        hyp = _model_run(tmp_path, f"hyp-s{seed}", "hyperbolic", seed)
        execute_stage(hyp, "grl", {"seed": seed, "beta": 0.1}, {}, lambda ctx: {})
        write_plan(hyp, "cem", "sft", 3, _flip(CASE, seed % 2))  # SR 20, 0, 20
        write_plan(hyp, "cem", "grl", 3, _flip(_perfect(CASE), seed))  # SR 100, 80, 60
        euc = _model_run(tmp_path, f"euc-s{seed}", "euclidean", seed)
        write_plan(euc, "cem", "sft", 3, _flip(CASE, 1))  # SR 0
        runs += [hyp, euc]
    report = build_report(runs, resamples=500, compare=[("GeoWorld SFT+GRL", "GeoWorld SFT")])
    grl = {r["label"]: r for r in report["rows"]}["GeoWorld SFT+GRL"]
    assert [s["grl.seed"] for s in grl["seed_values"]] == [0, 1, 2]
    comps = {(c["a"], c["b"]): c["metrics"]["sr"] for c in report["comparisons"]}
    sr = comps[("GeoWorld SFT+GRL", "GeoWorld SFT")]
    assert sr["per_seed"]["values"] == pytest.approx([80.0, 80.0, 40.0])  # paired by seed
    assert sr["seed_level"]["seeds"] == 3
    assert sr["seed_level"]["diff"] == pytest.approx(np.mean([80.0, 80.0, 40.0]))
    hyp_euc = comps[("GeoWorld SFT", "Euclidean SFT")]
    assert hyp_euc["per_seed"]["values"] == pytest.approx([20.0, 0.0, 20.0])


def test_cli_evaluate_out_settings_column_and_compare(tmp_path):
    runs = []
    for lam, k in ((0.25, 0), (0.75, 1)):
        for seed in (0, 1):
            run = _model_run(tmp_path, f"lam{lam}-s{seed}", "hyperbolic", seed, lam)
            write_plan(run, "cem", "sft", 3, _flip(_perfect(CASE), k + seed))
            runs.append(run)
    out = tmp_path / "table"
    args = ["evaluate", *sum((["--run", str(r.root)] for r in runs), []), "--out", str(out)]
    res = runner.invoke(app, [*args, "--compare", "1", "2", "--resamples", "500", "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)["report"]
    assert report["setting_columns"] == ["sft.lam"]
    labels = [r["label"] for r in report["rows"]]
    assert labels == ["GeoWorld SFT [sft.lam=0.25]", "GeoWorld SFT [sft.lam=0.75]"]
    assert [r["settings"]["sft.lam"] for r in report["rows"]] == [0.25, 0.75]
    assert [r["seeds"] for r in report["rows"]] == [2, 2]
    # λ 0.25: seeds flip 0 and 1 of 5 successes -> SR 100, 80; λ 0.75: 1 and 2 -> 80, 60
    assert [r["horizons"]["3"]["sr"] for r in report["rows"]] == pytest.approx([90.0, 70.0])
    (comp,) = report["comparisons"]
    assert comp["a"] == labels[0] and not comp["default"]
    assert comp["metrics"]["sr"]["diff"] == pytest.approx(20.0)
    assert (out / "results.md").is_file() and not runs[0].path("eval", "results.md").exists()
    assert runs[0].stage_state("evaluate") == ("up to date", "")
    res = runner.invoke(app, args)  # human output: a λ column and n
    assert res.exit_code == 0, res.output
    assert "sft.lam" in res.output and "±14.14" in res.output and "90.00" in res.output
    res = runner.invoke(app, [*args, "--compare", "GeoWorld", "2"])
    assert res.exit_code == 2 and "no row has this label" in res.output


def test_cli_compare_repeats_and_every_pair_is_reported(tmp_path):
    runs = []
    for lam, k in ((0.25, 0), (0.75, 1)):
        run = _model_run(tmp_path, f"lam{lam}", "hyperbolic", 0, lam)
        write_plan(run, "cem", "sft", 3, _flip(_perfect(CASE), k))
        runs.append(run)
    args = ["evaluate", *sum((["--run", str(r.root)] for r in runs), []), "--resamples", "500"]
    res = runner.invoke(app, [*args, "--compare", "1", "2", "--compare", "2", "1", "--json"])
    assert res.exit_code == 0, res.output
    comps = json.loads(res.stdout)["report"]["comparisons"]
    labels = ["GeoWorld SFT [sft.lam=0.25]", "GeoWorld SFT [sft.lam=0.75]"]
    assert [(c["a"], c["b"]) for c in comps] == [tuple(labels), tuple(reversed(labels))]
    # λ 0.25 flips 0 of 5 successes (SR 100), λ 0.75 flips 1 (SR 80): A − B = ±20
    diffs = [c["metrics"]["sr"]["diff"] for c in comps]
    assert diffs == pytest.approx([20.0, -20.0])
    res = runner.invoke(app, [*args, "--compare", "1", "2", "--compare", "2"])
    assert res.exit_code == 2 and "--compare takes two rows" in res.output
    res = runner.invoke(app, [*args, "stray"])
    assert res.exit_code == 2 and "unexpected argument(s) 'stray'" in res.output
