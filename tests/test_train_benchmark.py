"""benchmarks/train.py measures each objective's own step: the model and loss options of
``geoworld sft --objective``, and one step of each runs (tiny sizes, no timing asserted)."""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import pytest
import torch

from geoworld_cli.training.objectives import PRESET_OPTIONS, PRESET_WEIGHTS, model_overrides

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "train.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_train", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("objective", ["paper", "stable", "anticollapse"])
def test_objective_setup_is_the_sft_objective(objective):
    overrides, reg, options = _bench().objective_setup(objective, 32)
    assert overrides == model_overrides(objective, 32)
    for key, weight in PRESET_WEIGHTS[objective].items():
        assert getattr(reg, key) == weight
    expect = {k: v for k, v in PRESET_OPTIONS[objective].items() if k in options}
    assert options == expect
    if objective == "paper":
        assert options == {"rollout_term": "paper", "target_grad": True}
        assert overrides["state_dim"] == 32  # the latent dim is the feature dim


def test_an_unknown_objective_is_a_clear_exit():
    with pytest.raises(SystemExit, match="objective 'bogus' is not in this checkout"):
        _bench().objective_setup("bogus", 32)


@pytest.mark.parametrize("objective", ["paper", "anticollapse"])
def test_one_step_per_objective_runs_and_counts_its_flops(objective):
    args = argparse.Namespace(
        device="cpu", baseline_child=False, feature_dim=16, actions=5, steps=3, batch=2,
        warmup=0, iters=1, floors=objective == "paper",
    )  # fmt: skip
    out = _bench().bench_preset(args, "tiny", objective)
    assert out["objective"] == objective and out["flops_per_step"] > 0
    assert out["state_dim"] == (16 if objective == "paper" else 64)
    assert out["ms_per_step"] > 0
    if objective == "paper":  # --floors: the step's operations replayed
        assert 0 < out["matmul_ops_per_step"] < out["aten_ops_per_step"]
        assert out["ms_matmul_replay"] > 0 and out["ms_aten_replay"] > 0


def test_record_ops_keeps_each_input_as_it_was_when_the_op_ran():
    """Replaying a recorded op gives the value it computed then, even after an in-place change
    of its input; ops are recorded in order, nested ones as the dispatcher sees them."""
    bench = _bench()
    a = torch.arange(6, dtype=torch.float64).reshape(2, 3)
    b = torch.ones(3, 2, dtype=torch.float64)

    def fn():
        x = a.clone()
        y = x * 2
        x.add_(1)
        z = x * 3
        return (x @ b).sum() + y.sum() + z.sum()

    calls = bench.record_ops(fn)
    names = [c[0] for c in calls]
    assert names == ["clone", "mul", "add_", "mul", "mm", "sum", "sum", "add", "sum", "add"]
    first, second = (c for c in calls if c[0] == "mul")
    torch.testing.assert_close(first[1](*first[2], **first[3]), a * 2)
    torch.testing.assert_close(second[1](*second[2], **second[3]), (a + 1) * 3)
    mm = next(c for c in calls if c[0] == "mm")
    torch.testing.assert_close(mm[1](*mm[2], **mm[3]), (a + 1) @ b)
    assert bench.replay_ms(calls, torch.device("cpu"), 2) > 0
