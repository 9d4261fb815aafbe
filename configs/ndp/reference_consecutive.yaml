# NDP back-end preset `reference_consecutive` (ndp/config.py PRESETS):
# the reference with consecutive-stall patience: the default without correspondences.
# A pipeline config:
#   nonrigid run --config configs/ndp/reference_consecutive.yaml --source A --target B
# is `--set backend.preset=reference_consecutive`.
# Combine with --set backend.<field>=<value>, --matcher, --pruner. Generated from the code by
#   python scripts/write_preset_configs.py
# (tests/nonrigid/test_presets.py fails when this file is stale): edit ndp/config.py, not this file.
#
# Resolved NDPConfig values (* = set by the preset; the rest are the NDPConfig defaults; `seed` follows
# the pipeline's --seed unless backend.seed is set):
#   levels: 9  *
#   k0: -8
#   depth: 3
#   width: 128
#   output_scale: 0.001
#   motion: se3
#   rotation_eps: 0.0001
#   warp_chunk: 16384
#   lr: 0.01
#   max_iters: 500
#   stop_loss: 0.0001
#   rel_tol: 0.001
#   patience: 15
#   patience_reset: true  *
#   initial_prev_loss: 1000000.0
#   samples: 2000
#   seed: 0
#   loss: chamfer  *
#   w_cd: 0.0
#   trunc_cd: null
#   sqrt_eps: 1.0e-12
#   landmark_loss: l2
#   landmark_scale: 0.05
#   landmark_scale_adaptive: 0.0
#   landmark_scale_decay: 1.0
#   landmark_noise_factor: 0.0
#   landmark_noise_quantile: 0.3
#   landmark_normalize: false
#   min_trusted_landmarks: 0
#   trust_factor: 2.0
#   rigid_rescue: false
#   rigid_rescue_thresh: 0.1
#   rigid_rescue_min_fraction: 0.5
#   rigid_rescue_trust_fraction: 0.0
#   select_against_chamfer: false
#   select_chamfer_ratio: 0.5
#   select_distortion_ratio: 1.0
#   select_agreement_ratio: null
#   select_refit: false
#   select_refit_ratio: 0.5
#   select_holdout: false
#   select_void_distortion_ratio: null
#   use_confidence: false
#   min_landmarks: 3
backend:
  name: ndp
  preset: reference_consecutive
