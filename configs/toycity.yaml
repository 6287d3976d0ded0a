# The demo: the procedural city (48 aerial views at 160x120, every 8th held out), a 2x2 block
# grid trained in parallel on the embedded single-node Ray, one coarser level distilled from it,
# joint refinement, bake, package; artifacts in configs/.store, the scene in configs/scenes/.
# Budgets are sized for 2 CPU cores; configs/campus.yaml is the paper-scale recipe.
name: toycity
source:
  kind: synth
  synth:
    seed: 0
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
