"""A small analytic city baked into MERF blocks with two levels of detail, for the viewer's tests,
benchmark and screenshots (until a trained scene is packaged).

World (z up): solid ground below z = 0 (a square island of half side 9) with smooth non-repeating tints and two roads, box
buildings (some across block seams), glossy roofs (features) so that the deferred MLP has work, and a
narrow shaft through the ground (``PIT``) that the blocks' floors close.
The footprint [-4, 4]^2 is cut into a 4 x 4 grid of level-0 blocks (cells 2 x 2, outer ring
unbounded outward) and a 2 x 2 grid of level-1 blocks (cells 4 x 4), the partition's conventions. Each block is
baked by ``workers.bake.bake_block`` from the analytic field in its own local frame, with occupancy
from rays of an aerial ring of cameras. ``build_scene(out)`` writes the block folders and a manifest.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from citymath.contraction import uncontract
from workers import bake
from workers.viewer_check import look_at  # noqa: F401  (the cameras of the tests and benchmarks)

BOXES = [  # x0, x1, y0, y1, height, rgb
    (-0.7, 0.5, -1.3, -0.4, 0.9, (0.85, 0.25, 0.2)),
    (0.6, 1.6, 0.3, 1.2, 1.3, (0.2, 0.35, 0.85)),
    (-0.35, 0.35, -0.25, 0.45, 0.55, (0.95, 0.8, 0.2)),
    (-3.3, -2.3, 0.5, 1.5, 0.7, (0.3, 0.75, 0.35)),
    (2.4, 3.4, -1.5, -0.4, 1.0, (0.75, 0.4, 0.8)),
    (-2.4, -1.5, -1.6, -0.8, 0.4, (0.9, 0.55, 0.25)),
    (-1.2, 0.2, 2.4, 3.3, 1.4, (0.55, 0.6, 0.7)),
    (1.8, 2.6, 2.2, 3.5, 0.8, (0.9, 0.9, 0.85)),
    (-3.5, -2.6, -3.4, -2.5, 1.1, (0.3, 0.5, 0.9)),
    (0.8, 2.0, -3.6, -2.6, 0.6, (0.85, 0.3, 0.5)),
]
PIT = (1.2, -1.0, 0.25)  # x, y, radius: a shaft through the ground (a hole the floor must cover)
SIGMA_WORLD = 40.0   # density inside solids, per world unit
ISLAND = 9.0         # half side of the ground square, world units
EDGE = 0.04          # world width of the density transition


def _sd_box(p: torch.Tensor, box) -> torch.Tensor:
    """Signed distance (world) to an axis-aligned box standing on z = 0."""
    x0, x1, y0, y1, h, _ = box
    c = torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2, h / 2], dtype=p.dtype)
    e = torch.tensor([(x1 - x0) / 2, (y1 - y0) / 2, h / 2], dtype=p.dtype)
    q = (p - c).abs() - e
    out = q.clamp(min=0).norm(dim=-1)
    return out + q.amax(dim=-1).clamp(max=0)


def world_field(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World points (N, 3) -> density per world unit (N,), rgb in (0, 1) (N, 3), features (N, 4)."""
    p = p.double()
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    # the ground is a slab under a finite square island (the far field beyond it is empty sky)
    sd = torch.maximum(z, torch.maximum(x.abs(), y.abs()) - ISLAND)
    sd = torch.maximum(sd, PIT[2] - torch.hypot(x - PIT[0], y - PIT[1]))
    # ground: smooth non-repeating tints, two roads along the block seams, grass far away
    tint = torch.stack([0.50 + 0.10 * torch.sin(0.9 * x + 0.4) * torch.cos(1.1 * y),
                        0.55 + 0.08 * torch.sin(0.7 * y + 0.3 * x),
                        0.42 + 0.08 * torch.cos(0.6 * x - 0.8 * y)], dim=-1)
    road = torch.exp(-((y / 0.22) ** 2)) * (x.abs() < 4.2) + torch.exp(-((x / 0.22) ** 2)) * (y.abs() < 4.2)
    road = road.clamp(max=1.0)[:, None]
    asphalt = torch.tensor([0.33, 0.33, 0.36], dtype=p.dtype)
    ground = tint * (1 - road) + asphalt * road
    far = torch.sigmoid((torch.maximum(x.abs(), y.abs()) - 4.6) / 0.4)[:, None]
    grass = torch.tensor([0.40, 0.55, 0.30], dtype=p.dtype)
    rgb = ground * (1 - far) + grass * far
    roof = torch.zeros_like(z)
    for box in BOXES:
        d = _sd_box(p, box)
        inside = d < sd
        col = torch.tensor(box[5], dtype=p.dtype)
        shade = (0.75 + 0.25 * (z / box[4]).clamp(0, 1))[:, None]
        rgb = torch.where(inside[:, None], col * shade, rgb)
        roof = torch.where(inside, (z > box[4] - 0.08).double(), roof)
        sd = torch.minimum(sd, d)
    # empty space carries the sky's colour: MERF's density floor (exp(-15) per local unit after
    # the clamp) times the far field's huge sample lengths makes the contracted boundary an
    # opaque "sky dome", whose colour is whatever the field holds there
    elev = torch.atan2(z, torch.hypot(x, y).clamp(min=1e-6)).clamp(min=0.0)[:, None] / (0.5 * math.pi)
    sky = torch.tensor([0.86, 0.9, 0.95], dtype=p.dtype) * (1 - elev) + torch.tensor([0.45, 0.62, 0.9], dtype=p.dtype) * elev
    far_air = torch.sigmoid(torch.maximum(torch.hypot(x, y) - 1.5 * ISLAND, z - 4.0))
    w_sky = torch.where(sd > 4 * EDGE, far_air, torch.zeros_like(far_air))[:, None]
    rgb = rgb * (1 - w_sky) + sky * w_sky
    sigma = SIGMA_WORLD * torch.sigmoid(-sd / EDGE)
    gloss = (0.15 + 0.7 * roof) * torch.sigmoid(2.0 * torch.sin(0.8 * x + 1.1 * y) + 1.0)
    feats = torch.stack([gloss, 1 - gloss, 0.5 + 0.2 * torch.sin(1.3 * x), 0.4 + 0.2 * torch.cos(1.1 * y)], dim=-1)
    return sigma, rgb.clamp(0.02, 0.98), feats.clamp(0.02, 0.98)


def _logit(x):
    return torch.log(x) - torch.log1p(-x)


@dataclass
class AnalyticSource:
    """``workers.bake.BakeSource`` of :func:`world_field` in one block's local frame. The planes
    hold a smooth part of the colour (so that plane sampling matters); the grid the rest."""

    center: np.ndarray
    scale: float
    sparse_grid_resolution: int = 32
    triplane_resolution: int = 64
    mlp: dict = field(default_factory=dict)

    def _target(self, p: torch.Tensor) -> torch.Tensor:
        x = uncontract(p.double().clamp(-2.0, 2.0), eps=1e-6)
        w = x / self.scale + torch.as_tensor(self.center, dtype=torch.float64)
        sigma, rgb, feats = world_field(w)
        pre_d = (torch.log((sigma / self.scale).clamp(min=1e-12)) + 1.0).clamp(-13.5, 13.5)
        return torch.cat([pre_d[:, None], _logit(rgb).clamp(-6.5, 6.5), _logit(feats).clamp(-6.5, 6.5)], dim=-1)

    def plane_values(self, k: int, uv: torch.Tensor) -> torch.Tensor:
        uv = uv.double()
        out = torch.zeros(uv.shape[0], 8, dtype=torch.float64)
        out[:, 1 + k] = 0.25 * torch.sin(2.0 * uv[:, 0] + 1.0 + k) * torch.cos(1.5 * uv[:, 1])
        out[:, 4 + k] = 0.3 * torch.cos(2.0 * uv[:, 1] - k)
        return out

    def _planes_at(self, p: torch.Tensor) -> torch.Tensor:
        v = torch.zeros(p.shape[0], 8, dtype=torch.float64)
        for k in range(3):
            ax = [a for a in range(3) if a != k]
            v = v + self.plane_values(k, p[:, ax])
        return v

    def grid_values(self, p: torch.Tensor) -> torch.Tensor:
        p = p.double()
        v = self._target(p) - self._planes_at(p)
        v[:, 0] = v[:, 0].clamp(-13.9, 13.9)
        v[:, 1:] = v[:, 1:].clamp(-6.9, 6.9)
        return v

    def values(self, p: torch.Tensor) -> torch.Tensor:
        return self._target(p)

    def occupied(self, p: torch.Tensor) -> torch.Tensor:
        """Where the field can be visible (for the bake's occupancy march): the band of world z
        around the ground and the buildings."""
        x = uncontract(p.double().clamp(-2.0, 2.0), eps=1e-6)
        z = x[:, 2] / self.scale + float(self.center[2])
        return (z > -0.3) & (z < 1.6)

    def mlp_weights(self) -> dict:
        return self.mlp


def demo_mlp(seed: int = 0, hidden: int = 16) -> dict:
    """A fixed random deferred MLP (34 -> 16 -> 16 -> 3) with a visible, direction-dependent residual."""
    g = np.random.default_rng(seed)
    w0 = g.normal(0, 0.45, (34, hidden))
    w1 = g.normal(0, 0.4, (hidden, hidden))
    w2 = g.normal(0, 0.35, (hidden, 3))
    return {"0_weights": w0.tolist(), "0_bias": g.normal(0, 0.2, hidden).tolist(),
            "1_weights": w1.tolist(), "1_bias": g.normal(0, 0.2, hidden).tolist(),
            "2_weights": w2.tolist(), "2_bias": (g.normal(0, 0.2, 3) - 2.6).tolist()}


def intrinsics(width: int, height: int, fov_y_deg: float = 50.0) -> dict:
    fy = 0.5 * height / math.tan(math.radians(fov_y_deg) / 2)
    return {"width": width, "height": height, "fx": fy, "fy": fy, "cx": width / 2, "cy": height / 2}


def K_matrix(k: dict) -> np.ndarray:
    return np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]])


def occupancy_rays(n_side: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """World rays of an aerial ring (two altitudes) and a few low views, all towards the footprint."""
    os_, ds_ = [], []
    views = [(7.5 * math.cos(a), 7.5 * math.sin(a), 3.5) for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)]
    views += [(4.5 * math.cos(a), 4.5 * math.sin(a), 6.5) for a in np.linspace(0.3, 2 * math.pi + 0.3, 6, endpoint=False)]
    views += [(0.0, -5.0, 0.8), (0.0, 5.0, 0.8), (-5.0, 0.0, 1.0), (5.0, 0.0, 1.0), (0.0, 0.0, 5.0),
              (-2.0, -2.0, 2.5), (2.0, 2.0, 2.5), (-2.0, 2.0, 2.5), (2.0, -2.0, 2.5)]
    K = intrinsics(n_side, n_side, 70.0)
    u, v = np.meshgrid(np.arange(n_side) + 0.5, np.arange(n_side) + 0.5)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], -1) @ np.linalg.inv(K_matrix(K)).T
    for eye in views:
        tgt = (0.3 * eye[0], 0.3 * eye[1], 0.0) if eye[2] < 5.5 else (0.0, 0.0, 0.0)
        c2w = look_at(eye, tgt)
        d = pix @ c2w[:, :3].T
        ds_.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
        os_.append(np.broadcast_to(c2w[:, 3], d.shape))
    return np.concatenate(os_), np.concatenate(ds_)


def _grid_blocks(level: int, x_edges, y_edges, z_range):
    nx, ny = len(x_edges) - 1, len(y_edges) - 1
    out = []
    for i in range(nx):
        for j in range(ny):
            x0, x1, y0, y1 = x_edges[i], x_edges[i + 1], y_edges[j], y_edges[j + 1]
            owned = [None if i == 0 else x0, None if i == nx - 1 else x1, None if j == 0 else y0, None if j == ny - 1 else y1]
            side = max(x1 - x0, y1 - y0)
            out.append({"id": f"L{level}_{i}_{j}", "level": level, "ij": [i, j], "cell": [x0, x1, y0, y1],
                        "owned": owned, "z_range": list(z_range),
                        "center": [(x0 + x1) / 2, (y0 + y1) / 2, (z_range[0] + z_range[1]) / 2], "scale": 2.0 / side,
                        "parent": None, "children": []})
    return out


def layout(z_range=(-0.2, 1.5)) -> list[dict]:
    """The partition-style block list: 4 x 4 level 0 under 2 x 2 level 1."""
    l0 = _grid_blocks(0, [-4.0, -2.0, 0.0, 2.0, 4.0], [-4.0, -2.0, 0.0, 2.0, 4.0], z_range)
    l1 = _grid_blocks(1, [-4.0, 0.0, 4.0], [-4.0, 0.0, 4.0], z_range)
    for b in l0:
        p = next(q for q in l1 if q["ij"] == [b["ij"][0] // 2, b["ij"][1] // 2])
        b["parent"] = p["id"]
        p["children"].append(b["id"])
    return l0 + l1


def build_scene(out: Path, *, S: int = 32, T: int = 64, handover: float = 3.0, rays_side: int = 20,
                per_block_mlps: bool = True) -> dict:
    """Bake every block of :func:`layout` into ``out/blocks/<id>/`` and write ``out/manifest.json``
    (schema-valid, ``workers.package.validate_manifest``; shared deferred MLP) and, with
    ``per_block_mlps``, ``out/manifest_per_block.json`` (each block's own MLP, as before joint
    refinement; the blocks' MLPs differ). Returns the shared manifest."""
    out = Path(out)
    (out / "blocks").mkdir(parents=True, exist_ok=True)
    o, d = occupancy_rays(rays_side)
    recipe = bake.Recipe(sparse_grid_resolution=S, triplane_resolution=T, eval_max_views=0, floor_resolution=64)
    blocks = layout()
    for n, b in enumerate(blocks):
        mlp = demo_mlp(seed=1 + n if per_block_mlps else 0)
        src = AnalyticSource(center=np.asarray(b["center"]), scale=b["scale"], sparse_grid_resolution=S,
                             triplane_resolution=T, mlp=mlp)
        folder = out / "blocks" / b["id"]
        if not (folder / "block.json").exists():
            bake.bake_block(src, folder, recipe, o_world=o, d_world=d, owned=tuple(b["owned"]), block_id=b["id"],
                            level=b["level"], meta={"cell": b["cell"], "z_range": b["z_range"], "parent": b["parent"],
                                                    "children": b["children"], "ij": b["ij"]},
                            floor_at=(b["cell"], 0.0))
        meta = json.loads((folder / "block.json").read_text())
        b.update({"assets": f"blocks/{b['id']}", "files": meta["files"], "bytes": meta["bytes"],
                  "vram_bytes": meta["vram_bytes"], "far_field": meta["far_field"], "floor": meta["floor"],
                  "sparse_grid_resolution": S,
                  "triplane_resolution": T, "n_macroblocks": meta["n_macroblocks"]})
    man = manifest_for(blocks, demo_mlp(0), handover, T)
    from workers import package

    package.write_manifest(out, man)
    if per_block_mlps:
        pb = dict(man, deferred_mlp={"mode": "per_block", "weights": None})
        package.validate_manifest(pb, "manifest_per_block.json")
        (out / "manifest_per_block.json").write_text(json.dumps(pb, indent=1, sort_keys=True))
    return man


DEFAULT_EYE, DEFAULT_TARGET = (6.5, -6.5, 5.0), (0.0, 0.0, 0.2)


def manifest_for(blocks: list[dict], mlp: dict, handover: float, T: int) -> dict:
    """A cityweb.manifest/1 (workers/schemas/manifest.schema.json) for the analytic scene."""
    from citymath import baked_render as br

    levels = []
    for lv, (cell, nx, ny) in enumerate([((2.0, 2.0), 4, 4), ((4.0, 4.0), 2, 2)]):
        mine = [b for b in blocks if b["level"] == lv]
        levels.append({"level": lv, "origin": [-4.0, -4.0], "cell": list(cell), "nx": nx, "ny": ny,
                       "n_blocks": len(mine), "voxel_size": 4.0 / (T * mine[0]["scale"]),
                       "handover_distance": float(handover) if lv == 0 else None})
    keys = ("id", "level", "ij", "cell", "owned", "z_range", "center", "scale", "parent", "children", "assets", "files",
            "bytes", "vram_bytes", "far_field", "floor", "sparse_grid_resolution", "triplane_resolution", "n_macroblocks")
    K = intrinsics(320, 240, 50.0)
    c2w = look_at(DEFAULT_EYE, DEFAULT_TARGET)
    return {
        "format": "cityweb.manifest/1",
        "frame": {"world": "analytic test city: z up, ground at z = 0",
                  "local": "local = (world - center) * scale",
                  "viewer_from_training": br.VIEWER_FROM_TRAINING.tolist(),
                  "contraction": "MERF", "assets": "texture axis k = MERF viewer axis k"},
        "world_from_source": np.eye(4).tolist(),
        "levels": levels,
        "blocks": [{k: b[k] for k in keys} for b in blocks],
        "deferred_mlp": {"mode": "shared", "weights": mlp},
        "render": {"near": 0.05, "step_mult": 1, "background": [1.0, 1.0, 1.0], "alpha_skip": 0.5 / 255.0,
                   "vis_stop": 1.0 / 255.0, "mlp_input_zero": 0.1 / 255.0, "t_far_local": 1e7,
                   "density_clamp": [-14.0, 14.0], "rules": "citymath/baked_render.py module docstring"},
        "default_camera": {"name": "overview", **K, "c2w": c2w.tolist(), "position": list(DEFAULT_EYE),
                           "look_at": list(DEFAULT_TARGET), "up": [0.0, 0.0, 1.0], "fov_y_deg": 50.0},
        "totals": {"blocks": len(blocks), "bytes": int(sum(b["bytes"] for b in blocks)),
                   "vram_bytes": int(sum(b["vram_bytes"] for b in blocks))},
    }


def reference_render(scene: Path, ids, K: dict, c2w, manifest_name: str = "manifest.json") -> dict:
    """citymath.baked_render of the given blocks of a packaged scene (the viewer's draw list)."""
    from citymath import baked_render as br
    from workers import package

    scene = Path(scene)
    man = json.loads((scene / manifest_name).read_text())
    _, blocks = package.load_scene_blocks(scene, man)
    index = {b["id"]: i for i, b in enumerate(man["blocks"])}
    sel = [blocks[index[i]] for i in ids]
    mlp = package.scene_mlp(man, sel)
    return br.render_camera(sel, K_matrix(K), np.asarray(c2w, dtype=np.float64), int(K["width"]), int(K["height"]),
                            mlp, package.render_settings(man))


if __name__ == "__main__":
    import sys
    import time

    t0 = time.time()
    dest = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/viewer-demo")
    kw = {}
    if len(sys.argv) > 3:
        kw = {"S": int(sys.argv[2]), "T": int(sys.argv[3])}
    if len(sys.argv) > 4:
        kw["rays_side"] = int(sys.argv[4])
    build_scene(dest, **kw)
    print(f"built {dest} in {time.time() - t0:.1f}s")
