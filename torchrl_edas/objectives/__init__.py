"""TorchRL losses that TorchRL does not ship: CRR."""

from torchrl_edas.objectives.crr import CRRLoss

__all__ = ["CRRLoss"]
