"""Stage ``package``: all baked blocks + partition + scene -> the viewer-ready scene folder.

Inputs (a dict of named folders, as the graph passes them): ``partition``, ``scene``, one
``block:<id>`` per baked block (``workers.bake`` output), optionally ``mlp`` (a folder with
``deferred_mlp.json``: the shared deferred MLP in MERF's layout, from joint refinement) and
``submodel:<id>`` (trained submodels: the quality report then also renders the trained composite
with the same rules, so baked vs trained is measured on the whole scene).

Output:

    manifest.json        the scene manifest (schema: workers/schemas/manifest.schema.json, validated
                         on write; coordinates in our normalized z-up world frame)
    blocks/<id>/         each block's MERF asset set (scene_params.json and PNGs), byte for byte
    report.json          quality report: the reference renderer (citymath.baked_render) of the
                         manifest's level-of-detail cut on held-out views against the photos
                         (PSNR per view; with submodels also the trained composite's PSNR)

Manifest fields: world transform (``world_from_source``), the frame conventions (``frame``: the
manifest uses the world frame directly; asset textures use MERF's viewer axes
``asset = M @ contract((world - center) * scale)``), ``levels`` (grid, world voxel size, handover
distance), ``blocks`` (id, level, ij, cell, owned, z range, local frame, parent/children, asset
folder, files, bytes, estimated VRAM, far field), ``deferred_mlp`` (the shared weights, or
``per_block`` before joint refinement), ``render`` (the reference renderer's settings: near plane,
step multiplier, background, thresholds), ``default_camera``, ``totals``.

Handover distance of level L (to level L+1): the distance at which a texel of level L+1 covers
``handover_pixels`` pixels of the reference viewport (``reference_height_px`` at
``reference_fov_y_deg``): ``voxel_size[L+1] * f_ref / handover_pixels`` with
``f_ref = (height / 2) / tan(fov_y / 2)``. The coarsest level has none (null).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import sys
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from citymath import baked_render as br
from citymath.metrics import psnr_np
from workers.common import (BadInput, Checkpointer, QualityError, add_recipe_args, check_inputs, cli_result, describe, doc,
                            empty_output, load_recipe, read_json, write_json)

STAGE = "package"
VERSION = 5  # 2: quality at full resolution against the un-baked fields, off-path apart, holes counted;
# 3: the manifest's frame states the contraction's formula; 4: block floors, the fields' own holes apart;
# 5: the quality renders read the floors from the manifest (4 rendered without them)
MANIFEST_FORMAT = "cityweb.manifest/1"
SCHEMA_PATH = Path(__file__).resolve().parent / "schemas" / "manifest.schema.json"


@dataclass(frozen=True)
class Recipe:
    """How the scene folder is assembled and checked."""

    handover_pixels: float = doc("a level hands over to the next coarser one where a coarser texel "
                                 "covers this many pixels of the reference viewport", 1.0)
    reference_height_px: int = doc("reference viewport height for the handover distances, pixels", 1080)
    reference_fov_y_deg: float = doc("reference vertical field of view, degrees (MERF's viewer: 35)", 35.0)
    near: float = doc("near plane z-depth of the viewer and the reference renderer, world units", 0.2)
    step_mult: int = doc("viewer samples per finest voxel (MERF's stepMult)", 1)
    background: tuple[float, float, float] = doc("background colour added after blending (MERF: white)",
                                                 (1.0, 1.0, 1.0))
    eval_max_views: int = doc("held-out views in the quality report, of each kind (interleaved with "
                              "the capture, and off its path where the scene has such); 0: none", 4)
    eval_scale: float = doc("image scale of the quality report's headline renders (1: the photos' "
                            "full resolution); each view is also scored at a quarter of it", 1.0)
    min_psnr: float = doc("fail when the packaged scene's PSNR against the un-baked fields on the "
                          "held-out views falls below this (dB; 0: never)", 25.0)

    def validate(self) -> None:
        if self.handover_pixels <= 0:
            raise BadInput(f"handover_pixels: expected > 0, got {self.handover_pixels}")
        if not 0 < self.reference_fov_y_deg < 180:
            raise BadInput(f"reference_fov_y_deg: expected in (0, 180), got {self.reference_fov_y_deg}")
        if self.step_mult < 1:
            raise BadInput(f"step_mult: expected >= 1, got {self.step_mult}")
        if not 0 < self.eval_scale <= 1:
            raise BadInput(f"eval_scale: expected in (0, 1], got {self.eval_scale}")
        if not 0 <= self.min_psnr < 99:
            raise BadInput(f"min_psnr: expected dB in [0, 99), got {self.min_psnr}")
        if any(not 0 <= c <= 1 for c in self.background):
            raise BadInput(f"background: expected colours in [0, 1], got {list(self.background)}")


# --------------------------------------------------------------------------- schema


@lru_cache(maxsize=1)
def schema() -> dict:
    return json.loads(SCHEMA_PATH.read_text())


def validate_manifest(manifest: Any, where: str = "manifest.json") -> None:
    """Raise BadInput (one line: the JSON path and the reason) unless ``manifest`` fits the schema."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(schema())
    errors = sorted(validator.iter_errors(manifest), key=lambda e: (len(e.absolute_path), list(map(str, e.absolute_path))))
    if errors:
        e = errors[0]
        path = "/".join(str(p) for p in e.absolute_path) or "(root)"
        msg = e.message if len(e.message) < 200 else e.message[:200] + "..."
        raise BadInput(f"{where}: {path}: {msg}".replace("\n", " "))


def write_manifest(folder: Path, manifest: dict) -> Path:
    validate_manifest(manifest, str(Path(folder) / "manifest.json"))
    write_json(Path(folder) / "manifest.json", manifest)
    return Path(folder) / "manifest.json"


def load_manifest(folder: Path | str) -> dict:
    m = read_json(Path(folder) / "manifest.json", "manifest.json")
    validate_manifest(m, str(Path(folder) / "manifest.json"))
    return m


def load_scene_blocks(folder: Path | str, manifest: dict | None = None) -> tuple[dict, list[br.BakedBlock]]:
    """The manifest and every block as a ``BakedBlock`` (frame, owned box and floor from the manifest)."""
    from workers.bake import load_baked_block, load_floor

    folder = Path(folder)
    manifest = manifest or load_manifest(folder)
    blocks = []
    for b in manifest["blocks"]:
        bb = load_baked_block(folder / b["assets"])
        bb.center = np.asarray(b["center"], dtype=np.float64)
        bb.scale = float(b["scale"])
        bb.owned = _owned_inf(b["owned"])
        bb.block_id, bb.level = b["id"], int(b["level"])
        bb.floor = load_floor(folder / b["assets"], b.get("floor"))
        blocks.append(bb)
    return manifest, blocks


def _owned_inf(owned) -> tuple[float, float, float, float]:
    return tuple((-math.inf if v is None else float(v)) if i % 2 == 0 else (math.inf if v is None else float(v))
                 for i, v in enumerate(owned))


def render_settings(manifest: dict) -> br.RenderSettings:
    r = manifest["render"]
    return br.RenderSettings(near=float(r["near"]), step_mult=int(r["step_mult"]), background=tuple(r["background"]),
                             alpha_skip=float(r["alpha_skip"]), vis_stop=float(r["vis_stop"]),
                             mlp_input_zero=float(r["mlp_input_zero"]), t_far=float(r["t_far_local"]),
                             density_clamp=None if r["density_clamp"] is None else tuple(r["density_clamp"]))


def scene_mlp(manifest: dict, blocks: list[br.BakedBlock]):
    """The ``mlp`` argument of ``render_rays`` for a manifest: shared dict, per-block list or None."""
    mode = manifest["deferred_mlp"]["mode"]
    if mode == "shared":
        return manifest["deferred_mlp"]["weights"]
    if mode == "per_block":
        return [b.mlp for b in blocks]
    return None


def render_view(folder: Path | str, K, c2w, width: int, height: int, manifest: dict | None = None,
                blocks: list[br.BakedBlock] | None = None, lod: bool = True) -> dict:
    """Reference render of a packaged scene from one camera, with the viewer's LOD cut."""
    if blocks is None:
        manifest, blocks = load_scene_blocks(folder, manifest)
    c2w = np.asarray(c2w, dtype=np.float64)
    if lod:
        cut = br.lod_cut(manifest["blocks"], manifest["levels"], c2w[:3, 3])
    else:
        cut = [i for i, b in enumerate(manifest["blocks"]) if b["level"] == 0]
    sel = [blocks[i] for i in cut]
    mlp = scene_mlp(manifest, blocks)
    if isinstance(mlp, list):
        mlp = [mlp[i] for i in cut]
    out = br.render_camera(sel, K, c2w, width, height, mlp, render_settings(manifest))
    out["blocks"] = [manifest["blocks"][i]["id"] for i in cut]
    return out


# --------------------------------------------------------------------------- the stage


def _safe_name(block_id: str) -> str:
    return re.sub(r"^[.]", "_", re.sub(r"[^A-Za-z0-9_.-]", "_", block_id))


def _camera_entry(cam) -> dict:
    c2w = np.asarray(cam.c2w, dtype=np.float64)
    pos = c2w[:, 3]
    fwd = c2w[:, 2]
    # look at the ground (z = 0) along the optical axis, else 10 units ahead
    t = -pos[2] / fwd[2] if fwd[2] < -1e-6 else 10.0
    look = pos + t * fwd
    return {"name": cam.name, "width": int(cam.width), "height": int(cam.height), "fx": float(cam.fx),
            "fy": float(cam.fy), "cx": float(cam.cx), "cy": float(cam.cy), "c2w": c2w.tolist(),
            "position": pos.tolist(), "look_at": look.tolist(), "up": [0.0, 0.0, 1.0],
            "fov_y_deg": math.degrees(2 * math.atan(cam.height / (2 * cam.fy)))}


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None) -> dict:
    """Package the baked blocks (see the module doc). The phases: :func:`copy_blocks`,
    :func:`scene_levels` (handover distances), :func:`deferred_mlp`, :func:`scene_manifest`,
    :func:`quality_report`, then the guard :func:`check_scene`."""
    t_start = time.perf_counter()
    check_inputs(inputs, "package", ["partition", "scene"], ["mlp"], prefixes=["block:", "submodel:"])
    from workers.ingest import Scene
    from workers.partition import Partition

    scene = Scene.load(inputs["scene"])
    part = Partition.load(inputs["partition"])
    out = Path(out)
    (out / "blocks").mkdir(parents=True, exist_ok=True)
    entries, left_out, mlps = copy_blocks(inputs, part, out)
    levels = scene_levels(part, entries, recipe)
    dm = deferred_mlp(inputs, mlps)
    manifest = scene_manifest(scene, levels, entries, dm, left_out, recipe)
    report, times = quality_report(out, manifest, scene, part, inputs, recipe)
    write_manifest(out, manifest)
    write_json(out / "report.json", report)
    q = manifest.get("quality", {})
    check_scene(q, report["views"], recipe.min_psnr)
    return {"blocks": len(entries), "levels": len(levels), "bytes": manifest["totals"]["bytes"],
            "vram_bytes": manifest["totals"]["vram_bytes"], "deferred_mlp": dm["mode"],
            **{k: q.get(k) for k in ("baked_psnr", "baked_psnr_fit", "trained_psnr", "baked_psnr_offpath",
                                     "baked_psnr_fit_offpath",
                                     "trained_psnr_offpath", "baked_vs_trained_psnr", "baked_psnr_quarter",
                                     "background_px_in_footprint", "background_px_in_footprint_fields",
                                     "background_px_in_footprint_trained")},
            "left_out": len(left_out),
            "render_s_per_view": float(np.mean(times)) if times else None, "wall_s": time.perf_counter() - t_start}


def copy_blocks(inputs: dict[str, Path], part, out: Path) -> tuple[list[dict], list[dict], dict[str, dict]]:
    """Copy every ``block:<id>`` input's files to ``out/blocks/<id>/``: (the manifest's block
    entries in partition order, what is left out and why, each block's deferred MLP weights)."""
    baked = {k.split(":", 1)[1]: Path(v) for k, v in inputs.items() if k.startswith("block:")}
    if not baked:
        raise BadInput("package: no baked blocks (inputs block:<id>)")
    entries, left_out, mlps = [], list(part.left_out), {}
    known = {b.id for b in part.blocks}
    for bid in baked:
        if bid not in known:
            raise BadInput(f"package: input block:{bid}: no such block in {inputs['partition']}/partition.json")
    for b in part.blocks:
        if b.id not in baked:
            left_out.append({"what": f"block {b.id}", "reason": "no baked input"})
            continue
        src = baked[b.id]
        meta = read_json(src / "block.json", "block.json")
        if meta.get("block") != b.id:
            raise BadInput(f"{src / 'block.json'}: block {meta.get('block')!r}, expected {b.id!r} (input block:{b.id})")
        params = read_json(src / "scene_params.json", "scene_params.json")
        dest = out / "blocks" / _safe_name(b.id)
        dest.mkdir(parents=True, exist_ok=True)
        for name in meta["files"]:
            if not (src / name).is_file():
                raise BadInput(f"{src}: file {name} listed in block.json is missing")
            shutil.copyfile(src / name, dest / name)
        mlps[b.id] = {k: params[k] for k in ("0_weights", "1_weights", "2_weights", "0_bias", "1_bias", "2_bias")}
        entries.append({
            "id": b.id, "level": int(b.level), "ij": [int(v) for v in b.ij], "cell": [float(v) for v in b.cell],
            "owned": [None if v is None else float(v) for v in b.owned],
            "z_range": [float(v) for v in b.z_range], "center": [float(v) for v in b.center],
            "scale": float(b.scale), "parent": b.parent if b.parent in baked else None,
            "children": [c for c in b.children if c in baked], "assets": f"blocks/{_safe_name(b.id)}",
            "files": list(meta["files"]), "bytes": int(sum((dest / n).stat().st_size for n in meta["files"])),
            "vram_bytes": int(meta["vram_bytes"]), "far_field": bool(meta.get("far_field", False)),
            "floor": meta.get("floor"),
            "sparse_grid_resolution": int(params["sparse_grid_resolution"]),
            "triplane_resolution": int(params["triplane_resolution"]), "n_macroblocks": int(meta.get("n_macroblocks", 0)),
        })
    return entries, left_out, mlps


def scene_levels(part, entries: list[dict], recipe: Recipe) -> list[dict]:
    """The manifest's levels that hold a packaged block: grid, world voxel size and the handover
    distance to the next coarser level (see the module doc; None for the coarsest)."""
    f_ref = 0.5 * recipe.reference_height_px / math.tan(math.radians(recipe.reference_fov_y_deg) / 2)
    levels = []
    for lv in part.levels:
        mine = [e for e in entries if e["level"] == lv.level]
        if not mine:
            continue
        e = mine[0]
        res = e["triplane_resolution"] or e["sparse_grid_resolution"]
        levels.append({"level": int(lv.level), "origin": [float(v) for v in lv.origin], "cell": [float(v) for v in lv.cell],
                       "nx": int(lv.nx), "ny": int(lv.ny), "n_blocks": len(mine),
                       "voxel_size": 4.0 / (res * e["scale"]), "handover_distance": None})
    for a, b in zip(levels[:-1], levels[1:]):
        a["handover_distance"] = b["voxel_size"] * f_ref / recipe.handover_pixels
    return levels


def deferred_mlp(inputs: dict[str, Path], mlps: dict[str, dict]) -> dict:
    """The manifest's ``deferred_mlp``: the ``mlp`` input's shared weights; without one, the blocks'
    own weights, shared when they are all the same, else ``per_block``."""
    if "mlp" in inputs:
        w = read_json(Path(inputs["mlp"]) / "deferred_mlp.json", "deferred_mlp.json")
        return {"mode": "shared",
                "weights": {k: w[k] for k in ("0_weights", "1_weights", "2_weights", "0_bias", "1_bias", "2_bias")}}
    first = next(iter(mlps.values()))
    same = all(m == first for m in mlps.values())
    return {"mode": "shared", "weights": first} if same else {"mode": "per_block", "weights": None}


def scene_manifest(scene, levels: list[dict], entries: list[dict], dm: dict, left_out: list[dict],
                   recipe: Recipe) -> dict:
    """manifest.json without its ``quality`` (see the module doc)."""
    evals = scene.eval
    default_cam = _camera_entry(evals[0] if evals else scene.cameras[0])
    return {
        "format": MANIFEST_FORMAT,
        "frame": {
            "world": "normalized scene frame: z up, origin at the ground footprint centre (workers.ingest); "
                     "all manifest coordinates and the viewer's camera use it directly",
            "local": "block local (training) frame: local = (world - center) * scale, float64 subtraction first",
            "viewer_from_training": br.VIEWER_FROM_TRAINING.tolist(),
            "contraction": "MERF: local space -> [-2, 2]^3; with m = max_j |x_j|: x if m <= 1, else x_j / m "
                           "where |x_j| < m and sign(x_j) (2 - 1/|x_j|) where |x_j| = m",
            "assets": "texture axis k = MERF viewer axis k: asset = M @ contract(local); the deferred MLP "
                      "takes the unit world direction (= M @ asset-frame direction)",
        },
        "world_from_source": np.asarray(scene.world_from_source, dtype=np.float64).tolist(),
        "levels": levels,
        "blocks": entries,
        "deferred_mlp": dm,
        "render": {"near": recipe.near, "step_mult": recipe.step_mult, "background": list(recipe.background),
                   "alpha_skip": 0.5 / 255.0, "vis_stop": 1.0 / 255.0, "mlp_input_zero": 0.1 / 255.0,
                   "t_far_local": br.T_FAR, "density_clamp": [-14.0, 14.0],
                   "rules": "citymath/baked_render.py module docstring"},
        "default_camera": default_cam,
        "totals": {"blocks": len(entries), "bytes": int(sum(e["bytes"] for e in entries)),
                   "vram_bytes": int(sum(e["vram_bytes"] for e in entries))},
        "left_out": left_out,
    }


def quality_report(out: Path, manifest: dict, scene, part, inputs: dict[str, Path],
                   recipe: Recipe) -> tuple[dict, list[float]]:
    """The viewer's LOD cut of the baked scene on held-out views (and, with ``submodel:<id>`` inputs,
    the trained composite: the same rules on the un-baked fields): (report.json, seconds per view);
    sets ``manifest["quality"]``. Nothing without held-out views or with ``eval_max_views`` 0."""
    report: dict[str, Any] = {"views": []}
    times: list[float] = []
    if recipe.eval_max_views <= 0 or not scene.eval:
        return report, times
    validate_manifest(manifest, str(out / "manifest.json"))
    _, blocks = load_scene_blocks(out, manifest)
    fields = _trained_fields(inputs, manifest)
    offpath = {c.name for c in scene.eval_offpath}
    chosen = (scene.eval_interleaved[: recipe.eval_max_views]
              + scene.eval_offpath[: recipe.eval_max_views])
    for cam in chosen:
        t0 = time.perf_counter()
        seen = footprint_pixels(cam, part)
        view = {"camera": cam.name, "offpath": cam.name in offpath,
                **_score_view(out, manifest, blocks, fields, cam, recipe.eval_scale, seen)}
        view["quarter"] = _score_view(out, manifest, blocks, fields, cam, recipe.eval_scale / 4, seen)
        times.append(time.perf_counter() - t0)
        report["views"].append(view)
    manifest["quality"] = _quality(report["views"], recipe.eval_scale)
    return report, times


def check_scene(quality: dict, views: list[dict], min_psnr: float) -> None:
    """The package's guard: a scene whose PSNR against the un-baked fields (the same rules, the same
    LOD cut) is below ``min_psnr`` fails the run, naming its worst view and that view's blocks."""
    got = quality.get("baked_vs_trained_psnr")
    if min_psnr <= 0 or got is None or got >= min_psnr:
        return
    worst = min((v for v in views if "psnr_baked_vs_trained" in v), key=lambda v: v["psnr_baked_vs_trained"])
    raise QualityError(
        f"packaged scene: {got:.2f} dB against the un-baked fields < package.min_psnr {min_psnr:g} dB "
        f"(worst view {worst['camera']}: {worst['psnr_baked_vs_trained']:.2f} dB, blocks "
        f"{', '.join(worst['blocks'])})")


def _score_view(folder: Path, manifest: dict, blocks: list, fields: dict | None, cam, scale: float,
                seen: np.ndarray | None) -> dict:
    """One held-out view at ``scale``: the baked scene (the viewer's LOD cut) against the photo,
    the un-baked fields under the same rules against the photo and against the bake, and the
    background pixels where the photo sees the footprint (``seen``, full resolution): holes."""
    from workers.ingest import nearest_resize

    K, w, h = cam.scaled_K(scale)
    r = render_view(folder, K, cam.c2w, w, h, manifest, blocks)
    gt = cam.load_image(scale)
    view = {"width": w, "height": h, "blocks": r["blocks"], "psnr": psnr_np(r["rgb"], gt),
            "psnr_fit": psnr_np(_cross_fit_np(r["rgb"], gt), gt)}
    holes = None if seen is None else nearest_resize(seen, w, h)
    if holes is not None:
        view["background_px_in_footprint"] = int((holes & (r["alpha"] < 0.5)).sum())
        view["background_px_in_footprint_fields"] = int((holes & (r["alpha_fields"] < 0.5)).sum())
    ids = [b["id"] for b in manifest["blocks"]]
    if fields is not None and all(fields.get(b) is not None for b in r["blocks"]):
        cut = [ids.index(b) for b in r["blocks"]]
        mlp = scene_mlp(manifest, blocks)
        if isinstance(mlp, list):
            mlp = [mlp[i] for i in cut]
        rt = br.render_camera([blocks[i] for i in cut], K, cam.c2w, w, h, mlp, render_settings(manifest),
                              field_fns=[fields[b] for b in r["blocks"]])
        view["psnr_trained"] = psnr_np(rt["rgb"], gt)
        view["psnr_baked_vs_trained"] = psnr_np(r["rgb"], rt["rgb"])
        if holes is not None:  # holes the trained fields themselves have, without the bake's floors
            view["background_px_in_footprint_trained"] = int((holes & (rt["alpha_fields"] < 0.5)).sum())
    return view


def _cross_fit_np(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``citymath.appearance.cross_fit`` of (H, W, 3) float arrays: the render through the photo's
    colour transform fitted on the other half of the image."""
    import torch

    from citymath.appearance import cross_fit

    return cross_fit(torch.from_numpy(np.asarray(pred, dtype=np.float32)),
                     torch.from_numpy(np.asarray(gt, dtype=np.float32))).numpy()


def footprint_pixels(cam, part) -> np.ndarray | None:
    """(H, W) bool: pixels whose photo sees a surface (finite depth) inside the ground footprint of
    the block grid (level 0's cells); None without a depth map."""
    depth = cam.load_depth()
    if depth is None:
        return None
    o, d = cam.rays(normalize=False)  # z_cam = 1: the depth map's z-depth is the ray's t
    hit = o + d * np.where(np.isfinite(depth), depth, 0.0)[..., None]
    lv = part.levels[0]
    x1, y1 = lv.origin[0] + lv.nx * lv.cell[0], lv.origin[1] + lv.ny * lv.cell[1]
    return (np.isfinite(depth) & (hit[..., 0] >= lv.origin[0]) & (hit[..., 0] <= x1)
            & (hit[..., 1] >= lv.origin[1]) & (hit[..., 1] <= y1))


def _quality(views: list[dict], scale: float) -> dict:
    """The scene's headline numbers: mean PSNRs over the interleaved views and, apart, over the
    off-path ones, at ``scale``, with the quarter-scale ones beside."""
    out: dict[str, Any] = {"eval_scale": scale, "views": sum(not v["offpath"] for v in views),
                           "views_offpath": sum(v["offpath"] for v in views)}
    for suffix, group in (("", [v for v in views if not v["offpath"]]),
                          ("_offpath", [v for v in views if v["offpath"]])):
        if not group:
            continue
        out[f"baked_psnr{suffix}"] = float(np.mean([v["psnr"] for v in group]))
        if all("psnr_fit" in v for v in group):
            out[f"baked_psnr_fit{suffix}"] = float(np.mean([v["psnr_fit"] for v in group]))
        out[f"baked_psnr_quarter{suffix}"] = float(np.mean([v["quarter"]["psnr"] for v in group]))
        if all("psnr_trained" in v for v in group):
            out[f"trained_psnr{suffix}"] = float(np.mean([v["psnr_trained"] for v in group]))
            out[f"baked_minus_trained_db{suffix}"] = out[f"baked_psnr{suffix}"] - out[f"trained_psnr{suffix}"]
    scored = [v["psnr_baked_vs_trained"] for v in views if "psnr_baked_vs_trained" in v]
    if scored:
        out["baked_vs_trained_psnr"] = float(np.mean(scored))
    for key in ("background_px_in_footprint", "background_px_in_footprint_fields", "background_px_in_footprint_trained"):
        holes = [v[key] for v in views if key in v]
        if holes:
            out[key] = int(sum(holes))
    return out



def _trained_fields(inputs: dict, manifest: dict) -> dict | None:
    """field_fns of the ``submodel:<id>`` inputs (the trained, un-baked fields), or None."""
    subs = {k.split(":", 1)[1]: Path(v) for k, v in inputs.items() if k.startswith("submodel:")}
    if not subs:
        return None
    from workers.bake import SubModelSource, source_field_fn
    from workers.submodel import load_submodel

    out = {}
    for b in manifest["blocks"]:
        if b["id"] in subs:
            src = SubModelSource(load_submodel(subs[b["id"]]), center=b["center"], scale=b["scale"])
            out[b["id"]] = source_field_fn(src)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m workers.package",
        description="Assemble baked blocks into a viewer-ready scene folder (manifest.json, blocks/, report.json).",
        epilog="recipe keys (YAML/JSON file or --set KEY=VALUE):\n" + describe(Recipe, "  "),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output folder (created; must be empty)")
    p.add_argument("--scene", required=True, help="scene folder (ingest)")
    p.add_argument("--partition", required=True, help="partition folder")
    p.add_argument("--block", action="append", default=[], metavar="FOLDER",
                   help="a baked block folder (repeatable; its id is read from block.json)")
    p.add_argument("--mlp", help="folder with deferred_mlp.json (the shared deferred MLP)")
    p.add_argument("--submodel", action="append", default=[], metavar="FOLDER",
                   help="a trained submodel folder (repeatable): the report adds the trained composite")
    add_recipe_args(p, "package")
    args = p.parse_args(argv)

    def body() -> dict:
        recipe = load_recipe(Recipe, args.recipe, args.set, "package", section="package")
        inputs: dict[str, Path] = {"scene": Path(args.scene), "partition": Path(args.partition)}
        for f in args.block:
            bid = read_json(Path(f) / "block.json", "block.json").get("block")
            inputs[f"block:{bid}"] = Path(f)
        if args.mlp:
            inputs["mlp"] = Path(args.mlp)
        for f in args.submodel:
            bid = read_json(Path(f) / "model.json", "model.json").get("block")
            inputs[f"submodel:{bid}"] = Path(f)
        return run(recipe, inputs, empty_output(args.out))

    return cli_result(body)


if __name__ == "__main__":
    sys.exit(main())
