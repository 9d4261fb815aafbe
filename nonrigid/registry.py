"""Plugin registry: matchers and back-ends are found through entry points.

``nonrigid`` never imports ``diffpcr`` or ``ndp`` directly. A third party adds a matcher by
declaring, in its own ``pyproject.toml``::

    [project.entry-points."nonrigid.matchers"]
    mymatcher = "mypkg.module:MyMatcher"

Plugin classes are built as ``Plugin(options: dict, *, device: torch.device, seed: int)`` and
must raise :class:`nonrigid.errors.InputError` for unknown or bad options.

- Matcher: ``match(pair: PointCloudPair) -> Correspondences``
- Pruner: ``prune(pair: PointCloudPair, correspondences: Correspondences) -> Correspondences``, a subset
  with updated confidences and ``meta["prune"]`` saying what was dropped and why (``nonrigid.pruners.prune_meta``)
- Backend: ``fit(pair: PointCloudPair, correspondences: Correspondences | None) -> Deformation``
- Refiner (``nonrigid.refiners``): ``refine(pair: PointCloudPair, warped: (N, 3) tensor) -> (vertices (N, 3),
  diagnostics dict)``, the warped source moved onto the target surface (``nonrigid.refine``)
"""

from __future__ import annotations

from importlib import metadata
from typing import Any

import torch

from .errors import InputError

__all__ = ["MATCHER_GROUP", "PRUNER_GROUP", "BACKEND_GROUP", "REFINER_GROUP", "available", "load_plugin",
           "build_matcher", "build_pruner", "build_backend", "build_refiner"]

MATCHER_GROUP = "nonrigid.matchers"
PRUNER_GROUP = "nonrigid.pruners"
BACKEND_GROUP = "nonrigid.backends"
REFINER_GROUP = "nonrigid.refiners"
_KINDS = {MATCHER_GROUP: "matcher", PRUNER_GROUP: "pruner", BACKEND_GROUP: "backend", REFINER_GROUP: "refiner"}
_FLAGS = {REFINER_GROUP: "--refine"}


def _entry_points(group: str) -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=group)}


def available(group: str) -> list[str]:
    """Sorted plugin names registered under ``group``."""
    return sorted(_entry_points(group))


def load_plugin(group: str, name: str) -> Any:
    """The plugin class registered as ``name``; InputError naming the choices when unknown."""
    eps = _entry_points(group)
    if name not in eps:
        kind = _KINDS.get(group, group)
        raise InputError(_FLAGS.get(group, f"--{kind}"),
                         f"unknown {kind} {name!r}; available: {', '.join(sorted(eps)) or 'none'}")
    return eps[name].load()


def _build(group: str, name: str, options: dict, device: torch.device, seed: int) -> Any:
    return load_plugin(group, name)(dict(options), device=torch.device(device), seed=int(seed))


def build_matcher(name: str, options: dict | None = None, *, device="cpu", seed: int = 0) -> Any:
    return _build(MATCHER_GROUP, name, options or {}, device, seed)


def build_pruner(name: str, options: dict | None = None, *, device="cpu", seed: int = 0) -> Any:
    return _build(PRUNER_GROUP, name, options or {}, device, seed)


def build_backend(name: str, options: dict | None = None, *, device="cpu", seed: int = 0) -> Any:
    return _build(BACKEND_GROUP, name, options or {}, device, seed)


def build_refiner(name: str, options: dict | None = None, *, device="cpu", seed: int = 0) -> Any:
    return _build(REFINER_GROUP, name, options or {}, device, seed)
