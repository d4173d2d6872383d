"""VF-VLA modules: the backbone contract, the reference model, heads, checkpoints and the variance estimate.

The HF-transformers backbone (``t3vf_rl.modules.hf_backbone``) is imported lazily:
it needs the ``hf`` extra.
"""

from t3vf_rl._lazy import lazy_getattr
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


# the HF backbone needs the ``hf`` extra: imported on first use
__getattr__ = lazy_getattr(__name__, {"HFVFBackbone": "hf_backbone", "HFVFConfig": "hf_backbone"}, globals())
