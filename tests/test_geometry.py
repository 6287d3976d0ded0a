"""citymath.geometry against brute force: slab test, ownership, ray walks, visibility order."""

import doctest
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

import citymath.geometry as geo
from citymath.geometry import cell_of, crossing_order, grid_order, ray_aabb, ray_cells, visibility_order

INF = math.inf


def test_doctests():
    assert doctest.testmod(geo).failed == 0


# --------------------------------------------------------------------------- ray_aabb


def _rand_rays_boxes(rng, n, dim=3):
    lo = rng.uniform(-3, 1, (n, dim))
    hi = lo + rng.uniform(0.1, 3, (n, dim))
    lo[rng.random((n, dim)) < 0.15] = -INF
    hi[rng.random((n, dim)) < 0.15] = INF
    o = rng.uniform(-4, 4, (n, dim))
    d = rng.normal(size=(n, dim))
    d[rng.random((n, dim)) < 0.3] = 0.0
    face = rng.random((n, dim)) < 0.1  # ray in a face plane
    o = np.where(face & np.isfinite(lo), lo, o)
    d = np.where(face, 0.0, d)
    return o, d, lo, hi


def test_ray_aabb_vs_dense_sampling():
    rng = np.random.default_rng(0)
    o, d, lo, hi = _rand_rays_boxes(rng, 400)
    tn, tf = ray_aabb(o, d, lo, hi)
    ts = np.linspace(-30, 30, 6001)
    p = o[:, None, :] + ts[None, :, None] * d[:, None, :]
    inside = np.all((p >= lo[:, None]) & (p <= hi[:, None]), axis=-1)
    in_slab = (ts[None] >= tn[:, None]) & (ts[None] <= tf[:, None])
    margin = 1e-9 * (1 + np.abs(ts[None]))
    near_edge = (np.abs(ts[None] - tn[:, None]) < margin) | (np.abs(ts[None] - tf[:, None]) < margin)
    assert np.array_equal(inside[~near_edge], in_slab[~near_edge])
    assert not np.isnan(tn).any() and not np.isnan(tf).any()
    # the torch path agrees
    tn_t, tf_t = ray_aabb(*(torch.tensor(v) for v in (o, d, lo, hi)))
    assert np.array_equal(tn_t.numpy(), tn) and np.array_equal(tf_t.numpy(), tf)


def test_ray_aabb_special_cases():
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 1.0])
    # along a face (o on the plane x = 0, d parallel to it): closed box -> hit
    tn, tf = ray_aabb(np.array([0.0, -1.0, 0.5]), np.array([0.0, 1.0, 0.0]), lo, hi)
    assert (tn, tf) == (1.0, 2.0)
    # parallel and outside -> miss
    tn, tf = ray_aabb(np.array([-1e-300, -1.0, 0.5]), np.array([0.0, 1.0, 0.0]), lo, hi)
    assert tn > tf
    # infinite box: whole line
    tn, tf = ray_aabb(np.zeros(3), np.array([1.0, 0.0, -0.0]), np.full(3, -INF), np.full(3, INF))
    assert (tn, tf) == (-INF, INF)
    # half-infinite along the ray
    tn, tf = ray_aabb(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([2.0, -1, -1]), np.array([INF, 1, 1]))
    assert (tn, tf) == (2.0, INF)
    # gradients of the torch path are finite even with d == 0 components
    o = torch.tensor([0.5, 0.5, -1.0], requires_grad=True)
    tn, tf = ray_aabb(o, torch.tensor([0.0, 0.0, 1.0]), torch.tensor(lo), torch.tensor(hi))
    (tn + tf).backward()
    assert torch.isfinite(o.grad).all()


# --------------------------------------------------------------------------- cell_of


GRIDS = [((0.0, 0.0), (1.0, 1.0), 4, 3), ((0.1, -0.7), (0.3, 0.7), 5, 6), ((-1e6 + 0.1, 3e5), (0.1, 1 / 3), 7, 2),
         ((0.0, 0.0), (2.0, 2.0), 1, 1)]


def _owned_boxes(origin, cell, nx, ny):
    """Half-open owned intervals per axis, outer ring unbounded (partition.json 'owned')."""
    def axis(o, s, n):
        lo = [(-INF if i == 0 else o + i * s) for i in range(n)]
        hi = [(INF if i == n - 1 else o + (i + 1) * s) for i in range(n)]
        return np.array(lo), np.array(hi)
    return axis(origin[0], cell[0], nx), axis(origin[1], cell[1], ny)


@pytest.mark.parametrize("origin,cell,nx,ny", GRIDS)
def test_cell_of_boundary_points_owned_exactly_once(origin, cell, nx, ny):
    (xlo, xhi), (ylo, yhi) = _owned_boxes(origin, cell, nx, ny)
    bx = np.array([origin[0] + b * cell[0] for b in range(-2, nx + 3)])
    by = np.array([origin[1] + b * cell[1] for b in range(-2, ny + 3)])
    xs = np.concatenate([bx, np.nextafter(bx, -INF), np.nextafter(bx, INF), [-INF, INF, -1e300, 1e300]])
    ys = np.concatenate([by, np.nextafter(by, -INF), np.nextafter(by, INF), [-INF, INF, -1e300, 1e300]])
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    i, j = cell_of(X.ravel(), Y.ravel(), origin, cell, nx, ny)
    own_x = (X.ravel()[:, None] >= xlo[None]) & (X.ravel()[:, None] < xhi[None])
    own_y = (Y.ravel()[:, None] >= ylo[None]) & (Y.ravel()[:, None] < yhi[None])
    # +inf is owned by the last cell (its owned box is unbounded outward)
    own_x[X.ravel() == INF, -1] = True
    own_y[Y.ravel() == INF, -1] = True
    assert (own_x.sum(1) == 1).all() and (own_y.sum(1) == 1).all()
    assert np.array_equal(own_x.argmax(1), i) and np.array_equal(own_y.argmax(1), j)
    # torch float64 agrees bit for bit; float32 is consistent with float32 boundaries
    it, jt = cell_of(torch.tensor(X.ravel()), torch.tensor(Y.ravel()), origin, cell, nx, ny)
    assert np.array_equal(it.numpy(), i) and np.array_equal(jt.numpy(), j)
    x32 = torch.tensor(bx, dtype=torch.float32)
    b32 = torch.arange(-2, nx + 3, dtype=torch.float32)
    i32, _ = cell_of(x32, x32, origin, cell, nx, nx)
    lo32 = origin[0] + b32 * cell[0]
    exact = x32 == lo32
    assert torch.equal(i32[exact], b32[exact].clamp(0, nx - 1).long())


def test_cell_of_nan_and_dtype():
    i, j = cell_of(np.array([np.nan]), np.array([0.5]), (0, 0), (1, 1), 3, 3)
    assert 0 <= i[0] < 3 and j[0] == 0
    it, _ = cell_of(torch.tensor([0, 1, 2, 5]), torch.tensor([0, 0, 0, 0]), (0, 0), (1, 1), 3, 3)
    assert it.tolist() == [0, 1, 2, 2] and it.dtype == torch.long


# --------------------------------------------------------------------------- ray_cells


def _check_walk(o, d, origin, cell, nx, ny, t_min, t_max, n_samples=3000):
    segs = ray_cells(o, d, origin, cell, nx, ny, t_min, t_max)
    assert segs, "non-empty interval must give at least one segment"
    assert segs[0][2] == t_min and segs[-1][3] == t_max
    for (i0, j0, a0, b0), (i1, j1, a1, b1) in zip(segs, segs[1:]):
        assert b0 == a1 and a1 < b1
        di, dj = i1 - i0, j1 - j0
        assert abs(di) <= 1 and abs(dj) <= 1 and (di, dj) != (0, 0)
        assert di == 0 or np.sign(di) == np.sign(d[0])
        assert dj == 0 or np.sign(dj) == np.sign(d[1])
    for i, j, a, b in segs:
        assert 0 <= i < nx and 0 <= j < ny and a < b
    if d[0] == 0 and d[1] == 0:
        assert len(segs) == 1
    # dense sampling: every sample's owner is the segment containing it (away from crossings)
    ts = np.linspace(t_min, t_max, n_samples)
    p = np.asarray(o, float)[None, :2] + ts[:, None] * np.asarray(d, float)[None, :2]
    ci, cj = cell_of(p[:, 0], p[:, 1], origin, cell, nx, ny)
    starts = np.array([s[2] for s in segs])
    k = np.searchsorted(starts, ts, side="right") - 1
    ends = np.array([s[2] for s in segs] + [segs[-1][3]])
    margin = 1e-9 * (1 + np.abs(ts)) * (1 + np.abs(np.asarray(o[:2], float)).max())
    far = np.min(np.abs(ts[:, None] - ends[None]), axis=1) > margin
    seg_i = np.array([s[0] for s in segs])[k]
    seg_j = np.array([s[1] for s in segs])[k]
    assert np.array_equal(seg_i[far], ci[far]) and np.array_equal(seg_j[far], cj[far])
    return segs


@settings(max_examples=150, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_ray_cells_vs_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    nx, ny = int(rng.integers(1, 7)), int(rng.integers(1, 7))
    origin = tuple(rng.uniform(-5, 5, 2))
    cell = tuple(rng.uniform(0.2, 3, 2))
    ext = np.array(origin) + np.array(cell) * np.array([nx, ny])
    o = np.concatenate([rng.uniform(np.array(origin) - 3, ext + 3), [rng.normal()]])
    kind = rng.integers(0, 5)
    if kind == 1:  # start exactly on a vertical boundary line
        o[0] = origin[0] + int(rng.integers(0, nx + 1)) * cell[0]
    if kind == 2:  # exactly on a grid corner
        o[0] = origin[0] + int(rng.integers(0, nx + 1)) * cell[0]
        o[1] = origin[1] + int(rng.integers(0, ny + 1)) * cell[1]
    d = rng.normal(size=3)
    zero = rng.random(2) < 0.25
    d[:2][zero] = 0.0
    if kind == 3:  # diagonal through grid corners
        o[0], o[1] = origin[0], origin[1]
        d[:2] = np.array(cell) * rng.choice([-1, 1], 2)
    if kind == 4:  # along a face: on a boundary line, parallel to it
        o[0] = origin[0] + int(rng.integers(0, nx + 1)) * cell[0]
        d[0] = 0.0
    t_min = float(rng.uniform(-2, 1))
    t_max = t_min + float(rng.uniform(1e-3, 10))
    segs = _check_walk(o, d, origin, cell, nx, ny, t_min, t_max)
    if kind == 4:
        assert {s[0] for s in segs} == {int(cell_of(np.float64(o[0]), 0.0, origin, cell, nx, ny)[0])}


def test_ray_cells_special():
    origin, cell = (0.0, 0.0), (1.0, 1.0)
    # vertical ray: one cell, the owner of (x, y)
    assert ray_cells([1.0, 2.0, 5.0], [0, 0, -1.0], origin, cell, 3, 3, 0.0, 10.0) == [(1, 2, 0.0, 10.0)]
    # diagonal through corners changes i and j at once
    segs = ray_cells([0.0, 0.0], [1.0, 1.0], origin, cell, 3, 3, 0.0, 5.0)
    assert [(s[0], s[1]) for s in segs] == [(0, 0), (1, 1), (2, 2)]
    # going left from a boundary: starts in the left cell (the walk follows the ray, not the point)
    segs = ray_cells([1.0, 0.5], [-1.0, 0.0], origin, cell, 3, 3, 0.0, 5.0)
    assert [(s[0], s[1]) for s in segs] == [(0, 0)]
    assert [(s[0], s[1]) for s in ray_cells([1.0, 0.5], [1.0, 0.0], origin, cell, 3, 3, 0.0, 5.0)] == [(1, 0), (2, 0)]
    # outer ring is unbounded; infinite interval
    segs = ray_cells([-100.0, 0.5], [1.0, 0.0], origin, cell, 3, 1, 0.0, INF)
    assert [(s[0], s[2], s[3]) for s in segs] == [(0, 0.0, 101.0), (1, 101.0, 102.0), (2, 102.0, INF)]
    assert ray_cells([0, 0], [1, 0], origin, cell, 3, 3, 1.0, 1.0) == []


# --------------------------------------------------------------------------- visibility order


def _uniform_rects(origin, cell, nx, ny, infinite_ring=True):
    rects, ij = [], []
    for i in range(nx):
        for j in range(ny):
            x0, x1 = origin[0] + i * cell[0], origin[0] + (i + 1) * cell[0]
            y0, y1 = origin[1] + j * cell[1], origin[1] + (j + 1) * cell[1]
            if infinite_ring:
                x0 = -INF if i == 0 else x0
                x1 = INF if i == nx - 1 else x1
                y0 = -INF if j == 0 else y0
                y1 = INF if j == ny - 1 else y1
            rects.append((x0, x1, y0, y1))
            ij.append((i, j))
    return np.array(rects), ij


def _quadtree_rects(rng, origin, cell, tx, ty, levels, p_split):
    """Random mixed-LOD cut: top blocks of 2^levels cells, split recursively with prob p_split."""
    n = 2 ** levels
    nx, ny = tx * n, ty * n
    leaves = []

    def rec(i, j, size):
        if size > 1 and rng.random() < p_split:
            h = size // 2
            for a in (0, h):
                for b in (0, h):
                    rec(i + a, j + b, h)
        else:
            leaves.append((i, j, size))

    for a in range(tx):
        for b in range(ty):
            rec(a * n, b * n, n)
    rects = []
    for i, j, s in leaves:
        x0 = -INF if i == 0 else origin[0] + i * cell[0]
        x1 = INF if i + s == nx else origin[0] + (i + s) * cell[0]
        y0 = -INF if j == 0 else origin[1] + j * cell[1]
        y1 = INF if j + s == ny else origin[1] + (j + s) * cell[1]
        rects.append((x0, x1, y0, y1))
    return np.array(rects), nx, ny


def _dense_orders(cam, rects, dirs, ts):
    """Brute force: the rectangles each ray's samples fall into (open interiors), by first hit."""
    p = cam[None, None] + ts[None, :, None] * dirs[:, None, :]  # (R, T, 2)
    x, y = p[..., 0][..., None], p[..., 1][..., None]
    inside = (x > rects[:, 0]) & (x < rects[:, 1]) & (y > rects[:, 2]) & (y < rects[:, 3])  # (R, T, N)
    hit = inside.any(axis=1)
    first = np.where(hit, inside.argmax(axis=1), -1)
    out = []
    for r in range(len(dirs)):
        idx = np.nonzero(hit[r])[0]
        out.append(idx[np.argsort(first[r, idx], kind="stable")].tolist())
    return out


def _corner_dirs(cam, rects, rng):
    pts = []
    for r in rects:
        for x in r[:2]:
            for y in r[2:]:
                if np.isfinite(x) and np.isfinite(y):
                    pts.append((x, y))
    if not pts:
        return np.empty((0, 2))
    v = np.array(pts) - cam[None]
    v = v[np.linalg.norm(v, axis=1) > 0]
    jitter = rng.normal(scale=1e-7, size=v.shape) * np.linalg.norm(v, axis=1, keepdims=True)
    return np.concatenate([v, v + jitter])


def _assert_consistent(cam, rects, order, rng, n_rays=120):
    assert sorted(order.tolist()) == list(range(len(rects)))
    pos = np.empty(len(rects), np.int64)
    pos[order] = np.arange(len(rects))
    ang = rng.uniform(0, 2 * np.pi, n_rays)
    axis_dirs = np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [1, 1], [-1, 1], [1, -1], [-1, -1]], float)
    dirs = np.concatenate([np.stack([np.cos(ang), np.sin(ang)], 1), axis_dirs])
    ts = np.concatenate([np.linspace(1e-6, 40, 3000), np.geomspace(40, 1e7, 300)])
    for lst in _dense_orders(cam, rects, dirs, ts):
        assert np.all(np.diff(pos[lst]) > 0), (cam, lst, pos[lst])
    # exact slab crossings along rays through (and next to) every finite corner
    for dv in _corner_dirs(cam, rects, rng):
        lst = crossing_order(cam, dv, rects)
        assert np.all(np.diff(pos[lst]) > 0), (cam, dv, lst)


def _cameras(rng, lo, hi, origin, cell, n):
    cams = [rng.uniform(lo - 2, hi + 2) for _ in range(n)]
    # on a boundary line and on a grid corner
    cams.append(np.array([origin[0] + cell[0] * int(rng.integers(0, 4)), rng.uniform(lo[1], hi[1])]))
    corner = [origin[a] + cell[a] * int(rng.integers(0, 4)) for a in (0, 1)]
    cams.append(np.array(corner))
    cams.append(np.array([1e5, -3e4]))  # far outside (inside an outer-ring cell)
    return cams


def test_manhattan_order_is_exact_on_uniform_grids():
    """The grid order of docs/design.md §5.3, checked by brute force (it holds)."""
    rng = np.random.default_rng(1)
    for nx, ny, cell in [(4, 4, (1.0, 1.0)), (5, 3, (2.0, 0.5)), (1, 6, (1.0, 1.0)), (6, 6, (0.7, 1.3))]:
        origin = (-1.0, 0.5)
        rects, ij = _uniform_rects(origin, cell, nx, ny)
        lo = np.array(origin)
        hi = lo + np.array(cell) * [nx, ny]
        index = {c: k for k, c in enumerate(ij)}
        for cam in _cameras(rng, lo, hi, origin, cell, 4):
            man = np.array([index[tuple(c)] for c in grid_order(cam, origin, cell, nx, ny).tolist()])
            _assert_consistent(cam, rects, man, rng, n_rays=60)
            _assert_consistent(cam, rects, visibility_order(cam, rects), rng, n_rays=30)


def test_centre_distance_exact_on_finite_uniform_grid_but_not_mixed():
    rng = np.random.default_rng(2)
    origin, cell, nx, ny = (0.0, 0.0), (1.0, 1.5), 4, 3
    rects, _ = _uniform_rects(origin, cell, nx, ny, infinite_ring=False)
    centres = np.stack([(rects[:, 0] + rects[:, 1]) / 2, (rects[:, 2] + rects[:, 3]) / 2], 1)
    for cam in [rng.uniform([-1, -1], [5, 5]) for _ in range(4)]:
        order = np.argsort(np.linalg.norm(centres - cam, axis=1), kind="stable")
        _assert_consistent(cam, rects, order, rng, n_rays=60)
    # mixed sizes: camera in a big cell near its corner; the small neighbour's centre is closer
    rects = np.array([(0.0, 2.0, 0.0, 2.0), (2.0, 3.0, 0.0, 1.0), (2.0, 3.0, 1.0, 2.0)])
    cam = np.array([1.9, 0.1])
    centres = np.stack([(rects[:, 0] + rects[:, 1]) / 2, (rects[:, 2] + rects[:, 3]) / 2], 1)
    by_centre = np.argsort(np.linalg.norm(centres - cam, axis=1)).tolist()
    assert by_centre[0] == 1  # ... but every ray into cell 1 passes through cell 0 first
    assert crossing_order(cam, [1.0, 0.0], rects) == [0, 1]
    order = visibility_order(cam, rects)
    assert order[0] == 0
    _assert_consistent(cam, rects, order, rng)


@pytest.mark.parametrize("seed", range(6))
def test_visibility_order_random_quadtree_cuts(seed):
    rng = np.random.default_rng(100 + seed)
    origin = tuple(rng.uniform(-3, 3, 2))
    cell = tuple(rng.uniform(0.5, 2, 2))
    tx, ty = int(rng.integers(1, 4)), int(rng.integers(1, 4))
    rects, nx, ny = _quadtree_rects(rng, origin, cell, tx, ty, levels=2, p_split=0.6)
    lo = np.array(origin)
    hi = lo + np.array(cell) * [nx, ny]
    for cam in _cameras(rng, lo, hi, origin, cell, 3):
        order = visibility_order(cam, rects)
        _assert_consistent(cam, rects, order, rng, n_rays=40)
        # a random subset (frustum-culled blocks) is ordered consistently too
        sub = np.nonzero(rng.random(len(rects)) < 0.5)[0]
        if len(sub) > 1:
            _assert_consistent(cam, rects[sub], visibility_order(cam, rects[sub]), rng, n_rays=20)


PINWHEEL = np.array([(-1.5, 0.5, 0.5, 1.5), (0.5, 1.5, -0.5, 1.5), (-0.5, 1.5, -1.5, -0.5),
                     (-1.5, -0.5, -1.5, 0.5), (-0.5, 0.5, -0.5, 0.5)])


def test_pinwheel_has_no_order():
    """Counterexample to 'disjoint axis-aligned rectangles are acyclic from a point'."""
    cam = np.array([0.0, 0.0])
    ang = np.deg2rad([60.0, -30.0, 240.0, 150.0])
    seen = [crossing_order(cam, [np.cos(a), np.sin(a)], PINWHEEL) for a in ang]
    assert seen == [[4, 0, 1], [4, 1, 2], [4, 2, 3], [4, 3, 0]]  # 0 < 1 < 2 < 3 < 0: a cycle
    with pytest.raises(ValueError, match="cyclic"):
        visibility_order(cam, PINWHEEL)
    # from outside the pinwheel an order exists (found by the non-guillotine fallback)
    rng = np.random.default_rng(3)
    for cam in [np.array([10.0, 3.0]), np.array([-0.2, 7.0]), np.array([1.0, -1.0])]:
        _assert_consistent(cam, PINWHEEL[:4], visibility_order(cam, PINWHEEL[:4]), rng)


def _observed_edges(cam, rects, rng, n_rays=400):
    ang = rng.uniform(0, 2 * np.pi, n_rays)
    dirs = np.stack([np.cos(ang), np.sin(ang)], 1)
    ts = np.concatenate([np.linspace(1e-6, 40, 2000), np.geomspace(40, 1e6, 100)])
    lists = _dense_orders(cam, rects, dirs, ts)
    lists += [crossing_order(cam, dv, rects) for dv in _corner_dirs(cam, rects, rng)]
    return {(a, b) for lst in lists for a, b in zip(lst, lst[1:])}


def _has_cycle(n, edges):
    succ = {k: [b for a, b in edges if a == k] for k in range(n)}
    state = [0] * n

    def dfs(u):
        state[u] = 1
        for v in succ[u]:
            if state[v] == 1 or (state[v] == 0 and dfs(v)):
                return True
        state[u] = 2
        return False

    return any(state[u] == 0 and dfs(u) for u in range(n))


def test_visibility_order_non_guillotine_layouts():
    """Perturbed pinwheels plus random extra rectangles (the topological-sort fallback).

    When an order is returned it is exact; when ValueError is raised, rays really do show a cycle.
    """
    rng = np.random.default_rng(4)
    returned = raised = 0
    for _ in range(10):
        w = PINWHEEL[:4] * rng.uniform(0.5, 2.0)
        w += np.repeat(rng.uniform(-1, 1, 2), 2)
        rects = list(map(tuple, w))
        while len(rects) < 7:
            x0, y0 = rng.uniform(-6, 6, 2)
            r = (x0, x0 + rng.uniform(0.3, 2), y0, y0 + rng.uniform(0.3, 2))
            if all(r[1] <= q[0] or q[1] <= r[0] or r[3] <= q[2] or q[3] <= r[2] for q in rects):
                rects.append(r)
        rects = np.array(rects)
        centre = w[:, :2].mean(), w[:, 2:].mean()
        for cam in [np.array(centre) + rng.uniform(-0.2, 0.2, 2) * (rng.random() < 0.5), rng.uniform(-7, 7, 2)]:
            try:
                order = visibility_order(cam, rects)
            except ValueError:
                raised += 1
                assert _has_cycle(len(rects), _observed_edges(cam, rects, rng))
                continue
            returned += 1
            _assert_consistent(cam, rects, order, rng, n_rays=40)
    assert returned >= 5 and raised >= 2
