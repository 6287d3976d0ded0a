# Paper scale (docs/design.md §7.4): a ~1 km² campus photographed from ~180 m in circles, its COLMAP
# reconstruction, 24 blocks (6 x 4) trained in parallel, one GPU each, on a Ray cluster.
#
#   python -m orchestrator plan configs/campus.yaml     # predicted memory, time, GPUs, makespans
#                                                       # (works without the dataset)
#   ray job submit -- python -m orchestrator run /app/configs/campus.yaml   # on the cluster
#                                                       # (deploy/: KubeRay RayJob, cluster launcher)
#
# Paths are for the image (deploy/Dockerfile puts this repository at /app): the dataset is mounted
# at /app/data/campus (images/ + sparse/), the store is a ReadWriteMany volume at /store on every
# node (store.shared: true tells the driver it is the same file system everywhere). For object
# storage use url: s3://BUCKET/cityweb (credentials from the pod's service account) instead.
name: campus
source:
  kind: colmap
  path: ../data/campus
ingest:
  eval_every: 8
partition:
  grid: [6, 4]
  min_cameras: 20
  min_block_pixels: 64.0
train:
  # representation (docs/design.md §7.4: S = 512, T = 2048; hash grids of 16 levels from 16, 2^22 entries,
  # 2 features; 3-layer 64-wide MLPs). The recipe ties the finest hash level to S (grid) and T
  # (planes), so the paper's separate maximum hash resolution of 8192 is not expressible here.
  grid_resolution: 512
  triplane_resolution: 2048
  grid_levels: 16
  grid_base_resolution: 16
  grid_log2_hashmap_size: 22
  plane_levels: 16
  plane_base_resolution: 16
  plane_log2_hashmap_size: 22
  hash_features: 2
  mlp_width: 64
  mlp_layers: 3
  # MERF trains on the bake lattice; here that costs 8x (grid) / 4x (planes) encoder work and
  # memory: `plan` predicts ~5x the activations, beyond one 80 GB GPU at 16k rays per batch.
  simulate_lattice: false
  samples: 512
  occupancy_resolution: 256
  # optimization (City-on-Web: 40k iterations of 16k rays; Adam 1e-2 -> 1e-3)
  steps: 40000
  rays_per_batch: 16384
  lr: 1.0e-2
  lr_final: 1.0e-3
  lr_warmup: 500
  sparsity_points: 4096
  eval_every: 5000
  eval_max_views: 8
  lpips: true
  ckpt_every: 2000
lod:
  # coarse levels distilled from their frozen children (a quarter of the level-0 steps)
  steps: 10000
  rays_per_batch: 8192
  target_pool: 262144
  points_per_batch: 16384
  random_points: 8192
  eval_max_views: 8
  ckpt_every: 1000
refine:
  # joint refinement with one shared deferred MLP. (City-on-Web's global MLP of 4-6 layers of 128 is not
  # a recipe field yet: the shared MLP has the per-block MLP's architecture.) All 33 submodels' training
  # state (283 GB) fits no GPU: 5 workers (Ray Train, a gang of 5 x resources.refine) hold at most 7
  # blocks each, the fewest whose share fits an 80 GB GPU (`plan` says so when another count is set).
  workers: 5
  mlp_steps: 2000
  mlp_pool: 262144
  mlp_batch: 16384
  steps: 5000
  rays_per_batch: 8192
  eval_max_views: 8
  eval_scale: 0.5
  ckpt_every: 500
bake:
  eval_max_views: 4
store:
  url: /store/cityweb
  shared: true
  keep_runs: 5
ray:
  address: auto
  dashboard: true
resources:
  ingest:
    num_cpus: 8
    memory_gb: 16
  partition:
    num_cpus: 8
    memory_gb: 16
  train_block:
    num_cpus: 8
    num_gpus: 1
    memory_gb: 96
    max_retries: 3
  lod_distill:
    num_cpus: 8
    num_gpus: 1
    memory_gb: 96
    max_retries: 3
  refine:
    num_cpus: 8
    num_gpus: 1
    memory_gb: 96
    max_retries: 3
  bake:
    num_cpus: 8
    num_gpus: 1
    memory_gb: 32
  package:
    num_cpus: 4
    memory_gb: 16
