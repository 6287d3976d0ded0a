"""Where an axis-aligned box appears in a pinhole image, row by row (docs/architecture.md, partition).

The partition assigns a pixel to a block when the pixel's ray (t >= 0 from the camera centre)
crosses the block's prism, an axis-aligned box with possibly infinite sides. The rays that cross a
convex set form a convex cone, so the box's pixels in one image row are one interval; this module
finds, per row, a few columns that certainly bracket that interval, so the exact per-ray test runs
on those columns only (a band along the box's outline) instead of on every pixel.

* :func:`box_image_hull`: the convex polygon (pixel coordinates) that the part of the box seen in
  the image (enlarged by a margin) projects to; infinite sides are cut at a distance where the cut
  moves the outline by far less than a pixel.
* :func:`row_bands`: per pixel row, the columns whose centres lie within ``delta`` pixels of that
  polygon (candidates) and those whose whole ``2 delta`` square lies inside it (certain, when the
  polygon is accurate to ``delta``).
* :func:`runs_to_mask`: a pixel set stored as runs ``[row, c0, c1]`` (the partition's format) as an
  HxW mask.

Pixel (i, j) has its centre at (i + 0.5, j + 0.5), as ``workers.ingest.Camera.rays``.
"""

from __future__ import annotations

import numpy as np

def _convex_hull(p: np.ndarray) -> np.ndarray:
    """Convex hull of 2D points, counter-clockwise without repeated points (Andrew's monotone chain).

    >>> _convex_hull(np.array([[0., 0.], [1., 0.], [0.5, 0.2], [1., 1.], [0., 1.]])).tolist()
    [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    """
    pts = sorted(set(map(tuple, p.tolist())))
    if len(pts) <= 2:
        return np.array(pts, dtype=np.float64).reshape(-1, 2)

    def half(seq):
        out: list = []
        for q in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (q[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (q[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(q)
        return out

    lower, upper = half(pts), half(reversed(pts))
    return np.array(lower[:-1] + upper[:-1], dtype=np.float64)


def box_image_hull(box, center, R, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                   margin: float = 4.0) -> np.ndarray:
    """(V, 2) convex polygon, in pixel coordinates, of the part of ``box`` that the camera sees inside
    the image enlarged by ``margin`` pixels on each side. Empty (0, 2) when it sees none of it.

    ``box`` (6,): xmin xmax ymin ymax zmin zmax (world, +-inf allowed); ``center`` the camera centre,
    ``R`` (3, 3) camera-to-world rotation (columns: the camera's x right, y down, z forward axes).
    The seen part is a convex polytope: the box's faces, the four planes through the camera centre
    and the enlarged image's edges, a near plane z_cam = 1e-9 s and a far plane z_cam = 1e7 s
    (s = 1 + the largest finite coordinate: a ray that enters the box only beyond it runs within about
    1e-7 rad of a face). Its vertices are the feasible intersections of three of those planes; they
    all project inside the enlarged image, so the polygon has no far-away vertices to lose precision
    on (clipping at z_cam ~ 0 and projecting would put vertices 1e16 pixels away).

    Example: a unit cube 10 m in front of a camera looking down +z, f = 100, c = (50, 50), 100 x 100
    pixels: ``box_image_hull([-.5, .5, -.5, .5, 9.5, 10.5], 0, I, 100, 100, 50, 50, 100, 100)`` spans
    u, v in [50 - 50/9.5, 50 + 50/9.5] = [44.74, 55.26].
    """
    box = np.asarray(box, dtype=np.float64).reshape(6)
    c = np.asarray(center, dtype=np.float64).reshape(3)
    R = np.asarray(R, dtype=np.float64).reshape(3, 3)
    scale = 1.0 + float(np.max(np.abs(np.concatenate([box[np.isfinite(box)], c]))))
    # half-spaces n . x >= b in camera coordinates x = R^T (X - c)
    n, b = [], []
    for a in range(3):
        if np.isfinite(box[2 * a]):
            n.append(R[a]), b.append(box[2 * a] - c[a])
        if np.isfinite(box[2 * a + 1]):
            n.append(-R[a]), b.append(c[a] - box[2 * a + 1])
    m = margin
    n += [np.array([fx, 0.0, cx + m]), np.array([-fx, 0.0, width + m - cx]),
          np.array([0.0, fy, cy + m]), np.array([0.0, -fy, height + m - cy]),
          np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])]
    b += [0.0, 0.0, 0.0, 0.0, 1e-9 * scale, -1e7 * scale]
    N, B = np.array(n), np.array(b)
    tri = np.array([t for t in _TRIPLES[len(N)]])
    A, rhs = N[tri], B[tri]
    ok = np.abs(np.linalg.det(A)) > 1e-12 * np.prod(np.linalg.norm(A, axis=2), axis=1)
    if not ok.any():
        return np.zeros((0, 2))
    X = np.linalg.solve(A[ok], rhs[ok][..., None])[..., 0]
    tol = 1e-9 * (np.abs(B)[None, :] + np.linalg.norm(N, axis=1)[None, :] * np.linalg.norm(X, axis=1)[:, None])
    X = X[np.all(X @ N.T >= B[None, :] - tol, axis=1)]
    if len(X) == 0:
        return np.zeros((0, 2))
    uv = np.stack([fx * X[:, 0] / X[:, 2] + cx, fy * X[:, 1] / X[:, 2] + cy], axis=1)
    return _convex_hull(uv)


#: every choice of three planes out of n (n <= 12: six box faces, four image edges, near and far)
_TRIPLES = {k: [(p, q, r) for p in range(k) for q in range(p + 1, k) for r in range(q + 1, k)]
            for k in range(3, 13)}


def _row_extent(hull: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leftmost and rightmost x of the polygon on each horizontal line y (+inf, -inf where it misses)."""
    xl = np.full(y.shape, np.inf)
    xr = np.full(y.shape, -np.inf)
    V = len(hull)
    for a in range(V):
        (x1, y1), (x2, y2) = hull[a], hull[(a + 1) % V]
        on = (y >= min(y1, y2)) & (y <= max(y1, y2))
        if y1 == y2:
            xa, xb = np.where(on, min(x1, x2), np.nan), np.where(on, max(x1, x2), np.nan)
            xl, xr = np.fmin(xl, xa), np.fmax(xr, xb)
            continue
        x = np.where(on, x1 + (y - y1) * ((x2 - x1) / (y2 - y1)), np.nan)
        xl, xr = np.fmin(xl, x), np.fmax(xr, x)
    return xl, xr


def row_bands(hull: np.ndarray, height: int, width: int, delta: float = 2.0):
    """Per pixel row j, two column ranges (int64 arrays of length ``height``):

    * candidates ``[c0, c1)``: columns whose centre lies within ``delta`` (Chebyshev) of the polygon;
    * certain ``[s0, s1)``: columns whose centre's square of half-side ``delta`` lies inside it.

    So if the true region is within ``delta`` of the polygon (each way), every pixel of it in row j is
    in ``[c0, c1)`` and every pixel in ``[s0, s1)`` belongs to it; only the columns between are in
    doubt. Ranges are clipped to ``[0, width)`` (empty: ``c1 <= c0``; ``s0 <= s1`` always lies inside
    ``[c0, c1]``).

    Convexity makes both cheap: the polygon's x-extent over the strip |y - y_j| <= delta is reached at
    its vertices inside the strip or on the strip's two lines; the square test needs only the lines
    (left boundary convex, right boundary concave).
    """
    y = np.arange(height, dtype=np.float64) + 0.5
    c0 = np.zeros(height, dtype=np.int64)
    c1 = np.zeros(height, dtype=np.int64)
    s0, s1 = c0.copy(), c0.copy()
    if len(hull) == 0:
        return c0, c1, s0, s1
    l_lo, r_lo = _row_extent(hull, y - delta)
    l_hi, r_hi = _row_extent(hull, y + delta)
    ul, ur = np.fmin(l_lo, l_hi), np.fmax(r_lo, r_hi)
    for vx, vy in hull:
        inside = np.abs(vy - y) <= delta
        ul = np.where(inside, np.fmin(ul, vx), ul)
        ur = np.where(inside, np.fmax(ur, vx), ur)
    hit = ur >= ul
    # columns i with ul - delta <= i + 0.5 <= ur + delta
    lo = np.clip(np.ceil(np.where(hit, ul - delta - 0.5, width)), 0, width)
    hi = np.clip(np.floor(np.where(hit, ur + delta - 0.5, -1.0)) + 1, 0, width)
    c0, c1 = lo.astype(np.int64), np.maximum(hi, lo).astype(np.int64)
    il, ir = np.fmax(l_lo, l_hi) + delta, np.fmin(r_lo, r_hi) - delta
    sure = np.isfinite(il) & np.isfinite(ir) & (ir >= il)
    a = np.clip(np.ceil(np.where(sure, il - 0.5, 0.0)), 0, width)
    b = np.clip(np.floor(np.where(sure, ir - 0.5, -1.0)) + 1, 0, width)
    s0 = np.clip(a, c0, c1).astype(np.int64)
    s1 = np.clip(np.maximum(b, a), c0, c1).astype(np.int64)
    s1 = np.where(sure, np.maximum(s1, s0), s0)
    return c0, c1, s0, s1


def runs_to_mask(runs: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W) bool mask of pixel runs (n, 3) int ``[row, c0, c1]``: columns [c0, c1) of ``row``.

    >>> runs_to_mask(np.array([[0, 1, 3], [1, 0, 1]]), 2, 3).astype(int).tolist()
    [[0, 1, 1], [1, 0, 0]]
    """
    runs = np.asarray(runs)
    if runs.ndim != 2 or runs.shape[1] != 3 or not np.issubdtype(runs.dtype, np.integer):
        raise ValueError(f"pixel runs: expected an (n, 3) integer array, got {runs.dtype} {list(runs.shape)}")
    r, c0, c1 = (runs[:, a].astype(np.int64) for a in range(3))
    if len(r) and (r.min() < 0 or r.max() >= height or c0.min() < 0 or c1.max() > width or (c1 < c0).any()):
        raise ValueError(f"pixel runs outside the {width}x{height} image")
    edges = np.zeros(height * width + 1, dtype=np.int64)
    np.add.at(edges, r * width + c0, 1)
    np.add.at(edges, r * width + c1, -1)
    return (np.cumsum(edges[:-1]) > 0).reshape(height, width)
