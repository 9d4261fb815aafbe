"""Typed configuration of the Diff-PCR matcher: one dataclass per component, presets, yaml-safe dicts.

Every weight and threshold used by a module or a loss is a field here (docs/DIFFPCR.md, "config").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

__all__ = [
    "BackboneConfig", "TransformerConfig", "DenoiserConfig", "DiffusionConfig", "SamplerConfig",
    "CorrespondenceConfig", "LossConfig", "TrainConfig", "DiffPCRConfig", "PRESETS", "preset", "presets",
    "preset_yaml", "from_dict", "to_dict", "validate", "with_compat_official",
]


@dataclass(frozen=True)
class BackboneConfig:
    """KPConv-FPN backbone and its preprocessing (grid subsampling, radius neighbours)."""

    first_subsampling_dl: float = 0.01
    """Grid size dl_0 of level 0, in metres (4DMatch 0.01); level l uses dl_l = dl_0 · 2^l (docs/DIFFPCR.md §R1)."""
    subsample_input: bool = False
    """False (4DMatch reference): level 0 is the raw input points. True: level 0 is the input grid-subsampled
    at dl_0 (3DMatch-style voxelised input; fewer level-0 points, a cheaper first level)."""
    num_levels: int = 4
    """Number of encoder levels (each level doubles the grid size)."""
    coarse_level: int = 2
    """Index of the level whose nodes are the coarse superpoints P̂, Q̂."""
    conv_radius: float = 2.5
    """KPConv neighbourhood radius r_l = conv_radius · dl_l; also the pool radius (upsample: 2 r_l)."""
    kp_extent: float = 2.0
    """Kernel point influence extent σ_l = kp_extent · dl_l (linear influence max(0, 1 − d/σ_l))."""
    num_kernel_points: int = 15
    """Kernel points per KPConv ("center" disposition: one at the centre, the rest around it)."""
    kernel_radius_ratio: float = 0.66
    """Mean distance of the non-centre kernel points to the centre, as a fraction of r_l (reference 0.66, so
    0.66 · 2.5 · dl_l = 1.65 dl_l)."""
    kernel_seed: int = 0
    """Seed of the deterministic repulsion optimisation that places the kernel points."""
    first_feats: int = 128
    """Width of the first convolution block (4DMatch: 128, then 256)."""
    feature_dim: int = 528
    """Coarse feature width d fed to the transformer (divisible by 6 and by the number of heads)."""
    neighbour_limits: list[int] | None = None
    """Per-level cap K_l on radius neighbours (conv, pool and upsample of level l; nearest kept). None = no cap
    (every neighbour within the radius). Calibrate once with ``diffpcr.preprocess.calibrate_neighbour_limits``
    and store the result here (§R12 #15): it is never recomputed at test time."""
    max_points: int = 30000
    """Cap on input points per cloud: callers draw ``diffpcr.preprocess.cap_indices`` before ``build_batch`` and
    subsample per-point data (s2t_flow) with the same indices (§R2)."""
    grid_arithmetic: str = "float32"
    """Arithmetic of voxel keys and radius tests. "float32" mirrors the reference C++ (float coordinates), so
    points lying exactly on voxel faces, common in 4DMatch clouds back-projected from millimetre depth, fall into
    the same voxels as in the reference; "float64" gives the exact lattice. Barycentres accumulate in float64."""
    neighbour_normalisation: str = "positive_count"
    """Division of each KPConv output: "positive_count" (reference code: by the number of neighbours whose
    feature row sums to > 0, at least 1), "valid_count" (by the number of non-shadow neighbours), "none"."""
    norm: str = "instance_stack"
    """Normalisation after each conv/unary: "instance_stack" (reference: InstanceNorm1d without affine over the
    whole stacked batch, so features depend on batch composition), "instance_cloud" (the same per cloud),
    "batch" (BatchNorm1d), "group" (GroupNorm per point), "none" (a learnable bias only)."""
    norm_groups: int = 32
    """Groups of "group" norm (lowered to a divisor of the channel count)."""
    norm_eps: float = 1e-5
    """Epsilon of every normalisation."""
    norm_momentum: float = 0.1
    """Running-statistics momentum of "batch" norm (PyTorch convention)."""
    leaky_slope: float = 0.1
    """Negative slope of every leaky ReLU."""
    shadow_distance: float = 1e6
    """Coordinate of the far shadow point appended to the supports (metres), so shadow slots get zero influence."""
    max_gather_elements: int = 2**25
    """Memory bound of one KPConv chunk: queries are processed in chunks whose gathered tensors hold at most
    this many elements (the result does not depend on it)."""
    deform_radius: float = 5.0
    """Only sizes the calibration histogram: ceil(4/3 π (deform_radius + 1)^3) = 905 bins."""
    calibration_keep_ratio: float = 0.8
    """K_l = the smallest neighbourhood size that covers this fraction of the calibration neighbourhoods."""
    calibration_min_samples: int = 2000
    """Calibration reads samples until every level has counted more than this many neighbourhoods."""


# ---------------------------------------------------------------------------------------------------------------


def _lepard_layers() -> list[str]:
    return ["self", "cross", "positioning", "self", "cross"]


@dataclass(frozen=True)
class TransformerConfig:
    """The Lepard-style repositioning transformer and its matching heads (§R3–§R7)."""

    feature_dim: int = 528
    """Feature width d; must equal ``BackboneConfig.feature_dim`` (divisible by 6 and by ``n_heads``)."""
    n_heads: int = 4
    """Attention heads; the per-head logit scale is √(d/H) (§R12 #10, official)."""
    layer_types: list[str] = field(default_factory=_lepard_layers)
    """Layer sequence: "self", "cross" (attention) and "positioning" (matching head → soft Procrustes →
    re-encode the source positions)."""
    rotary_voxel: float = 0.04
    """Voxel size s_vox (metres) that positions are divided by before the rotary encoding (§R4)."""
    rotary_base: float = 10000.0
    """Frequency base of the rotary encoding: ω_k = base^(−2k/D), D = d/3."""
    sinkhorn_iters: int = 3
    """Log-domain Sinkhorn iterations of every matching head (§R6)."""
    dustbin_init: float = 1.0
    """Initial value of each matching head's learnable dustbin score α (§R6)."""
    max_condition_num: float = 40.0
    """Soft-Procrustes gate: a fit with σ_max/σ_min ≥ this is replaced by the identity (§R7; 0 = never warp)."""
    topk_sample_rate: float = 1.0
    """K = int(max(N, M) · rate) entries of the matrix feed the soft Procrustes (§R7, §R12 #6)."""
    procrustes_weight_eps: float = 1e-4
    """Weights are normalised by (Σ|w| + eps) before the weighted Kabsch (§R7)."""
    compat_official: bool = False
    """True: the shipped code's matching head (W_P on both sides, logit scale 1/d; §R12 #8, #9). False: the
    paper's separate W_P, W_Q and 1/√d."""


@dataclass(frozen=True)
class DenoiserConfig:
    """The denoising module g_θ (paper Algorithm 1; §R8)."""

    feature_dim: int = 528
    """Feature width d; must equal ``BackboneConfig.feature_dim``."""
    n_heads: int = 4
    """Attention heads."""
    n_layers: int = 6
    """Attention layers, alternating self, cross, self, cross, … (paper: 6)."""
    rotary_voxel: float = 0.04
    """Voxel size s_vox (metres) of the rotary encoding of the warped source and the target nodes."""
    rotary_base: float = 10000.0
    """Frequency base of the rotary encoding."""
    sinkhorn_iters: int = 3
    """Iterations of both Sinkhorn projections (input E^t and output logits)."""
    dustbin_init: float = 1.0
    """Initial dustbin score; one parameter shared by the input and the output projection (as official)."""
    max_condition_num: float = 40.0
    """Condition-number gate of the soft Procrustes on Sinkhorn(E^t) (§R7)."""
    topk_sample_rate: float = 1.0
    """K = int(max(N, M) · rate) top entries of Sinkhorn(E^t) feed the soft Procrustes."""
    procrustes_weight_eps: float = 1e-4
    """Weight normaliser eps of the soft Procrustes."""
    use_timestep: bool = True
    """Condition on t (paper g_θ(E^t, t, C)): sinusoidal embedding (width d) → 2-layer MLP → added to both
    streams before each layer (§R12 #1). False = the official network, which ignores t."""
    timestep_base: float = 10000.0
    """Frequency base of the sinusoidal timestep embedding."""
    compat_official: bool = False
    """True: shared W_P and 1/d logits (§R12 #8, #9) and sigmoid(E^t) as the Sinkhorn input in training only
    (§R12 #2). False: separate W_Q, 1/√d, identity input transform in training and sampling."""


@dataclass(frozen=True)
class DiffusionConfig:
    """Forward process and training-time noising (§R9)."""

    num_steps: int = 1000
    """T, the number of diffusion steps (indices t = 0..T−1)."""
    cosine_s: float = 0.008
    """Offset s of the cosine schedule."""
    max_beta: float = 0.999
    """Upper clip of β_t."""
    t_per_sample: bool = True
    """Draw t ~ U{0..T−1} per batch element (paper, §R12 #12); False = one t for the whole batch (official)."""


@dataclass(frozen=True)
class SamplerConfig:
    """Reverse (DDIM) sampling at inference (paper Algorithm 3; §R9, §R12 #3–#5)."""

    steps: int = 20
    """S, the number of denoiser calls; timesteps int(linspace(0, start, S+1)) reversed."""
    eta: float = 0.0
    """DDIM η ∈ [0, 1]; 0 = deterministic (default; the paper reports it slightly better), 1 = official."""
    init: str = "gaussian"
    """E^T: "gaussian" (N(0, I)) or "backbone" (the Lepard-head matrix used as E^T)."""
    start_step: int | None = None
    """τ_0, the first timestep of the reverse chain (None = T−1); useful with init = "backbone"."""
    compat_official: bool = False
    """True: noise z is added at the last step too and the output is sigmoid(E_final) (the shipped code);
    False: z = 0 at the last step and the output is the last Ê_0 (paper)."""


@dataclass(frozen=True)
class CorrespondenceConfig:
    """Coarse correspondences from the final matrix (§R11, §R12 #5)."""

    threshold: float = 0.2
    """Keep entries of Ê_0 above this (the official sigmoid(E) > 0.55 is E > logit(0.55) ≈ 0.2007)."""
    mutual: bool = True
    """Keep only entries that are both the row maximum and the column maximum."""


@dataclass(frozen=True)
class LossConfig:
    """Training losses (§R10, §R12 #11): L = w_M·L_M + w_W·L_W + w_S·L_simple."""

    focal_alpha: float = 0.25
    """Focal α."""
    focal_gamma: float = 2.0
    """Focal γ."""
    focal_eps: float = 1e-6
    """Predictions are clamped to [eps, 1 − eps] before the logarithms."""
    focal_balanced: bool = False
    """True: α on positives and (1 − α) on negatives; False: α on both terms (official)."""
    matching_weight: float = 1.0
    """w_M, weight of the focal loss on the Lepard-head matrix."""
    warp_weight: float = 0.1
    """w_W, weight of the warping loss L_W (official 4DMatch 0.1; paper writes an unweighted sum)."""
    simple_weight: float = 1.0
    """w_S, weight of the focal loss on the denoiser's Ê_0."""
    positioning_weight: float = 1.0
    """Weight of the focal + warping losses on each positioning layer of the Lepard head (Lepard's loss; the
    Diff-Reg code drops them but starts from a trained Lepard checkpoint; 0 = official)."""
    warp_min_recall: float = 0.01
    """L_W counts only when the coarse recall of the Lepard matrix exceeds this."""
    recall_threshold: float = 0.2
    """Confidence threshold of the (mutual) predicted matches used for that recall."""
    gt_match_radius: float = 0.024
    """E⁰: mutual nearest neighbours closer than this (metres) after the GT warp (§R9)."""
    gt_flow_k: int = 3
    """Dense source points blended (IDW) into the coarse GT flow."""
    gt_flow_min_dist: float = 1e-10
    """Distance floor of that IDW."""


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation (§R10)."""

    optimizer: str = "sgd"
    """"sgd" (official) or "adam" (faster to converge for the small CPU preset)."""
    lr: float = 0.015
    """Learning rate."""
    momentum: float = 0.93
    """SGD momentum."""
    adam_betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    """Adam β₁, β₂."""
    weight_decay: float = 1e-6
    """Weight decay."""
    lr_decay: float = 0.95
    """ExponentialLR γ, applied once per epoch."""
    batch_size: int = 2
    """Pairs per step."""
    epochs: int = 30
    """Epochs (paper ≈ 30)."""
    grad_clip_norm: float | None = None
    """Clip the global gradient norm to this; None = no clipping (official)."""
    skip_nonfinite_grad: bool = True
    """Skip an optimiser step when any gradient is NaN or Inf (official)."""
    augment_rotation_prob: float = 0.5
    """Probability of a random rotation of the source or the target during training."""
    augment_rotation_deg: float = 180.0
    """Largest Euler angle of that rotation, in degrees: angles uniform in [−a, a]³ (180 = any rotation, as
    Lepard's [0, 2π)³; the small preset uses 20, so that its short CPU schedule is spent on the non-rigid part)."""
    augment_noise: float = 0.002
    """Uniform point noise amplitude a, (u − 0.5)·a, in metres."""
    seed: int = 0
    """Seed of the training run."""
    cache_preprocessing: bool = False
    """Compute each training pair's grids and neighbour indices once, on its unaugmented clouds, and reuse them
    in every epoch (``diffpcr.data``): much less preprocessing per step, but the grids and neighbourhoods no
    longer follow the augmentation (docs/DIFFPCR.md "Training throughput"), so it is off by default."""
    cache_max_mb: float = 4096.0
    """Memory the preprocessing cache may hold per data-loading process (MB); pairs beyond it are preprocessed
    every time."""
    ema_decay: float | None = None
    """Keep an exponential moving average of the weights, θ̄ ← θ̄ + (1 − d)(θ − θ̄) with d = ema_decay after every
    optimiser step, started at the weights the run starts from. A checkpoint then holds the average as its weights
    (what validation, ``best.pt``, an export and every matcher use) and the raw weights as ``train_model`` (what a
    resumed run continues). None = off."""


_SECTIONS = {
    "backbone": BackboneConfig,
    "transformer": TransformerConfig,
    "denoiser": DenoiserConfig,
    "diffusion": DiffusionConfig,
    "sampler": SamplerConfig,
    "correspondence": CorrespondenceConfig,
    "loss": LossConfig,
    "train": TrainConfig,
}


@dataclass(frozen=True)
class DiffPCRConfig:
    """The whole matcher: one section per component, plus the name of the preset it came from."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    """KPConv backbone and preprocessing."""
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    """Lepard-style initial matcher."""
    denoiser: DenoiserConfig = field(default_factory=DenoiserConfig)
    """Denoising module g_θ."""
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    """Schedule and training-time noising."""
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    """DDIM sampler."""
    correspondence: CorrespondenceConfig = field(default_factory=CorrespondenceConfig)
    """Correspondence extraction."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Training losses."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Optimisation."""
    preset: str = "paper"
    """Name of the preset these values started from."""

    def __post_init__(self) -> None:
        validate(self)


def validate(cfg: DiffPCRConfig) -> None:
    """Raise ValueError when the sections disagree (feature width, heads, choices)."""
    d = cfg.backbone.feature_dim
    for name in ("transformer", "denoiser"):
        sec = getattr(cfg, name)
        if sec.feature_dim != d:
            raise ValueError(f"{name}.feature_dim = {sec.feature_dim} differs from backbone.feature_dim = {d}")
        if d % 6 != 0 or d % sec.n_heads != 0:
            raise ValueError(f"feature_dim = {d} must be divisible by 6 and by {name}.n_heads = {sec.n_heads}")
    bad = [t for t in cfg.transformer.layer_types if t not in ("self", "cross", "positioning")]
    if bad:
        raise ValueError(f"transformer.layer_types: unknown layer type(s) {bad}")
    if cfg.sampler.init not in ("gaussian", "backbone"):
        raise ValueError(f"sampler.init must be 'gaussian' or 'backbone', got {cfg.sampler.init!r}")
    if not 0.0 <= cfg.sampler.eta <= 1.0:
        raise ValueError(f"sampler.eta must lie in [0, 1], got {cfg.sampler.eta}")
    if cfg.train.ema_decay is not None and not 0.0 < float(cfg.train.ema_decay) < 1.0:
        raise ValueError(f"train.ema_decay must be in (0, 1) or null, got {cfg.train.ema_decay!r}")
    if cfg.train.optimizer not in ("sgd", "adam"):
        raise ValueError(f"train.optimizer must be 'sgd' or 'adam', got {cfg.train.optimizer!r}")


def to_dict(cfg: DiffPCRConfig) -> dict:
    """A plain, ``yaml.safe_dump``-able dict of ``cfg`` (lists, numbers, strings, None only)."""
    return dataclasses.asdict(cfg)


def from_dict(values: dict) -> DiffPCRConfig:
    """Build a DiffPCRConfig from a (yaml-loaded) dict.

    ``values["preset"]`` (default "paper") names the preset the other keys are merged into, section by section,
    so ``{"preset": "small", "denoiser": {"n_layers": 2}}`` is the small preset with two denoiser layers
    (``preset("small", denoiser={"n_layers": 2})``). Unknown sections or keys, and values of the wrong type,
    raise ``nonrigid.errors.InputError``.
    """
    from nonrigid.errors import InputError

    if not isinstance(values, dict):
        raise InputError("diffpcr config", f"expected a mapping, got {type(values).__name__}")
    unknown = sorted(set(values) - set(_SECTIONS) - {"preset"})
    if unknown:
        raise InputError("diffpcr config", f"unknown section(s) {', '.join(unknown)}; known: "
                                           f"{', '.join(sorted(_SECTIONS))}, preset")
    for key, section in values.items():
        if key != "preset" and not isinstance(section, dict):
            raise InputError("diffpcr config", f"section {key!r} must be a mapping")
    return preset(values.get("preset", "paper"), **{k: v for k, v in values.items() if k != "preset"})


def with_compat_official(cfg: DiffPCRConfig) -> DiffPCRConfig:
    """A copy of ``cfg`` that behaves like the shipped Diff-Reg code (to load its weights and reproduce it):
    shared W_P and 1/d logits, sigmoid Sinkhorn input in training, no timestep input, η = 1 with noise at the
    last step, sigmoid output with threshold 0.55, one t per batch, unsupervised positioning layers
    (§R12 #1, #2, #4, #5, #8, #9, #12)."""
    out = from_dict(to_dict(cfg) | {"preset": cfg.preset})
    replace = dataclasses.replace
    return replace(out, transformer=replace(out.transformer, compat_official=True),
                   denoiser=replace(out.denoiser, compat_official=True, use_timestep=False),
                   sampler=replace(out.sampler, compat_official=True, eta=1.0),
                   diffusion=replace(out.diffusion, t_per_sample=False),
                   loss=replace(out.loss, positioning_weight=0.0),
                   correspondence=replace(out.correspondence, threshold=0.55))  # sigmoid(E_final) in compat mode


PRESETS: dict[str, dict] = {
    # The 4DMatch values of the paper: the dataclass defaults.
    "paper": {},
    # Small: d = 96 (96/6 = 16, 96/4 = 24), a 0.02 m first grid (coarse nodes at 4·dl0 = 0.08 m), so about
    # 8× fewer coarse nodes than the paper's 0.04 m level; the rotary voxel and the GT radius scale with the
    # coarse grid (0.04 → 0.08 m, 0.024 → 0.048 m: 0.6 × the coarse spacing, as in the paper).
    "small": {
        "backbone": {"first_subsampling_dl": 0.02, "feature_dim": 96, "first_feats": 32, "max_points": 8000},
        "transformer": {"feature_dim": 96, "n_heads": 4, "rotary_voxel": 0.08},
        "denoiser": {"feature_dim": 96, "n_heads": 4, "n_layers": 4, "rotary_voxel": 0.08},
        "loss": {"gt_match_radius": 0.048},
        # Adam converges in far fewer steps than SGD(0.015, 0.93) on a CPU budget of a few hours.
        # Rotations bounded to ±20° per Euler angle (the synthetic camera rig already varies the view): with
        # Lepard's full-range rotations the first few hundred CPU steps learned nothing (docs/DIFFPCR.md).
        "train": {"optimizer": "adam", "lr": 1e-3, "weight_decay": 0.0, "lr_decay": 0.7, "epochs": 4,
                  "grad_clip_norm": 10.0, "augment_rotation_deg": 20.0},
    },
}
"""Named override dicts (section -> field -> value) on the :class:`DiffPCRConfig` defaults: "paper" (the paper's
4DMatch values) and "small" (trainable on 2 CPU cores). The project's one preset convention
(``nonrigid.config.build_preset``), as ``ndp.config.PRESETS``."""


def preset(name: str, **overrides) -> DiffPCRConfig:
    """A fresh config of preset ``name`` with optional section overrides, e.g. ``preset("small",
    denoiser={"n_layers": 2})`` (merged into the preset's own dicts); ``cfg.preset`` is ``name``.

    Raises:
        nonrigid.errors.InputError: unknown preset, section or key, a wrong type, or sections that disagree.
    """
    from nonrigid.config import build_preset
    from nonrigid.errors import InputError

    try:
        return build_preset(DiffPCRConfig, PRESETS, name, overrides, where="diffpcr config", name_field="preset")
    except InputError:
        raise
    except ValueError as exc:  # validate(): sections that disagree
        raise InputError("diffpcr config", str(exc)) from None


def presets() -> dict[str, DiffPCRConfig]:
    """Fresh configs of every preset: ``{name: preset(name)}``."""
    return {name: preset(name) for name in PRESETS}


def preset_yaml(name: str) -> str:
    """The text of ``configs/diffpcr/<name>.yaml``: every field of ``preset(name)`` spelled out, for
    ``nonrigid train --config configs/diffpcr/<name>.yaml`` (loaded by :func:`from_dict`). Regenerate with
    ``python scripts/write_preset_configs.py``."""
    import yaml

    notes = {"paper": "the 4DMatch values of the Diff-PCR paper and the official code (docs/DIFFPCR.md)",
             "small": "trainable on 2 CPU cores (d = 96, a 0.02 m first grid, Adam)"}
    header = [f"# Diff-PCR matcher, preset `{name}` (diffpcr/config.py PRESETS):", f"# {notes.get(name, name)}.",
              "# Every field spelled out:",
              f"#   nonrigid train --config configs/diffpcr/{name}.yaml --data DIR --out RUN [--set SECTION.KEY=VALUE]",
              "# Generated from the code by `python scripts/write_preset_configs.py` (tests/nonrigid/test_presets.py",
              "# fails when this file is stale): edit diffpcr/config.py, not this file. backbone.neighbour_limits:",
              "# null = calibrated once from the training data at the start of a fresh run, stored in its checkpoints."]
    return "\n".join(header) + "\n" + yaml.safe_dump(to_dict(preset(name)), sort_keys=False)
