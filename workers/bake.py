"""Stage ``bake``: one (level, block) submodel -> a MERF-compatible web asset set + bake log.

Output folder (every block is also a valid scene for MERF's own viewer; byte layout in
docs/format.md §3, written in MERF's *viewer* axes ``viewer = M @ training``,
``M = [[-1,0,0],[0,0,1],[0,1,0]]``):

    scene_params.json                       every key MERF's viewer reads (docs/format.md §4)
    sparse_grid_block_indices.png           RGB, width N, height N*N (row i2*N + i1, column i0), 255 = empty
    sparse_grid_rgb_and_density_NNN.png     RGBA atlas z-slices (rgb, density in A), NNN = 000 .. D-1
    sparse_grid_features_NNN.png            RGBA atlas z-slices (4 features)
    plane_rgb_and_density_{0,1,2}.png       RGBA T x T (PNG column = first in-plane viewer axis)
    plane_features_{0,1,2}.png              RGBA T x T
    occupancy_grid_{4,8,...,128}.png        RGBA, the same byte 0/1 in all channels, width v, height v*v
                                            (factor 4 is ours; MERF's viewer reads 8 to 128)
    floor_rgb.png, floor_features.png       ours: the floor under the cell (RGBA, row = y, column = x)
    block.json                              ours: block id, level, local frame, owned box, M, sizes, floor
    bake_log.json                           the metrics returned by ``run`` (without the times)

How (after MERF's baking; docs/design.md §8.1):

* Occupancy: every pixel of the block's training views (strided down to ``occupancy_max_rays``;
  not only the pixels that train the block: what a view shows of the block is baked whichever
  block its pixel trained) is rendered with the trained model's density alone; every sample with
  weight > ``weight_threshold`` and alpha (with the viewer's step) > ``alpha_threshold`` marks the 8 voxels
  around its contracted position alive at resolution R (T, or S without triplanes). With
  ``clip_to_owned`` only voxels touching the block's owned prism stay alive: an interior block
  keeps its cell (column), an outer block its cell and the far field outward (its owned box is
  unbounded there). Occupancy grid 4 = alive max-pooled by 4 where the model's own occupancy grid
  is on (``occupancy_grids``), grid f = grid 4 max-pooled to f; macroblocks = alive pooled by
  (R / S) * B; triplane texels are alive where an alive voxel projects after a 25 x 25 max filter,
  dead texels are stored as raw -1e6 (byte 0 in all channels).
* Values: ``BakeSource.grid_values`` at the 9^3 voxels of each occupied macroblock (the apron
  repeats the neighbour's first layer), ``plane_values`` at texel centres; bytes
  ``round(255 (value - vmin) / (vmax - vmin))`` = round(255 sigmoid(raw)). Atlas padding blocks are
  raw 0 (byte 128), as GR's exporter writes them.
* Floor (ours): the plane ``floor_depth`` voxels under the scene's ground over the block's cell
  (``floor_margin`` voxels wider at the footprint's edge), each texel the baked block rendered
  straight down through a slab above it; the viewer ends a ray that crosses it with that colour
  (``citymath.baked_render`` rule 7b), so the fields' holes in the ground show ground, not sky.
* Metrics: bytes on disk, estimated VRAM (texture bytes as MERF's viewer allocates them:
  RGB 3 + density 1 + features 4 bytes per atlas voxel and per texel, 3 bytes per block index,
  1 byte per occupancy cell, float32 MLP weight textures padded to multiples of 4), baked-vs-trained
  PSNR on held-out views (both rendered with ``citymath.baked_render``'s rules, clipped to the owned
  prism: the trained field directly, the bake from its files), times.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import OpenImageIO as oiio  # before torch/pycolmap users (docs/design.md §10.6)
import torch

from citymath import baked_render as br
from citymath.contraction import uncontract, world_step
from citymath.metrics import mse_to_psnr
from workers.common import (BadInput, Checkpointer, QualityError, add_recipe_args, check_inputs, cli_result, describe, doc,
                            empty_output, load_recipe, read_json, write_json)

STAGE = "bake"
VERSION = 4  # 2: occupancy weights from the block interval's entry; 3: occupancy from every pixel; 4: the floor
# of the training views, the finest occupancy grid (factor 4) within the model's own occupancy
BLOCK_FORMAT = "cityweb.baked_block/1"

M = br.VIEWER_FROM_TRAINING
_MT = torch.tensor(M, dtype=torch.float64)
OCC_FACTORS = br.OCCUPANCY_FACTORS
# training-frame plane index for each viewer plane k: the training axis that viewer axis k is
TRAIN_PLANE_OF_VIEWER_PLANE = tuple(int(np.nonzero(M[:, k])[0][0]) for k in range(3))  # (0, 2, 1)

SCENE_PARAMS_KEYS = ("triplane_resolution", "triplane_voxel_size", "sparse_grid_resolution", "sparse_grid_voxel_size",
                     "range_features", "range_density", "data_block_size", "atlas_width", "atlas_height",
                     "atlas_depth", "num_slices", "slice_depth", "0_weights", "1_weights", "2_weights",
                     "0_bias", "1_bias", "2_bias")


@dataclass(frozen=True)
class Recipe:
    """How a block is baked (defaults: MERF's; resolutions default to what the submodel trained)."""

    sparse_grid_resolution: int | None = doc(
        "S, sparse grid voxels per axis over contracted [-2, 2]^3 (multiple of data_block_size); "
        "null: the submodel's own", None)
    triplane_resolution: int | None = doc(
        "T, triplane texels per axis (multiple of S; 0: no triplanes); null: the submodel's own", None)
    data_block_size: int = doc("B, voxels per macroblock side (stored as B+1 with a one-voxel apron)", 8)
    weight_threshold: float = doc("occupancy: keep samples whose volume-rendering weight exceeds this", 0.005)
    alpha_threshold: float = doc("occupancy: ... and whose alpha (with the viewer's step) exceeds this", 0.01)
    clip_to_owned: bool = doc(
        "bake only what lies in the block's owned prism: interior blocks keep their cell, only outer "
        "blocks keep the contracted far field (outward); false bakes all the views saw", True)
    plane_dilation: int = doc("triplane texels stay alive within this max-filter size of an alive voxel's "
                              "projection (MERF: 25)", 25)
    occupancy_max_rays: int = doc("cap on the training rays rendered for occupancy (MERF renders every "
                                  "training pixel; above the cap the pixels of the block's training "
                                  "views are evenly strided, which leaves holes in the finest "
                                  "occupancy grid: toycity L0_1_0 33.2 dB with all 806k rays, 28.0 "
                                  "strided to 115k)", 1 << 22)
    eval_max_views: int = doc("held-out views rendered for the baked-vs-trained PSNR (0: none)", 4)
    eval_scale: float = doc("image scale of those renders (1: the photos' full resolution)", 1.0)
    min_psnr: float = doc("fail the bake when its baked-vs-trained PSNR on those views falls below "
                          "this (dB): the bake lost what the field learned; 0: never", 25.0)
    step_mult: int = doc("viewer samples per voxel of the finest grid (MERF's stepMult)", 1)
    near: float = doc("near plane of the eval renders, world units", 0.2)
    background: tuple[float, float, float] = doc("background colour added after blending (MERF: white)",
                                                 (1.0, 1.0, 1.0))
    range_density: tuple[float, float] = doc("value range of the density bytes", (-14.0, 14.0))
    range_features: tuple[float, float] = doc("value range of the rgb and feature bytes", (-7.0, 7.0))
    batch: int = doc("points per call of the submodel while baking (memory only)", 1 << 16)
    floor: bool = doc("bake an opaque floor under the block's cell (docs/design.md §8.1): a ray that the "
                      "fields leave open over the footprint ends on it, coloured as the fields look from "
                      "straight above, instead of showing the background through the ground", True)
    floor_resolution: int = doc("floor texels along the cell's longer side", 256)
    floor_depth: float = doc("the floor's depth below the scene's ground, in voxels of the finest grid "
                             "(rays through the fields' own ground end before it)", 4.0)
    floor_slab: float = doc("the floor's colour is the baked block rendered straight down from this "
                            "height above the ground (voxels of the finest grid) to the floor", 16.0)
    floor_margin: float = doc("the floor reaches this far past the cell on the footprint's outer sides "
                              "(voxels of the finest grid): a ray that meets the ground just inside the "
                              "footprint at a low angle crosses the floor's plane outside it", 32.0)

    block: str | None = doc("block id (null: the submodel's model.json)", None)

    def validate(self) -> None:
        if self.data_block_size < 1:
            raise BadInput(f"data_block_size: expected >= 1, got {self.data_block_size}")
        for k in ("weight_threshold", "alpha_threshold"):
            if not 0 <= getattr(self, k) < 1:
                raise BadInput(f"{k}: expected in [0, 1), got {getattr(self, k)}")
        if self.plane_dilation < 1 or self.plane_dilation % 2 == 0:
            raise BadInput(f"plane_dilation: expected an odd size >= 1, got {self.plane_dilation}")
        if self.step_mult < 1:
            raise BadInput(f"step_mult: expected >= 1, got {self.step_mult}")
        if self.occupancy_max_rays < 1:
            raise BadInput(f"occupancy_max_rays: expected >= 1, got {self.occupancy_max_rays}")
        if not 0 < self.eval_scale <= 1:
            raise BadInput(f"eval_scale: expected in (0, 1], got {self.eval_scale}")
        if not 0 <= self.min_psnr < 99:
            raise BadInput(f"min_psnr: expected dB in [0, 99), got {self.min_psnr}")
        if not 2 <= self.floor_resolution <= 4096:
            raise BadInput(f"floor_resolution: expected texels in [2, 4096], got {self.floor_resolution}")
        if not (self.floor_depth >= 0 and self.floor_slab > 0 and self.floor_margin >= 0):
            raise BadInput(f"floor_depth, floor_slab, floor_margin: expected >= 0, > 0 and >= 0 voxels, got "
                           f"{self.floor_depth}, {self.floor_slab}, {self.floor_margin}")


# --------------------------------------------------------------------------- what is baked


@runtime_checkable
class BakeSource(Protocol):
    """What the bake needs from a trained block model (:class:`SubModelSource` adapts a submodel).

    All coordinates are contracted points of the block's *training* (local) frame in [-2, 2]^3;
    values are pre-activation, (N, 8) in ``citymath.baked_render.CHANNELS`` order (density, rgb,
    features), each already within its value range (the de-quantized parts, as trained).
    """

    sparse_grid_resolution: int      # S (0: none)
    triplane_resolution: int         # T (0: none)
    center: np.ndarray               # (3,) float64 world position of the local origin
    scale: float                     # local = (world - center) * scale

    def grid_values(self, p: torch.Tensor) -> torch.Tensor:
        """(N, 3) contracted points -> (N, 8) sparse-grid part."""

    def plane_values(self, k: int, uv: torch.Tensor) -> torch.Tensor:
        """Plane k (drops training axis k; uv = the other two axes in increasing order) -> (N, 8)."""

    def mlp_weights(self) -> dict:
        """The deferred MLP as MERF keys ``{i}_weights`` ([in][out]) and ``{i}_bias``."""


def _source_values(source, p: torch.Tensor) -> torch.Tensor:
    """Summed pre-activation values of a source (its own ``values`` if it has one)."""
    if hasattr(source, "values"):
        return source.values(p)
    v = source.grid_values(p)
    if source.triplane_resolution > 0:
        for k, ax in enumerate(br.PLANE_AXES):
            v = v + source.plane_values(k, p[:, list(ax)])
    return v


def _eval_batched(fn, pts: np.ndarray | torch.Tensor, batch: int) -> np.ndarray:
    p = torch.as_tensor(pts, dtype=torch.float32)
    out = []
    with torch.no_grad():
        for a in range(0, p.shape[0], batch):
            out.append(fn(p[a:a + batch]).double().cpu())
    return torch.cat(out).numpy() if out else np.zeros((0, 8))


def source_field_fn(source, use_source_occupancy: bool = True, batch: int = 1 << 16) -> br.FieldFn:
    """``march`` field of an un-baked source: its summed values; its own ``occupied`` mask if any."""
    def fn(c: torch.Tensor):
        mask = torch.ones(c.shape[0], dtype=torch.bool)
        if use_source_occupancy and hasattr(source, "occupied"):
            with torch.no_grad():
                mask = source.occupied(c.float()).cpu().bool()
        vals = torch.zeros(c.shape[0], 8, dtype=torch.float64)
        if mask.any():
            vals[mask] = torch.from_numpy(_eval_batched(lambda p: _source_values(source, p), c[mask], batch))
        return vals, mask
    return fn


class SubModelSource:
    """Adapter: a submodel (``workers.submodel.load_submodel(folder)``) -> :class:`BakeSource`.

    The submodel already has ``grid_values`` / ``plane_values`` with our conventions (plane k drops
    axis k, channels density, rgb, features, de-quantized values); this adds the resolutions, the
    local frame from its meta, the deferred MLP in MERF's layout, and a sampler for occupancy.
    """

    def __init__(self, model, center=None, scale=None):
        self.model = model
        cfg = model.cfg
        self.sparse_grid_resolution = int(cfg.grid_resolution)
        self.triplane_resolution = int(cfg.triplane_resolution)
        meta = getattr(model, "meta", {}) or {}
        self.center = np.asarray(center if center is not None else meta.get("center", [0, 0, 0]), dtype=np.float64)
        self.scale = float(scale if scale is not None else meta.get("scale", 1.0))
        self.block_id = meta.get("block") or meta.get("block_id") or meta.get("id")

    def grid_values(self, p):
        return self.model.grid_values(p)

    def plane_values(self, k, uv):
        return self.model.plane_values(k, uv)

    def values(self, p):
        return self.model.values(p)

    def occupied(self, p):
        return self.model.occupancy.lookup(p)

    def mlp_weights(self) -> dict:
        if getattr(self.model, "deferred", None) is None:  # Lambertian: a residual of ~0
            return lambertian_mlp()
        return self.model.deferred.export_weights()

    def render_samples(self, o_local: np.ndarray, d_local: np.ndarray, t_min: np.ndarray | None = None,
                       chunk: int = 4096):
        """Render rays' density with the model's own sampler from local distance ``t_min`` on (None:
        0; ``SubModel.density_weights``: no colour, no MLP); yields per chunk of rays (contracted
        points (K, 3), weights (K,), sigma (K,), local points (K, 3), ray directions (K, 3)), so that a
        caller keeps only what it needs (memory: one chunk)."""
        o = torch.as_tensor(o_local, dtype=torch.float32)
        d = torch.as_tensor(d_local, dtype=torch.float32)
        tm0 = torch.zeros(o.shape[0]) if t_min is None else torch.as_tensor(t_min, dtype=torch.float32)
        with torch.no_grad():
            for a in range(0, o.shape[0], chunk):
                s, sigma, weights = self.model.density_weights(o[a:a + chunk], d[a:a + chunk], t_min=tm0[a:a + chunk])
                ri = s.ray_indices
                tm = 0.5 * (s.t0 + s.t1).double()
                xl = o[a:a + chunk][ri].double() + tm[:, None] * d[a:a + chunk][ri].double()
                yield (s.positions.double(), weights.double(), sigma.double(), xl, d[a:a + chunk][ri].double())


class AnalyticSource:
    """A :class:`BakeSource` with known content, for tests, benchmarks and viewer checks.

    Soft spheres ``(centre, radius, rgb pre-activation)`` in the block's local frame (keep them
    inside the unit cube, where contracted = local): density pre-activation
    ``max_i 22 exp(-2 q_i^2) - 14`` (q = distance / radius; 8 at a centre, -14 far away), diffuse
    colour the exp(-2 q^2)-weighted mix of the sphere colours, features ``0.5 sin(2 x + j)``. The
    sparse grid carries all of it except what the planes add: each plane a constant density
    ``PLANE_DENSITY`` (an exact byte value) and a small colour texture ``0.3 sin(4 u + k)``.
    ``values`` is the exact sum, what direct rendering integrates.
    """

    PLANE_DENSITY = -14.0 + 119 * 28.0 / 255.0

    def __init__(self, spheres=None, S: int = 32, T: int = 64, center=(0.0, 0.0, 0.0), scale: float = 1.0,
                 seed: int = 0, plane_texture: float = 0.3):
        self.sparse_grid_resolution, self.triplane_resolution = int(S), int(T)
        self.center, self.scale = np.asarray(center, dtype=np.float64), float(scale)
        self.spheres = list(spheres) if spheres is not None else [
            ((0.3, -0.2, -0.2), 0.45, (2.0, -2.0, -1.5)), ((-0.35, 0.3, -0.1), 0.4, (-2.0, 1.5, -2.0))]
        self.plane_texture = float(plane_texture)
        g = torch.Generator().manual_seed(seed)
        dims = [34, 16, 16, 3]
        self._mlp = {}
        for i in range(3):
            self._mlp[f"{i}_weights"] = (torch.randn(dims[i], dims[i + 1], generator=g, dtype=torch.float64) * 0.3).tolist()
            self._mlp[f"{i}_bias"] = [0.0] * dims[i + 1] if i < 2 else [-3.0] * 3

    def _field(self, p: torch.Tensor):
        x = p.double()
        dens = torch.full((x.shape[0],), -14.0, dtype=torch.float64)
        col = torch.zeros(x.shape[0], 3, dtype=torch.float64)
        wsum = torch.full((x.shape[0],), 1e-9, dtype=torch.float64)
        for c, r, rgb in self.spheres:
            q2 = ((x - torch.tensor(c, dtype=torch.float64)) ** 2).sum(-1) / (r * r)
            w = torch.exp(-2.0 * q2)
            dens = torch.maximum(dens, 22.0 * w - 14.0)
            col += w[:, None] * torch.tensor(rgb, dtype=torch.float64)
            wsum += w
        return dens, col / wsum[:, None]

    def grid_values(self, p: torch.Tensor) -> torch.Tensor:
        dens, col = self._field(p)
        v = torch.zeros(p.shape[0], 8, dtype=torch.float64)
        v[:, 0] = dens - 3 * self.PLANE_DENSITY
        v[:, 1:4] = col
        v[:, 4:8] = 0.5 * torch.sin(2.0 * p.double()[:, :1] + torch.arange(4, dtype=torch.float64))
        return v.to(p.dtype)

    def plane_values(self, k: int, uv: torch.Tensor) -> torch.Tensor:
        v = torch.zeros(uv.shape[0], 8, dtype=torch.float64)
        v[:, 0] = self.PLANE_DENSITY
        v[:, 1:4] = self.plane_texture * torch.sin(4.0 * uv.double()[:, :1] + k)
        return v.to(uv.dtype)

    def values(self, p: torch.Tensor) -> torch.Tensor:
        v = self.grid_values(p).double()
        for k, ax in enumerate(br.PLANE_AXES):
            v = v + self.plane_values(k, p[:, list(ax)]).double()
        return v.to(p.dtype)

    def mlp_weights(self) -> dict:
        return self._mlp


def lambertian_mlp(n_in: int = 34, hidden: int = 16) -> dict:
    """A deferred MLP whose output is sigmoid(-30) ~ 1e-13 (MERF's viewer always runs one)."""
    return {"0_weights": [[0.0] * hidden for _ in range(n_in)], "0_bias": [0.0] * hidden,
            "1_weights": [[0.0] * hidden for _ in range(hidden)], "1_bias": [0.0] * hidden,
            "2_weights": [[0.0] * 3 for _ in range(hidden)], "2_bias": [-30.0] * 3}


# --------------------------------------------------------------------------- quantization, layout


def quantize(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Bytes of de-quantized values: round(255 (v - vmin) / (vmax - vmin)) = round(255 sigmoid(raw))."""
    q = (np.asarray(values, dtype=np.float64) - lo) / (hi - lo)
    return np.clip(np.rint(255.0 * q), 0, 255).astype(np.uint8)


def atlas_layout(n_blocks: int, atlas_block: int, max_side: int = 2048) -> tuple[int, int, int]:
    """Atlas size in blocks (ax, ay, az), GR's brute force: minimise ax*ay*ceil(n/(ax*ay)) over
    ax, ay in 1..254 (first minimum in (ax, ay) order) with every side*(B+1) <= 2048 and az < 255,
    then sorted descending so that the depth (slice count) is smallest. At least one block."""
    n = max(int(n_blocks), 1)
    ax, ay = np.meshgrid(np.arange(1, 255), np.arange(1, 255), indexing="ij")
    az = -(-n // (ax * ay))
    padded = ax * ay * az
    ok = (az < 255) & (ax * atlas_block <= max_side) & (ay * atlas_block <= max_side) & (az * atlas_block <= max_side)
    if not ok.any():
        raise BadInput(f"bake: {n} macroblocks do not fit a 2048^3 atlas (lower the resolution)")
    cost = np.where(ok, padded, np.iinfo(np.int64).max)
    k = int(np.argmin(cost))
    a, b = int(ax.flat[k]), int(ay.flat[k])
    c = -(-n // (a * b))
    return tuple(sorted((a, b, c), reverse=True))


def _pool(ijk: np.ndarray, f: int, res: int) -> np.ndarray:
    """(v, v, v) bool grid of the cells (size f) holding the alive voxels ijk; v = ceil(res / f)."""
    v = -(-res // f)
    g = np.zeros((v, v, v), dtype=bool)
    if len(ijk):
        c = ijk // f
        g[c[:, 0], c[:, 1], c[:, 2]] = True
    return g


def _max_filter_2d(mask: np.ndarray, size: int) -> np.ndarray:
    """Binary max filter (size x size window, centred; same as scipy's maximum_filter on a mask)."""
    t = torch.from_numpy(mask.astype(np.float32))[None, None]
    r = size // 2
    return (torch.nn.functional.max_pool2d(t, size, stride=1, padding=r)[0, 0] > 0).numpy()


# --------------------------------------------------------------------------- PNG I/O (OpenImageIO)


def write_png(path: Path, pixels: np.ndarray) -> None:
    """Write an (H, W, C) uint8 array as PNG with the bytes unchanged: unassociated alpha (OIIO
    would otherwise un-premultiply RGB by A) and colour space 'raw' (no sRGB/gAMA chunks)."""
    px = np.ascontiguousarray(pixels, dtype=np.uint8)
    h, w, c = px.shape
    spec = oiio.ImageSpec(w, h, c, oiio.UINT8)
    spec.attribute("oiio:UnassociatedAlpha", 1)
    spec.attribute("oiio:ColorSpace", "raw")
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"{path}: cannot write PNG ({oiio.geterror()})")
    ok = out.write_image(px)
    out.close()
    if not ok:
        raise OSError(f"{path}: cannot write PNG ({oiio.geterror()})")


def read_png(path: Path, channels: int) -> np.ndarray:
    """Read a PNG as (H, W, channels) uint8, bytes unchanged (see :func:`write_png`)."""
    cfg = oiio.ImageSpec()
    cfg.attribute("oiio:UnassociatedAlpha", 1)
    inp = oiio.ImageInput.open(str(path), cfg)
    if inp is None:
        raise BadInput(f"{path}: cannot read PNG ({oiio.geterror()})")
    spec = inp.spec()
    px = inp.read_image(format=oiio.UINT8)
    inp.close()
    if px is None or spec.nchannels != channels:
        raise BadInput(f"{path}: expected a {channels}-channel 8-bit PNG, got {spec.nchannels} channels")
    return np.asarray(px, dtype=np.uint8).reshape(spec.height, spec.width, channels)


# --------------------------------------------------------------------------- occupancy


def corner_keys(c_train: torch.Tensor, resolution: int) -> np.ndarray:
    """Linear C-order keys ``(i0 R + i1) R + i2`` (viewer axes, resolution R) of the 8 voxels
    around each contracted training-frame point (floor and ceil of the grid coordinate, GR's splat),
    inside the grid, with repeats."""
    if c_train.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    R = resolution
    v = 4.0 / R
    g = ((c_train.double() @ _MT.T) + 2.0) / v - 0.5
    lo = torch.floor(g).long()
    hi = torch.ceil(g).long()
    keys = []
    for corner in itertools.product((0, 1), repeat=3):
        idx = torch.stack([hi[:, i] if b else lo[:, i] for i, b in enumerate(corner)], dim=1)
        keep = ((idx >= 0) & (idx < R)).all(dim=1)
        idx = idx[keep]
        keys.append((idx[:, 0] * R + idx[:, 1]) * R + idx[:, 2])
    return torch.cat(keys).numpy()


def voxel_touches_owned(ijk: np.ndarray, resolution: int, owned_local) -> np.ndarray:
    """Whether each voxel (viewer-axes grid index) has its centre or a corner whose uncontracted
    (x, y) lies in the owned box (local units, None/inf = unbounded; closed)."""
    if len(ijk) == 0:
        return np.zeros(0, dtype=bool)
    x0, x1, y0, y1 = [(-math.inf if v is None else v) if i % 2 == 0 else (math.inf if v is None else v)
                      for i, v in enumerate(owned_local)]
    v = 4.0 / resolution
    base = torch.from_numpy(ijk.astype(np.float64))
    keep = torch.zeros(len(ijk), dtype=torch.bool)
    offsets = [(0.5, 0.5, 0.5)] + list(itertools.product((0.0, 1.0), repeat=3))
    for off in offsets:
        zv = -2.0 + v * (base + torch.tensor(off, dtype=torch.float64))
        x = uncontract((zv @ _MT.T).clamp(-2.0, 2.0), eps=1e-9)
        keep |= (x[:, 0] >= x0) & (x[:, 0] <= x1) & (x[:, 1] >= y0) & (x[:, 1] <= y1)
    return keep.numpy()


class VoxelSet:
    """Distinct voxels at ``resolution`` R gathered chunk by chunk: one bit per voxel of the R^3
    lattice (R^3 / 8 bytes: 16 MB at R = 512, 1 GB at 2048), so adding costs a write per key,
    whatever the voxels already held, and memory is fixed by R, not by the samples that find the
    voxels (a foggy field has many times more). ``ijk()`` is in C order, as ``np.unique(..., axis=0)``
    of all of them would be. (Sorting the keys instead, as version 3 did, took a quarter of a demo
    block's occupancy phase.)"""

    SLAB = 1 << 26  # bytes scanned at a time by ijk()

    def __init__(self, resolution: int):
        self.R = int(resolution)
        self.bits = np.zeros(-(-self.R ** 3 // 8), dtype=np.uint8)

    def add_keys(self, keys: np.ndarray) -> None:
        """Linear C-order keys ``(i0 R + i1) R + i2`` (:func:`corner_keys`), repeats allowed."""
        keys = np.asarray(keys, dtype=np.int64)
        byte, bit = keys >> 3, keys & 7
        for b in range(8):
            at = byte[bit == b]
            if len(at):  # repeated bytes read and write the same value: no lost update
                self.bits[at] |= np.uint8(1 << b)

    def ijk(self) -> np.ndarray:
        R = self.R
        keys = [np.zeros(0, dtype=np.int64)]
        for a in range(0, len(self.bits), self.SLAB):
            nz = np.flatnonzero(self.bits[a:a + self.SLAB])  # only the bytes that hold a voxel
            on = np.unpackbits(self.bits[a + nz][:, None], axis=1, bitorder="little").astype(bool)
            keys.append(((nz[:, None] + a) * 8 + np.arange(8))[on])
        k = np.concatenate(keys)
        return np.stack([k // (R * R), (k // R) % R, k % R], axis=1)


def occupancy_samples(source, o_local: np.ndarray, d_local: np.ndarray, t0: np.ndarray, t1: np.ndarray,
                      step: float, recipe: Recipe, settings: br.RenderSettings,
                      resolution: int) -> tuple[np.ndarray, dict]:
    """The alive voxels (K, 3) at ``resolution`` (:func:`corner_keys` of every sample with
    weight > threshold and alpha > threshold, viewer step), gathered per chunk of samples
    (:class:`VoxelSet`), and the sample counts.

    Rays are rendered from their entry into the block's (owned) interval ``t0`` on, transmittance 1
    there: as the block contributes to a composite, where whatever lies in front belongs to other
    blocks. (Rendering the whole ray instead lets the model's own coarse far field in front dim the
    block's surfaces below the weight threshold: measured on toycity L0_1_1, 1.8 dB lost in the bake.)"""
    info: dict[str, Any] = {"n_rays": int(o_local.shape[0]), "n_samples": 0, "n_alive_samples": 0}
    voxels = VoxelSet(resolution)

    def keep(c: torch.Tensor, w: torch.Tensor, alpha: torch.Tensor) -> None:
        alive = (w > recipe.weight_threshold) & (alpha > recipe.alpha_threshold)
        info["n_samples"] += int(w.shape[0])
        info["n_alive_samples"] += int(alive.sum())
        voxels.add_keys(corner_keys(c[alive], resolution))

    if hasattr(source, "render_samples"):
        hit = np.asarray(t1 > t0)
        for c, w, sigma, xl, dl in source.render_samples(o_local[hit], d_local[hit], t_min=np.maximum(t0[hit], 0.0)):
            keep(c, w, -torch.expm1(-sigma * world_step(xl, dl, step)))
        info["sampler"] = "model"
    else:
        samples: list = []
        br.march(o_local, d_local, t0, t1, step, source_field_fn(source, batch=recipe.batch), settings, samples)
        for c, w, alpha in samples:
            keep(c, w, alpha)
        info["sampler"] = "viewer"
    return voxels.ijk(), info


def occupancy_grids(alive: np.ndarray, resolution: int, source=None) -> dict[int, np.ndarray]:
    """The occupancy grids by factor f (each (v, v, v) bool, v = ceil(R / f)).

    The finest (factor ``OCC_FACTORS[0]``) holds the cells that contain an alive voxel and that
    the model's own occupancy grid (``source.occupied``, if any) holds too, tested at the centres
    of the cell's eight octants (exact for a model grid up to twice as fine). The trained renderer
    skips the model's empty cells; without them here a baked cell would also show whatever the
    field holds in its model-empty parts (floaters: 13 dB pooled on toycity L0_1_0). Each coarser
    grid is the max-pool of the finest, so the grids nest."""
    f0 = OCC_FACTORS[0]
    fine = _pool(alive, f0, resolution)
    if source is not None and hasattr(source, "occupied") and fine.any():
        ijk = np.argwhere(fine)
        cell = 4.0 / resolution * f0
        keep = np.zeros(len(ijk), dtype=bool)
        with torch.no_grad():
            for octant in itertools.product((0.25, 0.75), repeat=3):
                z = np.minimum(-2.0 + (ijk + np.asarray(octant)) * cell, 2.0 - 1e-6)
                keep |= source.occupied(torch.as_tensor(z @ M.T, dtype=torch.float32)).cpu().numpy().astype(bool)
        fine[tuple(ijk[~keep].T)] = False
    cells = np.argwhere(fine) * f0  # first voxel of each kept cell
    return {f0: fine, **{f: _pool(cells, f, resolution) for f in OCC_FACTORS[1:]}}


# --------------------------------------------------------------------------- the bake


def bake_block(source, out: Path, recipe: Recipe, *, o_world: np.ndarray, d_world: np.ndarray,
               owned=(None, None, None, None), block_id: str = "block", level: int = 0, meta: dict | None = None,
               eval_cameras: list | None = None, floor_at: tuple | None = None) -> dict:
    """Bake ``source`` into ``out`` (see the module doc). ``o_world``, ``d_world`` (R, 3): the
    training rays for occupancy; ``owned``: world ground box (None = unbounded); ``eval_cameras``:
    list of ``(K, c2w, width, height, image or None)`` for the baked-vs-trained metrics;
    ``floor_at``: ``(cell, ground_z)`` for the floor (None or ``recipe.floor`` false: none).

    The phases: :func:`bake_occupancy` (alive voxels), :func:`occupancy_grids` and
    :func:`macroblocks`, :func:`bake_planes`, :func:`bake_atlas`, :func:`bake_floor`,
    :func:`write_block`, then :func:`eval_block` on the held-out views."""
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    S, T, B, R = grid_sizes(source, recipe)
    lo, hi = br.value_ranges(recipe.range_density, recipe.range_features)
    center = np.asarray(source.center, dtype=np.float64)
    scale = float(source.scale)
    owned = tuple(owned)
    owned_w = tuple((-math.inf if v is None else float(v)) if i % 2 == 0 else (math.inf if v is None else float(v))
                    for i, v in enumerate(owned))
    settings = br.RenderSettings(near=recipe.near, step_mult=recipe.step_mult, background=tuple(recipe.background))
    metrics: dict[str, Any] = {"block": block_id, "level": level, "sparse_grid_resolution": S,
                               "triplane_resolution": T, "data_block_size": B}

    t0c = time.perf_counter()
    alive, occ_metrics = bake_occupancy(source, recipe, o_world, d_world, owned, R, settings)
    metrics.update(occ_metrics)
    metrics["time_occupancy_s"] = time.perf_counter() - t0c

    t0b = time.perf_counter()
    occ = occupancy_grids(alive, R, source)
    macro_ijk = macroblocks(alive, R, S, B)
    planes = bake_planes(source, alive, T, lo, hi, recipe) if T > 0 else None
    if planes is not None:
        metrics["plane_alive_texels"] = int((planes.reshape(3, T * T, 8) != 0).any(-1).sum())
    atlas, index = bake_atlas(source, macro_ijk, S, B, lo, hi, recipe)
    mlp = source.mlp_weights()
    metrics["time_bake_s"] = time.perf_counter() - t0b

    floor = None
    if floor_at is not None and recipe.floor:
        t0f = time.perf_counter()
        baked = br.BakedBlock(sparse_grid_resolution=S, triplane_resolution=T, data_block_size=B,
                              range_density=tuple(recipe.range_density), range_features=tuple(recipe.range_features),
                              block_indices=index.astype(np.int16), atlas=atlas, planes=planes, occupancy=occ, mlp=mlp,
                              center=center, scale=scale)
        floor, open_frac = bake_floor(baked, floor_at[0], owned, floor_at[1], recipe)
        metrics.update(floor_texels=int(floor.texels.shape[0] * floor.texels.shape[1]), floor_open_fraction=open_frac)
        metrics["time_floor_s"] = time.perf_counter() - t0f

    t0w = time.perf_counter()
    block_meta = {"format": BLOCK_FORMAT, "block": block_id, "level": level, "center": center.tolist(),
                  "scale": scale, "owned": [None if v is None else float(v) for v in owned],
                  "viewer_from_training": M.tolist(),
                  "far_field": bool(any(v is None for v in owned) or not recipe.clip_to_owned),
                  "clip_to_owned": recipe.clip_to_owned}
    metrics.update(write_block(out, recipe, S=S, T=T, B=B, R=R, atlas=atlas, index=index, planes=planes, occ=occ,
                               mlp=mlp, n_macroblocks=len(macro_ijk), block_meta={**block_meta, **(meta or {})},
                               floor=floor))
    metrics["time_write_s"] = time.perf_counter() - t0w

    t0e = time.perf_counter()
    if eval_cameras:
        metrics.update(eval_block(source, out, eval_cameras, owned_w, settings, recipe))
    metrics["time_eval_s"] = time.perf_counter() - t0e
    metrics["wall_s"] = time.perf_counter() - t_start
    # the artifact stays deterministic: times go to the returned metrics only
    write_json(out / "bake_log.json", _jsonable({k: v for k, v in metrics.items()
                                                 if not (k.startswith("time_") or k == "wall_s")}))
    return _jsonable(metrics)


def grid_sizes(source, recipe: Recipe) -> tuple[int, int, int, int]:
    """(S, T, B, R): sparse grid and triplane resolutions (the recipe's, else the source's),
    macroblock size and the finest resolution R (T, or S without triplanes); BadInput unless S is a
    multiple of B and T of S."""
    B = recipe.data_block_size
    S = int(recipe.sparse_grid_resolution if recipe.sparse_grid_resolution is not None else source.sparse_grid_resolution)
    T = int(recipe.triplane_resolution if recipe.triplane_resolution is not None else source.triplane_resolution)
    if S <= 0:
        raise BadInput(f"bake.sparse_grid_resolution: expected > 0, got {S}")
    if S % B:
        raise BadInput(f"bake.sparse_grid_resolution: {S} is not a multiple of data_block_size {B}")
    if T < 0 or (T > 0 and T % S):
        raise BadInput(f"bake.triplane_resolution: {T} is not a multiple of sparse_grid_resolution {S}")
    return S, T, B, T if T > 0 else S


def bake_occupancy(source, recipe: Recipe, o_world: np.ndarray, d_world: np.ndarray, owned: tuple, R: int,
                   settings: br.RenderSettings) -> tuple[np.ndarray, dict]:
    """The alive voxels (K, 3) (viewer-axes indices at resolution R) from the training rays, within
    the owned prism with ``clip_to_owned``, and the occupancy metrics."""
    center = np.asarray(source.center, dtype=np.float64)
    scale = float(source.scale)
    step = 4.0 / R / recipe.step_mult
    o_w = np.asarray(o_world, dtype=np.float64).reshape(-1, 3)
    d_w = np.asarray(d_world, dtype=np.float64).reshape(-1, 3)
    clip = owned if recipe.clip_to_owned else (None, None, None, None)
    o_l, d_l, t0, t1 = br.block_interval(o_w, d_w, np.zeros(len(o_w)), center, scale, clip)
    alive, info = occupancy_samples(source, o_l, d_l, t0, t1, step, recipe, settings, R)
    n_alive_seen = len(alive)
    if recipe.clip_to_owned and len(alive):
        owned_local = tuple(None if v is None else (float(v) - center[i // 2]) * scale for i, v in enumerate(owned))
        alive = alive[voxel_touches_owned(alive, R, owned_local)]
    return alive, {"occupancy_rays": info["n_rays"], "occupancy_samples": info["n_samples"],
                   "occupancy_alive_samples": info["n_alive_samples"], "occupancy_sampler": info["sampler"],
                   "alive_voxels": int(len(alive)), "alive_voxels_outside_owned": int(n_alive_seen - len(alive))}


def macroblocks(alive: np.ndarray, R: int, S: int, B: int) -> np.ndarray:
    """(n, 3) indices of the macroblocks (B^3 voxels of the sparse grid) holding an alive voxel, in
    C order over (b0, b1, b2)."""
    nb = S // B
    return np.argwhere(_pool(alive // (R // S), B, S)[:nb, :nb, :nb])


def bake_planes(source, alive: np.ndarray, T: int, lo: np.ndarray, hi: np.ndarray, recipe: Recipe) -> np.ndarray:
    """(3, T, T, 8) bytes of the triplanes (viewer plane k): texels within ``plane_dilation`` of an
    alive voxel's projection hold the source's plane values; dead texels stay byte 0 (raw -1e6)."""
    planes = np.zeros((3, T, T, 8), dtype=np.uint8)
    ax_c = -2.0 + (np.arange(T) + 0.5) * (4.0 / T)
    for k, (a, b) in enumerate(br.PLANE_AXES):
        m2 = np.zeros((T, T), dtype=bool)
        if len(alive):
            m2[alive[:, a], alive[:, b]] = True
        m2 = _max_filter_2d(m2, recipe.plane_dilation)
        ia, ib = np.nonzero(m2)
        if len(ia) == 0:
            continue
        pv = np.zeros((len(ia), 3))
        pv[:, a] = ax_c[ia]
        pv[:, b] = ax_c[ib]
        pt = pv @ M.T
        j = TRAIN_PLANE_OF_VIEWER_PLANE[k]
        uv = pt[:, [x for x in range(3) if x != j]]
        vals = _eval_batched(lambda q, j=j: source.plane_values(j, q), uv, recipe.batch)
        planes[k, ia, ib] = quantize(vals, lo, hi)
    return planes


def bake_atlas(source, macro_ijk: np.ndarray, S: int, B: int, lo: np.ndarray, hi: np.ndarray,
               recipe: Recipe) -> tuple[np.ndarray, np.ndarray]:
    """(atlas (W, H, D, 8) bytes, block index (nb, nb, nb, 3) int16, -1 = empty): each macroblock's
    (B+1)^3 voxels of the source's grid values (the apron repeats the neighbour's first layer) in
    the next atlas slot (:func:`atlas_layout`); padding blocks are raw 0 (byte 128)."""
    A = B + 1
    nb = S // B
    n_occ = len(macro_ijk)
    ax_, ay_, az_ = atlas_layout(n_occ, A)
    atlas = np.full((ax_ * A, ay_ * A, az_ * A, 8), 128, dtype=np.uint8)
    index = np.full((nb, nb, nb, 3), -1, dtype=np.int16)
    if n_occ:
        span = np.arange(A)
        local = np.stack(np.meshgrid(span, span, span, indexing="ij"), axis=-1).reshape(-1, 3)
        slots = np.stack(np.unravel_index(np.arange(n_occ), (ax_, ay_, az_)), axis=-1)
        index[macro_ijk[:, 0], macro_ijk[:, 1], macro_ijk[:, 2]] = slots
        per = max(1, recipe.batch // len(local))
        for s in range(0, n_occ, per):
            blk = macro_ijk[s:s + per]
            vox = (blk[:, None, :] * B + local[None]).reshape(-1, 3)
            zv = np.clip(-2.0 + (vox + 0.5) * (4.0 / S), -2.0, 2.0)
            vals = _eval_batched(source.grid_values, zv @ M.T, recipe.batch)
            q = quantize(vals, lo, hi).reshape(len(blk), A, A, A, 8)
            for n, sl in enumerate(slots[s:s + per]):
                atlas[sl[0] * A:(sl[0] + 1) * A, sl[1] * A:(sl[1] + 1) * A, sl[2] * A:(sl[2] + 1) * A] = q[n]
    return atlas, index


def write_block(out: Path, recipe: Recipe, *, S: int, T: int, B: int, R: int, atlas: np.ndarray, index: np.ndarray,
                planes: np.ndarray | None, occ: dict, mlp: dict, n_macroblocks: int, block_meta: dict,
                floor: br.Floor | None = None) -> dict:
    """The block's files (:func:`write_assets`, the floor's) and ``block.json``: the file list, sizes,
    VRAM estimate, render settings and floor, then ``block_meta`` (the block's identity and frame);
    returns the size metrics."""
    files = write_assets(out, S=S, T=T, B=B, atlas=atlas, index=index, planes=planes, occ=occ, mlp=mlp,
                         range_density=recipe.range_density, range_features=recipe.range_features)
    floor_meta = None
    if floor is not None:
        files += write_floor(out, floor)
        floor_meta = {"z": float(floor.z), "rect": [float(v) for v in floor.rect],
                      "width": int(floor.texels.shape[1]), "height": int(floor.texels.shape[0])}
    disk = {name: (out / name).stat().st_size for name in files}
    vram = estimate_vram(S=S, T=T, B=B, atlas_shape=atlas.shape[:3], mlp=mlp, R=R, floor=floor)
    A = B + 1
    nb = S // B
    write_json(out / "block.json", {
        "files": sorted(files), "bytes": int(sum(disk.values())), "vram_bytes": int(vram["total"]),
        "n_macroblocks": int(n_macroblocks),
        "render": {"step_mult": recipe.step_mult, "background": list(recipe.background)}, "floor": floor_meta,
        **block_meta})
    kinds = {"sparse_grid": sum(v for k, v in disk.items() if k.startswith("sparse_grid")),
             "planes": sum(v for k, v in disk.items() if k.startswith("plane_")),
             "occupancy": sum(v for k, v in disk.items() if k.startswith("occupancy_grid")),
             "floor": sum(v for k, v in disk.items() if k.startswith("floor_")),
             "json": disk.get("scene_params.json", 0)}
    return {"n_macroblocks": int(n_macroblocks), "n_macroblocks_total": int(nb ** 3),
            "macroblock_fraction": n_macroblocks / nb ** 3,
            "atlas_blocks": [atlas.shape[0] // A, atlas.shape[1] // A, atlas.shape[2] // A],
            "bytes": int(sum(disk.values())), "bytes_by_kind": kinds, "vram_bytes": int(vram["total"]),
            "vram_by_kind": vram, "n_files": len(files)}


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    return obj


def write_assets(out: Path, *, S: int, T: int, B: int, atlas: np.ndarray, index: np.ndarray, planes, occ: dict,
                 mlp: dict, range_density, range_features) -> list[str]:
    """Write the MERF file set (layout in docs/format.md §3); returns the file names."""
    files = []

    def put(name, px):
        write_png(out / name, px)
        files.append(name)

    if T > 0:
        for k in range(3):
            p = planes[k]  # [i_a, i_b, channel] -> PNG row i_b, column i_a
            put(f"plane_rgb_and_density_{k}.png", np.concatenate([p[..., 1:4], p[..., 0:1]], -1).transpose(1, 0, 2))
            put(f"plane_features_{k}.png", p[..., 4:8].transpose(1, 0, 2))
    W, H, D = atlas.shape[:3]
    for z in range(D):
        sl = atlas[:, :, z]
        put(f"sparse_grid_rgb_and_density_{z:03d}.png", np.concatenate([sl[..., 1:4], sl[..., 0:1]], -1).transpose(1, 0, 2))
        put(f"sparse_grid_features_{z:03d}.png", sl[..., 4:8].transpose(1, 0, 2))
    n = index.shape[0]
    idx = np.where(index < 0, 255, index).astype(np.uint8)
    put("sparse_grid_block_indices.png", idx.transpose(2, 1, 0, 3).reshape(n * n, n, 3))
    for f in OCC_FACTORS:
        g = occ[f].astype(np.uint8)
        v = g.shape[0]
        put(f"occupancy_grid_{f}.png", np.repeat(g.transpose(2, 1, 0)[..., None], 4, -1).reshape(v * v, v, 4))
    params = {
        "triplane_resolution": T, "triplane_voxel_size": 4.0 / T if T > 0 else 0.0,
        "sparse_grid_resolution": S, "sparse_grid_voxel_size": 4.0 / S,
        "range_features": list(map(float, range_features)), "range_density": list(map(float, range_density)),
        "data_block_size": B, "atlas_width": W, "atlas_height": H, "atlas_depth": D,
        "num_slices": D, "slice_depth": 1,
    }
    for i in range(3):
        params[f"{i}_weights"] = [[float(x) for x in row] for row in mlp[f"{i}_weights"]]
        params[f"{i}_bias"] = [float(x) for x in mlp[f"{i}_bias"]]
    write_json(out / "scene_params.json", params)
    files.append("scene_params.json")
    return files


def write_floor(out: Path, floor: br.Floor) -> list[str]:
    """The floor's two RGBA PNGs (row = y, column = x): rgb with alpha 255, and the 4 features."""
    t = floor.texels
    write_png(out / "floor_rgb.png", np.concatenate([t[..., :3], np.full_like(t[..., :1], 255)], -1))
    write_png(out / "floor_features.png", t[..., 3:7])
    return ["floor_rgb.png", "floor_features.png"]


def estimate_vram(*, S: int, T: int, B: int, atlas_shape, mlp: dict, R: int, floor: br.Floor | None = None) -> dict:
    """Texture bytes as MERF's viewer allocates them (see the module doc), and our floor's two RGBA
    textures."""
    W, H, D = atlas_shape
    atlas = W * H * D * (3 + 1 + 4)
    nb = S // B
    index = nb ** 3 * 3
    planes = 3 * T * T * (3 + 1 + 4) if T > 0 else 0
    occ = sum((-(-R // f)) ** 3 for f in OCC_FACTORS)
    mlp_b = 0
    for i in range(3):
        w = mlp[f"{i}_weights"]
        mlp_b += 4 * (-(-len(w) // 4) * 4) * (-(-len(w[0]) // 4) * 4)
    floor_b = 0 if floor is None else 8 * floor.texels.shape[0] * floor.texels.shape[1]
    return {"atlas": atlas, "block_indices": index, "planes": planes, "occupancy": occ, "mlp": mlp_b,
            "floor": floor_b, "total": atlas + index + planes + occ + mlp_b + floor_b}


# --------------------------------------------------------------------------- the floor


def fill_by_weight(values: np.ndarray, weight: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Push-pull fill (H, W, C): each texel keeps ``w`` of its value (w = weight clipped to [0, 1])
    and takes ``1 - w`` from the weighted average of the next coarser level, down to one texel,
    whose open part is ``fallback`` (C,). Example: [[a, .], [., .]] with weight [[1, 0], [0, 0]]
    fills every texel with a."""
    w = np.clip(weight, 0.0, 1.0)[..., None]
    h, wd = w.shape[:2]
    if h == 1 and wd == 1:
        return w * values + (1.0 - w) * fallback
    ph, pw = h + h % 2, wd + wd % 2
    vw = np.zeros((ph, pw, values.shape[-1]))
    ww = np.zeros((ph, pw, 1))
    vw[:h, :wd] = values * w
    ww[:h, :wd] = w
    sum4 = lambda a: a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]  # noqa: E731
    cw = sum4(ww)
    coarse = fill_by_weight(sum4(vw) / np.maximum(cw, 1e-12), cw[..., 0], fallback)
    up = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)[:h, :wd]
    return w * values + (1.0 - w) * up


def bake_floor(block: br.BakedBlock, cell, owned, ground_z: float, recipe: Recipe) -> br.Floor:
    """The block's floor (rule 7b of ``citymath.baked_render``): the plane ``floor_depth`` voxels
    under the ground over the block's ``cell`` (world xmin, xmax, ymin, ymax), ``floor_margin``
    voxels wider on the sides where the ``owned`` box is unbounded (the footprint's edge); its
    texels the baked block rendered straight down through the slab from ``floor_slab`` voxels above
    the ground to the floor, colour and features divided by the slab's opacity, open texels filled
    from their neighbours (:func:`fill_by_weight`; none at all: the background colour). Returns the
    floor and the share of its texels whose slab is more open than opaque (alpha < 0.5)."""
    voxel = block.voxel_size_to_use / block.scale  # world size of a finest-grid voxel in the unit cube
    grow = recipe.floor_margin * voxel
    open_side = [o is None or not math.isfinite(o) for o in owned]  # xmin, xmax, ymin, ymax
    x0, x1, y0, y1 = (float(c) + (grow if i % 2 else -grow) * open_side[i] for i, c in enumerate(cell))
    z_floor = float(ground_z) - recipe.floor_depth * voxel
    z_top = float(ground_z) + recipe.floor_slab * voxel
    n = recipe.floor_resolution
    long = max(x1 - x0, y1 - y0)
    w, h = max(2, math.ceil(n * (x1 - x0) / long)), max(2, math.ceil(n * (y1 - y0) / long))
    xs = x0 + (np.arange(w) + 0.5) * (x1 - x0) / w
    ys = y0 + (np.arange(h) + 0.5) * (y1 - y0) / h
    gx, gy = np.meshgrid(xs, ys)
    o = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z_top)], -1)
    o_l = (o - block.center) * block.scale
    d_l = np.broadcast_to(np.array([0.0, 0.0, -1.0]), o.shape)
    settings = br.RenderSettings(step_mult=recipe.step_mult)
    r = br.march(o_l, d_l, np.zeros(len(o)), np.full(len(o), (z_top - z_floor) * block.scale),
                 block.voxel_size_to_use / recipe.step_mult, br.baked_field_fn(block), settings)
    a = r["alpha"]
    vals = np.concatenate([r["rgb"], r["features"]], -1) / np.maximum(a, 1e-12)[:, None]
    fallback = np.concatenate([np.asarray(recipe.background, dtype=np.float64), np.zeros(4)])
    filled = fill_by_weight(vals.reshape(h, w, 7), a.reshape(h, w), fallback)
    texels = np.round(255.0 * np.clip(filled, 0.0, 1.0)).astype(np.uint8)
    return br.Floor(z=z_floor, rect=(x0, x1, y0, y1), texels=texels), float((a < 0.5).mean())


# --------------------------------------------------------------------------- loading


def load_floor(folder: Path | str, floor_meta: dict | None) -> br.Floor | None:
    """The floor of a block folder as ``block.json`` or a manifest entry describes it (None: none)."""
    if not floor_meta:
        return None
    folder = Path(folder)
    missing = [k for k in ("z", "rect", "width", "height") if k not in floor_meta]
    if missing:
        raise BadInput(f"{folder}: the floor's description has no {missing[0]!r}")
    rgb = read_png(folder / "floor_rgb.png", 4)
    feat = read_png(folder / "floor_features.png", 4)
    if rgb.shape[:2] != (floor_meta["height"], floor_meta["width"]) or feat.shape[:2] != rgb.shape[:2]:
        raise BadInput(f"{folder}: floor textures are not {floor_meta['width']}x{floor_meta['height']}")
    return br.Floor(z=float(floor_meta["z"]), rect=tuple(float(v) for v in floor_meta["rect"]),
                    texels=np.concatenate([rgb[..., :3], feat], -1))


def load_baked_block(folder: Path | str) -> br.BakedBlock:
    """Read a baked block folder back into arrays (only the files; block.json is optional)."""
    folder = Path(folder)
    p = read_json(folder / "scene_params.json", "scene_params.json")
    missing = [k for k in ("triplane_resolution", "sparse_grid_resolution", "range_features", "range_density",
                           "0_weights") if k not in p]
    if missing:
        raise BadInput(f"{folder / 'scene_params.json'}: missing key {missing[0]!r}")
    S, T = int(p["sparse_grid_resolution"]), int(p["triplane_resolution"])
    R = T if T > 0 else S
    block_indices = atlas = planes = None
    B = int(p.get("data_block_size", 8))
    if S > 0:
        nb = S // B
        img = read_png(folder / "sparse_grid_block_indices.png", 3)
        if img.shape != (nb * nb, nb, 3):
            raise BadInput(f"{folder / 'sparse_grid_block_indices.png'}: size {img.shape[1]}x{img.shape[0]}, "
                           f"expected {nb}x{nb * nb}")
        idx = img.reshape(nb, nb, nb, 3).transpose(2, 1, 0, 3).astype(np.int16)
        block_indices = np.where(idx[..., :1] == 255, np.int16(-1), idx)
        W, H, D = int(p["atlas_width"]), int(p["atlas_height"]), int(p["atlas_depth"])
        atlas = np.zeros((W, H, D, 8), dtype=np.uint8)
        for z in range(D):
            a = read_png(folder / f"sparse_grid_rgb_and_density_{z:03d}.png", 4).transpose(1, 0, 2)
            f = read_png(folder / f"sparse_grid_features_{z:03d}.png", 4).transpose(1, 0, 2)
            if a.shape[:2] != (W, H) or f.shape[:2] != (W, H):
                raise BadInput(f"{folder}: atlas slice {z} is not {W}x{H}")
            atlas[:, :, z, 0] = a[..., 3]
            atlas[:, :, z, 1:4] = a[..., :3]
            atlas[:, :, z, 4:8] = f
    if T > 0:
        planes = np.zeros((3, T, T, 8), dtype=np.uint8)
        for k in range(3):
            a = read_png(folder / f"plane_rgb_and_density_{k}.png", 4).transpose(1, 0, 2)
            f = read_png(folder / f"plane_features_{k}.png", 4).transpose(1, 0, 2)
            if a.shape[:2] != (T, T) or f.shape[:2] != (T, T):
                raise BadInput(f"{folder}: plane {k} is not {T}x{T}")
            planes[k, ..., 0] = a[..., 3]
            planes[k, ..., 1:4] = a[..., :3]
            planes[k, ..., 4:8] = f
    occ = {}
    for f in OCC_FACTORS:
        v = -(-R // f)
        if f == OCC_FACTORS[0] and not (folder / f"occupancy_grid_{f}.png").exists():
            continue  # a plain MERF block (no grid of ours): its factor-8 grid is the finest
        img = read_png(folder / f"occupancy_grid_{f}.png", 4)
        if img.shape != (v * v, v, 4):
            raise BadInput(f"{folder / f'occupancy_grid_{f}.png'}: size {img.shape[1]}x{img.shape[0]}, expected {v}x{v * v}")
        occ[f] = img[..., 0].reshape(v, v, v).transpose(2, 1, 0) > 0
    mlp = {k: p[k] for k in ("0_weights", "1_weights", "2_weights", "0_bias", "1_bias", "2_bias")}
    meta = read_json(folder / "block.json", "block.json") if (folder / "block.json").exists() else {}
    floor = load_floor(folder, meta.get("floor"))
    owned = tuple(meta.get("owned", [None] * 4))
    owned = tuple((-math.inf if v is None else float(v)) if i % 2 == 0 else (math.inf if v is None else float(v))
                  for i, v in enumerate(owned))
    return br.BakedBlock(sparse_grid_resolution=S, triplane_resolution=T, data_block_size=B,
                         range_density=tuple(p["range_density"]), range_features=tuple(p["range_features"]),
                         block_indices=block_indices, atlas=atlas, planes=planes, occupancy=occ, mlp=mlp,
                         center=np.asarray(meta.get("center", [0.0, 0.0, 0.0]), dtype=np.float64),
                         scale=float(meta.get("scale", 1.0)), owned=owned, block_id=str(meta.get("block", "")),
                         level=int(meta.get("level", 0)), floor=floor)


# --------------------------------------------------------------------------- metrics


def _sq_err(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> tuple[float, int]:
    """Sum of squared errors (over RGB, averaged per pixel) and pixel count within ``mask``."""
    d = ((np.clip(a, 0, 1) - np.clip(b, 0, 1)) ** 2).mean(-1)
    return float(d[mask].sum()), int(mask.sum())


def _pooled_psnr(sse: float, n: int) -> float | None:
    """PSNR of the pixels of all views together (a view with few pixels weighs little; the mean
    of per-view PSNRs would let one small view swing the metric by several dB). The MSE floor is
    ``psnr_np``'s: identical renders score 100 dB."""
    return mse_to_psnr(sse / n) if n else None


def eval_block(source, folder: Path, cameras: list, owned_w, settings: br.RenderSettings, recipe: Recipe) -> dict:
    """Baked vs trained on held-out views: both through ``march`` clipped to the owned prism, the
    trained field directly (with its own occupancy), the bake from its files. PSNR over the
    pixels the block covers (either alpha > 0.01) of all views pooled, and of each against the
    photo there; ``psnr_baked_vs_trained_views`` per view."""
    baked = load_baked_block(folder)
    baked.owned = owned_w
    settings = dataclasses.replace(settings, floor=False)  # the bake's fidelity to the fields alone
    mlp = baked.mlp
    err = {"bt": [0.0, 0], "bg": [0.0, 0], "tg": [0.0, 0]}
    per_view = []
    src_fn = source_field_fn(source, batch=recipe.batch)
    for K, c2w, w, h, img in cameras:
        rb = br.render_camera([baked], K, c2w, w, h, mlp, settings)
        rt = br.render_camera([baked], K, c2w, w, h, mlp, settings, field_fns=[src_fn])
        mask = (rb["alpha"] > 0.01) | (rt["alpha"] > 0.01)
        pairs = [("bt", rb["rgb"], rt["rgb"])]
        if img is not None:
            pairs += [("bg", rb["rgb"], img), ("tg", rt["rgb"], img)]
        for k, a, b in pairs:
            sse, n = _sq_err(a, b, mask)
            err[k][0] += sse
            err[k][1] += n
            if k == "bt":
                per_view.append(_pooled_psnr(sse, n))
    out = {"eval_views": len(cameras), "eval_pixels": err["bt"][1],
           "psnr_baked_vs_trained": _pooled_psnr(*err["bt"]), "psnr_baked_vs_trained_views": per_view}
    if err["bg"][1]:
        out["psnr_baked_vs_gt"] = _pooled_psnr(*err["bg"])
        out["psnr_trained_vs_gt"] = _pooled_psnr(*err["tg"])
    return out


# --------------------------------------------------------------------------- stage


def _training_rays(scene, block, max_rays: int) -> tuple[np.ndarray, np.ndarray]:
    """World rays through every pixel of the block's training views, evenly strided down to
    ``max_rays`` (the phase carries across views, so the stride is even over all of them).

    Every pixel, not only those that train the block (the partition's masks): a view shows the
    block's content in pixels whose ray trained a neighbour, and an eval view does the same. On
    toycity's blocks the masked pixels alone left holes: 1.3-1.6 dB lower baked-vs-trained PSNR."""
    cams = [scene.cameras[ci] for ci in block.cameras]
    total = sum(c.width * c.height for c in cams)
    stride = max(1, math.ceil(total / max_rays))
    os_, ds_, offset = [], [], 0
    for cam in cams:
        n = cam.width * cam.height
        pick = np.flatnonzero((np.arange(n) + offset) % stride == 0)
        offset = (offset + n) % stride
        o, d = cam.rays()
        os_.append(o.reshape(-1, 3)[pick])
        ds_.append(d.reshape(-1, 3)[pick])
    if not os_:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(os_), np.concatenate(ds_)


def _eval_views(scene, block, recipe: Recipe) -> list:
    cams = list(block.eval_cameras) or [i for i, c in enumerate(scene.cameras) if c.split == "eval"]
    views = []
    for ci in cams[: recipe.eval_max_views]:
        cam = scene.cameras[ci]
        K, w, h = cam.scaled_K(recipe.eval_scale)
        try:
            img = cam.load_image(recipe.eval_scale)
        except Exception:  # noqa: BLE001 - the photo is optional for the metric
            img = None
        views.append((K, cam.c2w, w, h, img))
    return views


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None) -> dict:
    """inputs: ``submodel`` (train_block / lod_distill / refine folder), ``scene``, ``partition``."""
    check_inputs(inputs, "bake", ["submodel", "scene", "partition"])
    from workers.ingest import Scene
    from workers.partition import Partition
    from workers.submodel import load_submodel

    scene = Scene.load(inputs["scene"])
    part = Partition.load(inputs["partition"])
    model = load_submodel(Path(inputs["submodel"]))
    mj = read_json(Path(inputs["submodel"]) / "model.json", "model.json")
    bid = recipe.block or mj.get("block") or mj.get("block_id") or (getattr(model, "meta", {}) or {}).get("block")
    if bid is None:
        raise BadInput(f"{inputs['submodel']}/model.json: no block id (set bake.block)")
    try:
        block = part.block(str(bid))
    except KeyError as e:
        raise BadInput(f"{inputs['partition']}/partition.json: {e.args[0]}") from None
    source = SubModelSource(model, center=block.center, scale=block.scale)
    o, d = _training_rays(scene, block, recipe.occupancy_max_rays)
    meta = {"cell": list(block.cell), "z_range": list(block.z_range), "parent": block.parent,
            "children": list(block.children), "ij": list(block.ij)}
    metrics = bake_block(source, Path(out), recipe, o_world=o, d_world=d, owned=block.owned, block_id=block.id,
                         level=block.level, meta=meta, eval_cameras=_eval_views(scene, block, recipe)
                         if recipe.eval_max_views > 0 else None, floor_at=(block.cell, scene.ground_z))
    check_fidelity(metrics, recipe.min_psnr)
    return metrics


def check_fidelity(metrics: dict, min_psnr: float) -> None:
    """The bake's guard: a block whose baked-vs-trained PSNR is below ``min_psnr`` lost what its
    field learned (holes, floaters, clipped values) and fails the run, naming the block."""
    got = metrics.get("psnr_baked_vs_trained")
    if min_psnr > 0 and got is not None and got < min_psnr:
        raise QualityError(
            f"{metrics.get('block')}: baked-vs-trained PSNR {got:.2f} dB < bake.min_psnr "
            f"{min_psnr:g} dB on {metrics.get('eval_views')} held-out views ({metrics.get('alive_voxels')} "
            f"alive voxels, {metrics.get('n_macroblocks')} macroblocks)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m workers.bake",
        description="Bake one block's submodel into MERF web assets (+ block.json, bake_log.json).",
        epilog="recipe keys (YAML/JSON file or --set KEY=VALUE):\n" + describe(Recipe, "  "),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output folder (created; must be empty)")
    p.add_argument("--submodel", required=True, help="submodel folder (model.safetensors, model.json)")
    p.add_argument("--scene", required=True, help="scene folder (ingest)")
    p.add_argument("--partition", required=True, help="partition folder")
    add_recipe_args(p, "bake")
    args = p.parse_args(argv)
    return cli_result(lambda: run(load_recipe(Recipe, args.recipe, args.set, "bake", section="bake"),
                                  {"submodel": Path(args.submodel), "scene": Path(args.scene),
                                   "partition": Path(args.partition)}, empty_output(args.out)))


if __name__ == "__main__":
    sys.exit(main())
