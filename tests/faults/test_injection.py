"""Fault injection on a tiny real pipeline (synth → extract → sft → grl → plan → evaluate).

Every stage runs once uninterrupted (the reference). Then, per stage, in a copy of the run
holding its inputs: ``kill -9`` at a random moment and rerun (must end equal to the
reference), Ctrl-C (exit 130, status "interrupted", rerun equal), two copies at once (exit 0
or 3, never a corrupt result), a small file-size limit (RLIMIT_FSIZE: the disk is "full"; a
clean one-line error, then a rerun without the limit equals the reference), and the finished
run mounted read-only (up to date, exit 0, nothing written).

Marked ``faults`` (minutes): ``make test-faults``. ``GEOWORLD_FAULTS_SEED`` fixes the kill times.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from faultlib import COUNTS, Outcome, readonly_prefix

pytestmark = pytest.mark.faults

SEED = int(os.environ.get("GEOWORLD_FAULTS_SEED", str(random.randrange(10**6))))
RNG = random.Random(SEED)

#: Stage name -> command after ``geoworld`` (``{run}`` and ``{data}`` are filled in).
STAGES: dict[str, list[str]] = {
    "extract": ["extract", "--run", "{run}", "--dataset", "synthetic", "--data-root", "{data}"],
    "sft": ["sft", "--run", "{run}", "--preset", "tiny", "--max-steps", "40", "--batch-size",
            "8", "--checkpoint-every", "5", "--device", "cpu", "--no-progress"],
    "grl": ["grl", "--run", "{run}", "--max-steps", "30", "--batch-size", "8",
            "--checkpoint-every", "5", "--device", "cpu", "--no-progress"],
    "plan": ["plan", "--run", "{run}", "-T", "3", "--samples", "64", "--elites", "8",
             "--iterations", "3", "--device", "cpu", "--no-progress"],
    "evaluate": ["evaluate", "--run", "{run}"],
}  # fmt: skip
ORDER = list(STAGES)
#: Keys that hold wall-clock measurements (differ between any two runs).
TIMING_WORDS = ("time", "seconds", "duration", "per_s", "wall", "_at", "elapsed", "throughput")
#: Keys that record how a run went rather than what it computed (a resumed run says so).
PROVENANCE_KEYS = ("resumed_from",)


def geoworld(args: list[str], timeout: float = 600, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "geoworld_cli", *args],
        capture_output=True, text=True, timeout=timeout, **kw,
    )  # fmt: skip


def command(stage: str, run: Path, data: Path) -> list[str]:
    return [a.format(run=run, data=data) for a in STAGES[stage]]


def _strip_timing(obj):
    if isinstance(obj, dict):
        return {
            k: _strip_timing(v)
            for k, v in obj.items()
            if not any(w in k.lower() for w in TIMING_WORDS)
            and not k.endswith("_s")  # seconds: plan_s, wall_s, ...
            and k not in PROVENANCE_KEYS
        }
    if isinstance(obj, list):
        return [_strip_timing(v) for v in obj]
    return obj


def digest(path: Path, run: Path) -> str:
    """Content of one artifact, independent of timings, of how it was (re)written and of
    where the run lives (copies of a run hold their own absolute paths)."""
    if path.suffix in (".json", ".jsonl", ".md"):
        text = path.read_text().replace(str(run), "RUN").replace(f'"{run.name}"', '"RUN"')
    if path.suffix == ".json":
        return json.dumps(_strip_timing(json.loads(text)), sort_keys=True)
    if path.suffix == ".jsonl":
        rows = [_strip_timing(json.loads(line)) for line in text.splitlines() if line]
        return json.dumps(rows, sort_keys=True)
    if path.suffix == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        keep = [c for c in table.column_names if not any(w in c for w in TIMING_WORDS)]
        return hashlib.sha256(str(table.select(keep).to_pylist()).encode()).hexdigest()
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        tensors = load_file(str(path))
        h = hashlib.sha256()
        for k in sorted(tensors):
            h.update(k.encode() + tensors[k].float().numpy().tobytes())
        return h.hexdigest()
    if path.suffix in (".md",):
        return "\n".join(
            line for line in text.splitlines() if "ep/s" not in line and " s)" not in line
        )
    return hashlib.sha256(path.read_bytes()).hexdigest()


def stage_dirs(run: Path, stage: str) -> list[Path]:
    names = {"plan": "plans", "evaluate": "eval"}
    return [run / names.get(stage, stage)]


def snapshot(run: Path, stage: str) -> dict[str, str]:
    out = {}
    for folder in stage_dirs(run, stage):
        for p in sorted(folder.rglob("*")):
            # PNGs embed render details; <stage>.log is the console transcript of every attempt
            # (a header with the time per run), so neither can equal an uninterrupted run's
            if p.is_file() and not p.name.startswith(".") and p.suffix not in (".png", ".log"):
                out[p.relative_to(run).as_posix()] = digest(p, run)
    return out


def status_of(run: Path, stage: str) -> str:
    if not (run / "manifest.json").exists():  # interrupted before the stage began
        return "none"
    rec = json.loads((run / "manifest.json").read_text())["stages"]
    keys = [k for k in rec if k == stage or k.startswith(stage + ".") or k.startswith(stage + "-")]
    return ",".join(sorted(rec[k]["status"] for k in keys)) if keys else "none"


def clean_failure(proc: subprocess.CompletedProcess, codes: tuple[int, ...]) -> None:
    """Count a faulted run: its exit code and a one-line error, never a traceback."""
    out = Outcome(proc.returncode, proc.stdout, proc.stderr)
    COUNTS.inputs_tried += 1
    if "Traceback (most recent call last)" in proc.stdout + proc.stderr:
        COUNTS.tracebacks += 1
        COUNTS.failures.append(f"traceback: {proc.stderr[-400:]!r}")
        raise AssertionError(proc.stderr[-2000:])
    lines = [line for line in out.stderr.splitlines() if line.startswith("error:")]
    if proc.returncode not in codes or (proc.returncode not in (0, 130) and len(lines) != 1):
        COUNTS.failures.append(f"unclean exit {proc.returncode}: {proc.stderr[-300:]!r}")
        raise AssertionError(f"exit {proc.returncode}: {proc.stderr[-2000:]}")
    COUNTS.clean_errors += 1


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """Data, an uninterrupted run, per stage: a run holding only its inputs, and timings."""
    root = tmp_path_factory.mktemp("inject")
    data = root / "data"
    synth = geoworld(["synth", "--out", str(data), "--preset", "test", "--workers", "1"])
    assert synth.returncode == 0, synth.stderr
    run = root / "ref"
    before: dict[str, Path] = {}
    seconds: dict[str, float] = {}
    snaps: dict[str, dict[str, str]] = {}
    for stage in ORDER:
        before[stage] = root / f"before-{stage}"
        if run.exists():
            shutil.copytree(run, before[stage], symlinks=True)
        else:
            before[stage].mkdir()
        t0 = time.perf_counter()
        proc = geoworld(command(stage, run, data))
        assert proc.returncode == 0, (stage, proc.stderr[-3000:])
        seconds[stage] = time.perf_counter() - t0
        snaps[stage] = snapshot(run, stage)
        assert snaps[stage], f"{stage} wrote nothing"
    return {"root": root, "data": data, "run": run, "before": before, "seconds": seconds,
            "snaps": snaps}  # fmt: skip


def _first_difference(a: str | None, b: str | None) -> str:
    if a is None or b is None:
        return "missing" if a is None else "extra"
    pairs = enumerate(zip(a, b, strict=False))
    i = next((i for i, (x, y) in pairs if x != y), min(len(a), len(b)))
    return f"...{a[max(0, i - 60) : i + 40]!r} vs ...{b[max(0, i - 60) : i + 40]!r}"


def fresh_copy(ref: dict, stage: str, name: str) -> Path:
    target = ref["root"] / f"{name}-{stage}-{RNG.randrange(10**9)}"
    shutil.copytree(ref["before"][stage], target, symlinks=True)
    return target


def finish_and_compare(ref: dict, stage: str, run: Path, what: str) -> None:
    proc = geoworld(command(stage, run, ref["data"]))
    assert proc.returncode == 0, (stage, what, proc.stderr[-3000:])
    assert status_of(run, stage).split(",") == ["done"] * len(status_of(run, stage).split(","))
    got, want = snapshot(run, stage), ref["snaps"][stage]
    diff = [
        f"{k}: {_first_difference(got.get(k), want.get(k))}"
        for k in sorted(set(got) | set(want))
        if got.get(k) != want.get(k)
    ]
    from faultlib import Probe

    Probe().resumed(not diff, f"{stage} after {what} (seed {SEED}): {diff[:5]}")


@pytest.mark.parametrize("stage", ORDER)
def test_kill_9_at_a_random_moment_then_resume(reference, stage: str):
    run = fresh_copy(reference, stage, "kill")
    startup = 2.5  # python + torch import before the stage does anything
    delay = RNG.uniform(startup, startup + max(reference["seconds"][stage] - startup, 0.5))
    proc = subprocess.Popen(
        [sys.executable, "-m", "geoworld_cli", *command(stage, run, reference["data"])],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    time.sleep(delay)
    COUNTS.faults_injected += 1
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    leftovers = [p for p in run.rglob("*.tmp")]
    finish_and_compare(reference, stage, run, f"kill -9 at {delay:.2f} s")
    assert not [p for p in leftovers if p.exists()], "temp files of the killed writer remain"


@pytest.mark.parametrize("stage", ["extract", "sft", "plan"])
def test_ctrl_c_then_resume(reference, stage: str):
    run = fresh_copy(reference, stage, "sigint")
    delay = 2.5 + RNG.uniform(0.3, max(reference["seconds"][stage] - 2.5, 0.6))
    proc = subprocess.Popen(
        [sys.executable, "-m", "geoworld_cli", *command(stage, run, reference["data"])],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    time.sleep(delay)
    COUNTS.faults_injected += 1
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    clean_failure(done, codes=(0, 130))
    if proc.returncode == 130:
        state = status_of(run, stage)
        assert "failed" not in state, state
        show = geoworld(["status", "--run", str(run), "--json"])
        rows = json.loads(show.stdout)["stages"]
        assert all(r["state"] != "failed" for r in rows), rows
    finish_and_compare(reference, stage, run, f"Ctrl-C at {delay:.2f} s")


@pytest.mark.parametrize("stage", ["extract", "sft", "plan"])
def test_two_copies_at_once(reference, stage: str):
    run = fresh_copy(reference, stage, "twice")
    cmd = [sys.executable, "-m", "geoworld_cli", *command(stage, run, reference["data"])]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]  # fmt: skip
    COUNTS.faults_injected += 1
    results = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        results.append(subprocess.CompletedProcess(p.args, p.returncode, out, err))
    for r in results:
        clean_failure(r, codes=(0, 3))
    assert 0 in [r.returncode for r in results]
    finish_and_compare(reference, stage, run, "two concurrent copies")


def _limit_file_size(limit: int):
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes fail with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@pytest.mark.parametrize("stage", ORDER)
def test_disk_full(reference, stage: str):
    run = fresh_copy(reference, stage, "full")
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and ".locks" not in p.parts}
    limit = RNG.choice([0, 512, 4096, 32768])
    COUNTS.faults_injected += 1
    proc = geoworld(command(stage, run, reference["data"]), preexec_fn=_limit_file_size(limit))
    clean_failure(proc, codes=(0, 1))
    from faultlib import Probe

    lost = [
        str(p)
        for p, data in before.items()
        if p.name != "manifest.json" and (not p.exists() or p.read_bytes() != data)
    ]
    Probe().data_check(not lost, f"{stage}: disk full changed earlier artifacts: {lost[:3]}")
    finish_and_compare(reference, stage, run, f"disk full at {limit} bytes")


def test_read_only_finished_run(reference):
    run = reference["run"]  # itself: a copy's stages are stale (inputs hold absolute paths)
    prefix = readonly_prefix(run)
    if prefix is None:
        pytest.skip("cannot bind-mount a folder read-only here (needs unshare -m and mount)")
    before = {p: p.stat().st_mtime_ns for p in run.rglob("*")}
    for stage in ORDER:
        cmd = [
            *prefix,
            sys.executable,
            "-m",
            "geoworld_cli",
            *command(stage, run, reference["data"]),
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        COUNTS.faults_injected += 1
        clean_failure(proc, codes=(0,))
        assert "up to date" in proc.stderr, (stage, proc.stderr[-500:])
    stale = [*prefix, sys.executable, "-m", "geoworld_cli",
             *command("sft", run, reference["data"]), "--seed", "7"]  # fmt: skip
    proc = subprocess.run(stale, capture_output=True, text=True, timeout=600)
    COUNTS.faults_injected += 1
    clean_failure(proc, codes=(2,))
    from faultlib import Probe

    Probe().data_check(
        before == {p: p.stat().st_mtime_ns for p in run.rglob("*")}, "ro run changed"
    )
