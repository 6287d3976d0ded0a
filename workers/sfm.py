"""Stage ``sfm``: a folder of photos without poses -> a COLMAP model that ingest reads as it reads any
(docs/design.md §2.5).

Reads the photos of ``inputs["source"]``: its ``images/`` folder when it has one, else the folder
itself; the files directly inside (no subfolders), in name order, whose extension OpenImageIO reads
(JPEG, PNG, TIFF, OpenEXR, WebP, ...); other files are ignored. Each is converted to an 8-bit RGB PNG
``<stem>.png`` (pycolmap's own reader does not read every format OpenImageIO does; gray is repeated,
alpha and extra channels dropped, 16-bit and float values scaled and clamped to [0, 1], no tone
mapping; the EXIF orientation is not applied: the pixels as stored). Two photos with one stem are bad
input.

Focal prior per photo, from its EXIF header (the Exif 2.3 tags, read through OpenImageIO):
``Exif:FocalLengthIn35mmFilm`` (the 35 mm equivalent taken on the diagonal, as crop factors are:
``f_px = f35 / 43.27 mm * hypot(w, h)``), else ``Exif:FocalLength`` with the sensor's
``Exif:FocalPlaneXResolution`` (pixels per inch or cm of the sensor at ``Exif:PixelXDimension``
pixels, scaled to the file's width), else with ``recipe.sensor_width_mm`` when set
(``f_mm / sensor_width_mm * max(w, h)``); else COLMAP's default, ``default_focal_factor`` x the longer
side (1.2: about 45 degrees across). Photos of one size and prior share a camera (``camera_mode:
auto``), estimated together.

Then ``workers.colmap_sfm.reconstruct``: SIFT on the CPU, matching by ``recipe.matching`` (``auto``:
every pair up to ``exhaustive_max_images`` photos, beyond that sequential in name order with
``sequential_overlap`` and quadratic overlap: capture order, as a flight or a walk names its photos;
docs/design.md §2.5 says why not spatial or vocabulary-tree matching), incremental mapping. The model
with the most registered photos is kept; the photos it leaves out and the other models pycolmap
built are reported in ``sfm.json``, in the metrics (the run's end table) and by :func:`summary`
(``plan``). Fewer than ``max(min_registered, ceil(min_registered_fraction x photos))`` registered is
bad input, one line naming the counts.

Output (an ordinary COLMAP source for ``workers.ingest``):

- ``images/<stem>.png``: the registered photos; with a camera model that has distortion
  (``SIMPLE_RADIAL``, the default, ``RADIAL``, ``OPENCV``) undistorted by COLMAP's undistorter to
  pinhole cameras (resampled, the image size may shrink by a pixel or more); with ``PINHOLE`` or
  ``SIMPLE_PINHOLE`` the converted photos themselves;
- ``sparse/0/``: the kept model (binary; PINHOLE or SIMPLE_PINHOLE cameras);
- ``sfm.json``: ``format: "cityweb.sfm/1"``, the recipe, every photo (``name``, ``source`` file,
  size, ``camera``, ``registered``), the cameras (prior and its origin, estimated parameters),
  ``matching`` (method, pairs, verified pairs), ``registered``, ``unregistered`` (source file names),
  ``other_models`` (per model: registered photos, and how many of them the kept model lacks),
  ``n_points3D``, ``mean_reprojection_error_px``. Times go to the metrics only.
"""

from __future__ import annotations

import OpenImageIO as oiio  # noqa: F401  (must be imported before pycolmap: PNG I/O crashes otherwise)

import argparse
import math
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from workers import colmap_sfm
from workers.common import (BadInput, Checkpointer, add_recipe_args, check_inputs, cli_result, describe, doc,
                            load_recipe, need, read_json, staged, task_cpus, to_dict, write_json)

STAGE = "sfm"
VERSION = 1
FORMAT = "cityweb.sfm/1"

DISTORTION_FREE = ("SIMPLE_PINHOLE", "PINHOLE")  # camera models written without undistortion
_NOT_PHOTOS = {"null", "term", "zfile"}  # OpenImageIO formats that are not image files
DIAGONAL_35MM = math.hypot(36.0, 24.0)   # mm: the 35 mm frame's diagonal (43.27)
_UNIT_MM = {2: 25.4, 3: 10.0}            # Exif FocalPlaneResolutionUnit: 2 inch, 3 centimetre
SMALL_IMAGE_PX = 800                     # thresholds auto: photos whose median longer side is below
MAX_PIXELS = 250e6                       # the largest photo accepted (decoded as 8-bit RGB: 750 MB)


@dataclass(frozen=True)
class Recipe:
    """Structure from motion on a folder of photos (module docstring)."""

    matching: Literal["auto", "exhaustive", "sequential"] = doc(
        "which photo pairs are matched: exhaustive (every pair), sequential (each photo with the next "
        "sequential_overlap ones in name order, and the ones 2^k further), auto (exhaustive up to "
        "exhaustive_max_images photos, else sequential)", "auto")
    exhaustive_max_images: int = doc("matching auto: the most photos matched exhaustively", 100)
    sequential_overlap: int = doc("sequential matching: how many following photos each one is matched "
                                  "with (plus quadratic overlap)", 10)
    camera_model: Literal["SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE"] = doc(
        "COLMAP camera model estimated; one with distortion (SIMPLE_RADIAL, RADIAL, OPENCV) is "
        "undistorted to pinhole images afterwards; SIMPLE_PINHOLE or PINHOLE for photos without "
        "distortion", "SIMPLE_RADIAL")
    camera_mode: Literal["auto", "single", "per_image"] = doc(
        "which photos share one camera: auto (those of one size and focal prior), single (all: one "
        "size required), per_image (each its own; extracted one at a time)", "auto")
    default_focal_factor: float = doc("focal length prior without EXIF, in units of the photo's "
                                      "longer side (COLMAP's 1.2)", 1.2)
    sensor_width_mm: float = doc("sensor width in mm for photos whose EXIF has a focal length in mm "
                                 "but neither a 35 mm equivalent nor the focal plane resolution; 0: "
                                 "unknown", 0.0)
    thresholds: Literal["auto", "colmap", "small_images"] = doc(
        "how much evidence SIFT and the mapper ask for: colmap (COLMAP's defaults, for photos of a "
        "megapixel or more), small_images (a lower detector threshold, fewer inliers and smaller "
        "angles), auto (small_images when the photos' median longer side is below 800 px)", "auto")
    max_image_size: int = doc("SIFT runs on photos downscaled to at most this longer side (keypoints "
                              "in full-size pixels; COLMAP's 3200)", 3200)
    min_registered: int = doc("fewest photos the kept model must register", 3)
    min_registered_fraction: float = doc("and the fewest as a fraction of the photos", 0.5)
    seed: int = doc("random seed of RANSAC and the mapper", 0)

    def validate(self) -> None:
        need(self, self.exhaustive_max_images >= 2, "exhaustive_max_images", "at least 2")
        need(self, self.sequential_overlap >= 1, "sequential_overlap", "at least 1")
        need(self, self.default_focal_factor > 0, "default_focal_factor", "a number > 0")
        need(self, self.sensor_width_mm >= 0, "sensor_width_mm", "a width in mm >= 0 (0: unknown)")
        need(self, self.max_image_size >= 16, "max_image_size", "at least 16 pixels")
        need(self, self.min_registered >= 3, "min_registered", "at least 3 (ingest needs 3 cameras)")
        need(self, 0.0 <= self.min_registered_fraction <= 1.0, "min_registered_fraction", "a fraction in [0, 1]")
        need(self, self.seed >= 0, "seed", "an integer >= 0")


@dataclass(frozen=True)
class Photo:
    """One photo of the source: ``name`` is its PNG's name in the model and in ``images/``;
    ``focal_px`` its EXIF focal prior (None: COLMAP's default) and ``prior`` where that came from."""

    path: Path
    name: str
    width: int
    height: int
    focal_px: float | None
    prior: str


# ------------------------------------------------------------------------------------------ photos


def photo_extensions() -> frozenset[str]:
    """File extensions (lower case, with the dot) of the formats OpenImageIO reads here."""
    out = set()
    for item in oiio.get_string_attribute("extension_list").split(";"):
        fmt, _, exts = item.partition(":")
        if fmt not in _NOT_PHOTOS:
            out |= {"." + e.lower() for e in exts.split(",") if e}
    return frozenset(out)


def photo_folder(source: Path) -> Path:
    """The folder the photos are in: ``source/images`` when there is one, else ``source``."""
    source = Path(source)
    if not source.is_dir():
        raise BadInput(f"{source}: photo folder not found")
    return source / "images" if (source / "images").is_dir() else source


def _number(spec, key: str) -> float | None:
    v = spec.getattribute(key)
    try:
        v = float(v[0] if isinstance(v, (tuple, list)) else v)
    except (TypeError, ValueError, IndexError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def focal_prior(spec, width: int, height: int, sensor_width_mm: float = 0.0) -> tuple[float | None, str]:
    """The focal length prior in pixels from an image header's EXIF, and its origin:
    ``exif_35mm``, ``exif_focal_plane``, ``sensor_width`` or ``default`` (None: no prior)."""
    f35 = _number(spec, "Exif:FocalLengthIn35mmFilm")
    if f35 is not None:
        return f35 / DIAGONAL_35MM * math.hypot(width, height), "exif_35mm"
    f_mm = _number(spec, "Exif:FocalLength")
    if f_mm is None:
        return None, "default"
    xres = _number(spec, "Exif:FocalPlaneXResolution")
    unit = spec.getattribute("Exif:FocalPlaneResolutionUnit")
    if xres is not None and unit in _UNIT_MM:
        recorded = _number(spec, "Exif:PixelXDimension") or width  # the width the tag was written for
        return f_mm * xres / _UNIT_MM[unit] * width / recorded, "exif_focal_plane"
    if sensor_width_mm > 0:
        return f_mm / sensor_width_mm * max(width, height), "sensor_width"
    return None, "default"


def find_photos(source: Path, recipe: Recipe) -> tuple[Path, list[Photo], int]:
    """The photos of ``source`` from their headers (no pixel decoded): (their folder, the photos in
    name order, the number of files ignored). One-line ``BadInput`` for a missing folder, a photo
    OpenImageIO cannot open, two photos with one stem, fewer than 3 photos."""
    folder = photo_folder(source)
    root = folder.resolve()
    exts = photo_extensions()
    photos: list[Photo] = []
    ignored = 0
    stems: dict[str, Path] = {}
    for path in sorted(folder.iterdir(), key=lambda p: p.name):
        if path.name.startswith(".") or not path.is_file() or path.suffix.lower() not in exts:
            ignored += 1
            continue
        if not path.resolve().is_relative_to(root):
            raise BadInput(f"{path}: a link out of the photo folder {folder} (expected the photos themselves)")
        name = f"{path.stem}.png"
        if name in stems:
            raise BadInput(f"{path}: same name as {stems[name].name} but for the extension (expected one "
                           f"photo per name: both would be {name})")
        stems[name] = path
        inp = oiio.ImageInput.open(str(path))
        if inp is None:
            raise BadInput(f"{path}: cannot read the photo ({' '.join(oiio.geterror().split()) or 'unknown format'})")
        try:
            spec = inp.spec()
            w, h = spec.width, spec.height
            if w < 16 or h < 16 or w * h > MAX_PIXELS:
                raise BadInput(f"{path}: photo is {w}x{h}; expected at least 16x16 and at most "
                               f"{MAX_PIXELS / 1e6:.0f} megapixels")
            f, prior = focal_prior(spec, w, h, recipe.sensor_width_mm)
        finally:
            inp.close()
        photos.append(Photo(path, name, w, h, f, prior))
    if len(photos) < 3:
        what = "no photos" if not photos else f"{len(photos)} photo{'s' if len(photos) > 1 else ''}"
        raise BadInput(f"{folder}: {what} (of {len(photos) + ignored} files; expected at least 3 photos "
                       "in a format OpenImageIO reads: jpg, png, tif, exr, ...)")
    return folder, photos, ignored


def camera_groups(photos: list[Photo], recipe: Recipe) -> list[tuple[list[Photo], float | None, str]]:
    """Photos that share a camera (``recipe.camera_mode``), each group with its focal prior and that
    prior's origin, in the order of their first photo."""
    if recipe.camera_mode == "per_image":
        return [([p], p.focal_px, p.prior) for p in photos]
    if recipe.camera_mode == "single":
        sizes = sorted({(p.width, p.height) for p in photos})
        if len(sizes) > 1:
            odd = next(p for p in photos if (p.width, p.height) != (photos[0].width, photos[0].height))
            raise BadInput(f"camera_mode: single, but {odd.path.name} is {odd.width}x{odd.height} and "
                           f"{photos[0].path.name} {photos[0].width}x{photos[0].height} (expected one size; "
                           "camera_mode: auto gives each size its own camera)")
        first = next((p for p in photos if p.focal_px is not None), photos[0])  # the first with an EXIF prior
        return [(list(photos), first.focal_px, first.prior)]
    groups: dict[tuple, list[Photo]] = {}
    for p in photos:
        key = (p.width, p.height, None if p.focal_px is None else round(p.focal_px, 3))
        groups.setdefault(key, []).append(p)
    return [(g, g[0].focal_px, g[0].prior) for g in groups.values()]


def check_source(recipe: Recipe, source: Path) -> None:
    """What ``run`` refuses before decoding a pixel (the orchestrator's check of a user's folder
    before it is stored): the photos, their names and sizes, and the camera grouping."""
    _, photos, _ = find_photos(Path(source), recipe)
    camera_groups(photos, recipe)


def to_png(photo: Photo, dest: Path) -> None:
    """The photo as an 8-bit RGB PNG (module docstring); BadInput naming it if it cannot be decoded."""
    inp = oiio.ImageInput.open(str(photo.path))
    if inp is None:
        raise BadInput(f"{photo.path}: cannot read the photo ({' '.join(oiio.geterror().split())})")
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, oiio.UINT8)
        if px is None:
            raise BadInput(f"{photo.path}: truncated or corrupt photo ({' '.join(inp.geterror().split())})")
    finally:
        inp.close()
    px = np.asarray(px, np.uint8).reshape(spec.height, spec.width, spec.nchannels)
    rgb = np.repeat(px[..., :1], 3, axis=2) if spec.nchannels < 3 else px[..., :3]
    out = oiio.ImageOutput.create(str(dest))
    if out is None or not out.open(str(dest), oiio.ImageSpec(spec.width, spec.height, 3, oiio.UINT8)):
        raise RuntimeError(f"{dest}: OpenImageIO cannot write PNG ({oiio.geterror()})")
    out.write_image(np.ascontiguousarray(rgb))
    out.close()


# -------------------------------------------------------------------------------------------- stage


def choose_settings(recipe: Recipe, photos: list[Photo]) -> tuple[colmap_sfm.Settings, str, str]:
    """The pipeline's settings, the matching method and the thresholds the recipe's autos chose."""
    method = recipe.matching
    if method == "auto":
        method = "exhaustive" if len(photos) <= recipe.exhaustive_max_images else "sequential"
    thresholds = recipe.thresholds
    if thresholds == "auto":
        side = float(np.median([max(p.width, p.height) for p in photos]))
        thresholds = "small_images" if side < SMALL_IMAGE_PX else "colmap"
    cpus = task_cpus()
    return colmap_sfm.Settings(
        thresholds=colmap_sfm.SMALL_IMAGES if thresholds == "small_images" else colmap_sfm.COLMAP,
        matching=method, overlap=recipe.sequential_overlap, default_focal_factor=recipe.default_focal_factor,
        max_image_size=recipe.max_image_size, seed=recipe.seed, threads=cpus, mapper_threads=cpus,
        multiple_models=True, min_model_size=3), method, thresholds


def _names(names: list[str], limit: int = 5) -> str:
    return ", ".join(names[:limit]) + (f" (+{len(names) - limit} more)" if len(names) > limit else "")


def _others(others: list[dict], in_others: int) -> str:
    """The other models in a few words: ``2 other models of 5, 3 photos (4 of them not in the kept one)``."""
    sizes = ", ".join(str(m["registered"]) for m in others[:5]) + (" ..." if len(others) > 5 else "")
    return (f"{len(others)} other model{'s' if len(others) > 1 else ''} of {sizes} photos "
            + (f"({in_others} of them not in the kept one)" if in_others else "(all of them in the kept one)"))


def _left_out(unregistered: list[str], others: list[dict], in_others: int) -> str:
    """One line: what the kept model leaves out (the run's end table shows it)."""
    text = f"{len(unregistered)} unregistered" + (f": {_names(unregistered)}" if unregistered else "")
    return text + (f"; {_others(others, in_others)}" if others else "")


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None) -> dict:
    """Photos of ``inputs["source"]`` -> ``images/``, ``sparse/0/`` and ``sfm.json`` in ``out``."""
    t0, c0 = time.perf_counter(), time.process_time()
    check_inputs(inputs, "sfm", ["source"])
    folder, photos, ignored = find_photos(Path(inputs["source"]), recipe)
    groups = camera_groups(photos, recipe)
    settings, method, thresholds = choose_settings(recipe, photos)
    source_of = {p.name: p.path.name for p in photos}
    with staged(Path(out)) as tmp, tempfile.TemporaryDirectory(prefix=".sfm-work-", dir=Path(out).parent) as scratch:
        work = Path(scratch)
        png = work / "png"
        png.mkdir()
        for p in photos:
            to_png(p, png / p.name)
        times = {"convert_s": time.perf_counter() - t0, "convert_cpu_s": time.process_time() - c0}
        cams = [colmap_sfm.CameraGroup(tuple(p.name for p in g), recipe.camera_model, "" if f is None else
                                       _camera_params(recipe.camera_model, f, g[0].width, g[0].height))
                for g, f, _ in groups]
        (work / "colmap").mkdir()
        try:
            models = colmap_sfm.reconstruct(png, cams, work / "colmap", settings, times)
        except colmap_sfm.SfmFailed as e:
            raise BadInput(f"sfm: pycolmap failed on the photos of {folder}: {e}") from None
        kept = models[0] if models else None
        reg = [im.name for im in colmap_sfm.registered(kept)] if kept is not None else []
        n = len(photos)
        unregistered = [source_of[x] for x in sorted(set(source_of) - set(reg))]
        other_names = [{im.name for im in colmap_sfm.registered(m)} for m in models[1:]]
        others = [{"registered": len(names), "not_in_kept": len(names - set(reg))} for names in other_names]
        in_others = len(set().union(*other_names) - set(reg))
        needed = max(recipe.min_registered, math.ceil(recipe.min_registered_fraction * n))
        if len(reg) < needed:
            more = f"; {_others(others, in_others)}" if others else ""
            raise BadInput(f"sfm: pycolmap registered {len(reg)} of {n} images (needs >= {needed}: min_registered "
                           f"{recipe.min_registered}, min_registered_fraction {recipe.min_registered_fraction:g})"
                           f"{more}; {method} matching, thresholds {thresholds} (expected photos that overlap: "
                           "each scene point in several of them)")
        undistorted = recipe.camera_model not in DISTORTION_FREE
        t1 = time.perf_counter()
        if undistorted:
            colmap_sfm.undistort(kept, png, tmp, work, threads=settings.threads)
            times["undistort_s"] = time.perf_counter() - t1
        else:
            (tmp / "sparse" / "0").mkdir(parents=True)
            kept.write_binary(str(tmp / "sparse" / "0"))
            (tmp / "images").mkdir()
            for name in reg:
                shutil.copyfile(png / name, tmp / "images" / name)
        camera_of = {name: i for i, c in enumerate(cams) for name in c.names}
        reg_set = set(reg)
        estimated = {}
        for im in colmap_sfm.registered(kept):
            cam = kept.cameras[im.camera_id]
            estimated.setdefault(camera_of[im.name], {"model": cam.model_name,
                                                      "params": [float(v) for v in cam.params]})
        meta = {
            "format": FORMAT, "stage_version": VERSION, "recipe": to_dict(recipe),
            "photos": [{"name": p.name, "source": p.path.name, "width": p.width, "height": p.height,
                        "camera": camera_of[p.name], "registered": p.name in reg_set} for p in photos],
            "cameras": [{"model": recipe.camera_model, "width": g[0].width, "height": g[0].height,
                         "images": len(g), "prior": prior, "prior_focal_px": f if f is not None else
                         recipe.default_focal_factor * max(g[0].width, g[0].height), "estimated": estimated.get(i)}
                        for i, (g, f, prior) in enumerate(groups)],
            "matching": {"method": method, "pairs": colmap_sfm.n_pairs(n, settings),
                         "verified_pairs": colmap_sfm.verified_pairs(work / "colmap"),
                         "mean_features": colmap_sfm.mean_features(work / "colmap"),
                         **({"overlap": recipe.sequential_overlap} if method == "sequential" else {})},
            "thresholds": thresholds, "n_images": n, "registered": len(reg), "unregistered": unregistered,
            "other_models": others, "unregistered_in_other_models": in_others, "undistorted": undistorted,
            "model": "sparse/0",
            "n_points3D": int(kept.num_points3D()),
            "mean_reprojection_error_px": float(kept.compute_mean_reprojection_error()),
        }
        write_json(tmp / "sfm.json", meta)
    return {"n_images": n, "registered": len(reg), "left_out": _left_out(unregistered, others, in_others),
            "matching": method, "unregistered": len(unregistered), "other_models": len(others),
            "unregistered_images": unregistered, "other_model_sizes": [m["registered"] for m in others],
            "pairs": meta["matching"]["pairs"], "verified_pairs": meta["matching"]["verified_pairs"],
            "n_points3D": meta["n_points3D"], "reprojection_error_px": meta["mean_reprojection_error_px"],
            "mean_features": meta["matching"]["mean_features"], "ignored_files": ignored,
            **{k: round(v, 3) for k, v in times.items()}, "wall_s": round(time.perf_counter() - t0, 3)}


def _camera_params(model: str, focal_px: float, width: int, height: int) -> str:
    """COLMAP's parameter string of ``model`` with focal ``focal_px`` and the principal point at the
    centre (distortion 0)."""
    import pycolmap

    return pycolmap.Camera.create_from_model_name(1, model, focal_px, width, height).params_to_string()


def summary(folder: Path | str) -> str:
    """What the kept model registered and left out, from an sfm artifact's ``sfm.json``."""
    m = read_json(Path(folder) / "sfm.json", "sfm.json")
    cams = ", ".join(f"{c['images']} of {c['width']}x{c['height']} (prior {c['prior']})" for c in m["cameras"])
    left = _left_out(m["unregistered"], m["other_models"], m["unregistered_in_other_models"])
    return (f"sfm: registered {m['registered']} of {m['n_images']} photos ({m['matching']['method']} matching, "
            f"{m['matching']['verified_pairs']} of {m['matching']['pairs']} pairs verified, thresholds "
            f"{m['thresholds']}); {left}\n  cameras: {cams}; {m['n_points3D']:,} points, reprojection error "
            f"{m['mean_reprojection_error_px']:.2f} px")


# ---------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m workers.sfm", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Structure from motion (pycolmap) on a folder of photos: images/, sparse/0/ and sfm.json, "
                    "a COLMAP source for workers.ingest.",
        epilog="recipe keys (YAML file or --set KEY=VALUE; in a run config: source.sfm):\n" + describe(Recipe, "  "))
    ap.add_argument("--source", required=True, help="photo folder (or a folder holding images/)")
    ap.add_argument("--out", required=True, help="output folder (created; must be empty)")
    add_recipe_args(ap)
    ap.add_argument("--summary", action="store_true", help="print what was registered and left out")
    args = ap.parse_args(argv)
    rc = cli_result(lambda: run(load_recipe(Recipe, args.recipe, args.set, "sfm"), {"source": Path(args.source)},
                                Path(args.out)))
    if rc == 0 and args.summary:
        print(summary(args.out))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
