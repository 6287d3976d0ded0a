"""Stage ``partition``: a scene -> a block grid per level of detail, with each block's training rays.

Grid. Level 0 covers the scene's ground footprint (``recipe.footprint``: the robust xy extent of the
sparse points, or of where the training cameras' rays meet the ground) with ``recipe.grid`` blocks, or
with square blocks of ``recipe.block_size_m`` centred on the footprint, or one block. Ownership is by
(x, y) alone with half-open intervals ``[xmin, xmax) x [ymin, ymax)``; the outer ring is unbounded
outward, so every point of the plane has exactly one owner per level (the only exception: a region
whose block was dropped, listed in ``left_out``; ``owner`` returns -1 there).

Rays. A pixel's ray trains a block if its segment (t >= 0) passes through the block's prism: the
owned region (the core cell, unbounded outward for the outer ring) expanded by ``margin`` times the
level's cell size, between the block's z range (robust quantiles of the z of the points above the
expanded cell, always including the ground z = 0, padded by ``z_pad`` times the cell's longer side).
A camera trains (or, if held out, evaluates) the block when at least ``min_rays_per_camera`` of its
rays do so; those are the cameras that *see* the block. With ``far_rays``, a ray of such a camera that
passes through no prism of the level (sky above the footprint) also trains the outer block that owns
its far end, whose contracted far field must explain it.

Cost. Those rules are not evaluated pixel by pixel: a prism's pixels form one interval per image row
(it is convex), found from its projected outline with the exact ray test only on the columns within
two pixels of it (:func:`box_spans`), and the far rays per row from the columns no prism covers
(:func:`far_pieces`). A block's pixels are stored as runs ``[row, c0, c1]`` per camera, so the
artifact and the time grow with the image rows, not the pixels; the cameras are spread over CPUs
(``workers.common.parallel_map``: Ray tasks inside a Ray graph, a process pool standalone).

Min cameras. A level-0 block seen by fewer than ``min_cameras`` training cameras is merged into the
full-edge neighbour with the most cameras (so every block stays a rectangle of cells, and, when there
are levels of detail, inside one 2x2 group of the next level so the quadtree stays a tree), repeatedly;
one that has no such neighbour is dropped. Both are said in ``left_out``. A final level-0 block that
spans fewer than ``min_block_pixels`` pixels (sqrt of its cell area at focal length over distance, in
the best of the views that see it) means the grid is finer than the cameras can support: BadInput.

Levels of detail (``lod: auto``). Level l+1 merges 2x2 blocks of level l at the same grid resolution
per block, so it is fine enough for viewing distances at least 2^(l+1) times those that level 0 is
made for. The capture's viewing distances are the camera-to-block-centre distances of every (training
camera, level-0 block) pair, weighted by the pair's rays; with d_lo, d_hi their ``lod_quantile`` and
1 - ``lod_quantile`` quantiles, level l is built if d_hi >= 2^l d_lo, i.e. there are
1 + floor(log2(d_hi / d_lo)) levels, never more than it takes to reach a single block, nor
``max_levels``. Coarse blocks are distilled from their children, so they need no minimum of cameras
(their cameras and masks are still written, for evaluation and joint refinement); a coarse cell with
no children is dropped.

Pinned grid (input ``grid``: an earlier partition of a scene in the same frame, what
``ingest.frame_from`` gives a run, docs/design.md §2.6). Its levels (origin, cell, counts) and
footprint are kept, and with them the levels it left out, so new photos move no cell edge; the keys
that place the grid and pick the levels (``grid``, ``block_size_m``, ``footprint``,
``footprint_quantile``, ``lod``, ``max_levels``, ``lod_quantile``) are then not used. Everything
that depends on the photos is found again for the new scene: each cell's z range, the merges and
drops of the min-cameras rule, every block's cameras and pixels.
"""

from __future__ import annotations

import argparse
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from citymath.projection import runs_to_mask
from workers.common import (BadInput, Checkpointer, NpzWriter, add_recipe_args, check_inputs, cli_result, describe,
                            doc, load_recipe, parallel_map, read_json, staged, to_dict, write_json)
from workers.ingest import Scene

STAGE = "partition"
VERSION = 2
PARTITION_FORMAT = "cityweb.partition/2"
_CHUNK = 1 << 16  # rays per vectorized prism test


@dataclass(frozen=True)
class Recipe:
    grid: tuple[int, int] | None = doc("blocks [nx, ny] over the footprint (exclusive with block_size_m)", None)
    block_size_m: float | None = doc(
        "side of square blocks in world units (metres when ingest kept metric units), centred on the "
        "footprint; neither this nor grid: one block", None)
    footprint: Literal["points", "views"] = doc(
        "ground footprint: robust xy extent of the sparse points, or of where training rays meet the ground",
        "points")
    footprint_quantile: float = doc("fraction ignored at each end when measuring the footprint", 0.02)
    margin: float = doc("a block's prism for ray assignment is its cell expanded by this fraction of "
                        "the cell size on each side", 0.1)
    z_quantile: float = doc("fraction of the block's points ignored at each end of its z range", 0.01)
    z_pad: float = doc("z range padding, as a fraction of the cell's longer side", 0.05)
    min_rays_per_camera: int = doc("fewest rays through a block for a camera to train (or evaluate) it", 64)
    min_cameras: int = doc("fewest training cameras that must see a level-0 block; fewer: merged "
                           "into a neighbour or dropped", 5)
    min_block_pixels: float = doc(
        "fewest pixels a level-0 block must span in its best view; fewer: the grid is too fine", 16.0)
    far_rays: bool = doc("rays of a block's cameras that pass through no block of the level train the "
                         "outer block owning their far end (sky)", True)
    lod: Literal["auto", "full", "none"] = doc(
        "levels of detail: auto (as the viewing distances need), full (up to a single block), none", "auto")
    max_levels: int = doc("most levels, level 0 included", 8)
    lod_quantile: float = doc("viewing distances below/above these ray-weighted quantiles are ignored", 0.05)

    def validate(self) -> None:
        if self.grid is not None and self.block_size_m is not None:
            raise BadInput("grid and block_size_m: give one, not both")
        if self.grid is not None and not all(1 <= g <= 1024 for g in self.grid):
            raise BadInput(f"grid: expected two integers in [1, 1024], got {list(self.grid)}")
        if self.block_size_m is not None and not self.block_size_m > 0:
            raise BadInput(f"block_size_m: expected > 0, got {self.block_size_m}")
        for name in ("footprint_quantile", "z_quantile", "lod_quantile"):
            v = getattr(self, name)
            if not 0.0 <= v < 0.5:
                raise BadInput(f"{name}: expected a number in [0, 0.5), got {v}")
        if not 0.0 <= self.margin < 1.0:
            raise BadInput(f"margin: expected a number in [0, 1), got {self.margin}")
        if self.z_pad < 0:
            raise BadInput(f"z_pad: expected >= 0, got {self.z_pad}")
        if self.min_rays_per_camera < 1 or self.min_cameras < 1:
            raise BadInput("min_rays_per_camera and min_cameras: expected >= 1")
        if self.max_levels < 1:
            raise BadInput(f"max_levels: expected >= 1, got {self.max_levels}")


# ---------------------------------------------------------------------------------------------
# Partition API


@dataclass
class Level:
    level: int
    origin: tuple[float, float]
    cell: tuple[float, float]
    nx: int
    ny: int

    def edges(self, axis: int) -> np.ndarray:
        """Cell edges along x (0) or y (1): origin + k * cell, k = 0..n (the same floats everywhere)."""
        n = self.nx if axis == 0 else self.ny
        return self.origin[axis] + np.arange(n + 1, dtype=np.float64) * self.cell[axis]

    def to_json(self) -> dict:
        return {"level": self.level, "origin": list(self.origin), "cell": list(self.cell),
                "nx": self.nx, "ny": self.ny}


@dataclass
class Block:
    id: str
    level: int
    ij: tuple[int, int]
    span: tuple[int, int, int, int]  # cells [i0, i1) x [j0, j1) of its level
    cell: tuple[float, float, float, float]  # xmin xmax ymin ymax
    owned: tuple  # xmin xmax ymin ymax, None = unbounded
    z_range: tuple[float, float]
    center: tuple[float, float, float]
    scale: float
    parent: str | None = None
    children: list[str] = field(default_factory=list)
    cameras: list[int] = field(default_factory=list)
    camera_rays: list[int] = field(default_factory=list)
    eval_cameras: list[int] = field(default_factory=list)
    n_rays: int = 0
    view_px: float = 0.0

    def to_local(self, world: np.ndarray) -> np.ndarray:
        """Block local frame: (world - center) * scale, subtracted in float64, then float32."""
        return ((np.asarray(world, dtype=np.float64) - np.asarray(self.center)) * self.scale).astype(np.float32)

    def contains(self, x, y) -> np.ndarray:
        """Whether (x, y) lies in the owned region (half-open; None bounds are unbounded)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        x0, x1, y0, y1 = self.owned
        ok = ~(np.isnan(x) | np.isnan(y))
        if x0 is not None:
            ok &= x >= x0
        if x1 is not None:
            ok &= x < x1
        if y0 is not None:
            ok &= y >= y0
        if y1 is not None:
            ok &= y < y1
        return ok

    def to_json(self) -> dict:
        return {"id": self.id, "level": self.level, "ij": list(self.ij), "span": list(self.span),
                "cell": list(self.cell), "owned": list(self.owned), "z_range": list(self.z_range),
                "center": list(self.center), "scale": self.scale, "parent": self.parent,
                "children": list(self.children), "cameras": list(self.cameras),
                "camera_rays": list(self.camera_rays), "eval_cameras": list(self.eval_cameras),
                "n_rays": self.n_rays, "view_px": self.view_px}

    @classmethod
    def from_json(cls, d: dict) -> "Block":
        return cls(id=d["id"], level=int(d["level"]), ij=tuple(d["ij"]), span=tuple(d["span"]),
                   cell=tuple(d["cell"]), owned=tuple(d["owned"]), z_range=tuple(d["z_range"]),
                   center=tuple(d["center"]), scale=float(d["scale"]), parent=d.get("parent"),
                   children=list(d.get("children", [])), cameras=list(d.get("cameras", [])),
                   camera_rays=list(d.get("camera_rays", [])), eval_cameras=list(d.get("eval_cameras", [])),
                   n_rays=int(d.get("n_rays", 0)), view_px=float(d.get("view_px", 0.0)))


def prism_xy(owned, margin_xy) -> list[float]:
    """[xmin, xmax, ymin, ymax] of a block's prism: its owned region (``None``: unbounded) widened by
    ``margin_xy`` on every bounded side; unbounded sides stay infinite.

    >>> prism_xy((None, 10.0, 0.0, None), (1.0, 2.0))
    [-inf, 11.0, -2.0, inf]
    """
    mx, my = margin_xy
    return [-np.inf if owned[0] is None else owned[0] - mx, np.inf if owned[1] is None else owned[1] + mx,
            -np.inf if owned[2] is None else owned[2] - my, np.inf if owned[3] is None else owned[3] + my]


class Partition:
    """Blocks of every level, their ownership, and (from the folder) their per-camera pixel masks."""

    def __init__(self, levels: list[Level], blocks: list[Block], left_out: list[dict],
                 meta: dict | None = None, root: Path | None = None):
        self.levels, self.blocks, self.left_out = levels, blocks, left_out
        self.meta, self.root = dict(meta or {}), root
        self._index = {b.id: k for k, b in enumerate(blocks)}
        self._tables = []
        for lv in levels:
            t = np.full((lv.nx, lv.ny), -1, dtype=np.int64)
            for k, b in enumerate(blocks):
                if b.level == lv.level:
                    i0, i1, j0, j1 = b.span
                    t[i0:i1, j0:j1] = k
            self._tables.append(t)

    @classmethod
    def load(cls, folder: Path | str) -> "Partition":
        folder = Path(folder)
        data = read_json(folder / "partition.json", "partition.json")
        if data.get("format") != PARTITION_FORMAT:
            raise BadInput(f"{folder / 'partition.json'}: format {data.get('format')!r}, expected {PARTITION_FORMAT!r}")
        levels = [Level(d["level"], tuple(d["origin"]), tuple(d["cell"]), d["nx"], d["ny"]) for d in data["levels"]]
        blocks = [Block.from_json(b) for b in data["blocks"]]
        meta = {k: v for k, v in data.items() if k not in ("format", "levels", "blocks", "left_out")}
        return cls(levels, blocks, data.get("left_out", []), meta, folder)

    def save(self, folder: Path) -> None:
        obj = dict(self.meta)
        obj.update({"format": PARTITION_FORMAT, "levels": [lv.to_json() for lv in self.levels],
                    "blocks": [b.to_json() for b in self.blocks], "left_out": self.left_out})
        write_json(Path(folder) / "partition.json", obj)

    def block(self, id: str) -> Block:
        if id not in self._index:
            raise KeyError(f"no block {id!r} (known: {', '.join(b.id for b in self.blocks)})")
        return self.blocks[self._index[id]]

    def prism(self, b: Block) -> np.ndarray:
        """(6,) xmin xmax ymin ymax zmin zmax of block ``b``'s prism, as the partition cut it: its owned
        region widened by the recipe's ``margin`` of its level's cell, between its z range."""
        margin = float((self.meta.get("recipe") or {}).get("margin", 0.0))
        cell = self.levels[b.level].cell
        return np.array(prism_xy(b.owned, (margin * cell[0], margin * cell[1])) + list(b.z_range))

    def level_blocks(self, level: int) -> list[Block]:
        return [b for b in self.blocks if b.level == level]

    def owner(self, x, y, level: int = 0) -> np.ndarray:
        """Index into ``blocks`` of the block of ``level`` owning each (x, y); -1 for NaN or dropped."""
        lv = self.levels[level]
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        i = np.searchsorted(lv.edges(0)[1:-1], x, side="right")
        j = np.searchsorted(lv.edges(1)[1:-1], y, side="right")
        i, j = np.minimum(i, lv.nx - 1), np.minimum(j, lv.ny - 1)  # NaN sorts last; masked below
        out = self._tables[level][i, j]
        return np.where(np.isnan(x) | np.isnan(y), -1, out)

    def owner_ids(self, x, y, level: int = 0) -> np.ndarray:
        k = self.owner(x, y, level)
        ids = np.array([b.id for b in self.blocks] + [""], dtype=object)
        return ids[k]

    def owner_table(self, level: int) -> np.ndarray:
        """(nx, ny) index into ``blocks`` of the block owning each cell of ``level`` (-1: dropped)."""
        return self._tables[level]

    def mask(self, block_id: str, camera: int) -> np.ndarray:
        """Boolean HxW mask of the pixels of scene camera ``camera`` that train (or evaluate) the block."""
        if self.root is None:
            raise ValueError("partition has no folder")
        w, h = self.meta["image_sizes"][camera]
        with np.load(self.root / "masks" / f"{block_id}.npz", allow_pickle=False) as z:
            return runs_to_mask(z[f"cam_{camera}"], h, w)

    def summary(self) -> str:
        g = self.meta.get("grid", [self.levels[0].nx, self.levels[0].ny])
        fp = self.meta.get("footprint", {})
        lv0 = self.levels[0]
        lines = [f"partition: {g[0]}x{g[1]} grid of {lv0.cell[0]:.2f} x {lv0.cell[1]:.2f} blocks over "
                 f"x [{fp.get('min', [0, 0])[0]:.2f}, {fp.get('max', [0, 0])[0]:.2f}] "
                 f"y [{fp.get('min', [0, 0])[1]:.2f}, {fp.get('max', [0, 0])[1]:.2f}]; "
                 f"{len(self.levels)} level{'s' if len(self.levels) != 1 else ''}, {len(self.blocks)} blocks"]
        for b in self.blocks:
            x0, x1, y0, y1 = b.cell
            extra = f"  children {' '.join(b.children)}" if b.children else ""
            lines.append(f"  {b.id:<10} x [{x0:.1f}, {x1:.1f}] y [{y0:.1f}, {y1:.1f}] "
                         f"z [{b.z_range[0]:.1f}, {b.z_range[1]:.1f}]  {len(b.cameras)} cameras "
                         f"(+{len(b.eval_cameras)} eval)  {b.n_rays:,} rays{extra}")
        if self.left_out:
            lines.append("left out:")
            lines += [f"  {e['what']}: {e['reason']}" for e in self.left_out]
        return "\n".join(lines)


def summary(folder: Path | str) -> str:
    """Short text description of a partition artifact folder."""
    return Partition.load(folder).summary()


# ---------------------------------------------------------------------------------------------
# geometry


def prism_hits(o: np.ndarray, d: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, B) whether ray o + t d, t >= 0, has a segment of positive length inside each box.

    ``boxes`` (B, 6): xmin xmax ymin ymax zmin zmax, infinite bounds allowed. Slab test in float64."""
    P = len(d)
    out = np.empty((P, len(boxes)), dtype=bool)
    if len(boxes) == 0:
        return out
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for s in range(0, P, _CHUNK):
            dd = d[s:s + _CHUNK]
            inv = 1.0 / dd
            t0 = np.zeros((len(dd), len(boxes)))
            t1 = np.full((len(dd), len(boxes)), np.inf)
            for a in range(3):
                lo = (boxes[:, 2 * a] - o[a])[None, :] * inv[:, a:a + 1]
                hi = (boxes[:, 2 * a + 1] - o[a])[None, :] * inv[:, a:a + 1]
                t0 = np.fmax(t0, np.fmin(lo, hi))
                t1 = np.fmin(t1, np.fmax(lo, hi))
            out[s:s + _CHUNK] = t1 > t0
    return out


def pixel_dirs(cam, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(N, 3) float64 directions (z_cam = 1) of pixels (cols, rows) of ``cam``, by the formula and
    pixel centres of ``Camera.rays(normalize=False)``."""
    xc = (np.asarray(cols, dtype=np.float64) + 0.5 - cam.cx) / cam.fx
    yc = (np.asarray(rows, dtype=np.float64) + 0.5 - cam.cy) / cam.fy
    return np.stack([xc, yc, np.ones_like(xc)], axis=-1) @ cam.c2w[:, :3].T


def _ragged(starts: np.ndarray, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of every column in [starts[j], ends[j]) of every row j."""
    n = np.maximum(ends - starts, 0)
    rows = np.repeat(np.arange(len(n)), n)
    first = np.cumsum(n) - n
    return rows, starts[rows] + (np.arange(len(rows)) - first[rows])


def _on_surface(c: np.ndarray, box: np.ndarray, rel: float = 1e-6) -> bool:
    """Whether point ``c`` lies within ``rel`` (relative to its coordinates) of the box's surface."""
    tol = rel * (1.0 + float(np.max(np.abs(c))))
    lo, hi = box[0::2], box[1::2]
    within = (c >= lo - tol) & (c <= hi + tol)
    near = (np.abs(c - lo) <= tol) | (np.abs(c - hi) <= tol)
    return bool(np.all(within) and np.any(near))


def box_spans(cam, boxes: np.ndarray, delta: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi), each (B, H) int64: the pixels of row j of ``cam`` whose ray crosses box b
    (``prism_hits``) are columns [lo[b, j], hi[b, j]) (both 0 where none).

    A convex box is one interval per row; the box's projected outline (``citymath.projection``) says
    which columns are certainly inside, and only the columns within ``delta`` pixels of the outline
    get the exact ray test: the cost grows with the outline, not with the pixels."""
    from citymath.projection import box_image_hull, row_bands

    H, W = cam.height, cam.width
    R = np.asarray(cam.c2w, dtype=np.float64)[:, :3]
    lo = np.zeros((len(boxes), H), dtype=np.int64)
    hi = np.zeros((len(boxes), H), dtype=np.int64)
    for b, box in enumerate(np.asarray(boxes, dtype=np.float64).reshape(-1, 6)):
        if _on_surface(cam.center, box):  # the outline degenerates there: every pixel is in doubt
            c0, c1 = np.zeros(H, dtype=np.int64), np.full(H, W, dtype=np.int64)
            s0 = s1 = c0
        else:
            hull = box_image_hull(box, cam.center, R, cam.fx, cam.fy, cam.cx, cam.cy, W, H)
            c0, c1, s0, s1 = row_bands(hull, H, W, delta)
        ra, ca = _ragged(c0, s0)
        rb, cb = _ragged(s1, c1)
        rows, cols = np.concatenate([ra, rb]), np.concatenate([ca, cb])
        hit = prism_hits(cam.center, pixel_dirs(cam, cols, rows), box[None])[:, 0]
        l = np.where(s1 > s0, s0, W)
        h = np.where(s1 > s0, s1, 0)
        np.minimum.at(l, rows[hit], cols[hit])
        np.maximum.at(h, rows[hit], cols[hit] + 1)
        some = h > l
        lo[b], hi[b] = np.where(some, l, 0), np.where(some, h, 0)
    return lo, hi


#: seconds of work a parallel task should get at least (a Ray task or a pool worker starts in ~1 s)
TASK_WORK_S = 5.0


def _cameras_per_task(cams, n_boxes: int) -> int:
    """Cameras per parallel task: enough for ``TASK_WORK_S`` of box spans, at ~0.45 ms + 1 us per
    image row a prism (measured, orchestrator/costmodel.py)."""
    rows = max((c.height for c in cams), default=1)
    per_camera = max(n_boxes, 1) * (0.45e-3 + 1e-6 * rows)
    return max(1, math.ceil(TASK_WORK_S / per_camera))


def _span_counts(job) -> list[int]:
    cam, boxes = job
    lo, hi = box_spans(cam, boxes)
    return (hi - lo).sum(1).tolist()


def _gaps(lo: np.ndarray, hi: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, B + 1) column intervals [g0, g1) of each row that no span [lo[b], hi[b]) covers (g1 <= g0:
    none): sort the spans by start, and a gap opens where a start passes the furthest end so far."""
    empty = hi <= lo
    a = np.where(empty, width, lo).T
    b = np.where(empty, width, hi).T
    order = np.argsort(a, axis=1, kind="stable")
    a, b = np.take_along_axis(a, order, 1), np.take_along_axis(b, order, 1)
    reach = np.maximum.accumulate(b, axis=1)
    H = a.shape[0]
    g0 = np.concatenate([np.zeros((H, 1), dtype=np.int64), reach], 1)
    g1 = np.concatenate([a, np.full((H, 1), width, dtype=np.int64)], 1)
    return g0, g1


def _sign_breaks(cam, axis: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per row j: (k0, k1, first, last): the ray direction's component ``axis`` has the sign ``first``
    on columns [0, k0), is 0 on [k0, k1) and has the sign ``last`` on [k1, W). Along a row the
    component is affine in the column, so it changes sign once; the column is found from the line and
    confirmed with the exact directions of the columns around it."""
    H, W = cam.height, cam.width
    rows = np.arange(H)
    first = np.sign(pixel_dirs(cam, np.zeros(H), rows)[:, axis])
    last = np.sign(pixel_dirs(cam, np.full(H, W - 1), rows)[:, axis])
    k0 = np.where((first == last) & (first == 0), 0, W)
    k1 = np.full(H, W)
    turn = np.flatnonzero(first != last)
    if len(turn):
        R = cam.c2w[:, :3]
        yc = (turn + 0.5 - cam.cy) / cam.fy
        with np.errstate(divide="ignore", invalid="ignore"):
            col = (-(R[axis, 1] * yc + R[axis, 2]) / R[axis, 0]) * cam.fx + cam.cx - 0.5
        win = np.clip(np.floor(np.nan_to_num(col, nan=0.0, posinf=W, neginf=0))[:, None].astype(np.int64)
                      + np.arange(-3, 5)[None, :], 0, W - 1)
        sg = np.sign(pixel_dirs(cam, win.ravel(), np.repeat(turn, win.shape[1]))[:, axis]).reshape(win.shape)
        f, l = first[turn, None], last[turn, None]
        bad = ~((sg[:, 0] == f[:, 0]) & (sg[:, -1] == l[:, 0]))
        for a in np.flatnonzero(bad):  # the line missed the window: this row column by column
            j = turn[a]
            s = np.sign(pixel_dirs(cam, np.arange(W), np.full(W, j))[:, axis])
            k0[j], k1[j] = int(np.argmax(s != first[j])), int(np.argmax(s == last[j]))
        ok = ~bad
        n0 = np.argmax(sg != f, axis=1)
        n1 = np.argmax(sg == l, axis=1)
        k0[turn[ok]] = win[ok, n0[ok]]
        k1[turn[ok]] = win[ok, n1[ok]]
    return k0, k1, first, last


def far_pieces(cam, lo: np.ndarray, hi: np.ndarray, level: Level, table: np.ndarray, breaks=None):
    """The far rays of ``cam`` on one level: pixels whose ray crosses no prism of the level (no span of
    ``lo``/``hi``), each owned by the outer block its far end lies in (the level's last column or row
    the direction points to, the camera's own where that component is 0). Returns (rows, c0, c1,
    owner): runs of columns [c0, c1) of row ``rows`` and the block index owning them (-1: dropped).
    ``breaks``: the camera's ``(_sign_breaks(cam, 0), _sign_breaks(cam, 1))``, when already known."""
    H, W = cam.height, cam.width
    g0, g1 = _gaps(lo, hi, W)
    ic = int(np.clip(np.searchsorted(level.edges(0)[1:-1], cam.center[0], side="right"), 0, level.nx - 1))
    jc = int(np.clip(np.searchsorted(level.edges(1)[1:-1], cam.center[1], side="right"), 0, level.ny - 1))
    (kx0, kx1, xf, xl), (ky0, ky1, yf, yl) = breaks or (_sign_breaks(cam, 0), _sign_breaks(cam, 1))
    cuts = np.sort(np.stack([np.zeros(H, dtype=np.int64), kx0, kx1, ky0, ky1, np.full(H, W)], 1), axis=1)
    p0, p1 = cuts[:, :-1], cuts[:, 1:]  # (H, 5) pieces of constant direction signs
    sx = np.where(p0 < kx0[:, None], xf[:, None], np.where(p0 < kx1[:, None], 0, xl[:, None]))
    sy = np.where(p0 < ky0[:, None], yf[:, None], np.where(p0 < ky1[:, None], 0, yl[:, None]))
    fi = np.where(sx > 0, level.nx - 1, np.where(sx < 0, 0, ic))
    fj = np.where(sy > 0, level.ny - 1, np.where(sy < 0, 0, jc))
    owner = table[fi, fj]
    a = np.maximum(p0[:, :, None], g0[:, None, :])
    b = np.minimum(p1[:, :, None], g1[:, None, :])
    j, p, _ = np.nonzero(b > a)
    keep = b > a
    return j, a[keep], b[keep], owner[j, p]


def _camera_assignment(job) -> list[tuple]:
    """Per level: the prism spans of every block of the level in camera ``cam`` and its far pieces."""
    cam, specs, far_rays = job
    breaks = (_sign_breaks(cam, 0), _sign_breaks(cam, 1)) if far_rays else None  # the same on every level
    out = []
    for boxes, level, table in specs:
        lo, hi = box_spans(cam, boxes)
        out.append((lo, hi, far_pieces(cam, lo, hi, level, table, breaks) if far_rays else None))
    return out


def _weighted_quantile(v: np.ndarray, w: np.ndarray, q: float) -> float:
    order = np.argsort(v)
    v, w = v[order], w[order].astype(np.float64)
    c = np.cumsum(w) - 0.5 * w
    return float(np.interp(q * w.sum(), c, v))


@dataclass
class _Geo:
    """A block's geometry before its rays are known."""

    level: int
    span: tuple[int, int, int, int]
    cell: tuple[float, float, float, float]
    owned: tuple
    prism: np.ndarray  # (6,)
    z_range: tuple[float, float]


class _Builder:
    def __init__(self, scene: Scene, recipe: Recipe, levels: list[Level]):
        self.scene, self.recipe, self.levels = scene, recipe, levels
        self.P = scene.points
        self.z_default = (float(scene.bounds["min"][2]), float(scene.bounds["max"][2])) if scene.bounds else (
            float(np.min(self.P[:, 2])), float(np.max(self.P[:, 2])))

    def geo(self, level: int, span: tuple[int, int, int, int]) -> _Geo:
        lv, r = self.levels[level], self.recipe
        xe, ye = lv.edges(0), lv.edges(1)
        i0, i1, j0, j1 = span
        # a coarse cell reaching past the level-0 grid (odd counts) is clipped to it: the part beyond
        # lies in the unbounded outer ring anyway, and the local frame should not waste resolution on it
        x_end, y_end = self.levels[0].edges(0)[-1], self.levels[0].edges(1)[-1]
        xlo, xhi = xe[i0], min(xe[i1], x_end)
        ylo, yhi = ye[j0], min(ye[j1], y_end)
        cell = (float(xlo), float(xhi), float(ylo), float(yhi))
        owned = (None if i0 == 0 else float(xe[i0]), None if i1 >= lv.nx else float(xe[i1]),
                 None if j0 == 0 else float(ye[j0]), None if j1 >= lv.ny else float(ye[j1]))
        box = prism_xy(owned, (r.margin * lv.cell[0], r.margin * lv.cell[1]))
        sel = ((self.P[:, 0] >= box[0]) & (self.P[:, 0] <= box[1]) &
               (self.P[:, 1] >= box[2]) & (self.P[:, 1] <= box[3]))
        z = self.P[sel, 2]
        if len(z) >= 10:
            zlo, zhi = (float(v) for v in np.quantile(z, [r.z_quantile, 1.0 - r.z_quantile]))
        else:
            zlo, zhi = self.z_default
        zlo, zhi = min(zlo, self.scene.ground_z), max(zhi, self.scene.ground_z)
        pad = r.z_pad * max(xhi - xlo, yhi - ylo)
        zr = (zlo - pad, zhi + pad)
        return _Geo(level, span, cell, owned, np.array(box + list(zr)), zr)

    def seen_counts(self, cams: list[int], geos: list[_Geo]) -> np.ndarray:
        """(len(cams), len(geos)) number of each camera's rays through each prism."""
        boxes = np.array([g.prism for g in geos]).reshape(-1, 6)
        jobs = [(self.scene.cameras[k], boxes) for k in cams]
        counts = parallel_map(_span_counts, jobs, _cameras_per_task(self.scene.cameras, len(boxes)))
        return np.array(counts, dtype=np.int64).reshape(len(cams), len(geos))


def _footprint(scene: Scene, recipe: Recipe) -> tuple[np.ndarray, np.ndarray]:
    q = recipe.footprint_quantile
    if recipe.footprint == "points":
        xy = scene.points[:, :2]
        where = "sparse points"
    else:
        hits = []
        for cam in scene.train:
            o, d = cam.rays(scale=16.0 / max(cam.width, cam.height))
            o, d = o.reshape(-1, 3), d.reshape(-1, 3)
            down = d[:, 2] < -1e-9
            t = (scene.ground_z - o[down, 2]) / d[down, 2]
            ok = t > 0
            hits.append(o[down][ok, :2] + t[ok, None] * d[down][ok, :2])
        xy = np.concatenate(hits) if hits else np.zeros((0, 2))
        where = "ground hits of the training rays"
        if len(xy) == 0:
            raise BadInput("footprint=views: no training ray reaches the ground; use footprint: points")
    lo, hi = np.quantile(xy, q, axis=0), np.quantile(xy, 1.0 - q, axis=0)
    if not np.all(hi - lo > 0):
        raise BadInput(f"footprint: the {where} span no area ({lo.tolist()} .. {hi.tolist()})")
    return lo, hi


def _level_grids(lo, hi, recipe: Recipe) -> list[Level]:
    ext = hi - lo
    if recipe.grid is not None:
        nx, ny = recipe.grid
        cell = (float(ext[0] / nx), float(ext[1] / ny))
        origin = (float(lo[0]), float(lo[1]))
    elif recipe.block_size_m is not None:
        b = recipe.block_size_m
        nx, ny = (max(1, int(math.ceil(e / b - 1e-9))) for e in ext)
        if nx * ny > 1024 * 1024:
            raise BadInput(f"block_size_m {b}: {nx}x{ny} blocks; expected at most 1024 per side")
        c = (lo + hi) / 2
        cell = (float(b), float(b))
        origin = (float(c[0] - nx * b / 2), float(c[1] - ny * b / 2))
    else:
        nx, ny = 1, 1
        cell, origin = (float(ext[0]), float(ext[1])), (float(lo[0]), float(lo[1]))
    levels = [Level(0, origin, cell, nx, ny)]
    while levels[-1].nx > 1 or levels[-1].ny > 1:
        p = levels[-1]
        levels.append(Level(p.level + 1, origin, (p.cell[0] * 2.0, p.cell[1] * 2.0),
                            (p.nx + 1) // 2, (p.ny + 1) // 2))
    return levels


def _grid_desc(recipe: Recipe, lv: Level) -> str:
    if recipe.grid is not None:
        return f"partition.grid {list(recipe.grid)}"
    if recipe.block_size_m is not None:
        return f"partition.block_size_m {recipe.block_size_m:g} ({lv.nx}x{lv.ny} blocks)"
    return "partition (one block)"


def _bid(level: int, i: int, j: int) -> str:
    return f"L{level}_{i}_{j}"


# ---------------------------------------------------------------------------------------------
# stage


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None) -> dict:
    """Cut ``inputs["scene"]`` into blocks and levels (those of ``inputs["grid"]``, an earlier
    partition in the scene's frame, when given); write partition.json and masks/ (pixel runs) into ``out``."""
    check_inputs(inputs, "partition", ["scene"], optional=["grid"])
    scene = Scene.load(inputs["scene"])
    r = recipe
    cams = scene.cameras
    train = [k for k, c in enumerate(cams) if c.split == "train"]
    evals = [k for k, c in enumerate(cams) if c.split == "eval"]
    if not train:
        raise BadInput(f"{Path(inputs['scene']) / 'scene.json'}: no training cameras")
    sha = hashlib.sha256((Path(inputs["scene"]) / "scene.json").read_bytes()).hexdigest()
    left_out: list[dict] = []
    pinned, pinned_sha = pinned_grid(Path(inputs["grid"]), scene, sha) if "grid" in inputs else (None, None)
    if pinned is None:
        lo, hi = _footprint(scene, r)
        all_levels = _level_grids(lo, hi, r)
    else:
        all_levels = pinned.levels
        lo, hi = (np.asarray(pinned.meta["footprint"][k], dtype=np.float64) for k in ("min", "max"))
    lv0 = all_levels[0]
    B = _Builder(scene, r, all_levels)
    grid_desc = _grid_desc(r, lv0) if pinned is None else f"the pinned grid ({lv0.nx}x{lv0.ny} blocks)"
    Cs = np.array([cams[k].center for k in train])
    _refuse_hopeless_grid(r, B, cams, train, Cs, lo, hi, lv0, grid_desc)

    # level 0 before merging: which training cameras see each cell, with how many rays
    cells0 = [(i, j) for i in range(lv0.nx) for j in range(lv0.ny)]
    geo0 = {_bid(0, i, j): B.geo(0, (i, i + 1, j, j + 1)) for i, j in cells0}
    ids0 = list(geo0)
    counts0 = B.seen_counts(train, [geo0[b] for b in ids0])

    if pinned is None:
        n_levels, lod_info = _lod_levels(r, len(all_levels), [geo0[b] for b in ids0], counts0, Cs, grid_desc,
                                         left_out)
    else:  # the levels too are the pinned partition's, and why it built no more
        n_levels, lod_info = len(all_levels), pinned.meta.get("lod", {})
        left_out += [e for e in pinned.left_out if str(e.get("what", "")).startswith("LOD level")]
    levels = all_levels[:n_levels]
    spans, geos = _merge_weak_blocks(r, B, train, geo0, counts0, n_levels, grid_desc, left_out)
    final, children = _coarse_levels(B, levels, spans, geos, left_out)
    blocks = _blocks(final, children)
    if pinned is not None:  # a block the earlier partition has keeps its local frame (§2.7: warm starts)
        earlier = {b.id: b for b in pinned.blocks}
        for b in blocks:
            e = earlier.get(b.id)
            if e is not None and tuple(e.span) == tuple(b.span) and np.allclose(e.cell, b.cell, rtol=0, atol=0):
                b.center, b.scale = tuple(e.center), e.scale
    part = Partition(levels, blocks, left_out)
    by_level = [[k for k, b in enumerate(blocks) if b.level == l] for l in range(n_levels)]
    boxes = [np.array([final[k][1].prism for k in ks]) for ks in by_level]

    with staged(Path(out)) as tmp:
        total_px, unassigned_px = _assign_rays(r, cams, sorted(train + evals), part, by_level, boxes, tmp / "masks")
        worst = min((b for b in blocks if b.level == 0 and b.cameras), key=lambda b: b.view_px, default=None)
        if worst is not None and worst.view_px < r.min_block_pixels:
            raise BadInput(f"{grid_desc}: block {worst.id} spans at most {worst.view_px:.1f} pixels in "
                           f"the views that see it (expected >= {r.min_block_pixels:g}); the grid is finer "
                           "than the cameras can support")
        part.meta = {"grid": [lv0.nx, lv0.ny], "footprint": {"min": lo.tolist(), "max": hi.tolist()},
                     "image_sizes": [[c.width, c.height] for c in cams], "scene_sha256": sha,
                     "lod": lod_info, "recipe": to_dict(r),
                     "unassigned_ray_fraction": unassigned_px / max(total_px, 1)}
        if pinned is not None:  # only then: other partitions stay byte-identical
            part.meta["grid_from"] = {"partition_sha256": pinned_sha}
        part.save(tmp)
    return {"n_levels": n_levels, "n_blocks": len(blocks),
            "blocks_per_level": [len(ks) for ks in by_level],
            "n_rays": int(sum(b.n_rays for b in blocks if b.level == 0)),
            "unassigned_ray_fraction": unassigned_px / max(total_px, 1),
            "n_left_out": len(left_out), "grid": [lv0.nx, lv0.ny]}


def pinned_grid(folder: Path, scene: Scene, scene_sha: str) -> tuple[Partition, str]:
    """The earlier partition ``folder`` whose levels (origin, cell, nx, ny) and footprint a partition
    of ``scene`` (whose scene.json has digest ``scene_sha``) keeps, and its partition.json's sha256
    (docs/design.md §2.6). It must be in the scene's frame: cut from the scene whose frame the scene
    pins (scene.json ``frame``), or from this very scene."""
    where = folder / "partition.json"
    part = Partition.load(folder)
    frame = (scene.meta.get("frame") or {}).get("scene_sha256", scene_sha)
    cut_from = part.meta.get("scene_sha256")
    if cut_from != frame:
        raise BadInput(f"grid: {where} was cut from scene {str(cut_from)[:12]}, but this scene's frame is "
                       f"scene {frame[:12]}'s; a pinned grid needs the scene in its frame (ingest with "
                       "that run's scene as the frame)")
    if not part.levels or "footprint" not in part.meta:
        raise BadInput(f"{where}: expected levels and a footprint (a partition written by this stage)")
    return part, hashlib.sha256(where.read_bytes()).hexdigest()


def _refuse_hopeless_grid(r: Recipe, B: _Builder, cams, train: list[int], Cs: np.ndarray, lo: np.ndarray,
                          hi: np.ndarray, lv0: Level, grid_desc: str) -> None:
    """Cheap early refusal of a hopeless grid: even the nearest camera sees a cell at too few pixels."""
    side0 = math.sqrt(lv0.cell[0] * lv0.cell[1])
    zlo, zhi = B.z_default
    box_lo, box_hi = np.array([lo[0], lo[1], min(zlo, 0.0)]), np.array([hi[0], hi[1], max(zhi, 0.0)])
    dist = np.linalg.norm(np.maximum(0.0, np.maximum(box_lo - Cs, Cs - box_hi)), axis=1)
    f = np.array([math.sqrt(cams[k].fx * cams[k].fy) for k in train])
    best = float(np.max(f * side0 / np.maximum(dist, 1e-300)))
    if best < r.min_block_pixels:
        raise BadInput(f"{grid_desc}: a block spans at most {best:.1f} pixels in any view (expected >= "
                       f"{r.min_block_pixels:g}); the grid is finer than the cameras can support")


def _lod_levels(r: Recipe, n_struct: int, geos0: list[_Geo], counts0: np.ndarray, Cs: np.ndarray, grid_desc: str,
                left_out: list[dict]) -> tuple[int, dict]:
    """How many of the ``n_struct`` possible levels to build (see the module doc), and the viewing
    distances that decided it; the levels left out are said in ``left_out``."""
    lod_info: dict = {}
    if n_struct == 1:
        left_out.append({"what": "LOD levels", "reason": "the scene fits one block"})
        return 1, lod_info
    if r.lod == "none":
        n_levels = 1
        reasons = {l: "lod: none" for l in range(1, n_struct)}
    else:
        ci, bi = np.nonzero(counts0)
        if len(ci) == 0:
            raise BadInput(f"{grid_desc}: no training camera sees the footprint")
        centers = np.array([[(g.cell[0] + g.cell[1]) / 2, (g.cell[2] + g.cell[3]) / 2,
                             (g.z_range[0] + g.z_range[1]) / 2] for g in geos0])
        d = np.linalg.norm(Cs[ci] - centers[bi], axis=1)
        w = counts0[ci, bi]
        d_lo = _weighted_quantile(d, w, r.lod_quantile)
        d_hi = _weighted_quantile(d, w, 1.0 - r.lod_quantile)
        ratio = d_hi / max(d_lo, 1e-300)
        needed = 1 + int(math.floor(math.log2(max(ratio, 1.0))))
        lod_info = {"d_lo": d_lo, "d_hi": d_hi, "levels_needed": needed}
        target = n_struct if r.lod == "full" else needed
        n_levels = min(n_struct, target, r.max_levels)
        reasons = {l: (f"max_levels {r.max_levels}" if l < target else
                       f"no viewing distance needs it (ray-weighted camera-to-block distances "
                       f"{d_lo:.3g} .. {d_hi:.3g}, ratio {ratio:.2f} < {2 ** l})")
                   for l in range(n_levels, n_struct)}
    for l in range(n_levels, n_struct):
        left_out.append({"what": f"LOD level {l}", "reason": reasons[l]})
    return n_levels, lod_info


def _merge_weak_blocks(r: Recipe, B: _Builder, train: list[int], geo0: dict[str, _Geo], counts0: np.ndarray,
                       n_levels: int, grid_desc: str, left_out: list[dict]) -> tuple[dict, dict]:
    """The min-cameras rule on level 0: a block seen by too few cameras is merged into a full-edge
    neighbour (inside its LOD parent), else dropped. Returns the final blocks' spans and geometry."""
    min_rays = r.min_rays_per_camera
    ids0 = list(geo0)
    spans = {b: geo0[b].span for b in ids0}
    geos = dict(geo0)
    seen = {b: int(np.count_nonzero(counts0[:, k] >= min_rays)) for k, b in enumerate(ids0)}
    dropped: set[str] = set()
    absorbed: dict[str, list[str]] = {}

    def group_ok(sp):
        if n_levels == 1:
            return True
        return sp[0] >> 1 == (sp[1] - 1) >> 1 and sp[2] >> 1 == (sp[3] - 1) >> 1

    while True:
        weak = sorted((b for b in spans if b not in dropped and seen[b] < r.min_cameras),
                      key=lambda b: (seen[b], spans[b]))
        if not weak:
            break
        b = weak[0]
        i0, i1, j0, j1 = spans[b]
        cands = []
        for n, (a0, a1, c0, c1) in spans.items():
            if n == b or n in dropped:
                continue
            if ((c0, c1) == (j0, j1) and (a1 == i0 or a0 == i1)) or ((a0, a1) == (i0, i1) and (c1 == j0 or c0 == j1)):
                u = (min(i0, a0), max(i1, a1), min(j0, c0), max(j1, c1))
                if group_ok(u):
                    cands.append((-seen[n], spans[n], n, u))
        msg = f"{seen[b]} camera{'s' if seen[b] != 1 else ''} < min_cameras {r.min_cameras}"
        if not cands:
            dropped.add(b)
            also = f"; so are {', '.join(absorbed[b])}, merged into it" if absorbed.get(b) else ""
            left_out.append({"what": f"block {b}", "reason": f"{msg}, dropped (no neighbour to merge "
                             f"with{' inside its LOD parent' if n_levels > 1 else ''}){also}",
                             "owned": list(geos[b].owned)})
            continue
        _, _, n, u = min(cands)
        g = B.geo(0, u)
        cnt = B.seen_counts(train, [g])[:, 0]
        del spans[b], seen[b], geos[b]
        absorbed[n] = absorbed.get(n, []) + [b] + absorbed.pop(b, [])
        spans[n], geos[n], seen[n] = u, g, int(np.count_nonzero(cnt >= min_rays))
        left_out.append({"what": f"block {b}", "reason": f"{msg}, merged into {n}"})
    for b in dropped:
        del spans[b], geos[b]
    if not spans:
        raise BadInput(f"{grid_desc}: every block is seen by fewer than min_cameras {r.min_cameras} "
                       "training cameras")
    return spans, geos


def _coarse_levels(B: _Builder, levels: list[Level], spans: dict, geos: dict[str, _Geo],
                   left_out: list[dict]) -> tuple[list[tuple[str, _Geo]], dict[str, list[str]]]:
    """Every final block, level by level (a coarse cell with at least one child block), and each
    coarse block's children."""
    final: list[tuple[str, _Geo]] = sorted(((b, geos[b]) for b in spans), key=lambda t: t[1].span)
    children: dict[str, list[str]] = {}
    prev = final
    for lv in levels[1:]:
        cur = []
        for I in range(lv.nx):
            for J in range(lv.ny):
                bid = _bid(lv.level, I, J)
                kids = [c for c, g in prev if g.span[0] >> 1 == I and g.span[2] >> 1 == J]
                if not kids:
                    left_out.append({"what": f"block {bid}", "reason": "no child blocks (all dropped)"})
                    continue
                cur.append((bid, B.geo(lv.level, (I, I + 1, J, J + 1))))
                children[bid] = kids
        final += cur
        prev = cur
    return final, children


def _blocks(final: list[tuple[str, _Geo]], children: dict[str, list[str]]) -> list[Block]:
    """The partition's blocks (frame, children and parent), before their rays are assigned."""
    blocks = []
    for bid, g in final:
        x0, x1, y0, y1 = g.cell
        side = max(x1 - x0, y1 - y0)
        blocks.append(Block(id=bid, level=g.level, ij=(g.span[0], g.span[2]), span=g.span, cell=g.cell,
                            owned=g.owned, z_range=g.z_range,
                            center=((x0 + x1) / 2, (y0 + y1) / 2, (g.z_range[0] + g.z_range[1]) / 2),
                            scale=2.0 / side, children=children.get(bid, [])))
    parent = {c: p for p, kids in children.items() for c in kids}
    for b in blocks:
        b.parent = parent.get(b.id)
    return blocks


def _assign_rays(r: Recipe, cams, cameras: list[int], part: Partition, by_level: list[list[int]],
                 boxes: list[np.ndarray], runs: Path) -> tuple[int, int]:
    """Ray assignment of every block, every camera (cameras in parallel, ``parallel_map``): each
    block's pixel runs streamed into one npz per block under ``runs``, and each block's cameras, rays
    and best view size (``view_px``) filled in. Returns the training pixels and those no level-0
    block trains."""
    blocks, levels, min_rays = part.blocks, part.levels, r.min_rays_per_camera
    total_px = unassigned_px = 0
    seen_px = np.zeros(len(blocks))  # best view size (level 0 check)
    specs = [(boxes[l], levels[l], part.owner_table(l)) for l in range(len(by_level))]
    n_boxes = sum(len(b) for b in boxes)
    results = parallel_map(_camera_assignment, [(cams[k], specs, r.far_rays) for k in cameras],
                           _cameras_per_task(cams, n_boxes))
    runs.mkdir()
    writers = [NpzWriter(runs / f"{b.id}.npz") for b in blocks]
    try:
        for k, per_level in zip(cameras, results):
            cam = cams[k]
            is_train = cam.split == "train"
            for l, ks in enumerate(by_level):
                lo, hi, far = per_level[l]
                cnt = (hi - lo).sum(1)
                taken = [a for a in range(len(ks)) if cnt[a] >= min_rays]
                far_px = 0
                for a in taken:
                    bk = ks[a]
                    j = np.flatnonzero(hi[a] > lo[a])
                    rr = [np.stack([j, lo[a, j], hi[a, j]], 1)]
                    if far is not None:
                        fj, f0, f1, owner = far
                        mine = owner == bk
                        rr.append(np.stack([fj[mine], f0[mine], f1[mine]], 1))
                        far_px += int((f1[mine] - f0[mine]).sum())
                    run = np.concatenate(rr).astype(np.int32)
                    run = run[np.lexsort((run[:, 1], run[:, 0]))]
                    writers[bk].add(f"cam_{k}", run)
                    b = blocks[bk]
                    if is_train:
                        n = int((run[:, 2] - run[:, 1]).sum())
                        b.cameras.append(k)
                        b.camera_rays.append(n)
                        b.n_rays += n
                        dist = float(np.linalg.norm(np.asarray(b.center) - cam.center))
                        x0, x1, y0, y1 = b.cell
                        px = math.sqrt(cam.fx * cam.fy) * math.sqrt((x1 - x0) * (y1 - y0)) / max(dist, 1e-300)
                        seen_px[bk] = max(seen_px[bk], px)
                    else:
                        b.eval_cameras.append(k)
                if l == 0 and is_train:
                    g0, g1 = _gaps(lo[taken], hi[taken], cam.width)
                    free = int(np.maximum(g1 - g0, 0).sum())
                    total_px += cam.width * cam.height
                    unassigned_px += free - far_px
    finally:
        for w in writers:
            w.close()
    for bk, b in enumerate(blocks):
        b.view_px = float(seen_px[bk])
    return total_px, unassigned_px


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m workers.partition", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Cut an ingested scene into ground-plane blocks and LOD levels, with each block's pixels per camera (row runs).",
        epilog="recipe keys:\n" + describe(Recipe, "  "))
    ap.add_argument("--scene", required=True, help="scene folder (written by ingest)")
    ap.add_argument("--out", required=True, help="output folder (created; must be empty)")
    ap.add_argument("--grid", metavar="DIR", help="an earlier partition folder whose block grid and levels to "
                                                  "keep (the scene must be in its frame: ingest --frame); the "
                                                  "recipe keys that place a grid and pick levels are then not used")
    add_recipe_args(ap)
    ap.add_argument("--summary", action="store_true", help="print the partition summary after the run")
    args = ap.parse_args(argv)
    inputs = {"scene": Path(args.scene), **({"grid": Path(args.grid)} if args.grid else {})}
    rc = cli_result(lambda: run(load_recipe(Recipe, args.recipe, args.set, "partition"), inputs, Path(args.out)))
    if rc == 0 and args.summary:
        print(summary(args.out))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
