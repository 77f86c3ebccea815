"""One table style for every summary the CLI prints, and the same tables as Markdown.

:func:`summary_table` makes a Rich table in the house style (title left, bold header, light
rules); :func:`results_table` is the SR / mAcc / mIoU table
that ``evaluate`` and ``demo`` print from a report (``evaluation/gather.py`` shape).
"""

from __future__ import annotations

from typing import Any

from rich import box
from rich.table import Table


def summary_table(title: str, caption: str | None = None, show_header: bool = True) -> Table:
    """A Rich table in the house style; ``caption`` only when there is something to say."""
    return Table(
        title=title,
        caption=caption or None,
        box=box.SIMPLE_HEAVY,
        header_style="bold",
        title_justify="left",
        caption_justify="left",
        show_header=show_header,
    )


def fmt_metric(m: dict[str, Any] | None, key: str) -> str:
    """A cell of the results table: "12.34", or "12.34" over "±1.20" for a seed group."""
    if not m or m.get(key) is None:
        return "–"
    std = m.get(f"{key}_std")
    return f"{m[key]:.2f}" if std is None else f"{m[key]:.2f}\n±{std:.2f}"


def results_table(report: dict[str, Any]) -> Table:
    """SR / mAcc / mIoU per horizon, one row per method (seed groups: mean ± std, n seeds),
    with a column for each setting that differs between the rows."""
    from rich.markup import escape

    title = (
        f"procedure planning (percent; mIoU: {report['miou_mode']}, mAcc: {report['macc_mode']})"
    )
    settings = report.get("setting_columns", [])
    seeded = any(row.get("seeds", 1) > 1 for row in report["rows"])
    caption = "mean ± std over training seeds; n = seeds" if seeded else None
    table = summary_table(title, caption)
    table.add_column("method", no_wrap=True)
    for name in settings:
        table.add_column(name, no_wrap=True)
    if seeded:
        table.add_column("n", justify="right")
    for h in report["horizons"]:
        for name in ("SR", "mAcc", "mIoU"):
            table.add_column(f"T={h}\n{name}", justify="right")
    for row in report["rows"]:
        cells = [escape(row["label"])]
        cells += [escape(str(row.get("settings", {}).get(name, "–"))) for name in settings]
        if seeded:
            cells.append(str(row.get("seeds", 1)))
        for h in report["horizons"]:
            m = row["horizons"].get(str(h))
            cells += [fmt_metric(m, k) for k in ("sr", "macc", "miou")]
        table.add_row(*cells)
    return table


def comparison_table(report: dict[str, Any]) -> Table:
    """The paired comparisons: A − B with its bootstrap interval per metric and horizon."""
    from rich.markup import escape

    b = report.get("bootstrap", {})
    seeded = any((c["metrics"].get("sr") or {}).get("seed_level") for c in report["comparisons"])
    caption = (
        f"paired bootstrap over common episodes (models fixed): {b.get('resamples', 0):,} "
        f"resamples, seed {b.get('seed')}, {100 * b.get('level', 0.95):.0f}% percentile interval"
    )
    if seeded:
        caption += "; seeds random: t interval over the per-seed differences + episode part"
    table = summary_table("paired comparisons A − B (percentage points)", caption)
    for name in ("A", "B"):
        table.add_column(name)
    table.add_column("T", justify="right")
    table.add_column("episodes", justify="right")
    for name in ("ΔSR", "ΔmAcc", "ΔmIoU"):
        table.add_column(f"{name}\n[95% CI]", justify="right")
    if seeded:  # training seeds as a random sample (evaluation/seed_level.py)
        table.add_column("ΔSR, seeds random\n[95% CI]", justify="right")
    for c in report["comparisons"]:
        cells = [escape(c["a"]), escape(c["b"]), str(c["horizon"]), str(c["episodes"])]
        cells += [_interval_cell(c["metrics"].get(k)) for k in ("sr", "macc", "miou")]
        if seeded:
            cells.append(_interval_cell((c["metrics"].get("sr") or {}).get("seed_level")))
        table.add_row(*cells)
    return table


def _interval_cell(res: dict[str, Any] | None) -> str:
    """``{"diff", "ci": [lo, hi]}`` as two lines, or – when there is none."""
    if not res:
        return "–"
    lo, hi = res["ci"]
    return f"{res['diff']:+.2f}\n[{lo:+.2f}, {hi:+.2f}]"
