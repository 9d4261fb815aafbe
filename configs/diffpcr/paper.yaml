# Diff-PCR matcher, preset `paper` (diffpcr/config.py PRESETS):
# the 4DMatch values of the Diff-PCR paper and the official code (docs/DIFFPCR.md).
# Every field spelled out:
#   nonrigid train --config configs/diffpcr/paper.yaml --data DIR --out RUN [--set SECTION.KEY=VALUE]
# Generated from the code by `python scripts/write_preset_configs.py` (tests/nonrigid/test_presets.py
# fails when this file is stale): edit diffpcr/config.py, not this file. backbone.neighbour_limits:
# null = calibrated once from the training data at the start of a fresh run, stored in its checkpoints.
backbone:
  first_subsampling_dl: 0.01
  subsample_input: false
  num_levels: 4
  coarse_level: 2
  conv_radius: 2.5
  kp_extent: 2.0
  num_kernel_points: 15
  kernel_radius_ratio: 0.66
  kernel_seed: 0
  first_feats: 128
  feature_dim: 528
  neighbour_limits: null
  max_points: 30000
  grid_arithmetic: float32
  neighbour_normalisation: positive_count
  norm: instance_stack
  norm_groups: 32
  norm_eps: 1.0e-05
  norm_momentum: 0.1
  leaky_slope: 0.1
  shadow_distance: 1000000.0
  max_gather_elements: 33554432
  deform_radius: 5.0
  calibration_keep_ratio: 0.8
  calibration_min_samples: 2000
transformer:
  feature_dim: 528
  n_heads: 4
  layer_types:
  - self
  - cross
  - positioning
  - self
  - cross
  rotary_voxel: 0.04
  rotary_base: 10000.0
  sinkhorn_iters: 3
  dustbin_init: 1.0
  max_condition_num: 40.0
  topk_sample_rate: 1.0
  procrustes_weight_eps: 0.0001
  compat_official: false
denoiser:
  feature_dim: 528
  n_heads: 4
  n_layers: 6
  rotary_voxel: 0.04
  rotary_base: 10000.0
  sinkhorn_iters: 3
  dustbin_init: 1.0
  max_condition_num: 40.0
  topk_sample_rate: 1.0
  procrustes_weight_eps: 0.0001
  use_timestep: true
  timestep_base: 10000.0
  compat_official: false
diffusion:
  num_steps: 1000
  cosine_s: 0.008
  max_beta: 0.999
  t_per_sample: true
sampler:
  steps: 20
  eta: 0.0
  init: gaussian
  start_step: null
  compat_official: false
correspondence:
  threshold: 0.2
  mutual: true
loss:
  focal_alpha: 0.25
  focal_gamma: 2.0
  focal_eps: 1.0e-06
  focal_balanced: false
  matching_weight: 1.0
  warp_weight: 0.1
  simple_weight: 1.0
  positioning_weight: 1.0
  warp_min_recall: 0.01
  recall_threshold: 0.2
  gt_match_radius: 0.024
  gt_flow_k: 3
  gt_flow_min_dist: 1.0e-10
train:
  optimizer: sgd
  lr: 0.015
  momentum: 0.93
  adam_betas:
  - 0.9
  - 0.999
  weight_decay: 1.0e-06
  lr_decay: 0.95
  batch_size: 2
  epochs: 30
  grad_clip_norm: null
  skip_nonfinite_grad: true
  augment_rotation_prob: 0.5
  augment_rotation_deg: 180.0
  augment_noise: 0.002
  seed: 0
  cache_preprocessing: false
  cache_max_mb: 4096.0
  ema_decay: null
preset: paper
