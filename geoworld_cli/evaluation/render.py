"""``results.md``: the main table (settings that differ, seeds, SR / mAcc / mIoU per horizon as
mean ± std over seeds), the paired comparisons, the model-vs-search errors, the per-task tables.
"""

from __future__ import annotations

from typing import Any

from geoworld_cli.evaluation.bounds import render_bounds
from geoworld_cli.evaluation.gather import METRICS


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.2f}"


def _cell(m: dict[str, Any] | None, key: str) -> str:
    if not m:
        return "–"
    std = m.get(f"{key}_std")
    return _fmt(m[key]) if std is None else f"{m[key]:.2f} ± {std:.2f}"


def _signed(value: float) -> str:
    return f"{value:+.2f}"


def _difference(res: dict[str, Any] | None) -> str:
    if res is None:
        return "–"
    lo, hi = res["ci"]
    text = f"{_signed(res['diff'])} [{_signed(lo)}, {_signed(hi)}]"
    ps = res.get("per_seed")
    if ps and ps["n"] > 1:
        text += f" (per seed {_signed(ps['mean'])} ± {ps['std']:.2f})"
    return text


def render_comparisons(report: dict[str, Any]) -> list[str]:
    """The "Paired comparisons" section (empty when there is none)."""
    comps = report.get("comparisons") or []
    if not comps:
        return []
    b = report.get("bootstrap", {})
    lines = [
        "",
        "## Paired comparisons (A − B)",
        "",
        f"Paired bootstrap over the episodes both rows planned ({b.get('resamples', 0):,} "
        f"resamples of episodes, seed {b.get('seed')}, {100 * b.get('level', 0.95):.0f} % "
        "percentile interval), per-episode values averaged over each row's seeds; "
        '"per seed" = mean ± std of the per-seed differences. Percentage points. "SR ±" = '
        "the smallest SR difference this comparison can detect (the normal half-width of its "
        'interval); "episodes for ±1" = the common episodes a ±1-point SR interval needs at '
        "these seeds / at 10 seeds per row (a row with one seed keeps its seed noise). These "
        'intervals hold the trained models fixed. "ΔSR, seeds random" (paired seeds, at least '
        "2) treats the training seeds as a random sample: a t interval over the per-seed "
        "differences plus the episode part, the one a claim about the method rests on; "
        '"seeds for ±1" = the paired seeds it would need for ±1 at these episodes if the '
        "per-seed spread stayed as measured (– = more episodes needed).",
        "",
        "| A | B | T | episodes | seeds A/B | ΔSR [95 % CI] | ΔmAcc [95 % CI] | ΔmIoU [95 % CI] "
        "| SR ± | episodes for ±1 SR | ΔSR, seeds random [95 % CI] | seeds for ±1 SR |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in comps:
        cells = [c["a"], c["b"], str(c["horizon"]), str(c["episodes"])]
        cells.append(f"{c['seeds_a']}/{c['seeds_b']}")
        cells += [_difference(c["metrics"].get(k)) for k in METRICS]
        sr = c["metrics"].get("sr") or {}
        cells += _power_cells(sr.get("power"))
        cells += _seed_level_cells(sr.get("seed_level"))
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _power_cells(power: dict[str, Any] | None) -> list[str]:
    """The "SR ±" and "episodes for ±1 SR" cells of a comparison (– without a power entry)."""
    if not power:
        return ["–", "–"]
    need = power["episodes_for"]["1"]
    return [f"{power['half_width']:.2f}", f"{need['seeds']:,} / {need['10_seeds']:,}"]


def _seed_level_cells(seed_level: dict[str, Any] | None) -> list[str]:
    """The seed-level interval and the seeds a ±1 interval needs (– without paired seeds)."""
    if not seed_level:
        return ["–", "–"]
    need = seed_level["seeds_for"].get("1")
    return [_difference(seed_level), "–" if need is None else f"{need:,}"]


def render_markdown(report: dict[str, Any]) -> str:
    """results.md: the main table (T=h SR | mAcc | mIoU per horizon), errors, per-task tables."""
    horizons = report["horizons"]
    rows = report["rows"]
    lines = ["# Procedure planning results", ""]
    mode = report["miou_mode"]
    bs = f", batch size {report['batch_size']}" if report.get("batch_size") else ""
    lines.append(
        f"SR, mAcc and mIoU in percent; mIoU = {report['miou_description']} "
        f"(`--miou {mode}`{bs}); mAcc = {report['macc_description']} "
        f"(`--macc {report['macc_mode']}`)."
    )
    lines.append("")
    columns = report.get("setting_columns", [])
    seeded = any(row.get("seeds", 1) > 1 for row in rows)
    header = ["Method", *columns] + (["seeds"] if seeded else [])
    for h in horizons:
        header += [f"T={h} SR", "mAcc", "mIoU"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|---|" + "---|" * len(columns) + "---:|" * (int(seeded) + 3 * len(horizons)))
    for row in rows:
        cells = [row["label"]] + [str(row["settings"].get(c, "–")) for c in columns]
        if seeded:
            cells.append(str(row.get("seeds", 1)))
        for h in horizons:
            m = row["horizons"].get(str(h))
            cells += [_cell(m, k) for k in METRICS]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    if seeded:
        lines.append("Rows with several seeds: mean ± sample std (ddof 1) over the seeds.")
    lines.append("Episodes: " + "; ".join(_episode_note(rows, h) for h in horizons) + ".")
    lines += render_comparisons(report)
    lines += render_bounds(report)

    err_rows = [
        (row["label"], h, e)
        for row in rows
        for h in horizons
        if (e := row["errors"].get(str(h))) is not None
    ]
    if err_rows:
        lines += [
            "",
            "## Model vs search errors",
            "",
            "Over failed episodes with both energies: search error = the ground truth has lower "
            "energy than the plan (the search missed it); model error = the ground truth has "
            "higher energy (the model prefers the wrong plan). Rows planned with a step prior "
            "compare the score their search minimised (energy + prior) instead. Percent of those "
            "episodes.",
            "",
            "| Method | T | failed | with energy | model error | search error | tie |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        for label, h, e in err_rows:
            lines.append(
                f"| {label} | {h} | {e['failures']} | {e['failures_with_energy']} | "
                f"{_fmt(e['model_error'])} | {_fmt(e['search_error'])} | {_fmt(e['tie'])} |"
            )

    lines += ["", "## Per task", "", "| Method | T | task | episodes | SR | mAcc | mIoU |"]
    lines.append("|---|---:|---|---:|---:|---:|---:|")
    for row in rows:
        for h in horizons:
            for task, m in row["per_task"].get(str(h), {}).items():
                cells = [row["label"], str(h), task, str(m["episodes"])]
                cells += [_cell(m, k) for k in METRICS]
                lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _episode_note(rows: list[dict[str, Any]], h: int) -> str:
    counts = {
        row["label"]: row["horizons"][str(h)]["episodes"]
        for row in rows
        if str(h) in row["horizons"]
    }
    distinct = sorted(set(counts.values()))
    if len(distinct) == 1:
        return f"T={h}: {distinct[0]}"
    return f"T={h}: " + ", ".join(f"{label} {n}" for label, n in counts.items())
