"""World model: H-JEPA projection, action-conditioned predictor, checkpoints."""

from geoworld_cli.models.checkpoint import count_parameters, load_world_model, save_world_model
from geoworld_cli.models.config import ModelConfig, preset_config
from geoworld_cli.models.world_model import WorldModel

__all__ = [
    "ModelConfig",
    "WorldModel",
    "count_parameters",
    "load_world_model",
    "preset_config",
    "save_world_model",
]
