# NDP back-end preset `robust` (ndp/config.py PRESETS):
# mixed with an annealed robust scale and a chamfer-only refit: the default with correspondences (docs/PRUNING.md).
# A pipeline config:
#   nonrigid run --config configs/ndp/robust.yaml --source A --target B
# is `--set backend.preset=robust`.
# Combine with --set backend.<field>=<value>, --matcher, --pruner. Generated from the code by
#   python scripts/write_preset_configs.py
# (tests/nonrigid/test_presets.py fails when this file is stale): edit ndp/config.py, not this file.
#
# Resolved NDPConfig values (* = set by the preset; the rest are the NDPConfig defaults; `seed` follows
# the pipeline's --seed unless backend.seed is set):
#   levels: 10  *
#   k0: -8
#   depth: 3
#   width: 128
#   output_scale: 0.001
#   motion: se3
#   rotation_eps: 0.0001
#   warp_chunk: 16384
#   lr: 0.01
#   max_iters: 500
#   stop_loss: 1.0e-06  *
#   rel_tol: 0.001
#   patience: 15
#   patience_reset: false
#   initial_prev_loss: 1000000.0
#   samples: 2000
#   seed: 0
#   loss: mixed  *
#   w_cd: 0.1  *
#   trunc_cd: 0.25  *
#   sqrt_eps: 1.0e-12
#   landmark_loss: geman_mcclure  *
#   landmark_scale: 0.02  *
#   landmark_scale_adaptive: 3.0  *
#   landmark_scale_decay: 0.5  *
#   landmark_noise_factor: 0.0
#   landmark_noise_quantile: 0.3
#   landmark_normalize: true  *
#   min_trusted_landmarks: 8  *
#   trust_factor: 2.0  *
#   rigid_rescue: true  *
#   rigid_rescue_thresh: 0.1
#   rigid_rescue_min_fraction: 0.5
#   rigid_rescue_trust_fraction: 0.2  *
#   select_against_chamfer: true  *
#   select_chamfer_ratio: 0.5
#   select_distortion_ratio: 1.0
#   select_agreement_ratio: 0.9  *
#   select_refit: false
#   select_refit_ratio: 0.5
#   select_holdout: true  *
#   select_void_distortion_ratio: 1.25  *
#   use_confidence: true  *
#   min_landmarks: 3
backend:
  name: ndp
  preset: robust
