"""Off-screen previews (pyvista/VTK) and plots (matplotlib Agg), written atomically.

Importing this module is cheap: pyvista, VTK, scipy and matplotlib are imported inside the
functions that need them.

Headless rendering. The PyPI VTK wheels (9.4 and later; checked with 9.7.2) choose the OpenGL
window class at run time from ``VTK_DEFAULT_OPENGL_WINDOW`` and otherwise try X11 first, then EGL,
then OSMesa. On a machine without a display:

* ``vtkEGLRenderWindow`` works with the system's libEGL (glvnd ``libegl1`` plus a vendor: Mesa's
  ``libegl-mesa0`` / ``libgl1-mesa-dri`` give the llvmpipe software renderer, the NVIDIA driver
  gives the GPU). It is what :func:`render_preview` asks for by default (``os.environ.setdefault``,
  so a caller's own choice wins).
* leaving the variable unset also ends up on EGL, after a "bad X server connection" warning.
* ``vtkOSOpenGLRenderWindow`` needs ``libOSMesa`` (Debian/Ubuntu package ``libosmesa6``), which is
  not installed here.
* when neither EGL nor OSMesa can give a context, VTK 9.7 does not raise: it falls through to
  OSMesa and the process dies with a segmentation fault. That is why :func:`render_preview` first
  probes rendering once in a child process (cached for the life of this one) and raises
  :class:`RuntimeError` with the probe's message instead.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from .errors import InputError
from .export import _numpy  # one tensor/array -> numpy conversion for the package
from .fsutil import atomic_path

__all__ = ["render_preview", "plot_histogram", "check_offscreen_rendering", "DEFAULT_ERROR_RANGE_MM"]

#: Fixed colour range of the error panel, so that previews of different runs compare by eye.
DEFAULT_ERROR_RANGE_MM = (0.0, 50.0)
#: Larger clouds and meshes are drawn reduced to this many vertices (a 1600 x 600 image has 960 000 pixels).
PREVIEW_MAX_POINTS = 100_000

SRC_COLOR = "#e8743b"  # orange: the source, before and after warping
TGT_COLOR = "#3a7dc9"  # blue: the target
ERROR_CMAP = "turbo"

_IMAGE_FORMATS = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}

# Renders one frame off screen with the same window class render_preview will get.
_PROBE = """
import vtkmodules.vtkRenderingOpenGL2  # registers the OpenGL render-window factories
from vtkmodules.vtkRenderingCore import vtkRenderWindow, vtkRenderer
win = vtkRenderWindow()
win.SetOffScreenRendering(1)
win.SetSize(8, 8)
win.AddRenderer(vtkRenderer())
win.Render()
print(win.GetClassName())
"""

_probe_cache: dict[str, tuple[bool, str]] = {}


def _points(label: str, x: Any) -> np.ndarray:
    arr = _numpy(x)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{label} must be (N, 3), got {tuple(arr.shape)}")
    return arr.astype(np.float64, copy=False)


def _faces(label: str, faces: Any, num_vertices: int) -> Optional[np.ndarray]:
    if faces is None:
        return None
    arr = _numpy(faces)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{label} must be (F, 3) integer indices, got {tuple(arr.shape)} {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= num_vertices):
        raise ValueError(f"{label} index [{arr.min()}, {arr.max()}] outside the {num_vertices} vertices")
    return arr.astype(np.int64, copy=False)


def _image_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.suffix.lower() not in _IMAGE_FORMATS:
        raise InputError(path, f"unsupported image extension {path.suffix or '(none)'!r}; expected .png or .jpg")
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def check_offscreen_rendering(timeout: float = 120.0) -> str:
    """Make sure VTK can render off screen here; return the render-window class it uses.

    The check renders one frame in a child Python process, because a VTK without any usable
    OpenGL (no EGL vendor library, no OSMesa) crashes the process instead of raising. The
    result is cached per value of ``VTK_DEFAULT_OPENGL_WINDOW``.

    Raises:
        RuntimeError: no OpenGL context can be created (the message says what VTK reported and
            which packages provide one).
    """
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    key = os.environ["VTK_DEFAULT_OPENGL_WINDOW"]
    if key not in _probe_cache:
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=timeout, env=os.environ.copy()
            )
            out = proc.stdout.strip().splitlines()
            if proc.returncode == 0 and out:
                _probe_cache[key] = (True, out[-1])
            else:
                why = f"exit status {proc.returncode}" + (" (segmentation fault)" if proc.returncode == -11 else "")
                messages = list(dict.fromkeys(_vtk_message(ln) for ln in proc.stderr.splitlines() if ln.strip()))
                detail = " | ".join(messages[-3:]) if messages else "no message"
                _probe_cache[key] = (False, f"{why}; VTK said: {detail}")
        except (OSError, subprocess.TimeoutExpired) as exc:
            _probe_cache[key] = (False, f"{type(exc).__name__}: {exc}")
    ok, detail = _probe_cache[key]
    if not ok:
        raise RuntimeError(
            f"off-screen rendering is unavailable (VTK_DEFAULT_OPENGL_WINDOW={key}): VTK could not create an "
            f"OpenGL context ({detail}). Install an EGL vendor library (Debian/Ubuntu: libegl1 libgl1 "
            f"libegl-mesa0 libgl1-mesa-dri) or OSMesa (libosmesa6 with VTK_DEFAULT_OPENGL_WINDOW="
            f"vtkOSOpenGLRenderWindow)"
        )
    return detail


def _vtk_message(line: str) -> str:
    """A VTK log line without colour codes and its ``date (time) [thread] file:line LEVEL|`` prefix."""
    import re

    line = re.sub(r"\x1b\[[0-9;]*m", "", line).strip()
    return re.sub(r"^\d{4}-\d\d-\d\d .*?\s(WARN|ERR|INFO|\d+)\|\s*", "", line)


def _view(points: np.ndarray, aspect: float, view_angle: float = 30.0):
    """A camera (position, focal point, view up, clipping range) that frames ``points`` (P, 3).

    Scans in a sensor frame (the origin far from the cloud, as for 4DMatch's camera coordinates,
    +z forward and +y down) are seen from the sensor. Anything else is seen from the side: up is
    z or y, whichever extent is larger, and the view is along the shallower of the two other
    axes, turned by 30° azimuth and 15° elevation so that depth reads.
    """
    lo, hi = points.min(axis=0), points.max(axis=0)
    focal = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-9)
    extent = hi - lo
    if np.linalg.norm(focal) > 2.0 * radius:
        direction = -focal / np.linalg.norm(focal)  # from the data towards the sensor at the origin
        up = np.array([0.0, -1.0, 0.0])
        if abs(float(up @ direction)) > 0.95:
            up = np.array([0.0, 0.0, 1.0])
    else:
        # z-up (Blender, scanners) or y-up (OBJ, glTF) by whichever is taller; x is never up, so
        # things laid out side by side along x stay side by side.
        up_axis = 2 if extent[2] >= extent[1] else 1
        others = [a for a in range(3) if a != up_axis]
        depth_axis = others[int(np.argmin(extent[others]))]
        up = np.eye(3)[up_axis]
        # Front views of the two conventions: a z-up model faces -y (Blender), a y-up one +z.
        base = np.eye(3)[depth_axis] * (-1.0 if (up_axis, depth_axis) == (2, 1) else 1.0)
        side = np.cross(up, base)
        az, el = np.deg2rad(30.0), np.deg2rad(15.0)
        direction = np.cos(el) * (np.cos(az) * base + np.sin(az) * side) + np.sin(el) * up
    up = up - (up @ direction) * direction
    up /= np.linalg.norm(up)
    # Fit the bounding sphere in the narrower of the two view angles of a panel.
    half = np.deg2rad(view_angle) / 2
    half_fit = min(half, np.arctan(np.tan(half) * aspect))
    distance = 1.05 * radius / np.sin(half_fit)
    position = focal + distance * direction
    clip = (max(distance - 1.5 * radius, distance * 1e-3), distance + 1.5 * radius)
    return position, focal, up, clip


def _point_size(num_points: int, panel_pixels: float) -> float:
    # About as large as the mean spacing of the points across a panel, clamped to stay visible.
    return float(np.clip(0.6 * panel_pixels / np.sqrt(max(num_points, 1)), 2.0, 10.0))


@dataclass
class _PreviewData:
    """The checked inputs of one preview: float64 points, int64 faces (or None), image size, error colour range,
    and the per-point error of the warped source in mm with the title of its scalar bar."""

    src: np.ndarray
    tgt: np.ndarray
    warped: np.ndarray
    src_faces: Optional[np.ndarray]
    tgt_faces: Optional[np.ndarray]
    width: int
    height: int
    error_range_mm: tuple[float, float]
    error_mm: np.ndarray
    bar_title: str
    error_all_mm: Optional[np.ndarray] = None
    """Every input point's error (mm) when the drawing is decimated (the panel's median / max use these)."""
    note: str = ""
    """What was drawn, when it is not every input point (e.g. ``drawn reduced: 128 k of 1.35 M source, ...``)."""


def _preview_data(src, tgt, warped, src_faces, tgt_faces, errors, size, error_range_mm,
                  max_points: Optional[int] = None) -> _PreviewData:
    """:func:`render_preview`'s arguments checked and converted; ValueError when they do not fit together.

    Without ``errors`` the error is each warped point's distance to its nearest target point. Each cloud or mesh
    above ``max_points`` vertices is reduced to at most that many (:func:`_decimate`) before anything else is
    computed on it.
    """
    src_np, tgt_np, warped_np = _points("src", src), _points("tgt", tgt), _points("warped", warped)
    if warped_np.shape != src_np.shape:
        raise ValueError(f"warped must have the shape of src {src_np.shape}, got {warped_np.shape}")
    src_f = _faces("src_faces", src_faces, src_np.shape[0])
    tgt_f = _faces("tgt_faces", tgt_faces, tgt_np.shape[0])
    if len(size) != 2 or min(int(size[0]), int(size[1])) < 16:
        raise ValueError(f"size must be (width, height) of at least 16 pixels, got {tuple(size)}")
    if src_np.shape[0] == 0 or tgt_np.shape[0] == 0:
        raise ValueError(f"nothing to draw: src {src_np.shape}, tgt {tgt_np.shape}")
    low, high = (float(v) for v in error_range_mm)
    if not low < high:
        raise ValueError(f"error_range_mm must be (low, high) with low < high, got {tuple(error_range_mm)}")
    err_m = None
    if errors is not None:
        err_m = _numpy(errors, np.float64).reshape(-1)
        if err_m.shape[0] != src_np.shape[0]:
            raise ValueError(f"errors must be (N,) = ({src_np.shape[0]},), got {tuple(_numpy(errors).shape)}")
    err_all = note = None
    num_src, num_tgt = src_np.shape[0], tgt_np.shape[0]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool:  # the target decimated beside the source (GIL-free numpy passes)
        pending = (pool.submit(_decimate, tgt_np, tgt_f, max_points)
                   if max_points is not None and num_tgt > max_points else None)
        if max_points is not None and num_src > max_points:
            reduce, src_f = _decimate(src_np, src_f, max_points)
            src_np, warped_np = reduce(src_np), reduce(warped_np)
            if err_m is not None:
                err_all, err_m = err_m * 1000.0, reduce(err_m)
        if pending is not None:
            reduce, tgt_f = pending.result()
            tgt_np = reduce(tgt_np)
    if (num_src, num_tgt) != (src_np.shape[0], tgt_np.shape[0]):
        note = (f"drawn reduced: {_count(src_np.shape[0])} of {_count(num_src)} source,\n"
                f"{_count(tgt_np.shape[0])} of {_count(num_tgt)} target points")
    if err_m is not None:
        bar_title = "error (mm)"
    else:
        from scipy.spatial import cKDTree

        err_m = cKDTree(tgt_np).query(warped_np, k=1)[0]  # on what is drawn: the reduced clouds
        bar_title = "distance to target (mm)"
    return _PreviewData(src_np, tgt_np, warped_np, src_f, tgt_f, int(size[0]), int(size[1]), (low, high),
                        err_m * 1000.0, bar_title, err_all, note or "")


def _count(n: int) -> str:
    return f"{n / 1e6:.3g} M" if n >= 1_000_000 else f"{n / 1e3:.3g} k" if n >= 10_000 else str(n)


def _decimate(points: np.ndarray, faces: Optional[np.ndarray], max_points: int, seed: int = 0):
    """``(reduce, faces)`` that draw a cloud or mesh of more than ``max_points`` vertices with at most that many.

    A cloud (no faces): a fixed random subset (``seed``). A mesh: vertex clustering
    (:func:`nonrigid.meshops.cluster_mesh`, the refine stage's proxy); each cluster becomes one vertex, faces are
    re-indexed and those that collapse (or repeat) dropped, so the surface stays closed where it was.
    ``reduce(values)`` maps any per-vertex array of the input ((N,) or (N, C)) to the drawn vertices: the subset,
    or each cluster's mean (:func:`nonrigid.meshops.cluster_means`; so
    the warped source, decimated with the source's cells, keeps its vertex-for-vertex link to it).
    """
    n = points.shape[0]
    if faces is None or not faces.size:
        keep = np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))
        return (lambda values: values[keep]), faces
    from .meshops import cluster_means, cluster_mesh

    inverse, new_faces = cluster_mesh(points, faces, max_points)
    return (lambda values: cluster_means(inverse, values)), new_faces


def _geometry(points: np.ndarray, faces: Optional[np.ndarray]):
    """A pyvista surface mesh when ``faces`` has any, else a point cloud."""
    import pyvista as pv

    if faces is not None and faces.size:
        return pv.PolyData.from_regular_faces(points, faces)
    return pv.PolyData(points)


class _Scene:
    """A three-panel off-screen pyvista plotter and how this module draws into a panel: legend and text styles,
    with the text size (points) scaled with the image height."""

    def __init__(self, width: int, height: int) -> None:
        import pyvista as pv

        self.panel_width = width / 3
        self.height = height
        self.plotter = pv.Plotter(off_screen=True, shape=(1, 3), window_size=(width, height), border=False)
        # Same-length labels and one box size, so both legends are drawn at the same scale.
        self.legend_style = dict(bcolor=None, border=False, size=(0.3, 0.1), loc="lower left", face="circle")
        # Fixed-size text actors (a corner annotation would rescale each panel's text differently).
        self.font = max(5, round(11 * height / 600))
        self.text_style = dict(position=(0.02, 0.97), viewport=True, font_size=self.font, color="black")

    def add(self, mesh, faces: Optional[np.ndarray], num_points: int, **kwargs) -> None:
        """Meshes smooth-shaded, clouds as spheres about as large as their mean spacing across a panel."""
        if faces is not None and faces.size:
            self.plotter.add_mesh(mesh, smooth_shading=True, **kwargs)
        else:
            size = _point_size(num_points, min(self.panel_width, self.height))
            self.plotter.add_mesh(mesh, render_points_as_spheres=True, point_size=size, **kwargs)

    def label(self, line: str) -> None:
        """Text at the panel's top left; lines grow down from the top."""
        actor = self.plotter.add_text(line, **self.text_style)
        actor.GetTextProperty().SetVerticalJustificationToTop()

    def add_legend(self, entries: list) -> None:
        self.plotter.add_legend(entries, **self.legend_style)


def _draw_overlay(scene: _Scene, panel: int, moving, data: _PreviewData, tgt_mesh, text: str,
                  moving_label: str) -> None:
    """Panel ``panel``: the (warped) source ``moving`` in orange over the target in blue, with a legend."""
    scene.plotter.subplot(0, panel)
    scene.add(moving, data.src_faces, data.src.shape[0], color=SRC_COLOR)
    scene.add(tgt_mesh, data.tgt_faces, data.tgt.shape[0], color=TGT_COLOR)
    scene.label(text)
    scene.add_legend([[moving_label, SRC_COLOR], ["target", TGT_COLOR]])


def _draw_errors(scene: _Scene, panel: int, error_mesh, data: _PreviewData) -> None:
    """Panel ``panel``: the warped source ``error_mesh`` coloured by its error (mm, fixed range, NaN grey), a
    scalar bar, and the median / max of the finite errors."""
    scene.plotter.subplot(0, panel)
    font = scene.font
    scene.add(
        error_mesh, data.src_faces, data.src.shape[0], scalars=data.bar_title, cmap=ERROR_CMAP,
        clim=data.error_range_mm, nan_color="lightgrey",
        scalar_bar_args=dict(
            title="mm", color="black", vertical=True, position_x=0.84, position_y=0.12,
            width=0.07, height=0.7, n_labels=6, fmt="%.0f", title_font_size=round(1.4 * font), label_font_size=font,
        ),
    )
    err_mm = data.error_mm if data.error_all_mm is None else data.error_all_mm
    finite = err_mm[np.isfinite(err_mm)]
    stats = f"median {np.median(finite):.1f} mm, max {finite.max():.1f} mm" if finite.size else "no finite values"
    if finite.size < err_mm.size:
        stats += f" ({err_mm.size - finite.size} unknown, grey)"
    scene.label(f"{data.bar_title.split(' (')[0]}\n{stats}" + (f"\n{data.note}" if data.note else ""))


def _frame_all(scene: _Scene, data: _PreviewData) -> None:
    """One camera for all three panels (linked), framing everything that is drawn anywhere."""
    everything = np.concatenate([data.src, data.tgt, data.warped])
    everything = everything[np.isfinite(everything).all(axis=1)]  # a NaN row must not spoil the framing
    if everything.shape[0] == 0:
        raise ValueError("every point has a NaN or infinite coordinate")
    position, focal, up, clip = _view(everything, scene.panel_width / scene.height)
    scene.plotter.link_views()
    camera = scene.plotter.renderers[0].camera
    camera.position, camera.focal_point, camera.up = tuple(position), tuple(focal), tuple(up)
    camera.view_angle = 30.0
    camera.clipping_range = clip


def _render(data: _PreviewData, title: str) -> np.ndarray:
    """The (height, width, 3) image of the three panels ("before", "after", errors)."""
    src_mesh, tgt_mesh = _geometry(data.src, data.src_faces), _geometry(data.tgt, data.tgt_faces)
    warped_mesh = _geometry(data.warped, data.src_faces)
    error_mesh = _geometry(data.warped, data.src_faces)
    error_mesh.point_data[data.bar_title] = data.error_mm
    scene = _Scene(data.width, data.height)
    try:
        scene.plotter.set_background("white")
        _draw_overlay(scene, 0, src_mesh, data, tgt_mesh, f"before\n{title}" if title else "before", "source")
        _draw_overlay(scene, 1, warped_mesh, data, tgt_mesh, "after", "warped")
        _draw_errors(scene, 2, error_mesh, data)
        _frame_all(scene, data)
        return scene.plotter.screenshot(None, return_img=True)
    finally:
        scene.plotter.close()


def _save_image(path: Path, image: np.ndarray) -> None:
    """Write ``image`` to ``path`` atomically, in the format of its extension."""
    from PIL import Image

    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(image)).save(tmp, format=_IMAGE_FORMATS[path.suffix.lower()])


def render_preview(
    path: str | os.PathLike,
    src: Any,
    tgt: Any,
    warped: Any,
    src_faces: Any = None,
    tgt_faces: Any = None,
    errors: Any = None,
    title: str = "",
    size: tuple[int, int] = (1600, 600),
    *,
    error_range_mm: tuple[float, float] = DEFAULT_ERROR_RANGE_MM,
    max_points: Optional[int] = PREVIEW_MAX_POINTS,
) -> Path:
    """Render a three-panel preview image of a registration, off screen.

    Panels, all seen from the same (linked) camera: "before" (source orange, target blue),
    "after" (warped source orange, target blue), and the warped source coloured by its error in
    mm over a fixed colour range ``error_range_mm`` with a scalar bar. Meshes are drawn as
    surfaces when their faces are given, clouds as small spheres.

    Args:
        path: the image file (.png or .jpg); written atomically. Parent folders are created.
        src: (N, 3) source points (metres, like everything in this project).
        tgt: (M, 3) target points.
        warped: (N, 3) the source after the deformation.
        src_faces: (F, 3) int faces of the source mesh (also used for ``warped``), or None.
        tgt_faces: (G, 3) int faces of the target mesh, or None.
        errors: (N,) per-point error of ``warped`` **in metres** (e.g. ``|warped − gt|``); shown in
            mm. None: the distance from each warped point to its nearest target point is shown.
        title: a line printed in the first panel (e.g. the pair name and EPE).
        size: (width, height) of the image in pixels.
        error_range_mm: (low, high) of the colour scale, mm; values above are drawn in the top colour.
        max_points: a cloud or mesh with more vertices is drawn reduced to at most this many (a fixed random
            subset of a cloud; a mesh by vertex clustering, the warped source with the source's clusters), so
            that the preview's time and memory do not grow with the input; the median / max printed are still
            those of every point, and the error panel says what was drawn. None draws everything.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        ValueError: shapes that do not fit together.
        InputError: an extension other than .png/.jpg.
        RuntimeError: no off-screen OpenGL is available here (see :func:`check_offscreen_rendering`);
            nothing is written then.
    """
    from .progress import bar

    with bar(desc="preview", total=3, unit="step") as progress:
        data = _preview_data(src, tgt, warped, src_faces, tgt_faces, errors, size, error_range_mm, max_points)
        path = _image_path(path)
        check_offscreen_rendering()  # raises RuntimeError rather than letting VTK crash this process
        progress.update()
        image = _render(data, title)
        progress.update()
        _save_image(path, image)
        progress.update()
    return path


def plot_histogram(
    path: str | os.PathLike,
    values: Any,
    bins: int | Sequence[float] = 20,
    xlabel: str = "",
    title: str = "",
    *,
    ylabel: str = "count",
    value_range: Optional[tuple[float, float]] = None,
    figsize: tuple[float, float] = (6.0, 4.0),
    dpi: int = 100,
) -> Path:
    """Write a histogram of ``values: (K,)`` as an image (matplotlib's Agg canvas, atomic).

    Non-finite values are left out and counted in the title. ``bins`` is a count or the bin
    edges, as for :func:`numpy.histogram`; the image is ``figsize × dpi`` pixels.

    Raises:
        ValueError: ``values`` is not one-dimensional.
        InputError: an extension other than .png/.jpg.
    """
    arr = _numpy(values, np.float64)
    if arr.ndim != 1:
        raise ValueError(f"values must be (K,), got {tuple(arr.shape)}")
    path = _image_path(path)
    finite = arr[np.isfinite(arr)]
    dropped = arr.shape[0] - finite.shape[0]

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    # A bare Figure on the Agg canvas: no pyplot, so no global backend or figure state is touched.
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.hist(finite, bins=bins, range=value_range, color=TGT_COLOR, edgecolor="white")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    full_title = title + (f" ({dropped} non-finite left out)" if dropped else "")
    ax.set_title(full_title)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=_IMAGE_FORMATS[path.suffix.lower()].lower(), dpi=dpi)
    return path
