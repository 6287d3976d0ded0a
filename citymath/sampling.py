"""Ray sampling in MERF's contracted space: exact uniform contracted steps and an occupancy grid.

**Uniform steps in contracted space.** The MERF contraction is projective on each of its seven
regions (the unit cube and the six outer pyramids |x_j| = ||x||_inf > 1): there
contract(x) = N(x) / w(x) with N affine and w(x) = max(1, ||x||_inf) linear, so a world ray is a
straight segment in contracted space within a region, and the world parameter t and the contracted
line parameter lambda are related by a Moebius map. Between the region breakpoints of a ray (the
cube faces |x_j| = 1 and the planes x_i = +-x_j: 12 candidates) we therefore know the contracted
polyline exactly (it jumps across the ties |x_i| = |x_j| > 1, where the contraction is
discontinuous; arc length is counted within regions only, and a ray lying in a tie plane keeps
every tied component on the maximal formula, as ``contract`` does); samples are placed at a
constant contracted arc-length step and mapped back to world t in closed form:

    world t = t_a + mu (t_b - t_a),  mu = lambda w_a / (lambda w_a + (1 - lambda) w_b).

No Jacobian approximation, no iterative march; a ray through the far field to t = inf costs at
most ~7 / step candidates ([-2, 2]^3 has diameter 4 sqrt 3).

**Occupancy grid.** R^3 cells over the contracted cube [-2, 2]^3 holding an estimate of the
density (the maximum seen, decaying); a cell is occupied when density * (world length of one
sampling step there) > threshold, i.e. a sample there could be visible. It is seeded from points
(SfM points, dilated), and the outermost shell (the sky, at infinity) can be seeded too; training
updates it from the densities of its own samples and from random probes of the field.

Packed sample layout: flat tensors over all kept samples, ``ray_indices`` sorted ascending and
each ray's samples front to back (nerfacc's layout, as ``citymath.volrend`` expects).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["RaySegments", "ray_segments", "Samples", "sample_rays", "OccupancyGrid", "contracted_distance"]


@dataclass
class RaySegments:
    """Per-ray contracted polyline. ``t`` (R, K) sorted breakpoints; segment k = [t_k, t_{k+1}] lies in
    one region, its contracted end points ``ca``/``cb`` (R, K-1, 3) and homogeneous weights ``wa``/``wb``
    (R, K-1) are evaluated with that region's projective formula (the contraction jumps across the
    ties |x_i| = |x_j| > 1, so neighbouring segments need not meet); ``cum`` (R, K) is the cumulative
    contracted arc length within segments (cum[:, 0] = 0). All float64."""

    t: torch.Tensor
    ca: torch.Tensor
    cb: torch.Tensor
    wa: torch.Tensor
    wb: torch.Tensor
    cum: torch.Tensor

    @property
    def length(self) -> torch.Tensor:
        return self.cum[:, -1]

    def rows(self, idx: torch.Tensor) -> "RaySegments":
        return RaySegments(self.t[idx], self.ca[idx], self.cb[idx], self.wa[idx], self.wb[idx], self.cum[idx])


def _region_contract(x: torch.Tensor, j: torch.Tensor, sgn: torch.Tensor, outside: torch.Tensor,
                     tied: torch.Tensor):
    """Contraction of points x (..., 3) with the formula of a given region: dominant axis j (...,) and
    its sign, or the identity where not ``outside``. ``tied`` (..., 3) holds the sign of every other
    component that equals the maximum on the whole segment (a ray lying in a tie plane
    |x_i| = |x_j| > 1) and 0 elsewhere: those take the maximal formula too, as in ``contract``.
    Returns (c, w)."""
    xj = torch.gather(x, -1, j[..., None])[..., 0]
    w = (xj * sgn).clamp(min=1e-300)
    c = x / w[..., None]
    c = torch.where(tied != 0, tied * (2.0 - 1.0 / w)[..., None], c)
    cj = sgn * (2.0 - 1.0 / w)
    c = c.scatter(-1, j[..., None], cj[..., None])
    c = torch.where(outside[..., None], c, x)
    w = torch.where(outside, w, torch.ones_like(w))
    return c, w


def ray_segments(origins: torch.Tensor, dirs: torch.Tensor, t_min: float | torch.Tensor = 0.0,
                 t_max: float = 1e7) -> RaySegments:
    """Region breakpoints of rays ``o + t d`` (R, 3) in the block-local frame, t in [t_min, t_max]."""
    o = origins.double()
    d = dirs.double()
    r = o.shape[0]
    tmin = torch.as_tensor(t_min, dtype=torch.float64, device=o.device).expand(r)
    cands = []
    with torch.no_grad():
        for j in range(3):
            for s in (-1.0, 1.0):
                cands.append((s - o[:, j]) / d[:, j])
        for i, j in ((0, 1), (0, 2), (1, 2)):
            cands.append((o[:, j] - o[:, i]) / (d[:, i] - d[:, j]))
            cands.append(-(o[:, i] + o[:, j]) / (d[:, i] + d[:, j]))
        tc = torch.stack(cands, dim=1)  # (R, 12)
        tc = torch.where(torch.isfinite(tc), tc, torch.full_like(tc, t_max))
        tc = torch.minimum(torch.maximum(tc, tmin[:, None]), torch.full_like(tc, t_max))
        tb = torch.cat([tmin[:, None], tc, torch.full_like(tmin[:, None], t_max)], dim=1)
        tb, _ = torch.sort(tb, dim=1)
        # the region of each segment, from its midpoint
        tm = 0.5 * (tb[:, 1:] + tb[:, :-1])
        xm = o[:, None, :] + tm[..., None] * d[:, None, :]
        am = xm.abs()
        mval, j = am.max(-1)
        outside = mval > 1.0
        sgn = torch.sign(torch.gather(xm, -1, j[..., None])[..., 0])
        sgn = torch.where(sgn == 0, torch.ones_like(sgn), sgn)
        # a segment whose midpoint ties lies in the tie plane throughout (crossings are breakpoints)
        tied = torch.where((am == mval[..., None]) & outside[..., None], torch.sign(xm), torch.zeros_like(xm))
        xa = o[:, None, :] + tb[:, :-1, None] * d[:, None, :]
        xb = o[:, None, :] + tb[:, 1:, None] * d[:, None, :]
        ca, wa = _region_contract(xa, j, sgn, outside, tied)
        cb, wb = _region_contract(xb, j, sgn, outside, tied)
        seg = (cb - ca).norm(dim=-1)
        cum = torch.cat([torch.zeros_like(tb[:, :1]), torch.cumsum(seg, dim=1)], dim=1)
    return RaySegments(tb, ca, cb, wa, wb, cum)


def _locate(segs: RaySegments, s: torch.Tensor):
    """For arc lengths s (R, n): segment index (R, n) and the line parameter lambda in it."""
    k = segs.t.shape[1]
    idx = torch.searchsorted(segs.cum, s.contiguous(), right=True) - 1
    idx = idx.clamp_(0, k - 2)
    c0 = torch.gather(segs.cum, 1, idx)
    c1 = torch.gather(segs.cum, 1, idx + 1)
    ln = c1 - c0
    lam = torch.where(ln > 0, (s - c0) / torch.where(ln > 0, ln, torch.ones_like(ln)), torch.zeros_like(s))
    return idx, lam.clamp_(0.0, 1.0)


def _t_at(segs: RaySegments, idx: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    ta = torch.gather(segs.t, 1, idx)
    tb = torch.gather(segs.t, 1, idx + 1)
    wa = torch.gather(segs.wa, 1, idx)
    wb = torch.gather(segs.wb, 1, idx)
    mu = lam * wa / (lam * wa + (1.0 - lam) * wb)
    return ta + mu * (tb - ta)


def contracted_distance(segs: RaySegments, t: torch.Tensor) -> torch.Tensor:
    """Contracted arc length along each ray at world distance t (R,) (inverse of the sample map)."""
    t = t.double()[:, None]
    k = segs.t.shape[1]
    idx = (torch.searchsorted(segs.t, t.contiguous(), right=True) - 1).clamp_(0, k - 2)
    ta, tb = torch.gather(segs.t, 1, idx), torch.gather(segs.t, 1, idx + 1)
    wa, wb = torch.gather(segs.wa, 1, idx), torch.gather(segs.wb, 1, idx)
    dt = tb - ta
    mu = torch.where(dt > 0, (t - ta) / torch.where(dt > 0, dt, torch.ones_like(dt)), torch.zeros_like(t))
    mu = mu.clamp(0.0, 1.0)
    lam = mu * wb / ((1.0 - mu) * wa + mu * wb)
    c0, c1 = torch.gather(segs.cum, 1, idx), torch.gather(segs.cum, 1, idx + 1)
    return (c0 + lam * (c1 - c0))[:, 0]


@dataclass
class Samples:
    """Packed samples. ``t0, t1`` world (block-local) distances of each sample's interval, ``s0, s1``
    its contracted arc lengths, ``positions`` the contracted point at its arc-length midpoint."""

    ray_indices: torch.Tensor
    t0: torch.Tensor
    t1: torch.Tensor
    s0: torch.Tensor
    s1: torch.Tensor
    positions: torch.Tensor
    n_rays: int
    n_candidates: int = 0

    @property
    def delta(self) -> torch.Tensor:
        return self.t1 - self.t0

    def __len__(self) -> int:
        return int(self.ray_indices.numel())

    def select(self, keep: torch.Tensor) -> "Samples":
        return Samples(self.ray_indices[keep], self.t0[keep], self.t1[keep], self.s0[keep], self.s1[keep],
                       self.positions[keep], self.n_rays, self.n_candidates)


def _lookup(segs: RaySegments, rows: torch.Tensor, s: torch.Tensor):
    """Arc lengths s (M, n) on rays ``rows`` (M,): flat segment index into the (R, K-1) segment arrays,
    the segment index and the line parameter lambda within it."""
    k = segs.t.shape[1]
    cum = segs.cum.index_select(0, rows)
    idx = (torch.searchsorted(cum, s.contiguous(), right=True) - 1).clamp_(0, k - 2)
    c0 = torch.gather(cum, 1, idx)
    ln = torch.gather(cum, 1, idx + 1) - c0
    pos = ln > 0
    lam = torch.where(pos, (s - c0) / torch.where(pos, ln, torch.ones_like(ln)), torch.zeros_like(s)).clamp_(0.0, 1.0)
    flat = idx + rows[:, None] * (k - 1)
    return flat, idx, lam


def _positions_at(segs: RaySegments, flat: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
    f = flat.reshape(-1)
    ca = segs.ca.reshape(-1, 3).index_select(0, f)
    cb = segs.cb.reshape(-1, 3).index_select(0, f)
    return (ca + lam.reshape(-1, 1) * (cb - ca)).float().view(*flat.shape, 3)


def _t_from(segs: RaySegments, rows: torch.Tensor, flat: torch.Tensor, idx: torch.Tensor,
            lam: torch.Tensor) -> torch.Tensor:
    k = segs.t.shape[1]
    tf = segs.t.reshape(-1)
    ti = idx + rows.view(-1, *([1] * (idx.dim() - 1))) * k
    ta, tb = tf[ti], tf[ti + 1]
    wa, wb = segs.wa.reshape(-1)[flat], segs.wb.reshape(-1)[flat]
    mu = lam * wa / (lam * wa + (1.0 - lam) * wb)
    return ta + mu * (tb - ta)


def sample_rays(origins: torch.Tensor, dirs: torch.Tensor, step: float, occupancy: "OccupancyGrid | None" = None,
                jitter: torch.Tensor | None = None, t_min: float | torch.Tensor = 0.0, t_max: float = 1e7,
                segs: RaySegments | None = None, coarse: int = 4) -> Samples:
    """Samples at a constant contracted arc-length ``step`` (jitter (R,) in [0, 1) shifts each ray's
    lattice; None: 0.5), kept where ``occupancy`` says so (None: all). Returns float32 packed samples.

    With an occupancy grid the lattice is visited coarse to fine: intervals of ``coarse`` steps are
    tested at their midpoint against the grid max-pooled to cells of at least that length and dilated
    by one cell (conservative: every point of a straight interval lies in that dilated cell; intervals
    holding a region breakpoint are always refined), and only surviving intervals are split into steps
    and tested cell by cell."""
    if segs is None:
        segs = ray_segments(origins, dirs, t_min, t_max)
    r = origins.shape[0]
    dev = origins.device
    if jitter is None:
        jitter = torch.full((r,), 0.5, dtype=torch.float64, device=dev)
    jitter = jitter.double()
    total = segs.length
    with torch.no_grad():
        n = int(torch.ceil(total.max() / step).item()) if r else 0
        if occupancy is None:
            coarse = 1
        nc = -(-n // coarse)
        big = step * coarse
        cedges = (torch.arange(nc, dtype=torch.float64, device=dev)[None, :] * big + jitter[:, None] * step)
        cvalid = cedges + step <= total[:, None]  # the interval holds at least one whole step
        n_cand = int(((total - jitter * step) / step).floor().clamp(min=0).sum()) if r else 0
        if occupancy is not None and coarse > 1:
            # the midpoint test is conservative where an interval is straight (all its points lie
            # within big / 2 of the midpoint, inside the dilated cell); intervals holding a region
            # breakpoint (a kink, or a jump of the contraction at a tie |x_i| = |x_j| > 1) are kept
            allr = torch.arange(r, device=dev)
            flat, _, lam = _lookup(segs, allr, cedges + 0.5 * big)
            hit = occupancy.lookup_coarse(_positions_at(segs, flat, lam), big)
            bidx = ((segs.cum - jitter[:, None] * step) / big).floor().long().clamp_(0, nc)
            kink = torch.zeros(r, nc + 1, dtype=torch.bool, device=dev).scatter_(1, bidx, True)[:, :nc]
            cvalid &= hit | kink
        rows, cols = torch.nonzero(cvalid, as_tuple=True)
        empty = torch.zeros(0, dtype=torch.float32, device=dev)
        if rows.numel() == 0:
            return Samples(torch.zeros(0, dtype=torch.long, device=dev), empty, empty, empty, empty,
                           empty.view(0, 3), r, n_cand)
        ar = torch.arange(coarse, dtype=torch.float64, device=dev)[None, :] * step
        s0 = cedges[rows, cols][:, None] + ar  # (M, coarse) sample starts
        flat, _, lam = _lookup(segs, rows, s0 + 0.5 * step)
        pos = _positions_at(segs, flat, lam)  # (M, coarse, 3)
        keep = s0 + step <= total[rows, None]
        if occupancy is not None:
            keep &= occupancy.lookup(pos)
        m_i, j_i = torch.nonzero(keep, as_tuple=True)
        if m_i.numel() == 0:
            return Samples(torch.zeros(0, dtype=torch.long, device=dev), empty, empty, empty, empty,
                           empty.view(0, 3), r, n_cand)
        ray = rows[m_i]
        a = s0[m_i, j_i]
        edges = torch.stack([a, a + step], dim=1)  # (S, 2)
        fl, idx, lm = _lookup(segs, ray, edges)
        t = _t_from(segs, ray, fl, idx, lm)
        return Samples(ray, t[:, 0].float(), t[:, 1].float(), edges[:, 0].float(), edges[:, 1].float(),
                       pos[m_i, j_i], r, n_cand)


class OccupancyGrid:
    """Occupancy of R^3 cells over contracted [-2, 2]^3 (see the module doc).

    State (all tensors; ``state_dict``/``load_state_dict`` for checkpoints): ``density`` (R^3, the
    decaying maximum of densities seen), ``seed`` (R^3 bool, cells seeded from points or the shell),
    ``occupied`` (R^3 bool, derived: (density test | seed while ``use_seed``) & ``limit``). ``step_world`` (R^3) is the world length of one contracted
    sampling ``step`` at each cell centre along the worst direction (the radial one: r^2 step).
    """

    def __init__(self, resolution: int, step: float, threshold: float = 0.01, device="cpu"):
        self.resolution = int(resolution)
        self.step = float(step)
        self.threshold = float(threshold)
        r = self.resolution
        self.device = torch.device(device)
        self.density = torch.zeros(r, r, r, device=self.device)
        self.seed = torch.zeros(r, r, r, dtype=torch.bool, device=self.device)
        self.use_seed = True
        self.limit: torch.Tensor | None = None  # optional upper bound (R^3 bool), not part of the state
        c = self.cell_centers()
        n = c.abs().amax(-1)
        rad = torch.where(n > 1, 1.0 / (2.0 - n).clamp(min=1e-6), torch.ones_like(n))
        self.step_world = (rad * rad * self.step).view(r, r, r)
        self.occupied = torch.zeros(r, r, r, dtype=torch.bool, device=self.device)
        self._version = 0
        self._coarse: dict = {}

    # -- geometry
    def cell_centers(self) -> torch.Tensor:
        r = self.resolution
        ax = (torch.arange(r, dtype=torch.float32, device=self.device) + 0.5) * (4.0 / r) - 2.0
        g = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), dim=-1)
        return g.view(-1, 3)

    def cell_index(self, p: torch.Tensor) -> torch.Tensor:
        r = self.resolution
        ijk = ((p + 2.0) * (r / 4.0)).floor().long().clamp_(0, r - 1)
        return (ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2]

    def lookup(self, p: torch.Tensor) -> torch.Tensor:
        return self.occupied.view(-1)[self.cell_index(p)]

    def lookup_coarse(self, p: torch.Tensor, length: float) -> torch.Tensor:
        """Conservative test for intervals of contracted ``length`` centred at ``p``: the grid
        max-pooled to cells of at least ``length`` and dilated by one cell."""
        r = self.resolution
        f = 1
        while f < r and 4.0 * f / r < length:
            f *= 2
        key = f
        if self._coarse.get("key") != key or self._coarse.get("version") != self._version:
            g = self.occupied.float().view(1, 1, r, r, r)
            if f > 1:
                g = torch.nn.functional.max_pool3d(g, f, stride=f)
            g = torch.nn.functional.max_pool3d(g, 3, stride=1, padding=1)
            self._coarse = {"key": key, "version": self._version, "grid": g.view(-1) > 0, "res": r // f}
        rc = self._coarse["res"]
        ijk = ((p + 2.0) * (rc / 4.0)).floor().long().clamp_(0, rc - 1)
        return self._coarse["grid"][(ijk[..., 0] * rc + ijk[..., 1]) * rc + ijk[..., 2]]

    # -- seeding and updates
    def seed_points(self, p_contracted: torch.Tensor, dilate: int = 1) -> None:
        r = self.resolution
        m = torch.zeros(r ** 3, dtype=torch.float32, device=self.device)
        if p_contracted.numel():
            m[self.cell_index(p_contracted.to(self.device))] = 1.0
        m = m.view(1, 1, r, r, r)
        if dilate > 0:
            m = torch.nn.functional.max_pool3d(m, 2 * dilate + 1, stride=1, padding=dilate)
        self.seed |= m.view(r, r, r) > 0
        self.refresh()

    def seed_shell(self, thickness: int = 1) -> None:
        r = self.resolution
        ax = torch.arange(r, device=self.device)
        edge = (ax < thickness) | (ax >= r - thickness)
        shell = edge[:, None, None] | edge[None, :, None] | edge[None, None, :]
        self.seed |= shell
        self.refresh()

    def refresh(self) -> None:
        """Recompute ``occupied`` from the state: (density test | seed while ``use_seed``) & ``limit``.
        Call it after writing ``density`` directly (``update(..., refresh=False)``, a probe)."""
        occ = self.density * self.step_world > self.threshold
        if self.use_seed:
            occ = occ | self.seed
        if self.limit is not None:
            occ = occ & self.limit
        self.occupied = occ
        self._version += 1

    def set_prior(self, seed: torch.Tensor, limit: torch.Tensor | None = None) -> None:
        """Start from a prior: ``seed`` (R^3 bool, kept as given, not copied) is occupied while the
        seed is used (from now on), ``limit`` (R^3 bool or None) bounds the occupancy; refreshes."""
        self.seed = seed
        self.limit = limit
        self.use_seed = True
        self.refresh()

    def stop_seed(self) -> None:
        """From now on only the density test (within ``limit``) decides; refreshes."""
        self.use_seed = False
        self.refresh()

    def set_limit(self, limit: torch.Tensor | None) -> None:
        """Bound the occupancy by ``limit`` (R^3 bool, or None for no bound; not part of the state);
        refreshes."""
        self.limit = limit
        self.refresh()

    def set_occupied(self, occupied: torch.Tensor) -> None:
        """Exactly the cells of ``occupied`` (R^3 bool, within ``limit``) from now on, whatever the
        density (a stored occupancy: the density test is switched off); refreshes."""
        self.seed = occupied
        self.use_seed = True
        self.threshold = float("inf")
        self.refresh()

    def update(self, p_contracted: torch.Tensor, sigma: torch.Tensor, decay: float = 1.0,
               refresh: bool = True) -> None:
        """density = max(decay * density, sigma at the given points); ``occupied`` is recomputed only
        with ``refresh`` (cheap updates every step, the occupancy itself every few steps)."""
        with torch.no_grad():
            if decay != 1.0:
                self.density.mul_(decay)
            if p_contracted.numel():
                flat = self.density.view(-1)
                flat.scatter_reduce_(0, self.cell_index(p_contracted), sigma.detach().float().view(-1),
                                     reduce="amax", include_self=True)
            if refresh:
                self.refresh()

    def random_points(self, n: int, generator: torch.Generator, occupied_only: bool = True) -> torch.Tensor:
        """n points uniformly in random (occupied) cells, jittered within each cell."""
        r = self.resolution
        if occupied_only:
            cells = torch.nonzero(self.occupied.view(-1)).view(-1)
            if cells.numel() == 0:
                cells = torch.arange(r ** 3, device=self.device)
            pick = cells[torch.randint(0, cells.numel(), (n,), generator=generator, device="cpu").to(self.device)]
        else:
            pick = torch.randint(0, r ** 3, (n,), generator=generator, device="cpu").to(self.device)
        i = pick // (r * r)
        j = (pick // r) % r
        k = pick % r
        jit = torch.rand(n, 3, generator=generator, device="cpu").to(self.device)
        ijk = torch.stack([i, j, k], dim=-1).float() + jit
        return ijk * (4.0 / r) - 2.0

    def fraction_occupied(self) -> float:
        return float(self.occupied.float().mean())

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"density": self.density.clone(), "seed": self.seed.to(torch.uint8),
                "use_seed": torch.tensor([int(self.use_seed)], dtype=torch.uint8)}

    def load_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        r = self.resolution
        for k in ("density", "seed"):
            if tuple(sd[k].shape) != (r, r, r):
                raise ValueError(f"occupancy {k} has shape {tuple(sd[k].shape)}, expected {(r, r, r)}")
        self.density = sd["density"].to(self.device, torch.float32).clone()
        self.seed = sd["seed"].to(self.device).bool()
        self.use_seed = bool(int(sd["use_seed"].view(-1)[0]))
        self.refresh()
