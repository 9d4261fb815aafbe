"""Typed configuration of the Neural Deformation Pyramid and its presets.

Every constant of the model, the losses and the per-level optimiser is a field of
:class:`NDPConfig`; presets follow the project's one convention (``nonrigid.config.build_preset``):
override dicts in :data:`PRESETS`, built by :func:`preset`. ``configs/ndp/<preset>.yaml`` are pipeline
configs generated from them (:func:`preset_yaml`; ``python scripts/write_preset_configs.py``).
Values of the reference code (rabbityl/DeformationPyramid, ``config/NDP.yaml`` and
``config/LNDP.yaml``) are the defaults.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Optional

from nonrigid.config import build_dataclass, build_preset
from nonrigid.errors import InputError

__all__ = ["NDPConfig", "PRESETS", "preset", "preset_yaml", "LOSS_MODES", "LANDMARK_LOSSES", "MOTION_TYPES"]

LOSS_MODES = ("auto", "chamfer", "landmark", "mixed")
LANDMARK_LOSSES = ("l2", "geman_mcclure", "truncated")
MOTION_TYPES = ("se3", "sim3", "flow")


@dataclass(frozen=True)
class NDPConfig:
    """Model, loss and optimiser settings of one NDP solve (defaults: the reference NDP)."""

    # --- model -------------------------------------------------------------------------------
    levels: int = 9
    """Number of pyramid levels m (reference NDP 9, LNDP 10)."""
    k0: int = -8
    """Frequency offset: level i (0-based) encodes with the single frequency 2^(i + 1 + k0)."""
    depth: int = 3
    """Linear+ReLU layers per level MLP: the input layer (6 -> width) and depth - 1 hidden layers."""
    width: int = 128
    """Hidden width of every level MLP."""
    output_scale: float = 0.001
    """Factor on every head output, so that optimisation starts near the identity motion."""
    motion: str = "se3"
    """Per-level motion: "se3" (x' = R x + t), "sim3" (x' = s R x + t, s = 1 + scale·head) or "flow" (x' = x + t)."""
    rotation_eps: float = 1e-4
    """Below this rotation angle (rad) Rodrigues uses its Taylor series (no division by zero at theta = 0)."""
    warp_chunk: int = 16384
    """Points per chunk when warping arbitrary clouds, bounding memory (activations are chunk x width, 8 MB here).
    On the 2-core dev box, warping 400 000 points through 9 levels without autograd took 1.53 s in chunks of
    16 384, 1.87 s in chunks of 4 096 (the earlier default) and 2.09 s in chunks of 32 768 (best of 4, idle);
    chunks of 65 536 had taken 3x as long as 4 096 under load (they leave the cache)."""

    # --- optimiser ---------------------------------------------------------------------------
    lr: float = 0.01
    """Adam learning rate (default betas, no weight decay, no schedule); a fresh Adam per level."""
    max_iters: int = 500
    """Upper bound on loss evaluations per level."""
    stop_loss: float = 1e-4
    """A level stops as soon as its loss falls below this value."""
    rel_tol: float = 0.001
    """An iteration counts as stalled when |L_prev - L| < rel_tol * L_prev."""
    patience: int = 15
    """A level stops when its stalled count reaches this; the count is cumulative (never reset) within a level."""
    patience_reset: bool = False
    """Reset the stalled count after every non-stalled iteration (consecutive stalls); False is the reference's cumulative count."""
    initial_prev_loss: float = 1e6
    """L_prev before the first iteration of a level (the reference's 1e+6)."""
    samples: int = 2000
    """Random points drawn once from each cloud for the chamfer loss (all points when the cloud is smaller)."""
    seed: int = 0
    """Seed of the sample draw and of the parameter initialisation."""

    # --- losses ------------------------------------------------------------------------------
    loss: str = "chamfer"
    """Loss mode: "chamfer", "landmark", "mixed" (landmark + w_cd * chamfer) or "auto" (landmark/mixed with landmarks, else chamfer)."""
    w_cd: float = 0.0
    """Weight of the chamfer term in "mixed" mode; "auto" picks mixed when it is > 0."""
    trunc_cd: Optional[float] = None
    """Chamfer truncation, compared with the SQUARED NN distance (m^2): pairs with d^2 >= trunc_cd count as 0. None: no truncation."""
    sqrt_eps: float = 1e-12
    """Chamfer uses sqrt(d^2 + sqrt_eps): the reference's sqrt(0) has an infinite gradient (m^2)."""
    landmark_loss: str = "l2"
    """Per-landmark penalty rho(r) of the residual r = |T(p) - q|: "l2" (r^2, the reference), "geman_mcclure" (s^2 r^2 / (s^2 + r^2)) or "truncated" (min(r^2, s^2))."""
    landmark_scale: float = 0.05
    """Scale s of the robust landmark penalties (m): residuals well above it have bounded or no influence."""
    landmark_scale_adaptive: float = 0.0
    """If > 0, the robust scale of each level is max(landmark_scale, this * median residual at the level's start);
    with landmark_scale_decay < 1 only level 0 takes its scale from the residuals (see there)."""
    landmark_scale_decay: float = 1.0
    """Annealed robust scale (graduated non-convexity over the pyramid): < 1 gives level i the scale
    max(landmark_scale, s_0 · decay^i), s_0 = max(landmark_scale, landmark_scale_adaptive · median residual at
    level 0). The coarse levels see a wide, nearly quadratic penalty; the fine levels a scale at the noise
    level (landmark_scale), where outliers no longer pull. 1: no annealing."""
    landmark_noise_factor: float = 0.0
    """If > 0, no level's robust scale is below this times the landmark_noise_quantile quantile of the landmark
    residuals at that level's start: the annealing stops at the matches' own noise level (superpoint matches are
    centimetres off even when right; exact ones are not) instead of squeezing noisy inliers out."""
    landmark_noise_quantile: float = 0.3
    """Quantile of landmark_noise_factor: a low one, so that up to 1 - q of wrong matches do not set the noise level."""
    landmark_normalize: bool = False
    """Divide the robust penalty by s² (Geman-McClure becomes r² / (s² + r²), in [0, 1)): as the scale anneals
    down, clean landmarks stay stiff against the chamfer term instead of fading with s²."""
    min_trusted_landmarks: int = 0
    """After a robust fit, the landmarks whose final residual is below trust_factor · (last level's scale) are
    'trusted'; with fewer than this many the back-end refits chamfer-only (and says so). 0: never."""
    trust_factor: float = 2.0
    """See min_trusted_landmarks."""
    rigid_rescue: bool = False
    """Where the robust fit would fall back for too few trusted landmarks (min_trusted_landmarks), first try again
    from the correspondences' rigid motion: RANSAC (nonrigid.ops.ransac_rigid, threshold rigid_rescue_thresh) over
    the used correspondences; when at least max(min_trusted_landmarks, rigid_rescue_min_fraction · used) of them
    agree with one motion, the target is moved into the source's frame by its inverse, the fit (and the choice
    against chamfer-only) is made there, and the result is that fit followed by the motion (ndp/backend.py). A
    large, mostly rigid motion makes the first robust scale so wide that the annealed fit never locks onto the
    matches (docs/PRUNING.md); the fallback is kept when the refit trusts too few landmarks too."""
    rigid_rescue_thresh: float = 0.1
    """RANSAC inlier threshold of rigid_rescue (model units, metres)."""
    rigid_rescue_min_fraction: float = 0.5
    """rigid_rescue needs this fraction of the used correspondences to agree with one rigid motion."""
    rigid_rescue_trust_fraction: float = 0.0
    """rigid_rescue also tries where the robust fit trusts enough landmarks for no fallback but fewer than this
    fraction of those it was given (many matches, e.g. ``matcher.grid_offsets``, make an absolute count easy to
    reach by chance). The rescued fit replaces the robust one only when it trusts more landmarks; the choice against
    chamfer-only and the guard then run as for a rescue of a fallback. 0: only where it would fall back."""
    select_against_chamfer: bool = False
    """With correspondences, also fit chamfer-only NDP and keep it instead when it explains the data clearly
    better without more distortion (ndp/select.py): the matches then cannot make a complete-surface pair worse."""
    select_chamfer_ratio: float = 0.5
    """The chamfer-only fit must reach at most this times the matched fit's two-way chamfer (ndp/select.py)."""
    select_distortion_ratio: Optional[float] = 1.0
    """... and either reach at most this times its local distortion (ndp/select.py; None: no distortion test)
    ..."""
    select_agreement_ratio: Optional[float] = None
    """... or carry at least this times the matched fit's fraction of the correspondences to within the matched
    fit's trust radius (ndp/select.py; None: no agreement test)."""
    select_refit: bool = False
    """When the chamfer-only fit is kept (select_against_chamfer), refit with the correspondences it agrees with
    (within the agreement radius; at least max(min_trusted_landmarks, 2 · min_landmarks) of them), subject to the
    held-out test of select_refit_ratio, and keep the refit unless the rule still prefers chamfer-only over it
    (ndp/backend.py, ndp/select.py): matches a right chamfer fit confirms then sharpen it."""
    select_refit_ratio: float = 0.5
    """The refit (select_refit) is fitted to every other agreeing match and kept only when it carries the others to
    within this times chamfer-only's median residual on them (ndp/backend.py)."""
    select_holdout: bool = False
    """Where the agreement test decides (the chamfer-only fit explains the data clearly better but is more distorted),
    measure the matched fit's agreement on correspondences it did not see: fit to every other used correspondence and
    count how many of the rest that fit carries to within the agreement radius, against chamfer-only on the same
    rest (select_agreement_ratio applies to these two, and chamfer-only must carry at least min_trusted_landmarks of
    them; ndp/backend.py). A fit agrees with the matches it was fitted to by construction, so its own agreement
    overstates how much the matches tell; needs at least 2 · max(min_trusted_landmarks, min_landmarks) used
    correspondences, otherwise the plain agreement test stays."""
    select_void_distortion_ratio: Optional[float] = None
    """Where the held-out test (select_holdout) ran and is no evidence either way, because neither the fit to half of
    the correspondences nor chamfer-only carries min_trusted_landmarks of the held-out ones, keep chamfer-only when
    it explains the data clearly better (select_chamfer_ratio) and is at most this times as distorted as the matched
    fit (ndp/backend.py). None: off, the matched fit stays there (docs/PRUNING.md)."""
    use_confidence: bool = False
    """Weight each landmark's penalty by its correspondence confidence (weighted mean)."""
    min_landmarks: int = 3
    """With fewer (positive-weight) landmarks the landmark/mixed loss falls back to chamfer, with a warning."""

    def __post_init__(self) -> None:
        def bad(name: str, message: str) -> None:
            raise InputError("ndp", f"{name}: {message}")

        if self.loss not in LOSS_MODES:
            bad("loss", f"expected one of {', '.join(LOSS_MODES)}, got {self.loss!r}")
        if self.landmark_loss not in LANDMARK_LOSSES:
            bad("landmark_loss", f"expected one of {', '.join(LANDMARK_LOSSES)}, got {self.landmark_loss!r}")
        if self.motion not in MOTION_TYPES:
            bad("motion", f"expected one of {', '.join(MOTION_TYPES)}, got {self.motion!r}")
        for name in ("levels", "depth", "width", "max_iters", "patience", "samples", "warp_chunk"):
            if getattr(self, name) < 1:
                bad(name, f"must be >= 1, got {getattr(self, name)}")
        if self.min_landmarks < 0:
            bad("min_landmarks", f"must be >= 0, got {self.min_landmarks}")
        for name in ("lr", "output_scale", "landmark_scale", "sqrt_eps", "rotation_eps"):
            if not getattr(self, name) > 0:
                bad(name, f"must be > 0, got {getattr(self, name)}")
        if not 0 < self.landmark_noise_quantile < 1 or self.landmark_noise_factor < 0:
            bad("landmark_noise_quantile", "need 0 < landmark_noise_quantile < 1 and landmark_noise_factor >= 0")
        if not 0 < self.landmark_scale_decay <= 1:
            bad("landmark_scale_decay", f"must be in (0, 1], got {self.landmark_scale_decay}")
        if self.min_trusted_landmarks < 0:
            bad("min_trusted_landmarks", f"must be >= 0, got {self.min_trusted_landmarks}")
        for name in ("w_cd", "stop_loss", "rel_tol", "landmark_scale_adaptive", "trust_factor", "select_chamfer_ratio",
                     "select_distortion_ratio", "select_agreement_ratio", "select_refit_ratio",
                     "select_void_distortion_ratio"):
            if getattr(self, name) is not None and getattr(self, name) < 0:
                bad(name, f"must be >= 0, got {getattr(self, name)}")
        if not self.rigid_rescue_thresh > 0:
            bad("rigid_rescue_thresh", f"must be > 0, got {self.rigid_rescue_thresh}")
        if not 0 <= self.rigid_rescue_min_fraction <= 1:
            bad("rigid_rescue_min_fraction", f"must be in [0, 1], got {self.rigid_rescue_min_fraction}")
        if not 0 <= self.rigid_rescue_trust_fraction <= 1:
            bad("rigid_rescue_trust_fraction", f"must be in [0, 1], got {self.rigid_rescue_trust_fraction}")
        if self.trunc_cd is not None and not self.trunc_cd > 0:
            bad("trunc_cd", f"must be > 0 or null, got {self.trunc_cd}")

    def to_dict(self) -> dict:
        """Plain values (yaml.safe_dump / torch.save(weights_only) friendly)."""
        return dataclasses.asdict(self)

    def replace(self, **changes) -> "NDPConfig":
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_options(cls, options: Optional[dict] = None) -> "NDPConfig":
        """Build from an options dict: an optional ``"preset"`` key, then field overrides.

        Raises:
            InputError: unknown preset, unknown key, wrong type or invalid value.
        """
        options = dict(options or {})
        name = options.pop("preset", None)
        if name is None:
            return build_dataclass(cls, options, where="ndp")
        return build_preset(cls, PRESETS, name, options, where="ndp")


PRESETS: dict[str, dict] = {
    # NDP of the paper (config/NDP.yaml): chamfer only, 9 levels.
    "reference": {"loss": "chamfer", "levels": 9},
    # LNDP (config/LNDP.yaml): landmark loss only, 10 levels; trunc_cd kept for w_cd > 0.
    # Departure: stop_loss 1e-6 instead of 1e-4. The landmark loss is a mean SQUARED distance, so
    # the reference's 1e-4 stops every level once the RMS residual is below 1 cm (0.1 mm for the
    # L1 chamfer it was written for); 1e-6 is an RMS of 1 mm.
    "lndp": {"loss": "landmark", "levels": 10, "w_cd": 0.0, "trunc_cd": 0.25, "stop_loss": 1e-6},
    # The reference with consecutive-stall patience (not the reference): the mid levels run until
    # they really stall instead of stopping on stalls scattered through their first iterations.
    "reference_consecutive": {"loss": "chamfer", "levels": 9, "patience_reset": True},
    # Landmarks plus a truncated chamfer term: fills regions without landmarks (partial overlap)
    # and tolerates a learned matcher's outliers through the Geman-McClure penalty. w_cd 0.1 was chosen
    # on the synthetic VALIDATION pairs with the shipped Diff-PCR matches (docs/NDP.md): EPE 0.078 m
    # against 0.092 m for 0.01 and 0.099 m for lndp.
    "mixed": {
        "loss": "mixed", "levels": 10, "w_cd": 0.1, "trunc_cd": 0.25, "stop_loss": 1e-6,
        "landmark_loss": "geman_mcclure", "landmark_scale": 0.05, "landmark_scale_adaptive": 3.0,
        "use_confidence": True,
    },
    # The default with correspondences: mixed, with graduated non-convexity over the pyramid. The
    # Geman-McClure scale starts wide (3x the median residual) and halves per level down to the noise
    # level 0.02 m (landmark_noise_factor > 0 would stop it at the residuals' own noise level instead: it
    # broke the chamfer fallback and the 80 %-outlier case, tests/ndp); the penalty is divided by s^2, so clean landmarks end as stiff as LNDP's while outliers stop
    # pulling; fewer than 8 landmarks that agree with the result -> chamfer-only refit. Chosen on the
    # synthetic validation split (docs/PRUNING.md). Where the held-out test shows nothing (neither fit carries 8
    # held-out matches), chamfer-only is kept when at most 1.25x as distorted (validation rows, docs/PRUNING.md).
    # Where the fit trusts too few matches, it is fitted again from the matches' RANSAC rigid motion when half of
    # them share one (a large, mostly rigid motion the annealed fit never locks onto: docs/PRUNING.md), and also
    # where it trusts fewer than a fifth of them (hundreds of matches from matcher.grid_offsets make the count of 8
    # easy to reach by chance; 39 validation rows, docs/DIFFPCR.md "More matches: shifted grids").
    "robust": {
        "loss": "mixed", "levels": 10, "w_cd": 0.1, "trunc_cd": 0.25, "stop_loss": 1e-6,
        "landmark_loss": "geman_mcclure", "landmark_scale": 0.02, "landmark_scale_adaptive": 3.0,
        "landmark_scale_decay": 0.5, "landmark_normalize": True, "use_confidence": True,
        "min_trusted_landmarks": 8, "trust_factor": 2.0, "select_against_chamfer": True,
        "select_agreement_ratio": 0.9, "select_holdout": True, "select_void_distortion_ratio": 1.25,
        "rigid_rescue": True, "rigid_rescue_trust_fraction": 0.2,
    },
    # User landmarks without a matcher (run --landmarks, --matcher none): the chamfer fit of
    # reference_consecutive with the landmarks as a plain l2 term, the chamfer weighted 0.1. A handful of
    # exact landmarks steers the fit without outweighing the surface: on the cactus scan with 10 landmarks the
    # per-vertex error is 10.7 mm against 13.6 mm for chamfer alone and 40.6 mm for the robust preset, which
    # was tuned for hundreds of learned matches (bench --only template; docs/REFINE.md).
    "chamfer_landmarks": {"loss": "mixed", "levels": 9, "patience_reset": True, "w_cd": 0.1},
}
"""Named override sets on top of the :class:`NDPConfig` defaults."""

_NOTES = {
    "reference": "NDP of the paper (rabbityl/DeformationPyramid config/NDP.yaml): chamfer only, 9 levels",
    "lndp": "LNDP (config/LNDP.yaml): landmark loss only, 10 levels; stop_loss 1e-6, not 1e-4 (docs/NDP.md)",
    "reference_consecutive": "the reference with consecutive-stall patience: the default without correspondences",
    "mixed": "landmarks (Geman-McClure, confidence-weighted) + 0.1 x truncated chamfer (docs/NDP.md)",
    "robust": "mixed with an annealed robust scale and a chamfer-only refit: the default with correspondences "
              "(docs/PRUNING.md)",
    "chamfer_landmarks": "chamfer NDP plus user landmarks as an l2 term (chamfer weight 0.1): the default when the "
                         "only correspondences are the user's landmarks (docs/REFINE.md)",
}
"""One line per preset for the header of its YAML file."""


def preset(name: str, **overrides) -> NDPConfig:
    """The config of preset ``name`` (a key of :data:`PRESETS`) with optional field overrides.

    Raises:
        InputError: unknown preset, unknown field, wrong type or invalid value.
    """
    return build_preset(NDPConfig, PRESETS, name, overrides, where="ndp")


def preset_yaml(name: str) -> str:
    """The text of ``configs/ndp/<name>.yaml``: a pipeline config whose ``backend`` section is the preset.

    ``nonrigid run --config configs/ndp/<name>.yaml ...`` is ``--set backend.preset=<name>``; the resolved
    values are listed as comments (they are not keys: spelled-out keys would pin ``seed`` and change what the
    back-end's chamfer fallback starts from). Regenerate with ``python scripts/write_preset_configs.py``.
    """
    import yaml

    cfg, own = preset(name), PRESETS[name]
    lines = [f"# NDP back-end preset `{name}` (ndp/config.py PRESETS):", f"# {_NOTES.get(name, name)}.",
             "# A pipeline config:",
             f"#   nonrigid run --config configs/ndp/{name}.yaml --source A --target B",
             f"# is `--set backend.preset={name}`.",
             "# Combine with --set backend.<field>=<value>, --matcher, --pruner. Generated from the code by",
             "#   python scripts/write_preset_configs.py",
             "# (tests/nonrigid/test_presets.py fails when this file is stale): edit ndp/config.py, not this file.",
             "#",
             "# Resolved NDPConfig values (* = set by the preset; the rest are the NDPConfig defaults; `seed` follows",
             "# the pipeline's --seed unless backend.seed is set):"]
    for key, value in cfg.to_dict().items():
        text = yaml.safe_dump({key: value}, default_flow_style=True, width=1000).strip()[1:-1]
        lines.append(f"#   {text}{'  *' if key in own else ''}")
    lines.append(yaml.safe_dump({"backend": {"name": "ndp", "preset": name}}, sort_keys=False).rstrip())
    return "\n".join(lines) + "\n"

