# NDP, chamfer only (rabbityl/DeformationPyramid config/NDP.yaml): the `reference` preset of
# ndp.config.PRESETS, every field spelled out. Load with NDPConfig.from_options(yaml.safe_load(...)).
# Units: metres; trunc_cd and sqrt_eps are squared metres.

# model
levels: 9                 # pyramid levels m
k0: -8                    # level i encodes with the single frequency 2^(i + 1 + k0): 1/128 ... 2
depth: 3                  # Linear(6->width)+ReLU, then depth-1 x [Linear(width->width)+ReLU]
width: 128
output_scale: 0.001       # factor on the rotation / translation heads (start near identity)
motion: se3               # se3 | sim3 | flow
rotation_eps: 0.0001      # Rodrigues Taylor series below this angle (rad)
warp_chunk: 65536         # points per chunk when warping a whole cloud

# optimiser (per level, coarse to fine)
lr: 0.01                  # fresh Adam per level
max_iters: 500
stop_loss: 0.0001         # stop when the loss is below this
rel_tol: 0.001            # |L_prev - L| < rel_tol * L_prev counts as a stall ...
patience: 15              # ... and the level stops at this many stalls (cumulative, never reset)
patience_reset: false     # true: count consecutive stalls only (not the reference)
initial_prev_loss: 1000000.0
samples: 2000             # random points per cloud, drawn once
seed: 0

# losses
loss: chamfer             # chamfer | landmark | mixed | auto
w_cd: 0.0                 # chamfer weight in mixed mode
trunc_cd: null            # NDP's chamfer is not truncated
sqrt_eps: 1.0e-12         # sqrt(d^2 + eps): finite gradient at d = 0
landmark_loss: l2         # l2 | geman_mcclure | truncated
landmark_scale: 0.05
landmark_scale_adaptive: 0.0
landmark_scale_decay: 1.0   # 1: no annealing of the robust scale over the levels
landmark_noise_factor: 0.0  # 0: the robust scale never follows the residuals' own noise level
landmark_noise_quantile: 0.3
landmark_normalize: false
min_trusted_landmarks: 0    # 0: never refit chamfer-only after a robust fit
trust_factor: 2.0
use_confidence: false
min_landmarks: 3
