# LNDP, landmark loss only (rabbityl/DeformationPyramid config/LNDP.yaml): the `lndp` preset of
# ndp.config.PRESETS, every field spelled out. Load with NDPConfig.from_options(yaml.safe_load(...)).
# Units: metres; trunc_cd and sqrt_eps are squared metres. LNDP's outlier rejection
# (reject_outliers, inlier_thr 0.3) belongs to the front end, not to this back-end.

# model
levels: 10                # pyramid levels m (LNDP adds f_9 = 4)
k0: -8
depth: 3
width: 128
output_scale: 0.001
motion: se3
rotation_eps: 0.0001
warp_chunk: 65536

# optimiser (per level, coarse to fine)
lr: 0.01
max_iters: 500
stop_loss: 1.0e-6         # departure: LNDP's 1e-4 on this mean SQUARED distance stops at 1 cm RMS
rel_tol: 0.001
patience: 15
patience_reset: false
initial_prev_loss: 1000000.0
samples: 2000             # used by the chamfer term (mixed mode or the fallback)
seed: 0

# losses
loss: landmark            # (1/K) sum |T(p_k) - q_k|^2
w_cd: 0.0                 # LNDP: no chamfer term
trunc_cd: 0.25            # used only when w_cd > 0 (compared with the squared distance: 0.5 m)
sqrt_eps: 1.0e-12
landmark_loss: l2
landmark_scale: 0.05
landmark_scale_adaptive: 0.0
landmark_scale_decay: 1.0   # 1: no annealing of the robust scale over the levels
landmark_noise_factor: 0.0  # 0: the robust scale never follows the residuals' own noise level
landmark_noise_quantile: 0.3
landmark_normalize: false
min_trusted_landmarks: 0    # 0: never refit chamfer-only after a robust fit
trust_factor: 2.0
use_confidence: false
min_landmarks: 3          # fewer landmarks: chamfer fallback with a warning
