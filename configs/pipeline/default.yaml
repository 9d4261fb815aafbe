# The pipeline defaults (mirrors nonrigid.pipeline.DEFAULT_CONFIG; a test keeps them equal).
# Use with --config configs/pipeline/default.yaml and override with --set key=value.
matcher:
  name: diffpcr   # the shipped weights; `none` = chamfer-only NDP
pruner:
  name: consistency   # drops matches inconsistent with a smooth deformation; `none` keeps all
backend:
  name: ndp
refine:
  name: auto   # arap (onto the target surface) for a mesh source, none for a cloud; `none` keeps the back-end's fit
seed: 0
device: cpu
io:
  max_points: 30000
  gt: auto
normalize:
  units: auto   # auto | m | cm | mm (run --units); a 4DMatch .npz pair is metres
rigid_init:
  method: default   # auto for two geometry files, none for a 4DMatch .npz pair; auto | none | fpfh
eval: {}
export: {}
