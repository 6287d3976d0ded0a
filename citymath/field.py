"""The MERF submodel of one block at training time (docs/design.md §6, docs/format.md §2).

Representation: in contracted space [-2, 2]^3 the 8 pre-activation channels (density, diffuse RGB,
4 specular features) at a point p are

    v(p) = G(p) + P_0(p_1, p_2) + P_1(p_0, p_2) + P_2(p_0, p_1)

G is the low-resolution 3D grid (resolution S when baked), P_k the three high-resolution planes
(resolution T; plane k drops axis k: ``PLANE_AXES``). While training, G and each P_k are a
multi-resolution hash encoding (``citymath.hashgrid.HashGrid``) decoded by a small MLP into 8 raw
outputs r, and 8-bit storage is simulated exactly as the baked textures store it (MERF quantize.py):

    q = sigmoid(r)  ->  q_byte = round(255 q) / 255 (straight-through gradient)
        ->  value = vmin + q_byte (vmax - vmin)    (density range [-14, 14], others [-7, 7])

then the four parts are summed and activated: sigma = exp(clamp(v_0, -14, 14) - 1), rgb and
features = sigmoid(v_1..7). With ``simulate_lattice`` the parts are also evaluated only on their
bake lattices (voxel centres -2 + (i + 1/2) 4/S, texel centres -2 + (i + 1/2) 4/T) and interpolated
(trilinear / bilinear), so that what is baked is exactly what was trained (MERF's training; 8x and
4x the encoder cost, so off by default on CPUs).

``SubModel`` bundles the field, the per-block deferred MLP (``citymath.deferred_mlp``) and the
occupancy grid; ``render_rays`` is the one renderer used by training, evaluation and the later
stages (``workers.submodel.load_submodel`` loads a trained one).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from citymath.deferred_mlp import DeferredMLP
from citymath.hashgrid import HashGrid
from citymath.sampling import OccupancyGrid, Samples, sample_rays
from citymath.volrend import accumulate, weights_from_density

__all__ = ["FieldConfig", "MERFField", "SubModel", "quantize", "PLANE_AXES", "RANGE_DENSITY", "RANGE_FEATURES",
           "N_CHANNELS"]

PLANE_AXES = ((1, 2), (0, 2), (0, 1))  # plane k spans contracted axes PLANE_AXES[k]
RANGE_DENSITY = (-14.0, 14.0)
RANGE_FEATURES = (-7.0, 7.0)
N_CHANNELS = 8  # density, rgb (3), features (4)


@dataclass(frozen=True)
class FieldConfig:
    """Architecture of a submodel field (stored in model.json)."""

    grid_resolution: int = 128          # S
    triplane_resolution: int = 512      # T (0: no triplanes)
    grid_levels: int = 8
    grid_log2_hashmap_size: int = 15
    grid_base_resolution: int = 16
    plane_levels: int = 8
    plane_log2_hashmap_size: int = 15
    plane_base_resolution: int = 32
    n_features: int = 2                 # per hash level
    mlp_width: int = 32
    mlp_layers: int = 1                 # hidden layers of each decoder
    deferred_hidden: int = 16
    deferred_layers: int = 2
    lambertian: bool = False
    simulate_lattice: bool = False
    quantize: bool = True
    init_density: float = -4.0          # pre-activation density of the initial field

    def to_json(self) -> dict:
        return asdict(self)


def quantize(raw: torch.Tensor, vmin: torch.Tensor, vmax: torch.Tensor, enabled: bool = True) -> torch.Tensor:
    """sigmoid -> straight-through 8-bit rounding -> linear map to [vmin, vmax] (per channel)."""
    q = torch.sigmoid(raw)
    if enabled:
        q = q + (torch.round(q * 255.0) / 255.0 - q).detach()
    return vmin + q * (vmax - vmin)


def _mlp(n_in: int, width: int, layers: int, n_out: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = n_in
    for _ in range(layers):
        mods += [nn.Linear(d, width), nn.ReLU()]
        d = width
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


class MERFField(nn.Module):
    def __init__(self, cfg: FieldConfig):
        super().__init__()
        self.cfg = cfg
        vmin = torch.tensor([RANGE_DENSITY[0]] + [RANGE_FEATURES[0]] * 7)
        vmax = torch.tensor([RANGE_DENSITY[1]] + [RANGE_FEATURES[1]] * 7)
        self.register_buffer("vmin", vmin, persistent=False)
        self.register_buffer("vmax", vmax, persistent=False)
        self.grid_enc = HashGrid(n_levels=cfg.grid_levels, n_features=cfg.n_features,
                                 log2_hashmap_size=cfg.grid_log2_hashmap_size,
                                 base_resolution=min(cfg.grid_base_resolution, cfg.grid_resolution),
                                 max_resolution=cfg.grid_resolution, dim=3)
        self.grid_mlp = _mlp(self.grid_enc.output_dim, cfg.mlp_width, cfg.mlp_layers, N_CHANNELS)
        self.plane_enc = nn.ModuleList()
        self.plane_mlp = nn.ModuleList()
        if cfg.triplane_resolution > 0:
            for _ in range(3):
                enc = HashGrid(n_levels=cfg.plane_levels, n_features=cfg.n_features,
                               log2_hashmap_size=cfg.plane_log2_hashmap_size,
                               base_resolution=min(cfg.plane_base_resolution, cfg.triplane_resolution),
                               max_resolution=cfg.triplane_resolution, dim=2)
                self.plane_enc.append(enc)
                self.plane_mlp.append(_mlp(enc.output_dim, cfg.mlp_width, cfg.mlp_layers, N_CHANNELS))
        with torch.no_grad():
            # initial pre-activation: density init_density (all in the grid part), the rest 0
            q = (cfg.init_density - RANGE_DENSITY[0]) / (RANGE_DENSITY[1] - RANGE_DENSITY[0])
            for i, mlp in enumerate([self.grid_mlp, *self.plane_mlp]):
                last = mlp[-1]
                last.weight.mul_(0.5)
                last.bias.zero_()
                if i == 0:
                    last.bias[0] = _logit(q)

    @property
    def has_planes(self) -> bool:
        return len(self.plane_enc) > 0

    def set_level_fraction(self, frac: float) -> None:
        """Coarse to fine: use the first ceil(frac * levels) hash levels (at least 1)."""
        for enc in [self.grid_enc, *self.plane_enc]:
            enc.set_active_levels(max(1, min(enc.n_levels, math.ceil(frac * enc.n_levels - 1e-9))))

    # -- the parts, pre-activation, exactly what the bake stores (before quantization to bytes)
    def _grid_raw(self, p: torch.Tensor) -> torch.Tensor:
        x = ((p + 2.0) * 0.25).clamp(0.0, 1.0)
        return quantize(self.grid_mlp(self.grid_enc(x)), self.vmin, self.vmax, self.cfg.quantize)

    def _plane_raw(self, k: int, uv: torch.Tensor) -> torch.Tensor:
        x = ((uv + 2.0) * 0.25).clamp(0.0, 1.0)
        return quantize(self.plane_mlp[k](self.plane_enc[k](x)), self.vmin, self.vmax, self.cfg.quantize)

    def grid_values(self, p_contracted: torch.Tensor) -> torch.Tensor:
        """(N, 3) contracted points -> (N, 8) pre-activation grid part (dequantized values)."""
        return self._grid_raw(p_contracted)

    def plane_values(self, k: int, uv: torch.Tensor) -> torch.Tensor:
        """Plane ``k`` at (N, 2) contracted coordinates of axes ``PLANE_AXES[k]`` -> (N, 8)."""
        if not self.has_planes:
            return uv.new_zeros(uv.shape[0], N_CHANNELS)
        return self._plane_raw(k, uv)

    # -- lattice simulation (the bake's interpolation)
    @staticmethod
    def _lattice(p: torch.Tensor, res: int):
        v = 4.0 / res
        u = (p + 2.0) / v - 0.5
        i0 = torch.floor(u).clamp(0, res - 2)
        f = (u - i0).clamp(0.0, 1.0)
        return i0, f, v

    def _grid_lattice(self, p: torch.Tensor) -> torch.Tensor:
        res = self.cfg.grid_resolution
        i0, f, v = self._lattice(p, res)
        out = 0.0
        corners = []
        weights = []
        for c in range(8):
            b = torch.tensor([(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1], dtype=p.dtype, device=p.device)
            corners.append((i0 + b + 0.5) * v - 2.0)
            weights.append(torch.where(b.bool(), f, 1.0 - f).prod(-1, keepdim=True))
        vals = self._grid_raw(torch.cat(corners)).view(8, p.shape[0], N_CHANNELS)
        for c in range(8):
            out = out + weights[c] * vals[c]
        return out

    def _plane_lattice(self, k: int, uv: torch.Tensor) -> torch.Tensor:
        res = self.cfg.triplane_resolution
        i0, f, v = self._lattice(uv, res)
        corners, weights = [], []
        for c in range(4):
            b = torch.tensor([(c >> 0) & 1, (c >> 1) & 1], dtype=uv.dtype, device=uv.device)
            corners.append((i0 + b + 0.5) * v - 2.0)
            weights.append(torch.where(b.bool(), f, 1.0 - f).prod(-1, keepdim=True))
        vals = self._plane_raw(k, torch.cat(corners)).view(4, uv.shape[0], N_CHANNELS)
        return sum(weights[c] * vals[c] for c in range(4))

    # -- the lattice tables: the fast path of the lattice field while it is frozen
    def _version(self) -> tuple:
        return tuple(p._version for p in self.parameters())

    def lattice_tables(self):
        """(grid (S, S, S, 8), [plane (T, T, 8)] * 3): the dequantized parts at every voxel and
        texel centre, what the bake stores. Computed once per parameter state (about 3M field
        evaluations at S = 128, T = 512: seconds, 90 MB) and kept while the parameters stay as they
        are: in-place updates (an optimizer step, ``load_state_dict``) bump their versions and drop
        the tables."""
        key = self._version()
        cached = getattr(self, "_tables", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        self._tables = None
        dev = self.vmin.device
        with torch.no_grad():
            S = self.cfg.grid_resolution
            c = (torch.arange(S, device=dev, dtype=torch.float32) + 0.5) * (4.0 / S) - 2.0
            grid = torch.cat([self._grid_raw(torch.stack(torch.meshgrid(c[i:i + 1], c, c, indexing="ij"), -1).view(-1, 3))
                              for i in range(S)]).view(S, S, S, N_CHANNELS)
            planes = []
            if self.has_planes:
                T = self.cfg.triplane_resolution
                u = (torch.arange(T, device=dev, dtype=torch.float32) + 0.5) * (4.0 / T) - 2.0
                uv = torch.stack(torch.meshgrid(u, u, indexing="ij"), -1).view(-1, 2)
                planes = [torch.cat([self._plane_raw(k, uv[a:a + 65536]) for a in range(0, len(uv), 65536)])
                          .view(T, T, N_CHANNELS) for k in range(len(self.plane_enc))]
        self._tables = (key, (grid, planes))
        return grid, planes

    def _density_tables(self):
        """The density channel of :meth:`lattice_tables`, contiguous (kept with them): a density-only
        lookup gathers one value per corner instead of eight."""
        grid, planes = self.lattice_tables()
        cached = getattr(self, "_dtables", None)
        if cached is None or cached[0] is not grid:
            self._dtables = (grid, (grid[..., :1].contiguous(), [t[..., :1].contiguous() for t in planes]))
        return self._dtables[1]

    def _tables_usable(self) -> bool:
        """The fast path serves evaluation of a frozen field: no autograd, no trainable parameter."""
        return not torch.is_grad_enabled() and not any(p.requires_grad for p in self.parameters())

    @classmethod
    def _interpolate(cls, table: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
        """Multilinear interpolation of a (res,)*D + (8,) table of centre values at (N, D) contracted
        points, with :meth:`_lattice`'s clamping (what ``_grid_lattice``/``_plane_lattice`` compute)."""
        dim = p.shape[1]
        res = table.shape[0]
        i0, f, _ = cls._lattice(p, res)
        i0 = i0.long()
        flat = table.view(-1, table.shape[-1])
        strides = [res ** (dim - 1 - a) for a in range(dim)]
        out = 0.0
        for c in range(2 ** dim):
            b = [(c >> a) & 1 for a in range(dim)]
            idx = sum((i0[:, a] + b[a]) * strides[a] for a in range(dim))
            w = torch.ones_like(f[:, 0])
            for a in range(dim):
                w = w * (f[:, a] if b[a] else 1.0 - f[:, a])
            out = out + w[:, None] * flat[idx]
        return out

    @classmethod
    def _from_tables(cls, grid: torch.Tensor, planes: list, p: torch.Tensor) -> torch.Tensor:
        """Grid plus the three planes, each interpolated from its table (any number of channels)."""
        v = cls._interpolate(grid, p)
        for k, table in enumerate(planes):
            v = v + cls._interpolate(table, p[:, list(PLANE_AXES[k])])
        return v

    def values(self, p_contracted: torch.Tensor) -> torch.Tensor:
        """(N, 3) -> (N, 8) summed pre-activation values (grid + three planes)."""
        if self.cfg.simulate_lattice and self._tables_usable():
            return self._from_tables(*self.lattice_tables(), p_contracted)
        if self.cfg.simulate_lattice:
            v = self._grid_lattice(p_contracted)
            for k in range(len(self.plane_enc)):
                v = v + self._plane_lattice(k, p_contracted[:, list(PLANE_AXES[k])])
            return v
        v = self._grid_raw(p_contracted)
        for k in range(len(self.plane_enc)):
            v = v + self._plane_raw(k, p_contracted[:, list(PLANE_AXES[k])])
        return v

    @staticmethod
    def activate(v: torch.Tensor):
        """(N, 8) pre-activation -> (sigma (N,), rgb (N, 3), features (N, 4))."""
        sigma = torch.exp(v[:, 0].clamp(RANGE_DENSITY[0], RANGE_DENSITY[1]) - 1.0)
        return sigma, torch.sigmoid(v[:, 1:4]), torch.sigmoid(v[:, 4:8])

    def density(self, p_contracted: torch.Tensor) -> torch.Tensor:
        """(N, 3) -> sigma (N,), as ``activate(values(p))[0]``; a frozen lattice field reads only the
        density channel of its tables (the same arithmetic per channel: the same numbers)."""
        if self.cfg.simulate_lattice and self._tables_usable():
            v = self._from_tables(*self._density_tables(), p_contracted)
            return torch.exp(v[:, 0].clamp(RANGE_DENSITY[0], RANGE_DENSITY[1]) - 1.0)
        return self.activate(self.values(p_contracted))[0]


class SubModel(nn.Module):
    """Field + deferred MLP + occupancy grid of one block, in the block's local frame.

    ``meta`` carries the block id, local frame (``center`` float64 list, ``scale``) and the sampling
    step; ``render_rays`` takes block-local origins and unit directions.
    """

    def __init__(self, cfg: FieldConfig, occupancy_resolution: int = 128, step: float = 4.0 / 512,
                 occupancy_threshold: float = 0.01, meta: dict | None = None):
        super().__init__()
        self.cfg = cfg
        self.field = MERFField(cfg)
        self.deferred = None if cfg.lambertian else DeferredMLP(cfg.deferred_hidden, cfg.deferred_layers)
        self.step = float(step)
        self.occupancy = OccupancyGrid(occupancy_resolution, step, occupancy_threshold)
        self.meta = dict(meta or {})

    # the bake's entry points
    def grid_values(self, p_contracted: torch.Tensor) -> torch.Tensor:
        return self.field.grid_values(p_contracted)

    def plane_values(self, k: int, uv: torch.Tensor) -> torch.Tensor:
        return self.field.plane_values(k, uv)

    def values(self, p_contracted: torch.Tensor) -> torch.Tensor:
        return self.field.values(p_contracted)

    def to(self, *args, **kwargs):  # keep the occupancy grid with the parameters
        out = super().to(*args, **kwargs)
        dev = next(self.parameters()).device
        occ = self.occupancy
        if occ.device != dev:
            sd = occ.state_dict()
            self.occupancy = OccupancyGrid(occ.resolution, occ.step, occ.threshold, dev)
            self.occupancy.load_state_dict(sd)
        return out

    def density_weights(self, origins: torch.Tensor, dirs: torch.Tensor, t_min: torch.Tensor | float = 0.0):
        """(samples, sigma, weights) of :meth:`render_rays` without autograd, and nothing else (no
        colour, no deferred MLP): what the bake's occupancy needs, the same numbers."""
        samples = sample_rays(origins, dirs, self.step, self.occupancy, None, t_min=t_min)
        sigma = self.field.density(samples.positions)
        weights, _, _ = weights_from_density(sigma, samples.delta, samples.ray_indices, origins.shape[0])
        return samples, sigma, weights

    def render_rays(self, origins: torch.Tensor, dirs: torch.Tensor, background: torch.Tensor | float = 1.0,
                    jitter: torch.Tensor | None = None, early_stop: float = 1e-4, use_occupancy: bool = True,
                    chunk: int | None = None, samples: Samples | None = None,
                    t_min: torch.Tensor | float = 0.0) -> dict:
        """Render rays (block-local origins (R, 3), unit dirs (R, 3)). Returns a dict with
        ``rgb`` (final, diffuse + deferred MLP), ``rgb_diffuse`` (composited with ``background``),
        ``features`` (R, 4), ``opacity`` (R,), ``depth`` (R,, expected local distance), ``s_depth``
        (expected contracted arc length) and, for the losses, ``samples``, ``weights``, ``sigma``.
        ``t_min`` (scalar or (R,)) is the near bound of each ray (block-local distance).
        Early termination (training, with autograd on): samples behind transmittance ``early_stop`` are
        dropped before the differentiable pass, found by a no-grad pass of the field; without autograd
        there is one pass over all samples (the dropped ones would add < early_stop) (an estimate from the occupancy grid's per-cell density maximum instead was
        measured to cost 2-4 dB on toycity: it cuts samples at the surface).
        With ``chunk`` the rays are rendered in chunks without autograd (evaluation)."""
        if chunk is not None:
            with torch.no_grad():
                parts = [self.render_rays(origins[a:a + chunk], dirs[a:a + chunk],
                                          background if not torch.is_tensor(background) or background.dim() < 2
                                          else background[a:a + chunk], None if jitter is None else jitter[a:a + chunk],
                                          early_stop, use_occupancy,
                                          t_min=t_min[a:a + chunk] if torch.is_tensor(t_min) and t_min.dim() else t_min)
                         for a in range(0, origins.shape[0], chunk)]
            keys = ("rgb", "rgb_diffuse", "features", "opacity", "depth", "s_depth")
            out = {k: torch.cat([p[k] for p in parts]) for k in keys}
            out["n_samples"] = sum(p["n_samples"] for p in parts)
            return out
        n = origins.shape[0]
        if samples is None:
            samples = sample_rays(origins, dirs, self.step, self.occupancy if use_occupancy else None, jitter,
                                  t_min=t_min)
        if early_stop > 0 and len(samples) and torch.is_grad_enabled():
            with torch.no_grad():
                sig = self.field.density(samples.positions)
                w, t, _ = weights_from_density(sig, samples.delta, samples.ray_indices, n)
                samples = samples.select(t > early_stop)
        ri = samples.ray_indices
        v = self.field.values(samples.positions)
        sigma, rgb, feat = self.field.activate(v)
        weights, _, _ = weights_from_density(sigma, samples.delta, ri, n)
        acc = accumulate(weights, torch.cat([rgb, feat, ((samples.t0 + samples.t1) * 0.5)[:, None],
                                             ((samples.s0 + samples.s1) * 0.5)[:, None]], dim=1), ri, n)
        opacity = accumulate(weights, None, ri, n)[:, 0]
        bg = torch.as_tensor(background, dtype=acc.dtype, device=acc.device)
        if bg.dim() == 0:
            bg = bg.expand(3)
        rgb_d = acc[:, 0:3] + (1.0 - opacity)[:, None] * bg
        features = acc[:, 3:7]
        if self.deferred is not None:
            rgb_out = rgb_d + self.deferred(rgb_d, features, dirs)
        else:
            rgb_out = rgb_d
        return {"rgb": rgb_out, "rgb_diffuse": rgb_d, "features": features, "opacity": opacity,
                "depth": acc[:, 7] / opacity.clamp(min=1e-6), "s_depth": acc[:, 8] / opacity.clamp(min=1e-6), "samples": samples, "weights": weights,
                "sigma": sigma, "n_samples": len(samples)}
