"""Smooth, known deformations for synthetic pairs (pure numpy).

Three families, each a smooth map R^3 -> R^3 that can be applied to mesh vertices or to any
points (which is how the tests check its Jacobian):

- ``articulated``: linear-blend skinning of a procedural skeleton; joint rotations are drawn
  within per-joint ranges (flex and swing for hips, knees and elbows, ball joints for heads and
  hands), skinning weights
  fall off smoothly with the distance to each bone.
- ``embedded``: an embedded deformation graph (Sumner et al. 2007): nodes on the surface, each
  with a rotation and a translation, blended with normalised Gaussian weights. Node parameters
  are a smooth Gaussian-process draw over the nodes, so neighbouring nodes move alike.
- ``bend_twist``: twist about and bend along the principal axis (Barr 1984).

``sample_deformation`` draws one, and ``rigid_motion`` adds a global rigid motion on top. A
sampled deformation is a small frozen dataclass of parameters with ``__call__(points)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..ops.se3 import axis_angle_to_matrix, bounded_angle_rotation
from .shapes import Skeleton

__all__ = [
    "FAMILIES",
    "skinning_weights",
    "forward_kinematics",
    "linear_blend_skinning",
    "sample_pose",
    "embedded_deformation",
    "bend_twist",
    "rigid_motion",
    "Articulated",
    "EmbeddedGraph",
    "BendTwist",
    "Rigid",
    "Composed",
    "FamilyAmplitudes",
    "sample_articulated",
    "sample_embedded",
    "sample_bend_twist",
    "sample_rigid",
    "sample_deformation",
    "available_families",
]

FAMILIES = ("articulated", "embedded", "bend_twist")


#: Below this rotation angle (rad) Rodrigues uses its Taylor series; the pairs were generated with it.
_SERIES_BELOW = 1e-6


def _capsule_distances(points: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(P, B) signed distance of each point to each bone's tapered capsule (``skeleton.radii``)."""
    heads, ab = skeleton.heads, skeleton.tails - skeleton.heads  # (B, 3)
    ap = points[:, None, :] - heads[None]  # (P, B, 3)
    h = np.clip(np.einsum("pbk,bk->pb", ap, ab) / np.maximum(np.einsum("bk,bk->b", ab, ab), 1e-12), 0.0, 1.0)
    radius = skeleton.radii[None, :, 0] + h * (skeleton.radii[None, :, 1] - skeleton.radii[None, :, 0])
    return np.linalg.norm(ap - h[..., None] * ab[None], axis=-1) - radius


def skinning_weights(points: np.ndarray, skeleton: Skeleton, falloff: float) -> np.ndarray:
    """Smooth skinning weights from bone distances.

    ``w_b ∝ exp(-((d_b - d_min) / falloff)²)`` with ``d_b`` the signed distance to bone b's body
    (a tapered capsule of ``skeleton.radii``) and ``d_min`` the smallest one: continuous in the
    point (``d_min`` is), 1 on the nearest body part away from joints and blended over about
    ``falloff`` metres where two parts are about equally near.

    Args:
        points: (P, 3); skeleton: B bones; falloff: metres (> 0).
    Returns:
        (P, B) float64, rows sum to 1.
    """
    if falloff <= 0:
        raise ValueError(f"falloff must be > 0, got {falloff}")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {points.shape}")
    dist = _capsule_distances(points, skeleton)
    logits = -(((dist - dist.min(axis=1, keepdims=True)) / falloff) ** 2)
    w = np.exp(logits)
    return w / w.sum(axis=1, keepdims=True)


def forward_kinematics(skeleton: Skeleton, local_rotations: np.ndarray) -> np.ndarray:
    """Global (B, 4, 4) bone transforms: each bone turns by its local rotation about its head joint
    in the rest pose, and carries all its descendants with it.

    Args:
        local_rotations: (B, 3, 3) rest-frame rotations about each bone's head.
    """
    num = skeleton.num_bones
    if local_rotations.shape != (num, 3, 3):
        raise ValueError(f"local_rotations must be ({num}, 3, 3), got {local_rotations.shape}")
    out = np.zeros((num, 4, 4))
    for b in range(num):
        local = np.eye(4)
        local[:3, :3] = local_rotations[b]
        local[:3, 3] = skeleton.heads[b] - local_rotations[b] @ skeleton.heads[b]
        parent = skeleton.parents[b]
        out[b] = local if parent < 0 else out[parent] @ local
    return out


def linear_blend_skinning(points: np.ndarray, weights: np.ndarray, transforms: np.ndarray) -> np.ndarray:
    """``v' = Σ_b w_b(v) (R_b v + t_b)``.

    Args:
        points: (P, 3); weights: (P, B); transforms: (B, 4, 4).
    Returns:
        (P, 3) float64.
    """
    moved = np.einsum("bij,pj->pbi", transforms[:, :3, :3], points) + transforms[None, :, :3, 3]  # (P, B, 3)
    return np.einsum("pb,pbi->pi", weights, moved)


def sample_pose(skeleton: Skeleton, rng: np.random.Generator, amplitude: float = 1.0) -> np.ndarray:
    """(B, 3, 3) random joint rotations within ``amplitude`` × each joint's range.

    Hinge-like joints: a flex angle uniform in ``amplitude * flex`` about the hinge axis, then a
    swing angle uniform in ``amplitude * swing`` about ``cross(bone, hinge)`` (both in the rest
    frame). Ball joints: a uniformly random axis and an angle uniform in [0, amplitude * cone].
    The root stays put (the global motion is added separately).
    """
    rots = np.repeat(np.eye(3)[None], skeleton.num_bones, axis=0)
    for b in range(skeleton.num_bones):
        if skeleton.parents[b] < 0:
            continue
        flex_lo, flex_hi = amplitude * skeleton.flex[b]
        axis = skeleton.hinge_axes[b]
        if np.linalg.norm(axis) == 0:
            if flex_hi > 0:
                rots[b] = bounded_angle_rotation(rng, flex_hi)
            continue
        rot = np.eye(3)
        if flex_hi > flex_lo:
            rot = axis_angle_to_matrix(axis * rng.uniform(flex_lo, flex_hi), _SERIES_BELOW)
        swing_lo, swing_hi = amplitude * skeleton.swing[b]
        swing_axis = np.cross(skeleton.tails[b] - skeleton.heads[b], axis)
        if swing_hi > swing_lo and np.linalg.norm(swing_axis) > 1e-9:
            swing_axis /= np.linalg.norm(swing_axis)
            rot = axis_angle_to_matrix(swing_axis * rng.uniform(swing_lo, swing_hi), _SERIES_BELOW) @ rot
        rots[b] = rot
    return rots


def embedded_deformation(
    points: np.ndarray, nodes: np.ndarray, rotations: np.ndarray, translations: np.ndarray, sigma: float
) -> np.ndarray:
    """``v' = Σ_k w_k(v) [R_k (v - g_k) + g_k + t_k]`` with ``w_k ∝ exp(-|v - g_k|² / 2σ²)``.

    Args:
        points: (P, 3); nodes: (K, 3) g_k; rotations: (K, 3, 3); translations: (K, 3); sigma: metres.
    Returns:
        (P, 3) float64. The weights are normalised with a log-sum-exp shift, so far points are
        still well defined (they follow their nearest nodes).
    """
    points = np.asarray(points, dtype=np.float64)
    sq = ((points[:, None, :] - nodes[None]) ** 2).sum(-1)  # (P, K)
    logits = -(sq - sq.min(axis=1, keepdims=True)) / (2.0 * sigma**2)
    w = np.exp(logits)
    w /= w.sum(axis=1, keepdims=True)
    local = np.einsum("kij,pkj->pki", rotations, points[:, None, :] - nodes[None]) + (nodes + translations)[None]
    return np.einsum("pk,pki->pi", w, local)


def bend_twist(
    points: np.ndarray, center: np.ndarray, axis: np.ndarray, bend_dir: np.ndarray, curvature: float, twist_rate: float
) -> np.ndarray:
    """Twist about, then bend along, an axis through ``center``.

    With s the coordinate along ``axis`` and y along ``bend_dir`` (⊥ axis): the twist turns the
    cross-section at s by ``twist_rate * s`` radians; the bend maps the axis onto a circle of
    radius 1/curvature in the (axis, bend_dir) plane, Barr's bend, whose Jacobian determinant is
    ``1 - curvature * y`` (positive while ``y < 1 / curvature``).

    Args:
        points: (P, 3); center: (3,); axis, bend_dir: (3,) orthonormal; curvature: 1/m; twist_rate: rad/m.
    Returns:
        (P, 3) float64.
    """
    points = np.asarray(points, dtype=np.float64)
    a = np.asarray(axis, dtype=np.float64)
    e = np.asarray(bend_dir, dtype=np.float64)
    n = np.cross(a, e)
    rel = points - center
    s, y, z = rel @ a, rel @ e, rel @ n
    phi = twist_rate * s
    y, z = np.cos(phi) * y - np.sin(phi) * z, np.sin(phi) * y + np.cos(phi) * z
    if abs(curvature) > 1e-9:
        theta = curvature * s
        radius = 1.0 / curvature - y
        s, y = radius * np.sin(theta), 1.0 / curvature - radius * np.cos(theta)
    return center + s[:, None] * a + y[:, None] * e + z[:, None] * n


def rigid_motion(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray, center: np.ndarray) -> np.ndarray:
    """``R (v - c) + c + t`` for (P, 3) points -> (P, 3)."""
    points = np.asarray(points, dtype=np.float64)
    return (points - center) @ rotation.T + center + translation


# --------------------------------------------------------------------------------------------
# sampled deformations (parameters + __call__)


@dataclass(frozen=True)
class Articulated:
    """A skeleton pose applied with linear-blend skinning (weights from the rest skeleton)."""

    skeleton: Skeleton
    local_rotations: np.ndarray
    falloff: float
    family: str = "articulated"

    def __call__(self, points: np.ndarray) -> np.ndarray:
        weights = skinning_weights(points, self.skeleton, self.falloff)
        return linear_blend_skinning(np.asarray(points, float), weights, forward_kinematics(self.skeleton, self.local_rotations))


@dataclass(frozen=True)
class EmbeddedGraph:
    """An embedded deformation graph (see :func:`embedded_deformation`)."""

    nodes: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    sigma: float
    family: str = "embedded"

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return embedded_deformation(points, self.nodes, self.rotations, self.translations, self.sigma)


@dataclass(frozen=True)
class BendTwist:
    """A bend + twist (see :func:`bend_twist`)."""

    center: np.ndarray
    axis: np.ndarray
    bend_dir: np.ndarray
    curvature: float
    twist_rate: float
    family: str = "bend_twist"

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return bend_twist(points, self.center, self.axis, self.bend_dir, self.curvature, self.twist_rate)


@dataclass(frozen=True)
class Rigid:
    """A rigid motion about ``center``."""

    rotation: np.ndarray
    translation: np.ndarray
    center: np.ndarray
    family: str = "rigid"

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return rigid_motion(points, self.rotation, self.translation, self.center)


@dataclass(frozen=True)
class Composed:
    """``parts[-1](... parts[0](points))``; ``family`` is the first part's."""

    parts: tuple

    @property
    def family(self) -> str:
        return self.parts[0].family if self.parts else "identity"

    def __call__(self, points: np.ndarray) -> np.ndarray:
        out = np.asarray(points, dtype=np.float64)
        for part in self.parts:
            out = part(out)
        return out


@dataclass(frozen=True)
class FamilyAmplitudes:
    """Largest motion of each family at amplitude 1 (each draw takes a random share of it).

    Fields:
        joint_scale: multiplies every skeleton joint range (ranges are 6-50 degrees).
        skin_falloff: skinning blend width as a share of the shape's largest side.
        embedded_angle_deg: largest node rotation of the deformation graph.
        embedded_shift: largest node translation, share of the shape's largest side.
        embedded_nodes: number of graph nodes.
        embedded_length: correlation length of node motions, share of the largest side.
        bend_deg: largest total bend angle over the shape's length.
        twist_deg: largest total twist angle over the shape's length.
        rigid_angle_deg: largest global rotation on top (part of s2t_flow).
        rigid_shift: largest global translation on top, metres.
    """

    joint_scale: float = 1.0
    skin_falloff: float = 0.05
    embedded_angle_deg: float = 30.0
    embedded_shift: float = 0.08
    embedded_nodes: int = 24
    embedded_length: float = 0.5
    bend_deg: float = 70.0
    twist_deg: float = 60.0
    rigid_angle_deg: float = 15.0
    rigid_shift: float = 0.1


def _farthest_points(points: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """(k, 3) farthest-point sample of (P, 3) points from a random start."""
    k = min(k, len(points))
    chosen = [int(rng.integers(len(points)))]
    dist = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return points[chosen]


def _smooth_field(nodes: np.ndarray, length: float, rng: np.random.Generator) -> np.ndarray:
    """(K, 3) Gaussian-process draw over the nodes (squared-exponential kernel), scaled so that the
    largest row has norm 1."""
    sq = ((nodes[:, None] - nodes[None]) ** 2).sum(-1)
    cov = np.exp(-sq / (2.0 * length**2)) + 1e-6 * np.eye(len(nodes))
    draw = np.linalg.cholesky(cov) @ rng.standard_normal((len(nodes), 3))
    return draw / max(np.linalg.norm(draw, axis=1).max(), 1e-12)


def _extent(vertices: np.ndarray) -> float:
    return float(np.ptp(vertices, axis=0).max())


def sample_articulated(vertices, skeleton: Skeleton, rng, amplitude: float = 1.0, amps: FamilyAmplitudes = FamilyAmplitudes()) -> Articulated:
    """A random pose of ``skeleton`` (see :func:`sample_pose`)."""
    rots = sample_pose(skeleton, rng, amplitude * amps.joint_scale)
    return Articulated(skeleton, rots, amps.skin_falloff * _extent(vertices))


def sample_embedded(vertices, rng, amplitude: float = 1.0, amps: FamilyAmplitudes = FamilyAmplitudes()) -> EmbeddedGraph:
    """A random smooth deformation graph on the surface ``vertices`` (V, 3)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    extent = _extent(vertices)
    nodes = _farthest_points(vertices, amps.embedded_nodes, rng)
    nn = np.sqrt(((nodes[:, None] - nodes[None]) ** 2).sum(-1) + np.eye(len(nodes)) * 1e12).min(axis=1)
    sigma = float(np.median(nn))
    length = amps.embedded_length * extent
    angle = amplitude * np.deg2rad(amps.embedded_angle_deg) * rng.uniform(0.4, 1.0)
    shift = amplitude * amps.embedded_shift * extent * rng.uniform(0.4, 1.0)
    rotations = axis_angle_to_matrix(angle * _smooth_field(nodes, length, rng), _SERIES_BELOW)
    translations = shift * _smooth_field(nodes, length, rng)
    return EmbeddedGraph(nodes, rotations, translations, sigma)


def sample_bend_twist(vertices, rng, amplitude: float = 1.0, amps: FamilyAmplitudes = FamilyAmplitudes()) -> BendTwist:
    """A random bend + twist along the principal axis of ``vertices`` (V, 3).

    The curvature is capped so that the bend's Jacobian stays above 0.5 everywhere on the shape.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    center = vertices.mean(axis=0)
    rel = vertices - center
    _, _, vt = np.linalg.svd(rel, full_matrices=False)
    axis = vt[0]
    angle = rng.uniform(0, 2 * np.pi)
    bend_dir = np.cos(angle) * vt[1] + np.sin(angle) * vt[2]
    s = rel @ axis
    half_length = max(float(np.abs(s).max()), 1e-6)
    bend = amplitude * np.deg2rad(amps.bend_deg) * rng.uniform(0.3, 1.0) * rng.choice([-1.0, 1.0])
    curvature = bend / half_length
    y = rel @ bend_dir
    reach = float(np.max(np.sign(curvature) * y)) if curvature else 0.0
    if reach > 0 and abs(curvature) * reach > 0.5:
        curvature = np.sign(curvature) * 0.5 / reach
    twist = amplitude * np.deg2rad(amps.twist_deg) * rng.uniform(-1.0, 1.0)
    return BendTwist(center, axis, bend_dir, float(curvature), float(twist / (2 * half_length)))


def sample_rigid(vertices, rng, amplitude: float = 1.0, amps: FamilyAmplitudes = FamilyAmplitudes()) -> Rigid:
    """A random rigid motion about the centroid of ``vertices``."""
    vertices = np.asarray(vertices, dtype=np.float64)
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    return Rigid(
        bounded_angle_rotation(rng, amplitude * np.deg2rad(amps.rigid_angle_deg)),
        direction * rng.uniform(0.0, amplitude * amps.rigid_shift),
        vertices.mean(axis=0),
    )


def available_families(skeleton: Optional[Skeleton]) -> tuple:
    """Families that apply to a shape: ``articulated`` needs a skeleton."""
    return FAMILIES if skeleton is not None else tuple(f for f in FAMILIES if f != "articulated")


def sample_deformation(
    family: str,
    vertices: np.ndarray,
    rng: np.random.Generator,
    *,
    skeleton: Optional[Skeleton] = None,
    amplitude: float = 1.0,
    amps: FamilyAmplitudes = FamilyAmplitudes(),
    rigid: bool = True,
):
    """Draw one deformation of ``family`` for a shape with rest ``vertices`` (V, 3), with a random
    global rigid motion on top when ``rigid``. Returns a callable ``(P, 3) -> (P, 3)``."""
    if family == "articulated":
        if skeleton is None:
            raise ValueError("the articulated family needs a skeleton (procedural shapes have one)")
        core = sample_articulated(vertices, skeleton, rng, amplitude, amps)
    elif family == "embedded":
        core = sample_embedded(vertices, rng, amplitude, amps)
    elif family == "bend_twist":
        core = sample_bend_twist(vertices, rng, amplitude, amps)
    else:
        raise ValueError(f"unknown deformation family {family!r}; expected one of {', '.join(FAMILIES)}")
    parts = (core, sample_rigid(vertices, rng, amplitude, amps)) if rigid else (core,)
    return Composed(parts)
