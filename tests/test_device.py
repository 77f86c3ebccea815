"""The one device vocabulary (geoworld_cli/device.py) every stage uses."""

import pytest
import torch

from geoworld_cli.device import check_device, resolve_device
from geoworld_cli.errors import ConfigError


def test_auto_and_cpu_resolve_on_this_machine():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    assert resolve_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("name", ["gpu", "CUDA", "cuda:x", "cuda:-1", "", "tpu", 3])
def test_unknown_names_are_config_errors_naming_the_vocabulary(name):
    with pytest.raises(ConfigError, match="auto, cpu, cuda, cuda:N or mps"):
        check_device(name)
    with pytest.raises(ConfigError):
        resolve_device(name)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
@pytest.mark.parametrize("name", ["cuda", "cuda:0", "cuda:3"])
def test_missing_cuda_is_a_config_error_not_a_torch_crash(name):
    check_device(name)  # the spelling is right
    with pytest.raises(ConfigError, match="no CUDA device"):
        resolve_device(name)


def test_training_refuses_mps_with_the_reason():
    check_device("mps")
    with pytest.raises(ConfigError, match="float64"):
        check_device("mps", training=True)
