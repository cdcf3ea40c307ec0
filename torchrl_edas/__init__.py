"""torchrl_edas: Equivariant Data Augmentation from State inputs (EDAS) for TorchRL.

The library, in the order of the algorithm: data (:mod:`.data`), step 1 (:mod:`.dynamics`),
the offsets' bounds (:mod:`.bounds`), step 2 (:mod:`.learner`; in words: :mod:`.report`) and
its check on held-out data (:mod:`.certify`), per-sample validity (:mod:`.validity`), step 3
(:mod:`.augment`, :mod:`.relabel`), networks for any TorchRL loss (:mod:`.networks`), the
losses TorchRL lacks (:mod:`.objectives`), saving and exporting a trained policy
(:mod:`.checkpoint`, :mod:`.export`), and beyond translations: mirrors of the state with their
action maps (:mod:`.mirror`, :mod:`.mirror_augment`), found and certified from a dynamics
model (:mod:`.symmetry_search`).
It needs torch, torchrl, tensordict, tqdm and numpy only; the lab that reproduces the paper
lives in :mod:`torchrl_edas.experiments` (extras).
"""

from torchrl_edas.augment import EquivariantAugment, augment
from torchrl_edas.bounds import TranslationBounds, uniform_offsets
from torchrl_edas.certify import Certificate, certify_bounds
from torchrl_edas.checkpoint import load_policy, policy_checkpoint, save_policy
from torchrl_edas.dynamics import DynamicsModel
from torchrl_edas.export import EXPORT_METADATA, export_policy, exported_inputs, exported_signature
from torchrl_edas.learner import BoundLearner
from torchrl_edas.mirror import Mirror
from torchrl_edas.mirror_augment import MirrorAugment
from torchrl_edas.networks import (
    Standardized,
    goal_conditioned_actor,
    goal_conditioned_qvalue,
    goal_conditioned_value,
    input_statistics,
    standardize_inputs,
)
from torchrl_edas.objectives import CRRLoss
from torchrl_edas.relabel import HindsightRelabel
from torchrl_edas.report import symmetry_report
from torchrl_edas.symmetry_search import MirrorCandidate, MirrorReport, discover_mirrors
from torchrl_edas.validity import ValidityCheck, equivariance_errors

__all__ = [
    "EXPORT_METADATA",
    "BoundLearner",
    "CRRLoss",
    "Certificate",
    "DynamicsModel",
    "EquivariantAugment",
    "HindsightRelabel",
    "Mirror",
    "MirrorAugment",
    "MirrorCandidate",
    "MirrorReport",
    "Standardized",
    "TranslationBounds",
    "ValidityCheck",
    "augment",
    "certify_bounds",
    "discover_mirrors",
    "equivariance_errors",
    "export_policy",
    "exported_inputs",
    "exported_signature",
    "goal_conditioned_actor",
    "goal_conditioned_qvalue",
    "goal_conditioned_value",
    "input_statistics",
    "load_policy",
    "policy_checkpoint",
    "save_policy",
    "standardize_inputs",
    "symmetry_report",
    "uniform_offsets",
]
__version__ = "0.3.0.dev0"
