"""Scaling curves: SR at one horizon against a training knob, one line per geometry.

Reads the ``summary.json`` of plan stages (any split) and draws one panel per knob::

    python pipelines/scaling_plot.py OUT.png --panel "SFT steps" \\
        hyperbolic:200=RUN_A/plans/cem-sft-T3-val hyperbolic:400=RUN_B/plans/cem-sft-T3-val \\
        euclidean:200=... --panel "videos per task" hyperbolic:25=... ...

Each point is ``GEOMETRY:X=PLAN_FOLDER``; X is a number or a label (a categorical axis, e.g. a
model preset). The SR of a point is the stage's own (``summary.json`` ``metrics.sr``), with a
binomial 95 % interval over its episodes (Wilson), drawn as an error bar. Prints the points as
JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def wilson(successes: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson interval of a proportion, in percent."""
    if n == 0:
        return (0.0, 0.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (100 * (centre - half), 100 * (centre + half))


def read_point(spec: str) -> dict:
    head, _, folder = spec.partition("=")
    geometry, _, x = head.partition(":")
    if not folder or not x:
        raise SystemExit(f"bad point {spec!r}: expected GEOMETRY:X=PLAN_FOLDER")
    summary = json.loads((Path(folder) / "summary.json").read_text())
    sr, n = summary["metrics"]["sr"], int(summary["episodes"])
    low, high = wilson(sr / 100 * n, n)
    return {"geometry": geometry, "x": x, "sr": sr, "episodes": n, "ci": [low, high]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="PNG to write")
    ap.add_argument("--title", default="", help="figure title")
    ap.epilog = "then: --panel NAME POINT... (repeated)"
    args, tokens = ap.parse_known_args(argv)
    panels: list[tuple[str, list[dict]]] = []
    while tokens:
        if tokens[0] != "--panel" or len(tokens) < 2:
            raise SystemExit("expected --panel NAME followed by points")
        name, tokens = tokens[1], tokens[2:]
        points = []
        while tokens and tokens[0] != "--panel":
            points.append(read_point(tokens.pop(0)))
        panels.append((name, points))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, (name, points) in zip(axes[0], panels, strict=True):
        numeric = all(p["x"].replace(".", "", 1).isdigit() for p in points)
        order = sorted({p["x"] for p in points}, key=float if numeric else None)
        if not numeric:  # keep the order the points were given in
            order = list(dict.fromkeys(p["x"] for p in points))
        for geometry, style in (("hyperbolic", "o-"), ("euclidean", "s--")):
            pts = sorted(
                (p for p in points if p["geometry"] == geometry),
                key=lambda p: order.index(p["x"]),
            )
            if not pts:
                continue
            xs = [float(p["x"]) if numeric else order.index(p["x"]) for p in pts]
            ys = [p["sr"] for p in pts]
            err = [[p["sr"] - p["ci"][0] for p in pts], [p["ci"][1] - p["sr"] for p in pts]]
            ax.errorbar(xs, ys, yerr=err, fmt=style, capsize=3, label=geometry)
        if numeric:
            ax.set_xscale("log", base=2)
            ax.set_xticks([float(x) for x in order], order)
        else:
            ax.set_xticks(range(len(order)), order)
        ax.set_xlabel(name)
        ax.set_ylabel("SR (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if args.title:
        fig.suptitle(args.title, fontsize=10)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    json.dump({name: pts for name, pts in panels}, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
