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
