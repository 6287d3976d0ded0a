# The demo city photographed the way an auto-exposure camera takes a district over an afternoon:
# every photo's exposure within +-0.5 stops and its white balance within +-10 % per channel
# (workers/synth.py's appearance; each photo's draw in synth.json). Training learns one gain and
# offset per channel per photo (train.appearance: gain), shared across the blocks in refinement and
# dropped from the baked scene (docs/design.md §6.9). Otherwise configs/toycity.yaml.
name: toycity-exposure
source:
  kind: synth
  synth:
    seed: 0
    appearance:
      exposure_stops: 0.5
      white_balance: 0.1
      seed: 0
partition:
  grid: [2, 2]
train:
  steps: 900
  rays_per_batch: 1024
  eval_every: 300
  ckpt_every: 300
  appearance: gain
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
