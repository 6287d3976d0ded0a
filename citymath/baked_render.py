"""Reference renderer of baked blocks: the yardstick the browser viewer must match.

Pure functions on arrays (numpy in, numpy out; torch float64 inside). It reads nothing from disk:
``workers.bake.load_baked_block(folder)`` turns a baked block folder into a :class:`BakedBlock`.
The same ray marcher (:func:`march`) also renders an un-baked field (a callable), which is how
the bake stage renders "trained" images and occupancy with exactly the viewer's sampling.

Frames
------
* World: our normalized frame (z up). The manifest and our viewer use it directly.
* Block local (training) frame: ``local = (world - center) * scale`` (float64); no rotation, so
  directions are the same in world and local. Contraction (MERF, docs/design.md §3.4) maps local
  space into [-2, 2]^3 ("contracted training frame").
* Asset (MERF viewer) frame: ``viewer = M @ training`` with ``M = [[-1,0,0],[0,0,1],[0,1,0]]``
  (:data:`VIEWER_FROM_TRAINING`, an involution that commutes with the contraction). Texture
  axis k is viewer axis k: the centre of sparse-grid voxel i_k is ``-2 + v/2 + v i_k`` (v = 4/S),
  triplane k spans viewer axes ``PLANE_AXES[k]`` = (1,2), (0,2), (0,1).

The rules (the viewer must do exactly this)
-------------------------------------------
Per pixel (pinhole, pixel centres at +0.5, OpenCV camera): world origin ``o`` = camera centre,
unit world direction ``d`` through the pixel centre. The ray starts on the **near plane**:
``t_near = near * |K^-1 (u, v, 1)|`` (z-depth ``near`` in world units; MERF's viewer instead
starts ``near`` beyond its near-plane point) and ends at local distance ``t_far = 1e7``.

Per block (any order; the blend below fixes the order):

1. Transform to the block's local frame: ``o_l = (o - center) * scale``, ``d_l = d``,
   local t = world t * scale. Clip the ray to the block's owned prism
   ``[xmin, xmax] x [ymin, ymax] x (-inf, inf)`` (local; unbounded sides stay infinite):
   interval ``[t0, t1] = [max(t_prism_in, t_near_l), min(t_prism_out, t_far)]``; empty if t1 <= t0.
2. Contracted polyline: within each contraction region (unit cube, six pyramids |x_k| = max > 1)
   the contracted ray is a straight segment. Breakpoints: t0, t1 and the 12 candidates
   ``x_j = +-1``, ``x_i = +-x_j`` clipped to [t0, t1]. Each segment's endpoints are contracted with
   *its own region's* formula (one-sided limits), so the jump of the contraction across a tie
   plane ``|x_i| = |x_j| > 1`` is not walked: arc length s is the sum of the segments' lengths.
3. Samples: a lattice in s with contracted step ``delta = 4 / (T * step_mult)`` (T the triplane
   resolution, else S), starting at the block entry: intervals ``[i delta, min((i+1) delta, L)]``,
   i = 0, 1, ... while i delta < L (L the ray's contracted length in the block). Each sample's
   value is taken at the interval's contracted **midpoint**; its length is the exact local
   distance ``Delta = t(s1) - t(s0)`` (t(s) in closed form: Moebius map within a segment).
4. Empty-space skipping = masking: a sample is skipped (no contribution, transmittance unchanged)
   when its midpoint lies in an empty cell of any occupancy grid (``floor((z + 2) / (v_T f))``
   clamped to the grid, f = 4..128; equivalent to checking the factor-4 grid), or in a sparse
   block whose index is 255 (empty). A viewer that jumps over an empty cell must land on the
   next lattice midpoint past the cell's exit, never re-phase the lattice.
5. Values (de-quantization, linear filtering of q = byte / 255):
   sparse grid ``p = max((z + 2) / v_S - 0.5, 0)``, ``blockMin = floor(p / B) B``, local
   ``clamp(p - blockMin, 0, B) + index * (B + 1)``, trilinear over the atlas with indices clamped
   to the atlas (clamp-to-edge; the apron holds voxel B); triplane k
   ``t = (z_a + 2) / v_T - 0.5`` per in-plane axis, bilinear with indices clamped to [0, T-1].
   Each fetched q becomes ``vmin + q (vmax - vmin)`` (range_density for density, range_features
   for RGB and features); pre-activation = grid + plane 0 + plane 1 + plane 2.
   (MERF's viewer reads a wrong voxel for p < 0, i.e. within half a voxel of |z| = 2; we clamp.)
6. Activations: ``sigma = exp(clamp(pre, -14, 14) - 1)`` (the clamp as in training,
   ``citymath.field``; MERF's viewer does not clamp), rgb and features ``sigmoid(pre)``;
   ``alpha = 1 - exp(-sigma * Delta)`` (local units). Samples with ``alpha <= 0.5/255`` are
   dropped (no colour, transmittance unchanged), as in MERF's viewer.
7. Accumulation front to back within the block: transmittance before a sample
   ``vis = exp(-sum of sigma Delta of earlier kept samples)`` (cumulative sums, float64); a sample
   is processed only while ``vis > 1/255`` (early termination, per block);
   ``C_k += vis alpha rgb``, ``F_k += vis alpha features``; block alpha ``a_k = 1 - vis_final``.
7b. Floor (a block with ``floor``, docs/format.md §3): where the ray goes down through the floor's
   plane ``z = floor.z`` (world) inside ``floor.rect`` at local ``t_f`` with ``t0 < t_f < t1``, the
   interval of rule 1 ends at ``t_f`` (rules 2-7 run on ``[t0, t_f]``) and the floor is an opaque
   last sample: ``C_k += vis_final rgb_f``, ``F_k += vis_final f_f``, ``a_k = 1``, with
   ``(rgb_f, f_f) = byte / 255`` of the floor texture, bilinear over texel centres at the
   crossing's world (x, y), indices clamped to the texture (:func:`floor_lookup`).

Blend and shading, per pixel:

8. Blocks in the exact visibility order ``citymath.geometry.visibility_order(camera xy, owned
   rectangles)`` (front to back for every ray of the frame):
   ``C = sum_k prod_{j<k} (1 - a_j) C_k``, ``F`` likewise, ``V = prod_k (1 - a_k)``.
9. Background like MERF: ``C' = C + V * background`` (white by default; the manifest says).
10. Deferred MLP once per pixel: input ``[C', F, d, sin(2^k d) (k-major), cos(2^k d)]`` (34
    values, d the unit **world** direction = MERF's ``M @ viewer direction``), inputs with
    ``|v| < 0.1/255`` set to 0; 34 -> 16 ReLU -> 16 ReLU -> 3 sigmoid; final ``C' + MLP``,
    clipped to [0, 1] only when written as an 8-bit image. One shared MLP after joint refinement;
    before it (manifest ``deferred_mlp.mode = per_block``) the pixel uses the MLP of the block
    with the largest blend weight ``prod_{j<k}(1 - a_j) a_k`` (ties and all-zero: the first block
    in visibility order).

Level of detail (:func:`lod_cut`): from the coarsest level down, a block is replaced by its
children while the camera is closer to its box (cell x z range) than the handover distance of
the next finer level. Frustum culling may drop blocks that no pixel's ray meets (no effect).

Not modelled (the viewer must switch them off to compare): MERF's larger steps when occluded,
jitter and progressive averaging, GPU 8-bit filtering weights (the reference filters exactly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch

from citymath.deferred_mlp import encode_direction

__all__ = [
    "VIEWER_FROM_TRAINING", "PLANE_AXES", "OCCUPANCY_FACTORS", "CHANNELS", "BakedBlock", "RenderSettings",
    "grid_lookup", "plane_lookup", "field_values", "occupied", "march", "deferred_mlp", "camera_rays",
    "render_rays", "render_camera", "block_interval", "value_ranges", "lod_cut", "baked_field_fn",
    "Floor", "floor_crossing", "floor_lookup",
]

VIEWER_FROM_TRAINING = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
PLANE_AXES = ((1, 2), (0, 2), (0, 1))
# cell size of each occupancy grid in finest-grid voxels; MERF's viewer reads 8 to 128, the finest
# (4: the trained model's own occupancy resolution at MERF's 4x-finer triplanes) is ours
OCCUPANCY_FACTORS = (4, 8, 16, 32, 64, 128)
# value channel order everywhere in cityweb (BakeSource, BakedBlock arrays): density, rgb, features
CHANNELS = ("density", "r", "g", "b", "f0", "f1", "f2", "f3")
T_FAR = 1e7

_M = torch.tensor(VIEWER_FROM_TRAINING, dtype=torch.float64)


@dataclass(frozen=True)
class Floor:
    """An opaque floor under a block's ground (rule 7b): where a ray that the fields left partly
    transparent reaches it, the rest of the ray takes the floor's colour instead of the background.

    ``z``: world height of the plane; ``rect``: world (xmin, xmax, ymin, ymax) it covers (the
    block's cell); ``texels`` (H, W, 7) uint8: rgb and 4 features after activation, row = y,
    column = x, texel (i, j) centred at ``(xmin + (j + 0.5) w, ymin + (i + 0.5) h)``.
    """

    z: float
    rect: tuple[float, float, float, float]
    texels: np.ndarray


@dataclass
class BakedBlock:
    """One baked block as arrays (viewer/texture axes; see ``workers.bake`` for the files).

    ``block_indices`` (N, N, N, 3) int16, -1 = empty, N = S / B; ``atlas`` (W, H, D, 8) uint8 and
    ``planes`` (3, T, T, 8) uint8 (``planes[k, i_a, i_b]`` over viewer axes ``PLANE_AXES[k]``), both
    in :data:`CHANNELS` order; ``occupancy`` maps factor f to a (v, v, v) bool grid, v = ceil(R/f).
    ``owned`` is the world ground box (xmin, xmax, ymin, ymax), +-inf where unbounded.
    """

    sparse_grid_resolution: int
    triplane_resolution: int
    data_block_size: int
    range_density: tuple[float, float]
    range_features: tuple[float, float]
    block_indices: np.ndarray | None
    atlas: np.ndarray | None
    planes: np.ndarray | None
    occupancy: dict[int, np.ndarray]
    mlp: dict[str, list]
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0
    owned: tuple[float, float, float, float] = (-math.inf, math.inf, -math.inf, math.inf)
    block_id: str = ""
    level: int = 0
    floor: Floor | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def resolution_to_use(self) -> int:
        return self.triplane_resolution if self.triplane_resolution > 0 else self.sparse_grid_resolution

    @property
    def voxel_size_to_use(self) -> float:
        return 4.0 / self.resolution_to_use

    def tensors(self) -> dict:
        """Torch views of the arrays (cached): bytes as float64 q = byte / 255."""
        c = self._cache
        if not c:
            if self.atlas is not None and self.sparse_grid_resolution > 0:
                c["atlas"] = torch.from_numpy(self.atlas.astype(np.float64) / 255.0)
                c["index"] = torch.from_numpy(self.block_indices.astype(np.int64))
            if self.planes is not None and self.triplane_resolution > 0:
                c["planes"] = torch.from_numpy(self.planes.astype(np.float64) / 255.0)
            c["occ"] = {f: torch.from_numpy(np.ascontiguousarray(g, dtype=bool)) for f, g in self.occupancy.items()}
            lo, hi = value_ranges(self.range_density, self.range_features)
            c["lo"], c["hi"] = torch.from_numpy(lo), torch.from_numpy(hi)
        return c


@dataclass(frozen=True)
class RenderSettings:
    """The knobs of the rules above (defaults = what the viewer does)."""

    near: float = 0.2               # world units, z-depth of the near plane
    step_mult: int = 1              # samples per (triplane) voxel: delta = 4 / (R * step_mult)
    background: tuple[float, float, float] = (1.0, 1.0, 1.0)
    alpha_skip: float = 0.5 / 255.0
    vis_stop: float = 1.0 / 255.0
    mlp_input_zero: float = 0.1 / 255.0
    t_far: float = T_FAR            # local units
    density_clamp: tuple[float, float] | None = (-14.0, 14.0)  # as trained (citymath.field); MERF: None
    floor: bool = True              # rule 7b (False: the fields alone, e.g. to count their holes)
    chunk: int = 1 << 20            # samples per dense chunk (memory only; no effect on results)


def value_ranges(range_density, range_features) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel (vmin, vmax) in :data:`CHANNELS` order."""
    lo = np.array([range_density[0]] + [range_features[0]] * 7, dtype=np.float64)
    hi = np.array([range_density[1]] + [range_features[1]] * 7, dtype=np.float64)
    return lo, hi


# --------------------------------------------------------------------------- texture lookups


def _as_t(x) -> torch.Tensor:
    return x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))


def grid_lookup(block: BakedBlock, z_viewer) -> tuple[torch.Tensor, torch.Tensor]:
    """Sparse-grid values (N, 8) (de-quantized, pre-activation) at viewer-frame contracted points,
    and (N,) bool: the point's sparse block is stored (index != 255). Rule 5 of the module doc."""
    z = _as_t(z_viewer).double()
    tt = block.tensors()
    n = z.shape[0]
    if "atlas" not in tt:
        return torch.zeros(n, 8, dtype=torch.float64), torch.ones(n, dtype=torch.bool)
    S, B = block.sparse_grid_resolution, block.data_block_size
    nb = S // B
    v = 4.0 / S
    p = ((z + 2.0) / v - 0.5).clamp(min=0.0)
    bmin = torch.floor(p / B) * B
    bi = (bmin / B).long().clamp(0, nb - 1)
    idx = tt["index"][bi[:, 0], bi[:, 1], bi[:, 2]]  # (N, 3)
    stored = idx[:, 0] >= 0
    atlas = tt["atlas"]
    W, H, D, C = atlas.shape
    flat = atlas.reshape(-1, C)
    a = (p - bmin).clamp(0.0, float(B)) + idx.clamp(min=0).double() * (B + 1)
    i0 = torch.floor(a)
    f = a - i0
    i0 = i0.long()
    xs = (i0[:, 0].clamp(0, W - 1), (i0[:, 0] + 1).clamp(0, W - 1))
    ys = (i0[:, 1].clamp(0, H - 1), (i0[:, 1] + 1).clamp(0, H - 1))
    zs = (i0[:, 2].clamp(0, D - 1), (i0[:, 2] + 1).clamp(0, D - 1))
    wx, wy, wz = (1 - f[:, 0], f[:, 0]), (1 - f[:, 1], f[:, 1]), (1 - f[:, 2], f[:, 2])
    out = torch.zeros(n, C, dtype=torch.float64)
    for dx in (0, 1):
        for dy in (0, 1):
            wxy = wx[dx] * wy[dy]
            base = (xs[dx] * H + ys[dy]) * D
            for dz in (0, 1):
                out.addcmul_((wxy * wz[dz])[:, None], flat.index_select(0, base + zs[dz]))
    val = tt["lo"] + out * (tt["hi"] - tt["lo"])
    return torch.where(stored[:, None], val, torch.zeros_like(val)), stored


def plane_lookup(block: BakedBlock, z_viewer) -> torch.Tensor:
    """Sum over the three triplanes of de-quantized bilinear values (N, 8). Rule 5."""
    z = _as_t(z_viewer).double()
    tt = block.tensors()
    n = z.shape[0]
    out = torch.zeros(n, 8, dtype=torch.float64)
    if "planes" not in tt:
        return out
    planes = tt["planes"]
    T = block.triplane_resolution
    v = 4.0 / T
    t = (z + 2.0) / v - 0.5
    i0 = torch.floor(t)
    f = t - i0
    i0 = i0.long()
    for k, (a, b) in enumerate(PLANE_AXES):
        flat = planes[k].reshape(T * T, -1)
        ia = (i0[:, a].clamp(0, T - 1), (i0[:, a] + 1).clamp(0, T - 1))
        ib = (i0[:, b].clamp(0, T - 1), (i0[:, b] + 1).clamp(0, T - 1))
        wa, wb = (1 - f[:, a], f[:, a]), (1 - f[:, b], f[:, b])
        acc = torch.zeros(n, 8, dtype=torch.float64)
        for da in (0, 1):
            for db in (0, 1):
                acc.addcmul_((wa[da] * wb[db])[:, None], flat.index_select(0, ia[da] * T + ib[db]))
        out += tt["lo"] + acc * (tt["hi"] - tt["lo"])
    return out


def occupied(block: BakedBlock, z_viewer) -> torch.Tensor:
    """(N,) bool: the point is in an occupied cell of every occupancy grid. Rule 4 (first half)."""
    z = _as_t(z_viewer).double()
    tt = block.tensors()
    ok = torch.ones(z.shape[0], dtype=torch.bool)
    vs = block.voxel_size_to_use
    for f, g in tt["occ"].items():
        cell = torch.floor((z + 2.0) / (vs * f)).long()
        cell = torch.minimum(cell.clamp(min=0), torch.tensor(g.shape) - 1)
        ok &= g[cell[:, 0], cell[:, 1], cell[:, 2]]
    return ok


def field_values(block: BakedBlock, z_viewer) -> tuple[torch.Tensor, torch.Tensor]:
    """Pre-activation values (N, 8) = grid + planes at viewer-frame contracted points, and the
    (N,) bool mask of points the viewer samples (occupied and in a stored sparse block)."""
    g, stored = grid_lookup(block, z_viewer)
    return g + plane_lookup(block, z_viewer), stored & occupied(block, z_viewer)


# --------------------------------------------------------------------------- the ray march


def _region(x: torch.Tensor):
    """Contraction region of points x (..., 3): (outside, argmax axis k, sign of x_k)."""
    a = x.abs()
    m, k = a.max(dim=-1)
    sgn = torch.sign(torch.gather(x, -1, k[..., None])[..., 0])
    sgn = torch.where(sgn == 0, torch.ones_like(sgn), sgn)
    return m > 1.0, k, sgn


def _contract_in(x: torch.Tensor, outside, k, sgn):
    """Contract x with a given region's formula (one-sided limit): (c, w) with c = P(x) / w."""
    xk = torch.gather(x, -1, k[..., None])[..., 0]
    w = torch.where(outside, (sgn * xk).clamp(min=1.0), torch.ones_like(xk))
    c = x / w[..., None]
    ck = torch.where(outside, sgn * (2.0 - 1.0 / w), xk)
    c = c.scatter(-1, k[..., None], ck[..., None])
    return c, w


def _polyline(o: torch.Tensor, d: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor):
    """Per-ray contracted polyline over [t0, t1] (rule 2): segment t ends (R, K), contracted ends
    (R, K, 3), homogeneous weights (R, K) and cumulative arc length (R, K + 1)."""
    cands = []
    for j in range(3):
        for s in (-1.0, 1.0):
            cands.append((s - o[:, j]) / d[:, j])
    for i, j in ((0, 1), (0, 2), (1, 2)):
        cands.append((o[:, j] - o[:, i]) / (d[:, i] - d[:, j]))
        cands.append(-(o[:, i] + o[:, j]) / (d[:, i] + d[:, j]))
    tc = torch.stack(cands, dim=1)
    tc = torch.where(torch.isfinite(tc), tc, t1[:, None].expand_as(tc))
    tc = torch.minimum(torch.maximum(tc, t0[:, None]), t1[:, None])
    tb, _ = torch.sort(torch.cat([t0[:, None], tc, t1[:, None]], dim=1), dim=1)
    ta_, tb_ = tb[:, :-1], tb[:, 1:]
    xa = o[:, None] + ta_[..., None] * d[:, None]
    xb = o[:, None] + tb_[..., None] * d[:, None]
    outside, k, sgn = _region(o[:, None] + (0.5 * (ta_ + tb_))[..., None] * d[:, None])
    ca, wa = _contract_in(xa, outside, k, sgn)
    cb, wb = _contract_in(xb, outside, k, sgn)
    seg = torch.where(tb_ > ta_, (cb - ca).norm(dim=-1), torch.zeros_like(ta_))
    cum = torch.cat([torch.zeros_like(t0[:, None]), torch.cumsum(seg, dim=1)], dim=1)
    return ta_, tb_, ca, cb, wa, wb, cum


def _locate(cum: torch.Tensor, s: torch.Tensor):
    """Segment index and line parameter lambda of arc lengths s (R, n) on polylines cum (R, K+1)."""
    k = cum.shape[1] - 1
    idx = (torch.searchsorted(cum, s.contiguous(), right=True) - 1).clamp(0, k - 1)
    c0 = torch.gather(cum, 1, idx)
    ln = torch.gather(cum, 1, idx + 1) - c0
    lam = torch.where(ln > 0, (s - c0) / torch.where(ln > 0, ln, torch.ones_like(ln)), torch.zeros_like(s))
    return idx, lam.clamp(0.0, 1.0)


def _t_of(ta, tb, wa, wb, idx, lam):
    a, b = torch.gather(ta, 1, idx), torch.gather(tb, 1, idx)
    ua, ub = torch.gather(wa, 1, idx), torch.gather(wb, 1, idx)
    mu = lam * ua / (lam * ua + (1.0 - lam) * ub)
    return a + mu * (b - a)


def _c_of(ca, cb, idx, lam):
    i3 = idx[..., None].expand(*idx.shape, 3)
    a, b = torch.gather(ca, 1, i3), torch.gather(cb, 1, i3)
    return a + lam[..., None] * (b - a)


FieldFn = Callable[[torch.Tensor], "tuple[torch.Tensor, torch.Tensor]"]


def march(o_local, d_local, t0, t1, step: float, field_fn: FieldFn, settings: RenderSettings = RenderSettings(),
          samples_out: list | None = None) -> dict[str, np.ndarray]:
    """Rules 2-7 for rays (R, 3) in one block's local frame, t in [t0, t1] (local units).

    ``field_fn(c)`` takes (N, 3) float64 contracted points in the *training* frame and returns
    (values (N, 8) pre-activation in :data:`CHANNELS` order, mask (N,) of points to sample).
    Returns ``rgb`` (R, 3), ``features`` (R, 4) (premultiplied sums), ``alpha`` (R,), ``depth``
    (R,) (expected local t, 0 where alpha = 0). With ``samples_out`` a list, appends per chunk
    ``(contracted training points (K, 3), weights (K,), alphas (K,))`` of all sampled points
    (before early termination), which the bake uses for occupancy.
    """
    o = _as_t(o_local).double()
    d = _as_t(d_local).double()
    d = d / d.norm(dim=-1, keepdim=True)
    t0 = _as_t(t0).double().reshape(-1).expand(o.shape[0]).clone()
    t1 = _as_t(t1).double().reshape(-1).expand(o.shape[0]).clone()
    t1 = torch.minimum(t1, torch.full_like(t1, settings.t_far))
    r = o.shape[0]
    rgb = torch.zeros(r, 3, dtype=torch.float64)
    feat = torch.zeros(r, 4, dtype=torch.float64)
    vis = torch.ones(r, dtype=torch.float64)
    depth = torch.zeros(r, dtype=torch.float64)
    hit = torch.nonzero(t1 > t0).view(-1)
    if hit.numel() == 0:
        return {"rgb": rgb.numpy(), "features": feat.numpy(), "alpha": np.zeros(r), "depth": depth.numpy()}
    ta, tb, ca, cb, wa, wb, cum = _polyline(o[hit], d[hit], t0[hit], t1[hit])
    length = cum[:, -1]
    nsamp = torch.ceil(length / step).long()
    # chunk rays (longest first) so that each dense (rays x samples) lattice stays within
    # settings.chunk entries; chunking has no effect on the result
    order = torch.argsort(nsamp, descending=True)
    start = 0
    m = hit.numel()
    while start < m:
        n = int(nsamp[order[start]].item())
        if n == 0:
            break
        rows = max(1, settings.chunk // n)
        sel = order[start:start + rows]
        start += rows
        L = length[sel][:, None]
        e = torch.arange(n, dtype=torch.float64)[None, :] * step
        s0 = e.expand(sel.numel(), n)
        s1 = torch.minimum(s0 + step, L)
        valid = s0 < L
        s0 = torch.minimum(s0, L)
        mid = 0.5 * (s0 + s1)
        cs = (cum[sel],)
        im, lm = _locate(cs[0], mid)
        c_mid = _c_of(ca[sel], cb[sel], im, lm)
        i0, l0 = _locate(cs[0], s0)
        i1, l1 = _locate(cs[0], s1)
        tsel = (ta[sel], tb[sel], wa[sel], wb[sel])
        tt0 = _t_of(*tsel, i0, l0)
        tt1 = _t_of(*tsel, i1, l1)
        delta = (tt1 - tt0).clamp(min=0.0)
        rr, cc = torch.nonzero(valid, as_tuple=True)
        vals, mask = field_fn(c_mid[rr, cc])
        rr, cc, vals = rr[mask], cc[mask], vals[mask]
        dl = delta[rr, cc]
        pre = vals[:, 0]
        if settings.density_clamp is not None:
            pre = pre.clamp(settings.density_clamp[0], settings.density_clamp[1])
        sigma = torch.exp(pre.clamp(max=80.0) - 1.0)
        tau = sigma * dl
        alpha = -torch.expm1(-tau)
        keep = alpha > settings.alpha_skip
        dense_tau = torch.zeros(sel.numel(), n, dtype=torch.float64)
        dense_tau[rr[keep], cc[keep]] = tau[keep]
        csum = torch.cumsum(dense_tau, dim=1)
        t_before = torch.exp(-(csum - dense_tau))
        tb_s = t_before[rr, cc]
        proc = keep & (tb_s > settings.vis_stop)
        w = torch.where(proc, tb_s * alpha, torch.zeros_like(alpha))
        if samples_out is not None:
            samples_out.append((c_mid[rr, cc], tb_s * alpha, alpha))
        act = torch.sigmoid(vals[:, 1:])
        ray = sel[rr]
        rgb.index_add_(0, hit[ray], w[:, None] * act[:, :3])
        feat.index_add_(0, hit[ray], w[:, None] * act[:, 3:])
        tmid = 0.5 * (tt0 + tt1)[rr, cc]
        depth.index_add_(0, hit[ray], w * tmid)
        tau_proc = torch.zeros(sel.numel(), dtype=torch.float64)
        tau_proc.index_add_(0, rr, torch.where(proc, tau, torch.zeros_like(tau)))
        vis[hit[sel]] = torch.exp(-tau_proc)
    return {"rgb": rgb.numpy(), "features": feat.numpy(), "alpha": (1.0 - vis).numpy(), "depth": depth.numpy()}


def block_interval(o_world, d_world, t_near_world, center, scale, owned, t_far: float = T_FAR):
    """Rule 1: local origins (R, 3) and the local interval [t0, t1] of rays inside the owned prism."""
    o = np.asarray(o_world, dtype=np.float64)
    d = np.asarray(d_world, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    s = float(scale)
    c = np.asarray(center, dtype=np.float64)
    o_l = (o - c) * s
    own = [(-math.inf if v is None else float(v)) if i % 2 == 0 else (math.inf if v is None else float(v))
           for i, v in enumerate(owned)]
    lo = np.array([(own[0] - c[0]) * s, (own[2] - c[1]) * s, -math.inf])
    hi = np.array([(own[1] - c[0]) * s, (own[3] - c[1]) * s, math.inf])
    zero = d == 0
    d_safe = np.where(zero, 1.0, d)
    with np.errstate(invalid="ignore", over="ignore"):
        ta = (lo - o_l) / d_safe
        tb = (hi - o_l) / d_safe
    inside = (o_l >= lo) & (o_l <= hi)
    tn = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb)).max(-1)
    tf = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb)).min(-1)
    t0 = np.maximum(tn, np.asarray(t_near_world, dtype=np.float64) * s)
    t1 = np.minimum(tf, t_far)
    return o_l, d, t0, t1


def floor_crossing(floor: Floor, o_world, d_world, t0, t1, scale: float):
    """Rule 7b's clip: (t1 (R,) with the floor's crossing where the ray meets it, hit (R,) bool,
    world xy (R, 2) of the crossing). ``t0``/``t1`` local (world t times ``scale``).

    Example: a ray from (0, 0, 10) straight down, floor z = -1 over [-5, 5]^2, scale 0.1,
    t in [0, 2]: it crosses at world t = 11, local 1.1, so t1 = 1.1, hit, xy = (0, 0).
    """
    o = np.asarray(o_world, dtype=np.float64)
    d = np.asarray(d_world, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    down = (d[:, 2] < 0.0) & (o[:, 2] > floor.z)
    t_w = np.where(down, (floor.z - o[:, 2]) / np.where(down, d[:, 2], -1.0), np.inf)
    xy = o[:, :2] + np.where(np.isfinite(t_w), t_w, 0.0)[:, None] * d[:, :2]
    x0, x1, y0, y1 = floor.rect
    t_l = t_w * float(scale)
    hit = (down & (xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)
           & (t_l > np.asarray(t0)) & (t_l < np.asarray(t1)))
    return np.where(hit, t_l, t1), hit, xy


def floor_lookup(floor: Floor, xy) -> np.ndarray:
    """Rule 7b's values (N, 7) in [0, 1] (rgb, 4 features) at world points (N, 2): bilinear over
    texel centres, indices clamped to the texture. Example: a 1 x 2 texture with bytes 0 and 255
    over x in [0, 2] reads 0.5 at x = 1 and 0 at x = 0.2 (left of the first centre, clamped)."""
    tex = floor.texels.astype(np.float64) / 255.0
    h, w = tex.shape[:2]
    x0, x1, y0, y1 = floor.rect
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    u = np.clip((xy[:, 0] - x0) / (x1 - x0) * w - 0.5, 0.0, w - 1.0)
    v = np.clip((xy[:, 1] - y0) / (y1 - y0) * h - 0.5, 0.0, h - 1.0)
    j0 = np.minimum(np.floor(u).astype(np.int64), w - 1)
    i0 = np.minimum(np.floor(v).astype(np.int64), h - 1)
    j1, i1 = np.minimum(j0 + 1, w - 1), np.minimum(i0 + 1, h - 1)
    fu, fv = (u - j0)[:, None], (v - i0)[:, None]
    return ((1 - fv) * ((1 - fu) * tex[i0, j0] + fu * tex[i0, j1])
            + fv * ((1 - fu) * tex[i1, j0] + fu * tex[i1, j1]))


def baked_field_fn(block: BakedBlock) -> FieldFn:
    """field_fn for :func:`march` reading a baked block (training-frame points -> viewer lookups).
    Same result as :func:`field_values`, evaluating textures only where the viewer samples."""
    def fn(c_train: torch.Tensor):
        z = c_train @ _M.T
        n = z.shape[0]
        mask = occupied(block, z)
        vals = torch.zeros(n, 8, dtype=torch.float64)
        sel = torch.nonzero(mask).view(-1)
        if sel.numel():
            g, stored = grid_lookup(block, z[sel])
            sel, g = sel[stored], g[stored]
            mask[:] = False
            mask[sel] = True
            vals[sel] = g + plane_lookup(block, z[sel])
        return vals, mask
    return fn


# --------------------------------------------------------------------------- shading and frames


def deferred_mlp(weights: dict, rgb, features, dirs, input_zero: float = 0.1 / 255.0) -> np.ndarray:
    """Rule 10: the deferred MLP's residual colour (N, 3) for composited diffuse rgb (with the
    background), accumulated features and unit world directions. Layers y = x W + b, W [in][out]."""
    x = torch.cat([_as_t(rgb).double(), _as_t(features).double(),
                   encode_direction(_as_t(dirs).double())], dim=-1)
    x = torch.where(x.abs() < input_zero, torch.zeros_like(x), x)
    n_layers = len([k for k in weights if k.endswith("_weights")])
    for i in range(n_layers):
        w = torch.as_tensor(np.asarray(weights[f"{i}_weights"], dtype=np.float64))
        b = torch.as_tensor(np.asarray(weights[f"{i}_bias"], dtype=np.float64))
        x = x @ w + b
        x = torch.relu(x) if i < n_layers - 1 else torch.sigmoid(x)
    return x.numpy()


def camera_rays(K, c2w, width: int, height: int, near: float):
    """World rays of a pinhole OpenCV camera: origins (R, 3), unit directions (R, 3) and the
    near-plane distance per ray (R,), pixels row-major, centres at +0.5."""
    K = np.asarray(K, dtype=np.float64)
    c2w = np.asarray(c2w, dtype=np.float64)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=-1)
    cam = pix @ np.linalg.inv(K).T
    d = cam @ c2w[:3, :3].T
    norm = np.linalg.norm(d, axis=-1)
    o = np.broadcast_to(c2w[:3, 3], d.shape).copy()
    return o, d / norm[:, None], near * norm


def render_rays(blocks: Sequence[BakedBlock], o_world, d_world, t_near_world, cam_xy, mlp,
                settings: RenderSettings = RenderSettings(), order: Sequence[int] | None = None,
                field_fns: Sequence[FieldFn] | None = None) -> dict[str, np.ndarray]:
    """Rules 1-10 for world rays through a set of non-overlapping blocks (one LOD cut).

    ``order``: front-to-back block order (default: ``visibility_order(cam_xy, owned boxes)``).
    ``field_fns``: per block, render this field instead of the baked textures (same sampling),
    used for the "trained" side of bake metrics. ``mlp``: one weights dict (shared, rule 10), a
    list aligned with ``blocks`` (per-block MLPs before joint refinement: each pixel uses the MLP
    of the block with the largest blend weight ``prod_{j<k}(1 - a_j) a_k``, the first block in
    order when all are 0), or None (no MLP). Returns ``rgb`` (final, unclipped), ``diffuse`` (C'
    incl. background), ``features``, ``alpha`` (1 - V), ``alpha_fields`` (the fields' own
    opacity, up to the floors: where the fields alone leave the ray open), ``dominant_block``, each (R, ...).
    """
    from citymath.geometry import visibility_order

    o_world = np.asarray(o_world, dtype=np.float64)
    r = o_world.shape[0]
    if order is None:
        cells = np.array([[-math.inf if b.owned[0] is None else b.owned[0], math.inf if b.owned[1] is None else b.owned[1],
                           -math.inf if b.owned[2] is None else b.owned[2], math.inf if b.owned[3] is None else b.owned[3]]
                          for b in blocks], dtype=np.float64).reshape(-1, 4)
        order = visibility_order(np.asarray(cam_xy, dtype=np.float64)[:2], cells) if len(blocks) else []
    C = np.zeros((r, 3))
    F = np.zeros((r, 4))
    V = np.ones(r)
    V_fields = np.ones(r)
    best_w = np.full(r, -1.0)
    best_k = np.zeros(r, dtype=np.int64)
    for k in order:
        b = blocks[k]
        o_l, d_l, t0, t1 = block_interval(o_world, d_world, t_near_world, b.center, b.scale, b.owned, settings.t_far)
        step = b.voxel_size_to_use / settings.step_mult
        fn = field_fns[k] if field_fns is not None else baked_field_fn(b)
        on_floor = None
        if settings.floor and b.floor is not None:
            t1, on_floor, xy = floor_crossing(b.floor, o_world, d_world, t0, t1, b.scale)
        out = march(o_l, d_l, t0, t1, step, fn, settings)
        V_fields = V_fields * (1.0 - out["alpha"])
        if on_floor is not None and on_floor.any():
            rest = (1.0 - out["alpha"][on_floor])[:, None]
            val = floor_lookup(b.floor, xy[on_floor])
            out["rgb"][on_floor] += rest * val[:, :3]
            out["features"][on_floor] += rest * val[:, 3:]
            out["alpha"][on_floor] = 1.0
        w = V * out["alpha"]
        better = w > best_w
        best_w = np.where(better, w, best_w)
        best_k = np.where(better, k, best_k)
        C += V[:, None] * out["rgb"]
        F += V[:, None] * out["features"]
        V = V * (1.0 - out["alpha"])
    diffuse = C + V[:, None] * np.asarray(settings.background, dtype=np.float64)[None]
    rgb = diffuse.copy()
    d = np.asarray(d_world, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    if isinstance(mlp, dict):
        rgb = diffuse + deferred_mlp(mlp, diffuse, F, d, settings.mlp_input_zero)
    elif mlp is not None:  # per block: the MLP of the block with the largest blend weight
        for k in np.unique(best_k):
            sel = best_k == k
            if mlp[k] is not None:
                rgb[sel] = diffuse[sel] + deferred_mlp(mlp[k], diffuse[sel], F[sel], d[sel], settings.mlp_input_zero)
    return {"rgb": rgb, "diffuse": diffuse, "features": F, "alpha": 1.0 - V, "alpha_fields": 1.0 - V_fields,
            "dominant_block": best_k}


def lod_cut(blocks: Sequence[dict], levels: Sequence[dict], cam_pos) -> list[int]:
    """The viewer's level-of-detail choice: indices of a non-overlapping set of blocks.

    Start from every block of the coarsest level; replace a block of level L > 0 by its children
    while the camera is closer than ``handover_distance`` of level L - 1 to the block's box
    (``cell`` x ``z_range``; Euclidean distance, 0 inside). ``blocks``/``levels``: manifest entries.
    A block whose children are not all present is kept.
    """
    by_id = {b["id"]: i for i, b in enumerate(blocks)}
    hand = {lv["level"]: lv["handover_distance"] for lv in levels}
    p = np.asarray(cam_pos, dtype=np.float64)
    top = max(b["level"] for b in blocks)
    todo = [i for i, b in enumerate(blocks) if b["level"] == top]
    out = []
    while todo:
        i = todo.pop()
        b = blocks[i]
        lo = np.array([b["cell"][0], b["cell"][2], b["z_range"][0]])
        hi = np.array([b["cell"][1], b["cell"][3], b["z_range"][1]])
        dist = float(np.linalg.norm(np.maximum(0.0, np.maximum(lo - p, p - hi))))
        kids = [by_id.get(c) for c in b.get("children", [])]
        h = hand.get(b["level"] - 1)
        if b["level"] > 0 and kids and all(k is not None for k in kids) and h is not None and dist < h:
            todo.extend(kids)
        else:
            out.append(i)
    return sorted(out)


def render_camera(blocks: Sequence[BakedBlock], K, c2w, width: int, height: int, mlp,
                  settings: RenderSettings = RenderSettings(), **kw) -> dict[str, np.ndarray]:
    """Render one camera; every output reshaped to (H, W, ...). ``rgb`` is clipped to [0, 1]."""
    o, d, tn = camera_rays(K, c2w, width, height, settings.near)
    out = render_rays(blocks, o, d, tn, np.asarray(c2w, dtype=np.float64)[:2, 3], mlp, settings, **kw)
    res = {k: v.reshape(height, width, *v.shape[1:]) for k, v in out.items()}
    res["rgb"] = np.clip(res["rgb"], 0.0, 1.0)
    return res
