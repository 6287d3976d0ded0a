# The smallest real run: every stage, tiny sizes (tests and the loopback cluster job).
name: tiny
source:
  kind: synth
  synth:
    seed: 3
    width: 48
    height: 36
    supersample: 1
    n_buildings: 6
    n_trees: 6
    capture:
      circles: 1
      images_per_circle: 12
partition:
  grid: [2, 1]
  min_block_pixels: 2.0
  min_cameras: 2
train:
  steps: 12
  rays_per_batch: 256
  eval_every: 6
  ckpt_every: 6
  eval_max_views: 1
  lpips: false
  grid_resolution: 32
  triplane_resolution: 64
  occupancy_resolution: 32
  samples: 64
store:
  url: .store
ray:
  num_cpus: 2
  dashboard: false
lod:
  steps: 8
  rays_per_batch: 256
  points_per_batch: 512
  random_points: 256
  target_pool: 4096
  ckpt_every: 4
refine:
  mlp_steps: 8
  mlp_pool: 2048
  mlp_batch: 256
  steps: 8
  rays_per_batch: 256
  ckpt_every: 4
bake:
  occupancy_max_rays: 4096
  min_psnr: 0  # a few-step model is fog the bake cannot hold; the guards have tests of their own
package:
  min_psnr: 0
  eval_max_views: 1
viewer_check:
  views: 1
  scale: 1.0
  screenshot_size: [160, 120]
# Chromium adds ~20 s per run: tests/test_ray.py's embedded run turns the check on
browser_check: "off"
