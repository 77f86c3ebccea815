"""SR difference (hyperbolic − Euclidean) against the relative Gromov δ of the true states.

One point per hierarchy level: the level's world (for its δ) and its ``geoworld evaluate``
``results.json`` (for the difference)::

    python pipelines/hierarchy_plot.py OUT.png \\
        runs/hierarchy/L0/data=runs/hierarchy/L0/eval-val/results.json \\
        runs/hierarchy/L1/data=runs/hierarchy/L1/eval-val/results.json ...

The left side of a point is a ``geoworld synth`` folder (its relative δ is read from
world.json, or computed as ``geoworld synth`` does) or a number (the relative δ itself). Every
default comparison of a results.json (``"default": true``: the automatic hyperbolic −
Euclidean pairs, one per horizon and pair of rows) is one series, drawn with a 95 % interval
as an error bar; a series is named ``A − B, T=h``. ``--interval`` picks it: ``seeds`` the
seed-level interval (training seeds as a random sample, ``evaluation/seed_level.py``; needs
paired seeds), ``episodes`` the paired bootstrap over episodes (the models held fixed), ``auto``
(default) the seed-level one where the comparison has it, else the bootstrap. Prints the points
as JSON (``{"points": [{"series", "a", "b", "horizon", "relative_delta", "diff", "ci",
"interval", "ci_episodes", "ci_seeds", "episodes", "results"}]}``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def relative_delta(source: str) -> float:
    """A number as given, else the relative δ of the synth folder ``source``."""
    try:
        return float(source)
    except ValueError:
        pass
    from geoworld_cli.world.state_graph import dataset_state_graph

    report = dataset_state_graph(source)
    if report is None:
        raise SystemExit(f"{source}: not a procedural geoworld synth folder (no world.json)")
    return float(report["relative_delta"])


INTERVALS = ("auto", "seeds", "episodes")


def read_points(spec: str, metric: str = "sr", interval: str = "auto") -> list[dict]:
    """The default comparisons of one ``DATA=RESULTS_JSON`` spec as plot points, each with the
    ``interval`` to draw (module docstring)."""
    if interval not in INTERVALS:
        raise SystemExit(f"interval must be one of {', '.join(INTERVALS)}, got {interval!r}")
    data, sep, results = spec.rpartition("=")
    if not sep or not data or not results:
        raise SystemExit(f"bad point {spec!r}: expected DATA=RESULTS_JSON")
    doc = json.loads(Path(results).read_text(encoding="utf-8"))
    delta = relative_delta(data)
    points = []
    for c in doc.get("comparisons", []):
        if not c.get("default") or metric not in c.get("metrics", {}):
            continue
        m = c["metrics"][metric]
        ci_episodes = [float(m["ci"][0]), float(m["ci"][1])]
        seeds = m.get("seed_level")
        ci_seeds = [float(seeds["ci"][0]), float(seeds["ci"][1])] if seeds else None
        if interval == "seeds" and ci_seeds is None:
            raise SystemExit(
                f"{results}: {c['a']} − {c['b']} at T={c['horizon']} has no seed-level "
                "interval (it needs at least 2 paired seeds per row); use --interval episodes"
            )
        use_seeds = ci_seeds is not None and interval != "episodes"
        points.append(
            {
                "series": f"{c['a']} − {c['b']}, T={c['horizon']}",
                "a": c["a"],
                "b": c["b"],
                "horizon": int(c["horizon"]),
                "relative_delta": delta,
                "diff": float(m["diff"]),
                "ci": ci_seeds if use_seeds else ci_episodes,
                "interval": "seeds" if use_seeds else "episodes",
                "ci_episodes": ci_episodes,
                "ci_seeds": ci_seeds,
                "episodes": c.get("episodes"),
                "results": results,
            }
        )
    if not points:
        raise SystemExit(f"{results}: no default (hyperbolic − Euclidean) comparison of {metric}")
    return points


def draw(points: list[dict], out: Path, metric: str = "sr", title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = list(dict.fromkeys(p["series"] for p in points))
    fig, ax = plt.subplots(figsize=(5.2, 3.6 + 0.18 * len(series)))
    width = max((p["relative_delta"] for p in points), default=1.0) or 1.0
    for k, name in enumerate(series):
        pts = sorted((p for p in points if p["series"] == name), key=lambda p: p["relative_delta"])
        shift = (k - (len(series) - 1) / 2) * 0.012 * width  # keep error bars apart
        xs = [p["relative_delta"] + shift for p in pts]
        ys = [p["diff"] for p in pts]
        err = [[p["diff"] - p["ci"][0] for p in pts], [p["ci"][1] - p["diff"] for p in pts]]
        ax.errorbar(xs, ys, yerr=err, fmt="o-", capsize=3, label=name)
    ax.axhline(0.0, color="grey", linewidth=0.8)
    ax.set_xlabel("relative Gromov δ of the true states (2δ / diam)")
    kinds = {p["interval"] for p in points}
    what = {
        frozenset({"seeds"}): "95 % seed-level interval",
        frozenset({"episodes"}): "95 % paired bootstrap",
    }.get(frozenset(kinds), "95 %: seed-level where paired seeds, else bootstrap")
    ax.set_ylabel(f"{metric.upper()} hyperbolic − Euclidean\n(points, {what})")
    ax.set_title(title or "SR difference against δ of the true states", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2))  # below: no overlap
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="PNG to write")
    ap.add_argument("points", nargs="+", help="DATA=RESULTS_JSON per hierarchy level")
    ap.add_argument("--metric", default="sr", choices=["sr", "macc", "miou"])
    ap.add_argument("--title", default="")
    ap.add_argument(
        "--interval",
        default="auto",
        choices=INTERVALS,
        help="error bars: seed-level (seeds), paired bootstrap over episodes (episodes), or the "
        "seed-level one where available (auto)",
    )
    args = ap.parse_args(argv)
    points = [p for spec in args.points for p in read_points(spec, args.metric, args.interval)]
    draw(points, args.out, args.metric, args.title)
    json.dump({"points": points, "figure": str(args.out)}, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
