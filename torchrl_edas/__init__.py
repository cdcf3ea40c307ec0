"""torchrl_edas: Equivariant Data Augmentation from State inputs (EDAS) for TorchRL."""

from torchrl_edas.augment import EquivariantAugment, augment
from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.learner import BoundLearner, symmetry_report
from torchrl_edas.objectives import CRRLoss
from torchrl_edas.relabel import HindsightRelabel

__all__ = [
    "BoundLearner",
    "CRRLoss",
    "DynamicsModel",
    "EquivariantAugment",
    "HindsightRelabel",
    "TranslationBounds",
    "augment",
    "symmetry_report",
]
__version__ = "0.1.0"
