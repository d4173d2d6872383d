"""The Mantis-shaped reference VF-VLA and the machinery shared with the other backbones."""

from t3vf_rl.modules.reference._base import (
    ADAPTABLE,
    CHUNK_MASK_KEY,
    FUTURE_IMAGE_KEY,
    ForesightVLABase,
    ForesightVLAConfig,
)
from t3vf_rl.modules.reference._model import ReferenceVF, ReferenceVFConfig

__all__ = [
    "ReferenceVF",
    "ReferenceVFConfig",
    "ForesightVLABase",
    "ForesightVLAConfig",
    "FUTURE_IMAGE_KEY",
    "CHUNK_MASK_KEY",
    "ADAPTABLE",
]
