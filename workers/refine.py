"""Stage ``refine``: every submodel of every level + ONE shared deferred MLP, trained jointly with
block-based volume rendering on the photos (docs/design.md §7.3, §5; City-on-Web's joint refinement).

Inputs: ``scene``, ``partition`` and one ``model:<id>`` per block of every level of the partition
(a train_block folder for level 0, a lod_distill folder for coarser levels; a model set is accepted
too, see ``workers.submodel.submodel_folder``). Output, a **model set**:

- ``blocks/<id>/`` for every block: a valid submodel folder (``model.safetensors``, ``model.json``,
  ``log.jsonl``; ``workers.submodel.load_submodel`` loads it) whose deferred MLP weights ARE the
  shared MLP's (``model.json`` says ``deferred_mlp.shared: true``), so bake writes the shared weights
  into every block and package sees one MLP;
- ``deferred_mlp.safetensors`` (the MLP's tensors) and ``deferred_mlp.json`` (MERF's
  ``scene_params.json`` layout: ``{i}_weights`` [in][out], ``{i}_bias``, plus architecture): the
  ``mlp`` input of package;
- ``log.jsonl``: one line per evaluation (``phase, step, wall_s, loss`` and the metrics below).

Rendering (``citymath.composite``): a *cut* is one level's blocks; a ray batch is rendered through
a cut with exact per-ray block order, per-block composites blended front to back, then the shared
MLP once on the blended diffuse colour and features. Occupancy grids are frozen (refinement only
moves values inside the cells the blocks already occupy, so it cannot add floaters).

Training, on the training cameras' pixels that some level-0 block trains (the union of the level-0
masks), composited on a random background colour per ray (forces opacity), Charbonnier loss:

1. phase 1 (``mlp_steps``): submodels frozen, the MLP alone. The blended (C_d, F, alpha) of a pool
   of ``mlp_pool`` rays per level are rendered once, then the MLP trains on the cache (cheap).
   The MLP starts from the deferred MLP of the level-0 block with the most training rays
   (``mlp_init``), so phase 1 starts from a working view-dependence model;
2. phase 2 (``steps``): everything jointly. A step renders the level-0 cut; a fraction
   ``coarse_fraction`` of the steps renders a coarse level's cut instead (round robin over the
   levels): **coarse levels are trained on the same rays with the coarse cut** (not from the
   distances at which the viewer uses them: the photos are the only ground truth, and the same rays
   at full resolution are the stricter target). Separate learning rates for fields and MLP, both
   decaying exponentially to ``lr_final_factor`` times their start.

Metrics (``log.jsonl`` and the returned dict), before refinement (independent blocks, each block's
own MLP: ``citymath.composite`` ``mlp="mixture"``), after phase 1 and after phase 2, on the
held-out views: PSNR (mean over views and pooled) and SSIM of the level-0 composite on whole
images, and the **seam** PSNR: pooled over pixels whose ray crosses a block boundary inside the
occupied z range (the segment, t >= near, meets two or more level-0 prisms ``owned x z range``:
``citymath.composite.seam_mask``), and the PSNR of the other pixels (``nonseam_psnr``). For each coarse level L: PSNR of the level-L cut and of the
level-0 cut on the held-out views seen **from the distance at which the viewer would use level L**:
each view downscaled by ``s = min(1, dist / (voxel_L * f))`` (``dist``: the camera's distance to the
nearest level-L block box, ``voxel_L = 4 / (res * scale)``, ``f`` the view's focal length in pixels;
at that resolution a level-L texel covers at least one pixel, package's handover rule with
``handover_pixels = 1``), photos box-filtered to the same size.

Near bound of every camera's rays: as train_block, 0.8 x the distance of the nearest visible sparse
point (``workers.rays.NearBounds``).

A visit back (docs/design.md §2.7): with the optional input ``earlier``, a model set an earlier
refinement wrote, the shared MLP starts from that one (no phase 1), and the blocks in ``frozen`` are
taken from it as they are, never trained; when any block is frozen the MLP stays frozen too, so a
block nothing changed is written with the weights it had, and bakes to the same bytes. The other
blocks train from their ``model:<id>`` inputs against them.

A partition with at most one block per level has no seams: the planner leaves the stage out
(``orchestrator.plan.needs_refine``, which also names the inputs and the nodes producing them), and
the stage refuses it.

The phases of :func:`run`: :func:`resume` from a checkpoint, the evaluations before refinement and
after phase 1 (:func:`record`), :meth:`Refiner.phase1`, :func:`joint_phase` (phase 2), the last
evaluation and :func:`write_model_set`.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from workers.common import (PEAK_KEY, BadInput, Checkpointer, FolderCheckpointer, GroupResources, add_recipe_args,
                            check_inputs, cli_result, describe, doc, empty_output, key_dict, load_recipe, metrics_line,
                            need, parse, read_json, save_tensors, to_dict, write_json)
from workers.group import Group, assign, launch, peak_rss_gb
from workers.rays import (BlockMasks, NearBounds, PixelRays, View, cache_pixels, check_cache, evaluate_cut, make_view,
                          viewer_scale, voxel_size, z_slab)
from workers.submodel import (APPEARANCE_FILE, Heartbeat, Log, configure, freeze, inputs_digest, load_block_model,
                              load_checkpoint, parse_models, partition_keys, placed, read_appearance, save_checkpoint,
                              submodel_folder, write_submodel)

STAGE = "refine"
VERSION = 1
MODEL_SET_FORMAT = "cityweb.modelset/1"
MLP_FORMAT = "cityweb.deferred_mlp/1"
CKPT_FORMAT = "cityweb.refine.ckpt/1"


# --------------------------------------------------------------------------------------------- recipe


@dataclass(frozen=True)
class Recipe:
    """Joint refinement. Defaults: the CPU demo (toycity, 2x2 blocks + 1 coarse block)."""

    mlp_steps: int = doc("phase 1: steps training the shared MLP alone on cached blends (0: skip)", 300)
    mlp_pool: int = doc("phase 1: rays per level rendered once through the frozen submodels", 32768)
    mlp_batch: int = doc("phase 1: rays per step", 4096)
    mlp_lr: float = doc("phase 1: Adam learning rate of the MLP", 5e-3)
    mlp_init: str = doc("initial shared MLP: 'largest' (the deferred MLP of the level-0 block with the "
                        "most training rays, embedded in the first units when mlp_hidden is wider) or 'fresh'",
                        "largest")
    mlp_hidden: int = doc("hidden width of the shared MLP (0: the blocks' width). One MLP stands in for "
                          "every block's, whose features were learned apart: it needs more units", 64)
    mlp_target: str = doc("phase 1 target: 'mixture' (distil the blocks' own MLPs, blended by their "
                          "blend weights, so the joint phase starts where the blocks were) or 'photos'",
                          "mixture")
    steps: int = doc("phase 2: joint steps (submodels + MLP; 0: skip)", 200)
    rays_per_batch: int = doc("phase 2: rays per step", 1024)
    lr: float = doc("phase 2: Adam learning rate of the submodels' fields", 2e-3)
    joint_mlp_lr: float = doc("phase 2: Adam learning rate of the shared MLP", 1e-3)
    lr_final_factor: float = doc("phase 2: final learning rates as a fraction of the initial ones "
                                 "(exponential decay)", 0.1)
    coarse_fraction: float = doc("phase 2: fraction of the steps that render a coarse level's cut "
                                 "(round robin over coarse levels) instead of level 0", 0.25)
    charbonnier_eps: float = doc("Charbonnier epsilon of the photo loss", 5e-3)
    appearance_lr: float = doc("phase 2: Adam learning rate of the per-image colour transforms (one table "
                               "for all blocks, from the blocks' own; used when the blocks trained with "
                               "train.appearance on)", 1e-3)
    appearance_weight: float = doc("phase 2: weight of the transforms' pull towards identity", 0.01)
    random_background: bool = doc("composite on a random background colour per ray in training", True)
    early_stop: float = doc("drop a block's samples once its own transmittance is below this", 1e-4)
    eval_every: int = doc("phase-2 steps between evaluations (0: only before, after phase 1 and at "
                          "the end)", 0)
    eval_max_views: int = doc("held-out views per evaluation (0: all)", 0)
    eval_scale: float = doc("image scale of the level-0 evaluation renders", 1.0)
    eval_lod: bool = doc("also evaluate each coarse level from the distance at which the viewer uses it", True)
    simulate_lattice: bool = doc("after the evaluation before refinement, evaluate every field on its bake "
                                 "lattice (MERF trains so): what bake stores is then what was refined "
                                 "(the continuous fields lose 2-5 dB in the bake; phase 2 costs ~8x)", True)
    ckpt_every: int = doc("phase-2 steps between checkpoints (0: none)", 100)
    workers: int = doc("workers of one refinement (Ray Train, each owning a share of the submodels; "
                       "1: this process). Resources per worker: resources.refine. The result equals one "
                       "worker's up to float rounding, so it is not part of the cache key", 1, key=False)
    pixel_cache_mb: float = doc("host memory for the stage's training pixels (7 bytes each: index and "
                                "colour; rays are built per batch): with more pixels, a uniform random "
                                "subset that fits (seeded); must hold one batch", 4096.0)
    seed: int = doc("random seed (rays, jitter, backgrounds)", 0)
    frozen: tuple[str, ...] = doc("blocks taken as they are from the input earlier (a model set an earlier "
                                  "refinement wrote) and not trained; with any, the shared MLP is the earlier "
                                  "one, frozen (the orchestrator sets it, refine.warm_start)", ())
    # a city that changes (docs/design.md §2.7): how the orchestrator builds the graph
    warm_start: bool = doc("when some block's submodel changed since the newest run of this config, refine "
                           "from that run's model set (input earlier): the blocks whose submodels did not "
                           "change frozen as it has them, its MLP, warm_steps joint steps", False, key=False)
    warm_steps: int = doc("joint steps of a warm-started refinement (no phase 1)", 200, key=False)

    def validate(self) -> None:
        check_cache(self, self.rays_per_batch, "rays_per_batch")
        need(self, self.warm_steps >= 0, "warm_steps", ">= 0")
        need(self, self.mlp_steps >= 0, "mlp_steps", ">= 0")
        need(self, self.mlp_pool >= 1, "mlp_pool", ">= 1")
        need(self, self.mlp_batch >= 1, "mlp_batch", ">= 1")
        need(self, self.mlp_lr > 0, "mlp_lr", "> 0")
        need(self, self.mlp_init in ("largest", "fresh"), "mlp_init", "'largest' or 'fresh'")
        need(self, self.mlp_hidden >= 0, "mlp_hidden", ">= 0")
        need(self, self.mlp_target in ("mixture", "photos"), "mlp_target", "'mixture' or 'photos'")
        need(self, self.steps >= 0, "steps", ">= 0")
        need(self, self.rays_per_batch >= 1, "rays_per_batch", ">= 1")
        need(self, self.lr > 0, "lr", "> 0")
        need(self, self.joint_mlp_lr > 0, "joint_mlp_lr", "> 0")
        need(self, 0 < self.lr_final_factor <= 1, "lr_final_factor", "a factor in (0, 1]")
        need(self, 0 <= self.coarse_fraction < 1, "coarse_fraction", "a fraction in [0, 1)")
        need(self, self.charbonnier_eps > 0, "charbonnier_eps", "> 0")
        need(self, self.appearance_lr > 0, "appearance_lr", "> 0")
        need(self, self.appearance_weight >= 0, "appearance_weight", ">= 0")
        need(self, self.eval_every >= 0, "eval_every", ">= 0")
        need(self, self.eval_max_views >= 0, "eval_max_views", ">= 0")
        need(self, 0 < self.eval_scale <= 1, "eval_scale", "a scale in (0, 1]")
        need(self, self.ckpt_every >= 0, "ckpt_every", ">= 0")
        need(self, self.workers >= 1, "workers", ">= 1")


# ------------------------------------------------------------------------------------ the inputs


def _require_seams(partition: Path) -> None:
    """BadInput unless some level of the partition holds two blocks: without a seam there is nothing
    to refine."""
    path = Path(partition) / "partition.json"
    per_level = Counter(int(b["level"]) for b in read_json(path, "partition.json").get("blocks", []))
    if max(per_level.values(), default=0) <= 1:
        raise BadInput(f"{path}: refine is not needed (no level has two blocks: no seams to refine); "
                       "the planner leaves this stage out")


# ---------------------------------------------------------------------------------------- the stage


def block_loads(part, inputs: dict[str, Path]) -> list[float]:
    """What a block costs the worker that owns it, per block of ``part``: its share of the level-0
    training rays (the rays its fields render; coarse blocks see the same rays in a quarter of the
    steps) plus its share of the parameter bytes (``model.safetensors``: fields and Adam state)."""
    rays = [float(b.n_rays if b.level == 0 else 0) for b in part.blocks]
    size = [float((submodel_folder(inputs[f"model:{b.id}"], b.id) / "model.safetensors").stat().st_size)
            for b in part.blocks]
    tr, ts = max(sum(rays), 1.0), max(sum(size), 1.0)
    return [r / tr + z / ts for r, z in zip(rays, size)]


class Refiner:
    """The refinement's state on one worker of a :class:`workers.group.Group` (the whole of it in a
    group of one): the submodels this worker owns (``owner``, from :func:`workers.group.assign` over
    :func:`block_loads`), the shared MLP (a replica on every worker), the training pixels and the
    held-out views (all of them on every worker: each draws the same batches)."""

    def __init__(self, recipe: Recipe, inputs: dict[str, Path], device, log, group: Group | None = None):
        from citymath.deferred_mlp import DeferredMLP
        from workers.ingest import Scene
        from workers.partition import Partition

        self.recipe = recipe
        self.device = device
        self.log = log
        self.group = group or Group.single(device)
        g = self.group
        self.scene = Scene.load(inputs["scene"])
        self.part = Partition.load(inputs["partition"])
        part = self.part
        check_models(part, inputs)
        earlier = inputs.get("earlier")
        frozen = set(recipe.frozen)
        unknown = sorted(frozen - {b.id for b in part.blocks})
        if unknown:
            raise BadInput(f"frozen: {', '.join(unknown)} not blocks of the partition")
        owner = assign(block_loads(part, inputs), g.world) if g.world > 1 else [0] * len(part.blocks)
        self.owner = {b.id: w for b, w in zip(part.blocks, owner)}
        self.models = {}
        self.src_meta = {}
        looks = {}
        for b in part.blocks:
            if self.owner[b.id] != g.rank:
                continue
            where = "earlier" if b.id in frozen else f"model:{b.id}"
            folder = submodel_folder(inputs[where], b.id)
            self.models[b.id] = load_block_model(folder, b, where, device)
            self.src_meta[b.id] = read_json(folder / "model.json", "model.json")
            if b.level == 0:
                looks[b.id] = read_appearance(folder)
        self.levels = sorted({b.level for b in part.blocks})
        # per level: this worker's blocks in cut order, and every worker's positions in the cut
        self.cuts = {l: [placed(b, self.models[b.id]) for b in part.level_blocks(l) if b.id in self.models]
                     for l in self.levels}
        self.positions = {l: [[k for k, b in enumerate(part.level_blocks(l)) if self.owner[b.id] == w]
                              for w in range(g.world)] for l in self.levels}
        lv0 = part.level_blocks(0)
        self.seam_boxes = [b.owned for b in lv0]
        self.slab = z_slab(lv0)
        shared = {}
        for info in g.gather_objects({bid: {"lambertian": m.cfg.lambertian, "voxel": voxel_size(m, part.block(bid)),
                                            "hidden": m.cfg.deferred_hidden, "layers": m.cfg.deferred_layers}
                                      for bid, m in self.models.items()}):
            shared.update(info)
        lambertian = {v["lambertian"] for v in shared.values()}
        if len(lambertian) > 1:
            raise BadInput("inputs: some submodels are lambertian and some are not; refine needs one kind")
        self.lambertian = lambertian.pop()
        # the shared MLP
        seed = (recipe.seed * 1_000_003 + 7) % (2 ** 63)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.mlp, self.mlp_source = None, None
        if not self.lambertian:
            b0 = max(lv0, key=lambda b: (b.n_rays, b.id))
            src = shared[b0.id]
            width = recipe.mlp_hidden or src["hidden"]
            if width < src["hidden"] and recipe.mlp_init == "largest":
                raise BadInput(f"recipe: mlp_hidden {width} is narrower than the blocks' deferred MLPs "
                               f"({src['hidden']}): mlp_init 'largest' cannot start from one")
            self.mlp = DeferredMLP(width, src["layers"]).to(device)
            if earlier is not None:  # a visit back: the earlier refinement's MLP (every worker reads it)
                load_mlp(self.mlp, Path(earlier))
                self.mlp_source = "earlier"
            elif recipe.mlp_init == "largest":
                if b0.id in self.models:
                    embed_mlp(self.mlp, self.models[b0.id].deferred)
                g.broadcast(list(self.mlp.parameters()), self.owner[b0.id])
                self.mlp_source = b0.id
            else:
                self.mlp_source = "fresh"
        # fields trainable in phase 2, the blocks' own MLPs never (replaced by the shared one)
        for m in self.models.values():
            freeze(m)
        self.field_params = {f"{bid}.{n}": p for bid, m in self.models.items() if bid not in frozen
                             for n, p in m.field.named_parameters()}
        self.mlp_params = ({} if self.mlp is None or frozen else
                           {f"mlp.{n}": p for n, p in self.mlp.named_parameters()})
        # data
        self.near = NearBounds(self.scene)
        train = [k for k, c in enumerate(self.scene.cameras) if c.split == "train"]
        block_masks = {b.id: BlockMasks(inputs["partition"], b.id) for b in lv0}

        def mask(k: int) -> np.ndarray | None:
            """Pixels of camera k that train some level-0 block (one camera's masks at a time)."""
            m = None
            for b in lv0:
                if k in b.cameras:
                    mk = block_masks[b.id].get(k, self.scene.cameras[k])
                    m = mk if m is None else (m | mk)
            return m

        self.rays = PixelRays.from_masks(self.scene, train, mask, self.near,
                                         limit=cache_pixels(recipe.pixel_cache_mb), seed=recipe.seed)
        if len(self.rays) == 0:
            raise BadInput(f"{Path(inputs['partition']) / 'masks'}: no training pixel in any level-0 block")
        self.appearance = self.appearance_table({k: v for d in g.gather_objects(looks) for k, v in d.items()})
        self.app_params = ({} if self.appearance is None else
                           {f"appearance.{n}": p for n, p in self.appearance.named_parameters()})
        evals = [k for k, c in enumerate(self.scene.cameras) if c.split == "eval"]
        if recipe.eval_max_views:
            evals = evals[: recipe.eval_max_views]
        self.eval_cams = evals
        self.views0 = [make_view(self.scene, k, recipe.eval_scale, self.near) for k in evals]
        self.lod_views: dict[int, list[View]] = {}
        self.lod_info: dict[int, dict] = {}
        if recipe.eval_lod:
            for l in self.levels[1:]:
                blocks = part.level_blocks(l)
                vs, hs = [], []
                voxels = {b.id: shared[b.id]["voxel"] for b in blocks}
                for k in evals:
                    s, hand = viewer_scale(self.scene.cameras[k], blocks, voxels)
                    vs.append(make_view(self.scene, k, s, self.near))
                    hs.append(s)
                self.lod_views[l] = vs
                self.lod_info[l] = {"scales": [round(s, 4) for s in hs], "handover_distance_at_view_focal": hand}
        self.step = 0
        self.phase = 0
        self.wall = 0.0

    def appearance_table(self, looks: dict[str, dict | None]):
        """One per-image colour transform table for every training camera (``citymath.appearance``),
        started from the level-0 blocks' own tables (``looks``: block id -> its appearance.json or
        None), or None when the blocks trained without; BadInput for a mix of modes."""
        from citymath.appearance import AppearanceTable, merge

        modes = {None if t is None else t.get("mode") for t in looks.values()}
        if modes == {None}:
            return None
        if len(modes) > 1:
            raise BadInput(f"inputs: the level-0 blocks trained with different appearance modes "
                           f"({', '.join(sorted(str(m) for m in modes))}); refine needs one")
        init = merge([t for t in looks.values() if t is not None])
        return AppearanceTable([c.name for c in self.rays.cams], modes.pop(), init).to(self.device)

    def use_lattice(self) -> None:
        """Every field evaluated on its bake lattice from here on (``citymath.field``'s
        ``simulate_lattice``; frozen fields through its precomputed tables), and so written out."""
        for m in self.models.values():
            m.cfg = dataclasses.replace(m.cfg, simulate_lattice=True)
            m.field.cfg = m.cfg

    # -- rendering with the current MLP
    def mlp_or_mixture(self, before: bool):
        if self.lambertian:
            return None
        return "mixture" if before else self.mlp

    def mixture(self, level: int):
        """The blocks' own deferred MLPs blended by their blend weights (``citymath.composite``'s
        ``mixture_residual``), the whole cut of ``level``'s: this worker's blocks' share, summed over
        the group (non-lambertian blocks only: refine refuses a mix)."""
        from citymath.composite import mixture_residual

        g = self.group
        if g.world == 1:
            return mixture_residual([pb.model for pb in self.cuts[level]])
        return mixture_residual([pb.model for pb in self.cuts[level]], self.positions[level][g.rank],
                                lambda res: g.all_reduce(res))

    def render(self, level: int):
        """``citymath.composite.composite``'s ``render`` for ``level``'s cut: this worker's blocks
        rendered, the group's renders gathered (None in a group of one: the cut is all here)."""
        from citymath.composite import render_each

        g = self.group
        if g.world == 1:
            return None
        n_blocks = len(self.part.level_blocks(level))

        def render(o, d, t_min, jitter, early_stop, grad):
            br = render_each(self.cuts[level], o, d, t_min, jitter, early_stop, grad)
            return g.gather_renders(br, self.positions[level], n_blocks), self.mixture(level)

        return render

    def evaluate(self, tag: str, before: bool = False) -> dict:
        r = self.recipe
        mlp = self.mlp_or_mixture(before)
        res = {"tag": tag}
        ev = evaluate_cut(self.cuts[0], self.views0, mlp, r.early_stop, self.seam_boxes, self.slab,
                          device=self.device, render=self.render(0))
        res.update({f"l0_{k}": v for k, v in ev.items()})
        for l, views in self.lod_views.items():
            ev_c = evaluate_cut(self.cuts[l], views, mlp, r.early_stop, device=self.device, render=self.render(l))
            ev_f = evaluate_cut(self.cuts[0], views, mlp, r.early_stop, device=self.device, render=self.render(0))
            res[f"lod{l}_psnr"] = ev_c["psnr"]
            res[f"lod{l}_ssim"] = ev_c["ssim"]
            res[f"lod{l}_fine_psnr"] = ev_f["psnr"]
            res[f"lod{l}_gap_db"] = None if ev_c["psnr"] is None else ev_f["psnr"] - ev_c["psnr"]
        return res

    # -- phase 1: the MLP on cached blends
    @torch.no_grad()
    def blend_pool(self) -> dict[int, dict]:
        from citymath.composite import composite

        r = self.recipe
        pools = {}
        n = min(r.mlp_pool, len(self.rays))
        for l in self.levels:
            idx = torch.randperm(len(self.rays), generator=self.gen)[:n]
            rs = self.rays.take(idx)
            out = composite(self.cuts[l], rs.o.to(self.device), rs.d.to(self.device), rs.near.to(self.device), 0.0,
                            None, early_stop=r.early_stop, chunk=8192, render=self.render(l))
            pools[l] = {"diffuse": out["diffuse"], "features": out["features"], "opacity": out["opacity"],
                        "d": rs.d.float().to(self.device), "rgb": rs.rgb.to(self.device),
                        "weight": out["block_weight"], "slot": self.rays.camera_of(idx).to(self.device)}
        return pools

    def mixture_target(self, level: int, pool: dict, idx: torch.Tensor, rgb_d: torch.Tensor) -> torch.Tensor:
        """The blocks' own deferred MLPs blended by their blend weights (``citymath.composite``'s
        ``mlp="mixture"``) on pool rays ``idx``: what the independent blocks rendered."""
        residual = self.mixture(level)
        if residual is None:
            return rgb_d
        return rgb_d + residual(rgb_d, pool["features"][idx], pool["d"][idx], pool["weight"][idx])

    def phase1(self, logw) -> None:
        from citymath import losses

        r = self.recipe
        if self.mlp is None or r.mlp_steps == 0:
            return
        t0 = time.perf_counter()
        pools = self.blend_pool()
        logw({"event": "mlp_pool", "rays_per_level": {str(k): int(v["rgb"].shape[0]) for k, v in pools.items()},
              "pool_s": round(time.perf_counter() - t0, 3)})
        params = list(self.mlp.parameters())
        for p in params:
            p.requires_grad_(True)
        opt = torch.optim.Adam(params, lr=r.mlp_lr, betas=(0.9, 0.99), eps=1e-15)
        beat = Heartbeat(logw, r.mlp_steps, r.mlp_batch)
        for s in range(r.mlp_steps):
            beat(s)
            level = self.level_of_step(s + 1) if self.level_of_step(s + 1) in pools else 0
            pool = pools[level]
            n = pool["rgb"].shape[0]
            idx = torch.randint(0, n, (min(r.mlp_batch, n),), generator=self.gen).to(self.device)
            bg = (torch.rand(len(idx), 3, generator=self.gen) if r.random_background else torch.ones(len(idx), 3)).to(self.device)
            rgb_d = pool["diffuse"][idx] + (1 - pool["opacity"][idx])[:, None] * bg
            if r.mlp_target == "mixture":
                with torch.no_grad():
                    target = self.mixture_target(level, pool, idx, rgb_d)
            else:
                target = pool["rgb"][idx]  # photos are opaque: the background never shows
            lr = r.mlp_lr * (r.lr_final_factor ** (s / max(1, r.mlp_steps)))
            for g in opt.param_groups:
                g["lr"] = lr
            pred = rgb_d + self.mlp(rgb_d, pool["features"][idx], pool["d"][idx])
            if r.mlp_target == "photos" and self.appearance is not None:
                pred = self.appearance(pred, pool["slot"][idx])
            loss = losses.charbonnier(pred, target, r.charbonnier_eps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            self.group.average_grads(params)
            opt.step()
        self.phase = 1

    # -- phase 2: everything jointly
    def make_opt(self):
        r = self.recipe
        groups = [{"params": list(self.field_params.values()), "lr": r.lr, "base_lr": r.lr}]
        if self.mlp_params:
            groups.append({"params": list(self.mlp_params.values()), "lr": r.joint_mlp_lr, "base_lr": r.joint_mlp_lr})
        if self.app_params:
            groups.append({"params": list(self.app_params.values()), "lr": r.appearance_lr,
                           "base_lr": r.appearance_lr})
        groups = [gr for gr in groups if gr["params"]]
        if not groups:  # every block frozen, the MLP with them: a visit back that changed no submodel
            if r.steps:
                raise BadInput(f"frozen: every block and the MLP are frozen, nothing to train in steps {r.steps}")
            return None
        return torch.optim.Adam(groups, betas=(0.9, 0.99), eps=1e-15)

    def level_of_step(self, step: int) -> int:
        coarse = self.levels[1:]
        r = self.recipe
        if not coarse or r.coarse_fraction <= 0:
            return 0
        # deterministic schedule: the k-th coarse step falls where floor(step * frac) increments
        if math.floor(step * r.coarse_fraction) > math.floor((step - 1) * r.coarse_fraction):
            k = math.floor(step * r.coarse_fraction)
            return coarse[(k - 1) % len(coarse)]
        return 0

    def train_step(self, opt, step: int) -> float:
        from citymath import losses
        from citymath.composite import composite

        r = self.recipe
        frac = min(1.0, (step - 1) / max(1, r.steps))
        decay = r.lr_final_factor ** frac
        for group in opt.param_groups:
            group["lr"] = group["base_lr"] * decay
        level = self.level_of_step(step)
        n = min(r.rays_per_batch, len(self.rays))
        g = self.gen
        idx = torch.randint(0, len(self.rays), (n,), generator=g)
        jitter = torch.rand(n, generator=g, dtype=torch.float64)
        bg = torch.rand(n, 3, generator=g) if r.random_background else torch.ones(n, 3)
        rs = self.rays.take(idx)
        dev = self.device
        out = composite(self.cuts[level], rs.o.to(dev), rs.d.to(dev), rs.near.to(dev), bg.to(dev),
                        self.mlp_or_mixture(False), jitter=jitter.to(dev), early_stop=r.early_stop, grad=True,
                        render=self.render(level))
        rgb = out["rgb"]
        if self.appearance is not None:  # every block's rays of a photo through that photo's one transform
            rgb = self.appearance(rgb, self.rays.camera_of(idx).to(dev))
        loss = losses.charbonnier(rgb, rs.rgb.to(dev), r.charbonnier_eps)
        if self.appearance is not None and r.appearance_weight > 0:
            loss = loss + r.appearance_weight * self.appearance.penalty()
        opt.zero_grad(set_to_none=True)
        if loss.requires_grad:
            loss.backward()
        # the MLP's and the table's replicas took the same gradient; the mean keeps them equal where
        # rounding could not
        self.group.average_grads(list(self.mlp_params.values()) + list(self.app_params.values()))
        opt.step()
        lv = float(loss.detach())
        if not math.isfinite(lv):
            raise FloatingPointError(f"refine: loss is {lv} at step {step}")
        return lv

    def all_params(self) -> dict[str, torch.Tensor]:
        """What a checkpoint holds: the fields' parameters, then the shared MLP's and the per-image
        transforms'."""
        return {**self.field_params, **self.mlp_params, **self.app_params}

    def set_trainable(self, on: bool) -> None:
        for p in self.all_params().values():
            p.requires_grad_(on)


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None, log=None) -> dict:
    """Refine all submodels jointly with one shared deferred MLP (see the module doc), in this
    process or, with ``recipe.workers`` > 1, on a Ray Train group (:func:`run_group`)."""
    check_inputs(inputs, "refine", ["scene", "partition"], optional=["earlier"], prefixes=["model:"])
    if recipe.frozen and "earlier" not in inputs:
        raise BadInput(f"frozen: {', '.join(recipe.frozen)} are taken from the input earlier, which is missing")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _require_seams(Path(inputs["partition"]))
    if recipe.workers > 1:
        return run_group(recipe, inputs, out, ckpt, log)
    threads, device = configure()
    return refine(recipe, inputs, out, ckpt, log, Group.single(device), threads)


def run_group(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None, log) -> dict:
    """:func:`refine` on ``recipe.workers`` Ray Train workers (``workers.group.launch``; resources per
    worker from ``$CITYWEB_GROUP``), each owning a share of the submodels; rank 0 writes the shared
    outputs and returns the metrics. Bad input is refused here, before any worker starts."""
    from workers.partition import Partition

    check_models(Partition.load(inputs["partition"]), inputs)
    res = GroupResources.from_env()
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    log(f"refine: {recipe.workers} workers ({res.num_cpus:g} CPU, {res.num_gpus:g} GPU each)")
    # beside the output, where every worker can write (also across nodes when the group spreads)
    with tempfile.TemporaryDirectory(prefix=".refine-group-", dir=out.parent) as tmp:
        result = Path(tmp) / "result.json"
        config = {"recipe": to_dict(recipe), "inputs": {k: str(v) for k, v in inputs.items()}, "out": str(out),
                  "ckpt": ckpt, "result": str(result)}
        launch(group_main, config, recipe.workers, res, name=f"refine-{os.getpid()}-{time.time_ns()}")
        metrics = read_json(result, "refine result")
    # the workers keep quiet (Ray would forward each line twice); their evaluations, said here
    for tag, what in (("before", "before"), ("mlp_only", "after phase 1"), ("after", "after")):
        if metrics.get(tag):
            log(f"refine {what}: {metrics_line(dict(sorted(metrics[tag].items())))}")
    return metrics


def group_main(config: dict) -> None:
    """The body of each Ray Train worker of :func:`run_group`."""
    threads, _ = configure()
    g = Group.current()
    recipe = parse(Recipe, config["recipe"], "refine")
    inputs = {k: Path(v) for k, v in config["inputs"].items()}
    result = refine(recipe, inputs, Path(config["out"]), config["ckpt"], lambda s: None, g, threads)
    if g.lead:
        write_json(Path(config["result"]), result)


def refine(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None, log, group: Group,
           threads: int) -> dict:
    """The phases (module doc) on one worker of ``group``: each worker saves its own checkpoints
    (``ckpt.part``) and writes its own blocks' folders; the lead writes the log, the shared MLP and
    ``modelset.json``."""
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    g = group
    t_start = time.perf_counter()
    R = Refiner(recipe, inputs, g.device, log, g)
    digest = inputs_digest(recipe, {k: submodel_folder(v, k[len("model:"):]) for k, v in inputs.items()
                                    if k.startswith("model:")})
    if ckpt is not None and g.world > 1:
        ckpt = ckpt.part(f"worker-{g.rank}-of-{g.world}")
    opt = R.make_opt()
    resumed, results, lines = resume(R, ckpt, opt, digest)
    setup_s = time.perf_counter() - t_start
    t_last = time.perf_counter()

    def tick() -> float:
        nonlocal t_last
        now = time.perf_counter()
        R.wall += now - t_last
        t_last = now
        return R.wall

    L = Log(lines)
    if g.lead:
        L.open(out / "log.jsonl")

    def logw(obj: dict) -> None:
        L.write({"phase": R.phase, "step": R.step, "wall_s": round(tick(), 3), **obj})

    if resumed is not None:
        logw({"event": "resumed", "from_step": resumed})
    else:
        logw({"event": "start", "blocks": len(R.part.blocks), "levels": R.levels, "rays": len(R.rays),
              "eval_views": len(R.views0), "threads": threads, "device": str(g.device), "setup_s": round(setup_s, 3),
              "workers": g.world, "mlp_init": getattr(R, "mlp_source", None),
              "lod_views": {str(k): v for k, v in R.lod_info.items()}})
    if "before" not in results:
        record(R, results, "before", "before", logw, log, before=True)
    if recipe.simulate_lattice:
        R.use_lattice()
    if R.phase == 0 and R.mlp_source != "earlier":
        R.set_trainable(False)
        R.phase1(logw)
        R.phase = 1
        record(R, results, "mlp_only", "after phase 1", logw, log)
    R.phase = max(R.phase, 1)
    steps0 = R.step
    sent0 = g.bytes_sent
    loss, t_train = joint_phase(R, opt, ckpt, digest, results, L, logw, tick)
    sent = (g.bytes_sent - sent0) / max(1, R.step - steps0)
    R.set_trainable(False)
    record(R, results, "after", "after", logw, log, loss=loss, train_s=round(t_train, 3))
    write_model_set(out, R, results)
    L.close()
    # also a barrier: every worker's blocks are written when the lead returns
    peaks, sent = zip(*g.gather_objects((round(peak_rss_gb(), 3), sent)))
    b0, a0 = results["before"], results["after"]
    out_metrics = {"wall_s": round(R.wall, 3), "steps": R.step, "mlp_steps": recipe.mlp_steps,
                   "blocks": len(R.part.blocks), "levels": len(R.levels), "threads": threads, "device": str(g.device),
                   "train_rays": len(R.rays), "workers": g.world,
                   "before": b0, "mlp_only": results.get("mlp_only"), "after": a0,
                   "psnr_before": b0["l0_psnr"], "psnr_after": a0["l0_psnr"],
                   "seam_psnr_before": b0.get("l0_seam_psnr"), "seam_psnr_after": a0.get("l0_seam_psnr"),
                   "psnr_fit_before": b0.get("l0_psnr_fit"), "psnr_fit_after": a0.get("l0_psnr_fit"),
                   "seam_psnr_fit_before": b0.get("l0_seam_psnr_fit"),
                   "seam_psnr_fit_after": a0.get("l0_seam_psnr_fit"), "appearance": R.appearance is not None}
    if g.world > 1:
        out_metrics.update({PEAK_KEY: max(peaks), "worker_peaks_rss_gb": list(peaks),
                            # what each worker sends reaches every other one
                            "exchange_mb_per_step": round(sum(sent) * (g.world - 1) / 1e6, 4),
                            "worker_blocks": [sorted(b for b, w in R.owner.items() if w == r) for r in range(g.world)]})
    return out_metrics


def check_models(part, inputs: dict) -> None:
    """BadInput unless ``inputs`` holds one ``model:<id>`` per block of the partition and no other."""
    missing = [b.id for b in part.blocks if f"model:{b.id}" not in inputs]
    if missing:
        raise BadInput(f"inputs: no submodel for block(s) {', '.join(missing)} (expected 'model:<id>' "
                       f"for every block of every level; got {sorted(inputs)})")
    unknown = sorted(k for k in inputs if k.startswith("model:") and k[len("model:"):] not in
                     {b.id for b in part.blocks})
    if unknown:
        raise BadInput(f"inputs: {unknown[0]}: no such block in the partition")


def resume(R: Refiner, ckpt: Checkpointer | None, opt, digest: str) -> tuple[int | None, dict, list[dict]]:
    """(step resumed from, results so far, log lines so far) from ``ckpt``'s newest checkpoint (in a
    group: the newest step that every worker saved and can read), its state restored into ``R`` and
    ``opt``; (None, {}, []) without one."""
    g = R.group
    if g.world == 1:
        folder = None if ckpt is None else ckpt.latest()
    else:
        folder = None
        mine = set() if ckpt is None else set(ckpt.steps())
        common = set.intersection(*[set(s) for s in g.gather_objects(sorted(mine))])
        for step in sorted(common, reverse=True):
            folder = ckpt.at(step)
            if all(g.gather_objects(folder is not None)):
                break
            folder = None
    if folder is None:
        return None, {}, []
    meta, extra, lines = load_checkpoint(Path(folder), R.all_params(), [opt], CKPT_FORMAT, digest)
    R.step, R.phase, R.wall = int(meta["step"]), int(meta["phase"]), float(meta["wall_s"])
    results = meta.get("results", {})
    R.gen.set_state(extra["rng"])
    return R.step, results, lines


def record(R: Refiner, results: dict, tag: str, what: str, logw, log, before: bool = False, **line) -> None:
    """Evaluate (:meth:`Refiner.evaluate`) into ``results[tag]``, with an ``eval`` line (``line``'s
    keys added) in log.jsonl and a line for a person."""
    results[tag] = R.evaluate(tag, before=before)
    logw({"event": "eval", **line, **results[tag]})
    log(f"refine {what}: {metrics_line(dict(sorted(results[tag].items())))}")


def joint_phase(R: Refiner, opt, ckpt: Checkpointer | None, digest: str, results: dict, L: Log, logw,
                tick) -> tuple[float | None, float]:
    """Phase 2 up to ``recipe.steps``, evaluating every ``eval_every`` and saving a checkpoint (with
    ``L``'s lines) every ``ckpt_every`` steps: (mean loss since the last evaluation, None if no step
    ran; training seconds)."""
    r = R.recipe
    R.phase = 2
    R.set_trainable(True)
    loss_acc, loss_n = 0.0, 0
    t_train = 0.0
    beat = Heartbeat(logw, r.steps, r.rays_per_batch, R.step)
    while R.step < r.steps:
        t0 = time.perf_counter()
        lv = R.train_step(opt, R.step + 1)
        t_train += time.perf_counter() - t0
        R.step += 1
        loss_acc += lv
        loss_n += 1
        s = R.step
        beat(s)
        if r.eval_every and s % r.eval_every == 0 and s < r.steps:
            ev = R.evaluate(f"step_{s}")
            logw({"event": "eval", "loss": loss_acc / max(1, loss_n), **ev})
            loss_acc, loss_n = 0.0, 0
        if ckpt is not None and r.ckpt_every and s % r.ckpt_every == 0 and s < r.steps:
            tick()
            save_checkpoint(ckpt, s, R.all_params(), [opt], {"rng": R.gen.get_state()},
                            {"format": CKPT_FORMAT, "recipe_sha256": digest, "step": s, "phase": R.phase,
                             "wall_s": R.wall, "results": results}, L.lines, "refine_ckpt_")
    return (loss_acc / max(1, loss_n) if loss_n else None), t_train


def write_model_set(out: Path, R: Refiner, results: dict) -> None:
    """The output (see the module doc): ``blocks/<id>/`` submodel folders whose deferred MLP is the
    shared one, ``deferred_mlp.safetensors`` / ``.json`` and ``modelset.json``."""
    blocks_dir = out / "blocks"
    blocks_dir.mkdir(exist_ok=True)
    ids = sorted(b.id for b in R.part.blocks)
    shared = None
    if R.mlp is not None:
        if R.group.lead:
            write_mlp(out, R.mlp, {"stage": STAGE, "blocks": ids})
        shared = {"inputs": 34, "hidden": [R.mlp.layers[i].out_features for i in range(len(R.mlp.layers) - 1)],
                  "outputs": 3, "activation": "relu, sigmoid output", "view_encoding_degree": 4, "shared": True,
                  "source": "refine: the model set's deferred_mlp.json"}
    for b in R.part.blocks:
        if b.id not in R.models:
            continue  # another worker's
        m = R.models[b.id]
        if R.mlp is not None:
            m.cfg = dataclasses.replace(m.cfg, deferred_hidden=R.mlp.layers[0].out_features)
            m.deferred = copy.deepcopy(R.mlp)
        src = R.src_meta[b.id]
        line = {"event": "refined", "block": b.id, "wall_s": round(R.wall, 3), "step": R.step}
        write_submodel(blocks_dir / b.id, m, b, stage=STAGE, stage_version=VERSION,
                       metrics={"refine": results["after"], "before": src.get("metrics")},
                       recipe=key_dict(R.recipe), base=src,
                       extra={**partition_keys(b), "deferred_mlp": shared,
                              "refined_from": {"stage": src.get("stage"), "metrics": src.get("metrics")}},
                       log_lines=[line])
    if R.group.lead and R.appearance is not None:
        px = R.rays
        counts = {c.name: int(px.starts[a + 1] - px.starts[a]) for a, c in enumerate(px.cams)}
        write_json(out / APPEARANCE_FILE, R.appearance.to_json(counts))
    if R.group.lead:
        write_json(out / "modelset.json", {"format": MODEL_SET_FORMAT, "blocks": ids, "levels": R.levels,
                                           "shared_mlp": R.mlp is not None, "recipe": key_dict(R.recipe)})


@torch.no_grad()
def embed_mlp(wide, narrow) -> None:
    """Make ``wide`` (a DeferredMLP with at least ``narrow``'s hidden width and as many layers)
    compute exactly ``narrow``'s function: ``narrow``'s weights in its first units, the extra units'
    incoming weights left as initialized (so they can learn) and their outgoing weights zero.

    Example: narrow 34 -> 16 -> 16 -> 3 into wide 34 -> 64 -> 64 -> 3: layer 0 rows 0..15 copied,
    layer 1 [0:16, 0:16] copied and columns 16..63 zero, layer 2 [:, 0:16] copied, [:, 16:] zero."""
    if len(wide.layers) != len(narrow.layers):
        raise ValueError(f"embed_mlp: {len(narrow.layers)} layers into {len(wide.layers)}")
    for k, (a, b) in enumerate(zip(wide.layers, narrow.layers)):
        o, i = b.weight.shape
        if k > 0:
            a.weight[:, i:] = 0.0
        a.weight[:o, :i] = b.weight
        a.bias[:o] = b.bias


def load_mlp(mlp, folder: Path) -> None:
    """``mlp`` takes the weights of the shared MLP a model set holds (``deferred_mlp.safetensors``,
    :func:`write_mlp`); BadInput naming the file when there is none or another architecture."""
    from safetensors.torch import load_file

    path = Path(folder) / "deferred_mlp.safetensors"
    try:
        mlp.load_state_dict(load_file(str(path)))
    except (OSError, RuntimeError) as e:
        raise BadInput(f"{path}: not this refinement's MLP ({' '.join(str(e).split())[:160]})") from None


def write_mlp(out: Path, mlp, extra: dict | None = None) -> None:
    save_tensors(Path(out) / "deferred_mlp.safetensors",
                 {k: v.detach().cpu().contiguous() for k, v in mlp.state_dict().items()}, {"format": MLP_FORMAT})
    hidden = [layer.out_features for layer in mlp.layers[:-1]]
    write_json(Path(out) / "deferred_mlp.json", {
        "format": MLP_FORMAT, "inputs": 34, "hidden": hidden, "outputs": 3,
        "activation": "relu, sigmoid output; rgb = rgb_diffuse + mlp(rgb_diffuse, features, encode(dir))",
        "layout": "MERF scene_params.json: {i}_weights [in][out] (y = x W + b), {i}_bias",
        **mlp.export_weights(), **(extra or {})})


# ---------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m workers.refine", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Joint refinement of every submodel with one shared deferred MLP, without Ray.",
        epilog="recipe keys (YAML mapping, optionally under a 'refine' key):\n" + describe(Recipe, "  "))
    ap.add_argument("--scene", required=True, type=Path, help="scene folder (workers.ingest)")
    ap.add_argument("--partition", required=True, type=Path, help="partition folder (workers.partition)")
    ap.add_argument("--model", action="append", default=[], metavar="ID=FOLDER",
                    help="submodel folder of block ID (every block of every level)")
    ap.add_argument("--models", type=Path, help="a folder holding <id>/ submodel folders (instead of --model)")
    ap.add_argument("--out", required=True, type=Path, help="output model-set folder (created; must be empty)")
    add_recipe_args(ap, "refine")
    ap.add_argument("--ckpt", type=Path, help="checkpoint folder: resume from its latest checkpoint, save to it")
    args = ap.parse_args(argv)

    def body() -> dict:
        recipe = load_recipe(Recipe, args.recipe, args.set, section="refine")
        models = parse_models(args.model, "--model", args.models)
        inputs = {"scene": args.scene, "partition": args.partition, **{f"model:{k}": v for k, v in models.items()}}
        ck = FolderCheckpointer(args.ckpt) if args.ckpt else None
        return run(recipe, inputs, empty_output(args.out), ck)

    return cli_result(body)


if __name__ == "__main__":
    sys.exit(main())
