"""VF-VLA modules: the backbone contract, the reference model, heads, checkpoints and the variance estimate.

The HF-transformers backbone (``t3vf_rl.modules.hf_backbone``) is imported lazily:
it needs the ``hf`` extra.
"""

from t3vf_rl.modules.action_variance import ActionVariance
from t3vf_rl.modules.check import BackboneContractError, BackboneReport, check_backbone
from t3vf_rl.modules.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from t3vf_rl.modules.contract import DEFAULT_GROUP, VFBackbone
from t3vf_rl.modules.queries import SlotQueries
from t3vf_rl.modules.reference import ReferenceVF, ReferenceVFConfig
from t3vf_rl.tokenizer import ByteTokenizer

__all__ = [
    "ActionVariance",
    "BackboneContractError",
    "BackboneReport",
    "ByteTokenizer",
    "CheckpointError",
    "DEFAULT_GROUP",
    "ReferenceVF",
    "ReferenceVFConfig",
    "SlotQueries",
    "VFBackbone",
    "check_backbone",
    "load_checkpoint",
    "save_checkpoint",
    "HFVFBackbone",
    "HFVFConfig",
]


def __getattr__(name: str):
    if name in ("HFVFBackbone", "HFVFConfig"):
        from t3vf_rl.modules import hf_backbone

        return getattr(hf_backbone, name)
    raise AttributeError(f"module 't3vf_rl.modules' has no attribute {name!r}")
