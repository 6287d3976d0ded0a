"""Rays from the photos, as the training stages use them (docs/design.md §6.6, §7).

- :class:`BlockMasks`: a block's pixel masks (the partition's ``masks/<id>.npz``, per camera ``cam_<k>``
  the runs ``[row, c0, c1]`` of pixels whose ray trains or evaluates the block; ``citymath.projection.runs_to_mask``);
- :func:`to_local`: world -> block-local coordinates (docs/design.md §3.2: float64 subtraction first);
- :func:`sparse_depth_targets`: per pixel the distance of the visible sparse point there, and the
  camera's near bound (0.8 x the distance of the nearest one: no floaters in front of the lens);
  :class:`NearBounds` caches the near bound of each camera in the world frame;
- :class:`PixelRays`: the masked pixels of some cameras in 7 bytes each (pixel
  index, 8-bit colour; a camera's pixels contiguous); a batch's float64 rays, colours and near bounds are built when
  drawn (:class:`RaySet`), so no stage holds a float64 ray per pixel;
- :class:`View`, :func:`make_view`: a held-out view at some image scale (its rays built when asked); :func:`evaluate_cut`: PSNR,
  SSIM and the seam PSNR of a cut of blocks on views; :func:`viewer_scale`: the image scale at which
  the viewer would use a level (docs/design.md §7.2, §7.3).

One failure policy: a mask, photo or camera that is missing or does not fit is a ``BadInput``
naming the file.
"""

from __future__ import annotations

import math
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from citymath.projection import runs_to_mask
from workers.common import BadInput


class BlockMasks:
    """The pixel masks of one block, read from the partition folder at once."""

    def __init__(self, partition_dir: Path | str, block_id: str):
        self.path = Path(partition_dir) / "masks" / f"{block_id}.npz"
        try:
            with np.load(self.path, allow_pickle=False) as z:
                self.packed = {k: z[k] for k in z.files}
        except FileNotFoundError:
            raise BadInput(f"{self.path}: mask file of block {block_id!r} not found") from None
        except (OSError, ValueError, EOFError, zlib.error, zipfile.BadZipFile) as e:
            raise BadInput(f"{self.path}: cannot read the block's pixel masks ({e})") from None

    def get(self, k: int, cam) -> np.ndarray:
        """(H, W) bool mask of scene camera ``k`` (``cam``: its ``Camera``, for the size and name)."""
        key = f"cam_{k}"
        if key not in self.packed:
            raise BadInput(f"{self.path}: no mask {key!r} for camera {cam.name}")
        try:
            return runs_to_mask(self.packed[key], cam.height, cam.width)
        except ValueError as e:
            raise BadInput(f"{self.path}:{key}: {e}") from None


def to_local(x: np.ndarray, center: np.ndarray, scale: float) -> np.ndarray:
    """World (float64) -> block-local float64: subtract in float64 first, then scale."""
    return (np.asarray(x, dtype=np.float64) - center) * scale


def sparse_depth_targets(points_local: np.ndarray, cam, center: np.ndarray, scale: float,
                         heights=None, rel_tol: float = 0.03, window: int = 2,
                         clearance: float = 0.0) -> tuple[np.ndarray, float]:
    """Per-pixel ray distance (block-local units) to the visible sparse point in that pixel (NaN where
    none), and the camera's near bound (0.8 x the distance of its nearest visible point; 0 if none).

    Visibility, two tests: a z-buffer (a point survives if its depth is within ``rel_tol`` of the
    nearest point projected within ``window`` pixels) and, for a 2.5D city, the height field of the
    points (``heights.lookup(xy)``, train_block's ``HeightField``; None: no such test): the segment
    from the camera to the point (up to 3 % before it) must stay above the height field less
    ``clearance``, else a building is in the way."""
    h, w = cam.height, cam.width
    out = np.full(h * w, np.nan, dtype=np.float64)
    if len(points_local) == 0:
        return out.reshape(h, w), 0.0
    c_local = to_local(cam.center, center, scale)
    R = np.asarray(cam.c2w, dtype=np.float64)[:, :3]
    rel = points_local - c_local
    xc = rel @ R  # camera coordinates (OpenCV)
    z = xc[:, 2]
    ok = z > 1e-9
    u = cam.fx * xc[:, 0] / np.where(ok, z, 1) + cam.cx
    v = cam.fy * xc[:, 1] / np.where(ok, z, 1) + cam.cy
    ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
    if not ok.any():
        return out.reshape(h, w), 0.0
    sel = np.nonzero(ok)[0]
    ui, vi, zi = np.floor(u[sel]).astype(int), np.floor(v[sel]).astype(int), z[sel]
    dist = np.linalg.norm(rel[sel], axis=1)
    zbuf = np.full((h, w), np.inf)
    np.minimum.at(zbuf, (vi, ui), zi)
    pad = np.pad(zbuf, window, constant_values=np.inf)
    zmin = np.full((h, w), np.inf)
    for dy in range(2 * window + 1):
        for dx in range(2 * window + 1):
            zmin = np.minimum(zmin, pad[dy:dy + h, dx:dx + w])
    vis = zi <= zmin[vi, ui] * (1 + rel_tol)
    if heights is not None and vis.any():
        f = np.linspace(0.0, 0.97, 48)[None, :, None]
        p = c_local[None, None, :] + f * rel[sel][:, None, :]  # (n, 48, 3)
        hz = heights.lookup(torch.from_numpy(p[..., :2])).numpy()
        vis &= ~(p[..., 2] < hz - clearance).any(1)
    if not vis.any():
        return out.reshape(h, w), 0.0
    order = np.argsort(-zi[vis])  # far first, so nearer points overwrite
    flat = (vi[vis] * w + ui[vis])[order]
    out[flat] = dist[vis][order]
    return out.reshape(h, w), 0.8 * float(dist[vis].min())


class NearBounds:
    """Per-camera near bound (world units) as train_block computes it: 0.8 x the distance of the
    nearest sparse point visible in the view (the z-buffer test of :func:`sparse_depth_targets` in the
    world frame; train_block's extra height-field test is skipped: it only removes points behind
    nearer ones, which never hold the minimum). 0 for a view that sees no point."""

    def __init__(self, scene):
        self.scene = scene
        self.pts = np.asarray(scene.points, dtype=np.float64).reshape(-1, 3)
        self._cache: dict[int, float] = {}

    def __call__(self, k: int) -> float:
        if k not in self._cache:
            _, near = sparse_depth_targets(self.pts, self.scene.cameras[k], np.zeros(3), 1.0, None)
            self._cache[k] = float(near)
        return self._cache[k]


@dataclass
class RaySet:
    """World rays (float64 origins and unit directions), their photo colours and near bounds."""

    o: torch.Tensor
    d: torch.Tensor
    rgb: torch.Tensor
    near: torch.Tensor

    def __len__(self) -> int:
        return int(self.o.shape[0])


#: bytes a training pixel takes in :class:`PixelRays` (int32 pixel index, uint8 RGB)
PIXEL_BYTES = 7


def cache_pixels(cache_mb: float) -> int:
    """How many training pixels a stage's ``pixel_cache_mb`` holds (:data:`PIXEL_BYTES` each)."""
    return int(cache_mb * 1e6 // PIXEL_BYTES)


def check_cache(recipe, batch: int, batch_key: str) -> None:
    """A recipe's ``validate`` check: its ``pixel_cache_mb`` holds at least one batch of rays."""
    if cache_pixels(recipe.pixel_cache_mb) < batch:
        raise BadInput(f"pixel_cache_mb: {recipe.pixel_cache_mb:g} MB holds {cache_pixels(recipe.pixel_cache_mb)} "
                       f"training pixels, fewer than one batch ({batch_key} {batch} x {PIXEL_BYTES} bytes = "
                       f"{batch * PIXEL_BYTES / 1e6:.3g} MB)")


class PixelRays:
    """Training pixels of some cameras, held compactly; their rays are built per batch.

    Per pixel 7 bytes: its index in its camera's image (int32, row major) and its photo colour
    (uint8 RGB, the 8-bit photo's own values); the pixels of a camera are contiguous (``starts``).
    Per camera: intrinsics, float64 pose and near bound. The float64 origin and unit direction of a
    pixel exist only for the batch that draws it (:meth:`take`), as :meth:`Camera.rays` gives them
    (same pixel centre and formula, up to the last bit of the rotation's sum), so a stage's memory
    grows with its batch, not with the photos (a float64 RaySet held 68 bytes a pixel)."""

    def __init__(self, cams: list, starts: torch.Tensor, pix: torch.Tensor, rgb8: torch.Tensor, near):
        self.cams = list(cams)
        self.starts, self.pix, self.rgb8 = starts, pix, rgb8
        self.near = torch.as_tensor(np.asarray(near, dtype=np.float64).reshape(len(self.cams)))
        self.width = torch.tensor([c.width for c in self.cams], dtype=torch.int64)
        self.intr = torch.tensor([[c.fx, c.fy, c.cx, c.cy] for c in self.cams], dtype=torch.float64).reshape(-1, 4)
        self.pose = torch.tensor(np.array([np.asarray(c.c2w, dtype=np.float64) for c in self.cams]).reshape(-1, 3, 4))

    def __len__(self) -> int:
        return int(self.pix.shape[0])

    @classmethod
    def from_masks(cls, scene, cameras: list[int], mask, near, limit: int | None = None,
                   seed: int = 0) -> "PixelRays":
        """The pixels of ``mask(k)`` (bool HxW, or None: no pixel) of the scene's ``cameras``;
        ``near(k)`` each camera's near bound. One mask and one photo at a time, into storage sized
        up front (a mask is asked for twice: to count, then to fill).

        ``limit``: hold at most that many pixels (a stage's cache budget, :func:`cache_pixels`): with
        more, a uniform random subset of exactly ``limit`` (seeded; each camera's share
        hypergeometric, its pixels in image order), which batches drawn over a stage's few thousand
        steps cannot tell from the whole set."""
        n = {k: 0 if (m := mask(k)) is None else int(np.count_nonzero(m)) for k in cameras}
        ks = [k for k in cameras if n[k]]
        counts = np.array([n[k] for k in ks], dtype=np.int64)
        rng = None
        if limit is not None and counts.sum() > limit:
            rng = np.random.default_rng(seed)
            counts = rng.multivariate_hypergeometric(counts, int(limit), method="marginals")
        starts = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
        pix = np.empty(int(starts[-1]), dtype=np.int32)
        rgb8 = np.empty((int(starts[-1]), 3), dtype=np.uint8)
        for a, k in enumerate(ks):
            flat = np.flatnonzero(mask(k).reshape(-1))
            if rng is not None:
                flat = np.sort(rng.choice(flat, size=int(counts[a]), replace=False))
            pix[starts[a]:starts[a + 1]] = flat
            rgb8[starts[a]:starts[a + 1]] = photo_u8(scene.cameras[k]).reshape(-1, 3)[flat]
        return cls([scene.cameras[k] for k in ks], torch.from_numpy(starts), torch.from_numpy(pix),
                   torch.from_numpy(rgb8), [near(k) for k in ks])

    def find(self, slot: int, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the image pixels ``flat`` (sorted flat indices) of camera slot ``slot`` are held:
        (indices into this set, which of ``flat`` are held at all; a cache subset holds some)."""
        s0, s1 = int(self.starts[slot]), int(self.starts[slot + 1])
        held = self.pix[s0:s1].numpy()
        if len(held) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(len(flat), dtype=bool)
        pos = np.minimum(np.searchsorted(held, flat), len(held) - 1)
        ok = held[pos] == flat
        return s0 + pos[ok], ok

    def camera_of(self, idx: torch.Tensor) -> torch.Tensor:
        """Slot (index into ``cams``) of the camera of each pixel index."""
        return torch.searchsorted(self.starts, idx, right=True) - 1

    def take(self, idx: torch.Tensor) -> RaySet:
        """The world rays (float64 origins, unit directions), colours and near bounds of ``idx``."""
        idx = idx.long()
        c = self.camera_of(idx)
        pix = self.pix[idx].long()
        w = self.width[c]
        u = (pix % w).double() + 0.5
        v = torch.div(pix, w, rounding_mode="floor").double() + 0.5
        fx, fy, cx, cy = self.intr[c].unbind(-1)
        d = pixel_directions((u - cx) / fx, (v - cy) / fy, self.pose[c, :, :3])
        o = self.pose[c, :, 3]
        return RaySet(o, d, self.rgb8[idx].float() / 255.0, self.near[c])


def pixel_directions(xc: torch.Tensor, yc: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """Unit world directions R (xc, yc, 1) / |.| of pixels at normalized camera coordinates
    (xc, yc), R (N, 3, 3) float64: elementwise sums (no BLAS: the same bits on every CPU)."""
    d = xc[:, None] * R[:, :, 0] + yc[:, None] * R[:, :, 1] + R[:, :, 2]
    return d / torch.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2])[:, None]


def photo_u8(cam) -> np.ndarray:
    """(H, W, 3) uint8 photo of ``cam`` at full resolution (the 8-bit file's values; deeper files
    rounded to 8 bits); BadInput naming the photo when its size is not the camera's."""
    img = cam.load_image()
    if img.shape[:2] != (cam.height, cam.width):
        raise BadInput(f"{cam.image_path()}: image is {img.shape[1]}x{img.shape[0]}, expected "
                       f"{cam.width}x{cam.height}")
    return np.round(img * 255.0).astype(np.uint8)


# ------------------------------------------------------------------------------- held-out views


@dataclass
class View:
    """One held-out view at some image scale: photo, near bound; its world rays on demand."""

    name: str
    camera: int
    scale: float
    image: torch.Tensor  # (H, W, 3)
    cam: object  # the scene's Camera
    near: float
    mask: torch.Tensor | None = None  # (H, W) bool: pixels that count (None: all)

    def rays(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(H*W, 3) float64 world origins and unit directions, built when asked (not held)."""
        o, d = self.cam.rays(self.scale)
        return torch.from_numpy(o.reshape(-1, 3)), torch.from_numpy(d.reshape(-1, 3))


def make_view(scene, k: int, scale: float, near: NearBounds, mask: np.ndarray | None = None) -> View:
    cam = scene.cameras[k]
    img = cam.load_image(scale)
    h, w = img.shape[:2]
    return View(cam.name, k, float(scale), torch.from_numpy(np.ascontiguousarray(img)).float(), cam, near(k),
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


def viewer_scale(cam, blocks, voxels: dict[str, float]) -> tuple[float, float]:
    """(image scale, handover distance) at which the viewer (focal length of ``cam``, 1 texel per pixel)
    would use the level of ``blocks`` (``voxels``: :func:`voxel_size` by block id): s = min(1, dist /
    handover), dist = nearest block box."""
    f = math.sqrt(cam.fx * cam.fy)
    hand = max(voxels[b.id] for b in blocks) * f
    dist = min(box_distance(cam.center, b) for b in blocks)
    return min(1.0, max(dist, 1e-9) / hand), hand


def z_slab(blocks) -> tuple[float, float]:
    return min(float(b.z_range[0]) for b in blocks), max(float(b.z_range[1]) for b in blocks)


@torch.no_grad()
def evaluate_cut(cut, views: list[View], mlp, early_stop: float = 1e-4, seam_boxes=None, slab=None,
                 chunk: int = 8192, device="cpu", targets: list | None = None, preds: list | None = None,
                 render=None) -> dict:
    """PSNR (mean over views, pooled), SSIM and, with ``seam_boxes``/``slab``, the seam PSNR (pooled
    over pixels whose ray crosses >= 2 of those prisms inside the slab) of a cut on ``views``; each
    PSNR also as ``*_fit``: the render through the view's own colour transform fitted on the other
    half of the image (``citymath.appearance.cross_fit``, docs/metrics.md).
    ``targets``: images to compare with instead of the photos; ``preds``: a list that receives the
    renders (H, W, 3); ``render``: ``citymath.composite.composite``'s (a cut spread over a group)."""
    from citymath.appearance import cross_fit
    from citymath.composite import composite, seam_mask
    from citymath.metrics import mse_to_psnr, psnr, ssim

    ps, pf, ss = [], [], []
    se = n = se_f = 0.0
    se_seam = n_seam = se_in = n_in = se_seam_f = 0.0
    n_px = 0
    for i, v in enumerate(views):
        h, w = v.image.shape[:2]
        vo, vd = v.rays()
        out = composite(cut, vo.to(device), vd.to(device), v.near, 1.0, mlp, early_stop=early_stop, chunk=chunk,
                        render=render)
        pred = out["rgb"].clamp(0, 1).cpu().view(h, w, 3)
        if preds is not None:
            preds.append(pred)
        gt = v.image if targets is None else targets[i]
        m = v.mask if v.mask is not None else torch.ones(h, w, dtype=torch.bool)
        if not bool(m.any()):
            continue
        err = ((pred - gt) ** 2).sum(-1)  # (H, W)
        fitted = cross_fit(pred, gt, m)
        err_f = ((fitted - gt) ** 2).sum(-1)
        ps.append(psnr(pred, gt, m))
        pf.append(psnr(fitted, gt, m))
        se_f += float(err_f[m].sum())
        ss.append(ssim(pred, gt, None if v.mask is None else m))
        se += float(err[m].sum())
        n += 3.0 * float(m.sum())
        n_px += int(m.sum())
        if seam_boxes is not None:
            sm = seam_mask(vo, vd, torch.full((h * w,), v.near, dtype=torch.float64), seam_boxes,
                           slab[0], slab[1]).view(h, w) & m
            se_seam += float(err[sm].sum())
            se_seam_f += float(err_f[sm].sum())
            n_seam += 3.0 * float(sm.sum())
            se_in += float(err[m & ~sm].sum())
            n_in += 3.0 * float((m & ~sm).sum())
    res = {"psnr": float(np.mean(ps)) if ps else None, "ssim": float(np.mean(ss)) if ss else None,
           "psnr_pooled": mse_to_psnr(se / n) if n else None, "views": len(ps), "pixels": n_px,
           "psnr_fit": float(np.mean(pf)) if pf else None,
           "psnr_fit_pooled": mse_to_psnr(se_f / n) if n else None}
    if seam_boxes is not None:
        res["seam_psnr"] = mse_to_psnr(se_seam / n_seam) if n_seam else None
        res["seam_psnr_fit"] = mse_to_psnr(se_seam_f / n_seam) if n_seam else None
        res["seam_mse"] = se_seam / n_seam if n_seam else None
        res["seam_pixels"] = int(n_seam // 3)
        res["nonseam_psnr"] = mse_to_psnr(se_in / n_in) if n_in else None
    return res
