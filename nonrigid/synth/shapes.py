"""Shapes for synthetic pairs: procedural articulated creatures, bundled meshes and user meshes.

A procedural creature is a set of capsules (tapered) and ellipsoids hung on a skeleton of bones
(spine, legs, arms, neck, head, tail ...). The primitives' signed distance functions are merged
with a smooth minimum and the zero level set is extracted with VTK's flying-edges marching cubes
(through pyvista, already a dependency), which gives one closed 2-manifold mesh. The skeleton is
returned with the mesh so that the articulated deformation family can pose it.

World frame of every shape: z up, x forward; the rest shape stands on z = 0 and is centred on the
z axis. Sizes are metres, drawn like DeformingThings4D characters (largest extent 0.5-2 m).
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError

__all__ = [
    "CREATURE_KINDS",
    "Skeleton",
    "Shape",
    "make_creature",
    "bundled_mesh_paths",
    "load_mesh_shape",
    "expand_mesh_inputs",
    "normalize_shape",
]

CREATURE_KINDS = ("quadruped", "biped", "hexapod", "serpent")


@dataclass(frozen=True)
class Skeleton:
    """Bones of an articulated shape, each parent listed before its children.

    A joint turns its bone (and everything below it) about the bone's head. Hinge-like joints
    have a flex axis with an angle range, plus an optional swing about the axis normal to the
    bone and the flex axis (``normalize(cross(tail - head, hinge_axis))``), so a hip can swing a
    leg outward more than inward. A ball joint (zero ``hinge_axes``) turns about any axis by at
    most ``flex[:, 1]``.

    Fields:
        heads: (B, 3) float pivot joint of each bone (where it hangs on its parent).
        tails: (B, 3) float far end of each bone.
        parents: (B,) int64 parent bone, -1 for the root.
        hinge_axes: (B, 3) float unit flex axis, or zeros for a ball joint.
        flex: (B, 2) float [lowest, highest] flex angle at amplitude 1, radians; for a ball joint
            ``flex[:, 1]`` is the cone angle. [0, 0] keeps the bone rigid with its parent.
        swing: (B, 2) float [lowest, highest] swing angle, radians (hinge-like joints only).
        radii: (B, 2) float body thickness around the bone at its head and tail (metres); the
            skinning weights compare distances to these tapered capsules, not to the bare bones,
            so a point on a thick body is not claimed by a thin limb that passes close to it.
        names: one name per bone.
    """

    heads: np.ndarray
    tails: np.ndarray
    parents: np.ndarray
    hinge_axes: np.ndarray
    flex: np.ndarray
    swing: np.ndarray
    radii: np.ndarray
    names: tuple

    def __post_init__(self) -> None:
        b = len(self.names)
        for label, arr, shape in (
            ("heads", self.heads, (b, 3)), ("tails", self.tails, (b, 3)), ("parents", self.parents, (b,)),
            ("hinge_axes", self.hinge_axes, (b, 3)), ("flex", self.flex, (b, 2)), ("swing", self.swing, (b, 2)),
            ("radii", self.radii, (b, 2)),
        ):
            if np.asarray(arr).shape != shape:
                raise ValueError(f"Skeleton.{label} must be {shape}, got {np.asarray(arr).shape}")
        parents = np.asarray(self.parents)
        if b and (parents[0] != -1 or np.any(parents[1:] >= np.arange(1, b)) or np.any(parents[1:] < 0)):
            raise ValueError("Skeleton bones must be in parent-before-child order with a single root at index 0")

    @property
    def num_bones(self) -> int:
        return len(self.names)

    def transformed(self, scale: float, offset: np.ndarray) -> "Skeleton":
        """The skeleton after ``x -> scale * x + offset`` (the same map as its mesh)."""
        offset = np.asarray(offset, dtype=np.float64)
        return replace(self, heads=self.heads * scale + offset, tails=self.tails * scale + offset, radii=self.radii * scale)


@dataclass
class Shape:
    """A mesh that synthetic pairs are rendered from.

    Fields:
        name: identity used for splits and folder names (``quadruped_0003``, ``pyvista_ant``, ...).
        vertices: (V, 3) float64 rest-pose vertices, metres, z up, standing on z = 0.
        faces: (F, 3) int64 triangles.
        skeleton: bones for the articulated family, or None (file meshes).
        source: where it came from (``procedural:quadruped``, ``pyvista:ant``, a file path).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    skeleton: Optional[Skeleton] = None
    source: str = ""
    meta: dict = field(default_factory=dict)

    @property
    def extent(self) -> float:
        """Largest bounding-box side in metres."""
        return float(np.ptp(self.vertices, axis=0).max())


# --------------------------------------------------------------------------------------------
# signed distance primitives (approximate but smooth, which is all a smooth union needs)


def _sdf_capsule(p: np.ndarray, a: np.ndarray, b: np.ndarray, ra: float, rb: float) -> np.ndarray:
    """Tapered capsule: distance to the segment a-b minus a radius interpolated along it. (P,)"""
    ab = b - a
    h = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    closest = a + h[:, None] * ab
    return np.linalg.norm(p - closest, axis=1) - (ra + (rb - ra) * h)


def _sdf_ellipsoid(p: np.ndarray, center: np.ndarray, radii: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Ellipsoid with semi-axes ``radii`` along the columns of ``rot``; first-order distance. (P,)"""
    q = (p - center) @ rot  # coordinates along the ellipsoid's axes
    k0 = np.linalg.norm(q / radii, axis=1)
    k1 = np.linalg.norm(q / (radii * radii), axis=1)
    return np.where(k1 > 1e-12, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -radii.min())


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (C1): blends the two surfaces within distance ``k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


class _Builder:
    """Collects bones and the primitives hung on them, then meshes the smooth union."""

    def __init__(self) -> None:
        self.heads, self.tails, self.parents, self.hinges, self.flex, self.swing, self.names = [], [], [], [], [], [], []
        self.radii: list = []
        self.prims: list = []

    def bone(self, name, head, tail, parent, flex=0.0, hinge=None, swing=None, radii=None, thickness=None) -> int:
        """Add a bone (and a tapered capsule along it when ``radii`` = (r_head, r_tail)).

        ``flex`` and ``swing`` are degrees: a number x means [-x, x], a pair is [lo, hi]; with
        ``hinge`` None the joint is a ball joint of cone angle ``max(flex)``. ``thickness``
        (r_head, r_tail) is the body around the bone for skinning, ``radii`` by default (give it
        for bones whose body is an ellipsoid).
        """
        def rng_deg(value):
            lo, hi = (-value, value) if np.isscalar(value) else value
            return np.deg2rad([lo, hi])

        self.heads.append(np.asarray(head, dtype=np.float64))
        self.tails.append(np.asarray(tail, dtype=np.float64))
        self.parents.append(parent)
        self.hinges.append(np.zeros(3) if hinge is None else _unit(hinge))
        self.flex.append(rng_deg(flex))
        self.swing.append(rng_deg(0.0 if swing is None else swing))
        self.names.append(name)
        body = thickness if thickness is not None else radii if radii is not None else (0.0, 0.0)
        self.radii.append(np.asarray(body, dtype=np.float64))
        if radii is not None:
            self.prims.append(("capsule", self.heads[-1], self.tails[-1], float(radii[0]), float(radii[1])))
        return len(self.names) - 1

    def ellipsoid(self, center, radii, rot=None) -> None:
        self.prims.append(("ellipsoid", np.asarray(center, float), np.asarray(radii, float), np.eye(3) if rot is None else rot))

    def capsule(self, a, b, ra, rb) -> None:
        self.prims.append(("capsule", np.asarray(a, float), np.asarray(b, float), float(ra), float(rb)))

    def skeleton(self) -> Skeleton:
        return Skeleton(
            heads=np.stack(self.heads), tails=np.stack(self.tails), parents=np.asarray(self.parents, dtype=np.int64),
            hinge_axes=np.stack(self.hinges), flex=np.stack(self.flex), swing=np.stack(self.swing),
            radii=np.stack(self.radii), names=tuple(self.names),
        )

    def _prim_bounds(self, prim) -> tuple[np.ndarray, np.ndarray]:
        if prim[0] == "capsule":
            r = max(prim[3], prim[4])
            return np.minimum(prim[1], prim[2]) - r, np.maximum(prim[1], prim[2]) + r
        r = prim[2].max()
        return prim[1] - r, prim[1] + r

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        boxes = [self._prim_bounds(prim) for prim in self.prims]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    def sdf_grid(self, axes: list, blend: float) -> np.ndarray:
        """Smooth union on the grid ``axes`` (3 sorted 1-D arrays) -> (nx, ny, nz).

        Each primitive is evaluated only inside its bounding box grown by ``2 * blend``; elsewhere
        it counts as exactly that far away. That changes the field only where it exceeds
        ``2 * blend`` > 0, so the zero level set is the same as with the full evaluation.
        """
        margin = 2.0 * blend
        out = np.full([len(a) for a in axes], margin)
        for prim in self.prims:
            lo, hi = self._prim_bounds(prim)
            sl = tuple(slice(np.searchsorted(a, lo[i] - margin), np.searchsorted(a, hi[i] + margin, side="right"))
                       for i, a in enumerate(axes))
            sub = np.meshgrid(axes[0][sl[0]], axes[1][sl[1]], axes[2][sl[2]], indexing="ij")
            pts = np.stack([g.ravel() for g in sub], axis=1)
            if not len(pts):
                continue
            d = _sdf_capsule(pts, *prim[1:]) if prim[0] == "capsule" else _sdf_ellipsoid(pts, *prim[1:])
            block = out[sl]
            out[sl] = _smooth_min(block.ravel(), np.minimum(d, margin), blend).reshape(block.shape)
        return out


def _mesh_level_set(builder: _Builder, resolution: int, blend: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero level set of the builder's smooth union on a grid with ``resolution`` cells along the
    longest side -> (vertices (V, 3), faces (F, 3)), the largest connected piece, outward-facing."""
    import pyvista as pv
    import trimesh

    lo, hi = builder.bounds()
    spacing = float((hi - lo).max()) / resolution
    lo = lo - 3 * spacing
    hi = hi + 3 * spacing
    dims = np.ceil((hi - lo) / spacing).astype(int) + 1
    axes = [lo[i] + spacing * np.arange(dims[i]) for i in range(3)]
    values = builder.sdf_grid(axes, blend).ravel(order="F")  # x fastest, as VTK orders points
    grid = pv.ImageData(dimensions=tuple(int(d) for d in dims), spacing=(spacing,) * 3, origin=tuple(lo))
    grid.point_data["sdf"] = values
    surf = grid.contour([0.0], scalars="sdf", method="flying_edges").triangulate().clean()
    vertices = np.asarray(surf.points, dtype=np.float64)
    faces = np.asarray(surf.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pieces = mesh.split(only_watertight=False)
    if len(pieces) > 1:
        mesh = max(pieces, key=lambda m: len(m.faces))
    mesh.remove_unreferenced_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# creature recipes: x forward, y left, z up, body length about 1 (rescaled afterwards).
# Joint ranges are degrees at amplitude 1; sy = +1 on the left side, -1 on the right. For a limb
# hanging along -z with flex axis y, the swing axis is +x and a positive swing moves the limb
# towards +y, so "outward" is +sy.

_Y = (0.0, 1.0, 0.0)
_Z = (0.0, 0.0, 1.0)


def _outward(sy: float, outward: float, inward: float) -> tuple[float, float]:
    """Swing range that lets a limb move ``outward`` degrees away from the body, ``inward`` towards it."""
    return (-inward, outward) if sy > 0 else (-outward, inward)


def _quadruped(rng: np.random.Generator, b: _Builder) -> None:
    length = rng.uniform(0.8, 1.4)
    r_rear = rng.uniform(0.15, 0.24)
    r_front = r_rear * rng.uniform(0.9, 1.3)
    leg = rng.uniform(0.45, 0.9)
    z = leg + 0.3 * r_rear
    rear, mid, front = np.array([-length / 2, 0, z]), np.array([0.0, 0, z]), np.array([length / 2, 0, z])
    r_mid = 0.5 * (r_rear + r_front)
    hips = b.bone("hips", rear, mid, -1, radii=(r_rear, r_mid))
    chest = b.bone("chest", mid, front, hips, flex=10, hinge=_Y, swing=10, radii=(r_mid, r_front))
    for end, parent, r_body in (("hind", hips, r_rear), ("fore", chest, r_front)):
        x = (-1 if end == "hind" else 1) * (length / 2 - 0.7 * r_body)
        knee_dx = (1 if end == "hind" else -1) * rng.uniform(0.0, 0.08) * leg
        r_thigh, r_shin = 0.42 * r_body, 0.25 * r_body
        for side, sy in (("l", 1), ("r", -1)):
            hip = np.array([x, sy * 0.55 * r_body, z - 0.35 * r_body])
            knee = np.array([x + knee_dx, sy * 0.6 * r_body, 0.5 * leg])
            ankle = np.array([x, sy * 0.6 * r_body, 0.12 * leg])
            toe = ankle + np.array([0.18 * leg * (1 if end == "fore" else 0.8), 0, -0.08 * leg])
            toe[2] = max(toe[2], r_shin * 0.8)
            thigh = b.bone(f"{end}_thigh_{side}", hip, knee, parent, flex=30, hinge=_Y, swing=_outward(sy, 12, 3),
                           radii=(r_thigh, r_shin * 1.1))
            shin = b.bone(f"{end}_shin_{side}", knee, ankle, thigh, flex=(-15, 40), hinge=_Y, radii=(r_shin * 1.1, r_shin))
            b.bone(f"{end}_foot_{side}", ankle, toe, shin, flex=20, hinge=_Y, radii=(r_shin, 0.8 * r_shin))
    angle = np.deg2rad(rng.uniform(20, 65))
    neck_len = rng.uniform(0.25, 0.6)
    neck_start = front + np.array([-0.25 * r_front, 0, 0.25 * r_front])
    neck_end = neck_start + neck_len * np.array([np.cos(angle), 0, np.sin(angle)])
    neck = b.bone("neck", neck_start, neck_end, chest, flex=30, hinge=_Y, swing=25, radii=(0.6 * r_front, 0.4 * r_front))
    tilt = np.deg2rad(rng.uniform(-45, 0))
    head_len = rng.uniform(0.22, 0.38)
    head_dir = np.array([np.cos(tilt), 0, np.sin(tilt)])
    head_w, head_h = rng.uniform(0.3, 0.45, size=2) * head_len
    head = b.bone("head", neck_end, neck_end + head_len * head_dir, neck, flex=25, hinge=_Y, swing=20,
                  thickness=(0.5 * (head_w + head_h),) * 2)
    b.ellipsoid(neck_end + 0.45 * head_len * head_dir, [0.55 * head_len, head_w, head_h], _rot_y(-tilt))
    if rng.random() < 0.6:  # ears or horns, rigid with the head
        ear_len = rng.uniform(0.1, 0.25)
        for sy in (1, -1):
            base = neck_end + np.array([0.05 * head_len, sy * 0.2 * head_len, 0.25 * head_len])
            tip = base + ear_len * _unit([-0.3, sy * 0.5, 1.0])
            b.bone(f"ear_{'l' if sy > 0 else 'r'}", base, tip, head, radii=(0.06, 0.025))
    if rng.random() < 0.8:
        _tail(rng, b, rear + np.array([0.2 * r_rear, 0, 0.3 * r_rear]), hips, 0.35 * r_rear, length)


def _tail(rng, b: _Builder, start, parent, radius, body_length) -> None:
    segments = int(rng.integers(2, 4))
    total = rng.uniform(0.3, 0.9) * body_length
    pitch = np.deg2rad(rng.uniform(-50, 35))
    direction = np.array([-np.cos(pitch), 0, np.sin(pitch)])
    bend = np.deg2rad(rng.uniform(-20, 20))
    point, r = np.asarray(start, float), radius
    for k in range(segments):
        end = point + total / segments * direction
        r_next = max(radius * (1 - (k + 1) / (segments + 0.5)), 0.025)
        parent = b.bone(f"tail_{k}", point, end, parent, flex=25, hinge=_Y, swing=30, radii=(r, r_next))
        direction = _rot_y(bend) @ direction
        point, r = end, r_next


def _biped(rng: np.random.Generator, b: _Builder) -> None:
    leg = rng.uniform(0.7, 0.95)
    torso = rng.uniform(0.5, 0.7)
    r_torso = rng.uniform(0.13, 0.2)
    r_thigh = rng.uniform(0.35, 0.5) * r_torso
    hip_w = r_thigh + rng.uniform(0.15, 0.35) * r_torso  # a gap between the legs
    pelvis_top = np.array([0, 0, leg + 0.5 * torso])
    pelvis = b.bone("pelvis", [0, 0, leg], pelvis_top, -1, radii=(r_torso, 0.9 * r_torso))
    top = np.array([0, 0, leg + torso])
    chest = b.bone("chest", pelvis_top, top, pelvis, flex=(-5, 20), hinge=_Y, swing=10,
                   radii=(0.9 * r_torso, rng.uniform(0.9, 1.2) * r_torso))
    for side, sy in (("l", 1), ("r", -1)):
        hip = np.array([0, sy * hip_w, leg + 0.05])
        knee = np.array([0.04 * leg, sy * hip_w, 0.5 * leg])
        ankle = np.array([0, sy * hip_w, 0.08 * leg])
        toe = ankle + np.array([0.2 * leg, 0, -0.03 * leg])
        # negative flex about +y swings the thigh forward (a step)
        thigh = b.bone(f"thigh_{side}", hip, knee, pelvis, flex=(-35, 20), hinge=_Y, swing=_outward(sy, 15, 2),
                       radii=(r_thigh, 0.75 * r_thigh))
        shin = b.bone(f"shin_{side}", knee, ankle, thigh, flex=(0, 50), hinge=_Y, radii=(0.75 * r_thigh, 0.55 * r_thigh))
        b.bone(f"foot_{side}", ankle, toe, shin, flex=15, hinge=_Y, radii=(0.55 * r_thigh, 0.45 * r_thigh))
    arm = rng.uniform(0.45, 0.7) * (leg + torso) * 0.6
    abduct = np.deg2rad(rng.uniform(25, 50))
    r_arm = rng.uniform(0.25, 0.35) * r_torso
    for side, sy in (("l", 1), ("r", -1)):
        shoulder = top + np.array([0, sy * (r_torso + 0.6 * r_arm), -0.1 * torso])
        down = np.array([0.0, sy * np.sin(abduct), -np.cos(abduct)])
        elbow = shoulder + 0.5 * arm * down
        fore_dir = _unit(down + np.array([0.25, 0, 0]))
        wrist = elbow + 0.5 * arm * fore_dir
        upper = b.bone(f"upper_arm_{side}", shoulder, elbow, chest, flex=35, hinge=_Y, swing=_outward(sy, 30, 10),
                       radii=(r_arm, 0.85 * r_arm))
        # the elbow flexes forward: positive angle about cross(down, x) moves the hand towards +x
        fore = b.bone(f"forearm_{side}", elbow, wrist, upper, flex=(0, 50), hinge=np.cross(down, [1.0, 0, 0]),
                      radii=(0.85 * r_arm, 0.7 * r_arm))
        b.bone(f"hand_{side}", wrist, wrist + 0.12 * arm * fore_dir, fore, flex=20, thickness=(0.9 * r_arm, 0.9 * r_arm))
        b.ellipsoid(wrist + 0.07 * arm * fore_dir, [1.1 * r_arm, 0.7 * r_arm, 1.3 * r_arm])
    r_head = rng.uniform(0.09, 0.14) * (leg + torso) / 1.4
    neck_top = top + np.array([0, 0, 0.6 * r_head])
    neck = b.bone("neck", top, neck_top, chest, flex=20, radii=(0.45 * r_head, 0.45 * r_head))
    b.bone("head", neck_top, neck_top + np.array([0, 0, 2 * r_head]), neck, flex=25, thickness=(r_head, r_head))
    b.ellipsoid(neck_top + np.array([0.1 * r_head, 0, r_head]), [1.1 * r_head, 0.9 * r_head, 1.15 * r_head])
    if rng.random() < 0.3:
        _tail(rng, b, np.array([-0.6 * r_torso, 0, leg + 0.1]), pelvis, 0.5 * r_torso, 1.0)


def _hexapod(rng: np.random.Generator, b: _Builder) -> None:
    h = rng.uniform(0.25, 0.45)
    r_body = rng.uniform(0.1, 0.14)
    half = rng.uniform(0.12, 0.2)
    thorax = b.bone("thorax", [-half, 0, h], [half, 0, h], -1, radii=(r_body, r_body))
    abd_len = rng.uniform(0.3, 0.6)
    abd_pitch = np.deg2rad(rng.uniform(0, 25))
    abd_dir = np.array([-np.cos(abd_pitch), 0, np.sin(abd_pitch)])
    abd_start = np.array([-half, 0, h])
    abd_w, abd_h = rng.uniform(1.0, 1.4) * r_body, rng.uniform(0.9, 1.3) * r_body
    b.bone("abdomen", abd_start, abd_start + abd_len * abd_dir, thorax, flex=15, hinge=_Y, swing=15,
           thickness=(0.5 * (abd_w + abd_h),) * 2)
    b.ellipsoid(abd_start + 0.55 * abd_len * abd_dir, [0.55 * abd_len, abd_w, abd_h], _rot_y(abd_pitch))
    r_head = rng.uniform(0.7, 1.0) * r_body
    head = b.bone("head", [half, 0, h], [half + 2.2 * r_head, 0, h], thorax, flex=20, thickness=(0.85 * r_head,) * 2)
    b.ellipsoid([half + 1.1 * r_head, 0, h], [1.1 * r_head, 0.9 * r_head, 0.85 * r_head])
    if rng.random() < 0.7:
        for sy in (1, -1):
            base = np.array([half + 1.6 * r_head, sy * 0.4 * r_head, h + 0.6 * r_head])
            b.bone(f"antenna_{'l' if sy > 0 else 'r'}", base, base + rng.uniform(0.15, 0.3) * _unit([1, sy * 0.6, 0.8]),
                   head, flex=15, radii=(0.03, 0.02))
    span = rng.uniform(0.35, 0.6)
    r_leg = rng.uniform(0.3, 0.4) * r_body
    for k, x in enumerate(np.linspace(-0.8 * half, 0.8 * half, 3)):
        for side, sy in (("l", 1), ("r", -1)):
            hip = np.array([x, sy * 0.8 * r_body, h - 0.2 * r_body])
            knee = np.array([x + (k - 1) * 0.12, sy * (0.5 * span + r_body), h + 0.12])
            foot = np.array([x + (k - 1) * 0.25, sy * (span + r_body), r_leg * 0.8])
            # femurs swing forward/back about z (small, neighbours are close) and lift a little
            femur = b.bone(f"femur_{k}{side}", hip, knee, thorax, flex=15, hinge=_Z, swing=12, radii=(r_leg, 0.85 * r_leg))
            b.bone(f"tibia_{k}{side}", knee, foot, femur, flex=25, hinge=_unit([-(knee - hip)[1], (knee - hip)[0], 0]),
                   radii=(0.85 * r_leg, 0.6 * r_leg))


def _serpent(rng: np.random.Generator, b: _Builder) -> None:
    segments = int(rng.integers(6, 10))
    seg_len = rng.uniform(0.14, 0.22)
    radius = rng.uniform(0.06, 0.1)
    amp, freq, phase = rng.uniform(0.05, 0.25), rng.uniform(0.5, 1.2), rng.uniform(0, 2 * np.pi)
    xs = seg_len * np.arange(segments + 1)
    ys = amp * np.sin(freq * xs / (seg_len * 2) + phase)
    pts = np.stack([xs, ys, np.full_like(xs, radius)], axis=1)[::-1]  # head at the end of the list
    parent = -1
    for k in range(segments):
        r0 = radius * (0.4 + 0.6 * k / segments)  # thin at the tail tip, full at the neck
        r1 = radius * (0.4 + 0.6 * (k + 1) / segments)
        # the root is the tail tip so that the chain grows towards the head; it slithers about z
        parent = b.bone(f"segment_{k}", pts[k], pts[k + 1], parent, flex=0 if k == 0 else 20, hinge=_Z,
                        swing=0 if k == 0 else 6, radii=(r0, r1))
    head_dir = _unit(pts[-1] - pts[-2])
    r_head = radius * rng.uniform(1.1, 1.5)
    b.bone("head", pts[-1], pts[-1] + 2.0 * r_head * head_dir, parent, flex=25, thickness=(0.9 * r_head,) * 2)
    b.ellipsoid(pts[-1] + 0.9 * r_head * head_dir + [0, 0, 0.2 * r_head], [1.4 * r_head, r_head, 0.8 * r_head],
                np.array([[head_dir[0], -head_dir[1], 0], [head_dir[1], head_dir[0], 0], [0, 0, 1.0]]))


_RECIPES = {"quadruped": _quadruped, "biped": _biped, "hexapod": _hexapod, "serpent": _serpent}
#: a snake shorter than this (metres) is too thin to give a usable depth scan
_MIN_EXTENT = {"serpent": 1.0}


def normalize_shape(vertices: np.ndarray, extent: float) -> tuple[float, np.ndarray]:
    """(scale, offset) that make the largest side ``extent`` metres, centred on z, on z = 0."""
    vertices = np.asarray(vertices, dtype=np.float64)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    size = float((hi - lo).max())
    if size <= 0:
        raise ValueError("shape has zero extent")
    scale = extent / size
    center = 0.5 * (lo + hi)
    offset = -scale * np.array([center[0], center[1], lo[2]])
    return scale, offset


def make_creature(
    rng: np.random.Generator,
    kind: Optional[str] = None,
    *,
    name: str = "",
    resolution: int = 96,
    extent_range: tuple[float, float] = (0.5, 2.0),
) -> Shape:
    """A random procedural creature (watertight mesh + skeleton).

    Args:
        rng: source of all randomness (proportions, limbs, size).
        kind: one of :data:`CREATURE_KINDS`, or None to draw one.
        resolution: marching-cubes cells along the longest side (96 gives 20-60k triangles).
        extent_range: the largest side is drawn uniformly in this range, metres (serpents: at
            least 1 m, shorter snakes are too thin to scan).
    """
    if kind is None:
        kind = str(rng.choice(CREATURE_KINDS))
    if kind not in _RECIPES:
        raise ValueError(f"unknown creature kind {kind!r}; expected one of {', '.join(CREATURE_KINDS)}")
    if resolution < 16:
        raise ValueError(f"resolution must be >= 16, got {resolution}")
    builder = _Builder()
    _RECIPES[kind](rng, builder)
    lo, hi = builder.bounds()
    blend = 0.02 * float((hi - lo).max())
    vertices, faces = _mesh_level_set(builder, resolution, blend)
    lo_extent = min(max(extent_range[0], _MIN_EXTENT.get(kind, 0.0)), extent_range[1])
    scale, offset = normalize_shape(vertices, rng.uniform(lo_extent, extent_range[1]))
    skeleton = builder.skeleton().transformed(scale, offset)
    return Shape(
        name=name or kind, vertices=vertices * scale + offset, faces=faces, skeleton=skeleton,
        source=f"procedural:{kind}", meta={"kind": kind, "scale": scale},
    )


# --------------------------------------------------------------------------------------------
# meshes from files


def bundled_mesh_paths() -> dict[str, Path]:
    """Meshes that ship inside installed packages (no download): pyvista's ant and airplane."""
    try:
        from pyvista import examples
    except ImportError:  # pragma: no cover - pyvista is a dependency
        return {}
    out = {}
    for name, attr in (("pyvista_ant", "antfile"), ("pyvista_airplane", "planefile")):
        path = Path(getattr(examples, attr, ""))
        if path.is_file():
            out[name] = path
    return out


def expand_mesh_inputs(spec) -> list[Path]:
    """Mesh files named by a folder, a glob pattern, a file, or a list of those (sorted, unique)."""
    from ..io import MESH_EXTS

    items = [spec] if isinstance(spec, (str, os.PathLike)) else list(spec)
    found: list[Path] = []
    for item in items:
        text = os.fspath(item)
        path = Path(text)
        if path.is_dir():
            matches = [p for p in sorted(path.rglob("*")) if p.suffix.lower() in MESH_EXTS and p.is_file()]
        elif any(ch in text for ch in "*?["):
            matches = [Path(p) for p in sorted(glob.glob(text, recursive=True)) if Path(p).suffix.lower() in MESH_EXTS]
        elif path.is_file():
            matches = [path]
        else:
            raise InputError(text, "no such mesh file, folder or glob pattern")
        if not matches:
            raise InputError(text, f"matches no mesh files ({', '.join(MESH_EXTS)})")
        found.extend(matches)
    unique = list(dict.fromkeys(p.resolve() for p in found))
    return unique


def load_mesh_shape(
    path: str | os.PathLike,
    rng: np.random.Generator,
    *,
    name: str = "",
    extent_range: tuple[float, float] = (0.5, 2.0),
    max_edge_fraction: float = 0.015,
) -> Shape:
    """A mesh file as a shape: rescaled so its largest side is drawn from ``extent_range`` metres,
    standing on z = 0 (the file's z axis is taken as up), and subdivided until no edge is longer
    than ``max_edge_fraction`` of that side, so that smooth deformations bend its triangles.

    Raises InputError for files without triangles.
    """
    import trimesh

    from ..io import read_geometry

    geo = read_geometry(path)
    if geo.mesh is None or len(geo.mesh.faces) == 0:
        raise InputError(path, "is a point cloud; synthetic pairs need a triangle mesh")
    faces = np.asarray(geo.mesh.faces, dtype=np.int64)
    if faces.shape[1] != 3:
        raise InputError(path, f"faces must be triangles, got {faces.shape[1]} corners")
    scale, offset = normalize_shape(geo.points, rng.uniform(*extent_range))
    vertices = geo.points.astype(np.float64) * scale + offset
    max_edge = max_edge_fraction * float(np.ptp(vertices, axis=0).max())
    vertices, faces = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=max_edge, max_iter=8)
    return Shape(name=name or Path(path).stem, vertices=np.asarray(vertices, float), faces=np.asarray(faces, np.int64),
                 skeleton=None, source=str(path), meta={"scale": scale})
