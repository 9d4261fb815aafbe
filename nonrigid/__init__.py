"""nonrigid: non-rigid point cloud and mesh registration (Diff-PCR matcher + NDP back-end)."""

from .types import Correspondences, Deformation, MeshData, PointCloudPair, RegistrationResult, load_deformation

__version__ = "0.1.0"

__all__ = [
    "Correspondences",
    "Deformation",
    "MeshData",
    "PointCloudPair",
    "RegistrationResult",
    "load_deformation",
    "__version__",
]
