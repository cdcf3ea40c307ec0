"""torchrl_edas: Equivariant Data Augmentation from State inputs (EDAS) for TorchRL."""

from torchrl_edas.augment import EquivariantAugment, augment
from torchrl_edas.bounds import TranslationBounds
from torchrl_edas.objectives import CRRLoss

__all__ = ["CRRLoss", "EquivariantAugment", "TranslationBounds", "augment"]
__version__ = "0.1.0"
