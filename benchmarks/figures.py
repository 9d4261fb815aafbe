"""Figures of the Diff-PCR results: metrics against the number of reverse steps, and the reverse sampling
process of one pair (the paper's figure ``sampling_steps``).

- ``plot_metric_vs_steps``: IR and NFMR (%) against S, one line per dataset, S = 0 (the one-shot Lepard matrix,
  the paper's 0*) drawn as its own marker at the left of a symlog axis (matplotlib's Agg canvas, no pyplot).
- ``render_sampling_steps``: the coarse matches of one pair after k of S reverse steps (k = 0: the Lepard
  matrix), green when they land within ``thresh`` of the ground truth and red otherwise, source and target side
  by side, one panel per shown step (pyvista off screen, through ``nonrigid.viz``'s headless set-up).

Both write their image atomically; importing this module is cheap (matplotlib and pyvista are imported inside).
"""

from __future__ import annotations

import math
import numbers
from pathlib import Path
from typing import Sequence

import numpy as np

from nonrigid.fsutil import atomic_path
from nonrigid.metrics import coarse_gt_target, inlier_ratio
from nonrigid.types import PointCloudPair
from nonrigid.viz import _IMAGE_FORMATS, _image_path, _numpy, _point_size, _view, check_offscreen_rendering

from diffpcr.model import DiffPCR, sample_and_extract

__all__ = ["plot_metric_vs_steps", "render_sampling_steps", "INLIER_COLOR", "OUTLIER_COLOR", "CLOUD_COLOR"]

INLIER_COLOR = "#2ca02c"  # green: a match within the threshold of the ground truth
OUTLIER_COLOR = "#d62728"  # red: a wrong match
CLOUD_COLOR = "#b4b4b4"  # light grey points

_ROW_KEYS = ("dataset", "steps", "IR", "NFMR")


# ---------------------------------------------------------------------------------------------------------------
# metrics against the number of reverse steps


def _check_rows(rows) -> list[tuple[str, int, float, float]]:
    """(dataset, steps, IR, NFMR) of every row, validated (ValueError naming the row and the key)."""
    if isinstance(rows, (dict, str)) or not isinstance(rows, Sequence) or len(rows) == 0:
        got = f"{type(rows).__name__} of length {len(rows)}" if hasattr(rows, "__len__") else type(rows).__name__
        raise ValueError(f"plot_metric_vs_steps expects a non-empty list of dict rows, got {got}")
    out = []
    seen = set()
    for index, row in enumerate(rows):
        if not isinstance(row, dict):
            raise ValueError(f"row {index}: expected a dict with keys {list(_ROW_KEYS)}, got {type(row).__name__}")
        for key in _ROW_KEYS:
            if key not in row:
                raise ValueError(f"row {index} has no key {key!r} (keys: {sorted(map(str, row))}; "
                                 f"needed: {list(_ROW_KEYS)})")
        steps = row["steps"]
        if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
            raise ValueError(f"row {index}: 'steps' must be an int >= 0 (0 = one-shot), got {steps!r}")
        values = []
        for key in ("IR", "NFMR"):
            value = row[key]
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(float(value)):
                raise ValueError(f"row {index}: {key!r} must be a finite number (percent), got {value!r}")
            values.append(float(value))
        dataset = str(row["dataset"])
        if (dataset, int(steps)) in seen:
            raise ValueError(f"row {index}: a second row for dataset {dataset!r} at steps {int(steps)}")
        seen.add((dataset, int(steps)))
        out.append((dataset, int(steps), values[0], values[1]))
    return out


def plot_metric_vs_steps(rows: list[dict], out: Path) -> Path:
    """Plot IR and NFMR against the number of reverse sampling steps S, one line per dataset.

    Args:
        rows: dicts with "dataset" (str), "steps" (int ≥ 0; 0 = the one-shot Lepard matrix), "IR" and "NFMR"
            (percent); at most one row per (dataset, steps). Other keys are ignored.
        out: the image (.png or .jpg), written atomically; parent folders are created.

    The x axis is symlog (linear below 1), so S = 0 sits at the left; its point is drawn as a star (the paper's
    0*), the S ≥ 1 points as a line with dots in the dataset's colour.

    Returns:
        ``out`` as a Path.

    Raises:
        ValueError: no rows, a row without one of the keys (named), a non-integer or negative "steps", a
            non-finite metric, or a duplicate (dataset, steps).
        InputError: an extension other than .png/.jpg.
    """
    data = _check_rows(rows)
    path = _image_path(out)

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    datasets = list(dict.fromkeys(d for d, *_ in data))  # in the order of first appearance
    all_steps = sorted({s for _, s, _, _ in data})
    fig = Figure(figsize=(10.0, 4.0), dpi=120)
    FigureCanvasAgg(fig)  # a bare Figure on the Agg canvas: no pyplot, no global backend state
    axes = fig.subplots(1, 2)
    colors = [f"C{i % 10}" for i in range(len(datasets))]
    for column, (ax, metric) in enumerate(zip(axes, ("IR", "NFMR"))):
        for dataset, color in zip(datasets, colors):
            points = sorted((s, ir if metric == "IR" else nf) for d, s, ir, nf in data if d == dataset)
            refined = [(s, v) for s, v in points if s > 0]
            if refined:
                ax.plot([s for s, _ in refined], [v for _, v in refined], "-o", color=color, markersize=4,
                        label=dataset)
            oneshot = [v for s, v in points if s == 0]
            if oneshot:
                ax.plot([0], oneshot, linestyle="none", marker="*", markersize=12, color=color,
                        markeredgecolor="black", markeredgewidth=0.6, label=None if refined else dataset)
        ax.set_xscale("symlog", linthresh=1.0, linscale=0.5)
        ax.set_xlim(-0.3, max(all_steps) * 1.3 if max(all_steps) > 0 else 1.0)
        ax.xaxis.set_major_locator(FixedLocator(all_steps))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: "0*" if x == 0 else f"{x:g}"))
        ax.set_xlabel("reverse sampling steps S (0* = one-shot Lepard)")
        ax.set_ylabel(f"{metric} (%)")
        ax.set_title(f"{metric} vs. reverse steps")
        ax.grid(True, alpha=0.3)
        if column == 0:
            handles, labels = ax.get_legend_handles_labels()
            if any(s == 0 for _, s, _, _ in data):
                handles.append(Line2D([], [], linestyle="none", marker="*", markersize=12, color="white",
                                      markeredgecolor="black", markeredgewidth=0.6))
                labels.append("one-shot Lepard (S = 0)")
            ax.legend(handles, labels, fontsize=8, loc="best")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=_IMAGE_FORMATS[path.suffix.lower()].lower())
    return path


# ---------------------------------------------------------------------------------------------------------------
# the reverse sampling process of one pair


def _check_show(show, steps: int) -> list[int]:
    if isinstance(steps, bool) or not isinstance(steps, numbers.Integral) or steps < 0:
        raise ValueError(f"render_sampling_steps: steps must be an int >= 0, got {steps!r}")
    try:
        shown = [int(k) for k in show]
    except TypeError:
        raise ValueError(f"render_sampling_steps: show must be a sequence of ints, got {show!r}") from None
    if not shown:
        raise ValueError("render_sampling_steps: show is empty")
    bad = [k for k in shown if not 0 <= k <= steps]
    if bad:
        raise ValueError(f"render_sampling_steps: show {shown} has steps {bad} outside [0, steps = {steps}]")
    return shown


def render_sampling_steps(
    model: DiffPCR,
    pair: PointCloudPair,
    out: Path,
    *,
    steps: int = 20,
    show: Sequence[int] = (0, 5, 10, 15, 20),
    seed: int = 0,
    thresh: float = 0.04,
    init: str = "gaussian",
    panel_size: tuple[int, int] = (480, 320),
) -> dict:
    """Render the coarse matches of one pair along one reverse sampling trajectory (paper figure
    ``sampling_steps``).

    Shown step 0 is the Lepard head's matrix (what the ``oneshot`` matcher uses); shown step k ≥ 1 is the Ê_0
    predicted by the k-th denoiser call of one ``steps``-step DDIM trajectory: ``diffpcr.model.sample_and_extract``
    with ``trajectory=True``, the path every matcher takes, so step 0 gives the matches of
    ``match_pair(model, pair, steps=0, seed=seed)`` and step ``steps`` those of
    ``match_pair(model, pair, steps=steps, init=init, seed=seed)`` (except with ``sampler.compat_official``,
    whose final matrix is sigmoid(E^0) rather than the last Ê_0). Matches are extracted with
    ``model.cfg.correspondence`` (threshold, mutual); a match is an inlier when the ground-truth
    warp of its source superpoint lies within ``thresh`` of its target superpoint (``coarse_gt_target``, as
    ``nonrigid.pipeline.correspondence_metrics``), and IR is ``nonrigid.metrics.inlier_ratio`` (0 below 3 matches).

    Each panel shows the source cloud and the target cloud (shifted along +x past the source's bounding box plus
    a margin) as light grey points, inlier matches as green lines and outliers as red ones, titled with the
    step, IR and the number of matches. The panels form one row: the image is
    (len(show) · panel_size[0]) × panel_size[1] pixels.

    Args:
        model: the network; run without gradient in eval mode, its training flag is restored afterwards.
        pair: a pair with ground truth (src (N, 3), tgt (M, 3), gt_s2t_flow (N, 3), gt_rot, gt_trans).
        out: the image (.png or .jpg), written atomically; parent folders are created.
        steps: S ≥ 0, the length of the trajectory (every shown k ≥ 1 needs k ≤ S).
        show: the steps to draw, in panel order (0 = Lepard).
        seed: fixes the cloud capping and E^T: same seed, same matches and image.
        thresh: inlier threshold, metres (0.04 = ``nonrigid eval``'s).
        init: E^T: "gaussian" or "backbone" (the Lepard matrix).
        panel_size: (width, height) of one panel in pixels.

    Returns:
        {"steps": the shown steps, "IR": IR (%) per shown step, "num": number of matches per shown step}.

    Raises:
        ValueError: a pair without ground truth, a shown step outside [0, steps], a bad panel size.
        InputError: an extension other than .png/.jpg.
        RuntimeError: no off-screen OpenGL here (``nonrigid.viz.check_offscreen_rendering``); nothing is written.
    """
    shown = _check_show(show, steps)
    if not pair.has_gt:
        raise ValueError(f"render_sampling_steps needs a pair with ground truth (gt_s2t_flow; gt_rot, gt_trans "
                         f"default to the identity); {pair.name or 'the pair'} has none")
    if len(panel_size) != 2 or min(int(panel_size[0]), int(panel_size[1])) < 16:
        raise ValueError(f"panel_size must be (width, height) of at least 16 pixels, got {tuple(panel_size)}")
    panel_w, panel_h = int(panel_size[0]), int(panel_size[1])
    path = _image_path(out)
    check_offscreen_rendering()  # fail before the network runs, and never let VTK crash the process

    # only the Lepard matrix when step 0 is all that is shown
    match = sample_and_extract(model, pair, steps=steps if any(k > 0 for k in shown) else 0, init=init, seed=seed,
                               trajectory=True)
    rot, trans = pair.gt_rigid()
    panels = []  # (k, src superpoints (K, 3), tgt superpoints (K, 3), inlier (K,) bool, IR)
    for k in shown:
        corr = match.correspondences_at(k)
        gt_tgt = coarse_gt_target(corr.src_points, pair.src, pair.gt_s2t_flow, rot, trans)
        ir = inlier_ratio(corr.src_points, corr.tgt_points, gt_tgt, thresh=thresh)
        err = (gt_tgt.double() - corr.tgt_points.to(gt_tgt).double()).norm(dim=-1)
        panels.append((k, _numpy(corr.src_points, np.float64), _numpy(corr.tgt_points, np.float64),
                       _numpy(err < thresh), ir))

    image = _render_panels(_numpy(pair.src, np.float64), _numpy(pair.tgt, np.float64), panels, panel_w, panel_h)
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(image)).save(tmp, format=_IMAGE_FORMATS[path.suffix.lower()])
    return {"steps": shown, "IR": [p[4] for p in panels], "num": [len(p[3]) for p in panels]}


def _side_by_side_shift(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    """(3,) translation that puts the target to the right (+x) of the source's bounding box, plus a margin of
    25 % of the larger x extent."""
    finite_src, finite_tgt = src[np.isfinite(src).all(1)], tgt[np.isfinite(tgt).all(1)]
    width = max(float(np.ptp(finite_src[:, 0])), float(np.ptp(finite_tgt[:, 0])), 1e-6)
    dx = float(finite_src[:, 0].max() - finite_tgt[:, 0].min()) + 0.25 * width
    return np.array([dx, 0.0, 0.0])


_VIEW_ANGLE = 30.0  # degrees, vertical


def _framing(scene: np.ndarray, layout: np.ndarray, aspect: float):
    """A camera (position, focal point, view up, clipping range) for the side-by-side ``layout`` (P, 3) in a panel
    of width/height ``aspect``, with +x pointing right on screen.

    The direction comes from ``nonrigid.viz._view`` on the unshifted ``scene`` (K, 3) (the sensor's view for scans
    in a camera frame, a raised side view otherwise), turned about the vertical until it is orthogonal to x so
    that the layout along x reads left to right. The distance fits the layout's extent across and up the view
    rather than its bounding sphere, which would leave most of a wide panel empty.
    """
    position, focal, up, _ = _view(scene, aspect, _VIEW_ANGLE)
    x_axis = np.array([1.0, 0.0, 0.0])
    direction = position - focal  # from the scene towards the camera
    direction = direction - (direction @ x_axis) * x_axis
    if np.linalg.norm(direction) < 1e-3 * np.linalg.norm(position - focal):  # _view looked along x
        direction = np.cross(x_axis, up)
    direction /= np.linalg.norm(direction)
    up = up - (up @ direction) * direction - (up @ x_axis) * x_axis
    if np.linalg.norm(up) < 1e-6:
        up = np.cross(direction, x_axis)
    up /= np.linalg.norm(up)
    if np.cross(up, direction) @ x_axis < 0:  # screen right = up × (towards the camera); keep it along +x
        direction = -direction
    right = np.cross(up, direction)
    lo, hi = layout.min(axis=0), layout.max(axis=0)
    focal = (lo + hi) / 2
    centred = layout - focal
    half_w = float(np.abs(centred @ right).max())
    half_h = float(np.abs(centred @ up).max())
    depth = centred @ direction  # towards the camera
    tan_half = np.tan(np.deg2rad(_VIEW_ANGLE) / 2)
    radius = max(float(np.linalg.norm(centred, axis=1).max()), 1e-9)
    # 5 % of margin; measured at the nearest points, which perspective draws largest.
    distance = 1.05 * max(half_h / tan_half, half_w / (tan_half * aspect), 1e-9) + float(depth.max())
    position = focal + distance * direction
    clip = (max(distance - 1.5 * radius, distance * 1e-3), distance + 1.5 * radius)
    return position, focal, up, clip


def _render_panels(src: np.ndarray, tgt: np.ndarray, panels: list, panel_w: int, panel_h: int) -> np.ndarray:
    """One (panel_h, len(panels) · panel_w, 3) uint8 image: a multi-viewport off-screen plotter, linked cameras."""
    import pyvista as pv

    shift = _side_by_side_shift(src, tgt)
    tgt_shifted = tgt + shift
    finite = lambda x: x[np.isfinite(x).all(axis=1)]  # noqa: E731  (a NaN row must not spoil the framing)
    scene = finite(np.concatenate([src, tgt]))
    everything = finite(np.concatenate([src, tgt_shifted]))
    size = max(2.0, 0.6 * _point_size(everything.shape[0], min(panel_w, panel_h)))  # context, not the subject
    font = max(6, round(10 * panel_h / 320))
    cloud = pv.PolyData(everything)
    plotter = pv.Plotter(off_screen=True, shape=(1, len(panels)), window_size=(panel_w * len(panels), panel_h),
                         border=False)
    try:
        plotter.set_background("white")
        for column, (k, src_pts, tgt_pts, inlier, ir) in enumerate(panels):
            plotter.subplot(0, column)
            plotter.add_mesh(cloud, color=CLOUD_COLOR, point_size=size, render_points_as_spheres=True)
            for keep, color in ((~inlier, OUTLIER_COLOR), (inlier, INLIER_COLOR)):  # inliers drawn on top
                count = int(keep.sum())
                if count == 0:
                    continue
                ends = np.concatenate([src_pts[keep], tgt_pts[keep] + shift])  # (2K, 3)
                cells = np.column_stack([np.full(count, 2), np.arange(count), np.arange(count) + count]).ravel()
                plotter.add_mesh(pv.PolyData(ends, lines=cells), color=color, line_width=2.0)
            title = f"step {k}: IR {ir:.1f} % ({int(inlier.sum())}/{len(inlier)} inliers)"
            actor = plotter.add_text(title, position=(0.02, 0.97), viewport=True, font_size=font, color="black")
            actor.GetTextProperty().SetVerticalJustificationToTop()
        position, focal, up, clip = _framing(scene, everything, panel_w / panel_h)
        plotter.link_views()
        camera = plotter.renderers[0].camera
        camera.position, camera.focal_point, camera.up = tuple(position), tuple(focal), tuple(up)
        camera.view_angle = _VIEW_ANGLE
        camera.clipping_range = clip
        image = plotter.screenshot(None, return_img=True)
    finally:
        plotter.close()
    return image[..., :3]
