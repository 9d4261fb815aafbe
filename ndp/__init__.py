"""Neural Deformation Pyramid back-end (Li & Harada, NeurIPS 2022), faithful to the reference.

Public names: the config and its presets, the pyramid (a :class:`nonrigid.types.Deformation`),
the pure losses, the per-level optimiser and the ``ndp`` back-end plugin. See docs/NDP.md.
"""

from .backend import NDPBackend
from .config import LANDMARK_LOSSES, LOSS_MODES, MOTION_TYPES, PRESETS, NDPConfig, preset
from .losses import ChamferTarget, chamfer_l1, landmark_loss, landmark_penalty
from .optimizer import DeformationResult, EarlyStopper, NDPOptimizer, resolve_loss_mode
from .pyramid import NDPLevel, NeuralDeformationPyramid, encode, level_frequency, rotate_axis_angle

__all__ = [
    "NDPConfig", "PRESETS", "preset", "LOSS_MODES", "LANDMARK_LOSSES", "MOTION_TYPES",
    "NDPLevel", "NeuralDeformationPyramid", "encode", "level_frequency", "rotate_axis_angle",
    "chamfer_l1", "ChamferTarget", "landmark_loss", "landmark_penalty",
    "NDPOptimizer", "DeformationResult", "EarlyStopper", "resolve_loss_mode",
    "NDPBackend",
]
