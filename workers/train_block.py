"""Stage ``train_block``: one block's MERF submodel, trained on the block's rays (docs/design.md §7.1, §6).

Inputs: ``data``, the block's gathered data (the ``gather`` stage, ``workers.blockdata``: all that
trains the block, so this stage's cache key follows it), or, standalone, the ``scene``
(workers.ingest) and ``partition`` (workers.partition) folders to gather it from; the block id in
``recipe.block`` (or the ``block_id`` argument of :func:`run`). Output, the submodel folder:

- ``model.safetensors``: weights only (field, deferred MLP, occupancy grid), for bake/refine/distill;
- ``model.json``: architecture (``citymath.field.FieldConfig``), block id, local frame (float64
  centre, scale), value ranges, plane axes, sampling step, occupancy grid, final metrics;
- ``log.jsonl``: one line per evaluation (``step, wall_s, loss, psnr, ssim, lpips`` plus throughput),
  and ``event`` lines (e.g. LPIPS unavailable, resumed).

Training, in the block-local frame ``local = (world - center) * scale`` (float64 subtraction first):
every training ray of the block (its mask pixels of its cameras) is explained whole: the block's
cell in detail, the rest of the ray in the contracted far field. Each ray starts at its camera's near
bound (0.8 x the distance of the nearest sparse point the camera sees: no floaters in front of the
lens). Samples are placed at a constant contracted step (``citymath.sampling``), kept where an
occupancy grid says so and cut where the transmittance falls below ``early_stop`` (a no-grad pass).

The occupancy grid starts from a **geometry prior from the sparse points**: the slab between the
ground (scene ``ground_z``) and a height field of the points (max-filtered over ``prior_radius``,
plus ``prior_margin``), the dilated points themselves and the sky shell at infinity. No cell outside
the prior is ever occupied (the air above the roofs cannot fill with floaters). Inside it, the grid
keeps a decaying maximum of the densities seen by the training samples and by random probes of prior
cells; after ``prior_until`` of the steps only cells the field fills stay occupied.

Losses (weights in the recipe): Charbonnier on RGB, distortion, sparsity on random points of
occupied cells, accumulation entropy, and sparse depth from the SfM points projected into the
training views (visibility by a z-buffer and by the points' height field: a building in between
hides a point). Adam with an exponential learning-rate decay, coarse-to-fine hash levels.
Evaluation every ``eval_every`` steps on the block's own pixels of the held-out views (the
partition's masks of the block's eval cameras): PSNR, SSIM, LPIPS (AlexNet, ``citymath.metrics``),
each line with step, wall time and process CPU time.

Warm start (optional input ``warm``: an earlier submodel of the block, same local frame and field
architecture): the field starts from its weights, every hash level from the first step; the prior,
the occupancy grid and Adam start afresh (docs/design.md §2.7). With input ``warm_data`` too (the
data that submodel trained on) the photos it never saw, new or re-shot (``blockdata.fresh_cameras``),
fill ``fresh_share`` of each batch (the orchestrator's warm form sets it to ``warm_fresh_share``)
and the rest is drawn over all the block's rays: the few photos of what changed are not outvoted
by the many that trained the earlier submodel, which are replayed so that what did not change is
kept.

Checkpoints (``ckpt.save`` every ``ckpt_every`` steps; one ``state.safetensors`` with the model's
state dict, Adam state, occupancy grid, RNG states, step, wall time, and the log so far) make a
resumed run continue exactly: with one thread on the CPU the resumed parameters are bit-identical to
an uninterrupted run's. A checkpoint that does not match the recipe or is damaged is refused with a
``BadInput`` naming the file.

Threads: the environment decides (``OMP_NUM_THREADS``, set by Ray from ``num_cpus``; else all the
CPUs this process may use); CUDA is used when present. Resources never enter the recipe.

What the training stages share lives in ``workers.submodel`` (the submodel folder, checkpoint
files, the log, the set-up), ``workers.rays`` (masks, near bounds, sparse-depth targets) and
``workers.blockdata`` (a block's rays, held-out views and geometry prior); later
stages load this stage's folder with ``workers.submodel.load_submodel``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from workers.common import (BadInput, Checkpointer, FolderCheckpointer, add_recipe_args, check_inputs, cli_result,
                            describe, doc, empty_output, load_recipe, need, num, to_dict, write_json)
from workers.blockdata import BlockData, BlockInfo, EvalView, Rays, fresh_cameras, gather, recipe_fields
from workers.rays import check_cache
from workers.submodel import (APPEARANCE_FILE, Heartbeat, Log, adam_tensors, configure, level_schedule, load_block_model,
                              lr_schedule,
                              read_log, read_state, recipe_digest, restore_adam, save_state, write_submodel)

STAGE = "train_block"
VERSION = 2
CKPT_FORMAT = "cityweb.train_block.ckpt/1"


# --------------------------------------------------------------------------------------------- recipe


@dataclass(frozen=True)
class Recipe:
    """Per-block training. Defaults: the CPU demo (toycity, ~3 min per block on one thread).

    City-on-Web's interlevel loss (weight 1.0) belongs to proposal-network sampling; this stage samples
    with an occupancy grid (seeded from the sparse points), so there is no interlevel term."""

    block: str = doc("block id to train (filled in per task by the orchestrator)", "")
    # representation (docs/design.md §6.1; paper scale in configs/campus.yaml)
    grid_resolution: int = doc("S: resolution of the baked sparse 3D grid over contracted [-2, 2]^3; "
                               "also the finest level of its hash encoding", 128)
    triplane_resolution: int = doc("T: resolution of the three baked planes (0: no planes); also the "
                                   "finest level of their hash encodings", 512)
    grid_levels: int = doc("hash levels of the 3D grid encoding", 8)
    grid_log2_hashmap_size: int = doc("log2 entries per level of the 3D hash table", 15)
    grid_base_resolution: int = doc("coarsest level resolution of the 3D encoding", 16)
    plane_levels: int = doc("hash levels of each plane encoding", 8)
    plane_log2_hashmap_size: int = doc("log2 entries per level of each plane's hash table", 15)
    plane_base_resolution: int = doc("coarsest level resolution of the plane encodings", 32)
    hash_features: int = doc("features per hash level", 2)
    mlp_width: int = doc("hidden width of the decoder MLPs (hash features -> 8 channels)", 32)
    mlp_layers: int = doc("hidden layers of each decoder MLP", 1)
    lambertian: bool = doc("no specular features and no deferred MLP (diffuse colour only)", False)
    quantize: bool = doc("simulate 8-bit storage (sigmoid, straight-through rounding, value range)", True)
    simulate_lattice: bool = doc("evaluate grid and planes only on their bake lattices (S^3 voxel and "
                                 "T^2 texel centres) and interpolate, as MERF trains (8x/4x encoder cost)",
                                 False)
    # sampling
    samples: int = doc("sampling steps per contracted cube edge: the contracted step is 4 / samples", 256)
    occupancy_resolution: int = doc("cells per axis of the occupancy grid over contracted [-2, 2]^3", 128)
    occupancy_threshold: float = doc("a cell is occupied when density x (world length of one step there) "
                                     "exceeds this", 0.01)
    occupancy_every: int = doc("steps between decays of the occupancy density estimate", 16)
    occupancy_decay: float = doc("decay of the occupancy density estimate per update", 0.9)
    occupancy_probe: int = doc("prior cells probed per update (the field's density at a random point in "
                               "each), so that cells the field fills come back", 32768)
    prior_until: float = doc("fraction of the steps during which every prior cell stays occupied (a cell "
                             "dropped later comes back only through the probes)", 0.6)
    prior_margin: float = doc("margin above the points' height field and below the ground, in "
                              "occupancy cells of the core cube", 2.0)
    prior_radius: float = doc("horizontal radius of the height field's max filter, in occupancy cells "
                              "of the core cube", 3.0)
    early_stop: float = doc("drop samples whose transmittance is below this (found by a no-grad pass)", 1e-4)
    # optimization
    steps: int = doc("training steps", 600)
    rays_per_batch: int = doc("rays per step", 2048)
    lr: float = doc("initial Adam learning rate", 1e-2)
    lr_final: float = doc("final learning rate (exponential decay from lr)", 1e-3)
    lr_warmup: int = doc("steps of linear warm-up from lr / 10", 20)
    coarse_to_fine: float = doc("fraction of the steps over which hash levels grow from a quarter to all",
                                0.3)
    random_background: bool = doc("composite on a random background colour per ray (forces opacity)", True)
    # losses (City-on-Web values unless noted)
    charbonnier_eps: float = doc("Charbonnier epsilon of the RGB loss", 5e-3)
    distortion_weight: float = doc("weight of the distortion loss", 0.01)
    sparsity_weight: float = doc("weight of the sparsity loss on random points of occupied cells (the opacity "
                                 "of one core-cube step there)", 0.02)
    sparsity_points: int = doc("random points per step for the sparsity loss", 4096)
    accumulation_weight: float = doc("weight of the accumulation (opacity) entropy loss", 0.05)
    depth_weight: float = doc("weight of the sparse-point depth loss", 0.1)
    depth_window: float = doc("window of the depth loss along the ray, in sampling steps", 2.0)
    # per-image appearance (docs/design.md §6.9)
    appearance: Literal["none", "gain", "affine"] = doc(
        "per-image colour transform of the rendered colour, training only (citymath.appearance): none, "
        "gain (per-channel gain and offset: exposure and white balance) or affine (3 x 4)", "none")
    appearance_weight: float = doc("weight of the pull of every image's transform towards identity "
                                   "(mean squared deviation of its 3 x 4 entries)", 0.01)
    appearance_lr: float = doc("Adam learning rate of the transforms (decays with lr)", 2e-3)
    # evaluation and checkpoints
    eval_every: int = doc("steps between evaluations on the held-out views (0: only at the end)", 200)
    eval_max_views: int = doc("held-out views used per evaluation (0: all)", 0)
    lpips: bool = doc("compute LPIPS (AlexNet) at evaluations", True)
    ckpt_every: int = doc("steps between checkpoints (0: none)", 200)
    pixel_cache_mb: float = doc("host memory for the stage's training pixels (7 bytes each: index and "
                                "colour; rays are built per batch): with more pixels, a uniform random "
                                "subset that fits (seeded); must hold one batch", 4096.0)
    seed: int = doc("random seed (rays, jitter, backgrounds, initialization)", 0)
    # a city that changes (docs/design.md §2.7): how the orchestrator builds the graph, not what a
    # node computes (a warm-started node has the earlier submodel as input warm and warm_steps as steps)
    warm_start: bool = doc("a block whose data changed since the newest run of this config trains from "
                           "that run's submodel of it (input warm), for warm_steps steps; a block whose "
                           "data did not change is a cache hit either way", False, key=False)
    warm_steps: int = doc("steps of a warm-started block (all hash levels from the start)", 300, key=False)
    warm_fresh_share: float = doc("share of each batch of a warm-started block drawn from its fresh photos "
                                  "(new or re-shot since the earlier submodel); the rest is uniform over all "
                                  "its rays, the earlier photos replayed. The warm form's fresh_share", 0.5,
                                  key=False)
    fresh_share: float = doc("share of each batch drawn from the fresh photos, those the data of input "
                             "warm_data lacks (only with inputs warm and warm_data); the orchestrator sets "
                             "it to warm_fresh_share in a warm start. 0: uniform", 0.0)

    def validate(self) -> None:
        check_cache(self, self.rays_per_batch, "rays_per_batch")
        need(self, self.steps >= 1, "steps", "at least 1")
        need(self, self.warm_steps >= 1, "warm_steps", "at least 1")
        need(self, 0 <= self.warm_fresh_share <= 1, "warm_fresh_share", "a share in [0, 1]")
        need(self, 0 <= self.fresh_share <= 1, "fresh_share", "a share in [0, 1]")
        need(self, self.rays_per_batch >= 1, "rays_per_batch", "at least 1")
        need(self, self.samples >= 8, "samples", "at least 8")
        need(self, self.grid_resolution >= 2, "grid_resolution", "at least 2")
        need(self, self.triplane_resolution == 0 or self.triplane_resolution >= 2, "triplane_resolution", "0 or >= 2")
        need(self, self.occupancy_resolution >= 4 and self.occupancy_resolution % 2 == 0, "occupancy_resolution",
             "an even number >= 4")
        need(self, 0 < self.occupancy_decay <= 1, "occupancy_decay", "a factor in (0, 1]")
        need(self, self.occupancy_every >= 1, "occupancy_every", "at least 1")
        need(self, 0 <= self.prior_until <= 1, "prior_until", "a fraction in [0, 1]")
        need(self, 0 <= self.coarse_to_fine <= 1, "coarse_to_fine", "a fraction in [0, 1]")
        need(self, self.lr > 0 and self.lr_final > 0, "lr", "positive learning rates")
        need(self, 1 <= self.grid_log2_hashmap_size <= 24, "grid_log2_hashmap_size", "1..24")
        need(self, 1 <= self.plane_log2_hashmap_size <= 24, "plane_log2_hashmap_size", "1..24")
        need(self, self.eval_every >= 0, "eval_every", ">= 0")
        need(self, self.ckpt_every >= 0, "ckpt_every", ">= 0")
        need(self, self.depth_window > 0, "depth_window", "> 0")
        need(self, self.charbonnier_eps > 0, "charbonnier_eps", "> 0")
        need(self, self.appearance_weight >= 0, "appearance_weight", ">= 0")
        need(self, self.appearance_lr > 0, "appearance_lr", "> 0")

    def field_config(self):
        from citymath.field import FieldConfig

        return FieldConfig(
            grid_resolution=self.grid_resolution, triplane_resolution=self.triplane_resolution,
            grid_levels=self.grid_levels, grid_log2_hashmap_size=self.grid_log2_hashmap_size,
            grid_base_resolution=self.grid_base_resolution, plane_levels=self.plane_levels,
            plane_log2_hashmap_size=self.plane_log2_hashmap_size, plane_base_resolution=self.plane_base_resolution,
            n_features=self.hash_features, mlp_width=self.mlp_width, mlp_layers=self.mlp_layers,
            lambertian=self.lambertian, simulate_lattice=self.simulate_lattice, quantize=self.quantize)

    @property
    def step_size(self) -> float:
        return 4.0 / self.samples


# ------------------------------------------------------------------------------------ the trainer


class Trainer:
    def __init__(self, recipe: Recipe, info: BlockInfo, rays: Rays, evals: list[EvalView], prior: torch.Tensor,
                 device: torch.device, log=print, warm: bool = False, fresh: list[int] = ()):
        from citymath.field import SubModel

        self.recipe = recipe
        self.info = info
        self.warm = warm  # starts from an earlier submodel: every hash level from the first step
        self.device = device
        self.log = log
        seed = (recipe.seed * 1_000_003 + zlib.crc32(info.id.encode())) % (2 ** 63)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        meta = {"block": info.id, "center": [float(v) for v in info.center], "scale": info.scale}
        self.model = SubModel(recipe.field_config(), recipe.occupancy_resolution, recipe.step_size,
                              recipe.occupancy_threshold, meta=meta).to(device)
        prior = prior.to(device)
        self.model.occupancy.set_prior(prior, prior)
        self.prior = prior
        self.rays = rays
        self.evals = evals
        # the rays of the photos the earlier submodel never saw (a warm start's fresh cameras): their
        # ranges in the pixel array, drawn at fresh_share of each batch (docs/design.md §2.7)
        st = rays.pixels.starts
        self.fresh_lo = torch.tensor([int(st[k]) for k in fresh], dtype=torch.int64)
        self.fresh_n = torch.tensor([int(st[k + 1] - st[k]) for k in fresh], dtype=torch.int64)
        self.fresh_ends = torch.cumsum(self.fresh_n, 0)
        params = [p for p in self.model.parameters() if p.requires_grad]
        groups = [{"params": params, "lr_scale": 1.0}]
        self.appearance = None
        if recipe.appearance != "none":
            from citymath.appearance import AppearanceTable

            self.appearance = AppearanceTable([c.name for c in rays.pixels.cams], recipe.appearance).to(device)
            groups.append({"params": list(self.appearance.parameters()), "lr_scale": recipe.appearance_lr / recipe.lr})
        self.opt = torch.optim.Adam(groups, lr=recipe.lr, betas=(0.9, 0.99), eps=1e-15)
        self.step = 0
        self.wall = 0.0
        self.cpu = 0.0
        self.events = Log()
        self.lpips_model = None
        self.lpips_note = None
        self.loss_acc = 0.0
        self.loss_n = 0
        self.stats = {"rays": 0, "samples": 0, "candidates": 0, "train_s": 0.0, "train_wall_s": 0.0}

    # -- schedules (functions of the step only, so a resumed run follows them exactly)
    def lr_at(self, step: int) -> float:
        r = self.recipe
        return lr_schedule(step, r.steps, r.lr, r.lr_final, r.lr_warmup)

    def level_fraction(self, step: int) -> float:
        r = self.recipe
        return 1.0 if self.warm else level_schedule(step, r.steps, r.coarse_to_fine)

    def start_from(self, folder: Path) -> None:
        """The field's weights from an earlier submodel of this block (its frame and architecture
        checked; BadInput otherwise). The occupancy grid keeps this data's prior: the earlier
        grid knew the block as it was."""
        earlier = load_block_model(folder, self.info, "warm", self.device)
        if earlier.cfg != self.model.cfg:
            raise BadInput(f"{Path(folder) / 'model.json'}: another field architecture than the recipe's (input warm)")
        self.model.load_state_dict(earlier.state_dict())

    # -- one step
    def train_step(self) -> float:
        from citymath import losses

        r = self.recipe
        m = self.model
        step = self.step + 1
        occ = m.occupancy
        if occ.use_seed and step > r.prior_until * r.steps:
            occ.stop_seed()
        m.field.set_level_fraction(self.level_fraction(step))
        for g in self.opt.param_groups:
            g["lr"] = self.lr_at(step) * g["lr_scale"]
        n = r.rays_per_batch
        g = self.gen
        idx = self.draw(n)
        jitter = torch.rand(n, generator=g, dtype=torch.float64)
        bg = torch.rand(n, 3, generator=g) if r.random_background else torch.ones(n, 3)
        sp = occ.random_points(r.sparsity_points, g) if r.sparsity_weight > 0 and r.sparsity_points > 0 else None
        dev = self.device
        b = self.rays.batch(idx)
        out = m.render_rays(b.origins.to(dev), b.dirs.to(dev), background=bg.to(dev), jitter=jitter.to(dev),
                            early_stop=r.early_stop, t_min=b.t_min.to(dev))
        smp = out["samples"]
        w = out["weights"]
        rgb = out["rgb"]
        if self.appearance is not None:  # the photo's exposure and white balance; never baked
            rgb = self.appearance(rgb, b.slot.to(dev))
        loss = losses.charbonnier(rgb, b.rgb.to(dev), r.charbonnier_eps)
        if self.appearance is not None and r.appearance_weight > 0:
            loss = loss + r.appearance_weight * self.appearance.penalty()
        if r.distortion_weight > 0:
            loss = loss + r.distortion_weight * losses.distortion(w, smp.s0, smp.s1, smp.ray_indices, n)
        if r.accumulation_weight > 0:
            loss = loss + r.accumulation_weight * losses.accumulation_entropy(out["opacity"])
        if r.depth_weight > 0:
            s_mid = 0.5 * (smp.s0 + smp.s1)
            loss = loss + r.depth_weight * losses.sparse_depth(w, s_mid, smp.ray_indices, out["opacity"],
                                                               b.depth_s.to(dev),
                                                               r.depth_window * r.step_size)
        if sp is not None:
            sp = sp.to(dev)
            sig = m.field.density(sp)
            loss = loss + r.sparsity_weight * losses.sparsity(sig, r.step_size)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        # occupancy: decaying maximum of the densities the samples saw
        refresh = step % r.occupancy_every == 0
        occ.update(smp.positions, out["sigma"].detach(), r.occupancy_decay if refresh else 1.0, refresh=False)
        if refresh:
            if r.occupancy_probe > 0:
                with torch.no_grad():
                    pp = self.probe_points(r.occupancy_probe)
                    occ.update(pp, m.field.density(pp), 1.0, refresh=False)
            occ.refresh()
        self.step = step
        self.stats["rays"] += n
        self.stats["samples"] += len(smp)
        self.stats["candidates"] += smp.n_candidates
        lv = float(loss.detach())
        if not math.isfinite(lv):
            raise FloatingPointError(f"block {self.info.id}: loss is {lv} at step {step}")
        return lv

    def draw(self, n: int) -> torch.Tensor:
        """n ray indices: uniform over the block's rays; with fresh cameras (a warm start on new
        photos) the first ``round(fresh_share * n)`` uniform over the fresh cameras' rays
        instead, so the few photos of what changed are not outvoted by the many that trained the
        earlier submodel."""
        idx = torch.randint(0, len(self.rays), (n,), generator=self.gen)
        k = round(self.recipe.fresh_share * n) if self.warm else 0
        if k and len(self.fresh_ends) and int(self.fresh_ends[-1]):
            u = torch.randint(0, int(self.fresh_ends[-1]), (k,), generator=self.gen)
            cam = torch.searchsorted(self.fresh_ends, u, right=True)
            idx[:k] = self.fresh_lo[cam] + u - (self.fresh_ends[cam] - self.fresh_n[cam])
        return idx

    def probe_points(self, n: int) -> torch.Tensor:
        """n random points, each in a random cell of the prior (jittered within the cell)."""
        occ = self.model.occupancy
        if self._prior_cells is None:
            self._prior_cells = torch.nonzero(self.prior.view(-1).cpu()).view(-1)
        cells = self._prior_cells
        r = occ.resolution
        pick = cells[torch.randint(0, cells.numel(), (n,), generator=self.gen)]
        ijk = torch.stack([pick // (r * r), (pick // r) % r, pick % r], dim=-1).float()
        ijk = ijk + torch.rand(n, 3, generator=self.gen)
        return (ijk * (4.0 / r) - 2.0).to(self.device)

    _prior_cells = None

    # -- evaluation
    @torch.no_grad()
    def evaluate(self) -> dict:
        from citymath.appearance import cross_fit
        from citymath.metrics import load_lpips, masked_crop, mse_to_psnr, psnr, ssim

        r = self.recipe
        m = self.model
        views = self.evals if r.eval_max_views <= 0 else self.evals[: r.eval_max_views]
        if not views:
            return {"psnr": None, "psnr_fit": None, "ssim": None, "lpips": None, "eval_views": 0}
        if r.lpips and self.lpips_model is None and self.lpips_note is None:
            self.lpips_model, msg = load_lpips(self.device)
            if self.lpips_model is None:
                self.lpips_note = msg
                self.event({"event": "lpips_unavailable", "reason": msg})
        ps, pf, ss, ls = [], [], [], []
        se, npx = 0.0, 0
        for v in views:
            o, d, t_min = v.local_rays()
            outr = m.render_rays(o.to(self.device), d.to(self.device), background=1.0,
                                 early_stop=r.early_stop, chunk=2048, t_min=t_min.to(self.device))
            pred_px = outr["rgb"].clamp(0, 1).cpu()
            pred = v.image.clone()
            pred[v.mask] = pred_px
            ps.append(psnr(pred, v.image, v.mask))
            pf.append(psnr(cross_fit(pred, v.image, v.mask), v.image, v.mask))
            se += float(((pred_px - v.image[v.mask]) ** 2).sum())
            npx += int(v.mask.sum()) * 3
            rs, cs = masked_crop(v.mask, 64)
            crop_p, crop_g, crop_m = pred[rs, cs], v.image[rs, cs], v.mask[rs, cs]
            ss.append(ssim(crop_p, crop_g, crop_m))
            if self.lpips_model is not None and min(crop_m.shape) >= 32:
                ls.append(float(self.lpips_model(crop_p, crop_g, crop_m)))
        return {"psnr": float(np.mean(ps)), "psnr_fit": float(np.mean(pf)), "psnr_pooled": mse_to_psnr(se / max(npx, 1)),
                "ssim": float(np.mean(ss)), "lpips": float(np.mean(ls)) if ls else None,
                "eval_views": len(views), "eval_pixels": npx // 3}

    def event(self, obj: dict) -> None:
        self.events.write({"step": self.step, "wall_s": round(self.wall, 3), "cpu_s": round(self.cpu, 3), **obj})

    # -- checkpoints
    def state_tensors(self) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
        t = {f"model.{k}": v.detach().cpu().contiguous() for k, v in self.model.state_dict().items()}
        t.update(adam_tensors(self.opt, self.param_names(), "optim."))
        if self.appearance is not None:
            t.update({f"appearance.{k}": v.detach().cpu().contiguous() for k, v in self.appearance.state_dict().items()})
        for k, v in self.model.occupancy.state_dict().items():
            t[f"occupancy.{k}"] = v.cpu().contiguous()
        t["rng.torch"] = self.gen.get_state().contiguous()
        t["rng.global"] = torch.get_rng_state().contiguous()
        meta = {"format": CKPT_FORMAT, "step": str(self.step), "wall_s": repr(self.wall), "cpu_s": repr(self.cpu),
                "recipe_sha256": recipe_digest(self.recipe), "block": self.info.id,
                "stats": json.dumps(self.stats), "loss_acc": repr(self.loss_acc), "loss_n": str(self.loss_n)}
        return t, meta

    def param_names(self) -> dict[int, str]:
        names = {id(p): n for n, p in self.model.named_parameters()}
        if self.appearance is not None:
            names.update({id(p): f"appearance.{n}" for n, p in self.appearance.named_parameters()})
        return names

    def save_checkpoint(self, ckpt: Checkpointer) -> None:
        t, meta = self.state_tensors()
        save_state(ckpt, self.step, t, meta, self.events.lines, "train_block_ckpt_")

    def load_checkpoint(self, folder: Path) -> None:
        path, meta, tensors = read_state(folder, CKPT_FORMAT)
        if meta.get("recipe_sha256") != recipe_digest(self.recipe) or meta.get("block") != self.info.id:
            raise BadInput(f"{path}: checkpoint was written for another recipe or block "
                           f"(block {meta.get('block')!r}, recipe {str(meta.get('recipe_sha256'))[:12]}), "
                           f"expected block {self.info.id!r}, recipe {recipe_digest(self.recipe)[:12]}")
        try:
            step = int(meta["step"])
            wall = float(meta["wall_s"])
            self.cpu = float(meta.get("cpu_s", "0"))
            sd = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
            own = self.model.state_dict()
            missing = sorted(set(own) - set(sd))
            if missing:
                raise BadInput(f"{path}: checkpoint lacks tensor model.{missing[0]}")
            for k, v in own.items():
                if tuple(sd[k].shape) != tuple(v.shape) or sd[k].dtype != v.dtype:
                    raise BadInput(f"{path}: tensor model.{k} is {sd[k].dtype} {tuple(sd[k].shape)}, expected "
                                   f"{v.dtype} {tuple(v.shape)}")
            restore_adam(self.opt, self.param_names(), tensors, "optim.", path)
            if self.appearance is not None:
                ap = {k[len("appearance."):]: v for k, v in tensors.items() if k.startswith("appearance.")}
                self.appearance.load_state_dict(ap)
            occ_sd = {k[len("occupancy."):]: v for k, v in tensors.items() if k.startswith("occupancy.")}
            self.model.load_state_dict(sd)
            self.model.occupancy.load_state_dict(occ_sd)
            self.gen.set_state(tensors["rng.torch"])
            torch.set_rng_state(tensors["rng.global"])
            self.stats = json.loads(meta.get("stats", "{}")) or self.stats
            self.loss_acc = float(meta.get("loss_acc", "0"))
            self.loss_n = int(meta.get("loss_n", "0"))
        except BadInput:
            raise
        except (KeyError, ValueError, RuntimeError, TypeError, json.JSONDecodeError) as e:
            raise BadInput(f"{path}: damaged checkpoint ({type(e).__name__}: {e})") from None
        self.step, self.wall = step, wall
        self.events = Log(read_log(folder))
        self.model.occupancy.set_limit(self.prior)


# ---------------------------------------------------------------------------------------------- run


def load_data(recipe: Recipe, inputs: dict[str, Path], log=print) -> BlockData:
    """The block's data: input ``data``, a gathered folder (the ``gather`` stage, which the
    orchestrator runs so that this stage's key follows the block's data alone), or gathered here from
    inputs ``scene`` and ``partition`` (standalone). The same data either way, bit for bit."""
    if "data" in inputs:
        check_inputs(inputs, "train_block", ["data"], optional=["warm", "warm_data"])
        data = BlockData.load(Path(inputs["data"]))
        if data.info.id != recipe.block:
            raise BadInput(f"{Path(inputs['data'])}: data of block {data.info.id!r}, expected {recipe.block!r}")
        want = recipe_fields(recipe)
        diff = [f"{k} {data.recipe.get(k)!r} (recipe: {v!r})" for k, v in want.items() if data.recipe.get(k) != v]
        if diff:
            raise BadInput(f"{Path(inputs['data'])}: gathered with another recipe: {', '.join(diff)}")
        return data
    check_inputs(inputs, "train_block", ["scene", "partition"], optional=["warm", "warm_data"])
    return gather(Path(inputs["scene"]), Path(inputs["partition"]), recipe.block, recipe, log)


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None,
        block_id: str | None = None, log=None) -> dict:
    """Train one block (see the module doc). Returns the final metrics."""
    if block_id is not None:
        if recipe.block and recipe.block != block_id:
            raise BadInput(f"block: recipe names {recipe.block!r} but run was asked for {block_id!r}")
        recipe = dataclasses.replace(recipe, block=block_id)
    if not recipe.block:
        raise BadInput("block: required (the id of the block to train)")
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    t_start = time.perf_counter()
    data = load_data(recipe, inputs, log)
    # the photos the earlier submodel never saw, drawn at fresh_share (docs/design.md §2.7)
    fresh = []
    if "warm" in inputs and "warm_data" in inputs:
        before = BlockData.load(Path(inputs["warm_data"]))
        if before.info.id != data.info.id:
            raise BadInput(f"{Path(inputs['warm_data'])}: data of block {before.info.id!r}, expected {data.info.id!r} "
                           "(input warm_data)")
        fresh = fresh_cameras(data, before)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    threads, device = configure()
    info, rays, evals = data.info, data.rays, data.evals
    trainer = Trainer(recipe, info, rays, evals, data.prior, device, log, warm="warm" in inputs, fresh=fresh)
    resumed = False
    if ckpt is not None:
        latest = ckpt.latest()
        if latest is not None:
            trainer.load_checkpoint(Path(latest))
            resumed = True
    if "warm" in inputs and not resumed:
        trainer.start_from(Path(inputs["warm"]))
    setup_s = time.perf_counter() - t_start
    with trainer.events.open(out / "log.jsonl"):
        if resumed:
            trainer.event({"event": "resumed", "from_step": trainer.step})
        else:
            trainer.event({"event": "start", "block": info.id, "rays": len(rays), "eval_views": len(evals),
                           "warm": trainer.warm, "fresh_photos": [rays.pixels.cams[k].name for k in fresh],
                           "threads": threads, "device": str(device), "setup_s": round(setup_s, 3),
                           "prior_occupied": float(trainer.prior.float().mean())})
        r = recipe
        last_eval = None
        t_last, c_last = time.perf_counter(), time.process_time()

        def tick() -> None:
            nonlocal t_last, c_last
            now, cnow = time.perf_counter(), time.process_time()
            trainer.wall += now - t_last
            trainer.cpu += cnow - c_last
            t_last, c_last = now, cnow

        beat = Heartbeat(trainer.event, r.steps, r.rays_per_batch, trainer.step)
        while trainer.step < r.steps:
            t0, w0 = time.process_time(), time.perf_counter()
            lv = trainer.train_step()
            trainer.stats["train_s"] += time.process_time() - t0
            trainer.stats["train_wall_s"] = trainer.stats.get("train_wall_s", 0.0) + time.perf_counter() - w0
            trainer.loss_acc += lv
            trainer.loss_n += 1
            tick()
            s = trainer.step
            beat(s)
            if (r.eval_every and s % r.eval_every == 0) or s == r.steps:
                ev = trainer.evaluate()
                tick()
                st = trainer.stats
                line = {"loss": trainer.loss_acc / max(1, trainer.loss_n), **ev,
                        "rays_per_s": st["rays"] / max(st.get("train_wall_s", 0.0), 1e-9),
                        "samples_per_s": st["samples"] / max(st.get("train_wall_s", 0.0), 1e-9),
                        "rays_per_cpu_s": st["rays"] / max(st["train_s"], 1e-9),
                        "samples_per_cpu_s": st["samples"] / max(st["train_s"], 1e-9),
                        "samples_per_ray": st["samples"] / max(st["rays"], 1),
                        "candidates_per_ray": st["candidates"] / max(st["rays"], 1),
                        "occupied": trainer.model.occupancy.fraction_occupied(),
                        "lr": trainer.lr_at(s)}
                trainer.event(line)
                log(f"block {info.id} step {s}/{r.steps} loss {line['loss']:.4f} psnr {num(ev['psnr'], 2)} "
                    f"ssim {num(ev['ssim'], 3)} lpips {num(ev['lpips'], 3)} {line['rays_per_s']:.0f} rays/s ({line['rays_per_cpu_s']:.0f}/cpu-s) "
                    f"{line['samples_per_ray']:.1f} samples/ray, wall {trainer.wall:.1f} s, cpu {trainer.cpu:.1f} s")
                last_eval = line
                trainer.loss_acc, trainer.loss_n = 0.0, 0
            if ckpt is not None and r.ckpt_every and s % r.ckpt_every == 0 and s < r.steps:
                trainer.save_checkpoint(ckpt)
                tick()
    if last_eval is None:  # resumed after the last step: evaluate once
        ev = trainer.evaluate()
        last_eval = {"loss": None, **ev}
    metrics = {"block": info.id, "steps": trainer.step, "wall_s": round(trainer.wall, 3),
               "cpu_s": round(trainer.cpu, 3),
               "psnr": last_eval.get("psnr"), "psnr_fit": last_eval.get("psnr_fit"), "ssim": last_eval.get("ssim"), "lpips": last_eval.get("lpips"),
               "rays_per_s": last_eval.get("rays_per_s"), "rays_per_cpu_s": last_eval.get("rays_per_cpu_s"),
               "samples_per_ray": last_eval.get("samples_per_ray"),
               "train_rays": len(rays), "eval_views": len(evals), "threads": threads, "device": str(device)}
    write_submodel(out, trainer.model, info, stage=STAGE, stage_version=VERSION, metrics=metrics,
                   recipe=to_dict(recipe),
                   extra={"sampling": {"step_contracted": recipe.step_size, "samples_per_edge": recipe.samples,
                                       "early_stop": recipe.early_stop},
                          "background": "white at evaluation; random colours in training"})
    if trainer.appearance is not None:
        px = rays.pixels
        counts = {c.name: int(px.starts[a + 1] - px.starts[a]) for a, c in enumerate(px.cams)}
        write_json(out / APPEARANCE_FILE, trainer.appearance.to_json(counts))
    return metrics


# ---------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m workers.train_block",
        description="Train one block's MERF submodel without Ray.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="recipe keys (YAML mapping, optionally under a 'train' key):\n" + describe(Recipe, "  "))
    ap.add_argument("--scene", type=Path, help="scene folder (workers.ingest)")
    ap.add_argument("--partition", type=Path, help="partition folder (workers.partition)")
    ap.add_argument("--data", type=Path, help="the block's gathered data (python -m workers.gather), instead of "
                                              "--scene and --partition")
    ap.add_argument("--block", required=True, help="block id")
    ap.add_argument("--out", required=True, type=Path, help="output submodel folder (created; must be empty)")
    add_recipe_args(ap, "train")
    ap.add_argument("--warm", type=Path, help="an earlier submodel of the block to start from (recipe steps, "
                                              "all hash levels from the start)")
    ap.add_argument("--warm-data", type=Path, help="with --warm: the data folder (python -m workers.gather) that "
                                                   "submodel trained on; the photos it lacks are fresh "
                                                   "(drawn at --set fresh_share=...)")
    ap.add_argument("--ckpt", type=Path, help="checkpoint folder: resume from its latest checkpoint, save to it")
    ap.add_argument("--threads", type=int, help="torch threads (default: OMP_NUM_THREADS or all usable CPUs)")
    args = ap.parse_args(argv)

    def body() -> dict:
        recipe = load_recipe(Recipe, args.recipe, args.set, section="train", extra={"block": args.block})
        out = empty_output(args.out)
        if args.threads:
            os.environ["OMP_NUM_THREADS"] = str(args.threads)
        ck = FolderCheckpointer(args.ckpt) if args.ckpt else None
        if (args.data is None) == (args.scene is None or args.partition is None):
            raise BadInput("give --data, or --scene and --partition")
        inputs = {"data": args.data} if args.data else {"scene": args.scene, "partition": args.partition}
        if args.warm_data and not args.warm:
            raise BadInput("--warm-data: only with --warm (the submodel that trained on it)")
        extra = {k: v for k, v in (("warm", args.warm), ("warm_data", args.warm_data)) if v}
        return run(recipe, {**inputs, **extra}, out, ck)

    return cli_result(body)


if __name__ == "__main__":
    sys.exit(main())
