"""Presets and settings for synthetic 4DMatch-style pairs.

``4dmatch`` keeps pairs whose overlap is in [45 %, 92 %], ``4dlomatch`` in [15 %, 45 %): the
ranges of the real benchmarks. Each pair draws an overlap to aim for uniformly in the range, and
the target camera's azimuth offset around the object is searched for it (see
:func:`nonrigid.synth.pair.find_views`); a pair is only ever kept when its measured overlap is
in the range.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..config import build_preset
from .deform import FamilyAmplitudes

__all__ = ["Preset", "PRESETS", "preset", "SynthConfig", "get_preset"]


@dataclass(frozen=True)
class Preset:
    """Fields (defaults: the ``4dmatch`` preset):
    name: ``4dmatch`` or ``4dlomatch``.
    overlap: [lo, hi] accepted overlap (share of source points with a target point within
        ``SynthConfig.radius`` after the ground-truth motion); lo inclusive, hi exclusive.
    azimuth_offset_deg: [lo, hi] first guess of |azimuth of target camera - azimuth of source
        camera| around the object's vertical axis (random sign); later tries search [0, 180].
    """

    name: str = "4dmatch"
    overlap: tuple[float, float] = (0.45, 0.92)
    azimuth_offset_deg: tuple[float, float] = (0.0, 70.0)

    def accepts(self, overlap: float) -> bool:
        lo, hi = self.overlap
        return lo <= overlap < hi if hi < 1.0 else lo <= overlap <= hi


PRESETS: dict[str, dict] = {
    "4dmatch": {},
    "4dlomatch": {"overlap": (0.15, 0.45), "azimuth_offset_deg": (55.0, 150.0)},
}
"""Named override dicts on the :class:`Preset` defaults (the project's one preset convention,
``nonrigid.config.build_preset``, as ``ndp.config.PRESETS`` and ``diffpcr.config.PRESETS``)."""


def preset(name: str, **overrides) -> Preset:
    """The preset called ``name`` (case-insensitive) with optional field overrides (``preset.name`` is the
    lower-case name).

    Raises:
        InputError: an unknown name or field, or a value of the wrong type.
    """
    key = name.lower() if isinstance(name, str) else name
    return build_preset(Preset, PRESETS, key, overrides, where="synth", name_field="name")


def get_preset(name: str) -> Preset:
    """``preset(name)``, kept for the callers written before it (its InputError is a ValueError)."""
    return preset(name)


@dataclass(frozen=True)
class SynthConfig:
    """Everything that shapes a synthetic pair besides the preset and the seed.

    Fields:
        width, height, fx, fy, cx, cy: the virtual camera (DeformingThings4D's, 512 x 500).
        distance_range: camera distance to the object's centre, metres, clipped per object to
            [d_fit, d_fit / min_fill] where d_fit is the distance at which ``fit_fraction`` of
            its bounding sphere fills the narrower field of view (a 2 m object is seen from
            >= 2.1 m, a 0.5 m one from <= 1.7 m).
        fit_fraction: share of the bounding sphere that must fit in the narrower field of view.
        min_fill: the bounding sphere spans at least about this share of the view (so small
            objects are not specks).
        elevation_deg: camera elevation above the object's centre, degrees.
        look_jitter: the camera aims at the centre plus a random offset of up to this share of
            the object's radius.
        voxel: subsampling voxel (metres): one real pixel is kept per voxel. 0.0125 gives a
            median nearest-neighbour spacing of about 7.7 mm, like raw 4DMatch clouds (8.3 mm on
            the moose pair).
        max_points: cap on points per cloud after voxel subsampling (random subset).
        min_points: views with fewer points are re-drawn.
        radius: correspondence / overlap radius, metres (0.015 as in 4DMatch).
        metric_fraction: ``metric_index`` holds up to this share of the source points, drawn
            from the overlapping ones.
        noise: depth noise standard deviation, metres (0 = exact depth).
        missing: share of valid pixels dropped, in blobs of ``missing_blob_px`` pixels.
        missing_blob_px: Gaussian blur (pixels) of the dropout noise; 0 drops single pixels.
        amplitude: multiplies every deformation amplitude.
        source_amplitude: the source is itself a pose of the same family at this share of the
            amplitude (0 renders the rest shape), as 4DMatch pairs are two frames of an animation.
        family_weights: relative draw weights of articulated / embedded / bend_twist (families
            that do not apply to a shape are left out).
        amps: the families' amplitudes at amplitude 1.
        camera_retries: target cameras tried per deformation before a new deformation is drawn.
        overlap_tolerance: a pair is kept at once when its overlap is this close to the overlap
            drawn for it (uniform in the preset's range); after half the camera retries any
            overlap in range is kept.
        deformation_retries: deformations (with new cameras) tried before giving up on a pair.
        resolution: marching-cubes cells along a procedural creature's longest side.
        extent_range: largest side of every shape, metres (DeformingThings4D-like sizes).
        pairs_per_shape: how many pairs each procedural shape provides (sets the shape count).
        nthreads: Open3D ray-casting threads (0 = all; workers use 1).
    """

    width: int = 512
    height: int = 500
    fx: float = 443.6769409179687500
    fy: float = 443.6769409179687500
    cx: float = 256.0
    cy: float = 250.0
    distance_range: tuple[float, float] = (1.0, 3.0)
    fit_fraction: float = 0.85
    min_fill: float = 0.3
    elevation_deg: tuple[float, float] = (-5.0, 40.0)
    look_jitter: float = 0.1
    voxel: float = 0.0125
    max_points: int = 15000
    min_points: int = 200
    radius: float = 0.015
    metric_fraction: float = 0.25
    noise: float = 0.0
    missing: float = 0.0
    missing_blob_px: float = 4.0
    amplitude: float = 1.0
    source_amplitude: float = 0.5
    family_weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
    amps: FamilyAmplitudes = field(default_factory=FamilyAmplitudes)
    camera_retries: int = 12
    overlap_tolerance: float = 0.05
    deformation_retries: int = 6
    resolution: int = 96
    extent_range: tuple[float, float] = (0.5, 2.0)
    pairs_per_shape: int = 8
    nthreads: int = 0

    def __post_init__(self) -> None:
        checks = [
            (self.width > 0 and self.height > 0, "width/height must be > 0"),
            (self.fx > 0 and self.fy > 0, "fx/fy must be > 0"),
            (0 < self.distance_range[0] <= self.distance_range[1], "distance_range must be 0 < lo <= hi"),
            (0 < self.fit_fraction and 0 < self.min_fill <= 1, "need fit_fraction > 0 and 0 < min_fill <= 1"),
            (self.voxel >= 0, "voxel must be >= 0"),
            (self.max_points >= self.min_points > 0, "need max_points >= min_points > 0"),
            (self.radius > 0, "radius must be > 0"),
            (0 <= self.metric_fraction <= 1, "metric_fraction must be in [0, 1]"),
            (self.noise >= 0, "noise must be >= 0"),
            (0 <= self.missing < 1, "missing must be in [0, 1)"),
            (self.amplitude >= 0 and self.source_amplitude >= 0, "amplitudes must be >= 0"),
            (len(self.family_weights) == 3 and min(self.family_weights) >= 0 and sum(self.family_weights) > 0,
             "family_weights must be 3 non-negative numbers, not all 0"),
            (self.camera_retries >= 1 and self.deformation_retries >= 1, "retries must be >= 1"),
            (self.overlap_tolerance >= 0, "overlap_tolerance must be >= 0"),
            (self.pairs_per_shape >= 1, "pairs_per_shape must be >= 1"),
            (0 < self.extent_range[0] <= self.extent_range[1], "extent_range must be 0 < lo <= hi"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"SynthConfig: {message}")
