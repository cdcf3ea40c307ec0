"""torchrl_edas: Equivariant Data Augmentation from State inputs (EDAS) for TorchRL."""

from torchrl_edas.bounds import TranslationBounds

__all__ = ["TranslationBounds"]
__version__ = "0.1.0"
