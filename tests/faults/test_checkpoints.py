"""Hostile checkpoints: metadata that lies about the model, integer tensors, wrong shapes."""

from __future__ import annotations

import json
import resource
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from geoworld_cli.errors import GeoWorldError
from geoworld_cli.models import ModelConfig, WorldModel
from geoworld_cli.models.checkpoint import load_world_model, read_model_config, save_world_model


@pytest.fixture
def good(tmp_path: Path) -> tuple[Path, dict, dict]:
    path = tmp_path / "model.safetensors"
    save_world_model(WorldModel(ModelConfig(preset="tiny", feature_dim=8, num_actions=3)), path)
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    return path, meta, tensors


def _tamper(path: Path, meta: dict, tensors: dict, **config_changes) -> Path:
    cfg = json.loads(meta["model_config"])
    cfg.update(config_changes)
    save_file(tensors, str(path), metadata={**meta, "model_config": json.dumps(cfg)})
    return path


def test_huge_depth_in_metadata_is_refused_fast(probe, good):
    path, meta, tensors = good
    _tamper(path, meta, tensors, depth=200_000)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    with pytest.raises(GeoWorldError, match="depth"):
        load_world_model(path)
    assert time.perf_counter() - t0 < 5
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0 < 200_000  # KiB


def test_depth_that_disagrees_with_the_tensors(good):
    path, meta, tensors = good
    _tamper(path, meta, tensors, depth=3)  # within bounds, but the file holds 2 blocks
    with pytest.raises(GeoWorldError, match="holds 2 predictor blocks"):
        read_model_config(path)


def test_width_that_disagrees_with_the_tensors(good):
    path, meta, tensors = good
    _tamper(path, meta, tensors, width=256, heads=4)
    with pytest.raises(GeoWorldError, match="predictor.state_encoder.weight"):
        load_world_model(path)


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.uint8, torch.bool])
def test_integer_tensors_are_a_clear_error(good, dtype):
    path, meta, tensors = good
    save_file({k: v.to(dtype) for k, v in tensors.items()}, str(path), metadata=meta)
    with pytest.raises(GeoWorldError, match="dtypes"):
        load_world_model(path)


def test_mixed_dtypes_are_a_clear_error(good):
    path, meta, tensors = good
    tensors = dict(tensors)
    key = next(k for k in tensors if k.startswith("predictor.") and tensors[k].ndim == 2)
    tensors[key] = tensors[key].to(torch.float64)  # one weight matrix of another dtype
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(GeoWorldError, match="dtypes"):
        load_world_model(path)


def test_float64_curvature_beside_float32_weights_loads(good):
    """The curvature's log c is held in float64 (exact float64 maps); that is not a mix."""
    path, meta, tensors = good
    tensors = dict(tensors)
    tensors["geometry.log_c"] = tensors["geometry.log_c"].to(torch.float64)
    save_file(tensors, str(path), metadata=meta)
    assert load_world_model(path).geometry.log_c.dtype == torch.float64


def test_deeply_nested_model_config(good):
    path, meta, tensors = good
    save_file(tensors, str(path), metadata={**meta, "model_config": "[" * 100_000})
    with pytest.raises(GeoWorldError, match="model_config"):
        read_model_config(path)


def test_a_good_checkpoint_still_loads(good):
    path, _, tensors = good
    model = load_world_model(path)
    for k, v in model.state_dict().items():
        assert torch.equal(v, tensors[k])
