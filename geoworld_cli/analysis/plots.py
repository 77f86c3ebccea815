"""Matplotlib figures of the analysis stage, written atomically as PNG.

matplotlib is imported inside each function and used through ``Figure`` + the Agg canvas
(never ``pyplot``), so importing this module is cheap and no global backend state is touched.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from geoworld_cli.run.atomic import atomic_path

DPI = 110


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _title(ax_or_fig, what: str, source: str | None) -> None:
    """Title = what the plot shows, and (second line, small) where its data is."""
    text = what if not source else f"{what}\ndata: {source}"
    if hasattr(ax_or_fig, "set_title"):
        ax_or_fig.set_title(text, fontsize=9)
    else:
        ax_or_fig.suptitle(text, fontsize=9)


def _legend_outside(ax) -> None:
    """The legend right of the axes, so it never covers a line."""
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def plot_landscapes(
    panels: list[dict[str, Any]], path: Path, title: str, source: str | None = None
) -> Path:
    """Surface (top row) and contour (bottom row), one column per panel, side by side.

    Each panel: ``title``, ``coords`` (G,) grid values (α and β share them), ``grid`` (G, G)
    energies indexed [α, β], ``goal`` (α, β) of the goal, ``zlabel``.
    """
    n = len(panels)
    fig = _figure(5.0 * n, 8.5)
    _title(fig, title, source)
    for k, panel in enumerate(panels):
        coords = np.asarray(panel["coords"], dtype=float)
        z = np.asarray(panel["grid"], dtype=float)
        alpha, beta = np.meshgrid(coords, coords, indexing="ij")
        ax = fig.add_subplot(2, n, k + 1, projection="3d")
        ax.plot_surface(alpha, beta, z, cmap="viridis", linewidth=0, antialiased=True)
        ax.set_xlabel("α (along u1, to goal)")
        ax.set_ylabel("β (along u2)")
        ax.set_zlabel(panel.get("zlabel", "energy"))
        ax.set_title(panel["title"])
        ax2 = fig.add_subplot(2, n, n + k + 1)
        cs = ax2.contourf(alpha, beta, z, levels=20, cmap="viridis")
        ax2.contour(alpha, beta, z, levels=10, colors="k", linewidths=0.4)
        fig.colorbar(cs, ax=ax2, shrink=0.85)
        ga, gb = panel["goal"]
        ax2.plot([0.0], [0.0], marker="o", color="white", markeredgecolor="k", label="start s")
        ax2.plot([ga], [gb], marker="*", markersize=12, color="red", label="goal")
        ax2.set_xlabel("α")
        ax2.set_ylabel("β")
        ax2.set_aspect("equal")
        ax2.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_delta_histogram(
    entries: list[dict[str, Any]], path: Path, source: str | None = None
) -> Path:
    """Overlaid histograms of δ_rel over subsets; each entry: ``label``, ``values``, ``mean``.
    Counts are integers, so the count axis has integer ticks."""
    from matplotlib.ticker import MaxNLocator

    fig = _figure(8.0, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    all_values = np.concatenate([np.asarray(e["values"], dtype=float) for e in entries])
    lo, hi = float(all_values.min()), float(all_values.max())
    pad = max(1e-3, 0.05 * (hi - lo))
    bins = np.linspace(lo - pad, hi + pad, 25)
    for k, e in enumerate(entries):
        colour = f"C{k}"
        ax.hist(e["values"], bins=bins, alpha=0.55, color=colour, label=e["label"])
        ax.axvline(e["mean"], color=colour, linestyle="--", linewidth=1.2)
    ax.set_xlabel("relative Gromov δ  (2δ / diam; 0 = tree-like)")
    ax.set_ylabel("subsets (count)")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    _title(ax, "δ-hyperbolicity of latent states and features (dashed: means)", source)
    _legend_outside(ax)
    return _save(fig, path)


def plot_curvature(series: list[dict[str, Any]], path: Path, source: str | None = None) -> Path:
    """c against the global step; each series: ``label`` and ``phases`` (curvature_series)."""
    fig = _figure(8.0, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    styles = {"sft": "-", "grl": "--"}
    for k, s in enumerate(series):
        for phase in s["phases"]:
            if not phase["steps"]:
                continue
            ax.plot(
                phase["steps"],
                phase["c"],
                styles.get(phase["phase"], ":"),
                color=f"C{k}",
                label=f"{s['label']} {phase['phase'].upper()}",
            )
            if phase["phase"] == "grl" and phase["step_offset"]:
                ax.axvline(phase["step_offset"], color="grey", linewidth=0.6, linestyle=":")
    ax.set_xlabel("global step (SFT, then GRL)")
    ax.set_ylabel("curvature c")
    _title(ax, "curvature c during training (SFT, then GRL)", source)
    _legend_outside(ax)
    return _save(fig, path)


def plot_sr_vs_horizon(rows: list[dict[str, Any]], path: Path, source: str | None = None) -> Path:
    """SR (percent) against the horizon T; each row: ``label`` and ``sr`` {horizon: SR}.

    Series that coincide (e.g. several at 0) stay visible: each has its own marker and a small
    horizontal offset, and the legend sits outside the axes.
    """
    fig = _figure(8.5, 4.2)
    ax = fig.add_subplot(1, 1, 1)
    horizons = sorted({int(h) for r in rows for h in r["sr"]})
    markers = "osD^vPX*"
    width = 0.25  # total horizontal spread of the offsets, in horizon units
    for k, r in enumerate(rows):
        hs = sorted(int(h) for h in r["sr"])
        shift = (k - (len(rows) - 1) / 2) * width / max(len(rows) - 1, 1)
        ax.plot(
            [h + shift for h in hs],
            [r["sr"][str(h)] for h in hs],
            marker=markers[k % len(markers)],
            linestyle="-" if k < 10 else "--",
            color=f"C{k % 10}",
            alpha=0.85,
            label=r["label"],
        )
    ax.set_xticks(horizons)
    ax.set_xlabel("horizon T (points offset sideways so that equal values show)")
    ax.set_ylabel("SR (%)")
    ax.set_ylim(bottom=-2)
    _title(ax, "success rate versus horizon", source)
    _legend_outside(ax)
    return _save(fig, path)
