"""The ``diffpcr`` and ``oneshot`` matcher plugins (entry points ``nonrigid.matchers``).

Built as ``Plugin(options, *, device, seed)`` by ``nonrigid.registry.build_matcher``; ``match(pair) -> Correspondences``.

Options (``--set matcher.KEY=VALUE``):
- ``weights``: a checkpoint written by ``nonrigid train`` (default: the shipped ``diffpcr/weights/diffpcr_small.pt``
  when it exists);
- ``preset``: when given, the checkpoint must have been trained with this preset;
- ``steps`` (20), ``eta`` (0.0), ``init`` (gaussian | backbone), ``start_step`` (None = T − 1), ``compat_official``
  — every field of ``SamplerConfig`` (``diffpcr`` only; defaults: the checkpoint config's sampler, which is the
  paper's 20 / 0.0 / gaussian for both presets);
- ``threshold`` (0.2), ``mutual`` (true): correspondence extraction (defaults from the checkpoint config);
- ``max_points``: cap on points per cloud fed to the network (default: the checkpoint's ``backbone.max_points``);
- ``cap``: how a larger cloud is cut to it: ``grid`` (the default: an even spread that no seed changes) or
  ``random`` (a subset seeded by (seed, pair name), as training draws);
- ``grid_offsets`` (4): match this many copies of the pair, each translated by a sub-voxel offset of the coarse
  grid (``diffpcr.model.match_with_offsets``), and return all their matches: other superpoints per copy, so
  more matches spread over the surfaces (docs/DIFFPCR.md, "More matches: shifted grids");
- ``grid_support`` (0), ``grid_support_radius`` (0.5 coarse voxels): keep only the matches that that fraction of
  the other copies repeat within the radius in both clouds (docs/DIFFPCR.md, "Matches the grids agree on").

``oneshot`` is the same network with zero reverse steps: the Lepard head's matrix gives the correspondences (the
paper's "0*" row; DESIGN.md "the Lepard-style baseline").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import torch

from nonrigid.config import build_dataclass
from nonrigid.errors import InputError
from nonrigid.fsutil import file_sha256
from nonrigid.io import pair_seed
from nonrigid.types import Correspondences, PointCloudPair

from .config import SamplerConfig
from .model import DiffPCR, load_model, match_with_offsets
from .preprocess import CAP_RULES

__all__ = ["SHIPPED_WEIGHTS", "MatcherOptions", "default_weights", "DiffPCRMatcher", "OneShotMatcher"]

SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "diffpcr_small.pt"
"""The weights file the package ships (once trained; see diffpcr/weights/README.md)."""


@dataclass
class MatcherOptions:
    """Options of both plugins other than the sampler's (see the module docstring)."""

    weights: Optional[str] = None
    """Checkpoint path; None = the shipped weights."""
    preset: Optional[str] = None
    """Required preset of the checkpoint (None = any)."""
    threshold: Optional[float] = None
    """Keep matrix entries above this (None = the checkpoint's ``correspondence.threshold``, 0.2)."""
    mutual: Optional[bool] = None
    """Keep only mutual row/column maxima (None = the checkpoint's ``correspondence.mutual``, true)."""
    max_points: Optional[int] = None
    """Points per cloud fed to the network (None = the checkpoint's ``backbone.max_points``)."""
    cap: str = "grid"
    """How a cloud above ``max_points`` is cut: ``grid`` (an even spread, the same for every seed;
    ``diffpcr.preprocess.grid_cap_indices``) or ``random`` (a subset seeded by the pair and the run's seed, the
    rule training draws from). ``grid`` is the default: on the 35 validation pairs it matched ``random`` (IR 51.1
    against 51.4 / 51.3 % with seeds 0 / 1 on the 4DMatch-style ones, 20.9 against 20.1 / 20.2 % on the
    4DLoMatch-style ones) and it takes the seed out of the matches, which on a 1.35 M-vertex mesh moved the IR
    between 65.9 and 76.8 % (docs/EVALUATION.md)."""
    grid_offsets: int = 4
    """Copies of the pair matched, each translated as a whole by a sub-voxel offset of the coarse grid; their
    matches are returned together (``diffpcr.model.match_with_offsets``). 1 = the pair alone. The default, 4, was
    chosen on the 35 validation pairs (NFMR 56.0 -> 64.2 %, IR 45.7 -> 45.8 %, four times the matches and the
    matcher's time) and, with the robust preset's ``rigid_rescue_trust_fraction``, on the 39 validation pipeline
    rows (mean EPE 70.2 -> 64.6 mm; docs/DIFFPCR.md "More matches: shifted grids")."""
    grid_support: float = 0.0
    """With ``grid_offsets`` K > 1: keep only the matches that at least ⌈q · (K − 1)⌉ of the other copies repeat
    within ``grid_support_radius`` in both clouds (``diffpcr.model.merge_copies``). 0 = keep every match."""
    grid_support_radius: float = 0.5
    """The radius of ``grid_support``, in coarse voxels (0.5: 0.04 m for the shipped weights)."""

    def decisive(self) -> dict:
        """The options as they decide the matches (``nonrigid.evaluation.defaults_digest`` keys cached rows by
        them): every field, except the support test's two while it is off, when they change nothing; so rows
        cached before those fields existed keep their keys."""
        fields = dataclasses.asdict(self)
        if not fields["grid_support"]:
            del fields["grid_support"], fields["grid_support_radius"]
        return fields


def default_weights() -> Path:
    """The shipped weights file; InputError when the package ships none yet."""
    if SHIPPED_WEIGHTS.is_file():
        return SHIPPED_WEIGHTS
    raise InputError("matcher.weights", "no Diff-PCR weights are shipped yet; train some with `nonrigid train` "
                                        "and pass matcher.weights=PATH/TO/last.pt")


class DiffPCRMatcher:
    """Diff-PCR correspondences: backbone → DDIM reverse sampling of the matching matrix → mutual matches."""

    produces_matches = True
    name = "diffpcr"
    _sampler_options = True

    def __init__(self, options: dict, *, device: torch.device, seed: int) -> None:
        options = dict(options or {})
        sampler_keys = {f.name for f in dataclasses.fields(SamplerConfig)} if self._sampler_options else set()
        own_keys = {f.name for f in dataclasses.fields(MatcherOptions)}
        unknown = sorted(set(options) - sampler_keys - own_keys)
        if unknown:
            raise InputError("--set", f"unknown option(s) for matcher {self.name!r}: {', '.join(unknown)}; known: "
                                      f"{', '.join(sorted(sampler_keys | own_keys))}")
        self.options = build_dataclass(MatcherOptions, {k: v for k, v in options.items() if k in own_keys},
                                       "matcher")
        self.device = torch.device(device)
        self.seed = int(seed)
        weights = Path(self.options.weights) if self.options.weights else default_weights()
        self.model: DiffPCR = load_model(weights, self.device, preset=self.options.preset)
        self.weights = weights
        self.weights_sha256 = file_sha256(weights)
        base = dataclasses.asdict(self.model.cfg.sampler)
        base.update({k: v for k, v in options.items() if k in sampler_keys})
        self.sampler: SamplerConfig = build_dataclass(SamplerConfig, base, "matcher")
        self._check_sampler()
        cc = self.model.cfg.correspondence
        self.threshold = cc.threshold if self.options.threshold is None else float(self.options.threshold)
        self.mutual = cc.mutual if self.options.mutual is None else bool(self.options.mutual)
        self.max_points = (self.model.cfg.backbone.max_points if self.options.max_points is None
                           else int(self.options.max_points))
        if self.max_points < 1:
            raise InputError("matcher.max_points", f"must be >= 1, got {self.max_points}")
        if int(self.options.grid_offsets) < 1:
            raise InputError("matcher.grid_offsets", f"must be >= 1, got {self.options.grid_offsets}")
        if not 0.0 <= float(self.options.grid_support) <= 1.0:
            raise InputError("matcher.grid_support", f"must lie in [0, 1], got {self.options.grid_support}")
        if not float(self.options.grid_support_radius) > 0.0:
            raise InputError("matcher.grid_support_radius", f"must be > 0, got {self.options.grid_support_radius}")
        if self.options.cap not in CAP_RULES:
            raise InputError("matcher.cap", f"must be one of {', '.join(CAP_RULES)}, got {self.options.cap!r}")
        # The sampler's compat flag changes what ``DiffPCR.sample`` returns; keep the model's config in step.
        self.model.cfg = dataclasses.replace(self.model.cfg, sampler=self.sampler)

    def _check_sampler(self) -> None:
        s = self.sampler
        if s.init not in ("gaussian", "backbone"):
            raise InputError("matcher.init", f"must be 'gaussian' or 'backbone', got {s.init!r}")
        if not 0.0 <= s.eta <= 1.0:
            raise InputError("matcher.eta", f"must lie in [0, 1], got {s.eta}")
        limit = self.model.cfg.diffusion.num_steps - 1
        start = limit if s.start_step is None else int(s.start_step)
        if not 0 < start <= limit:
            raise InputError("matcher.start_step", f"must lie in [1, {limit}], got {s.start_step}")
        if not 1 <= int(s.steps) <= start:
            raise InputError("matcher.steps", f"must lie in [1, {start}] (use matcher 'oneshot' for 0), got {s.steps}")

    def _steps(self) -> int:
        return int(self.sampler.steps)

    def info(self) -> dict:
        """What ``report.json`` records under ``diagnostics.matcher``: which weights (file and sha256) and settings."""
        return {"weights": str(self.weights), "weights_sha256": self.weights_sha256, "steps": self._steps(),
                "init": self.sampler.init if self._steps() else None, "eta": self.sampler.eta if self._steps() else None,
                "threshold": self.threshold, "mutual": self.mutual, "max_points": self.max_points,
                "cap": self.options.cap, "grid_offsets": int(self.options.grid_offsets),
                "grid_support": float(self.options.grid_support),
                "grid_support_radius": float(self.options.grid_support_radius)}

    def match_kwargs(self, pair: PointCloudPair) -> dict:
        """The keyword arguments of ``diffpcr.model.match_pair`` for one copy of ``pair`` (sampler, extraction, cap
        and the pair's seed), as :meth:`match` passes them: for code that matches the copies itself."""
        return dict(steps=self._steps(), eta=self.sampler.eta, init=self.sampler.init,
                    start_step=self.sampler.start_step, threshold=self.threshold, mutual=self.mutual,
                    max_points=self.max_points, seed=pair_seed(pair.name, self.seed), cap=self.options.cap,
                    matcher=self.name)

    def match(self, pair: PointCloudPair) -> Correspondences:
        """Correspondences between ``pair.src`` and ``pair.tgt`` (indices into them; points = superpoints).

        Deterministic for (seed, pair name): the point subset, E^T and the σz terms come from that seed.
        """
        corr = match_with_offsets(self.model, pair, int(self.options.grid_offsets),
                                  support=float(self.options.grid_support),
                                  support_radius=float(self.options.grid_support_radius), **self.match_kwargs(pair))
        corr.meta["weights"] = str(self.weights)
        corr.meta["weights_sha256"] = self.weights_sha256
        return corr


class OneShotMatcher(DiffPCRMatcher):
    """The same network with zero reverse steps: mutual matches of the Lepard head's matrix (the baseline)."""

    name = "oneshot"
    _sampler_options = False

    def _check_sampler(self) -> None:
        pass  # no sampling

    def _steps(self) -> int:
        return 0
