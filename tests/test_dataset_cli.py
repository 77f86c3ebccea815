"""``geoworld dataset info``: JSON summary, episode Parquet, synthetic layouts, exit codes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
from typer.testing import CliRunner

from geoworld_cli.cli.app import app

runner = CliRunner()


def info(*args: str):
    return runner.invoke(app, ["dataset", "info", *args])


def test_crosstask_json_summary(shared_data: Path):
    res = info(
        "--dataset",
        "crosstask",
        "--data-root",
        str(shared_data / "crosstask"),
        "--horizon",
        "3",
        "--horizon",
        "6",
        "--json",
    )
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert (s["tasks"], s["task_steps"], s["step_classes"]) == (18, 133, 105)
    assert (s["videos"], s["segments"], s["unsplit_videos"]) == (2750, 20919, 2)
    assert s["splits"]["train"]["videos"] == 1943 and s["splits"]["test"]["videos"] == 805
    assert s["episodes"]["test"] == {"3": 4619, "6": 2820}
    assert s["anomalies"]["unsorted_videos"] == 49
    assert s["split"] == "pdpp" and s["convention"] == "pdpp"


def test_coin_human_output_and_episodes_out(shared_data: Path, tmp_path: Path):
    out = tmp_path / "eps.parquet"
    res = info(
        "--dataset",
        "coin",
        "--data-root",
        str(shared_data / "coin/COIN_partial.json"),
        "--split",
        "official",
        "--convention",
        "plain",
        "--horizon",
        "4",
        "--episodes-out",
        str(out),
    )
    assert res.exit_code == 0, res.output
    assert "10,361" in res.stdout and "40,590" in res.stdout and "778" in res.stdout
    table = pq.read_table(out)
    assert table.column_names[:9] == [
        "episode_id",
        "video_id",
        "task_id",
        "split",
        "horizon",
        "actions",
        "step_numbers",
        "starts",
        "ends",
    ]
    raw = json.loads((shared_data / "coin/COIN_partial.json").read_text())["database"]
    expected = sum(max(0, len(e["annotation"]) - 3) for e in raw.values())
    assert table.num_rows == expected
    row = table.slice(0, 1).to_pylist()[0]
    first = next(v for v in raw.values() if len(v["annotation"]) >= 4)["annotation"][:4]
    assert row["actions"] == [int(a["id"]) - 1 for a in first]
    assert row["starts"] == [float(a["segment"][0]) for a in first] and row["horizon"] == 4
    meta = json.loads(table.schema.metadata[b"geoworld.episodes"])
    assert meta["split"] == "official" and meta["num_classes"] == 778


def _coin_synth(root: Path) -> Path:
    root.mkdir()
    db = {
        f"v{i}": {
            "recipe_type": i % 2,
            "subset": "training",
            "annotation": [
                {"id": str(1 + i % 2), "segment": [0, 1], "label": "a"},
                {"id": "3", "segment": [1, 2], "label": "b"},
            ],
        }
        for i in range(6)
    }
    (root / "COIN.json").write_text(json.dumps({"database": db}))
    (root / "pdpp_train_70.json").write_text(json.dumps([{f"v{i}": db[f"v{i}"]} for i in range(4)]))
    (root / "pdpp_test_30.json").write_text(json.dumps([{"v4": db["v4"]}, {"v5": db["v5"]}]))
    return root


def test_synthetic_coin_layout_with_pdpp_and_random(tmp_path: Path):
    root = _coin_synth(tmp_path / "synth")
    res = info(
        "--dataset",
        "synthetic",
        "--data-root",
        str(root),
        "--horizon",
        "1",
        "--horizon",
        "3",
        "--json",
    )
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["dataset"] == "synthetic" and s["vocabulary"] == "coin" and s["step_classes"] == 3
    assert s["episodes"] == {"train": {"1": 8, "3": 4}, "test": {"1": 4, "3": 2}}
    res = info(
        "--dataset",
        "synthetic",
        "--data-root",
        str(root),
        "--split",
        "random",
        "--seed",
        "3",
        "--json",
    )
    s = json.loads(res.stdout)
    assert s["splits"]["train"]["videos"] == 4 and s["splits"]["test"]["videos"] == 2


def test_malformed_input_exits_2_with_one_line(tmp_path: Path):
    root = _coin_synth(tmp_path / "bad")
    (root / "COIN.json").write_text(
        '{"database": {"v": {"recipe_type": 0, "annotation": [\n'
        '{"id": "1", "segment": [3, "x"]}]}}}'
    )
    res = info("--dataset", "coin", "--data-root", str(root))
    assert res.exit_code == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output
    assert "COIN.json:database.v.annotation[0].segment" in res.stderr.replace("\n", "")


def test_user_errors_exit_2(tmp_path: Path, shared_data: Path):
    ct = str(shared_data / "crosstask")
    for args, text in [
        (["--dataset", "crosstask", "--data-root", ct, "--split", "official"], "no official"),
        (["--dataset", "crosstask", "--data-root", ct, "--horizon", "0"], "horizon"),
        (["--dataset", "coin", "--data-root", str(tmp_path / "missing")], "does not exist"),
    ]:
        res = info(*args)
        assert res.exit_code == 2 and text in res.stderr, (args, res.output)
    res = info("--dataset", "niv", "--data-root", ct)
    assert res.exit_code == 2  # rejected by the option's choices


def test_help_and_light_import():
    res = runner.invoke(app, ["dataset", "info", "--help"])
    assert res.exit_code == 0
    for opt in (
        "--dataset",
        "--data-root",
        "--split",
        "--split-file",
        "--convention",
        "--horizon",
        "--episodes-out",
        "--vocabulary",
        "--json",
    ):
        assert opt in res.output
    code = "import sys, geoworld_cli.cli.dataset; print('pyarrow' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
