"""Stage ``refine``: every submodel of every level + ONE shared deferred MLP, trained jointly with
block-based volume rendering on the photos (DESIGN §2, §4, City-on-Web's joint refinement).

Inputs: ``scene``, ``partition`` and one ``model:<id>`` per block of every level of the partition
(a train_block folder for level 0, a lod_distill folder for coarser levels; a model set is accepted
too, see :func:`submodel_folder`). Output, a **model set**:

- ``blocks/<id>/`` for every block: a valid submodel folder (``model.safetensors``, ``model.json``,
  ``log.jsonl``; ``workers.train_block.load_submodel`` loads it) whose deferred MLP weights ARE the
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
point (``workers.train_block.sparse_depth_targets`` in the world frame).

Planner helpers: :func:`needs_refine` (a scene with at most one block per level has no seams and no
joint stage), :func:`refine_inputs` (the input names and the nodes producing them),
:func:`submodel_folder` (a block's submodel inside a model set or a plain submodel folder).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workers.common import (BadInput, Checkpointer, FolderCheckpointer, add_recipe_args, check_inputs, cli_result,
                            describe, doc, empty_output, load_recipe, need, read_json, to_dict, write_json)

STAGE = "refine"
VERSION = 1
MODEL_FORMAT = "cityweb.submodel/1"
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
                        "most training rays) or 'fresh'", "largest")
    steps: int = doc("phase 2: joint steps (submodels + MLP; 0: skip)", 200)
    rays_per_batch: int = doc("phase 2: rays per step", 1024)
    lr: float = doc("phase 2: Adam learning rate of the submodels' fields", 2e-3)
    joint_mlp_lr: float = doc("phase 2: Adam learning rate of the shared MLP", 1e-3)
    lr_final_factor: float = doc("phase 2: final learning rates as a fraction of the initial ones "
                                 "(exponential decay)", 0.1)
    coarse_fraction: float = doc("phase 2: fraction of the steps that render a coarse level's cut "
                                 "(round robin over coarse levels) instead of level 0", 0.25)
    charbonnier_eps: float = doc("Charbonnier epsilon of the photo loss", 5e-3)
    random_background: bool = doc("composite on a random background colour per ray in training", True)
    early_stop: float = doc("drop a block's samples once its own transmittance is below this", 1e-4)
    eval_every: int = doc("phase-2 steps between evaluations (0: only before, after phase 1 and at "
                          "the end)", 0)
    eval_max_views: int = doc("held-out views per evaluation (0: all)", 0)
    eval_scale: float = doc("image scale of the level-0 evaluation renders", 1.0)
    eval_lod: bool = doc("also evaluate each coarse level from the distance at which the viewer uses it", True)
    ckpt_every: int = doc("phase-2 steps between checkpoints (0: none)", 100)
    seed: int = doc("random seed (rays, jitter, backgrounds)", 0)

    def validate(self) -> None:
        need(self, self.mlp_steps >= 0, "mlp_steps", ">= 0")
        need(self, self.mlp_pool >= 1, "mlp_pool", ">= 1")
        need(self, self.mlp_batch >= 1, "mlp_batch", ">= 1")
        need(self, self.mlp_lr > 0, "mlp_lr", "> 0")
        need(self, self.mlp_init in ("largest", "fresh"), "mlp_init", "'largest' or 'fresh'")
        need(self, self.steps >= 0, "steps", ">= 0")
        need(self, self.rays_per_batch >= 1, "rays_per_batch", ">= 1")
        need(self, self.lr > 0, "lr", "> 0")
        need(self, self.joint_mlp_lr > 0, "joint_mlp_lr", "> 0")
        need(self, 0 < self.lr_final_factor <= 1, "lr_final_factor", "a factor in (0, 1]")
        need(self, 0 <= self.coarse_fraction < 1, "coarse_fraction", "a fraction in [0, 1)")
        need(self, self.charbonnier_eps > 0, "charbonnier_eps", "> 0")
        need(self, self.eval_every >= 0, "eval_every", ">= 0")
        need(self, self.eval_max_views >= 0, "eval_max_views", ">= 0")
        need(self, 0 < self.eval_scale <= 1, "eval_scale", "a scale in (0, 1]")
        need(self, self.ckpt_every >= 0, "ckpt_every", ">= 0")


def recipe_digest(recipe: Any) -> str:
    return hashlib.sha256(json.dumps(to_dict(recipe), sort_keys=True).encode()).hexdigest()


def inputs_digest(recipe: Any, folders: dict[str, Path]) -> str:
    """What a checkpoint must match: the recipe and the model.json of every input submodel."""
    h = hashlib.sha256(recipe_digest(recipe).encode())
    for k in sorted(folders):
        h.update(k.encode())
        h.update((Path(folders[k]) / "model.json").read_bytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------- planner helpers


def _partition_blocks(partition: Any) -> list[dict]:
    """Blocks as dicts ({id, level, children, ...}) from a Partition, a partition.json dict or a folder."""
    if isinstance(partition, (str, Path)):
        partition = read_json(Path(partition) / "partition.json", "partition.json")
    if isinstance(partition, dict):
        return [dict(b) for b in partition.get("blocks", [])]
    return [{"id": b.id, "level": int(b.level), "children": list(b.children), "parent": b.parent}
            for b in partition.blocks]


def needs_refine(partition: Any) -> tuple[bool, str]:
    """Whether the scene needs the joint stage, and why (the planner's decision; pure).

    Joint refinement makes blocks agree where they meet and gives every block one shared MLP; a
    partition with at most one block per level has no seam and no compositing."""
    blocks = _partition_blocks(partition)
    per_level: dict[int, int] = {}
    for b in blocks:
        per_level[int(b["level"])] = per_level.get(int(b["level"]), 0) + 1
    if not blocks:
        return False, "the partition has no blocks"
    if max(per_level.values()) <= 1:
        if len(blocks) == 1:
            return False, "the scene fits one block: no compositing, no joint refinement"
        return False, "one block per level: no seams to refine"
    n0 = per_level.get(0, 0)
    return True, (f"{n0} level-0 blocks meet at seams; {len(blocks)} submodels over {len(per_level)} "
                  f"level{'s' if len(per_level) != 1 else ''} share one deferred MLP")


def producer(block: dict) -> str:
    """Graph node that produces a block's submodel: train_block[<id>] (level 0) or lod_distill[<id>]."""
    return f"{'train_block' if int(block['level']) == 0 else 'lod_distill'}[{block['id']}]"


def refine_inputs(partition: Any) -> dict[str, str]:
    """Inputs of the refine node: input name -> producing node (``scene``/``partition`` included)."""
    out = {"scene": "ingest", "partition": "partition"}
    for b in _partition_blocks(partition):
        out[f"model:{b['id']}"] = producer(b)
    return out


def submodel_folder(models_dir: Path | str, block_id: str | None = None) -> Path:
    """The submodel folder of ``block_id``: inside a model set (``blocks/<id>/``), or ``models_dir``
    itself when it is a single submodel folder (a scene with no refine). BadInput otherwise."""
    root = Path(models_dir)
    if (root / "model.json").is_file():
        if block_id is not None:
            got = read_json(root / "model.json", "model.json").get("block")
            if got != block_id:
                raise BadInput(f"{root / 'model.json'}: block {got!r}, expected {block_id!r}")
        return root
    if (root / "blocks").is_dir():
        if block_id is None:
            raise BadInput(f"{root}: a model set; name the block")
        sub = root / "blocks" / block_id
        if not (sub / "model.json").is_file():
            have = sorted(p.name for p in (root / "blocks").iterdir() if p.is_dir())
            raise BadInput(f"{root}: model set has no block {block_id!r} (blocks: {', '.join(have)})")
        return sub
    raise BadInput(f"{root}: neither a submodel folder (model.json) nor a model set (blocks/)")


# ------------------------------------------------------------------------- shared worker helpers


def configure() -> tuple[int, torch.device]:
    from workers.train_block import _device, configure_threads

    torch.set_flush_denormal(True)
    return configure_threads(), _device()


def placed(block, model, keep=None):
    """``citymath.composite.Placed`` of a partition block (frame and owned box from the partition)."""
    from citymath.composite import Placed

    return Placed(model, block.center, block.scale, block.owned, block.id, keep)


def load_model(folder: Path, block, where: str, device) -> Any:
    """load_submodel + a check that it is this block's (id and local frame)."""
    from workers.train_block import load_submodel

    m = load_submodel(folder, device)
    got = m.meta.get("block")
    if got != block.id:
        raise BadInput(f"{Path(folder) / 'model.json'}: block {got!r}, expected {block.id!r} (input {where})")
    c = np.asarray(m.meta.get("center"), dtype=np.float64)
    if c.shape != (3,) or not np.allclose(c, block.center, rtol=0, atol=1e-6 * max(1.0, float(np.abs(c).max()))) \
            or not math.isclose(float(m.meta.get("scale")), block.scale, rel_tol=1e-9):
        raise BadInput(f"{Path(folder) / 'model.json'}: local frame differs from the partition's for block "
                       f"{block.id!r} (input {where})")
    return m


def freeze(model) -> None:
    model.requires_grad_(False)
    model.eval()


@dataclass
class RaySet:
    """World rays (float64 origins and unit directions), their photo colours and near bounds."""

    o: torch.Tensor
    d: torch.Tensor
    rgb: torch.Tensor
    near: torch.Tensor

    def __len__(self) -> int:
        return int(self.o.shape[0])

    def take(self, idx: torch.Tensor) -> "RaySet":
        return RaySet(self.o[idx], self.d[idx], self.rgb[idx], self.near[idx])


class NearBounds:
    """Per-camera near bound (world units) as train_block computes it: 0.8 x the distance of the
    nearest sparse point visible in the view (z-buffer test, ``workers.train_block.sparse_depth_targets``
    in the world frame; train_block's extra height-field test is skipped: it only removes points behind
    nearer ones, which never hold the minimum). 0 for a view that sees no point."""

    def __init__(self, scene):
        self.scene = scene
        self.pts = np.asarray(scene.points, dtype=np.float64).reshape(-1, 3)
        self._cache: dict[int, float] = {}

    def __call__(self, k: int) -> float:
        from workers.train_block import sparse_depth_targets

        if k not in self._cache:
            _, near = sparse_depth_targets(self.pts, self.scene.cameras[k], np.zeros(3), 1.0, None)
            self._cache[k] = float(near)
        return self._cache[k]


def near_bounds(scene, part=None) -> NearBounds:
    return NearBounds(scene)


def load_rays(scene, part, cameras: list[int], masks: dict[int, np.ndarray], near: NearBounds) -> RaySet:
    """Rays of ``cameras`` at the pixels of ``masks[k]`` (bool HxW)."""
    o_all, d_all, c_all, n_all = [], [], [], []
    for k in cameras:
        m = masks.get(k)
        if m is None or not m.any():
            continue
        cam = scene.cameras[k]
        img = cam.load_image()
        if img.shape[:2] != (cam.height, cam.width):
            raise BadInput(f"{cam.image_path()}: image is {img.shape[1]}x{img.shape[0]}, expected "
                           f"{cam.width}x{cam.height}")
        o, d = cam.rays()
        o_all.append(o[m])
        d_all.append(d[m])
        c_all.append(img[m])
        n_all.append(np.full(int(m.sum()), near(k)))
    if not o_all:
        return RaySet(torch.zeros(0, 3, dtype=torch.float64), torch.zeros(0, 3, dtype=torch.float64),
                      torch.zeros(0, 3), torch.zeros(0, dtype=torch.float64))
    return RaySet(torch.from_numpy(np.concatenate(o_all)), torch.from_numpy(np.concatenate(d_all)),
                  torch.from_numpy(np.concatenate(c_all)).float(), torch.from_numpy(np.concatenate(n_all)))


def block_mask(part, block_id: str, k: int) -> np.ndarray:
    path = Path(part.root) / "masks" / f"{block_id}.npz"
    try:
        return part.mask(block_id, k)
    except FileNotFoundError:
        raise BadInput(f"{path}: mask file of block {block_id!r} not found") from None
    except KeyError:
        raise BadInput(f"{path}: no mask 'cam_{k}'") from None
    except (OSError, ValueError, zlib.error) as e:
        raise BadInput(f"{path}: cannot read the block's pixel masks ({e})") from None


@dataclass
class View:
    """One held-out view at some image scale: photo, world rays of every pixel, near bound."""

    name: str
    camera: int
    scale: float
    image: torch.Tensor  # (H, W, 3)
    o: torch.Tensor  # (H*W, 3) float64
    d: torch.Tensor
    near: float
    mask: torch.Tensor | None = None  # (H, W) bool: pixels that count (None: all)


def make_view(scene, k: int, scale: float, near: NearBounds, mask: np.ndarray | None = None) -> View:
    cam = scene.cameras[k]
    img = cam.load_image(scale)
    o, d = cam.rays(scale)
    h, w = img.shape[:2]
    return View(cam.name, k, float(scale), torch.from_numpy(np.ascontiguousarray(img)).float(),
                torch.from_numpy(o.reshape(-1, 3)), torch.from_numpy(d.reshape(-1, 3)), near(k),
                None if mask is None else torch.from_numpy(mask.reshape(h, w)))


def box_distance(p: np.ndarray, block) -> float:
    """Euclidean distance from p to the block's box (cell x z range; 0 inside), as the viewer's LOD cut."""
    lo = np.array([block.cell[0], block.cell[2], block.z_range[0]], dtype=np.float64)
    hi = np.array([block.cell[1], block.cell[3], block.z_range[1]], dtype=np.float64)
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))


def voxel_size(model, block) -> float:
    """World size of the finest baked texel of a block: 4 / (res * scale), res = T (or S)."""
    cfg = model.cfg
    res = cfg.triplane_resolution or cfg.grid_resolution
    return 4.0 / (res * float(block.scale))


def viewer_scale(cam, blocks, models: dict) -> tuple[float, float]:
    """(image scale, handover distance) at which the viewer (focal length of ``cam``, 1 texel per pixel)
    would use the level of ``blocks``: s = min(1, dist / handover), dist = nearest block box."""
    f = math.sqrt(cam.fx * cam.fy)
    hand = max(voxel_size(models[b.id], b) for b in blocks) * f
    dist = min(box_distance(cam.center, b) for b in blocks)
    return min(1.0, max(dist, 1e-9) / hand), hand


def z_slab(blocks) -> tuple[float, float]:
    return min(float(b.z_range[0]) for b in blocks), max(float(b.z_range[1]) for b in blocks)


@torch.no_grad()
def evaluate_cut(cut, views: list[View], mlp, early_stop: float = 1e-4, seam_boxes=None, slab=None,
                 chunk: int = 8192, device="cpu", targets: list | None = None, preds: list | None = None) -> dict:
    """PSNR (mean over views, pooled), SSIM and, with ``seam_boxes``/``slab``, the seam PSNR (pooled
    over pixels whose ray crosses >= 2 of those prisms inside the slab) of a cut on ``views``.
    ``targets``: images to compare with instead of the photos; ``preds``: a list that receives the
    renders (H, W, 3)."""
    from citymath.composite import composite, seam_mask
    from citymath.metrics import mse_to_psnr, psnr, ssim

    ps, ss = [], []
    se = n = 0.0
    se_seam = n_seam = se_in = n_in = 0.0
    n_px = 0
    for i, v in enumerate(views):
        h, w = v.image.shape[:2]
        out = composite(cut, v.o.to(device), v.d.to(device), v.near, 1.0, mlp, early_stop=early_stop, chunk=chunk)
        pred = out["rgb"].clamp(0, 1).cpu().view(h, w, 3)
        if preds is not None:
            preds.append(pred)
        gt = v.image if targets is None else targets[i]
        m = v.mask if v.mask is not None else torch.ones(h, w, dtype=torch.bool)
        if not bool(m.any()):
            continue
        err = ((pred - gt) ** 2).sum(-1)  # (H, W)
        ps.append(psnr(pred, gt, m))
        ss.append(ssim(pred, gt, None if v.mask is None else m))
        se += float(err[m].sum())
        n += 3.0 * float(m.sum())
        n_px += int(m.sum())
        if seam_boxes is not None:
            sm = seam_mask(v.o, v.d, torch.full((h * w,), v.near, dtype=torch.float64), seam_boxes,
                           slab[0], slab[1]).view(h, w) & m
            se_seam += float(err[sm].sum())
            n_seam += 3.0 * float(sm.sum())
            se_in += float(err[m & ~sm].sum())
            n_in += 3.0 * float((m & ~sm).sum())
    res = {"psnr": float(np.mean(ps)) if ps else None, "ssim": float(np.mean(ss)) if ss else None,
           "psnr_pooled": mse_to_psnr(se / n) if n else None, "views": len(ps), "pixels": n_px}
    if seam_boxes is not None:
        res["seam_psnr"] = mse_to_psnr(se_seam / n_seam) if n_seam else None
        res["seam_mse"] = se_seam / n_seam if n_seam else None
        res["seam_pixels"] = int(n_seam // 3)
        res["nonseam_psnr"] = mse_to_psnr(se_in / n_in) if n_in else None
    return res


# -------------------------------------------------------------------------- submodel folders


def write_submodel_folder(out: Path, model, block, *, stage: str, stage_version: int, metrics: dict,
                          recipe: dict, base: dict | None = None, extra: dict | None = None,
                          log_lines: list[dict] | None = None) -> None:
    """A submodel folder exactly like train_block's (``load_submodel`` loads it): weights with the
    occupancy grid, ``model.json`` (architecture, block id, local frame, sampling, occupancy, metrics,
    recipe; other keys of ``base``, the source's model.json, kept) and ``log.jsonl``."""
    from safetensors.torch import save_file

    from citymath.field import N_CHANNELS, PLANE_AXES, RANGE_DENSITY, RANGE_FEATURES

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model.field.set_level_fraction(1.0)
    t = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    occ = model.occupancy
    t["occupancy.density"] = occ.density.detach().cpu().float().contiguous()
    t["occupancy.occupied"] = occ.occupied.to(torch.uint8).cpu().contiguous()
    save_file(t, str(out / "model.safetensors"), metadata={"format": MODEL_FORMAT, "block": block.id})
    meta = dict(base or {})
    meta.update({
        "format": MODEL_FORMAT, "stage": stage, "stage_version": stage_version, "block": block.id,
        "level": int(block.level),
        "local_frame": {"center": [float(v) for v in block.center], "scale": float(block.scale),
                        "rule": "local = (world - center) * scale (float64 subtraction first)"},
        "cell": [float(v) for v in block.cell], "z_range": [float(v) for v in block.z_range],
        "owned": [None if v is None else float(v) for v in block.owned],
        "field": model.cfg.to_json(),
        "channels": ["density", "r", "g", "b", "f0", "f1", "f2", "f3"][:N_CHANNELS],
        "range_density": list(RANGE_DENSITY), "range_features": list(RANGE_FEATURES),
        "activation": {"density": "exp(clamp(v, -14, 14) - 1)", "rgb": "sigmoid", "features": "sigmoid"},
        "plane_axes": [list(a) for a in PLANE_AXES],
        "contracted_coordinates": "MERF contraction of block-local points, [-2, 2]^3, training axes",
        "sampling": {**dict((base or {}).get("sampling", {})), "step_contracted": float(model.step)},
        "occupancy": {"resolution": occ.resolution,
                      "threshold": occ.threshold if math.isfinite(occ.threshold) else
                      float((base or {}).get("occupancy", {}).get("threshold", 0.01)),
                      "occupied_fraction": float(occ.occupied.float().mean())},
        "lambertian": model.cfg.lambertian,
        "metrics": metrics,
        "recipe": recipe,
    })
    if model.deferred is None:
        meta["deferred_mlp"] = None
    else:
        meta["deferred_mlp"] = {"inputs": 34, "hidden": [model.cfg.deferred_hidden] * model.cfg.deferred_layers,
                                "outputs": 3, "activation": "relu, sigmoid output", "view_encoding_degree": 4,
                                "shared": False}
    meta.update(extra or {})
    write_json(out / "model.json", meta)
    with open(out / "log.jsonl", "w") as f:
        for line in log_lines or []:
            f.write(json.dumps(line, sort_keys=True, allow_nan=False) + "\n")


def write_mlp(out: Path, mlp, extra: dict | None = None) -> None:
    from safetensors.torch import save_file

    save_file({k: v.detach().cpu().contiguous() for k, v in mlp.state_dict().items()},
              str(Path(out) / "deferred_mlp.safetensors"), metadata={"format": MLP_FORMAT})
    hidden = [layer.out_features for layer in mlp.layers[:-1]]
    write_json(Path(out) / "deferred_mlp.json", {
        "format": MLP_FORMAT, "inputs": 34, "hidden": hidden, "outputs": 3,
        "activation": "relu, sigmoid output; rgb = rgb_diffuse + mlp(rgb_diffuse, features, encode(dir))",
        "layout": "MERF scene_params.json: {i}_weights [in][out] (y = x W + b), {i}_bias",
        **mlp.export_weights(), **(extra or {})})


# ------------------------------------------------------------------------------------ checkpoints


class StateIO:
    """Checkpoint helper: named parameters + Adam state + extra tensors + JSON meta + log lines."""

    @staticmethod
    def save(ckpt: Checkpointer, step: int, params: dict[str, torch.Tensor], opts: list, extra: dict,
             meta: dict, log_lines: list[dict], prefix: str) -> None:
        from safetensors.torch import save_file

        t = {f"param.{n}": p.detach().cpu().contiguous() for n, p in params.items()}
        name_of = {id(p): n for n, p in params.items()}
        for oi, opt in enumerate(opts):
            for group in opt.param_groups:
                for p in group["params"]:
                    st = opt.state.get(p, {})
                    for k in ("exp_avg", "exp_avg_sq", "step"):
                        if k in st:
                            v = st[k] if torch.is_tensor(st[k]) else torch.tensor(float(st[k]))
                            t[f"optim{oi}.{name_of[id(p)]}.{k}"] = v.detach().cpu().contiguous().clone()
        t.update({f"extra.{k}": v.detach().cpu().contiguous() for k, v in extra.items()})
        with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
            save_file(t, str(Path(tmp) / "state.safetensors"), metadata={"meta": json.dumps(meta, sort_keys=True)})
            with open(Path(tmp) / "log.jsonl", "w") as f:
                for line in log_lines:
                    f.write(json.dumps(line, sort_keys=True, allow_nan=False) + "\n")
            ckpt.save(step, Path(tmp))

    @staticmethod
    def load(folder: Path, params: dict[str, torch.Tensor], opts: list, fmt: str, digest: str) -> tuple[dict, dict, list]:
        from safetensors import SafetensorError, safe_open

        path = Path(folder) / "state.safetensors"
        if not path.is_file():
            raise BadInput(f"{path}: checkpoint file missing")
        try:
            with safe_open(str(path), framework="pt") as f:
                meta = json.loads((f.metadata() or {}).get("meta", "{}"))
                t = {k: f.get_tensor(k) for k in f.keys()}
        except (SafetensorError, OSError, ValueError, RuntimeError, json.JSONDecodeError) as e:
            raise BadInput(f"{path}: not a readable checkpoint ({type(e).__name__}: {e})") from None
        if meta.get("format") != fmt:
            raise BadInput(f"{path}: checkpoint format {meta.get('format')!r}, expected {fmt!r}")
        if meta.get("recipe_sha256") != digest:
            raise BadInput(f"{path}: checkpoint was written for another recipe or inputs "
                           f"({str(meta.get('recipe_sha256'))[:12]}, expected {digest[:12]})")
        try:
            with torch.no_grad():
                for n, p in params.items():
                    v = t[f"param.{n}"]
                    if tuple(v.shape) != tuple(p.shape):
                        raise BadInput(f"{path}: tensor {n} has shape {tuple(v.shape)}, expected {tuple(p.shape)}")
                    p.copy_(v.to(p.device, p.dtype))
            name_of = {id(p): n for n, p in params.items()}
            for oi, opt in enumerate(opts):
                for group in opt.param_groups:
                    for p in group["params"]:
                        keys = [f"optim{oi}.{name_of[id(p)]}.{k}" for k in ("exp_avg", "exp_avg_sq", "step")]
                        if all(k in t for k in keys):
                            opt.state[p] = {"step": t[keys[2]].clone(), "exp_avg": t[keys[0]].to(p.device).clone(),
                                            "exp_avg_sq": t[keys[1]].to(p.device).clone()}
        except KeyError as e:
            raise BadInput(f"{path}: damaged checkpoint (missing {e})") from None
        extra = {k[len("extra."):]: v for k, v in t.items() if k.startswith("extra.")}
        lines = []
        log_path = Path(folder) / "log.jsonl"
        if log_path.is_file():
            for i, line in enumerate(log_path.read_text().splitlines()):
                if line.strip():
                    try:
                        lines.append(json.loads(line))
                    except json.JSONDecodeError:
                        raise BadInput(f"{log_path}:{i + 1}: not a JSON line") from None
        return meta, extra, lines


class Log:
    """log.jsonl writer: every line gets ``step`` and ``wall_s``; lines are also kept for checkpoints."""

    def __init__(self, path: Path, lines: list[dict] | None = None, echo=None):
        self.lines = list(lines or [])
        self.f = open(path, "w")
        for line in self.lines:
            self.f.write(json.dumps(line, sort_keys=True, allow_nan=False) + "\n")
        self.f.flush()
        self.echo = echo

    def write(self, obj: dict) -> None:
        obj = {k: v for k, v in obj.items()}
        self.lines.append(obj)
        self.f.write(json.dumps(obj, sort_keys=True, allow_nan=False) + "\n")
        self.f.flush()
        if self.echo is not None:
            self.echo(json.dumps(obj, sort_keys=True))

    def close(self) -> None:
        self.f.close()


# ---------------------------------------------------------------------------------------- the stage


class Refiner:
    def __init__(self, recipe: Recipe, inputs: dict[str, Path], device, log):
        from citymath.deferred_mlp import DeferredMLP
        from workers.ingest import Scene
        from workers.partition import Partition

        self.recipe = recipe
        self.device = device
        self.log = log
        self.scene = Scene.load(inputs["scene"])
        self.part = Partition.load(inputs["partition"])
        part = self.part
        missing = [b.id for b in part.blocks if f"model:{b.id}" not in inputs]
        if missing:
            raise BadInput(f"inputs: no submodel for block(s) {', '.join(missing)} (expected 'model:<id>' "
                           f"for every block of every level; got {sorted(inputs)})")
        unknown = sorted(k for k in inputs if k.startswith("model:") and k[len("model:"):] not in
                         {b.id for b in part.blocks})
        if unknown:
            raise BadInput(f"inputs: {unknown[0]}: no such block in the partition")
        self.models = {}
        self.src_meta = {}
        for b in part.blocks:
            folder = submodel_folder(inputs[f"model:{b.id}"], b.id)
            self.models[b.id] = load_model(folder, b, f"model:{b.id}", device)
            self.src_meta[b.id] = read_json(folder / "model.json", "model.json")
        self.levels = sorted({b.level for b in part.blocks})
        self.cuts = {l: [placed(b, self.models[b.id]) for b in part.level_blocks(l)] for l in self.levels}
        lv0 = part.level_blocks(0)
        self.seam_boxes = [b.owned for b in lv0]
        self.slab = z_slab(lv0)
        lambertian = {m.cfg.lambertian for m in self.models.values()}
        if len(lambertian) > 1:
            raise BadInput("inputs: some submodels are lambertian and some are not; refine needs one kind")
        self.lambertian = lambertian.pop()
        # the shared MLP
        seed = (recipe.seed * 1_000_003 + 7) % (2 ** 63)
        torch.manual_seed(seed)
        self.gen = torch.Generator().manual_seed(seed)
        self.mlp = None
        if not self.lambertian:
            m0 = self.models[max(lv0, key=lambda b: (b.n_rays, b.id)).id]
            cfg = m0.cfg
            self.mlp = DeferredMLP(cfg.deferred_hidden, cfg.deferred_layers).to(device)
            if recipe.mlp_init == "largest":
                self.mlp.load_state_dict(m0.deferred.state_dict())
            self.mlp_source = m0.meta.get("block") if recipe.mlp_init == "largest" else "fresh"
        # fields trainable in phase 2, the blocks' own MLPs never (replaced by the shared one)
        for m in self.models.values():
            freeze(m)
        self.field_params = {f"{bid}.{n}": p for bid, m in self.models.items() for n, p in m.field.named_parameters()}
        self.mlp_params = {} if self.mlp is None else {f"mlp.{n}": p for n, p in self.mlp.named_parameters()}
        # data
        self.near = near_bounds(self.scene, part)
        train = [k for k, c in enumerate(self.scene.cameras) if c.split == "train"]
        masks = {}
        for k in train:
            m = None
            for b in lv0:
                if k in b.cameras:
                    mk = block_mask(part, b.id, k)
                    m = mk if m is None else (m | mk)
            if m is not None:
                masks[k] = m
        self.rays = load_rays(self.scene, part, train, masks, self.near)
        if len(self.rays) == 0:
            raise BadInput(f"{Path(inputs['partition']) / 'masks'}: no training pixel in any level-0 block")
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
                for k in evals:
                    s, hand = viewer_scale(self.scene.cameras[k], blocks, self.models)
                    vs.append(make_view(self.scene, k, s, self.near))
                    hs.append(s)
                self.lod_views[l] = vs
                self.lod_info[l] = {"scales": [round(s, 4) for s in hs], "handover_distance_at_view_focal": hand}
        self.step = 0
        self.phase = 0
        self.wall = 0.0

    # -- rendering with the current MLP
    def mlp_or_mixture(self, before: bool):
        if self.lambertian:
            return None
        return "mixture" if before else self.mlp

    def evaluate(self, tag: str, before: bool = False) -> dict:
        r = self.recipe
        mlp = self.mlp_or_mixture(before)
        res = {"tag": tag}
        ev = evaluate_cut(self.cuts[0], self.views0, mlp, r.early_stop, self.seam_boxes, self.slab,
                          device=self.device)
        res.update({f"l0_{k}": v for k, v in ev.items()})
        for l, views in self.lod_views.items():
            ev_c = evaluate_cut(self.cuts[l], views, mlp, r.early_stop, device=self.device)
            ev_f = evaluate_cut(self.cuts[0], views, mlp, r.early_stop, device=self.device)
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
                            None, early_stop=r.early_stop, chunk=8192)
            pools[l] = {"diffuse": out["diffuse"], "features": out["features"], "opacity": out["opacity"],
                        "d": rs.d.float().to(self.device), "rgb": rs.rgb.to(self.device)}
        return pools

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
        for s in range(r.mlp_steps):
            pool = pools[self.level_of_step(s + 1) if self.level_of_step(s + 1) in pools else 0]
            n = pool["rgb"].shape[0]
            idx = torch.randint(0, n, (min(r.mlp_batch, n),), generator=self.gen).to(self.device)
            bg = (torch.rand(len(idx), 3, generator=self.gen) if r.random_background else torch.ones(len(idx), 3)).to(self.device)
            rgb_d = pool["diffuse"][idx] + (1 - pool["opacity"][idx])[:, None] * bg
            target = pool["rgb"][idx]  # photos are opaque: the background never shows
            lr = r.mlp_lr * (r.lr_final_factor ** (s / max(1, r.mlp_steps)))
            for g in opt.param_groups:
                g["lr"] = lr
            pred = rgb_d + self.mlp(rgb_d, pool["features"][idx], pool["d"][idx])
            loss = losses.charbonnier(pred, target, r.charbonnier_eps)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        self.phase = 1

    # -- phase 2: everything jointly
    def make_opt(self):
        groups = [{"params": list(self.field_params.values()), "lr": self.recipe.lr}]
        if self.mlp_params:
            groups.append({"params": list(self.mlp_params.values()), "lr": self.recipe.joint_mlp_lr})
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
        opt.param_groups[0]["lr"] = r.lr * decay
        if len(opt.param_groups) > 1:
            opt.param_groups[1]["lr"] = r.joint_mlp_lr * decay
        level = self.level_of_step(step)
        n = min(r.rays_per_batch, len(self.rays))
        g = self.gen
        idx = torch.randint(0, len(self.rays), (n,), generator=g)
        jitter = torch.rand(n, generator=g, dtype=torch.float64)
        bg = torch.rand(n, 3, generator=g) if r.random_background else torch.ones(n, 3)
        rs = self.rays.take(idx)
        dev = self.device
        out = composite(self.cuts[level], rs.o.to(dev), rs.d.to(dev), rs.near.to(dev), bg.to(dev),
                        self.mlp_or_mixture(False), jitter=jitter.to(dev), early_stop=r.early_stop, grad=True)
        loss = losses.charbonnier(out["rgb"], rs.rgb.to(dev), r.charbonnier_eps)
        opt.zero_grad(set_to_none=True)
        if loss.requires_grad:
            loss.backward()
            opt.step()
        lv = float(loss.detach())
        if not math.isfinite(lv):
            raise FloatingPointError(f"refine: loss is {lv} at step {step}")
        return lv

    def set_trainable(self, on: bool) -> None:
        for p in self.field_params.values():
            p.requires_grad_(on)
        for p in self.mlp_params.values():
            p.requires_grad_(on)


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None, log=None) -> dict:
    """Refine all submodels jointly with one shared deferred MLP (see the module doc)."""
    check_inputs(inputs, "refine", ["scene", "partition"], prefixes=["model:"])
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    threads, device = configure()
    t_start = time.perf_counter()
    ok, why = needs_refine(Path(inputs["partition"]))
    if not ok:
        raise BadInput(f"{Path(inputs['partition']) / 'partition.json'}: refine is not needed ({why}); "
                       "the planner leaves this stage out")
    R = Refiner(recipe, inputs, device, log)
    r = recipe
    digest = inputs_digest(r, {k: submodel_folder(v, k[len("model:"):]) for k, v in inputs.items()
                               if k.startswith("model:")})
    all_params = {**R.field_params, **R.mlp_params}
    opt = R.make_opt()
    lines: list[dict] = []
    resumed = None
    results: dict[str, dict] = {}
    if ckpt is not None and ckpt.latest() is not None:
        meta, extra, lines = StateIO.load(Path(ckpt.latest()), all_params, [opt], CKPT_FORMAT, digest)
        R.step, R.phase, R.wall = int(meta["step"]), int(meta["phase"]), float(meta["wall_s"])
        results = meta.get("results", {})
        R.gen.set_state(extra["rng"])
        resumed = R.step
    setup_s = time.perf_counter() - t_start
    t_last = time.perf_counter()

    def tick() -> float:
        nonlocal t_last
        now = time.perf_counter()
        R.wall += now - t_last
        t_last = now
        return R.wall

    L = Log(out / "log.jsonl", lines)

    def logw(obj: dict) -> None:
        L.write({"phase": R.phase, "step": R.step, "wall_s": round(tick(), 3), **obj})

    if resumed is not None:
        logw({"event": "resumed", "from_step": resumed})
    else:
        logw({"event": "start", "blocks": len(R.models), "levels": R.levels, "rays": len(R.rays),
              "eval_views": len(R.views0), "threads": threads, "device": str(device), "setup_s": round(setup_s, 3),
              "mlp_init": getattr(R, "mlp_source", None), "lod_views": {str(k): v for k, v in R.lod_info.items()}})
    if "before" not in results:
        results["before"] = R.evaluate("before", before=True)
        logw({"event": "eval", **results["before"]})
        log(f"refine before: {json.dumps(results['before'], sort_keys=True)}")
    if R.phase == 0:
        R.set_trainable(False)
        R.phase1(logw)
        R.phase = 1
        results["mlp_only"] = R.evaluate("mlp_only")
        logw({"event": "eval", **results["mlp_only"]})
        log(f"refine after phase 1: {json.dumps(results['mlp_only'], sort_keys=True)}")
    R.phase = 2
    R.set_trainable(True)
    loss_acc, loss_n = 0.0, 0
    t_train = 0.0
    while R.step < r.steps:
        t0 = time.perf_counter()
        lv = R.train_step(opt, R.step + 1)
        t_train += time.perf_counter() - t0
        R.step += 1
        loss_acc += lv
        loss_n += 1
        s = R.step
        if r.eval_every and s % r.eval_every == 0 and s < r.steps:
            ev = R.evaluate(f"step_{s}")
            logw({"event": "eval", "loss": loss_acc / max(1, loss_n), **ev})
            loss_acc, loss_n = 0.0, 0
        if ckpt is not None and r.ckpt_every and s % r.ckpt_every == 0 and s < r.steps:
            tick()
            StateIO.save(ckpt, s, all_params, [opt], {"rng": R.gen.get_state()},
                         {"format": CKPT_FORMAT, "recipe_sha256": digest, "step": s, "phase": R.phase,
                          "wall_s": R.wall, "results": results}, L.lines, "refine_ckpt_")
    R.set_trainable(False)
    results["after"] = R.evaluate("after")
    logw({"event": "eval", "loss": loss_acc / max(1, loss_n) if loss_n else None,
          "train_s": round(t_train, 3), **results["after"]})
    log(f"refine after: {json.dumps(results['after'], sort_keys=True)}")
    # the model set
    blocks_dir = out / "blocks"
    blocks_dir.mkdir(exist_ok=True)
    mlp_meta = None
    if R.mlp is not None:
        write_mlp(out, R.mlp, {"stage": STAGE, "blocks": sorted(R.models)})
        mlp_meta = {"inputs": 34, "hidden": [R.mlp.layers[i].out_features for i in range(len(R.mlp.layers) - 1)],
                    "outputs": 3, "activation": "relu, sigmoid output", "view_encoding_degree": 4, "shared": True,
                    "source": "refine: the model set's deferred_mlp.json"}
    for b in R.part.blocks:
        m = R.models[b.id]
        if R.mlp is not None:
            m.deferred.load_state_dict(R.mlp.state_dict())
        src = R.src_meta[b.id]
        line = {"event": "refined", "block": b.id, "wall_s": round(R.wall, 3), "step": R.step}
        write_submodel_folder(blocks_dir / b.id, m, b, stage=STAGE, stage_version=VERSION,
                              metrics={"refine": results["after"], "before": src.get("metrics")},
                              recipe=to_dict(r), base=src,
                              extra={"deferred_mlp": mlp_meta if mlp_meta else None,
                                     "refined_from": {"stage": src.get("stage"), "metrics": src.get("metrics")}},
                              log_lines=[line])
    write_json(out / "modelset.json", {"format": MODEL_SET_FORMAT, "blocks": sorted(R.models),
                                       "levels": R.levels, "shared_mlp": R.mlp is not None,
                                       "recipe": to_dict(r)})
    L.close()
    b0, a0 = results["before"], results["after"]
    metrics = {"wall_s": round(R.wall, 3), "steps": R.step, "mlp_steps": r.mlp_steps, "blocks": len(R.models),
               "levels": len(R.levels), "threads": threads, "device": str(device), "train_rays": len(R.rays),
               "before": b0, "mlp_only": results.get("mlp_only"), "after": a0,
               "psnr_before": b0["l0_psnr"], "psnr_after": a0["l0_psnr"],
               "seam_psnr_before": b0.get("l0_seam_psnr"), "seam_psnr_after": a0.get("l0_seam_psnr")}
    return metrics


# ---------------------------------------------------------------------------------------------- CLI


def parse_models(items: list[str], flag: str, folder: Path | None = None) -> dict[str, Path]:
    """``ID=FOLDER`` arguments, plus every ``<id>/`` submodel folder inside ``folder``."""
    out = {}
    for it in items:
        if "=" not in it:
            raise BadInput(f"{flag} {it!r}: expected ID=FOLDER")
        k, v = it.split("=", 1)
        out[k] = Path(v)
    if folder is not None:
        for p in sorted(Path(folder).iterdir()):
            if (p / "model.json").is_file():
                out.setdefault(p.name, p)
    return out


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
