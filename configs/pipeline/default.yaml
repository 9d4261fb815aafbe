# The pipeline defaults (mirrors nonrigid.pipeline.DEFAULT_CONFIG; a test keeps them equal).
# Use with --config configs/pipeline/default.yaml and override with --set key=value.
matcher:
  name: diffpcr   # the shipped weights; `none` = chamfer-only NDP
pruner:
  name: consistency   # drops matches inconsistent with a smooth deformation; `none` keeps all
backend:
  name: ndp
seed: 0
device: cpu
io:
  max_points: 30000
  gt: auto
eval: {}
export: {}
