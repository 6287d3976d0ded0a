"""The data that trains one block: its view of the scene, gathered once (docs/design.md §7.1, §2.7).

A block is trained by a small part of the scene: the masked pixels of the cameras that see it (the
partition's masks), their sparse depth targets and near bounds, its held-out views, and the
occupancy prior that the sparse points give its local grid. :func:`gather` computes exactly that
from the whole scene and partition (:class:`BlockData`); ``save``/``load`` keep it as a folder
(``data.json`` and a deterministic ``data.npz``), the output of the ``gather`` stage. So a block's
training reads only its own data, and its cache key follows that data's content: a new photo that
does not see the block leaves the gathered folder, and so train_block's key, byte-identical.

- :class:`BlockInfo`, :func:`find_block`: the block's local frame, from the partition;
- :class:`Rays`, :class:`Batch`, :class:`EvalView`, :func:`local_rays`: training pixels (rays on
  demand, ``workers.rays.PixelRays``) with their sparse depth targets, and held-out views;
- :class:`HeightField`, :func:`geometry_prior`: the occupancy prior from the sparse points.

One failure policy: a file that is missing or does not fit is a ``BadInput`` naming it.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from workers.common import BadInput, NpzWriter, read_json, write_json
from workers.rays import BlockMasks, PixelRays, RaySet, cache_pixels, sparse_depth_targets, to_local

FORMAT = "cityweb.block_data/1"
DATA_JSON, DATA_NPZ = "data.json", "data.npz"
#: the train recipe's fields that decide a block's data (the rest decide how it is trained)
RECIPE_FIELDS = ("occupancy_resolution", "prior_margin", "prior_radius", "pixel_cache_mb", "seed")


@dataclass
class BlockInfo:
    id: str
    center: np.ndarray  # (3,) float64
    scale: float
    cell: list
    z_range: list


@dataclass
class Batch:
    """A batch of training rays in the block-local frame."""

    origins: torch.Tensor  # (n, 3) float32
    dirs: torch.Tensor  # (n, 3) float32, unit
    rgb: torch.Tensor  # (n, 3) float32
    depth_s: torch.Tensor  # (n,) float32 contracted arc length of a sparse point, NaN where none
    t_min: torch.Tensor  # (n,) float32 near bound of the ray's camera (block-local distance)
    slot: torch.Tensor  # (n,) int64 the ray's camera (index into the block's training cameras)


def local_rays(rs: RaySet, center: np.ndarray, scale: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World rays -> block-local float32 origins, unit directions and near bounds (the float64
    subtraction first, docs/design.md §3.2)."""
    from citymath.composite import world_to_local

    o = world_to_local(rs.o, center, scale)
    d = rs.d.float()
    return o, d / d.norm(dim=-1, keepdim=True), (rs.near * scale).float()


class Rays:
    """The block's training pixels (rays on demand, ``workers.rays.PixelRays``) and the sparse
    depth targets of the few that have one (ray index -> contracted arc length)."""

    def __init__(self, pixels: PixelRays, center: np.ndarray, scale: float, depth_idx: torch.Tensor,
                 depth_s: torch.Tensor):
        self.pixels, self.center, self.scale = pixels, center, scale
        self.depth_idx, self.depth_s = depth_idx, depth_s  # sorted int64, float32

    def __len__(self) -> int:
        return len(self.pixels)

    def depth_of(self, idx: torch.Tensor) -> torch.Tensor:
        if len(self.depth_idx) == 0:
            return torch.full((len(idx),), float("nan"))
        pos = torch.searchsorted(self.depth_idx, idx).clamp(max=len(self.depth_idx) - 1)
        return torch.where(self.depth_idx[pos] == idx, self.depth_s[pos], torch.tensor(float("nan")))

    def batch(self, idx: torch.Tensor) -> Batch:
        rs = self.pixels.take(idx)
        o, d, t_min = local_rays(rs, self.center, self.scale)
        return Batch(o, d, rs.rgb, self.depth_of(idx), t_min, self.pixels.camera_of(idx.long()))


@dataclass
class EvalView:
    name: str
    image: torch.Tensor  # (H, W, 3)
    mask: torch.Tensor  # (H, W) bool
    pixels: PixelRays  # the masked pixels, rays on demand
    center: np.ndarray
    scale: float

    def local_rays(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Block-local float32 origins, unit directions and near bounds of the masked pixels."""
        return local_rays(self.pixels.take(torch.arange(len(self.pixels))), self.center, self.scale)


def _attr(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def find_block(partition_dir: Path, block_id: str):
    """(Partition object, the block) from a partition folder (BadInput naming the id otherwise)."""
    from workers.partition import Partition

    part = Partition.load(partition_dir)
    blocks = list(_attr(part, "blocks", []))
    for b in blocks:
        if str(_attr(b, "id")) == block_id:
            info = BlockInfo(id=block_id, center=np.asarray(_attr(b, "center"), dtype=np.float64).reshape(3),
                             scale=float(_attr(b, "scale")), cell=list(_attr(b, "cell")),
                             z_range=list(_attr(b, "z_range")))
            return part, b, info
    known = ", ".join(str(_attr(b, "id")) for b in blocks)
    raise BadInput(f"{Path(partition_dir) / 'partition.json'}: block {block_id!r} not found (blocks: {known})")


def _camera(cams: list, ci: int, partition_dir: Path, block_id: str):
    if not 0 <= ci < len(cams):
        raise BadInput(f"{Path(partition_dir) / 'partition.json'}: block {block_id!r} names camera {ci}, "
                       f"the scene has {len(cams)}")
    return cams[ci]


def gather(scene_dir: Path, partition_dir: Path, block_id: str, recipe, log=print) -> BlockData:
    """Everything that trains block ``block_id``, in its local frame, from the whole scene and
    partition (``recipe``: a ``workers.gather.Recipe`` or a train_block recipe, which has its fields)."""
    from citymath.sampling import OccupancyGrid, contracted_distance, ray_segments
    from workers.ingest import Scene

    scene = Scene.load(scene_dir)
    part, block, info = find_block(partition_dir, block_id)
    train_cams = [int(c) for c in _attr(block, "cameras")]
    eval_cams = [int(c) for c in (_attr(block, "eval_cameras") or [])]
    masks = BlockMasks(partition_dir, block_id)
    pts_local = to_local(scene.points, info.center, info.scale) if len(scene.points) else np.zeros((0, 3))
    ground_local = (float(scene.ground_z) - info.center[2]) * info.scale
    core_cell = 4.0 / recipe.occupancy_resolution  # an occupancy cell's side in the core cube [-1, 1]
    heights = HeightField(pts_local, ground_local, 2 * core_cell)
    cams = scene.cameras
    near_of, depth_at = {}, {}  # per camera: near bound, (sorted pixel index, distance) of its sparse depth
    for ci in train_cams:
        cam = _camera(cams, ci, partition_dir, block_id)
        m = masks.get(ci, cam).reshape(-1)
        if not m.any():
            continue
        dep, near = sparse_depth_targets(pts_local, cam, info.center, info.scale, heights, clearance=core_cell)
        near_of[ci] = near / info.scale
        flat = np.flatnonzero(m & np.isfinite(dep.reshape(-1)))
        depth_at[ci] = (flat, dep.reshape(-1)[flat])
    if not near_of:
        raise BadInput(f"{masks.path}: block {block_id!r} has no training pixels")
    pixels = PixelRays.from_masks(scene, list(near_of), lambda k: masks.get(k, cams[k]), near_of.__getitem__,
                                  limit=cache_pixels(recipe.pixel_cache_mb), seed=recipe.seed)
    dep_idx, dep_t = [], []
    for a, ci in enumerate(near_of):  # the held pixels that have a sparse depth target (slot a: camera ci)
        flat, t = depth_at[ci]
        where, ok = pixels.find(a, flat)
        dep_idx.append(where)
        dep_t.append(t[ok])
    idx = torch.from_numpy(np.concatenate(dep_idx).astype(np.int64))
    depth_s = torch.zeros(len(idx))
    if len(idx):
        o, d, t_min = local_rays(pixels.take(idx), info.center, info.scale)
        segs = ray_segments(o, d, t_min)
        depth_s = contracted_distance(segs, torch.from_numpy(np.concatenate(dep_t))).float()
    rays = Rays(pixels, info.center, info.scale, idx, depth_s)

    evals = []
    for ci in eval_cams:
        cam = _camera(cams, ci, partition_dir, block_id)
        m = masks.get(ci, cam)
        if m.sum() < 16:
            continue
        _, near = sparse_depth_targets(pts_local, cam, info.center, info.scale, heights, clearance=core_cell)
        px = PixelRays.from_masks(scene, [ci], lambda k: m, lambda k: near / info.scale)
        evals.append(EvalView(cam.name, torch.from_numpy(cam.load_image()).float(), torch.from_numpy(m), px,
                              info.center, info.scale))
    prior = geometry_prior(OccupancyGrid(recipe.occupancy_resolution, 1.0), pts_local, ground_local,
                           recipe.prior_margin * core_cell, recipe.prior_radius * core_cell)
    log(f"block {block_id}: {len(rays)} training rays from {len(near_of)} views, "
        f"{len(idx)} with sparse depth; {len(evals)} eval views; {len(pts_local)} points")
    return BlockData(info, ground_local, rays, evals, prior, recipe_fields(recipe),
                     own_points_digest(scene.points, part.prism(block)))


def own_points_digest(points: np.ndarray, box: np.ndarray) -> str:
    """sha256 of the sparse points (world, float64) in ``box`` (the block's prism,
    ``Partition.prism``), sorted so that their order in the scene does not count. What a block's own
    content is, beside its photos (:func:`same_own_content`)."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    lo, hi = box[0::2], box[1::2]
    inside = P[np.all((P >= lo) & (P <= hi), axis=1)]
    inside = inside[np.lexsort(inside.T[::-1])]
    return hashlib.sha256(np.ascontiguousarray(inside).tobytes()).hexdigest()


def same_own_content(now: BlockData, before: BlockData) -> bool:
    """Whether a block's own content is what it was in ``before`` (an earlier run's data of it, on
    the same pinned grid): the same frame, prism and recipe, the same photos as they were (poses,
    intrinsics, the same pixels and colours, in order), the same held-out views, and the same
    sparse points in its prism. What may differ is only what the rest of the scene lends it: the
    prior's far field, its photos' near bounds and the depth targets of rays that end beyond it
    (docs/design.md §2.7)."""
    a, b = now.rays.pixels, before.rays.pixels
    if not (now.own_points and now.own_points == before.own_points and now.recipe == before.recipe
            and _info_json(now.info) == _info_json(before.info)
            and [_camera_json(c) for c in a.cams] == [_camera_json(c) for c in b.cams]
            and all(torch.equal(x, y) for x, y in ((a.starts, b.starts), (a.pix, b.pix), (a.rgb8, b.rgb8)))
            and len(now.evals) == len(before.evals)):
        return False
    return all(_camera_json(u.pixels.cams[0]) == _camera_json(v.pixels.cams[0]) and torch.equal(u.mask, v.mask)
               and torch.equal(u.image, v.image) for u, v in zip(now.evals, before.evals))


def _info_json(i: BlockInfo) -> dict:
    return {"id": i.id, "center": [float(c) for c in i.center], "scale": float(i.scale),
            "cell": [float(c) for c in i.cell], "z_range": [float(c) for c in i.z_range]}


def recipe_fields(recipe) -> dict:
    """The :data:`RECIPE_FIELDS` of a train_block or gather recipe."""
    return {f: getattr(recipe, f) for f in RECIPE_FIELDS}


@dataclass
class BlockData:
    """A block's training data (:func:`gather`): its frame, the block-local ground height, training
    rays, held-out views, the occupancy prior (R^3 bool) and the recipe fields it was gathered with.
    Nothing of the scene as a whole (its point count, camera indices, file names): a change elsewhere
    in the scene must leave a block's data the same bytes."""

    info: BlockInfo
    ground_local: float
    rays: Rays
    evals: list[EvalView]
    prior: torch.Tensor
    recipe: dict
    own_points: str = ""  # sha256 of the sparse points in the block's prism (:func:`own_points_digest`)

    def save(self, folder: Path) -> None:
        """``data.json`` (frame, cameras, counts, recipe) and ``data.npz`` (every array, bit for bit)."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        px = self.rays.pixels
        w = NpzWriter(folder / DATA_NPZ)
        for k, v in (("starts", px.starts), ("pix", px.pix), ("rgb8", px.rgb8), ("near", px.near),
                     ("depth_idx", self.rays.depth_idx), ("depth_s", self.rays.depth_s)):
            w.add(k, v.numpy())
        w.add("prior", np.packbits(self.prior.cpu().numpy().reshape(-1)))
        for i, v in enumerate(self.evals):
            w.add(f"eval{i}_image", v.image.numpy())
            w.add(f"eval{i}_mask", v.mask.numpy())
            w.add(f"eval{i}_pix", v.pixels.pix.numpy())
            w.add(f"eval{i}_rgb8", v.pixels.rgb8.numpy())
            w.add(f"eval{i}_near", v.pixels.near.numpy())
        w.close()
        write_json(folder / DATA_JSON, {
            "format": FORMAT,
            "block": _info_json(self.info), "own_points_sha256": self.own_points,
            "ground_local": float(self.ground_local), "prior_resolution": int(self.prior.shape[0]),
            "recipe": self.recipe,
            "cameras": [_camera_json(c) for c in px.cams],
            "eval_views": [_camera_json(v.pixels.cams[0]) for v in self.evals]})

    @classmethod
    def load(cls, folder: Path) -> "BlockData":
        """A folder :meth:`save` wrote (BadInput naming the file if it is not one)."""
        def _camera(c: dict) -> Camera:
            return Camera(**{**c, "c2w": np.asarray(c["c2w"], dtype=np.float64).reshape(3, 4)})

        from workers.ingest import Camera

        folder = Path(folder)
        meta = read_json(folder / DATA_JSON, DATA_JSON)
        if meta.get("format") != FORMAT:
            raise BadInput(f"{folder / DATA_JSON}: format {meta.get('format')!r}, expected {FORMAT!r}")
        try:
            with np.load(folder / DATA_NPZ, allow_pickle=False) as z:
                a = {k: z[k] for k in z.files}
            b = meta["block"]
            info = BlockInfo(b["id"], np.asarray(b["center"], dtype=np.float64), float(b["scale"]), list(b["cell"]),
                             list(b["z_range"]))
            cams = [_camera(c) for c in meta["cameras"]]
            t = {k: torch.from_numpy(a[k]) for k in ("starts", "pix", "rgb8", "depth_idx", "depth_s")}
            pixels = PixelRays(cams, t["starts"], t["pix"], t["rgb8"], a["near"])
            rays = Rays(pixels, info.center, info.scale, t["depth_idx"], t["depth_s"])
            evals = []
            for k, c in enumerate(meta["eval_views"]):
                pix = torch.from_numpy(a[f"eval{k}_pix"])
                px = PixelRays([_camera(c)], torch.tensor([0, len(pix)]), pix, torch.from_numpy(a[f"eval{k}_rgb8"]),
                               a[f"eval{k}_near"])
                evals.append(EvalView(c["name"], torch.from_numpy(a[f"eval{k}_image"]),
                                      torch.from_numpy(a[f"eval{k}_mask"]), px, info.center, info.scale))
            r = int(meta["prior_resolution"])
            prior = torch.from_numpy(np.unpackbits(a["prior"])[:r ** 3].astype(bool).reshape(r, r, r))
        except (OSError, KeyError, TypeError, ValueError) as e:
            raise BadInput(f"{folder / DATA_NPZ}: not a block's data ({e})") from None
        return cls(info, float(meta["ground_local"]), rays, evals, prior, meta["recipe"],
                   meta.get("own_points_sha256", ""))


def fresh_cameras(now: BlockData, before: BlockData) -> list[int]:
    """Slots of ``now``'s training cameras that ``before`` (the data an earlier submodel of the
    block trained on) did not hold as they are now: a new name, another pose or intrinsics, or
    another colour at a pixel both hold (the photo re-shot). Pixels only one of them holds do not
    count: a pixel budget (``cache_pixels``) draws another subset of a photo when the photo count
    changes (docs/design.md §2.7).

    >>> from workers.ingest import Camera
    >>> cam = lambda n, x=0.0: Camera(n, 2, 1, 1.0, 1.0, 1.0, 0.5, np.array([[1, 0, 0, x], [0, 1, 0, 0], [0, 0, 1, 0.0]]))
    >>> def data(cams, rgb):
    ...     px = PixelRays(cams, torch.arange(0, 2 * len(cams) + 1, 2), torch.tensor([0, 1] * len(cams)),
    ...                    torch.tensor(rgb, dtype=torch.uint8), np.ones(len(cams)))
    ...     return BlockData(None, 0.0, Rays(px, np.zeros(3), 1.0, torch.zeros(0), torch.zeros(0)), [], None, {})
    >>> before = data([cam("a"), cam("b"), cam("c")], [[0, 0, 0]] * 6)
    >>> fresh_cameras(data([cam("a"), cam("b", 1.0), cam("c"), cam("d")], [[0, 0, 0]] * 5 + [[9, 0, 0]] + [[0, 0, 0]] * 2), before)
    [1, 2, 3]
    """
    was = before.rays.pixels
    slot = {c.name: k for k, c in enumerate(was.cams)}
    px = now.rays.pixels
    out = []
    for k, c in enumerate(px.cams):
        j = slot.get(c.name)
        if j is None or _camera_json(was.cams[j]) != _camera_json(c):
            out.append(k)
            continue
        a, b = slice(int(px.starts[k]), int(px.starts[k + 1])), slice(int(was.starts[j]), int(was.starts[j + 1]))
        _, ia, ib = np.intersect1d(px.pix[a].numpy(), was.pix[b].numpy(), assume_unique=True, return_indices=True)
        if not np.array_equal(px.rgb8[a].numpy()[ia], was.rgb8[b].numpy()[ib]):
            out.append(k)
    return out


def _camera_json(c) -> dict:
    return {"name": c.name, "width": int(c.width), "height": int(c.height), "fx": float(c.fx), "fy": float(c.fy),
            "cx": float(c.cx), "cy": float(c.cy), "c2w": np.asarray(c.c2w, dtype=np.float64).tolist()}


# ------------------------------------------------------------------------------- the geometry prior


class HeightField:
    """Max height of the sparse points over a horizontal grid (block-local units): each column holds
    the highest point within ``radius``; columns with none within 3 ``radius`` hold the ground.
    ``lookup(xy)`` (..., 2) -> (...,); outside the points' extent: the ground."""

    def __init__(self, points_local: np.ndarray, ground: float, radius: float):
        self.ground = float(ground)
        pts = torch.from_numpy(np.asarray(points_local, dtype=np.float64)).reshape(-1, 3)
        self.empty = len(pts) == 0
        self.cell = max(radius / 2, 1e-4)
        if self.empty:
            return
        cell = self.cell
        self.lo = pts[:, :2].min(0).values - 4 * radius
        hi = pts[:, :2].max(0).values + 4 * radius
        self.n = ((hi - self.lo) / cell).ceil().long().clamp(min=1, max=4096)
        n0, n1 = int(self.n[0]), int(self.n[1])
        ij = torch.minimum(((pts[:, :2] - self.lo) / cell).floor().long().clamp(min=0), self.n - 1)
        hf = torch.full((n0 * n1,), -math.inf, dtype=torch.float64)
        hf.scatter_reduce_(0, ij[:, 0] * n1 + ij[:, 1], pts[:, 2], reduce="amax")
        hf = hf.view(1, 1, n0, n1)
        k = 2 * int(math.ceil(radius / cell)) + 1
        hf1 = torch.nn.functional.max_pool2d(hf, k, stride=1, padding=k // 2)
        hf3 = torch.nn.functional.max_pool2d(hf, 3 * (k // 2) * 2 + 1, stride=1, padding=3 * (k // 2))
        hf = torch.where(torch.isfinite(hf1), hf1, hf3)[0, 0]
        hf = torch.where(torch.isfinite(hf), hf, torch.full_like(hf, self.ground))
        self.h = torch.maximum(hf, torch.full_like(hf, self.ground))

    def lookup(self, xy: torch.Tensor) -> torch.Tensor:
        xy = xy.double()
        if self.empty:
            return torch.full(xy.shape[:-1], self.ground, dtype=torch.float64)
        ij = ((xy - self.lo) / self.cell).floor().long()
        inside = ((ij >= 0) & (ij < self.n)).all(-1)
        ij = torch.minimum(ij.clamp(min=0), self.n - 1)
        h = self.h[ij[..., 0], ij[..., 1]]
        return torch.where(inside, h, torch.full_like(h, self.ground))


def geometry_prior(occ, points_local: np.ndarray, ground_local: float, margin: float, radius: float) -> torch.Tensor:
    """Prior occupancy (R^3 bool): the slab between the ground and the points' height field (+margin),
    the dilated points and the sky: the outermost cells above the ground. The shell under the ground
    stays out: seeded, the fields paint the ground onto the far side of the earth, far behind the
    blocks, and the composite of the blocks turns to holes (docs/benchmarks.md, "Fidelity of
    independently trained blocks"). ``margin`` and ``radius`` are block-local lengths."""
    from citymath.contraction import contract, uncontract

    r = occ.resolution
    dev = occ.device
    pts = torch.from_numpy(np.asarray(points_local, dtype=np.float64)).reshape(-1, 3)
    hf = HeightField(points_local, ground_local, radius)
    # world z and height-field top at the (R+1)^3 cell corners, reduced over each cell's 8 corners
    ax = torch.linspace(-2.0, 2.0, r + 1, dtype=torch.float64).clamp(-2 + 1e-9, 2 - 1e-9)
    zc = torch.empty(r + 1, r + 1, r + 1, dtype=torch.float64)
    hc = torch.empty_like(zc)
    gy, gz = torch.meshgrid(ax, ax, indexing="ij")
    for i in range(r + 1):
        c = torch.stack([torch.full_like(gy, float(ax[i])), gy, gz], dim=-1).view(-1, 3)
        x = uncontract(c)
        zc[i] = x[:, 2].view(r + 1, r + 1)
        hc[i] = hf.lookup(x[:, :2]).view(r + 1, r + 1)
    pool = torch.nn.functional.max_pool3d
    zmax = pool(zc[None, None], 2, stride=1)[0, 0]
    zmin = -pool(-zc[None, None], 2, stride=1)[0, 0]
    top = pool(hc[None, None], 2, stride=1)[0, 0] + margin
    above = zmax >= ground_local - margin
    prior = (above & (zmin <= top)).view(r, r, r)
    # the dilated points and the sky shell
    occ_pts = torch.zeros(r ** 3, dtype=torch.float32)
    if len(pts):
        occ_pts[occ.cell_index(contract(pts).float())] = 1.0
    occ_pts = torch.nn.functional.max_pool3d(occ_pts.view(1, 1, r, r, r), 3, stride=1, padding=1).view(r, r, r) > 0
    ax = torch.arange(r)
    edge = (ax < 1) | (ax >= r - 1)
    shell = (edge[:, None, None] | edge[None, :, None] | edge[None, None, :]) & above.view(r, r, r)
    return (prior | occ_pts | shell).to(dev)
