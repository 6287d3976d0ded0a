"""Ray-box tests, ray walks through the ground-plane block grid, and block visibility order.

Blocks are vertical prisms over axis-aligned ground rectangles, so everything here works on the
ray's xy projection (except :func:`ray_aabb`, which is dimension-agnostic).  Ground rectangles
are given as ``(xmin, xmax, ymin, ymax)`` (the partition artifact's ``cell`` layout); bounds may
be +-inf for the outer ring.

Grid convention (``origin``, ``cell`` = (sx, sy), ``nx``, ``ny``): boundaries are
``origin + b * cell`` for b = 1 .. n-1, evaluated in the input's dtype; cell i owns
[origin + i sx, origin + (i+1) sx) (half-open), and the outer ring extends to infinity
(i = 0 owns x < origin + sx, i = nx-1 owns x >= origin + (nx-1) sx); likewise in y.

Visibility order, checked rather than trusted (tests/test_geometry.py):

* The grid rule holds (docs/design.md §5.3): in a uniform grid (outer ring infinite or not) a
  ray from the camera changes i (and j) monotonically, so |i - i_cam| + |j - j_cam| grows by 1
  (2 at a corner) at every crossing and sorting by it is exact for every ray of the frame
  (:func:`grid_order`).
  (So does sorting by centre distance for a *finite* uniform grid -- the paper's heuristic fails
  for mixed cell sizes and unbounded outer cells.)
* The statement "for disjoint axis-aligned rectangles the can-occlude relation is acyclic from
  a point" is FALSE in general: four rectangles in a pinwheel around the camera form a cycle
  (see ``test_pinwheel_has_no_order``).  Quadtree LOD cuts (and any guillotine layout) always
  have an exact order: :func:`visibility_order` recursively splits the set by an axis-aligned
  line that cuts no rectangle and visits the camera's side first (a BSP traversal, exact for
  every ray, no angles or tolerances).  Only for non-guillotine subsets does it fall back to a
  topological sort of the pairwise relation, raising ``ValueError`` on a cycle.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

__all__ = ["ray_aabb", "cell_of", "ray_cells", "visibility_order", "grid_order", "crossing_order"]


def _is_torch(*xs) -> bool:
    return any(isinstance(x, torch.Tensor) for x in xs)


# --------------------------------------------------------------------------- ray / box


def ray_aabb(o, d, lo, hi):
    """Batched slab test of rays ``o + t d`` against closed boxes [lo, hi] (last axis = dims).

    Per axis, with d_a != 0: t in [min(t1, t2), max(t1, t2)], t1 = (lo_a - o_a)/d_a,
    t2 = (hi_a - o_a)/d_a; with d_a == 0: all t if lo_a <= o_a <= hi_a, else none (no 0 * inf).
    ``t_near = max_a``, ``t_far = min_a``; ``t_near > t_far`` means a miss.  Bounds may be
    +-inf.  Works on torch tensors or numpy arrays (broadcasting); returns (t_near, t_far) with
    the batch shape.  A ray lying in a face plane counts as hitting (closed box).

    >>> tn, tf = ray_aabb(torch.tensor([[0., 0.5, 0.], [0., 2., 0.]]), torch.tensor([1., 0., 0.]),
    ...                   torch.tensor([1., 0., -math.inf]), torch.tensor([2., 1., math.inf]))
    >>> tn, tf
    (tensor([1., inf]), tensor([2., -inf]))
    """
    if _is_torch(o, d, lo, hi):
        o, d, lo, hi = (torch.as_tensor(v) for v in (o, d, lo, hi))
        dt = torch.promote_types(torch.promote_types(o.dtype, d.dtype), torch.promote_types(lo.dtype, hi.dtype))
        if not dt.is_floating_point:
            dt = torch.get_default_dtype()
        o, d, lo, hi = (v.to(dt) for v in (o, d, lo, hi))
        zero = d == 0
        d_safe = torch.where(zero, torch.ones_like(d), d)
        t1 = (lo - o) / d_safe
        t2 = (hi - o) / d_safe
        inside = (o >= lo) & (o <= hi)
        inf = torch.full_like(t1, math.inf)
        tn = torch.where(zero, torch.where(inside, -inf, inf), torch.minimum(t1, t2))
        tf = torch.where(zero, torch.where(inside, inf, -inf), torch.maximum(t1, t2))
        return torch.amax(tn, dim=-1), torch.amin(tf, dim=-1)
    o, d, lo, hi = (np.asarray(v, dtype=np.float64) for v in (o, d, lo, hi))
    zero = d == 0
    d_safe = np.where(zero, 1.0, d)
    with np.errstate(invalid="ignore"):
        t1 = (lo - o) / d_safe
        t2 = (hi - o) / d_safe
    inside = (o >= lo) & (o <= hi)
    tn = np.where(zero, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    tf = np.where(zero, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    return tn.max(axis=-1), tf.min(axis=-1)


# --------------------------------------------------------------------------- grid ownership


def _cell_index_1d(x, o, s, n):
    """Half-open cell index along one axis, clamped to [0, n-1], exact w.r.t. o + b*s."""
    if isinstance(x, torch.Tensor):
        xf = x if x.is_floating_point() else x.to(torch.get_default_dtype())
        u = torch.nan_to_num((xf - o) / s, nan=0.0).clamp(-1.0, float(n))
        i = torch.floor(u)
        lo = o + i * s
        i = torch.where(xf < lo, i - 1, i)
        i = torch.where(xf >= o + (i + 1) * s, i + 1, i)
        return i.clamp(0, n - 1).to(torch.long)
    xf = np.asarray(x, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        u = np.clip(np.nan_to_num((xf - o) / s, nan=0.0), -1.0, float(n))
    i = np.floor(u)
    i = np.where(xf < o + i * s, i - 1, i)
    i = np.where(xf >= o + (i + 1) * s, i + 1, i)
    return np.clip(i, 0, n - 1).astype(np.int64)


def cell_of(x, y, origin, cell, nx: int, ny: int):
    """Grid cell (i, j) that owns ground points (x, y): half-open, outer ring clamped.

    i = clamp(k, 0, nx-1) with k the integer such that origin_x + k sx <= x < origin_x + (k+1) sx
    (computed with floor and then corrected against the exact boundary values, so a point on a
    boundary belongs to exactly one cell); likewise j.  Vectorized over numpy arrays or torch
    tensors (returns int64 / torch.long of the same kind).  NaN maps to the cell at u = 0.

    >>> cell_of(np.array([-5.0, 0.0, 1.0, 1.5, 2.0, 99.0]), np.zeros(6), (0.0, 0.0), (1.0, 1.0), 3, 3)[0]
    array([0, 0, 1, 1, 2, 2])
    """
    return (_cell_index_1d(x, float(origin[0]), float(cell[0]), int(nx)),
            _cell_index_1d(y, float(origin[1]), float(cell[1]), int(ny)))


# --------------------------------------------------------------------------- ray walk


def _axis_events(o: float, d: float, origin: float, s: float, n: int, t_min: float, t_max: float):
    """Start cell index just after t_min and the (t, new index) crossings in (t_min, t_max)."""
    if d == 0 or n == 1:
        return int(_cell_index_1d(np.float64(o), origin, s, n)), np.empty(0), np.empty(0, np.int64)
    b = np.arange(1, n, dtype=np.float64)
    with np.errstate(over="ignore"):
        tb = ((origin + b * s) - o) / d  # monotone in b (increasing for d > 0, decreasing for d < 0)
    done = int(np.count_nonzero(tb <= t_min))
    sel = (tb > t_min) & (tb < t_max)
    if d > 0:
        start = done  # boundaries 1..done already crossed
        ts, new = tb[sel], np.arange(1, n, dtype=np.int64)[sel]
    else:
        start = (n - 1) - done  # crossing boundary b going left enters cell b-1
        ts, new = tb[sel][::-1], (np.arange(1, n, dtype=np.int64)[sel] - 1)[::-1]
    return start, ts, new


def ray_cells(o, d, origin, cell, nx: int, ny: int, t_min: float = 0.0, t_max: float = math.inf):
    """Ordered grid cells that one ray's xy projection crosses within [t_min, t_max].

    Returns a list of ``(i, j, t0, t1)`` with t0 < t1, contiguous (t1 of one = t0 of the next),
    covering [t_min, t_max].  Crossing parameters are t_b = (origin + b*cell - o)/d per axis;
    the cell index along an axis is derived from how many boundaries were crossed (not from the
    midpoint), so the walk is self-consistent: i and j change monotonically, by one at a time,
    and a crossing through a grid corner changes both at once (no zero-length segment).  A
    sample at parameter t is owned by ``cell_of(o + t d)``; segments agree with that except
    within rounding of a crossing.  Vertical rays (dx = dy = 0) stay in ``cell_of(o)``.  Inputs
    are 2- or 3-vectors (only x, y are used), evaluated in float64.  Empty list if t_max <= t_min.

    >>> [(i, j, float(t0), float(t1)) for i, j, t0, t1 in
    ...  ray_cells([0.5, 0.5, 9.0], [1.0, 1.0, 0.0], (0.0, 0.0), (1.0, 1.0), 3, 3, 0.0, 2.0)]
    [(0, 0, 0.0, 0.5), (1, 1, 0.5, 1.5), (2, 2, 1.5, 2.0)]
    """
    t_min, t_max = float(t_min), float(t_max)
    if not t_max > t_min:
        return []
    o = np.asarray(o, dtype=np.float64)
    d = np.asarray(d, dtype=np.float64)
    i, tx, ix = _axis_events(float(o[0]), float(d[0]), float(origin[0]), float(cell[0]), int(nx), t_min, t_max)
    j, ty, jy = _axis_events(float(o[1]), float(d[1]), float(origin[1]), float(cell[1]), int(ny), t_min, t_max)
    ts = np.concatenate([tx, ty])
    axis = np.concatenate([np.zeros(len(tx), np.int64), np.ones(len(ty), np.int64)])
    new = np.concatenate([ix, jy])
    order = np.argsort(ts, kind="stable")
    out = []
    t_cur = t_min
    for k in order:
        t = float(ts[k])
        if t > t_cur:
            out.append((int(i), int(j), t_cur, t))
            t_cur = t
        if axis[k] == 0:
            i = int(new[k])
        else:
            j = int(new[k])
    out.append((int(i), int(j), t_cur, t_max))
    return out


# --------------------------------------------------------------------------- visibility order


def grid_order(cam_xy, origin, cell, nx: int, ny: int) -> np.ndarray:
    """Exact front-to-back order of all cells of a uniform grid: sort by |i-i_cam| + |j-j_cam|.

    Returns an (nx*ny, 2) int64 array of (i, j).  Exact for every ray from ``cam_xy`` (see the
    module docstring; ties can never lie on one ray, so their order is arbitrary).

    >>> grid_order((0.5, 0.5), (0, 0), (1, 1), 2, 2).tolist()
    [[0, 0], [0, 1], [1, 0], [1, 1]]
    """
    ic, jc = cell_of(np.float64(cam_xy[0]), np.float64(cam_xy[1]), origin, cell, nx, ny)
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    ij = np.stack([ii.ravel(), jj.ravel()], axis=1)
    dist = np.abs(ij[:, 0] - ic) + np.abs(ij[:, 1] - jc)
    return ij[np.argsort(dist, kind="stable")]


def _split(rects: np.ndarray, idx: np.ndarray, axis: int):
    """Best axis-aligned split line of the rectangles ``idx`` along ``axis`` that cuts none.

    Returns (line, left_mask) or None.  Sorting by min, a split after position k is valid when
    max(max_0..k) <= min_{k+1}; the most balanced valid split is chosen.
    """
    lo, hi = rects[idx, 2 * axis], rects[idx, 2 * axis + 1]
    srt = np.argsort(lo, kind="stable")
    pref = np.maximum.accumulate(hi[srt])
    ok = pref[:-1] <= lo[srt][1:]
    if not ok.any():
        return None
    ks = np.nonzero(ok)[0]
    k = ks[np.argmin(np.abs(ks + 1 - len(idx) / 2))]
    left = np.zeros(len(idx), bool)
    left[srt[: k + 1]] = True
    return float(lo[srt][k + 1]), left


def _dirs_to_corners(c: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Directions from c to the four corners of r (infinite corners -> recession directions)."""
    out = []
    for x in (r[0], r[1]):
        for y in (r[2], r[3]):
            dx = np.sign(x) if math.isinf(x) else x - c[0]
            dy = np.sign(y) if math.isinf(y) else y - c[1]
            if math.isinf(x) and not math.isinf(y):
                dy = 0.0
            if math.isinf(y) and not math.isinf(x):
                dx = 0.0
            out.append((dx, dy))
    return np.asarray(out, dtype=np.float64)


def _cone(c: np.ndarray, r: np.ndarray):
    """Angular interval (lo, hi) of directions from c meeting the open rectangle r; None = all."""
    if r[0] <= c[0] <= r[1] and r[2] <= c[1] <= r[3]:
        return None
    v = _dirs_to_corners(c, r)
    ref = v.sum(axis=0)
    if not np.any(ref):  # a strip infinite both ways: all corners are recession directions
        if math.isinf(r[0]) and math.isinf(r[1]):
            ref = np.array([0.0, 1.0 if r[2] > c[1] else -1.0])
        else:
            ref = np.array([1.0 if r[0] > c[0] else -1.0, 0.0])
    base = math.atan2(ref[1], ref[0])
    rel = np.arctan2(ref[0] * v[:, 1] - ref[1] * v[:, 0], v @ ref)
    return base + rel.min(), base + rel.max()


def _can_occlude(c: np.ndarray, a: np.ndarray, b: np.ndarray) -> int:
    """+1 if some ray from c meets open a then open b, -1 if b then a, 0 if no ray meets both."""
    ca, cb = _cone(c, a), _cone(c, b)
    if ca is None and cb is None:
        return 0  # camera on a shared boundary: each ray enters at most one of them
    if ca is None:
        return 1
    if cb is None:
        return -1
    overlap = any(
        min(ca[1], cb[1] + k) - max(ca[0], cb[0] + k) > 1e-12 for k in (-2 * math.pi, 0.0, 2 * math.pi)
    )
    if not overlap:
        return 0
    # order along any common ray is forced by a separating axis (disjoint interiors)
    for ax in (0, 1):
        if a[2 * ax + 1] <= b[2 * ax]:  # a below b along ax
            if c[ax] <= a[2 * ax + 1]:
                return 1
            if c[ax] >= b[2 * ax]:
                return -1
        if b[2 * ax + 1] <= a[2 * ax]:
            if c[ax] <= b[2 * ax + 1]:
                return -1
            if c[ax] >= a[2 * ax]:
                return 1
    raise ValueError(f"rectangles {a.tolist()} and {b.tolist()} overlap")


def _topo_order(c: np.ndarray, rects: np.ndarray, idx: np.ndarray) -> list[int]:
    n = len(idx)
    succ = [[] for _ in range(n)]
    indeg = np.zeros(n, np.int64)
    for p in range(n):
        for q in range(p + 1, n):
            s = _can_occlude(c, rects[idx[p]], rects[idx[q]])
            if s > 0:
                succ[p].append(q)
                indeg[q] += 1
            elif s < 0:
                succ[q].append(p)
                indeg[p] += 1
    ready = [p for p in range(n) if indeg[p] == 0]
    out = []
    while ready:
        p = ready.pop()
        out.append(int(idx[p]))
        for q in succ[p]:
            indeg[q] -= 1
            if indeg[q] == 0:
                ready.append(q)
    if len(out) < n:
        left = sorted(set(idx.tolist()) - set(out))
        raise ValueError(f"no visibility order exists from camera {c.tolist()}: rectangles {left} "
                         "occlude each other cyclically (pinwheel); split one of them")
    return out


def visibility_order(cam_xy, cells) -> np.ndarray:
    """Exact front-to-back order of disjoint axis-aligned ground rectangles seen from ``cam_xy``.

    ``cells``: (N, 4) ``(xmin, xmax, ymin, ymax)`` with disjoint interiors (they may touch; bounds
    may be +-inf; sizes may differ, e.g. a mixed-level quadtree cut).  Returns int64 indices such
    that along EVERY ray from the camera (xy projection, t >= 0) the rectangles whose interiors it
    crosses appear in increasing position.

    Method: pick a line x = s or y = s that cuts no rectangle's interior and splits the set; every
    ray crosses it at most once, from the camera's side to the other, so the camera's side comes
    first (either side if the camera is on the line: no ray then meets both); recurse.  Exact, no
    tolerances, O(N log^2 N) for balanced layouts.  Groups with no such line (non-guillotine, e.g.
    a pinwheel) fall back to a topological sort of "some ray meets a before b" (angular intervals
    in float64); a cyclic relation raises ``ValueError``.

    >>> visibility_order((0.5, 0.5), [(1, 2, 0, 2), (0, 1, 0, 1), (0, 1, 1, 2)]).tolist()
    [1, 2, 0]
    """
    rects = np.asarray(cells, dtype=np.float64).reshape(-1, 4)
    c = np.asarray(cam_xy, dtype=np.float64)[:2]
    if len(rects) == 0:
        return np.empty(0, np.int64)
    out: list[int] = []
    stack = [np.arange(len(rects))]
    while stack:  # depth-first, camera side pushed last so it is popped first
        idx = stack.pop()
        if len(idx) == 1:
            out.append(int(idx[0]))
            continue
        best = None
        for ax in (0, 1):
            sp = _split(rects, idx, ax)
            if sp is not None and (best is None or abs(sp[1].sum() - len(idx) / 2) < abs(best[2].sum() - len(idx) / 2)):
                best = (ax, sp[0], sp[1])
        if best is None:
            out.extend(_topo_order(c, rects, idx))
            continue
        ax, line, left = best
        near, far = (idx[left], idx[~left]) if c[ax] <= line else (idx[~left], idx[left])
        stack.append(far)
        stack.append(near)
    return np.asarray(out, dtype=np.int64)


def crossing_order(o, d, cells: Sequence, t_min: float = 0.0, t_max: float = math.inf) -> list[int]:
    """Indices of the rectangles whose interiors one ray's xy projection crosses, in ray order.

    Uses the slab test on open rectangles (a crossing of zero length is not a crossing).  Handy
    to build per-ray blend orders and to check :func:`visibility_order`.
    """
    rects = np.asarray(cells, dtype=np.float64).reshape(-1, 4)
    o2 = np.asarray(o, dtype=np.float64)[:2]
    d2 = np.asarray(d, dtype=np.float64)[:2]
    lo = rects[:, [0, 2]]
    hi = rects[:, [1, 3]]
    tn, tf = ray_aabb(o2[None], d2[None], lo, hi)
    # open interior: an axis with d == 0 must be strictly inside
    strict = np.all((d2[None] != 0) | ((o2[None] > lo) & (o2[None] < hi)), axis=1)
    tn = np.maximum(tn, t_min)
    tf = np.minimum(tf, t_max)
    hit = strict & (tf > tn)
    idx = np.nonzero(hit)[0]
    return idx[np.argsort(tn[idx], kind="stable")].tolist()
