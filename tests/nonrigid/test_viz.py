"""Off-screen preview and histogram images of nonrigid.viz."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import trimesh
from PIL import Image

from nonrigid import viz
from nonrigid.errors import InputError


def _pair(num: int = 300):
    rng = np.random.default_rng(0)
    src = rng.normal(size=(num, 3))
    src /= np.linalg.norm(src, axis=1, keepdims=True)
    src *= 0.2  # a 40 cm sphere of points
    tgt = src + np.array([0.15, 0.0, 0.0])
    warped = tgt + rng.normal(scale=0.01, size=src.shape)
    errors = np.linspace(0.0, 0.05, num)  # metres: the whole 0-50 mm colour range
    return src, tgt, warped, errors


def _hue_counts(rgb: np.ndarray) -> tuple[int, int]:
    """(orange-ish, blue-ish) pixel counts: shading changes brightness, not which channel leads."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    orange = (r > b + 60) & (r > g + 20)
    blue = (b > r + 40) & (b > g)
    return int(orange.sum()), int(blue.sum())


def _distinct_colours(rgb: np.ndarray) -> int:
    """Distinct non-background colours, quantised to 32 levels per channel."""
    pixels = rgb.reshape(-1, 3)
    pixels = pixels[(pixels < 235).any(axis=1)]  # drop white background and antialiased edges
    return len(np.unique(pixels // 8, axis=0))


@pytest.mark.parametrize("as_mesh", [False, True])
def test_render_preview_panels(tmp_path, offscreen, as_mesh):
    size = (600, 240)
    if as_mesh:
        sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
        src = np.asarray(sphere.vertices)
        faces = np.asarray(sphere.faces)
        tgt = src + np.array([0.15, 0.0, 0.0])
        warped = tgt + 0.005
        errors = np.linspace(0.0, 0.05, len(src))
        kwargs = dict(src_faces=faces, tgt_faces=faces, errors=errors)
    else:
        src, tgt, warped, errors = _pair()
        kwargs = dict(errors=torch.as_tensor(errors))  # tensors are accepted too
    out = viz.render_preview(tmp_path / "preview.png", src, tgt, warped, title="tiny pair", size=size, **kwargs)
    assert out == tmp_path / "preview.png"
    assert [p.name for p in tmp_path.iterdir()] == ["preview.png"]
    with Image.open(out) as img:
        assert img.size == size
        rgb = np.asarray(img.convert("RGB"))
    assert rgb.std() > 10, f"blank-looking image: pixel std {rgb.std():.1f}"
    third = size[0] // 3
    before, after, error_panel = rgb[:, :third], rgb[:, third : 2 * third], rgb[:, 2 * third :]
    for label, panel in (("before", before), ("after", after)):
        orange, blue = _hue_counts(panel)
        assert orange > 200 and blue > 200, f"{label}: source/target not both visible ({orange}, {blue} px)"
    assert _distinct_colours(error_panel) > 30, "error panel is not colour-mapped"


def test_render_preview_without_errors_uses_distance_to_target(tmp_path, offscreen):
    src, tgt, warped, _ = _pair(200)
    out = viz.render_preview(tmp_path / "p.jpg", src, tgt, warped, size=(450, 180))
    with Image.open(out) as img:
        assert img.format == "JPEG" and img.size == (450, 180)
        assert _distinct_colours(np.asarray(img.convert("RGB"))[:, 300:]) > 10


def test_render_preview_rejects_bad_input(tmp_path):
    src, tgt, warped, errors = _pair(50)
    with pytest.raises(ValueError, match=r"warped must have the shape of src \(50, 3\), got \(49, 3\)"):
        viz.render_preview(tmp_path / "a.png", src, tgt, warped[:-1])
    with pytest.raises(ValueError, match=r"errors must be \(N,\) = \(50,\), got \(10,\)"):
        viz.render_preview(tmp_path / "a.png", src, tgt, warped, errors=errors[:10])
    with pytest.raises(ValueError, match="src_faces index"):
        viz.render_preview(tmp_path / "a.png", src, tgt, warped, src_faces=np.array([[0, 1, 50]]))
    with pytest.raises(ValueError, match=r"tgt must be \(N, 3\)"):
        viz.render_preview(tmp_path / "a.png", src, tgt[:, :2], warped)
    with pytest.raises(InputError, match="unsupported image extension"):
        viz.render_preview(tmp_path / "a.gif", src, tgt, warped)
    assert list(tmp_path.iterdir()) == []


def test_no_opengl_is_a_runtime_error_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setenv("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    monkeypatch.setitem(viz._probe_cache, "vtkEGLRenderWindow", (False, "simulated: no EGL device"))
    src, tgt, warped, _ = _pair(20)
    with pytest.raises(RuntimeError, match="off-screen rendering is unavailable.*simulated"):
        viz.render_preview(tmp_path / "p.png", src, tgt, warped)
    assert list(tmp_path.iterdir()) == []


def test_without_any_gl_context_the_process_survives(tmp_path):
    """With EGL hidden, VTK 9.7 alone would segfault (OSMesa fallback); render_preview must not."""
    code = textwrap.dedent(
        f"""
        import numpy as np
        from nonrigid.viz import render_preview
        pts = np.random.default_rng(0).random((30, 3))
        try:
            render_preview({str(tmp_path / "p.png")!r}, pts, pts + 0.1, pts)
            print("rendered")
        except RuntimeError as exc:
            print("RuntimeError:", exc)
        """
    )
    env = dict(os.environ, __EGL_VENDOR_LIBRARY_FILENAMES="/nonexistent/egl_vendor.json", DISPLAY="")
    env["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, f"exit status {proc.returncode}: {proc.stderr[-2000:]}"
    last = proc.stdout.strip().splitlines()[-1]
    # Where OSMesa is installed the fallback renders; otherwise a clear error and no file.
    if last.startswith("RuntimeError:"):
        assert "off-screen rendering is unavailable" in last and "libosmesa6" in last
        assert not (tmp_path / "p.png").exists()
    else:
        assert last == "rendered" and (tmp_path / "p.png").exists()


def test_importing_viz_is_cheap():
    code = (
        "import sys, nonrigid.viz\n"
        "print(sorted(m for m in ('pyvista', 'vtkmodules', 'matplotlib', 'scipy.spatial') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "[]"


def test_plot_histogram(tmp_path):
    values = np.concatenate([np.random.default_rng(0).normal(50, 10, 500), [np.nan, np.inf]])
    out = viz.plot_histogram(tmp_path / "h" / "overlap.png", values, bins=20, xlabel="overlap (%)", title="4DMatch")
    with Image.open(out) as img:
        assert img.size == (600, 400)  # figsize (6, 4) at 100 dpi
        rgb = np.asarray(img.convert("RGB"))
    assert rgb.std() > 10
    orange, blue = _hue_counts(rgb)
    assert blue > 2000, f"bars not drawn ({blue} blue px)"
    assert [p.name for p in (tmp_path / "h").iterdir()] == ["overlap.png"]
    with pytest.raises(ValueError, match=r"values must be \(K,\), got \(2, 2\)"):
        viz.plot_histogram(tmp_path / "bad.png", np.zeros((2, 2)), 5, "x", "t")


def test_plot_histogram_is_atomic(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    target = tmp_path / "h.png"
    target.write_bytes(b"previous")

    def broken(self, fname, **kwargs):
        open(fname, "wb").write(b"\x89PNG partial")
        raise OSError("simulated")

    monkeypatch.setattr(Figure, "savefig", broken)
    with pytest.raises(OSError, match="simulated"):
        viz.plot_histogram(target, np.arange(10.0), 5, "x", "t")
    assert [p.name for p in tmp_path.iterdir()] == ["h.png"] and target.read_bytes() == b"previous"


def test_render_preview_survives_nan_points(tmp_path, offscreen):
    src, tgt, warped, errors = _pair(200)
    warped[:5] = np.nan
    errors[5:10] = np.nan
    out = viz.render_preview(tmp_path / "nan.png", src, tgt, warped, errors=errors, size=(450, 180))
    with Image.open(out) as img:
        rgb = np.asarray(img.convert("RGB"))
    orange, blue = _hue_counts(rgb[:, :150])
    assert orange > 100 and blue > 100, "a NaN point broke the framing"
