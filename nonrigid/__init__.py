"""nonrigid: non-rigid point cloud and mesh registration (Diff-PCR matcher + NDP back-end).

``nonrigid.register(source, target, ...)`` is the Python form of ``nonrigid run`` (see :mod:`nonrigid.api`).
"""

from .types import Correspondences, Deformation, MeshData, PointCloudPair, RegistrationResult, load_deformation

__version__ = "0.1.0"

__all__ = [
    "Correspondences",
    "Deformation",
    "MeshData",
    "PointCloudPair",
    "Registration",
    "RegistrationResult",
    "load_deformation",
    "register",
    "__version__",
]

_API = ("register", "Registration")


def __getattr__(name: str):
    # nonrigid.api imports the whole pipeline (registry, io, config): only when it is used, so that
    # ``import nonrigid`` stays as light as the types it names.
    if name in _API:
        from . import api

        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
