"""Small synthetic inputs for tests (written by the tests themselves; no shipped data)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from nonrigid.io import save_4dmatch_npz

REPO = Path(__file__).resolve().parents[1]


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def smooth_flow(points: np.ndarray, amplitude: float = 0.05) -> np.ndarray:
    """A smooth non-rigid displacement field (a bend along z plus a gentle wave)."""
    x, y, z = points.T
    return amplitude * np.stack([np.sin(2.0 * z), 0.5 * np.cos(2.0 * x), 0.3 * np.sin(3.0 * y)], axis=1)


def sphere_points(n: int, rng: np.random.Generator, radius: float = 0.4) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def make_pair_npz(path: Path, n: int = 400, seed: int = 0, amplitude: float = 0.05, angle: float = 0.3,
                  visible: float = 0.8) -> Path:
    """A 4DMatch-format pair: sphere source, smooth flow, rigid motion, target = moved points (shuffled)."""
    rng = np.random.default_rng(seed)
    src = sphere_points(n, rng)
    flow = smooth_flow(src, amplitude)
    rot, trans = rotation_z(angle), np.array([0.1, -0.05, 0.2])
    moved = (src + flow) @ rot.T + trans
    num_vis = int(visible * n)
    order = rng.permutation(n)
    tgt = moved[order[:num_vis]]  # only the visible part is seen by the target camera
    corr = np.stack([order[:num_vis], np.arange(num_vis)], axis=1)
    metric_index = np.sort(order[: num_vis // 2])
    return save_4dmatch_npz(path, s_pc=src, t_pc=tgt, s2t_flow=flow, rot=rot, trans=trans,
                            correspondences=corr, metric_index=metric_index, s_overlap_rate=visible)


def write_mesh_pair(folder: Path, subdivisions: int = 3, amplitude: float = 0.03) -> tuple[Path, Path]:
    """Two meshes with one topology (index ground truth): an icosphere of radius 0.3 and a smooth bend of it,
    written as ``folder/a.ply`` and ``folder/b.ply``."""
    import trimesh

    src = trimesh.creation.icosphere(subdivisions=subdivisions, radius=0.3)
    verts = np.asarray(src.vertices)
    tgt = trimesh.Trimesh(verts + amplitude * np.sin(4 * verts[:, [1, 2, 0]]), src.faces, process=False)
    a, b = folder / "a.ply", folder / "b.ply"
    src.export(a)
    tgt.export(b)
    return a, b


def open3d_or_skip():
    """The open3d module, or skip the test with the reason (and the system package to install)."""
    import pytest

    from nonrigid.errors import InputError
    from nonrigid.synth.render import require_open3d

    try:
        return require_open3d()
    except InputError as exc:
        pytest.skip(str(exc))


def run_cli(*args, cwd=None, timeout=300):
    """The CLI as a user runs it (a subprocess), so exit codes and stderr are the real ones."""
    proc = subprocess.run([sys.executable, str(REPO / "run_pipeline.py"), *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, timeout=timeout)
    return proc.returncode, proc.stdout, proc.stderr


def lzf_literals(data: bytes) -> bytes:
    """A valid LZF stream of literal runs only (an independent, trivially correct encoder)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out += bytes([len(chunk) - 1]) + chunk
    return bytes(out)


def kill_at_a_random_moment(proc: subprocess.Popen, log: Path, rng, max_rows: int, max_pause_s: float = 0.3,
                            guard_s: float = 300.0) -> int:
    """SIGKILL ``proc`` at a seeded random moment: once ``log`` holds k rows (k in 1..max_rows), plus a random
    pause of up to ``max_pause_s``, so that the kill lands anywhere inside the next row's work or write.

    Returns k. The process may already have finished by then (the caller's comparison holds either way).
    ``guard_s`` only stops a hung child from hanging the suite.
    """
    import signal
    import time

    k = int(rng.integers(1, max_rows + 1))
    deadline = time.monotonic() + guard_s
    while proc.poll() is None and time.monotonic() < deadline:
        if log.exists() and log.read_bytes().count(b"\n") >= k:
            break
        time.sleep(0.02)
    time.sleep(float(rng.uniform(0.0, max_pause_s)))
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    proc.wait()
    return k


# --------------------------------------------------------------------------------------------------- Diff-PCR
# Builders shared by the diffpcr and benchmarks tests (plain functions; diffpcr is imported on first use, so the
# nonrigid tests can import this module without it).

TINY_D = 24
"""Feature width of :func:`tiny_config`."""


def tiny_config(limits=(6, 12, 22, 30), **sections):
    """The small preset shrunk for tests: d = 24, 2 heads, 2 denoiser layers, first width 8 (same grids).

    ``sections``: extra fields per config section, e.g. ``denoiser={"use_timestep": False}``.
    """
    from diffpcr.config import from_dict

    values = {
        "preset": "small",
        "backbone": {"feature_dim": TINY_D, "first_feats": 8,
                     "neighbour_limits": None if limits is None else list(limits)},
        "transformer": {"feature_dim": TINY_D, "n_heads": 2},
        "denoiser": {"feature_dim": TINY_D, "n_heads": 2, "n_layers": 2},
    }
    for key, extra in sections.items():
        values.setdefault(key, {}).update(extra)
    return from_dict(values)


def tiny_model(cfg=None, seed: int = 0):
    """An untrained DiffPCR of ``cfg`` (default :func:`tiny_config`), its weights drawn with ``seed``."""
    import torch

    from diffpcr.model import DiffPCR

    torch.manual_seed(seed)
    return DiffPCR(cfg or tiny_config())


def pair_folder(root: Path, count: int = 1, n: int = 500, seed: int = 0) -> Path:
    """``count`` 4DMatch-format sphere pairs under root/<shape>/ (a flat split folder)."""
    for i in range(count):
        make_pair_npz(root / f"shape{i % 2}" / f"cam1_{i:04d}_cam2_{i + 1:04d}.npz", n=n, seed=seed + i)
    return root


def sphere_clouds(n: int = 400, seed: int = 0):
    """Two float32 sphere clouds (N, 3) torch tensors of the test pairs' size."""
    import torch

    rng = np.random.default_rng(seed)
    return (torch.from_numpy(sphere_points(n, rng)).float(), torch.from_numpy(sphere_points(n, rng)).float())


def make_coarse(ns=(20, 14), nt=(24, 18), d: int = TINY_D, seed: int = 0, dtype=None, spread: float = 0.3):
    """A padded batch of random coarse nodes (``diffpcr.types.CoarseFeatures``); target = rotated source
    (+ extra nodes), features shared up to a little noise. ``dtype`` defaults to float64."""
    import torch

    from diffpcr.types import CoarseFeatures
    from nonrigid.ops import uniform_rotation

    dtype = torch.float64 if dtype is None else dtype
    gen = torch.Generator().manual_seed(seed)
    b, n, m = len(ns), max(ns), max(nt)
    sp = torch.zeros(b, n, 3, dtype=dtype)
    tp = torch.zeros(b, m, 3, dtype=dtype)
    sf = torch.zeros(b, n, d, dtype=dtype)
    tf = torch.zeros(b, m, d, dtype=dtype)
    sm = torch.zeros(b, n, dtype=torch.bool)
    tm = torch.zeros(b, m, dtype=torch.bool)
    for i in range(b):
        s = torch.randn(ns[i], 3, generator=gen, dtype=dtype) * spread
        f = torch.randn(ns[i], d, generator=gen, dtype=dtype)
        rot = uniform_rotation(gen, dtype=dtype)
        k = min(ns[i], nt[i])
        t = torch.randn(nt[i], 3, generator=gen, dtype=dtype) * spread
        t[:k] = s[:k] @ rot.T + 0.1
        g = torch.randn(nt[i], d, generator=gen, dtype=dtype)
        g[:k] = f[:k] + 0.1 * torch.randn(k, d, generator=gen, dtype=dtype)
        sp[i, : ns[i]], tp[i, : nt[i]], sf[i, : ns[i]], tf[i, : nt[i]] = s, t, f, g
        sm[i, : ns[i]], tm[i, : nt[i]] = True, True
    lengths = torch.tensor([1000] * b)
    return CoarseFeatures(sp, tp, sf, tf, sm, tm, lengths, lengths)


def crop(coarse, i: int):
    """Element ``i`` of a padded ``CoarseFeatures`` batch, alone and without its padding."""
    from diffpcr.types import CoarseFeatures

    n, m = int(coarse.src_mask[i].sum()), int(coarse.tgt_mask[i].sum())
    return CoarseFeatures(coarse.src_points[i:i + 1, :n], coarse.tgt_points[i:i + 1, :m], coarse.src_feats[i:i + 1, :n],
                          coarse.tgt_feats[i:i + 1, :m], coarse.src_mask[i:i + 1, :n], coarse.tgt_mask[i:i + 1, :m],
                          coarse.src_input_lengths[i:i + 1], coarse.tgt_input_lengths[i:i + 1])
