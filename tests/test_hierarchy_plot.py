"""pipelines/hierarchy_plot.py on synthetic inputs: the points it reads from results.json
files (default comparisons only) and worlds (their relative δ), and the figure it writes."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from geoworld_cli.world.presets import make_config
from geoworld_cli.world.procedural import plan_procedural
from geoworld_cli.world.state_graph import state_graph_report

SCRIPT = Path(__file__).resolve().parents[1] / "pipelines" / "hierarchy_plot.py"


def _module():
    spec = importlib.util.spec_from_file_location("hierarchy_plot", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def _results(path: Path, diffs: dict[int, tuple[float, float, float]]) -> Path:
    comps = [
        {
            "a": "GeoWorld SFT",
            "b": "Euclidean SFT",
            "horizon": h,
            "default": True,
            "episodes": 50,
            "metrics": {"sr": {"diff": d, "ci": [lo, hi], "per_seed": None}},
        }
        for h, (d, lo, hi) in diffs.items()
    ]
    comps.append(  # a user's --compare pair: not a geometry difference, left out
        {"a": "Retrieval", "b": "Random", "horizon": 3, "default": False, "episodes": 50,
         "metrics": {"sr": {"diff": 40.0, "ci": [30.0, 50.0], "per_seed": None}}}
    )  # fmt: skip
    path.write_text(json.dumps({"comparisons": comps}))
    return path


def test_points_and_figure_from_synthetic_results(tmp_path, capsys):
    world = plan_procedural(
        make_config({"preset": "test", "out": "unused", "tasks": 2, "hierarchy": 2})
    ).world
    data = tmp_path / "L2"
    data.mkdir()
    (data / "world.json").write_text(json.dumps(world))
    r0 = _results(tmp_path / "r0.json", {3: (2.0, -1.0, 5.0), 4: (-1.5, -4.0, 1.0)})
    r2 = _results(tmp_path / "r2.json", {3: (0.5, -2.0, 3.0), 4: (1.0, -0.5, 2.5)})
    out = tmp_path / "fig" / "sr_vs_delta.png"
    assert _module().main([str(out), f"0.4={r0}", f"{data}={r2}"]) == 0
    doc = json.loads(capsys.readouterr().out)
    pts = {(p["relative_delta"], p["horizon"]): p for p in doc["points"]}
    rel = state_graph_report(world)["relative_delta"]
    assert set(pts) == {(0.4, 3), (0.4, 4), (rel, 3), (rel, 4)}
    assert pts[(0.4, 4)]["diff"] == -1.5 and pts[(0.4, 4)]["ci"] == [-4.0, 1.0]
    assert pts[(rel, 3)]["series"] == "GeoWorld SFT − Euclidean SFT, T=3"
    assert all(p["a"] != "Retrieval" for p in doc["points"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_seed_level_interval_is_drawn_where_the_comparison_has_it(tmp_path, capsys):
    r = _results(tmp_path / "r.json", {3: (0.5, -0.5, 1.5), 4: (1.0, 0.2, 1.8)})
    doc = json.loads(r.read_text())
    doc["comparisons"][0]["metrics"]["sr"]["seed_level"] = {"diff": 0.5, "ci": [-2.0, 3.0]}
    r.write_text(json.dumps(doc))
    mod = _module()
    auto = {p["horizon"]: p for p in mod.read_points(f"0.2={r}")}
    assert auto[3]["ci"] == [-2.0, 3.0] and auto[3]["interval"] == "seeds"
    assert auto[3]["ci_episodes"] == [-0.5, 1.5]
    assert auto[4]["ci"] == [0.2, 1.8] and auto[4]["interval"] == "episodes"
    episodes = {p["horizon"]: p for p in mod.read_points(f"0.2={r}", interval="episodes")}
    assert episodes[3]["ci"] == [-0.5, 1.5]
    with pytest.raises(SystemExit, match="no seed-level interval"):
        mod.read_points(f"0.2={r}", interval="seeds")
    out = tmp_path / "f.png"
    assert mod.main([str(out), f"0.2={r}", "--interval", "episodes"]) == 0
    assert json.loads(capsys.readouterr().out)["points"][0]["interval"] == "episodes"


def test_bad_inputs_are_one_line_errors(tmp_path):
    mod = _module()
    with pytest.raises(SystemExit, match="DATA=RESULTS_JSON"):
        mod.read_points("no-equals-sign")
    empty = tmp_path / "e.json"
    empty.write_text(json.dumps({"comparisons": []}))
    with pytest.raises(SystemExit, match="no default"):
        mod.read_points(f"0.1={empty}")
    with pytest.raises(SystemExit, match="not a procedural"):
        mod.read_points(f"{tmp_path}={empty}")
