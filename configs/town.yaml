# A second procedural scene, of another make than the toycity the pipeline was tuned on: a 7x7
# grid town of box buildings (workers/synth.py, style: town), 72 aerial views at 200x150 on two
# circles (105 m at 70 m altitude, 150 m at 120 m; every 8th held out) plus 8 eval-only views off
# the capture path (60 m at 45 m altitude, synth.json eval_offpath), SfM-like sparse points and a
# COLMAP model in georeferenced (UTM-like) coordinates. Budgets are those of configs/toycity.yaml.
name: town
source:
  kind: synth
  synth:
    seed: 0
    style: town
    width: 200
    height: 150
    capture:
      circles: 2
      images_per_circle: 36
      altitude_m: [70.0, 120.0]
      radius_m: [105.0, 150.0]
    town:
      offpath_views: 8
      offpath_radius_m: 60.0
      offpath_altitude_m: 45.0
      offset_m: [500000.0, 4000000.0, 0.0]
partition:
  grid: [2, 2]
train:
  steps: 900
  rays_per_batch: 1024
  eval_every: 300
  ckpt_every: 300
lod:
  steps: 400
refine:
  mlp_steps: 1000
  steps: 600
store:
  url: .store
resources:
  train_block:
    num_cpus: 1
