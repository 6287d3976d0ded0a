"""What a run will cost before it runs: memory, time and GPUs per stage, and the makespan on N GPUs.

docs/design.md §10.5: ``plan`` on configs/campus.yaml predicts per stage the memory, time and GPU count,
and a scheduling simulation gives the makespan on N GPUs for its 24 blocks. Nothing here runs a
stage; the prediction is a function of

* the config: the stage recipes (train: architecture, rays per batch, steps, evaluation and
  checkpoint cadence; lod, refine, bake: their own steps and batches) and the resources section;
* the graph: ``orchestrator.plan`` itself (:func:`graph_nodes` expands the real plan), so the
  simulation schedules exactly the nodes ``run`` would execute;
* the blocks: from the partition artifact when it exists (its blocks, levels, rays per block),
  otherwise from ``partition.grid`` and the capture assumptions below (``plan configs/campus.yaml``
  works on a laptop without the dataset: nothing is computed or stored);
* the constants below, each with where it comes from. The measured ones were measured with this
  repository's code on its (shared, 2-core) test machine, in process CPU time; the GPU throughput is
  derived from a published measurement of a comparable method and one stated factor. Calibrate it on
  the first GPU run (a train_block ``log.jsonl``'s ``samples_per_s`` times
  :func:`gathers_per_sample`), or override it with ``CITYWEB_GPU_GATHERS_PER_S``.

The unit of work is a **corner gather**: one hash-table corner lookup with its interpolation weight,
forward and backward, with the decoder MLPs and compositing around it (on GPUs the gathers and their
scatter-add gradients dominate). A field sample costs :func:`gathers_per_sample` of them; a training
ray costs its kept samples forward+backward plus its candidate samples (the no-grad pass that finds
where the ray stops) at a third; a rendered ray costs all its samples at a third.

Per train_block task (the others follow the same pattern, see their functions):

* **device memory** = training state (parameters, gradients, Adam's two moments: 16 bytes per float32
  parameter) + the block's training rays, resident on the device (44 bytes each) + activations saved
  for backward (:func:`activation_bytes_per_sample`, checked against autograd in the tests, times rays
  per batch times kept samples) + the transient int64 index tensors of the batched (CUDA) hash
  encoding + the occupancy grid + the CUDA context;
* **host memory** = the rays while loading (they stay referenced), one copy of the state for
  checkpoints, the runtime;
* **time** = steps x rays x ray cost + evaluations + checkpoints (state bytes / store bandwidth) +
  setup (loading the rays).

The schedule (:func:`makespan`) is list scheduling of that graph onto N identical GPUs: whenever
GPUs are free, the ready task with the longest remaining path to the end (HLFET priority) starts;
CPU-only stages need no GPU. On a CPU-only config (toycity) the "GPUs" are worker slots of
``resources.train_block.num_cpus`` CPUs.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from orchestrator import plan as planmod
from workers.common import workers_of

GB = 1e9
GIB = 2.0**30

# ------------------------------------------------------------------------------------ constants

#: Corner gathers per second of one GPU in the training loop (hash-table corner lookups, each with
#: its interpolation weight, forward + backward, including the MLPs and compositing around them).
#: Derivation: NerfBaselines' nerfacto record for mipnerf360/counter (huggingface.co/jkulhanek/
#: nerfbaselines, nerfacto/mipnerf360/counter.json: 70,000 iterations in 1209 s, 3982 MB GPU) is
#: 70000 x 4096 rays x 48 field samples / 1209 s = 11.4e6 samples/s with one 16-level 3-D hash grid
#: (16 x 8 = 128 corner gathers per sample): 1.46e9 gathers/s with tiny-cuda-nn's fused kernels.
#: Our CUDA path is plain batched torch (citymath.hashgrid.hash_encode_batched: separate index,
#: gather, weight and scatter-add kernels), assumed 3x slower: 4.9e8. To be replaced by a
#: measurement on the first GPU run.
GPU_GATHERS_PER_S = 4.9e8

#: Corner gathers per second of one CPU thread (the C++/OpenMP kernel, citymath/csrc/hashgrid.cpp),
#: measured: the toycity scene's block L0_0_0 (363k rays), default train Recipe (160 gathers per
#: sample), ``Trainer.train_step`` x 40 with 2048 rays, one thread, timed in process CPU time
#: (the test machine is shared: wall time would measure the neighbours): 6025 rays per CPU second
#: with 29.7 kept and 431 candidate samples per ray. Setup (``workers.blockdata.gather``) took 3.4 CPU s.
MEASURED_CPU_RAYS_PER_CPU_S = 6025.0
_TOY_GATHERS_PER_SAMPLE = 160  # default Recipe: 8 levels x 8 corners + 3 planes x 8 levels x 4 corners
_TOY_SAMPLES_PER_RAY = 29.7
_TOY_CANDIDATES_PER_RAY = 431.0
CPU_GATHERS_PER_S_PER_THREAD = (MEASURED_CPU_RAYS_PER_CPU_S * (_TOY_SAMPLES_PER_RAY + _TOY_CANDIDATES_PER_RAY / 3)
                                * _TOY_GATHERS_PER_SAMPLE)

#: Kept samples per ray as a fraction of ``samples`` (steps per contracted cube edge), and
#: candidate samples per ray (the no-grad pass) likewise: measured on the toycity block above
#: (samples = 512): 29.7 / 512 and 431 / 512. An aerial city of the same kind; nerfacto's fixed
#: 48 field samples per ray is the same order.
KEPT_SAMPLES_FRACTION = _TOY_SAMPLES_PER_RAY / 512
CANDIDATE_SAMPLES_FRACTION = _TOY_CANDIDATES_PER_RAY / 512

#: Training rays per camera pixel, summed over level-0 blocks: a pixel's ray trains every block
#: whose prism (cell + margin, z range) it crosses. Measured on toycity's 2x2 partition: 1.93.
#: With more blocks over the same footprint an oblique ray crosses more of them: the excess over 1
#: grows like the inverse cell size, sqrt(n_blocks / 4).
RAY_MULTIPLICITY_2X2 = 1.93

PIXEL_BYTES = 7              # workers.rays.PixelRays: int32 pixel index, uint8 RGB (rays built per batch),
                             # at most a stage's pixel_cache_mb (a uniform subset beyond it)
PIXEL_BUILD_BYTES = 25       # transient per pixel while a stage gathers them (indices and masks of a
                             # camera's runs): train_block standalone +121 MB for +4.9M pixels
CUDA_CONTEXT_GB = 1.5        # CUDA context + torch allocator slack (typical for torch 2.x)
HOST_RUNTIME_GB = 0.6        # a task process: python, numpy, torch, the ray worker (measured: the
                             # light stages peak at 0.44-0.85 GB on toycity, docs/benchmarks.md)
ALLOCATOR_FACTOR = 1.2       # caching allocator fragmentation over the live-tensor sum
STORE_BYTES_PER_S = 0.5e9    # checkpoint hashing (one core) + write to a shared file system / S3
CKPT_SHARD_BYTES = 2**30     # workers.submodel.CKPT_SHARD_BYTES: lod_distill's and refine's checkpoints
                             # gather their state on the host one shard at a time
SETUP_RAYS_PER_S = 4.0e6     # a stage's training pixels gathered from the decoded photos into its cache
                             # (workers.rays.PixelRays): refine's 1.2M on toycity in 0.3 s
TRAIN_STEP_FACTOR = 1.5      # a train_block step on CPU against its field samples' cost alone (the
                             # occupancy grid's updates, the sparsity and depth losses, Adam over every
                             # table entry): 1.34 on bench_scale's 100 steps, 1.6-1.8 on the demo's 900
                             # (AMD EPYC, two blocks at once on two cores)
EVAL_METRIC_S_PER_PIXEL = 1.9e-5  # train_block's held-out scores per view pixel (LPIPS and SSIM besides
                             # the render): 11.7 s for 2 views at 640x480 beyond their rendering
TRAIN_SETUP_S = 2.0          # train_block's set-up besides its pixels (sparse depth targets, eval
                             # views, the geometry prior, the model): 0.9-2.8 s on toycity's blocks
LOD_SETUP_S = 5.0            # lod_distill's (the children loaded and frozen, the prior, the target
                             # pool's set-up): 5.5-7.0 s on toycity's coarse block
LOD_VIEW_AREA = 0.25         # pixels of a held-out view at the scale a coarse level is seen from (the
                             # viewer's handover distance), per pixel at full scale
REFINE_LATTICE_FACTOR = 2.1  # refine's joint step on the bake lattice (refine.simulate_lattice) against
                             # the same step on the continuous fields: 209 s against the 98 s the
                             # per-sample cost gives, toycity, 600 steps
EVAL_VIEW_BYTES_PER_PIXEL = 280.0  # lod_distill's and refine's held-out views in memory, per pixel
                             # (float64 rays, the photo, near bounds, cached renders): +0.6 GB for
                             # lod_distill's 6 views at 640x480 over 160x120, +0.2 GB for refine's 2
MLP_RAY_S = 3.2e-6           # refine's phase 1, per ray of a step: the shared MLP alone on cached blends
                             # (toycity: 1000 steps of 4096 in 13 s)
GROUP_START_S = 18.0         # a refine group's start: Ray Train's controller, worker actors, gloo/NCCL
                             # process group, the workers' imports (tests/configs/tiny.yaml with 2 CPU
                             # workers: the refine task took 17.5-22 s, its 8 steps and evaluations < 3 s)
DECODE_PIXELS_PER_S = 30e6   # decode, validate and hash per core (ingest at 640x480: 16.6 MP in 0.7 s)
INGEST_S_PER_IMAGE = 0.005   # ingest's fixed cost per image (toycity's 54 at 160x120: 0.2-0.3 s)
IMAGE_BYTES_PER_PIXEL = 1.5  # compressed photo bytes per pixel (8-bit RGB at ~2:1)
PARTITION_FIXED_S = 0.15     # partition: the scene and its sparse points loaded, the partition written
PARTITION_BOX_S = 0.45e-3    # partition: one block prism's pixel runs in one camera, fixed part, and
PARTITION_ROW_S = 1.0e-6     # per image row (outline, band tests); one core, measured on toycity's
                             # prisms at 160x120 .. 5120x3840: 0.58, 0.83, 2.48, 4.28 ms per prism
EVAL_PIXELS_FRACTION = 0.25  # share of an eval view's pixels that belong to the block

SYNTH_S_PER_RAY = 1.8e-6     # the procedural city's ray caster: toycity at 160x120 / 640x480 (2x2
SYNTH_FIXED_S = 1.5          # supersampling) took 7.8 / 91.6 s
SYNTH_BYTES_PER_RAY = 560.0  # its working memory per ray of one image (the ray caster's buffers):
                             # 0.45 / 1.10 GB peak at 160x120 / 640x480 with 2x2 supersampling
# sfm (workers/sfm.py), in process CPU seconds on the synth city's photos (AMD EPYC, 2 cores shared):
# 24 at 160x120 (380 SIFT features each, 276 pairs) and 48 at 640x480 (4000 features, 1128 pairs),
# small-image thresholds; real photos of megapixels (8192 features, COLMAP's thresholds) are not
# measured yet: a rough model
SFM_CONVERT_S_PER_PIXEL = 3.7e-7  # a photo decoded and written as PNG (also its undistortion): 0.17 s, 5.5 s
SFM_EXTRACT_S_PER_PIXEL = 1.7e-6  # SIFT per pixel and core: 1.2 s, 24 s
SFM_FEATURES_PER_PIXEL = 0.015    # SIFT features per pixel (capped by the thresholds' max_num_features)
SFM_MATCH_S_PER_PAIR = 2.0e-3     # matching and verification of one pair, per core: fixed, and per
SFM_MATCH_S_PER_KFEATURE2 = 4.8e-3  # (1000 features)^2 (brute force): 0.74 s, 88 s
SFM_MAP_S_PER_KFEATURE = 0.1      # incremental mapping per photo and 1000 features (0.04 and 0.1 measured;
                                  # times sqrt(n / 100) beyond 100 photos, as bundle adjustment grows with
                                  # the model: a guess)
SFM_BYTES_PER_FEATURE = 400.0     # the feature database and the mapper's correspondence graph, per feature
MACROBLOCK_FRACTION_AT_64 = 0.23  # occupied 8^3 macroblocks at S = 64: measured on the toycity
                                  # bake (runs/viewer-demo-hires, bake_log.json: 116 / 512);
                                  # surfaces: the fraction falls like 64 / S at higher S
# pixels of a block's training views per ray that trains it (the bake renders them all for its
# occupancy): 806,400 / 390k on toycity's blocks, 1.89M / 0.98M on the town's
VIEW_PIXELS_PER_BLOCK_RAY = 2.0
COARSE_SURFACE_FACTOR = 2.0       # per level of detail: a coarse block's occupancy renders meet about twice
                                  # the alive samples of a level finer, at the same lattice (toycity L1_0_0:
                                  # 1.80M alive voxels, 30.9M samples; its children 0.71-1.03M, 7.9-12.1M)
BAKE_WORKING_GB = 1.4             # bake's working set besides the field and the atlases, not itemized yet
                                  # (float64 field values on the lattice, the occupancy renders): bakes
                                  # peak at 1.5-2.2 GB at 160x120 (the coarse one at 1.7; 3.0 before the
                                  # occupancy pass kept its alive voxels as bits)
BAKE_EVAL_BYTES_PER_PIXEL = 780.0 # and per pixel of its held-out views (the baked and the trained renders,
                                  # float64 rays): +0.35-0.5 GB from 160x120 to 640x480 (2 views)
OCCUPANCY_RAY_FACTOR = 0.37       # bake's occupancy ray against a rendered ray (``ray_fwd``): density
                                  # only, at the model's occupied samples (AMD EPYC, two bakes at a time,
                                  # 806k rays on level 0: 14-25 s on the demo's trained fields, 25-37 s on
                                  # bench_scale's 100-step ones; level 1: 37-46 s; the model's 59 s and
                                  # 118 s without this factor; 992k rays at 640x480: 26-57 s, 63 s)
BAKE_EVAL_S_PER_PIXEL = 6.2e-4    # bake's held-out pair on CPU (the baked block through the reference
                                  # renderer and the trained field), per view pixel the block covers:
                                  # 0.42-0.82 ms on bench_scale's blocks at 160x120 and 640x480
BAKE_EVAL_COVER = 0.4             # the share of a held-out view's pixels a level-0 block covers (bench_scale
                                  # at 640x480: 117k-298k of 614k), 4^L times that on level L, at most all
FLOOR_S_PER_SAMPLE = 4e-6         # the floor's straight-down render of the baked block, per sample
                                  # (2.1-7.3 us on the demo and town blocks, AMD EPYC, 2 cores shared)
PACKAGE_FIXED_S = 6.0             # package: manifest, schema check, copying the baked folders
PACKAGE_S_PER_VIEW_PIXEL = 6.7e-4 # package's quality report, per pixel of a scored view: the reference
                                  # renderer of the baked assets and the trained composite, at full
                                  # and quarter scale (toycity, 2 views: 33 s at 160x120, 444 at 640x480)
REFERENCE_RENDER_S_PER_PIXEL = 3.3e-4  # one reference render (half the package's pair)
VIEWER_CHECK_FIXED_S = 50.0       # viewer_check: Chromium start, block fetch/decode/upload, 3
                                  # screenshots (toycity 51-65 s alone on 2 cores, 155 s beside a run)
GPU_MEMORY_GB = 80.0              # A100 / H100 80 GB (the deploy/ worker groups)


@dataclass(frozen=True)
class Capture:
    """The capture, when the dataset is not there to be measured (docs/design.md §1: 'a few thousand
    aerial photos' of a ~1 km² campus, from ~180 m, in circles)."""

    n_images: int = 3000
    width: int = 1600
    height: int = 1200
    eval_every: int = 8  # ingest's default hold-out: every 8th image

    @property
    def train_pixels(self) -> float:
        n_train = self.n_images - math.ceil(self.n_images / self.eval_every)
        return float(n_train) * self.width * self.height


def capture_for(cfg, base: Path | None = None) -> Capture:
    """The capture a config implies: the procedural city's own (synth recipe); a dataset's photos
    where its folder is here (``base``: the config's folder; their count and the first one's size,
    from its header); else the :class:`Capture` defaults (a campus). With the ingest hold-out."""
    ev = cfg.ingest.eval_every or 10**9
    if cfg.source.kind == "synth":
        sr = cfg.source.synth
        n = sr.capture.circles * sr.capture.images_per_circle + sr.capture.street_views + sr.revisit * sr.revisit_views
        return Capture(n_images=max(n, 1), width=sr.width, height=sr.height, eval_every=ev)
    measured = _photos_here(Path(base) / cfg.source.path) if base is not None and cfg.source.path else None
    if measured is not None:
        n, w, h = measured
        return Capture(n_images=n, width=w, height=h, eval_every=ev)
    return dataclasses.replace(Capture(), eval_every=ev)


def _photos_here(source: Path) -> tuple[int, int, int] | None:
    """(count, width, height of the first) of the photos in ``source`` (or its ``images/``), None
    where there is no folder or no photo OpenImageIO can open."""
    import OpenImageIO as oiio

    from workers.sfm import photo_extensions

    folder = source / "images" if (source / "images").is_dir() else source
    if not folder.is_dir():
        return None
    exts = photo_extensions()
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in exts)
    for f in files:
        inp = oiio.ImageInput.open(str(f))
        if inp is not None:
            spec = inp.spec()
            inp.close()
            return len(files), int(spec.width), int(spec.height)
    return None


# ------------------------------------------------------------------------------ architecture

def _corners(dim: int) -> int:
    return 2 ** dim


def gathers_per_sample(r) -> int:
    """Hash-table corner lookups per field sample of train recipe ``r`` (lattice simulation
    evaluates the grid at 8 and each plane at 4 lattice points)."""
    g = r.grid_levels * _corners(3) * (8 if r.simulate_lattice else 1)
    p = 0
    if r.triplane_resolution > 0:
        p = 3 * r.plane_levels * _corners(2) * (4 if r.simulate_lattice else 1)
    return g + p


def n_parameters(r) -> int:
    """Trainable parameters of one submodel (citymath.field.MERFField + DeferredMLP)."""
    F = r.hash_features

    def mlp(n_in: int) -> int:
        dims = [n_in] + [r.mlp_width] * r.mlp_layers + [8]
        return sum(a * b + b for a, b in zip(dims[:-1], dims[1:]))

    n = r.grid_levels * 2**r.grid_log2_hashmap_size * F + mlp(r.grid_levels * F)
    if r.triplane_resolution > 0:
        n += 3 * (r.plane_levels * 2**r.plane_log2_hashmap_size * F + mlp(r.plane_levels * F))
    if not r.lambertian:  # deferred MLP: 3 + 4 + 27 inputs, two hidden layers of 16, rgb out
        dims = [34, 16, 16, 3]
        n += sum(a * b + b for a, b in zip(dims[:-1], dims[1:]))
    return n


def activation_bytes_per_sample(r) -> float:
    """Bytes autograd keeps per field sample in the batched (CUDA) path.

    Per hash level and corner: the int64 index and the float32 weight (12 bytes); per decoder MLP:
    its float32 input and each hidden activation; 192 bytes of quantization and activation
    outputs; 256 bytes of compositing and losses per sample. Checked against
    ``torch.autograd.graph.saved_tensors_hooks`` on the real field in tests/test_deploy.py.
    """
    F = r.hash_features

    def enc(levels: int, dim: int) -> float:
        return levels * _corners(dim) * 12 + 4 * (levels * F + r.mlp_layers * r.mlp_width)

    grid = enc(r.grid_levels, 3) * (8 if r.simulate_lattice else 1)
    planes = 0.0
    if r.triplane_resolution > 0:
        planes = 3 * enc(r.plane_levels, 2) * (4 if r.simulate_lattice else 1)
    lattice_extra = 600.0 if r.simulate_lattice else 0.0
    return grid + planes + 192.0 + lattice_extra + 256.0


def transient_bytes_per_sample(r) -> float:
    """Peak extra bytes inside the largest hash encoding's forward in the batched path: the int64
    corner coordinates, their hashed and dense indices (three (levels, corners, dim) int64 tensors)."""
    lat = 8 if r.simulate_lattice else 1
    return r.grid_levels * _corners(3) * 3 * 8 * 3 * lat


# ---------------------------------------------------------------------------------- the blocks

@dataclass
class BlockLoad:
    id: str
    level: int
    n_rays: float
    children: tuple[str, ...] = ()
    n_cameras: int | None = None  # its training cameras (None: unknown before the partition)


def ray_multiplicity(n_blocks: int) -> float:
    if n_blocks <= 1:
        return 1.0
    return 1.0 + (RAY_MULTIPLICITY_2X2 - 1.0) * math.sqrt(n_blocks / 4.0)


def blocks_from_grid(cfg, capture: Capture) -> tuple[list[BlockLoad], list[str]]:
    """Blocks of a partition that does not exist yet: ``partition.grid`` (or one block) and, for
    the levels of detail, a full quadtree (``lod: auto`` decides from viewing distances, unknown
    without the data: the full tree is the upper bound)."""
    p = cfg.partition
    nx, ny = p.grid if p.grid is not None else (1, 1)
    notes = []
    if p.grid is None:
        notes.append("partition.grid unset: one block assumed" + (
            " (block_size_m needs the footprint)" if p.block_size_m else ""))
    n0 = nx * ny
    rays = capture.train_pixels * ray_multiplicity(n0) / n0
    blocks = [BlockLoad(f"L0_{i}_{j}", 0, rays) for i in range(nx) for j in range(ny)]
    if p.lod != "none":
        level, gx, gy = 0, nx, ny
        while (gx > 1 or gy > 1) and level + 1 < p.max_levels:
            level += 1
            hx, hy = math.ceil(gx / 2), math.ceil(gy / 2)
            for i in range(hx):
                for j in range(hy):
                    kids = tuple(f"L{level - 1}_{a}_{b}" for a in (2 * i, 2 * i + 1) for b in (2 * j, 2 * j + 1)
                                 if a < gx and b < gy)
                    blocks.append(BlockLoad(f"L{level}_{i}_{j}", level,
                                            capture.train_pixels * ray_multiplicity(hx * hy) / (hx * hy), kids))
            gx, gy = hx, hy
        if p.lod == "auto" and level > 0:
            notes.append(f"lod: auto decides the levels from viewing distances: all {level + 1} levels "
                         "up to a single block are assumed (upper bound)")
    notes.append(f"capture assumed: {capture.n_images} images of {capture.width}x{capture.height}, "
                 f"every {capture.eval_every}th held out; {ray_multiplicity(n0):.2f} training rays "
                 "per pixel over the level-0 blocks")
    return blocks, notes


def blocks_from_partition(part) -> list[BlockLoad]:
    """Blocks of an existing partition (``workers.partition.Partition``)."""
    return [BlockLoad(b.id, b.level, float(b.n_rays or 0), tuple(b.children or ()), len(b.cameras))
            for b in part.blocks]


def graph_nodes(cfg, blocks: list[BlockLoad], base=None):
    """The graph ``run`` would execute for these blocks: ``orchestrator.plan`` itself (build, then
    expand on a partition.json holding these blocks), so the simulation schedules the real nodes."""
    import json
    import tempfile
    from pathlib import Path

    plan = planmod.build(cfg, Path(base or "."))
    part = {"format": "cityweb.partition/1", "left_out": [], "blocks": [
        {"id": b.id, "level": b.level, "children": list(b.children), "n_rays": b.n_rays} for b in blocks]}
    with tempfile.TemporaryDirectory(prefix="cityweb-plan-") as tmp:
        (Path(tmp) / "partition.json").write_text(json.dumps(part))
        planmod.expand(cfg, plan, plan.node(planmod.node_name(planmod.PARTITION)), lambda: Path(tmp))
    return plan


# --------------------------------------------------------------------------------- predictions

@dataclass
class StageCost:
    stage: str
    tasks: int
    gpus: float          # per task
    cpus: float
    host_gb: float       # per task (the largest)
    gpu_gb: float        # per task (the largest)
    seconds: float       # per task (the longest)
    note: str = ""


@dataclass
class Task:
    name: str
    stage: str
    seconds: float
    gpus: float
    deps: tuple[str, ...] = ()
    host_gb: float = 0.0
    gpu_gb: float = 0.0
    note: str = ""
    gang: bool = False  # its GPUs are the workers of one group: all at once, never fewer


@dataclass
class Prediction:
    stages: list[StageCost]
    tasks: list[Task]
    device: str                  # "gpu" when train_block runs on GPUs, else "cpu"
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    constants: dict[str, Any] = field(default_factory=dict)

    def stage(self, name: str) -> StageCost:
        return next(s for s in self.stages if s.stage == name)


CPU_STAGES = frozenset({planmod.SYNTH, planmod.SFM, planmod.INGEST, planmod.PARTITION, planmod.PACKAGE,
                        planmod.VIEWER_CHECK})


def gpu_gathers_per_s() -> float:
    env = os.environ.get("CITYWEB_GPU_GATHERS_PER_S")
    return float(env) if env else GPU_GATHERS_PER_S


class _Unit:
    """Seconds per forward+backward field sample of recipe ``r`` on a task with resources ``res``
    (one device: a stage is one process; extra GPUs in a request are reserved, not used)."""

    def __init__(self, r, res):
        self.gpu = res.num_gpus > 0
        rate = gpu_gathers_per_s() if self.gpu else CPU_GATHERS_PER_S_PER_THREAD * max(res.num_cpus, 1.0)
        self.s = gathers_per_sample(r) / rate
        self.kept = KEPT_SAMPLES_FRACTION * r.samples
        self.cand = CANDIDATE_SAMPLES_FRACTION * r.samples

    def ray_fb(self) -> float:
        """A training ray: kept samples forward+backward, candidates forward only."""
        return (self.kept + self.cand / 3.0) * self.s

    def ray_fwd(self) -> float:
        """A rendered (no-grad) ray."""
        return (self.kept + self.cand) / 3.0 * self.s


def _dev(bytes_: float, gpu: bool) -> float:
    return bytes_ + (CUDA_CONTEXT_GB * GB if gpu else 0.0)


def _held(pixels: float, recipe) -> float:
    """Host bytes of a stage's training pixels: 7 each, at most its ``pixel_cache_mb``."""
    return min(pixels * PIXEL_BYTES, recipe.pixel_cache_mb * 1e6)


def _gathering(pixels: float, recipe) -> float:
    """Host bytes at the peak of gathering them: the held pixels and the transient per pixel."""
    return _held(pixels, recipe) * (1.0 + PIXEL_BUILD_BYTES / PIXEL_BYTES)


def train_cost(r, res, n_rays: float, n_eval_views: int, width: int, height: int) -> dict[str, float]:
    """One train_block task: memory (bytes) and time (seconds), itemized."""
    u = _Unit(r, res)
    P = n_parameters(r)
    state = 16.0 * P
    n_samples = r.rays_per_batch * u.kept
    act = (n_samples + r.sparsity_points) * activation_bytes_per_sample(r) * ALLOCATOR_FACTOR
    transient = n_samples * transient_bytes_per_sample(r)
    occ = r.occupancy_resolution**3 * 9.0  # float32 density, float32 step, bool
    rays = _gathering(n_rays, r)  # on the host: a batch's rays are built there and moved
    work = state + act + transient + occ
    dev = _dev(work, u.gpu)
    host = rays + 12.0 * P + HOST_RUNTIME_GB * GB + (0.0 if u.gpu else work)
    train_s = r.steps * r.rays_per_batch * u.ray_fb() * (1.0 if u.gpu else TRAIN_STEP_FACTOR)
    n_evals = (r.steps // r.eval_every if r.eval_every else 0) + 1
    views = min(n_eval_views, r.eval_max_views) if r.eval_max_views else n_eval_views
    eval_s = n_evals * views * width * height * (EVAL_PIXELS_FRACTION * u.ray_fwd() + EVAL_METRIC_S_PER_PIXEL)
    n_ckpt = r.steps // r.ckpt_every if r.ckpt_every else 0
    ckpt_bytes = 12.0 * P + occ
    ckpt_s = n_ckpt * ckpt_bytes / STORE_BYTES_PER_S
    setup_s = TRAIN_SETUP_S + n_rays / SETUP_RAYS_PER_S
    return {"params": P, "state": state, "rays": rays, "activations": act, "transient": transient,
            "device_bytes": dev if u.gpu else 0.0, "host_bytes": host, "train_s": train_s, "eval_s": eval_s,
            "ckpt_s": ckpt_s, "setup_s": setup_s, "seconds": train_s + eval_s + ckpt_s + setup_s,
            "ckpt_bytes": ckpt_bytes, "n_ckpt": n_ckpt, "kept": u.kept, "cand": u.cand, "gpu": u.gpu}


def distill_cost(cfg, res, block: BlockLoad, n_children: int, n_eval_views: int = 1, width: int = 0,
                 height: int = 0) -> dict[str, float]:
    """One lod_distill task: the student (the children's architecture) trained on the coarse
    block's rays against its frozen children (workers/lod_distill.py), evaluated before, every
    ``eval_every`` steps and at the end on ``n_eval_views`` held-out views of ``width`` x
    ``height`` at full scale and at the level's viewing scale, the children once."""
    r, lr = cfg.train, cfg.lod
    u = _Unit(r, res)
    P = n_parameters(r)
    pts = lr.points_per_batch + lr.random_points
    teacher_rays = 1.5  # children a ray crosses inside the coarse block's cells
    pool_s = lr.target_pool * teacher_rays * u.ray_fwd()
    step_s = lr.rays_per_batch * u.ray_fb() + pts * u.s * (1.0 + 1.0 / 3.0)
    n_ckpt = lr.steps // lr.ckpt_every if lr.ckpt_every else 0
    ckpt_s = n_ckpt * 12.0 * P / STORE_BYTES_PER_S
    views = min(n_eval_views, lr.eval_max_views) if lr.eval_max_views else n_eval_views
    n_evals = 2 + ((lr.steps - 1) // lr.eval_every if lr.eval_every else 0)
    # the student is a coarse block (COARSE_SURFACE_FACTOR times the samples per ray of a level finer);
    # the children are evaluated once, as a cut of about teacher_rays blocks per ray
    surf = COARSE_SURFACE_FACTOR ** max(1, block.level)
    eval_s = (n_evals * surf + teacher_rays) * views * width * height * (1.0 + LOD_VIEW_AREA) * u.ray_fwd()
    setup_s = LOD_SETUP_S + block.n_rays / SETUP_RAYS_PER_S + n_children * 4.0 * P / STORE_BYTES_PER_S
    act = (lr.rays_per_batch * u.kept + pts) * activation_bytes_per_sample(r) * ALLOCATOR_FACTOR
    pool = min(lr.target_pool, block.n_rays) * 44.0  # cached targets: rgb, diffuse, features, opacity
    work = 16.0 * P + n_children * 4.0 * P + act + pool + lr.rays_per_batch * u.kept * transient_bytes_per_sample(r)
    # the coarse block's pixels stay on the host (workers.rays.PixelRays, 7 bytes each); batches move
    views_host = views * width * height * (1.0 + LOD_VIEW_AREA) * EVAL_VIEW_BYTES_PER_PIXEL
    host = _gathering(block.n_rays, lr) + (n_children + 3) * 4.0 * P + views_host + HOST_RUNTIME_GB * GB
    return {"seconds": pool_s + lr.steps * step_s + eval_s + ckpt_s + setup_s, "device_bytes": _dev(work, u.gpu)
            if u.gpu else 0.0, "host_bytes": host + (0.0 if u.gpu else work), "rays_host": _held(block.n_rays, lr),
            "eval_s": eval_s}


def refine_cost(cfg, res, blocks: list[BlockLoad], train_pixels: float, n_levels: int, n_eval_views: int = 1,
                width: int = 0, height: int = 0, workers: int | None = None) -> dict[str, float]:
    """The joint refinement (workers/refine.py) on ``workers`` workers (default ``refine.workers``),
    per worker: its share of the submodels and their Adam state on its device (the blocks split
    evenly: a grid's blocks have one recipe), the union of the level-0 training pixels on every
    worker's host (workers.rays.PixelRays: 7 bytes each; every worker draws the same batches); its
    blocks' share of the rendering, while the blend, the shared MLP and the loss run on every worker
    (a few floats per ray and block: negligible beside the fields); evaluated before, after phase 1,
    every ``eval_every`` and at the end on ``n_eval_views`` whole held-out images of ``width`` x
    ``height`` (each coarse level's cut and the fine one also at that level's viewing scale).
    A group of more than one worker pays ``GROUP_START_S`` to start (Ray Train's worker group and
    its process group)."""
    r, rr = cfg.train, cfg.refine
    n = max(1, int(rr.workers if workers is None else workers))
    lat = dataclasses.replace(r, simulate_lattice=rr.simulate_lattice)  # what phase 2 evaluates
    u = _Unit(r, res)
    P = n_parameters(r)
    m = ray_multiplicity(sum(1 for b in blocks if b.level == 0))
    own = math.ceil(len(blocks) / n)  # the most blocks one worker holds
    share = min(1.0, own / max(1, len(blocks)))
    # everything after the first evaluation renders the fields on their bake lattice
    lattice = REFINE_LATTICE_FACTOR if rr.simulate_lattice else 1.0
    phase1 = rr.mlp_pool * n_levels * m * u.ray_fwd() * lattice * share + rr.mlp_steps * rr.mlp_batch * MLP_RAY_S
    phase2 = rr.steps * rr.rays_per_batch * m * u.ray_fb() * lattice * share
    views = min(n_eval_views, rr.eval_max_views) if rr.eval_max_views else n_eval_views
    n_evals = 3 + ((rr.steps - 1) // rr.eval_every if rr.eval_every else 0)
    eval_s = (1 + (n_evals - 1) * lattice) * views * width * height * rr.eval_scale ** 2 \
        * (1.0 + 2 * (n_levels - 1) * LOD_VIEW_AREA) * u.ray_fwd() * share
    state = 16.0 * P * own
    act = rr.rays_per_batch * m * u.kept * activation_bytes_per_sample(lat) * ALLOCATOR_FACTOR * share
    n_ckpt = rr.steps // rr.ckpt_every if rr.ckpt_every else 0
    ckpt_s = n_ckpt * 12.0 * P * own / STORE_BYTES_PER_S
    setup_s = train_pixels / SETUP_RAYS_PER_S + own * 4.0 * P / STORE_BYTES_PER_S + (GROUP_START_S if n > 1 else 0.0)
    rays_host = _held(train_pixels, rr)
    # a checkpoint or a resume holds one shard (about CKPT_SHARD_BYTES, plus at most one block's
    # worth of parameters with their moments), never every block's state
    ckpt_host = min(12.0 * P * own, CKPT_SHARD_BYTES + 12.0 * P)
    views_host = views * width * height * rr.eval_scale ** 2 * (1.0 + (n_levels - 1) * LOD_VIEW_AREA) \
        * EVAL_VIEW_BYTES_PER_PIXEL
    return {"seconds": phase1 + phase2 + eval_s + ckpt_s + setup_s,
            "device_bytes": _dev(state + act, u.gpu) if u.gpu else 0.0, "eval_s": eval_s,
            "host_bytes": _gathering(train_pixels, rr) + ckpt_host + views_host + HOST_RUNTIME_GB * GB
            + (0 if u.gpu else state + act),
            "state": state, "rays_host": rays_host, "blocks_per_ray": m, "workers": n, "blocks_per_worker": own}


def refine_workers_needed(cfg, res, blocks: list[BlockLoad], train_pixels: float, n_levels: int,
                          gpu_gb: float = GPU_MEMORY_GB) -> int | None:
    """The fewest refine workers whose per-worker device memory fits one ``gpu_gb`` GPU (None: not
    even one block per worker fits; on CPU: 1)."""
    if res.num_gpus <= 0:
        return 1
    for n in range(1, len(blocks) + 1):
        if refine_cost(cfg, res, blocks, train_pixels, n_levels, workers=n)["device_bytes"] <= gpu_gb * GB:
            return n
    return None


def bake_cost(cfg, res, block: BlockLoad, width: int = 0, height: int = 0) -> dict[str, float]:
    """One bake task (workers/bake.py): the field at the occupied macroblocks' voxels and the
    alive triplane texels (forward only), after rendering every pixel of the block's training views
    (up to ``occupancy_max_rays``); the floor's render of the baked block; then baked and trained
    renders of ``eval_max_views`` held-out views of ``width`` x ``height`` at ``eval_scale``."""
    r, br = cfg.train, cfg.bake
    u = _Unit(r, res)
    S = br.sparse_grid_resolution or r.grid_resolution
    T = r.triplane_resolution if br.triplane_resolution is None else br.triplane_resolution
    surf = COARSE_SURFACE_FACTOR ** block.level  # a coarse block: more surface at the same lattice
    mb = min(1.0, MACROBLOCK_FRACTION_AT_64 * 64.0 / S * surf)
    points = S**3 * mb * ((br.data_block_size + 1) / br.data_block_size) ** 3 + 3 * T**2
    view_px = block.n_cameras * width * height if block.n_cameras else VIEW_PIXELS_PER_BLOCK_RAY * block.n_rays
    occ_s = min(br.occupancy_max_rays, view_px) * u.ray_fwd() * OCCUPANCY_RAY_FACTOR * surf
    field_s = points * u.s / 3.0
    eval_px = br.eval_max_views * width * height * br.eval_scale ** 2
    if u.gpu:  # not measured on a GPU yet: two rendered rays per pixel
        eval_s = eval_px * 2 * u.ray_fwd()
    else:
        eval_s = eval_px * min(1.0, BAKE_EVAL_COVER * 4 ** block.level) * BAKE_EVAL_S_PER_PIXEL
    floor_s = (br.floor_resolution ** 2 * (br.floor_depth + br.floor_slab) * br.step_mult * FLOOR_S_PER_SAMPLE
               if br.floor else 0.0)
    P = n_parameters(r)
    batch = br.batch * activation_bytes_per_sample(r) / 3.0
    return {"seconds": occ_s + field_s + eval_s + floor_s + 4.0 * P / STORE_BYTES_PER_S,
            "device_bytes": _dev(4.0 * P + batch, u.gpu) if u.gpu else 0.0,
            "host_bytes": (HOST_RUNTIME_GB + BAKE_WORKING_GB) * GB + eval_px * BAKE_EVAL_BYTES_PER_PIXEL
            + 4.0 * P + S**3 * mb * 8 * 1.3
            + 3 * T**2 * 8 + (T or S) ** 3 / 8,  # the last: the alive voxels' bit set
            "macroblock_fraction": mb, "points": points}


def predict(cfg, blocks: list[BlockLoad] | None = None, capture: Capture | None = None,
            n_eval_views: int | None = None, image_size: tuple[int, int] | None = None,
            plan=None, base=None, n_offpath_views: int = 0) -> Prediction:
    """The prediction for config ``cfg``; ``blocks`` from the partition when it exists, else from
    ``partition.grid`` and ``capture`` (default: :func:`capture_for`); ``plan`` the expanded plan
    (default: :func:`graph_nodes` for these blocks)."""
    capture = capture or capture_for(cfg, base)
    photo = (capture.width, capture.height)  # what sfm sees; the stages after ingest see the photos as it sizes them
    from workers.ingest import fit_size

    w, h = fit_size(capture.width, capture.height, cfg.ingest.max_image_size)
    capture = dataclasses.replace(capture, width=w, height=h)
    notes: list[str] = []
    from_grid = blocks is None
    if from_grid:
        blocks, more = blocks_from_grid(cfg, capture)
        notes += more
        n_eval_views = n_eval_views or math.ceil(capture.n_images / capture.eval_every)
        image_size = image_size or (capture.width, capture.height)
    n_eval_views = n_eval_views or 1
    image_size = image_size or (capture.width, capture.height)
    plan = plan or graph_nodes(cfg, blocks, base)
    wl = _workload(cfg, blocks, capture, from_grid, n_eval_views, image_size, min(n_offpath_views, n_eval_views),
                   photo if from_grid else (0, 0))
    tasks = [_task(wl, node) for node in plan.nodes]
    stages, warnings = _stage_costs(tasks, cfg.resources, wl.notes_by_stage)
    refine_out = [x["reason"] for x in plan.left_out if x.get("what") == planmod.REFINE]
    if refine_out:
        notes.append(f"{planmod.REFINE} left out: {refine_out[0]}")
    return Prediction(stages, tasks, wl.device, notes, warnings, _constants(cfg, wl.big))



def predict_run(cfg, part, scene, plan=None, base=None) -> Prediction:
    """The prediction for ``cfg`` from its computed prefix: ``part`` (``workers.partition.Partition``)
    gives the blocks, ``scene`` (``workers.ingest.Scene``) the held-out views and the image size."""
    cam = scene.cameras[0]
    return predict(cfg, blocks_from_partition(part), n_eval_views=len(scene.eval),
                   image_size=(cam.width, cam.height), plan=plan, base=base,
                   n_offpath_views=len(scene.eval_offpath))

@dataclass
class _Workload:
    """What the cost of every node is computed from (predict's first phase): the blocks, the pixels
    of the capture, the image size, and the train_block cost of every level-0 block."""

    cfg: Any
    blocks: list[BlockLoad]
    by_id: dict[str, BlockLoad]
    n_levels: int
    n_eval_views: int
    w: int
    h: int
    train_px: float
    all_px: float
    n_img: int
    image_bytes: float
    device: str                          # "gpu" when train_block runs on GPUs, else "cpu"
    train: dict[str, dict[str, float]]   # level-0 block id -> train_cost
    big: dict[str, float]                # the longest train_cost: the stage's note and constants
    memo: dict[tuple, dict[str, float]]  # see _memo
    notes_by_stage: dict[str, Any] = field(default_factory=dict)
    n_offpath: int = 0                   # held-out views off the capture path (of n_eval_views)
    photo: tuple[int, int] = (0, 0)      # the photos' own size, as sfm sees them (0: w x h)


def _workload(cfg, blocks: list[BlockLoad], capture: Capture, from_grid: bool, n_eval_views: int,
              image_size: tuple[int, int], n_offpath: int = 0, photo: tuple[int, int] = (0, 0)) -> _Workload:
    w, h = image_size
    res = cfg.resources
    by_id = {b.id: b for b in blocks}
    l0 = [b for b in blocks if b.level == 0]
    if not l0:
        raise ValueError("no level-0 blocks to predict")
    n_levels = 1 + max(b.level for b in blocks)
    if from_grid:
        train_px = capture.train_pixels
        all_px = float(capture.n_images) * capture.width * capture.height
    else:
        train_px = sum(b.n_rays for b in l0) / ray_multiplicity(len(l0))
        all_px = train_px + n_eval_views * w * h
    n_img = max(1, round(all_px / (w * h)))
    image_bytes = all_px * IMAGE_BYTES_PER_PIXEL
    device = "gpu" if res.train_block.num_gpus > 0 else "cpu"
    memo: dict[tuple, dict[str, float]] = {}
    train = {b.id: _memo(memo, ("train", b.n_rays), train_cost, cfg.train, res.train_block, b.n_rays,
                         n_eval_views, w, h) for b in l0}
    big = max(train.values(), key=lambda c: c["seconds"])
    return _Workload(cfg, blocks, by_id, n_levels, n_eval_views, w, h, train_px, all_px, n_img, image_bytes,
                     device, train, big, memo, n_offpath=n_offpath, photo=photo)


def _task(wl: _Workload, node) -> Task:
    """A node's task: its stage's cost, the nodes it reads, and the GPUs (or worker slots) it holds."""
    st, rs = node.stage, node.resources
    deps = tuple(sorted({planmod.source_of(v)[0] for v in node.inputs.values()}))
    secs, host, dev = _STAGE_COSTS.get(st, _unmodelled_cost)(wl, node)
    # on a CPU cluster, every model stage takes one worker slot (resources.train_block's CPUs)
    slots = rs.num_gpus if rs.num_gpus > 0 else (1.0 if wl.device == "cpu" and st not in CPU_STAGES else 0.0)
    # a group stage holds all its workers' slots at once (a gang)
    workers = workers_of(node.recipe)
    return Task(node.name, st, secs, slots * workers, deps, host / GB, dev / GB, gang=workers > 1 and slots > 0)


# Each stage's cost of one node: (seconds, host bytes, device bytes). The stage's note goes into
# ``wl.notes_by_stage`` (lod_distill's as a (rays bytes, note) pair: the largest block's note wins).

def _synth_cost(wl: _Workload, node) -> tuple[float, float, float]:
    sr = wl.cfg.source.synth
    n = sr.capture.circles * sr.capture.images_per_circle + sr.capture.street_views
    secs = SYNTH_FIXED_S + n * sr.width * sr.height * sr.supersample**2 * SYNTH_S_PER_RAY
    return secs, HOST_RUNTIME_GB * GB + sr.width * sr.height * sr.supersample**2 * SYNTH_BYTES_PER_RAY, 0.0


def _sfm_cost(wl: _Workload, node) -> tuple[float, float, float]:
    """workers/sfm.py on ``wl.n_img`` photos of their own size (``wl.photo``, else ``wl.w`` x ``wl.h``:
    the scene's, or the assumed capture): conversion, SIFT per pixel (at most ``max_image_size``), matching per pair and
    feature pair, mapping per image and feature, all spread over the task's CPUs except the mapper's
    growth (rough: calibrated on the synth city only, see the SFM_* constants); the undistortion like
    the conversion."""
    from workers import colmap_sfm, sfm

    r = node.recipe
    pw, ph = wl.photo if wl.photo[0] else (wl.w, wl.h)
    n, px = wl.n_img, float(pw * ph)
    small = r.thresholds == "small_images" or (r.thresholds == "auto" and max(pw, ph) < sfm.SMALL_IMAGE_PX)
    th = colmap_sfm.SMALL_IMAGES if small else colmap_sfm.COLMAP
    sift_px = px * min(1.0, r.max_image_size / max(pw, ph)) ** 2
    feats = min(float(th.max_num_features), sift_px * SFM_FEATURES_PER_PIXEL)
    method = r.matching if r.matching != "auto" else ("exhaustive" if n <= r.exhaustive_max_images else "sequential")
    pairs = colmap_sfm.n_pairs(n, colmap_sfm.Settings(matching=method, overlap=r.sequential_overlap))
    cpus = max(1.0, node.resources.num_cpus)
    convert_s = n * px * SFM_CONVERT_S_PER_PIXEL
    extract_s = n * sift_px * SFM_EXTRACT_S_PER_PIXEL / cpus
    match_s = pairs * (SFM_MATCH_S_PER_PAIR + (feats / 1000.0) ** 2 * SFM_MATCH_S_PER_KFEATURE2) / cpus
    map_s = n * feats / 1000.0 * SFM_MAP_S_PER_KFEATURE * max(1.0, n / 100.0) ** 0.5
    undistort_s = n * px * SFM_CONVERT_S_PER_PIXEL if r.camera_model not in sfm.DISTORTION_FREE else 0.0
    host = HOST_RUNTIME_GB * GB + px * 3 * 4 + n * feats * SFM_BYTES_PER_FEATURE
    wl.notes_by_stage[node.stage] = (f"{n} photos, ~{feats:.0f} SIFT features each, {method} matching of {pairs:,} "
                                     f"pairs; extract {_hours(extract_s)}, match {_hours(match_s)}, map "
                                     f"{_hours(map_s)} (rough: calibrated on the synth city only)")
    return convert_s + extract_s + match_s + map_s + undistort_s, host, 0.0


def _ingest_cost(wl: _Workload, node) -> tuple[float, float, float]:
    secs = wl.all_px / DECODE_PIXELS_PER_S + 2 * wl.image_bytes / STORE_BYTES_PER_S + INGEST_S_PER_IMAGE * wl.n_img
    host = HOST_RUNTIME_GB * GB + wl.w * wl.h * 4 * 4 * 2
    wl.notes_by_stage[node.stage] = (f"{wl.n_img} images: decode + validate at {DECODE_PIXELS_PER_S / 1e6:.0f} "
                                     f"MP/s, source and scene trees ({wl.image_bytes / GB:.1f} GB each) into the "
                                     "store; one process")
    return secs, host, 0.0


def _partition_cost(wl: _Workload, node) -> tuple[float, float, float]:
    # every camera against every prism (and the level-0 cells once more, before weak ones merge),
    # spread over the node's CPUs (on Ray, over the cluster's: this is the upper bound)
    n_l0 = sum(1 for b in wl.blocks if b.level == 0)
    per_box = PARTITION_BOX_S + wl.h * PARTITION_ROW_S
    cpus = max(1, int(node.resources.num_cpus))
    secs = (PARTITION_FIXED_S + wl.n_img * (len(wl.blocks) + n_l0) * per_box / cpus
            + wl.n_img * len(wl.blocks) * wl.h * 12 / STORE_BYTES_PER_S)
    host = HOST_RUNTIME_GB * GB + wl.n_img * len(wl.blocks) * wl.h * 12  # the runs, all in memory
    wl.notes_by_stage[node.stage] = (f"{wl.n_img} cameras x {len(wl.blocks)} block prisms (+{n_l0} cells), "
                                     f"pixel runs per row at {per_box * 1e3:.1f} ms a prism; {cpus} CPU(s)")
    return secs, host, 0.0


def _gather_cost(wl: _Workload, node) -> tuple[float, float, float]:
    c, n = wl.train[node.block], wl.by_id[node.block].n_rays
    secs = c["setup_s"] + 2 * 7.0 * n / STORE_BYTES_PER_S  # train_block's set-up, then into the store and out
    wl.notes_by_stage[node.stage] = ("the block's training pixels (7 bytes each), sparse depth targets, held-out "
                                     "views and prior from the scene, into the store")
    return secs, HOST_RUNTIME_GB * GB + c["rays"], 0.0


def _train_block_cost(wl: _Workload, node) -> tuple[float, float, float]:
    c, big = wl.train[node.block], wl.big
    if getattr(node, "warm", None) is not None:  # trains warm_steps from its earlier submodel on a miss (§2.7)
        r, n = dataclasses.replace(wl.cfg.train, steps=wl.cfg.train.warm_steps), wl.by_id[node.block].n_rays
        c = _memo(wl.memo, ("train-warm", n), train_cost, r, node.resources, n, wl.n_eval_views, wl.w, wl.h)
    wl.notes_by_stage[node.stage] = (
        f"{big['params'] / 1e6:.0f}M params; state {big['state'] / GB:.1f} GB, rays {big['rays'] / GB:.1f} GB, "
        f"activations {big['activations'] / GB:.1f} GB (+{big['transient'] / GB:.1f} transient); "
        f"{big['kept']:.0f} kept + {big['cand']:.0f} candidate samples/ray; train {_hours(big['train_s'])}, "
        f"eval {_hours(big['eval_s'])}, {big['n_ckpt']} checkpoints of {big['ckpt_bytes'] / GB:.1f} GB "
        f"{_hours(big['ckpt_s'])}, setup {_hours(big['setup_s'])}")
    return c["seconds"], c["host_bytes"], c["device_bytes"]


def _lod_distill_cost(wl: _Workload, node) -> tuple[float, float, float]:
    st, rs, lod = node.stage, node.resources, wl.cfg.lod
    b = wl.by_id[node.block]
    c = _memo(wl.memo, (st, rs, b.n_rays, len(b.children)), distill_cost, wl.cfg, rs, b, len(b.children),
              wl.n_eval_views, wl.w, wl.h)
    prev = wl.notes_by_stage.get(st, (0.0, ""))
    if c["rays_host"] >= prev[0]:
        wl.notes_by_stage[st] = (c["rays_host"], f"{lod.steps} steps of {lod.rays_per_batch} rays + "
                                 f"{lod.points_per_batch + lod.random_points} field points against "
                                 f"the frozen children; the largest coarse block ({b.id}) holds "
                                 f"{c['rays_host'] / GB:.0f} GB of rays on the host")
    return c["seconds"], c["host_bytes"], c["device_bytes"]


def _refine_cost(wl: _Workload, node) -> tuple[float, float, float]:
    cfg = wl.cfg
    if getattr(node, "warm", None) is not None:  # from the earlier model set: warm_steps, no phase 1 (§2.7)
        cfg = dataclasses.replace(cfg, refine=dataclasses.replace(cfg.refine, steps=cfg.refine.warm_steps, mlp_steps=0))
    c = refine_cost(cfg, node.resources, wl.blocks, wl.train_px, wl.n_levels, wl.n_eval_views, wl.w, wl.h)
    n = c["workers"]
    where = (f"all {len(wl.blocks)} submodels on one device" if n == 1 else
             f"{n} workers (a gang of {n} x resources.refine; memory and time per worker), at most "
             f"{c['blocks_per_worker']} of the {len(wl.blocks)} submodels each")
    note = (f"{where} ({c['state'] / GB:.0f} GB of state), {c['rays_host'] / GB:.0f} GB of rays on each host; "
            f"{c['blocks_per_ray']:.1f} blocks per ray")
    fit = refine_workers_needed(wl.cfg, node.resources, wl.blocks, wl.train_px, wl.n_levels)
    if node.resources.num_gpus > 0 and fit is not None and fit != n:
        note += f"; refine.workers {fit} is the fewest whose share fits one {GPU_MEMORY_GB:.0f} GB GPU"
    wl.notes_by_stage[node.stage] = note
    return c["seconds"], c["host_bytes"], c["device_bytes"]


def _bake_cost(wl: _Workload, node) -> tuple[float, float, float]:
    st, rs = node.stage, node.resources
    b = wl.by_id[node.block]
    c = _memo(wl.memo, (st, rs, b.level, b.n_rays, b.n_cameras), bake_cost, wl.cfg, rs, b, wl.w, wl.h)
    wl.notes_by_stage[st] = f"{c['points'] / 1e6:.1f}M field points ({c['macroblock_fraction']:.3f} of " \
                            "the macroblocks occupied), forward only"
    return c["seconds"], c["host_bytes"], c["device_bytes"]


def _package_cost(wl: _Workload, node) -> tuple[float, float, float]:
    pr = wl.cfg.package
    views = (min(wl.n_eval_views - wl.n_offpath, pr.eval_max_views) + min(wl.n_offpath, pr.eval_max_views)
             if pr.eval_max_views > 0 else 0)
    px = wl.w * wl.h * pr.eval_scale ** 2 * (1 + 1 / 16)  # full and quarter scale
    secs = PACKAGE_FIXED_S + views * px * PACKAGE_S_PER_VIEW_PIXEL
    wl.notes_by_stage[node.stage] = f"manifest, copy, baked and trained renders of {views} eval views"
    return secs, (HOST_RUNTIME_GB + 2.0) * GB, 0.0


def _viewer_check_cost(wl: _Workload, node) -> tuple[float, float, float]:
    vc = wl.cfg.viewer_check
    # the browser (SwiftShader) and the reference renderer each draw every compared view
    secs = VIEWER_CHECK_FIXED_S + 2 * vc.views * wl.w * wl.h * vc.scale ** 2 * REFERENCE_RENDER_S_PER_PIXEL
    wl.notes_by_stage[node.stage] = f"{vc.views} views in headless Chromium and the reference renderer"
    return secs, (HOST_RUNTIME_GB + 2.0) * GB, 0.0


def _unmodelled_cost(wl: _Workload, node) -> tuple[float, float, float]:
    wl.notes_by_stage[node.stage] = "no cost model for this stage"
    return 0.0, 0.0, 0.0


_STAGE_COSTS = {planmod.SYNTH: _synth_cost, planmod.SFM: _sfm_cost, planmod.INGEST: _ingest_cost,
                planmod.PARTITION: _partition_cost, planmod.GATHER: _gather_cost,
                planmod.TRAIN_BLOCK: _train_block_cost, planmod.LOD_DISTILL: _lod_distill_cost,
                planmod.REFINE: _refine_cost, planmod.BAKE: _bake_cost, planmod.PACKAGE: _package_cost,
                planmod.VIEWER_CHECK: _viewer_check_cost}


def _stage_costs(tasks: list[Task], res, notes_by_stage: dict[str, Any]) -> tuple[list[StageCost], list[str]]:
    """Per stage (in the order of its first task) the largest task's memory and time, and a warning
    where a task needs more than one GPU or than its resources give it."""
    stages: list[StageCost] = []
    warnings: list[str] = []
    for st in dict.fromkeys(t.stage for t in tasks):
        ts = [t for t in tasks if t.stage == st]
        rs = getattr(res, st)
        stages.append(StageCost(st, len(ts), ts[0].gpus, rs.num_cpus, max(t.host_gb for t in ts),
                                max(t.gpu_gb for t in ts), max(t.seconds for t in ts), _note(notes_by_stage.get(st, ""))))
        s = stages[-1]
        if s.gpu_gb > GPU_MEMORY_GB:
            over = sorted({t.name.split("[")[1][:2] for t in ts if t.gpu_gb > GPU_MEMORY_GB and "[" in t.name})
            which = (f" (levels {', '.join(over)}: their frozen children would have to stream from the store)"
                     if st == planmod.LOD_DISTILL and over else "")
            warnings.append(f"{st}: predicted {s.gpu_gb:.0f} GB of GPU memory per task exceeds one "
                            f"{GPU_MEMORY_GB:.0f} GB GPU{which}")
        if rs.memory_gb and s.host_gb > rs.memory_gb * GIB / GB:
            warnings.append(f"{st}: predicted {s.host_gb:.0f} GB of host memory per task exceeds "
                            f"resources.{st}.memory_gb {rs.memory_gb:g}")
        if rs.num_gpus > 1:
            warnings.append(f"{st}: resources.{st}.num_gpus {rs.num_gpus:g}, but a task (or a worker of "
                            "a group) is one process on one device: the others idle")
    return stages, warnings


def _constants(cfg, big: dict[str, float]) -> dict[str, Any]:
    """The constants a prediction used, for the report."""
    return {"gpu_gathers_per_s": gpu_gathers_per_s(), "cpu_gathers_per_s_per_thread": CPU_GATHERS_PER_S_PER_THREAD,
            "gathers_per_sample": gathers_per_sample(cfg.train), "kept_samples_per_ray": big["kept"],
            "candidate_samples_per_ray": big["cand"],
            "activation_bytes_per_sample": activation_bytes_per_sample(cfg.train)}


def _memo(memo: dict, key: tuple, fn, *args) -> dict[str, float]:
    """``fn(*args)`` once per ``key``: a grid's blocks share a few distinct costs, and ``plan``
    predicts grids of a hundred thousand blocks."""
    if key not in memo:
        memo[key] = fn(*args)
    return memo[key]


def _note(n) -> str:
    return n[1] if isinstance(n, tuple) else n


# ---------------------------------------------------------------------------------- scheduling

def makespan(tasks: Iterable[Task], n_gpus: int, *, trace: list | None = None) -> float:
    """List-schedule ``tasks`` (a DAG) onto ``n_gpus`` identical GPUs; returns the makespan (s).

    A task holds ``ceil(gpus)`` GPUs (at most ``n_gpus``) for ``seconds``; ``gpus == 0`` tasks run on
    CPUs, which are never short; a ``gang`` task needs all its GPUs at once, so with fewer the
    makespan is infinite. Whenever GPUs are free, the ready task with the longest path from it
    to the end (HLFET priority, durations included; ties by name) starts; a task that does not fit
    waits while smaller ones behind it may start. ``trace`` collects (start, end, name, gpus).
    """
    return _Graph(tasks).schedule(n_gpus, trace)


class _Graph:
    """A task DAG prepared once (indices in name order, successors, HLFET priorities) so that it
    can be scheduled on several GPU counts; a schedule is O(n log n), which ``plan`` needs for
    grids of a hundred thousand blocks."""

    def __init__(self, tasks: Iterable[Task]):
        self.tasks = sorted(tasks, key=lambda t: t.name)  # index order = name order: heap ties
        index = {t.name: i for i, t in enumerate(self.tasks)}
        self.succ: list[list[int]] = [[] for _ in self.tasks]
        for i, t in enumerate(self.tasks):
            for d in t.deps:
                if d not in index:
                    raise ValueError(f"task {t.name}: unknown dependency {d}")
                self.succ[index[d]].append(i)
        self.n_deps = [len(t.deps) for t in self.tasks]
        self.bottom = self._bottom_levels()

    def _bottom_levels(self) -> list[float]:
        """Each task's longest path to the end, its own duration included (Kahn's order)."""
        waiting = list(self.n_deps)
        order = [i for i, n in enumerate(waiting) if n == 0]
        for i in order:
            for s in self.succ[i]:
                waiting[s] -= 1
                if waiting[s] == 0:
                    order.append(s)
        if len(order) < len(self.tasks):
            stuck = next(t.name for t, n in zip(self.tasks, waiting) if n > 0)
            raise ValueError(f"dependency cycle through {stuck}")
        bottom = [0.0] * len(self.tasks)
        for i in reversed(order):
            bottom[i] = self.tasks[i].seconds + max((bottom[s] for s in self.succ[i]), default=0.0)
        return bottom

    def schedule(self, n_gpus: int, trace: list | None = None) -> float:
        """The list schedule on ``n_gpus`` GPUs (see :func:`makespan`). Ready tasks wait in one heap
        per GPU count, so a start looks at a few heap tops, not at every waiting task."""
        if n_gpus < 1:
            raise ValueError("n_gpus must be >= 1")
        tasks, bottom = self.tasks, self.bottom
        if any(t.gang and t.gpus > n_gpus for t in tasks):
            return math.inf  # a gang needs all its GPUs at once
        need = [0 if t.gpus <= 0 else int(math.ceil(min(t.gpus, n_gpus))) for t in tasks]
        waiting = list(self.n_deps)
        ready: dict[int, list[tuple[float, int]]] = {}
        for i, n in enumerate(waiting):
            if n == 0:
                ready.setdefault(need[i], []).append((-bottom[i], i))
        for heap in ready.values():
            heapq.heapify(heap)
        running: list[tuple[float, int]] = []  # (end, index)
        free, now = n_gpus, 0.0
        for _ in tasks:
            while (i := _pop_fitting(ready, free)) is not None:
                free -= need[i]
                heapq.heappush(running, (now + tasks[i].seconds, i))
                if trace is not None:
                    trace.append((now, now + tasks[i].seconds, tasks[i].name, need[i]))
            if not running:
                raise RuntimeError("schedule stuck")
            now, i = heapq.heappop(running)
            free += need[i]
            for s in self.succ[i]:
                waiting[s] -= 1
                if waiting[s] == 0:
                    heapq.heappush(ready.setdefault(need[s], []), (-bottom[s], s))
        return now


def remaining(pred: Prediction, done: Iterable[str], n_slots: int) -> tuple[float, int]:
    """(makespan in seconds, task count) of the tasks of ``pred`` not in ``done`` (the nodes a run
    found in the store) on ``n_slots`` GPUs or worker slots: what ``run`` predicts before it starts.
    A cached node is a finished input, so its edges go; a run with nothing left predicts (0.0, 0)."""
    done = set(done)
    left = [dataclasses.replace(t, deps=tuple(d for d in t.deps if d not in done))
            for t in pred.tasks if t.name not in done]
    return (_Graph(left).schedule(max(1, n_slots)) if left else 0.0), len(left)


def _pop_fitting(ready: dict[int, list[tuple[float, int]]], free: int) -> int | None:
    """Pop the highest-priority ready task that fits ``free`` GPUs: the one a scan of every ready
    task in priority order would start next (tasks it skipped fit no better now), or None."""
    best = None
    for k, heap in ready.items():
        if heap and k <= free and (best is None or heap[0] < ready[best][0]):
            best = k
    return None if best is None else heapq.heappop(ready[best])[1]


# ------------------------------------------------------------------------------------- report

def _hours(s: float) -> str:
    if s < 60:
        return f"{s:.0f} s"
    if s < 3600:
        return f"{s / 60:.1f} min"
    return f"{s / 3600:.2f} h"


def report(pred: Prediction, ns: Iterable[int] = (1, 4, 8, 24)) -> str:
    """The table ``plan`` prints: per stage, then the makespans."""
    gpu = pred.device == "gpu"
    unit = "GPUs" if gpu else "worker slots (of resources.train_block's CPUs)"
    rows = [("stage", "tasks", "GPUs/task" if gpu else "slots/task", "CPUs/task", "host GB", "GPU GB",
             "time/task", "GPU-h" if gpu else "slot-h")]
    for s in pred.stages:
        hours = sum(t.seconds * t.gpus for t in pred.tasks if t.stage == s.stage) / 3600.0
        rows.append((s.stage, str(s.tasks), f"{s.gpus:g}", f"{s.cpus:g}", f"{s.host_gb:.1f}", f"{s.gpu_gb:.1f}",
                     _hours(s.seconds), f"{hours:.1f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["predicted cost (orchestrator/costmodel.py; per task the largest of the stage):"]
    lines += ["  " + "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths)))
              for row in rows]
    lines.append("")
    lines += [f"  {s.stage}: {s.note}" for s in pred.stages if s.note]
    lines.append("")
    whole = _Graph(pred.tasks)
    through = planmod.STAGES[:planmod.STAGES.index(planmod.TRAIN_BLOCK) + 1]
    upto = _Graph(t for t in pred.tasks if t.stage in through)
    lines.append(f"makespan (list scheduling of the graph, longest path first) on N {unit}:")
    gang = max((t for t in pred.tasks if t.gang), key=lambda t: (t.gpus, t.name), default=None)
    for n in ns:
        if gang is not None and gang.gpus > n:
            graph = f"{'-':>9} ({gang.name} is a gang of {gang.gpus:g})"
        else:
            graph = f"{_hours(whole.schedule(n)):>9}"
        lines.append(f"  N={n:<3d} whole graph {graph}   through {planmod.TRAIN_BLOCK} {_hours(upto.schedule(n)):>9}")
    if pred.notes or pred.warnings:
        lines.append("")
    lines += [f"  assumption: {n}" for n in pred.notes]
    lines += [f"  warning: {w}" for w in pred.warnings]
    c = pred.constants
    lines.append(f"  constants: {c['gathers_per_sample']} corner gathers per sample, "
                 f"{c['kept_samples_per_ray']:.1f} kept + {c['candidate_samples_per_ray']:.0f} candidate samples "
                 f"per ray, {c['activation_bytes_per_sample']:.0f} B saved per sample, GPU "
                 f"{c['gpu_gathers_per_s']:.3g} gathers/s, CPU {c['cpu_gathers_per_s_per_thread']:.3g} "
                 "gathers/s/thread")
    return "\n".join(lines)


def makespans(pred: Prediction, ns: Iterable[int] = (1, 4, 8, 24)) -> dict[int, float]:
    graph = _Graph(pred.tasks)
    return {n: graph.schedule(n) for n in ns}
