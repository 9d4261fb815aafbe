"""Geometry operations: pure torch functions with documented shapes."""

from .knn import KNNResult, knn, nn_sq_dists
from .procrustes import ProcrustesResult, weighted_procrustes
from .ransac import RansacResult, ransac_rigid
from .se3 import (
    apply_transform,
    axis_angle_to_matrix,
    bounded_angle_rotation,
    invert_transform,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    orthonormalize,
    quaternion_to_matrix,
    rotation_angle,
    skew,
    uniform_euler_rotation,
    uniform_rotation,
)

__all__ = [
    "KNNResult",
    "knn",
    "nn_sq_dists",
    "ProcrustesResult",
    "weighted_procrustes",
    "RansacResult",
    "ransac_rigid",
    "skew",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "rotation_angle",
    "make_transform",
    "invert_transform",
    "apply_transform",
    "uniform_rotation",
    "bounded_angle_rotation",
    "uniform_euler_rotation",
    "orthonormalize",
]
