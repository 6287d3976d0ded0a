"""Stage ``lod_distill``: one coarse block (level l+1) distilled from its frozen children (level l).

docs/design.md §7.2: a block of level l+1 covers 2x2 blocks of level l at the SAME grid resolution, so
half the resolution per metre. The partition already decides which levels exist (a level that no
viewing distance needs is not built; a one-level partition has no coarse block);
``orchestrator.plan.lod_nodes`` makes one node per coarse block, level by level, with its inputs.

Inputs: ``scene``, ``partition`` and ``child:<id>`` for every child of ``recipe.block`` (submodel
folders: train_block's for children of level 0, lod_distill's for coarser children). Output: a
submodel folder exactly like train_block's (``model.safetensors``, ``model.json``, ``log.jsonl``),
in the coarse block's local frame (``workers.submodel.load_submodel`` loads it, bake bakes it).

The student has the children's architecture (``FieldConfig``, sampling step, occupancy resolution)
in the coarse block's frame. The teachers are frozen (``requires_grad_(False)``, eval mode, every
teacher evaluation under ``torch.no_grad``). Each step:

- **rendered rays** (rays of the coarse block's training cameras, its partition masks): targets
  from the children's block-based composite (``citymath.composite``: every sample owned by the child
  whose cell holds its (x, y), exact per-ray order, blended (C_d, F, alpha), the children's MLPs as a
  blend-weight mixture). Losses (Charbonnier) on the final colour, the diffuse colour, the features
  and the opacity. The student renders the same rays restricted to the children's cells, so a coarse
  block that is not the whole scene is only asked for its own region. The targets of a pool of
  ``target_pool`` rays are rendered once at the start (white background, no jitter): training then
  only renders the student;
- **field values** at sampled points: a random subset of the student's own ray samples plus
  random points of its occupied cells; each point's owner child answers (mapped to the child's
  frame in float64, contracted): pre-activation density, diffuse colour and features. The density
  target is shifted by ``ln(scale_child / scale_coarse)`` (densities are per local unit; the coarse
  frame's unit is longer), and both densities are floored at ``density_floor`` (below it a sample is
  invisible anyway, so empty space is not matched digit by digit). Colour/feature values are weighted
  by the teacher's opacity over one sampling step;
- **photos**, a secondary loss (``photo_weight``) on the rays whose occupied z range lies in the
  coarse block's cell (:func:`citymath.composite.inside_mask`), so the student is never asked to
  reproduce parts of a photo that other blocks explain.

Occupancy: the student's grid starts from its children's (each coarse cell probed at its centre and
8 corners, looked up in the owner child's occupancy, dilated by one cell); that prior bounds it
throughout, and after ``prior_until`` of the steps only prior cells where the student's own density
is visible stay occupied (train_block's rule; the density estimate of every prior cell is probed from
the field at that switch and again at the end, so cells no training ray visited are judged too).
Coarse-to-fine hash levels and an exponential learning rate, as train_block.

Metrics (``log.jsonl`` with wall time, and the returned dict), on the coarse block's held-out
views, pixels of its mask whose ray lies in its cell: the student's and the children composite's
PSNR/SSIM against the photos and the student-vs-children fidelity PSNR, at full resolution and
**from the distance at which the viewer would use this level** (each view downscaled by
``s = min(1, dist / (voxel * f))``, ``voxel`` the student's finest texel, ``f`` the view's focal
length; ``workers.rays.viewer_scale``); ``lod_gap_db`` = children PSNR - student PSNR there.

Checkpoints (``ckpt.save`` every ``ckpt_every`` steps: student parameters, Adam state, occupancy,
RNG, step, wall time, log) resume a retried task; a checkpoint of another recipe or other children
is refused.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workers.common import (BadInput, Checkpointer, FolderCheckpointer, add_recipe_args, check_inputs, cli_result,
                            describe, doc, empty_output, load_recipe, need, num, read_json, to_dict)
from workers.rays import (BlockMasks, NearBounds, PixelRays, cache_pixels, check_cache, evaluate_cut, make_view,
                          viewer_scale, voxel_size)
from workers.submodel import (Heartbeat, Log, configure, freeze, inputs_digest, level_schedule, load_block_model,
                              load_checkpoint, lr_schedule, mlp_meta, parse_models, partition_keys, placed,
                              save_checkpoint, submodel_folder, write_submodel)

STAGE = "lod_distill"
VERSION = 1
CKPT_FORMAT = "cityweb.lod_distill.ckpt/1"


@dataclass(frozen=True)
class Recipe:
    """Distillation of one coarse block. Defaults: the CPU demo (toycity: 4 children, ~5 min)."""

    block: str = doc("coarse block id (level >= 1) to distill (filled in per task by the orchestrator)", "")
    steps: int = doc("training steps", 400)
    rays_per_batch: int = doc("rays per step", 1024)
    target_pool: int = doc("rays whose children-composite targets are rendered once at the start "
                           "(0: the teachers render every batch, jittered)", 65536)
    points_per_batch: int = doc("field-value points per step taken from the student's ray samples", 4096)
    random_points: int = doc("field-value points per step in random occupied cells of the student", 2048)
    lr: float = doc("initial Adam learning rate", 1e-2)
    lr_final: float = doc("final learning rate (exponential decay from lr)", 1e-3)
    lr_warmup: int = doc("steps of linear warm-up from lr / 10", 20)
    coarse_to_fine: float = doc("fraction of the steps over which hash levels grow from a quarter to all", 0.3)
    # losses
    rgb_weight: float = doc("rays: final colour vs the children composite", 1.0)
    diffuse_weight: float = doc("rays: diffuse colour (before the MLP) vs the children composite", 1.0)
    feature_weight: float = doc("rays: blended specular features vs the children composite", 0.5)
    opacity_weight: float = doc("rays: opacity vs the children composite", 0.5)
    density_weight: float = doc("field: pre-activation density vs the owner child's", 0.01)
    value_weight: float = doc("field: pre-activation colour and features vs the owner child's", 0.01)
    density_floor: float = doc("field: densities below this pre-activation value count as equal", -5.0)
    photo_weight: float = doc("photos (secondary): final colour vs the photo on rays inside the cell "
                              "(0: distillation only)", 0.1)
    charbonnier_eps: float = doc("Charbonnier epsilon of the ray losses", 5e-3)
    # sampling and occupancy
    early_stop: float = doc("drop samples whose transmittance is below this", 1e-4)
    occupancy_every: int = doc("steps between decays of the occupancy density estimate", 16)
    occupancy_decay: float = doc("decay of the occupancy density estimate per update", 0.9)
    prior_until: float = doc("fraction of the steps during which every prior (children) cell stays occupied", 0.3)
    # evaluation and checkpoints
    eval_every: int = doc("steps between evaluations (0: before and at the end only)", 0)
    eval_max_views: int = doc("held-out views per evaluation (0: all the block's)", 0)
    eval_lod: bool = doc("also evaluate from the distance at which the viewer uses this level", True)
    ckpt_every: int = doc("steps between checkpoints (0: none)", 100)
    pixel_cache_mb: float = doc("host memory for the stage's training pixels (7 bytes each: index and "
                                "colour; rays are built per batch): with more pixels, a uniform random "
                                "subset that fits (seeded); must hold one batch", 4096.0)
    seed: int = doc("random seed (rays, jitter, points)", 0)

    def validate(self) -> None:
        check_cache(self, self.rays_per_batch, "rays_per_batch")
        need(self, self.steps >= 1, "steps", "at least 1")
        need(self, self.rays_per_batch >= 1, "rays_per_batch", "at least 1")
        need(self, self.target_pool >= 0, "target_pool", ">= 0")
        need(self, self.points_per_batch >= 0 and self.random_points >= 0, "points_per_batch", ">= 0")
        need(self, self.lr > 0 and self.lr_final > 0, "lr", "positive learning rates")
        need(self, 0 <= self.coarse_to_fine <= 1, "coarse_to_fine", "a fraction in [0, 1]")
        for k in ("rgb_weight", "diffuse_weight", "feature_weight", "opacity_weight", "density_weight",
                  "value_weight", "photo_weight"):
            need(self, getattr(self, k) >= 0, k, ">= 0")
        need(self, self.charbonnier_eps > 0, "charbonnier_eps", "> 0")
        need(self, 0 < self.occupancy_decay <= 1, "occupancy_decay", "a factor in (0, 1]")
        need(self, self.occupancy_every >= 1, "occupancy_every", "at least 1")
        need(self, 0 <= self.prior_until <= 1, "prior_until", "a fraction in [0, 1]")
        need(self, self.eval_every >= 0 and self.eval_max_views >= 0, "eval_every", ">= 0")
        need(self, self.ckpt_every >= 0, "ckpt_every", ">= 0")


# ------------------------------------------------------------------------------------ the trainer


def teacher_values(teachers, pos: torch.Tensor, center: np.ndarray, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The owner child's pre-activation values at student contracted points ``pos`` (N, 3):
    (values (N, 8) with the density shifted into the student's frame, owned (N,) bool)."""
    from citymath.composite import owns
    from citymath.contraction import contract, uncontract

    with torch.no_grad():
        dev = pos.device
        c = torch.as_tensor(center, dtype=torch.float64, device=dev)
        world = uncontract(pos.double()) / scale + c
        vt = torch.zeros(pos.shape[0], 8, device=dev)
        has = torch.zeros(pos.shape[0], dtype=torch.bool, device=dev)
        for tp in teachers:
            own = owns(tp.owned, world[:, 0], world[:, 1]) & ~has
            if not bool(own.any()):
                continue
            loc = tp.to_local(world[own])
            v = tp.model.field.values(contract(loc))
            v[:, 0] = v[:, 0] + math.log(tp.scale / scale)
            vt[own] = v
            has |= own
        vt[:, 0] = vt[:, 0].clamp(-14.0, 14.0)
    return vt, has


def occupancy_prior(occ, center: np.ndarray, scale: float, teachers) -> torch.Tensor:
    """(R^3) bool: the student cells that hold an occupied cell of a child, where the child owns it.

    Each child's occupied cells are probed (centre and 8 corners) in float64 world coordinates, kept
    where the child owns them, and marked in the student's grid; the result is dilated by one cell
    (in the far field a student cell is smaller than a child's, the dilation closes the gaps)."""
    from citymath.composite import owns
    from citymath.contraction import contract, uncontract

    r = occ.resolution
    dev = occ.device
    c_s = torch.as_tensor(center, dtype=torch.float64, device=dev)
    out = torch.zeros(r ** 3, dtype=torch.bool, device=dev)
    with torch.no_grad():
        for tp in teachers:
            to = tp.model.occupancy
            rt = to.resolution
            cells = torch.nonzero(to.occupied.view(-1)).view(-1)
            half = 2.0 / rt
            offs = torch.tensor([[0, 0, 0]] + [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                                dtype=torch.float64, device=dev) * (0.999 * half)
            c_t = torch.as_tensor(tp.center, dtype=torch.float64, device=dev)
            for a in range(0, cells.numel(), 1 << 15):
                cc = cells[a:a + (1 << 15)]
                ijk = torch.stack([cc // (rt * rt), (cc // rt) % rt, cc % rt], -1).double()
                p = ((ijk + 0.5) * (4.0 / rt) - 2.0)[:, None, :] + offs[None]
                p = p.clamp(-2 + 1e-9, 2 - 1e-9).reshape(-1, 3)
                world = uncontract(p) / tp.scale + c_t
                own = owns(tp.owned, world[:, 0], world[:, 1])
                if not bool(own.any()):
                    continue
                q = contract(((world[own] - c_s) * scale)).float()
                out[occ.cell_index(q)] = True
    g = torch.nn.functional.max_pool3d(out.float().view(1, 1, r, r, r), 3, stride=1, padding=1)
    return g.view(r, r, r) > 0


def probe_density(model, cells: torch.Tensor, gen: torch.Generator, per_cell: int = 2, chunk: int = 1 << 16) -> None:
    """occupancy.density = max(itself, the field's density at ``per_cell`` random points of each of
    ``cells`` (flat indices)): the occupancy estimate of every cell, not only of those rays visited."""
    occ = model.occupancy
    r = occ.resolution
    if cells.numel() == 0:
        return
    with torch.no_grad():
        flat = occ.density.view(-1)
        for a in range(0, cells.numel(), chunk):
            cc = cells[a:a + chunk]
            ijk = torch.stack([cc // (r * r), (cc // r) % r, cc % r], -1).float()
            for _ in range(per_cell):
                jit = torch.rand(cc.numel(), 3, generator=gen).to(occ.device)
                p = (ijk + jit) * (4.0 / r) - 2.0
                sig = model.field.density(p)
                flat.scatter_reduce_(0, cc, sig.float(), reduce="amax", include_self=True)
    occ.refresh()


def fidelity(preds: list, targets: list, views: list) -> dict:
    """Mean PSNR of renders against other renders (the children composite) on the views' masks."""
    from citymath.metrics import psnr

    ps = [psnr(p, t, v.mask) for p, t, v in zip(preds, targets, views) if v.mask is None or bool(v.mask.any())]
    return {"psnr": float(np.mean(ps)) if ps else None}


class Distiller:
    def __init__(self, recipe: Recipe, inputs: dict[str, Path], device, log):
        from citymath.composite import inside_mask
        from citymath.field import SubModel
        from workers.ingest import Scene
        from workers.partition import Partition

        self.recipe = recipe
        self.device = device
        self.log = log
        self.scene = Scene.load(inputs["scene"])
        self.part = part = Partition.load(inputs["partition"])
        try:
            self.block = b = part.block(recipe.block)
        except KeyError:
            coarse = sorted((c for c in part.blocks if c.level >= 1), key=lambda c: (c.level, c.id))
            raise BadInput(f"{Path(inputs['partition']) / 'partition.json'}: block {recipe.block!r} not found "
                           f"(coarse blocks: {', '.join(c.id for c in coarse) or 'none'})") from None
        if b.level < 1 or not b.children:
            raise BadInput(f"block: {b.id!r} is a level-{b.level} block without children; lod_distill "
                           "distills coarse blocks (level >= 1) from their children")
        missing = [c for c in b.children if f"child:{c}" not in inputs]
        if missing:
            raise BadInput(f"inputs: no submodel for child(ren) {', '.join(missing)} of {b.id} (expected "
                           f"'child:<id>' for {', '.join(b.children)}; got {sorted(inputs)})")
        self.children = [part.block(c) for c in b.children]
        self.teacher_models, self.teacher_meta, self.child_folders = {}, {}, {}
        for cb in self.children:
            folder = submodel_folder(inputs[f"child:{cb.id}"], cb.id)
            m = load_block_model(folder, cb, f"child:{cb.id}", device)
            freeze(m)
            self.teacher_models[cb.id] = m
            self.teacher_meta[cb.id] = read_json(folder / "model.json", "model.json")
            self.child_folders[f"child:{cb.id}"] = folder
        self.teachers = [placed(cb, self.teacher_models[cb.id]) for cb in self.children]
        cfgs = {json.dumps(m.cfg.to_json(), sort_keys=True) for m in self.teacher_models.values()}
        first = self.teacher_models[self.children[0].id]
        if len(cfgs) > 1:
            raise BadInput(f"inputs: the children of {b.id} have different architectures; the coarse block "
                           "copies its children's FieldConfig")
        # the student: the children's architecture in the coarse frame
        seed = (recipe.seed * 1_000_003 + zlib.crc32(b.id.encode())) % (2 ** 63)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        thr = float(self.teacher_meta[self.children[0].id].get("occupancy", {}).get("threshold", 0.01))
        self.student = SubModel(first.cfg, first.occupancy.resolution, first.step, thr,
                                meta={"block": b.id, "center": [float(v) for v in b.center],
                                      "scale": b.scale}).to(device)
        big = max(self.children, key=lambda c: (c.n_rays, c.id))
        if self.student.deferred is not None:
            self.student.deferred.load_state_dict(self.teacher_models[big.id].deferred.state_dict())
        self.sp = placed(b, self.student, keep=[c.owned for c in self.children])
        occ = self.student.occupancy
        t0 = time.perf_counter()
        self.prior = occupancy_prior(occ, b.center, b.scale, self.teachers)
        occ.set_prior(self.prior.clone(), self.prior)
        self.prior_s = time.perf_counter() - t0
        self.params = [p for p in self.student.parameters() if p.requires_grad]
        self.named = {n: p for n, p in self.student.named_parameters() if p.requires_grad}
        self.opt = torch.optim.Adam(self.params, lr=recipe.lr, betas=(0.9, 0.99), eps=1e-15)
        # data: the coarse block's training rays, near bounds as train_block
        self.near = NearBounds(self.scene)
        block_masks = BlockMasks(inputs["partition"], b.id)
        self.rays = PixelRays.from_masks(self.scene, list(b.cameras), lambda k: block_masks.get(k, self.scene.cameras[k]),
                                         self.near, limit=cache_pixels(recipe.pixel_cache_mb), seed=recipe.seed)
        if len(self.rays) == 0:
            raise BadInput(f"{Path(inputs['partition']) / 'masks' / (b.id + '.npz')}: block {b.id!r} has no "
                           "training pixels")
        self.slab = (float(b.z_range[0]), float(b.z_range[1]))
        # held-out views: the block's mask & rays inside its cell; full resolution and the viewer's
        ev = list(b.eval_cameras)
        if recipe.eval_max_views:
            ev = ev[: recipe.eval_max_views]
        self.views, self.lod_views, self.lod_scales = [], [], []
        for k in ev:
            full = make_view(self.scene, k, 1.0, self.near, block_masks.get(k, self.scene.cameras[k]))
            fo, fd = full.rays()
            full.mask &= inside_mask(fo, fd, torch.full((fo.shape[0],), full.near, dtype=torch.float64),
                                     b.owned, *self.slab).view(full.mask.shape)
            self.views.append(full)
            if recipe.eval_lod:
                s, self.handover = viewer_scale(self.scene.cameras[k], [b], {b.id: voxel_size(self.student, b)})
                v = make_view(self.scene, k, s, self.near)
                vo, vd = v.rays()
                v.mask = inside_mask(vo, vd, torch.full((vo.shape[0],), v.near, dtype=torch.float64), b.owned,
                                     *self.slab).view(v.image.shape[:2])
                self.lod_views.append(v)
                self.lod_scales.append(round(s, 4))
        self.teacher_eval: dict[str, Any] = {}
        self.step = 0
        self.wall = 0.0
        self.pool = None

    # -- schedules (train_block's)
    def lr_at(self, step: int) -> float:
        r = self.recipe
        return lr_schedule(step, r.steps, r.lr, r.lr_final, r.lr_warmup)

    def level_fraction(self, step: int) -> float:
        r = self.recipe
        return level_schedule(step, r.steps, r.coarse_to_fine)

    def inside_count(self, chunk: int = 1 << 16) -> int:
        """How many training rays lie inside the block's prism (the photo loss's), a chunk at a time."""
        from citymath.composite import inside_mask

        n = 0
        for s in range(0, len(self.rays), chunk):
            rs = self.rays.take(torch.arange(s, min(s + chunk, len(self.rays))))
            n += int(inside_mask(rs.o, rs.d, rs.near, self.block.owned, *self.slab).sum())
        return n

    # -- teacher targets
    @torch.no_grad()
    def render_teachers(self, idx: torch.Tensor, jitter=None) -> dict:
        from citymath.composite import composite

        rs = self.rays.take(idx)
        dev = self.device
        out = composite(self.teachers, rs.o.to(dev), rs.d.to(dev), rs.near.to(dev), 1.0, "mixture",
                        jitter=None if jitter is None else jitter.to(dev), early_stop=self.recipe.early_stop,
                        chunk=None if jitter is not None else 8192)
        return {k: out[k].detach() for k in ("rgb", "diffuse", "features", "opacity")}

    def build_pool(self) -> None:
        r = self.recipe
        if r.target_pool <= 0:
            return
        g = torch.Generator().manual_seed(r.seed * 7919 + 13)
        n = min(r.target_pool, len(self.rays))
        idx = torch.randperm(len(self.rays), generator=g)[:n]
        self.pool = {"idx": idx, **self.render_teachers(idx)}

    # -- one step
    def train_step(self) -> dict:
        from citymath import losses
        from citymath.composite import composite, inside_mask

        r = self.recipe
        m = self.student
        step = self.step + 1
        occ = m.occupancy
        m.field.set_level_fraction(self.level_fraction(step))
        g = self.gen
        if occ.use_seed and step > r.prior_until * r.steps:
            probe_density(m, torch.nonzero(self.prior.view(-1)).view(-1).to(occ.device), g)
            occ.stop_seed()
        for grp in self.opt.param_groups:
            grp["lr"] = self.lr_at(step)
        g = self.gen
        dev = self.device
        n = r.rays_per_batch
        jitter = torch.rand(n, generator=g, dtype=torch.float64)
        if self.pool is not None:
            pick = torch.randint(0, len(self.pool["idx"]), (n,), generator=g)
            idx = self.pool["idx"][pick]
            tgt = {k: self.pool[k][pick.to(dev)] for k in ("rgb", "diffuse", "features", "opacity")}
        else:
            idx = torch.randint(0, len(self.rays), (n,), generator=g)
            tgt = self.render_teachers(idx, jitter)
        rs = self.rays.take(idx)
        out = composite([self.sp], rs.o.to(dev), rs.d.to(dev), rs.near.to(dev), 1.0,
                        m.deferred if m.deferred is not None else None, jitter=jitter.to(dev),
                        early_stop=r.early_stop, grad=True, keep_parts=True)
        eps = r.charbonnier_eps
        parts = {"rgb": losses.charbonnier(out["rgb"], tgt["rgb"], eps),
                 "diffuse": losses.charbonnier(out["diffuse"], tgt["diffuse"], eps),
                 "features": losses.charbonnier(out["features"], tgt["features"], eps),
                 "opacity": (out["opacity"] - tgt["opacity"]).abs().mean()}
        loss = (r.rgb_weight * parts["rgb"] + r.diffuse_weight * parts["diffuse"]
                + r.feature_weight * parts["features"] + r.opacity_weight * parts["opacity"])
        if r.photo_weight > 0:
            ins = inside_mask(rs.o, rs.d, rs.near, self.block.owned, *self.slab).to(dev)
            if bool(ins.any()):
                parts["photo"] = losses.charbonnier(out["rgb"][ins], rs.rgb.to(dev)[ins], eps)
                loss = loss + r.photo_weight * parts["photo"]
        # field values at points: the student's ray samples and random occupied cells
        smp = out["parts"][0]
        pos_list, v_list = [], []
        if r.points_per_batch > 0 and smp["pos"].shape[0]:
            k = min(r.points_per_batch, smp["pos"].shape[0])
            sel = torch.randperm(smp["pos"].shape[0], generator=g)[:k].to(dev)
            pos_list.append(smp["pos"][sel])
            v_list.append(smp["v"][sel])
        if r.random_points > 0:
            rp = occ.random_points(r.random_points, g).to(dev)
            pos_list.append(rp)
            v_list.append(m.field.values(rp))
        if pos_list and (r.density_weight > 0 or r.value_weight > 0):
            pos = torch.cat(pos_list)
            vs = torch.cat(v_list)
            vt, has = teacher_values(self.teachers, pos, self.block.center, self.block.scale)
            if bool(has.any()):
                vs, vt = vs[has], vt[has]
                fl = r.density_floor
                parts["density"] = torch.nn.functional.smooth_l1_loss(vs[:, 0].clamp(min=fl), vt[:, 0].clamp(min=fl))
                w = -torch.expm1(-torch.exp(vt[:, 0] - 1.0) * m.step)
                parts["values"] = (w * (vs[:, 1:] - vt[:, 1:]).abs().mean(1)).sum() / w.sum().clamp(min=1e-6)
                loss = loss + r.density_weight * parts["density"] + r.value_weight * parts["values"]
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        decay = r.occupancy_decay if step % r.occupancy_every == 0 else 1.0
        occ.update(smp["pos"], smp["sigma"].detach(), decay)
        self.step = step
        lv = float(loss.detach())
        if not math.isfinite(lv):
            raise FloatingPointError(f"lod_distill {self.block.id}: loss is {lv} at step {step}")
        return {"loss": lv, **{k: float(v.detach()) for k, v in parts.items()}, "samples": int(smp["pos"].shape[0])}

    # -- evaluation
    @torch.no_grad()
    def evaluate(self) -> dict:
        m = self.student
        r = self.recipe
        mlp = m.deferred
        res: dict[str, Any] = {}
        for tag, views in (("full", self.views), ("lod", self.lod_views)):
            if not views:
                continue
            if tag not in self.teacher_eval:
                preds: list = []
                te = evaluate_cut(self.teachers, views, "mixture", r.early_stop, device=self.device, preds=preds)
                self.teacher_eval[tag] = (te, preds)
            te, tpreds = self.teacher_eval[tag]
            spreds: list = []
            se = evaluate_cut([self.sp], views, mlp, r.early_stop, device=self.device, preds=spreds)
            fid = fidelity(spreds, tpreds, views)
            pre = "" if tag == "full" else "lod_"
            res.update({f"{pre}psnr": se["psnr"], f"{pre}ssim": se["ssim"], f"{pre}psnr_pooled": se["psnr_pooled"],
                        f"{pre}children_psnr": te["psnr"], f"{pre}children_ssim": te["ssim"],
                        f"{pre}fidelity_psnr": fid["psnr"], f"{pre}pixels": se["pixels"]})
            if se["psnr"] is not None and te["psnr"] is not None:
                res[f"{pre}gap_db"] = te["psnr"] - se["psnr"]
        return res

    # -- checkpoints
    def save(self, ckpt: Checkpointer, digest: str, lines: list[dict]) -> None:
        occ = self.student.occupancy
        save_checkpoint(ckpt, self.step, self.named, [self.opt],
                        {"occupancy.density": occ.density, "occupancy.seed": occ.seed.to(torch.uint8),
                         "rng": self.gen.get_state()},
                        {"format": CKPT_FORMAT, "recipe_sha256": digest, "step": self.step, "wall_s": self.wall,
                         "use_seed": occ.use_seed, "block": self.block.id}, lines, "lod_distill_ckpt_")

    def load(self, folder: Path, digest: str) -> list[dict]:
        meta, extra, lines = load_checkpoint(folder, self.named, [self.opt], CKPT_FORMAT, digest)
        occ = self.student.occupancy
        try:
            occ.load_state_dict({"density": extra["occupancy.density"], "seed": extra["occupancy.seed"],
                                 "use_seed": torch.tensor([bool(meta["use_seed"])], dtype=torch.uint8)})
            self.gen.set_state(extra["rng"])
            self.step, self.wall = int(meta["step"]), float(meta["wall_s"])
        except KeyError as e:
            raise BadInput(f"{Path(folder) / 'state.safetensors'}: damaged checkpoint (missing {e})") from None
        return lines


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None,
        block_id: str | None = None, log=None) -> dict:
    """Distill one coarse block from its frozen children (see the module doc). Returns the metrics."""
    if block_id is not None:
        if recipe.block and recipe.block != block_id:
            raise BadInput(f"block: recipe names {recipe.block!r} but run was asked for {block_id!r}")
        recipe = dataclasses.replace(recipe, block=block_id)
    if not recipe.block:
        raise BadInput("block: required (the id of the coarse block to distill)")
    check_inputs(inputs, "lod_distill", ["scene", "partition"], prefixes=["child:"])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    threads, device = configure()
    t_start = time.perf_counter()
    D = Distiller(recipe, inputs, device, log)
    digest = inputs_digest(recipe, D.child_folders)
    lines: list[dict] = []
    if ckpt is not None and ckpt.latest() is not None:
        lines = D.load(Path(ckpt.latest()), digest)
        resumed = D.step
    else:
        resumed = None
    D.build_pool()
    setup_s = time.perf_counter() - t_start
    t_last = time.perf_counter()

    def tick() -> float:
        nonlocal t_last
        now = time.perf_counter()
        D.wall += now - t_last
        t_last = now
        return D.wall

    L = Log(lines).open(out / "log.jsonl")

    def logw(obj: dict) -> None:
        L.write({"step": D.step, "wall_s": round(tick(), 3), **obj})

    b = D.block
    if resumed is not None:
        logw({"event": "resumed", "from_step": resumed})
    else:
        logw({"event": "start", "block": b.id, "level": b.level, "children": list(b.children), "rays": len(D.rays),
              "inside_rays": D.inside_count(), "target_pool": 0 if D.pool is None else len(D.pool["idx"]),
              "eval_views": len(D.views), "lod_scales": D.lod_scales,
              "handover_distance_at_view_focal": getattr(D, "handover", None), "threads": threads, "device": str(device),
              "setup_s": round(setup_s, 3), "prior_s": round(D.prior_s, 3),
              "prior_occupied": float(D.prior.float().mean())})
        ev = D.evaluate()
        logw({"event": "eval", **ev})
    r = recipe
    acc: dict[str, float] = {}
    n_acc = 0
    last = None
    t_train = 0.0
    beat = Heartbeat(logw, r.steps, r.rays_per_batch, D.step)
    while D.step < r.steps:
        t0 = time.perf_counter()
        st = D.train_step()
        t_train += time.perf_counter() - t0
        for k, v in st.items():
            acc[k] = acc.get(k, 0.0) + v
        n_acc += 1
        s = D.step
        beat(s)
        if (r.eval_every and s % r.eval_every == 0) or s == r.steps:
            ev = D.evaluate()
            last = {**{k: v / n_acc for k, v in acc.items()}, **ev,
                    "occupied": D.student.occupancy.fraction_occupied(), "lr": D.lr_at(s),
                    "rays_per_s": n_acc * r.rays_per_batch / max(t_train, 1e-9)}
            logw({"event": "eval", **last})
            log(f"lod_distill {b.id} step {s}/{r.steps} loss {last['loss']:.4f} psnr {num(ev.get('psnr'))} "
                f"children {num(ev.get('children_psnr'))} fidelity {num(ev.get('fidelity_psnr'))} "
                f"lod gap {num(ev.get('lod_gap_db'))} wall {D.wall:.1f} s")
            acc, n_acc, t_train = {}, 0, 0.0
        if ckpt is not None and r.ckpt_every and s % r.ckpt_every == 0 and s < r.steps:
            tick()
            D.save(ckpt, digest, L.lines)
            t_last = time.perf_counter()
    occ = D.student.occupancy
    if not occ.use_seed:  # final occupancy: every prior cell where the student's density is visible
        probe_density(D.student, torch.nonzero(D.prior.view(-1)).view(-1).to(occ.device), D.gen, per_cell=4)
    if last is None:
        last = D.evaluate()
        logw({"event": "eval", **last})
    tick()
    L.close()
    metrics = {"block": b.id, "level": b.level, "children": list(b.children), "steps": D.step,
               "wall_s": round(D.wall, 3), "threads": threads, "device": str(device), "train_rays": len(D.rays),
               **{k: last.get(k) for k in ("psnr", "ssim", "children_psnr", "fidelity_psnr", "gap_db", "lod_psnr",
                                           "lod_children_psnr", "lod_fidelity_psnr", "lod_gap_db")},
               "lod_scales": D.lod_scales, "handover_distance_at_view_focal": getattr(D, "handover", None)}
    base = D.teacher_meta[D.children[0].id]
    write_submodel(out, D.student, b, stage=STAGE, stage_version=VERSION, metrics=metrics,
                   recipe=to_dict(recipe), base=base,
                   extra={**partition_keys(b), "deferred_mlp": mlp_meta(D.student, shared=False),
                          "distilled_from": list(b.children), "children": list(b.children),
                          "parent": b.parent, "background": "white (distillation targets)"},
                   log_lines=L.lines)
    return metrics


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m workers.lod_distill", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Distill one coarse (level >= 1) block from its frozen child submodels, without Ray.",
        epilog="recipe keys (YAML mapping, optionally under a 'lod' key):\n" + describe(Recipe, "  "))
    ap.add_argument("--scene", required=True, type=Path, help="scene folder (workers.ingest)")
    ap.add_argument("--partition", required=True, type=Path, help="partition folder (workers.partition)")
    ap.add_argument("--block", required=True, help="coarse block id")
    ap.add_argument("--child", action="append", default=[], metavar="ID=FOLDER",
                    help="submodel folder of child ID (every child of the block)")
    ap.add_argument("--children", type=Path, help="a folder holding <id>/ submodel folders (instead of --child)")
    ap.add_argument("--out", required=True, type=Path, help="output submodel folder (created; must be empty)")
    add_recipe_args(ap, "lod")
    ap.add_argument("--ckpt", type=Path, help="checkpoint folder: resume from its latest checkpoint, save to it")
    args = ap.parse_args(argv)

    def body() -> dict:
        recipe = load_recipe(Recipe, args.recipe, args.set, section="lod", extra={"block": args.block})
        kids = parse_models(args.child, "--child", args.children)
        inputs = {"scene": args.scene, "partition": args.partition, **{f"child:{k}": v for k, v in kids.items()}}
        ck = FolderCheckpointer(args.ckpt) if args.ckpt else None
        return run(recipe, inputs, empty_output(args.out), ck)

    return cli_result(body)


if __name__ == "__main__":
    sys.exit(main())
