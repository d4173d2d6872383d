"""TorchRL transforms of T3VF: the action variance, the gate, the familiarity test, the delayed pairing, slots, instruction tokens, finiteness."""

from t3vf_rl.transforms.action_variance import ActionVarianceTransform
from t3vf_rl.transforms.familiarity import FamiliarityGate, frame_descriptor
from t3vf_rl.transforms.finite import FiniteCheck, NonFiniteError
from t3vf_rl.transforms.gate import GATE_MODES, RollingQuantileGate
from t3vf_rl.transforms.pairing import DelayedPairing
from t3vf_rl.transforms.slot import AdaptationSlot
from t3vf_rl.transforms.tokenize import TokenizeInstruction

__all__ = [
    "ActionVarianceTransform",
    "RollingQuantileGate",
    "FamiliarityGate",
    "frame_descriptor",
    "GATE_MODES",
    "DelayedPairing",
    "AdaptationSlot",
    "TokenizeInstruction",
    "FiniteCheck",
    "NonFiniteError",
]
