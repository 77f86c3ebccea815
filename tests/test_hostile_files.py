"""Issue 24 rows 5, 6, 9 and the import's "Also" items: file names that are not UTF-8, FIFOs
and links to devices under the input folders, whole-file fingerprints, content never quoted in
failure reasons, bounded reasons, precomputed-only options refused with another encoder.

Everything that could hang or allocate without end runs as a child process with a 3 GB address
space and a timeout."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_features_import import TASK, make_crosstask, rows_of
from typer.testing import CliRunner

from geoworld_cli.cli.app import app
from geoworld_cli.data.features import FeatureStore
from geoworld_cli.run import fingerprint as fpmod

REPO = Path(__file__).resolve().parents[1]
CHILD = (
    "import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30)); "
    "from geoworld_cli.cli.app import main; sys.argv[0] = 'geoworld'; main()"
)


def geoworld(*args, timeout: float = 120) -> subprocess.CompletedProcess:
    """``geoworld ARGS`` in a child process (3 GB, a timeout), stdout/stderr as bytes."""
    return subprocess.run(
        [sys.executable, "-c", CHILD, *map(os.fsencode, map(str, args))],
        cwd=REPO,
        capture_output=True,
        timeout=timeout,
        env={**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"},
    )


def extract_args(run: Path, data: Path, feats: Path) -> list:
    return [
        "extract", "--run", run, "--dataset", "crosstask", "--data-root", data,
        "--split", "none", "--encoder", "precomputed", "--features-dir", feats,
    ]  # fmt: skip


def bytes_path(base: Path, name: bytes) -> Path:
    return Path(os.fsdecode(os.fsencode(base) + b"/" + name))


def test_non_utf8_names_everywhere(tmp_path):
    """Row 5: names that are not UTF-8 in the data root, the features folder (its own path
    too) and a stage folder: the import and ``status`` work, the name is escaped (``\\xff``)
    in what they write, the fingerprint hashes the name's bytes. A run directory whose own path
    is not UTF-8 (pyarrow cannot open it) is one line, exit 2."""
    top = bytes_path(tmp_path, b"d\xfe")
    data = make_crosstask(top / "ds")
    bytes_path(data, b"notes-\xfa.txt").write_bytes(b"x")
    feats = top / "feats"
    feats.mkdir()
    np.save(feats / "v_a1.npy", rows_of("v_a1", 8))
    np.save(feats / "vb.npy", rows_of("vb", 8))
    bytes_path(feats, b"x\xff_vc.npy").write_bytes(b"garbage")
    run = tmp_path / "run"
    r = geoworld(*extract_args(run, data, feats))
    assert r.returncode == 0, r.stderr[-3000:]
    assert b"Traceback" not in r.stdout + r.stderr
    fails = FeatureStore.open(run / "extract").failed_videos
    assert "x\\xff_vc.npy: not a NumPy" in fails["vc"]
    bytes_path(run / "extract", b"stray-\xf0.txt").write_bytes(b"user file")
    r = geoworld("status", "--run", run)
    assert r.returncode == 0, r.stderr[-3000:]
    assert b"stale" in r.stdout and b"Traceback" not in r.stderr  # a new file in its folder
    r = geoworld("status", "--run", run, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["stages"][0]["state"] == "stale"
    os.unlink(bytes_path(run / "extract", b"stray-\xf0.txt"))
    r = geoworld("status", "--run", run)
    assert r.returncode == 0 and b"up to date" in r.stdout, r.stdout[-2000:]
    # the fingerprint hashes the name's bytes: a rename to another undecodable name is seen
    os.rename(bytes_path(data, b"notes-\xfa.txt"), bytes_path(data, b"notes-\xfb.txt"))
    r = geoworld("status", "--run", run)
    assert r.returncode == 0 and b"stale" in r.stdout, r.stdout[-2000:]
    r = geoworld(*extract_args(top / "run", data, feats))
    lines = [x for x in r.stderr.decode().splitlines() if x.strip()]
    assert r.returncode == 2 and len(lines) == 1 and "not UTF-8" in lines[0], r.stderr[-3000:]
    assert "d\\xfe" in lines[0]


@pytest.mark.parametrize("kind", ["fifo", "zero"])
def test_fifos_and_devices_are_never_read(tmp_path, kind):
    """Row 6: a FIFO or a link to /dev/zero in the features folder (named as a video's file),
    in the data root and in the run: import, fingerprints and status finish at once."""
    data = make_crosstask(tmp_path / "ds")
    feats = tmp_path / "feats"
    feats.mkdir()
    np.save(feats / "v_a1.npy", rows_of("v_a1", 8))

    def special(path: Path) -> None:
        if kind == "fifo":
            os.mkfifo(path)
        else:
            path.symlink_to("/dev/zero")

    special(feats / "vb.npy")
    special(data / "extra.bin")
    run = tmp_path / "run"
    r = geoworld(*extract_args(run, data, feats), timeout=60)
    assert r.returncode == 0, r.stderr[-3000:]
    fails = FeatureStore.open(run / "extract").failed_videos
    assert fails["vb"].startswith("missing feature file: none for vb"), fails["vb"]
    special(run / "extract" / "stray")
    r = geoworld("status", "--run", run, timeout=60)
    assert r.returncode == 0 and b"up to date" in r.stdout, r.stderr[-3000:]
    # an annotation file that is a FIFO / a device: one line, exit 2
    ann = data / "annotations" / f"{TASK}_vb.csv"
    ann.unlink()
    special(ann)
    r = geoworld(*extract_args(tmp_path / "run2", data, feats), timeout=60)
    lines = [x for x in r.stderr.decode().splitlines() if x.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr[-3000:]
    assert "not a regular file" in lines[0]
    # the features folder itself a FIFO / a device
    ann.unlink()
    ann.write_text("2,1.0,2.0\n")
    special(tmp_path / "feats2")
    r = geoworld(*extract_args(tmp_path / "run3", data, tmp_path / "feats2"), timeout=60)
    assert r.returncode == 2 and b"not a folder or a file" in r.stderr, r.stderr[-3000:]


def test_fingerprint_sees_an_edit_anywhere_in_a_large_file(tmp_path):
    """Row 9: a byte changed in the middle of a 70 MB file (outside the 3 x 1 MB that were
    sampled) changes the fingerprint; copies keep theirs; the whole content is hashed."""
    big = tmp_path / "d" / "big.bin"
    big.parent.mkdir()
    size = 70 * 1024 * 1024
    with open(big, "wb") as f:
        f.truncate(size)
    before = fpmod.path_fingerprint(big.parent)
    assert (
        fpmod.file_fingerprint(big)
        == f"{size}:" + hashlib.sha256(big.read_bytes()).hexdigest()[:16]
    )
    st = big.stat()
    with open(big, "r+b") as f:
        f.seek(size // 4)
        f.write(b"\x01")
    os.utime(big, ns=(st.st_atime_ns, st.st_mtime_ns))  # same size, same mtime
    assert fpmod.path_fingerprint(big.parent) != before
    copy = tmp_path / "copy"
    shutil.copytree(big.parent, copy)
    assert fpmod.path_fingerprint(copy) == fpmod.path_fingerprint(big.parent)


def test_reasons_name_links_without_their_content(tmp_path):
    """Also: a link to a file outside the features folder is named, its bytes are not copied
    into failures.parquet; 10,000 candidate files give a short reason."""
    data = make_crosstask(tmp_path / "ds")
    feats = tmp_path / "feats"
    (feats / "many").mkdir(parents=True)
    np.save(feats / "v_a1.npy", rows_of("v_a1", 8))
    secret = tmp_path / "secret.txt"
    secret.write_bytes(b"TOPSECRET-password")
    (feats / "vb.npy").symlink_to(secret)
    for i in range(10_000):
        (feats / "many" / f"{i}_vc.npy").write_bytes(b"")
    run = tmp_path / "run"
    r = CliRunner().invoke(app, [str(a) for a in extract_args(run, data, feats)])
    assert r.exit_code == 0, r.output
    fails = FeatureStore.open(run / "extract").failed_videos
    assert "vb.npy" in fails["vb"] and "TOPSECRET" not in fails["vb"]
    assert b"TOPSECRET" not in (run / "extract" / "failures.parquet").read_bytes()
    assert "several feature files for vc (10,000)" in fails["vc"]
    assert fails["vc"].endswith("and 9,995 more") and len(fails["vc"]) < 1000
    manifest = (run / "manifest.json").read_text()
    assert len(manifest) < 100_000


@pytest.mark.parametrize(
    "option", [["--features-dir", "X"], ["--features-format", "s3d"], ["--feature-window", "4"],
               ["--feature-pooling", "mean"]],
)  # fmt: skip
def test_precomputed_options_with_another_encoder_are_refused(tmp_path, option):
    data = make_crosstask(tmp_path / "ds")
    args = ["extract", "--run", str(tmp_path / "run"), "--dataset", "crosstask"]
    args += ["--data-root", str(data), "--encoder", "pixels", *option]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, r.output
    assert "only --encoder precomputed reads it" in r.output
    assert not (tmp_path / "run").exists()
