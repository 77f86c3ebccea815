"""The allocator settings of ``run/allocator.py``: freed tensor buffers are reused (no page
fault per op), the kept memory goes back to the kernel on request, and every stage runs with
them. Each case runs in a fresh interpreter: the settings are per process."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from dataclasses import dataclass

import pytest

from geoworld_cli.run import allocator

pytestmark = pytest.mark.skipif(
    allocator._glibc() is None, reason="the allocator settings apply to glibc (Linux) only"
)

_PROBE = textwrap.dedent(
    """
    import json, resource, sys, torch
    from geoworld_cli.run.allocator import release_free_memory, tune_allocator
    tuned = tune_allocator() if sys.argv[1] == "tuned" else False
    def faults():
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * 4096 / 2**20
    x = torch.ones(1 << 20)
    def forward():  # a layer stack: six 4 MiB activations held, then all freed
        acts = [x * k for k in range(6)]
        return sum(float(a[0]) for a in acts)
    for _ in range(5):
        forward()
    f0 = faults()
    for _ in range(50):
        forward()
    per_op = (faults() - f0) / 50
    held = [torch.ones(2 << 20) for _ in range(25)]  # 200 MiB in 8 MiB blocks
    del held
    before = rss_mb()
    released = release_free_memory()
    print(json.dumps({"tuned": tuned, "faults_per_op": per_op, "rss_before": before,
                      "rss_after": rss_mb(), "released": released}))
    """
)


def _probe(mode: str) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True
    ).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_tuned_allocator_reuses_freed_buffers_instead_of_faulting_them_in_again():
    # glibc's default trims the freed 24 MiB off the heap after every pass, so the next pass
    # faults its pages in again (6 x 1,024 pages). Whether it trims depends on the process's
    # address layout: in about 1 fresh process of 8 a small block lands above the freed ones,
    # pins the heap top and nothing is trimmed (~200-300 faults). So the default is probed in
    # up to 5 processes and must show the trimming in one of them.
    defaults = []
    for _ in range(5):
        defaults.append(_probe("default"))
        if defaults[-1]["faults_per_op"] > 3000:
            break
    assert all(d["tuned"] is False for d in defaults)
    assert max(d["faults_per_op"] for d in defaults) > 3000, defaults
    # the tuned heap keeps and reuses them in every layout (measured: 0 or ~61 faults, the
    # latter small blocks outside the activations)
    for tuned in (_probe("tuned") for _ in range(3)):
        assert tuned["tuned"] is True
        assert tuned["faults_per_op"] < 200, tuned


def test_release_returns_the_kept_memory_to_the_kernel():
    tuned = _probe("tuned")
    assert tuned["released"] is True
    # 200 MiB were freed into the heap and kept there (the trim threshold), then released
    assert tuned["rss_before"] - tuned["rss_after"] > 150


def test_settings_are_applied_once_and_the_call_is_idempotent():
    code = "from geoworld_cli.run.allocator import tune_allocator as t\nprint(t(), t())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]


@dataclass
class Cfg:
    n: int = 1


def test_every_stage_runs_with_the_settings(tmp_path, monkeypatch):
    from geoworld_cli.run import RunDir, execute_stage
    from geoworld_cli.run import stage as stage_mod

    seen = []
    monkeypatch.setattr(stage_mod, "tune_allocator", lambda: seen.append("tune") or True)
    monkeypatch.setattr(stage_mod, "release_free_memory", lambda: seen.append("release") or True)
    monkeypatch.setattr(stage_mod, "reset_peak", lambda: seen.append("reset") or True)
    run = RunDir(tmp_path / "run")
    execute_stage(run, "probe", Cfg(), {}, lambda ctx: seen.append("body") or {})
    # tuned before the body, the kept memory released before the peak is reset
    assert seen == ["tune", "release", "reset", "body"]
