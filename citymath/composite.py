"""Rendering one ray batch through several submodels: block-based volume rendering (docs/design.md §5).

A *cut* is a set of blocks placed in the world (:class:`Placed`: a submodel, its local frame
``local = (world - center) * scale`` and the ground box it owns, ``(xmin, xmax, ymin, ymax)`` with
``None`` for an unbounded side). The boxes of a cut have disjoint interiors (one level of a
partition, or a mixed-level LOD cut). World rays are float64 (origins, unit directions, near bound).

For every block k of the cut (:func:`block_samples`):

1. the ray is clipped to the block's owned prism (slab test on the xy box; rays that miss it cost
   nothing) and the block samples its part in its own frame with its own sampler (constant
   contracted step, its occupancy grid), from ``max(near, entry)``;
2. a sample is **owned** by k when the world (x, y) of its midpoint lies in k's box, half-open
   ``[xmin, xmax) x [ymin, ymax)`` (so a point on a boundary has exactly one owner); other samples
   are dropped before the field is evaluated;
3. samples past the block's own transmittance ``early_stop`` are dropped (the blended
   transmittance is never larger, so they stay negligible);
4. the field gives pre-activation values, density, diffuse colour and features. Optical depth
   ``tau = sigma_local * delta_local`` is frame-invariant, so the blocks' different scales need no
   conversion.

Then (:func:`composite`) each block's owned samples are rendered alone with
``citymath.volrend.render_blocks`` (:func:`render_each`: per-block composites C^k, alpha^k, tau^k and
the t of the block's first sample per ray, a :class:`BlockRenders`), and :func:`blend` blends them
front to back with ``blend_blocks`` in the **exact per-ray crossing order**: blocks sorted by the
world t of their first owned sample on that ray (owned samples of a convex prism are consecutive
along a ray, so this is the order in which the ray crosses them; blocks without samples contribute
nothing and come last). Blending uses the optical depths (log space), so it equals full volume
rendering of the same samples to float32 rounding. Finally ONE deferred MLP runs on the blended
diffuse colour (composited with the background) and features:

    rgb_d = C_d + (1 - alpha) bg,   rgb = rgb_d + MLP(rgb_d, F, dir)

``mlp``: an ``nn.Module`` (the shared global deferred MLP after joint refinement), ``None`` (no
view dependence: Lambertian), or ``"mixture"`` (before refinement, when every block still has its
own tiny MLP: the residual is the blend-weight average of the blocks' MLPs all applied to the same
blended inputs, ``sum_k w_k MLP_k(rgb_d, F, dir) / sum_k w_k`` with w_k = T^k alpha^k, uniform
where a ray hits nothing).

The split is what lets a cut's blocks live in several processes: each renders its own blocks,
the (R, K_own) renders are exchanged, and every process blends the whole cut (``workers.refine``'s
group refinement, docs/design.md §7.3).

:func:`seam_mask` marks rays that cross a block boundary inside the occupied z range (their
segment, t >= near, meets the prisms ``owned box x [z_lo, z_hi]`` of two or more blocks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import torch

from citymath.geometry import ray_aabb
from citymath.sampling import sample_rays
from citymath.volrend import blend_blocks, render_blocks, weights_from_density

__all__ = ["Placed", "world_to_local", "box_bounds", "owns", "block_samples", "BlockRenders", "render_each",
           "mixture_residual", "blend", "composite", "first_sample_t", "blend_order",
           "geometric_order", "seam_mask", "inside_mask"]


def box_bounds(owned: Sequence, dtype=torch.float64, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(lo (2,), hi (2,)) of an owned box (xmin, xmax, ymin, ymax); None -> -inf / +inf."""
    x0, x1, y0, y1 = (None if v is None else float(v) for v in owned)
    lo = torch.tensor([-math.inf if x0 is None else x0, -math.inf if y0 is None else y0], dtype=dtype, device=device)
    hi = torch.tensor([math.inf if x1 is None else x1, math.inf if y1 is None else y1], dtype=dtype, device=device)
    return lo, hi


def owns(owned: Sequence, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Half-open ownership ``xmin <= x < xmax`` and ``ymin <= y < ymax`` (None: unbounded; NaN: no)."""
    x0, x1, y0, y1 = owned
    ok = ~(torch.isnan(x) | torch.isnan(y))
    if x0 is not None:
        ok &= x >= float(x0)
    if x1 is not None:
        ok &= x < float(x1)
    if y0 is not None:
        ok &= y >= float(y0)
    if y1 is not None:
        ok &= y < float(y1)
    return ok


@dataclass
class Placed:
    """A submodel placed in the world: ``model`` (``citymath.field.SubModel``-like: ``field``, ``step``,
    ``occupancy``, ``deferred``), its local frame (float64 ``center``, ``scale``) and its ``owned`` box.

    ``keep``: boxes whose union bounds the samples the block keeps (default: its own ``owned``); a
    distillation student keeps the union of its children's boxes (holes of dropped children excluded).
    """

    model: Any
    center: Any
    scale: float
    owned: tuple
    id: str = ""
    keep: list | None = None
    _lohi: tuple | None = field(default=None, repr=False)

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        self.scale = float(self.scale)
        self.owned = tuple(None if v is None or (isinstance(v, float) and math.isinf(v)) else float(v)
                           for v in self.owned)

    def bounds(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        if self._lohi is None or self._lohi[0].device != torch.device(device):
            self._lohi = box_bounds(self.owned, device=device)
        return self._lohi

    def to_local(self, o_world: torch.Tensor) -> torch.Tensor:
        return world_to_local(o_world, self.center, self.scale)


def world_to_local(o_world: torch.Tensor, center, scale: float) -> torch.Tensor:
    """World (float64) -> block-local float32: subtract the centre in float64 first, then scale
    (docs/design.md §3.2). A point 500000.25 m from the origin, centre 500000, scale 0.05: 0.0125."""
    c = torch.as_tensor(np.asarray(center, dtype=np.float64), device=o_world.device)
    return ((o_world.double() - c) * scale).float()


def _empty_part(device) -> dict:
    z = torch.zeros(0, device=device)
    return {"ray": torch.zeros(0, dtype=torch.long, device=device), "t": torch.zeros(0, dtype=torch.float64, device=device),
            "delta": z, "sigma": z, "rgb": z.view(0, 3), "feat": z.view(0, 4), "v": z.view(0, 8),
            "pos": z.view(0, 3), "n_candidates": 0}


def block_samples(pb: Placed, o: torch.Tensor, d: torch.Tensor, t_min: torch.Tensor,
                  jitter: torch.Tensor | None = None, early_stop: float = 1e-4, grad: bool = False,
                  use_occupancy: bool = True) -> dict:
    """The samples block ``pb`` owns on world rays ``o + t d`` (t >= ``t_min``), with field values.

    ``o``, ``d`` (R, 3) float64 (d unit), ``t_min`` (R,) float64 world; ``jitter`` (R,) in [0, 1).
    Returns packed samples sorted by ray: ``ray`` (S,) global ray index, ``t`` (S,) float64 world
    distance of the midpoint, ``delta`` local interval length, ``sigma`` local density (so tau =
    sigma delta), ``rgb`` (S, 3), ``feat`` (S, 4), ``v`` (S, 8) pre-activation values, ``pos`` (S, 3)
    contracted local positions. Field values carry gradients iff ``grad``."""
    m = pb.model
    dev = o.device
    lo, hi = pb.bounds(dev)
    tn, tf = ray_aabb(o[:, :2], d[:, :2], lo, hi)
    t0 = torch.maximum(t_min.double(), tn)
    rows = torch.nonzero(tf > t0).view(-1)
    if rows.numel() == 0:
        return _empty_part(dev)
    o_loc = pb.to_local(o[rows])
    d_loc = d[rows].float()
    d_loc = d_loc / d_loc.norm(dim=-1, keepdim=True)
    tmin_loc = (t0[rows] * pb.scale).float()
    jit = None if jitter is None else jitter[rows]
    with torch.no_grad():
        smp = sample_rays(o_loc, d_loc, m.step, m.occupancy if use_occupancy else None, jit, t_min=tmin_loc)
        if len(smp) == 0:
            return _empty_part(dev)
        t_mid = (0.5 * (smp.t0.double() + smp.t1.double())) / pb.scale
        ro = o[rows][smp.ray_indices]
        rd = d[rows][smp.ray_indices]
        px = ro[:, 0] + t_mid * rd[:, 0]
        py = ro[:, 1] + t_mid * rd[:, 1]
        keep = torch.zeros_like(px, dtype=torch.bool)
        for box in (pb.keep or [pb.owned]):
            keep |= owns(box, px, py)
        smp = smp.select(keep)
        t_mid = t_mid[keep]
        if len(smp) and early_stop > 0:
            sig = m.field.density(smp.positions)
            _, trans, _ = weights_from_density(sig, smp.delta, smp.ray_indices, len(rows))
            alive = trans > early_stop
            smp = smp.select(alive)
            t_mid = t_mid[alive]
    if len(smp) == 0:
        return _empty_part(dev)
    with torch.set_grad_enabled(grad and torch.is_grad_enabled()):
        v = m.field.values(smp.positions)
        sigma, rgb, feat = m.field.activate(v)
    return {"ray": rows[smp.ray_indices], "t": t_mid, "delta": smp.delta, "sigma": sigma, "rgb": rgb,
            "feat": feat, "v": v, "pos": smp.positions, "n_candidates": smp.n_candidates}


def first_sample_t(ray: torch.Tensor, block: torch.Tensor, t: torch.Tensor, n_rays: int,
                   n_blocks: int) -> torch.Tensor:
    """(n_rays, n_blocks) float64: per ray and block the world t of the block's first sample on the
    ray, +inf where it has none."""
    first = torch.full((n_rays * n_blocks,), math.inf, dtype=torch.float64, device=ray.device)
    if ray.numel():
        first.scatter_reduce_(0, ray * n_blocks + block, t.double(), reduce="amin", include_self=True)
    return first.view(n_rays, n_blocks)


def blend_order(first_t: torch.Tensor) -> torch.Tensor:
    """(n_rays, n_blocks) long from :func:`first_sample_t`: per ray the blocks sorted by the t of
    their first sample (ties by block index); blocks with no sample on the ray are padding (-1) at
    the end. First t [[2.0, inf, 1.0]] -> [[2, 0, -1]]."""
    srt, order = torch.sort(first_t, dim=1, stable=True)
    return torch.where(torch.isfinite(srt), order, torch.full_like(order, -1))


def geometric_order(o: torch.Tensor, d: torch.Tensor, t_min: torch.Tensor, boxes: Sequence) -> torch.Tensor:
    """(R, K) long: per ray the blocks whose owned prism its segment (t >= t_min) crosses with
    positive length, sorted by entry t; -1 padding. Exact for disjoint convex prisms."""
    lo = torch.stack([box_bounds(b, device=o.device)[0] for b in boxes])  # (K, 2)
    hi = torch.stack([box_bounds(b, device=o.device)[1] for b in boxes])
    tn, tf = ray_aabb(o[:, None, :2].double(), d[:, None, :2].double(), lo[None], hi[None])  # (R, K)
    t0 = torch.maximum(tn, t_min.double()[:, None])
    hit = tf > t0
    key = torch.where(hit, t0, torch.full_like(t0, math.inf))
    srt, order = torch.sort(key, dim=1, stable=True)
    return torch.where(torch.isfinite(srt), order, torch.full_like(order, -1))


def _slab(o: torch.Tensor, d: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """ray_aabb, except that an axis the ray does not move along needs half-open ``lo <= o < hi`` (a ray
    lying in a shared face belongs to one block only, as its samples do)."""
    tn, tf = ray_aabb(o, d, lo, hi)
    flat = (d == 0) & ~((o >= lo) & (o < hi))
    miss = flat.any(-1)
    return torch.where(miss, torch.full_like(tn, math.inf), tn), torch.where(miss, torch.full_like(tf, -math.inf), tf)


def seam_mask(o: torch.Tensor, d: torch.Tensor, t_min: torch.Tensor, boxes: Sequence, z_lo: float,
              z_hi: float) -> torch.Tensor:
    """(R,) bool: the ray's segment t >= t_min within the slab z_lo <= z <= z_hi crosses the owned
    prisms of two or more blocks with positive length (its samples in the occupied z range are owned
    by >= 2 blocks)."""
    o = o.double()
    d = d.double()
    n = 0
    for b in boxes:
        lo2, hi2 = box_bounds(b, device=o.device)
        lo = torch.cat([lo2, torch.tensor([z_lo], dtype=torch.float64, device=o.device)])
        hi = torch.cat([hi2, torch.tensor([z_hi], dtype=torch.float64, device=o.device)])
        tn, tf = _slab(o, d, lo, hi)
        n = n + (tf > torch.maximum(tn, t_min.double())).long()
    return torch.as_tensor(n) >= 2


def inside_mask(o: torch.Tensor, d: torch.Tensor, t_min: torch.Tensor, box: Sequence, z_lo: float,
                z_hi: float) -> torch.Tensor:
    """(R,) bool: the ray's segment t >= t_min within the slab z_lo <= z <= z_hi is non-empty and lies
    in the prism of ``box`` (closed); every ray when the box is unbounded on all sides. Such a ray's
    visible content is explained by the block of ``box`` alone."""
    o = o.double()
    d = d.double()
    r = o.shape[0]
    if all(v is None for v in box):
        return torch.ones(r, dtype=torch.bool, device=o.device)
    inf = math.inf
    ta, tb = ray_aabb(o, d, torch.tensor([-inf, -inf, z_lo], dtype=torch.float64, device=o.device),
                      torch.tensor([inf, inf, z_hi], dtype=torch.float64, device=o.device))
    ta = torch.maximum(ta, t_min.double())
    lo, hi = box_bounds(box, device=o.device)
    tx0, tx1 = _slab(o[:, :2], d[:, :2], lo, hi)
    return (tb > ta) & (tx0 <= ta) & (tx1 >= tb)


@dataclass
class BlockRenders:
    """Every block of a cut rendered alone on the same R rays, blocks in cut order (axis 1).

    ``colours`` (R, K, 8): C^k of (diffuse rgb, 4 features, world t) (``render_blocks``),
    ``alphas`` / ``tau`` (R, K): alpha^k and optical depth tau^k, ``first_t`` (R, K) float64: world t
    of the block's first owned sample (+inf: none), which orders the blend; ``n_samples``;
    ``parts``: :func:`block_samples`' dicts when kept. Several of these over disjoint block sets of
    one cut (workers that own different blocks) concatenate along axis 1 into the whole cut's: the
    blend (:func:`blend`) needs nothing else."""

    colours: torch.Tensor
    alphas: torch.Tensor
    tau: torch.Tensor
    first_t: torch.Tensor
    n_samples: int = 0
    parts: list | None = None


def render_each(blocks: Sequence[Placed], o: torch.Tensor, d: torch.Tensor, t_min: torch.Tensor,
                jitter: torch.Tensor | None = None, early_stop: float = 1e-4, grad: bool = False,
                keep_parts: bool = False) -> BlockRenders:
    """Each block's owned samples (:func:`block_samples`) composited alone (``render_blocks``):
    the per-block half of :func:`composite`. ``o``, ``d`` float64 (d unit), ``t_min`` (R,)."""
    n = o.shape[0]
    cols, alphas, taus, firsts, parts = [], [], [], [], []
    n_samples = 0
    for pb in blocks:
        p = block_samples(pb, o, d, t_min, jitter, early_stop, grad)
        vals = torch.cat([p["rgb"], p["feat"], p["t"].float()[:, None]], dim=1)
        zero = torch.zeros_like(p["ray"])
        c, a, tau = render_blocks(p["sigma"], p["delta"], vals, p["ray"], zero, n, 1, return_optical_depth=True)
        cols.append(c)
        alphas.append(a)
        taus.append(tau)
        firsts.append(first_sample_t(p["ray"], zero, p["t"], n, 1))
        n_samples += int(p["ray"].numel())
        if keep_parts:
            parts.append(p)
    dev = o.device
    if not blocks:
        return BlockRenders(torch.zeros(n, 0, 8, device=dev), torch.zeros(n, 0, device=dev),
                            torch.zeros(n, 0, device=dev), torch.zeros(n, 0, dtype=torch.float64, device=dev),
                            0, [] if keep_parts else None)
    return BlockRenders(torch.cat(cols, 1), torch.cat(alphas, 1), torch.cat(taus, 1), torch.cat(firsts, 1),
                        n_samples, parts if keep_parts else None)


def mixture_residual(models: Sequence, positions: Sequence[int] | None = None, reduce: Any = None) -> Any:
    """The ``mixture`` view dependence of :func:`blend` for blocks whose submodels are ``models``
    (cut order): ``(rgb_d, F, dir, w) -> sum_k w_k MLP_k(rgb_d, F, dir)`` over the blocks that have a
    deferred MLP, ``w`` the blend weights renormalized over them (uniform where they sum to ~0);
    None when no block has one (Lambertian).

    A share of a cut whose every block has a deferred MLP (one worker's, ``workers.group``):
    ``models`` sit at cut positions ``positions``, the weights are renormalized over the whole cut,
    and ``reduce`` sums the shares of all workers (in place)."""
    if positions is None:
        have = [k for k, m in enumerate(models) if getattr(m, "deferred", None) is not None]
        if not have:
            return None
        columns = [(j, models[k]) for j, k in enumerate(have)]  # (column of weight[:, have], model)
    else:
        have = None
        columns = list(zip(positions, models))

    def residual(rgb_d, feats, dirs, weight):
        w = weight if have is None else weight[:, have]
        tot = w.sum(1, keepdim=True)
        w = torch.where(tot > 1e-6, w / tot.clamp(min=1e-6), torch.full_like(w, 1.0 / w.shape[1]))
        res = torch.zeros_like(rgb_d)
        for c, m in columns:
            res = res + w[:, c:c + 1] * m.deferred(rgb_d, feats, dirs)
        return res if reduce is None else reduce(res)

    return residual


def blend(br: BlockRenders, d: torch.Tensor, background: torch.Tensor, mlp: Any = None,
          mixture: Any = None) -> dict:
    """The cut's composite from its blocks' renders: blocks blended front to back in each ray's
    crossing order (``blend_blocks`` on the optical depths), then the view dependence once.

    ``d`` (R, 3) unit directions, ``background`` float32 scalar, (3,) or (R, 3). ``mlp``: a module
    (``rgb = rgb_d + mlp(rgb_d, F, dir)``), None (``rgb = rgb_d``) or ``"mixture"``, which calls
    ``mixture(rgb_d, F, dir, blend_weights)`` (:func:`mixture_residual`; None: no residual).
    Returns :func:`composite`'s dict (without ``parts``)."""
    order = blend_order(br.first_t)
    blended, alpha = blend_blocks(br.colours, br.alphas, order, optical_depth=br.tau)
    # blend weights T^k alpha^k per block (for the MLP mixture and diagnostics)
    valid = order >= 0
    idx = order.clamp(min=0)
    tau = torch.where(valid, torch.gather(br.tau, 1, idx), torch.zeros_like(br.tau))
    excl = torch.cat([torch.zeros_like(tau[:, :1]), torch.cumsum(tau[:, :-1], dim=1)], dim=1)
    w_ord = torch.exp(-excl) * torch.where(valid, torch.gather(br.alphas, 1, idx), torch.zeros_like(tau))
    weight = torch.zeros_like(br.alphas).scatter_add(1, idx, torch.where(valid, w_ord, torch.zeros_like(w_ord)))
    c_d = blended[:, 0:3]
    feats = blended[:, 3:7]
    depth = blended[:, 7] / alpha.clamp(min=1e-6)
    bgx = background.expand(3) if background.dim() == 0 else background
    rgb_d = c_d + (1.0 - alpha)[:, None] * bgx
    dirs = d.float()
    if mlp is None:
        rgb = rgb_d
    elif isinstance(mlp, str):
        if mlp != "mixture":
            raise ValueError(f"mlp: expected a module, None or 'mixture', got {mlp!r}")
        rgb = rgb_d if mixture is None else rgb_d + mixture(rgb_d, feats, dirs, weight)
    else:
        rgb = rgb_d + mlp(rgb_d, feats, dirs)
    return {"rgb": rgb, "rgb_diffuse": rgb_d, "diffuse": c_d, "features": feats, "opacity": alpha,
            "depth": depth, "block_alpha": br.alphas, "block_weight": weight, "order": order,
            "n_samples": br.n_samples}


def composite(blocks: Sequence[Placed], o: torch.Tensor, d: torch.Tensor, t_min: torch.Tensor | float = 0.0,
              background: torch.Tensor | float = 1.0, mlp: Any = "mixture", jitter: torch.Tensor | None = None,
              early_stop: float = 1e-4, grad: bool = False, chunk: int | None = None,
              keep_parts: bool = False, render: Any = None) -> dict:
    """Render world rays through the cut ``blocks`` (see the module doc): :func:`blend` of
    :func:`render_each`.

    ``o``, ``d`` (R, 3) (float64 recommended; d is normalized here), ``t_min`` scalar or (R,) world
    near bound, ``background`` scalar, (3,) or (R, 3). Returns ``rgb`` (R, 3) final colour,
    ``rgb_diffuse`` (R, 3) diffuse composited on the background, ``diffuse`` (R, 3) C_d (no
    background), ``features`` (R, 4), ``opacity`` (R,), ``depth`` (R,) expected world distance,
    ``block_alpha`` (R, K), ``block_weight`` (R, K) (T^k alpha^k, the blend weights), ``order`` (R, K),
    ``n_samples``; with ``keep_parts`` also ``parts`` (per block, :func:`block_samples`' dicts).
    ``chunk``: render in chunks without autograd (evaluation). ``render``: a stand-in for
    :func:`render_each` and the mixture, ``(o, d, t_min, jitter, early_stop, grad) -> (BlockRenders,
    mixture)`` (a cut whose blocks live in several processes); ``blocks`` is then unused."""
    dev = o.device
    o = o.double()
    d = d.double()
    d = d / d.norm(dim=-1, keepdim=True)
    n = o.shape[0]
    tm = torch.as_tensor(t_min, dtype=torch.float64, device=dev)
    tm = tm.expand(n) if tm.dim() == 0 else tm
    bg = torch.as_tensor(background, dtype=torch.float32, device=dev)
    if chunk is not None:
        outs = []
        with torch.no_grad():
            for a in range(0, max(n, 1), chunk):
                b = slice(a, a + chunk)
                bgc = bg[b] if bg.dim() == 2 else bg
                outs.append(composite(blocks, o[b], d[b], tm[b], bgc, mlp, None if jitter is None else jitter[b],
                                      early_stop, False, None, False, render))
        res = {k: torch.cat([p[k] for p in outs]) for k in outs[0] if k != "n_samples"}
        res["n_samples"] = sum(p["n_samples"] for p in outs)
        return res
    if render is None:
        br = render_each(blocks, o, d, tm, jitter, early_stop, grad, keep_parts)
        mixture = mixture_residual([pb.model for pb in blocks]) if mlp == "mixture" else None
    else:
        br, mixture = render(o, d, tm, jitter, early_stop, grad)
    out = blend(br, d, bg, mlp, mixture)
    if keep_parts:
        out["parts"] = br.parts
    return out
