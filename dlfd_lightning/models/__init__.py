"""Model parts: per-frame backbones, the per-view encoder, AUG fusion, CAG heads, the RMLP, the normaliser."""

from dlfd_lightning.models.backbones import BACKBONES, FCNN, LeNet, build_backbone
from dlfd_lightning.models.encoder import FrozenEncoder, ViewEncoder, pixels_to_input
from dlfd_lightning.models.fusion import Fusion
from dlfd_lightning.models.heads import DenseHead, RecurrentHead
from dlfd_lightning.models.jacobian import batched_jacobian
from dlfd_lightning.models.normalizer import Normalizer
from dlfd_lightning.models.rmlp import RecurrentMLP, SelfRecurrentLayer

__all__ = [
    "BACKBONES",
    "FCNN",
    "DenseHead",
    "FrozenEncoder",
    "Fusion",
    "LeNet",
    "Normalizer",
    "RecurrentHead",
    "RecurrentMLP",
    "SelfRecurrentLayer",
    "ViewEncoder",
    "batched_jacobian",
    "build_backbone",
    "pixels_to_input",
]
