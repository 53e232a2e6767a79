"""Networks assembled from transloc3d.modules on the transloc3d.sparse engine.

>>> model = build_model("configs/models/transloc3d.yaml")   # or a dict, a dataclass, a name
>>> desc = model.embed([points_a, points_b])                 # (2, 256) descriptors
"""

from transloc3d.models.base import PlaceRecognitionNet
from transloc3d.models.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_model,
    read_checkpoint,
    save_checkpoint,
)
from transloc3d.models.config import (
    CONFIGS,
    MinkLoc3DConfig,
    ModelConfig,
    TransLoc3DConfig,
    config_from_dict,
    load_config,
)
from transloc3d.models.info import count_flops, count_parameters, model_info
from transloc3d.models.minkloc3d import MinkLoc3D
from transloc3d.models.registry import MODELS, build_model
from transloc3d.models.transloc3d import TransLoc3D

__all__ = [
    "CONFIGS",
    "Checkpoint",
    "CheckpointError",
    "MODELS",
    "MinkLoc3D",
    "MinkLoc3DConfig",
    "ModelConfig",
    "PlaceRecognitionNet",
    "TransLoc3D",
    "TransLoc3DConfig",
    "build_model",
    "config_from_dict",
    "count_flops",
    "count_parameters",
    "load_config",
    "load_model",
    "model_info",
    "read_checkpoint",
    "save_checkpoint",
]
