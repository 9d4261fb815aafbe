"""The Python API: one call, as direct as the classical libraries' (``probreg``, ``pycpd``)::

    import nonrigid

    reg = nonrigid.register("cactus5.ply", "cactus13.ply")   # paths, arrays, trimesh or Open3D objects
    moved = reg.warp(points)                                  # any (P, 3) points, same kind out as in
    reg.save("out/cactus")                                    # the files of ``nonrigid run``

:func:`register` resolves its configuration through :func:`nonrigid.pipeline.resolve_config` as the
command line does (``config=`` is ``--config``, keyword options are ``--set``), runs
:class:`nonrigid.pipeline.Pipeline` and returns a :class:`Registration`. Its ``save`` writes through
:func:`nonrigid.pipeline.export_result` into a staged folder (:mod:`nonrigid.runfolder`), as ``run`` does.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np
import torch

from .errors import InputError, collect_warnings
from .io import LoadedGeometry, _clean_points, read_geometry
from .types import MeshData, PointCloudPair, RegistrationResult

__all__ = ["register", "Registration"]

_INPUT_KINDS = ("a file path, an (N, 3) array (numpy, torch or a list of rows), a trimesh.Trimesh or "
                "trimesh.PointCloud, or an open3d.geometry.PointCloud or TriangleMesh")


def register(source: Any, target: Any = None, *, matcher: Optional[str] = None, pruner: Optional[str] = None,
             backend: Optional[str] = None, refine: Optional[str] = None, seed: Optional[int] = None,
             device: Optional[str] = None,
             landmarks: Any = None, config: Any = None, gt: Optional[str] = None, units: Optional[str] = None,
             **options: Any) -> "Registration":
    """Register ``source`` onto ``target`` non-rigidly; the Python form of ``nonrigid run``.

    Args:
        source, target: each a path to any file ``run`` reads (.ply .obj .off .stl .pcd .xyz .npy .txt),
            an (N, 3) array-like (numpy, torch, nested lists), a ``trimesh.Trimesh`` (its faces are kept, so the
            warped source is a mesh with the same vertex order) or ``trimesh.PointCloud``, or an Open3D
            ``PointCloud`` / ``TriangleMesh`` (open3d is imported only when one is passed). A 4DMatch ``.npz``
            pair is passed alone, ``register("pair.npz")``, and seeded as ``run --pair`` seeds it.
        matcher, pruner, backend, refine: plugin names, as ``--matcher`` / ``--pruner`` / ``--backend`` /
            ``--refine``; None keeps the config's (by default ``diffpcr`` with its shipped weights, ``consistency``,
            ``ndp``, and ``auto``: the ``arap`` surface refinement for a mesh source, none for a cloud).
        seed: random seed (None: the config's, 0 by default). device: ``"cpu"`` or ``"cuda"`` (None: cpu).
        landmarks: user landmarks (nonrigid/landmarks.py): a path to a .txt/.csv/.npy/.json file as ``run
            --landmarks``, or an array, (K, 2) int source/target point indices or (K, 4) ``[src_idx, x, y, z]`` with
            the target position in the target's coordinates. Indices are 0-based in the order the inputs' points
            are read. Not for a 4DMatch .npz pair.
        config: a YAML file path or a nested dict, merged over the defaults as ``--config`` is.
        gt: ground truth for two inputs, as ``--set io.gt=...``: ``"index"`` (point i of the source is point i
            of the target; equal counts needed; metrics are computed), ``"none"``, or None = ``"auto"``
            (index ground truth when both are meshes with identical faces).
        units: what the inputs' coordinates are in, ``"m"``, ``"cm"`` or ``"mm"``, as ``--set normalize.units=...``
            (None: the config's, ``"auto"``: metres unless the source's size says otherwise); results are in the
            inputs' units, metrics in metres.
        **options: config overrides, as ``--set``: dotted keys with ``__`` for the dot
            (``backend__levels=6``) or as a dict (``**{"backend.levels": 6}``). Values are Python values
            (ints, floats, bools, None, strings, lists) and reach the config as ``--set`` values would.

    Returns:
        a :class:`Registration`.

    Raises:
        InputError: a bad input (naming ``source`` / ``target`` or the file, and the problem), or a bad option
            (the message ``--set`` gives for it).
        NumericalError: a stage produced non-finite values.
    """
    from .config import build_dataclass
    from .pipeline import IOConfig, Pipeline, pair_run_seed, resolve_config

    from .landmarks import attach_landmarks, landmark_rows

    if landmarks is not None and not isinstance(landmarks, (str, os.PathLike)):
        landmark_rows(landmarks)  # a bad array fails before any work
    resolved = resolve_config(*_config_source(config), _overrides(gt, units, options), matcher=matcher,
                              backend=backend, pruner=pruner, refine=refine, seed=seed, device=device,
                              base=_config_base(config))
    src_path, tgt_path = _path_or_none(source), _path_or_none(target)
    derivation = {"rule": "seed", "seed": resolved["seed"]}
    if target is None:
        if src_path is None or src_path.suffix.lower() != ".npz":
            raise InputError("target", "missing: only a 4DMatch .npz pair is registered without a target")
        pipeline = Pipeline(resolved)
        loaded = pipeline.load(pair=src_path)
        derivation = {"rule": "pair_run_seed(pair_key, seed)", "pair_key": loaded.name, "seed": resolved["seed"]}
    else:
        for path in (src_path, tgt_path):
            if path is not None and path.suffix.lower() == ".npz":
                raise InputError(path, "a 4DMatch .npz holds a whole pair: pass it alone, register(path)")
        if src_path is not None and tgt_path is not None:  # exactly as run --source --target loads them
            pipeline = Pipeline(resolved)
            loaded = pipeline.load(src_path, tgt_path)
        else:  # in-memory input is checked before the matcher (and its weights) loads
            loaded = _pair_from_inputs(source, target, build_dataclass(IOConfig, resolved["io"], "io").gt)
            pipeline = Pipeline(resolved)
    loaded = attach_landmarks(loaded, landmarks)
    run_seed = pair_run_seed(loaded.name, resolved["seed"]) if target is None else resolved["seed"]
    result = pipeline.run(loaded, seed=run_seed)
    return Registration(result, resolved, derivation)


class Registration:
    """One registration: the pipeline's :class:`~nonrigid.types.RegistrationResult` (``.result``) and the
    resolved ``config`` it ran with.

    Arrays are numpy on the CPU: ``flow`` and ``warped_source`` (N, 3) for the source's points in their order,
    ``warped_mesh`` a ``trimesh.Trimesh`` when the source had faces. ``metrics`` is the dict of ``metrics.json``
    (None without ground truth), ``timings`` seconds per stage, ``diagnostics`` what ``report.json`` lists under
    that name; ``deformation`` and ``correspondences`` are the pipeline's objects.
    """

    def __init__(self, result: RegistrationResult, config: dict, seed_derivation: dict) -> None:
        self.result = result
        self.config = config
        self.seed_derivation = seed_derivation

    @property
    def pair(self) -> PointCloudPair:
        return self.result.pair

    @property
    def flow(self) -> np.ndarray:
        return self.result.flow.detach().cpu().numpy()

    @property
    def warped_source(self) -> np.ndarray:
        return self.result.warped_src.detach().cpu().numpy()

    @property
    def warped_mesh(self):
        """The source mesh with warped vertices (faces, vertex order, UVs and colours kept), or None for a cloud."""
        mesh = self.pair.src_mesh
        if mesh is None:
            return None
        import trimesh

        vertices = self.warped_source.astype(np.float64)
        if isinstance(mesh.trimesh, trimesh.Trimesh) and len(mesh.trimesh.vertices) == len(vertices):
            warped = mesh.trimesh.copy()
            warped.vertices = vertices
            return warped
        visual = None
        if mesh.uv is not None:
            visual = trimesh.visual.TextureVisuals(uv=mesh.uv)
        return trimesh.Trimesh(vertices, np.asarray(mesh.faces), visual=visual, process=False)

    @property
    def metrics(self) -> Optional[dict]:
        return self.result.metrics

    @property
    def timings(self) -> dict:
        return self.result.timings

    @property
    def diagnostics(self) -> dict:
        return self.result.diagnostics

    @property
    def deformation(self):
        return self.result.deformation

    @property
    def correspondences(self):
        return self.result.correspondences

    def warp(self, points: Any):
        """``points`` moved by the fitted deformation into the target frame, returned as the same kind.

        numpy (or a list) in, numpy out (the input's float dtype, else float32); a torch tensor in, a tensor on
        its device and of its float dtype out; a trimesh or Open3D object in, a warped copy out (faces kept).
        Raises InputError (naming ``points``) unless they are (P, 3) finite numbers.
        """
        kind, array = _warp_input(points)
        deformation = self.result.deformation
        device = self.result.flow.device
        with torch.no_grad():
            warped = deformation.warp(torch.as_tensor(array, dtype=torch.float32, device=device))
        warped = warped.detach().cpu().numpy()
        if kind == "torch":
            dtype = points.dtype if points.is_floating_point() else torch.float32
            return torch.as_tensor(warped, dtype=dtype, device=points.device)
        if kind == "numpy":
            dtype = array.dtype if np.issubdtype(array.dtype, np.floating) else np.float32
            return warped.astype(dtype, copy=False)
        if kind == "trimesh":
            out = points.copy()
            out.vertices = warped.astype(np.float64)
            return out
        out = copy.deepcopy(points)  # open3d: PointCloud.points or TriangleMesh.vertices
        import open3d as o3d

        values = o3d.utility.Vector3dVector(warped.astype(np.float64))
        if hasattr(out, "triangles"):
            out.vertices = values
        else:
            out.points = values
        return out

    def save(self, folder: str | os.PathLike, *, mesh_name: Optional[str] = None,
             preview: Optional[bool] = None) -> dict:
        """Write the files ``nonrigid run`` writes into ``folder``; returns name -> path of each.

        ``warped_source.ply`` (or ``mesh_name``: .ply .obj .glb ...), ``flow.npy``, ``correspondences.npz``,
        ``deformation.pt``, ``metrics.json`` (with ground truth), ``preview.png`` (unless ``preview=False`` or
        the config's ``export.preview`` is false) and ``report.json``. As with ``run``, ``folder`` is replaced
        whole and only once every file is written (a failed save leaves it as it was), and a folder holding
        anything but an earlier run's files is refused (InputError).
        """
        from .pipeline import ensure_writable_dir, export_result
        from .runfolder import staged_run_folder

        config = copy.deepcopy(self.config)
        if mesh_name is not None:
            if Path(mesh_name).name != mesh_name:
                raise InputError("mesh_name", "give a file name; the folder is save's folder")
            config.setdefault("export", {})["mesh_name"] = mesh_name
        if preview is not None:
            config.setdefault("export", {})["preview"] = bool(preview)
        out = Path(folder)
        ensure_writable_dir(out)
        with staged_run_folder(out) as stage:
            written = export_result(self.result, stage, config, extra_report={"seed_derivation": self.seed_derivation})
        final = out.resolve()
        return {key: str(final / Path(path).name) for key, path in written.items()}

    def __repr__(self) -> str:
        pair = self.pair
        names = f"{self.config['matcher']['name']} + {self.config['backend']['name']}"
        metrics = self.metrics
        if metrics and metrics.get("EPE") is not None:
            quality = f"EPE {metrics['EPE']:.4f} m"
            if metrics.get("AccS") is not None:
                quality += f", AccS {metrics['AccS']:.1f}%"
        else:
            quality = "no ground truth"
        diag = self.diagnostics
        chamfer = ""
        if "chamfer_before" in diag and "chamfer_after" in diag:
            chamfer = f", chamfer {diag['chamfer_before']:.4f} -> {diag['chamfer_after']:.4f} m"
        mesh = ", source mesh" if pair.src_mesh is not None else ""
        return (f"<Registration {pair.name}: {pair.src.shape[0]} -> {pair.tgt.shape[0]} points{mesh}, {names}, "
                f"seed {diag.get('seed')}; {quality}{chamfer}; {sum(self.timings.values()):.2f} s>")


# ----------------------------------------------------------------------------------------------- configuration


def _config_source(config: Any) -> tuple:
    """``(config_file,)`` for resolve_config: a path, or None when ``config`` is a dict or None."""
    if config is None or isinstance(config, Mapping):
        return (None,)
    if isinstance(config, (str, os.PathLike)):
        return (config,)
    raise InputError("config", f"expected a YAML file path or a dict, got {type(config).__name__}")


def _config_base(config: Any) -> Optional[dict]:
    return copy.deepcopy(dict(config)) if isinstance(config, Mapping) else None


def _overrides(gt: Optional[str], units: Optional[str], options: Mapping[str, Any]) -> list[str]:
    """``--set`` strings: ``io.gt`` and ``normalize.units`` from the arguments of those names, then each option
    (``__`` stands for ``.``) with its value as YAML; the options come last, so they win, as ``--set`` does."""
    items = [] if gt is None else [("io.gt", gt)]
    items += [] if units is None else [("normalize.units", units)]
    items += [(key.replace("__", "."), value) for key, value in options.items()]
    return [f"{key}={_yaml_value(key, value)}" for key, value in items]


def _yaml_value(key: str, value: Any) -> str:
    """``value`` written so that ``nonrigid.config.parse_value`` reads it back (one line of flow-style YAML)."""
    import yaml

    if isinstance(value, np.ndarray) or (isinstance(value, torch.Tensor) and value.ndim > 0):
        value = value.tolist()
    elif isinstance(value, (np.generic, torch.Tensor)):
        value = value.item()
    elif isinstance(value, os.PathLike):
        value = os.fspath(value)
    elif isinstance(value, tuple):
        value = list(value)
    try:
        text = yaml.safe_dump(value, default_flow_style=True, width=1 << 30)
    except yaml.YAMLError:
        raise InputError(f"option {key}", f"a {type(value).__name__} cannot be a config value "
                                          "(use numbers, strings, booleans, None or lists of them)") from None
    if text.endswith("\n...\n"):  # the document end marker YAML writes after a plain scalar
        text = text[: -len("...\n")]
    return text.strip()


# ------------------------------------------------------------------------------------------------------ inputs


def _path_or_none(value: Any) -> Optional[Path]:
    return Path(value) if isinstance(value, (str, os.PathLike)) else None


def _pair_from_inputs(source: Any, target: Any, gt: str) -> PointCloudPair:
    """The pair of two inputs (at most one of them a path), built as :func:`nonrigid.io.load_pair` builds a pair
    of two files, from each input converted to points (and faces). ``gt``: auto, index or none (``io.gt``)."""
    src_path, tgt_path = _path_or_none(source), _path_or_none(target)
    if gt not in ("auto", "index", "none"):
        raise InputError("--set io.gt", f"expected auto, index or none, got {gt!r}")
    caught: list[str] = []
    with collect_warnings(caught):
        src_geo, src_desc = _geometry("source", source)
        tgt_geo, tgt_desc = _geometry("target", target)
    same_topology = (src_geo.mesh is not None and tgt_geo.mesh is not None
                     and src_geo.points.shape == tgt_geo.points.shape
                     and np.array_equal(src_geo.mesh.faces, tgt_geo.mesh.faces))
    if gt == "index" and src_geo.points.shape != tgt_geo.points.shape:
        raise InputError("target", f"io.gt=index needs equal point counts, got {len(src_geo.points)} and "
                                   f"{len(tgt_geo.points)}")
    index_gt = gt == "index" or (gt == "auto" and same_topology)
    src, tgt = torch.as_tensor(src_geo.points), torch.as_tensor(tgt_geo.points)
    src_name = src_path.name if src_path is not None else "source"
    tgt_name = tgt_path.name if tgt_path is not None else "target"
    meta = {"source": src_desc, "target": tgt_desc, "gt": "index" if index_gt else "none", "warnings": caught}
    return PointCloudPair(
        src=src, tgt=tgt, name=f"{src_name}->{tgt_name}", src_mesh=src_geo.mesh, tgt_mesh=tgt_geo.mesh,
        gt_s2t_flow=(tgt - src) if index_gt else None, meta=meta,
        gt_correspondences=torch.stack([torch.arange(len(src))] * 2, 1) if index_gt else None,
    )


def _geometry(label: str, value: Any) -> tuple[LoadedGeometry, str]:
    """(points and faces, a description for report.json) of one input; InputError naming ``label`` when bad."""
    path = _path_or_none(value)
    if path is not None:
        return read_geometry(path), str(path)
    if _is_open3d(value):
        return _from_open3d(label, value)
    if _is_trimesh(value):
        return _from_trimesh(label, value)
    points = _as_array(label, value)
    kind = "torch tensor" if isinstance(value, torch.Tensor) else "numpy array" if isinstance(value, np.ndarray) \
        else type(value).__name__
    return LoadedGeometry(_checked_points(label, points)), f"<{kind} {tuple(points.shape)}>"


def _is_trimesh(value: Any) -> bool:
    module = type(value).__module__ or ""
    return module.split(".")[0] == "trimesh" and hasattr(value, "vertices")


def _is_open3d(value: Any) -> bool:
    return (type(value).__module__ or "").split(".")[0] == "open3d"


def _as_array(label: str, value: Any) -> np.ndarray:
    """A numpy view or copy of an array-like; InputError naming ``label`` for anything else."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, (np.ndarray, list, tuple)) or hasattr(value, "__array__"):
        try:
            return np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise InputError(label, f"not an (N, 3) array of numbers ({(str(exc).splitlines() or [''])[0]})") from None
    raise InputError(label, f"expected {_INPUT_KINDS}; got {type(value).__name__}")


def _checked_points(label: str, points: np.ndarray, faces: Optional[np.ndarray] = None) -> np.ndarray:
    """As a file's points are checked, except that rows are never dropped: the caller's point order is theirs."""
    if points.ndim == 2 and points.shape[1] == 3 and np.issubdtype(points.dtype, np.number) \
            and not np.iscomplexobj(points):
        bad = int((~np.isfinite(points).all(axis=1)).sum())
        if bad:
            raise InputError(label, f"{bad} of {points.shape[0]} points have NaN or infinite coordinates "
                                    "(remove them first: register keeps the order of the points it is given)")
    return _clean_points(label, points, faces)


def _from_trimesh(label: str, mesh) -> tuple[LoadedGeometry, str]:
    vertices = np.asarray(mesh.vertices)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    points = _checked_points(label, vertices, faces)
    desc = f"<trimesh.{type(mesh).__name__} {len(points)} vertices, {len(faces)} faces>"
    if faces.size == 0:
        return LoadedGeometry(points), desc
    if faces.min() < 0 or faces.max() >= len(points):
        raise InputError(label, "faces index vertices that do not exist")
    uv = getattr(getattr(mesh, "visual", None), "uv", None)
    uv = np.asarray(uv, dtype=np.float32) if uv is not None and np.shape(uv) == (len(points), 2) else None
    return LoadedGeometry(points, MeshData(faces=faces, uv=uv, trimesh=mesh.copy())), desc


def _from_open3d(label: str, geometry) -> tuple[LoadedGeometry, str]:
    import open3d as o3d

    if isinstance(geometry, o3d.geometry.TriangleMesh):
        points = _checked_points(label, np.asarray(geometry.vertices))
        faces = np.asarray(geometry.triangles, dtype=np.int64).reshape(-1, 3)
        desc = f"<open3d TriangleMesh {len(points)} vertices, {len(faces)} faces>"
        if faces.size and (faces.min() < 0 or faces.max() >= len(points)):
            raise InputError(label, "faces index vertices that do not exist")
        return LoadedGeometry(points, MeshData(faces=faces) if faces.size else None), desc
    if isinstance(geometry, o3d.geometry.PointCloud):
        points = _checked_points(label, np.asarray(geometry.points))
        return LoadedGeometry(points), f"<open3d PointCloud {len(points)} points>"
    raise InputError(label, f"expected {_INPUT_KINDS}; got open3d {type(geometry).__name__}")


def _warp_input(points: Any) -> tuple[str, np.ndarray]:
    """(kind, (P, 3) finite array) of what ``Registration.warp`` is given; InputError naming ``points``."""
    if isinstance(points, torch.Tensor):
        kind, array = "torch", points.detach().cpu().numpy()
    elif _is_open3d(points):
        kind = "open3d"
        values = getattr(points, "vertices", None) if hasattr(points, "triangles") else getattr(points, "points", None)
        if values is None:
            raise InputError("points", f"expected an Open3D PointCloud or TriangleMesh, got {type(points).__name__}")
        array = np.asarray(values)
    elif _is_trimesh(points):
        kind, array = "trimesh", np.asarray(points.vertices)
    elif _path_or_none(points) is not None:
        raise InputError("points", "a path: read it first (nonrigid.io.read_geometry), or use `nonrigid warp`")
    else:
        kind, array = "numpy", _as_array("points", points)
    if array.ndim != 2 or array.shape[1] != 3:
        raise InputError("points", f"expected (P, 3) coordinates, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number) or np.iscomplexobj(array):
        raise InputError("points", f"coordinates are not real numbers (dtype {array.dtype})")
    bad = int((~np.isfinite(array).all(axis=1)).sum())
    if bad:
        raise InputError("points", f"{bad} of {array.shape[0]} points have NaN or infinite coordinates")
    return kind, array
