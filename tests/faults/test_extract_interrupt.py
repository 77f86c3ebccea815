"""Ctrl-C during ``geoworld extract``: exit 130, one line, no half-written part, rerun resumes.

The extract runs as a child process with one video per part. As soon as its first part file
exists the child is frozen (SIGSTOP), so the moment of the interrupt is known: some parts are
written, most are not. Then SIGINT and SIGCONT. A rerun must reuse every part written before
the interrupt and end with the same part files as an uninterrupted extract.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
from test_extract_faults import args, make_dataset
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.data import features as fs
from geoworld_cli.run import RunDir

VIDEOS = 12


def _parts(run: Path) -> list[Path]:
    return sorted((run / "extract" / fs.FEATURES_DIR).glob(f"{fs.PART_PREFIX}*.parquet"))


def _extract(run: Path, data: Path) -> dict:
    res = CliRunner().invoke(app, [str(a) for a in args(run, data, "--part-videos", "1", "--json")])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


def test_ctrl_c_after_the_first_part_exits_130_and_resumes(probe, tmp_path: Path):
    data = make_dataset(tmp_path / "d", {f"v{i:02d}": None for i in range(VIDEOS)})
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "geoworld_cli", *map(str, args(run, data, "--part-videos", "1"))]
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # a shell's background job inherits SIGINT ignored; the child must see Ctrl-C
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 300
    while not _parts(run):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "no part file after 300 s"
        time.sleep(0.002)
    proc.send_signal(signal.SIGSTOP)  # freeze it: the interrupt lands while parts remain
    before = _parts(run)
    assert 1 <= len(before) < VIDEOS, before
    probe.fault()
    proc.send_signal(signal.SIGINT)
    proc.send_signal(signal.SIGCONT)
    _, err = proc.communicate(timeout=300)

    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err, err[-2000:]
    said = [line for line in err.splitlines() if "interrupted" in line]
    assert said == ["interrupted; rerun the same command to resume"], err[-2000:]
    left = sorted(str(p.relative_to(run)) for p in run.rglob("*.tmp"))
    assert not left, f"half-written files of the interrupted extract remain: {left}"
    assert RunDir(run).record("extract")["status"] == "interrupted"
    kept = _parts(run)
    assert set(before) <= set(kept) and len(kept) < VIDEOS

    resumed = _extract(run, data)
    assert resumed["parts_reused"] >= len(kept) and resumed["parts_total"] == VIDEOS
    assert resumed["parts_computed"] == VIDEOS - resumed["parts_reused"]
    reference = _extract(tmp_path / "ref", data)
    assert reference["parts_computed"] == VIDEOS
    got = [pq.read_table(p).to_pylist() for p in _parts(run)]
    want = [pq.read_table(p).to_pylist() for p in _parts(tmp_path / "ref")]
    probe.resumed(got == want, "extract after Ctrl-C: part files differ from an uninterrupted run")
