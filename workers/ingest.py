"""Stage ``ingest``: a COLMAP model or a nerfstudio ``transforms.json`` plus images -> a scene.

Reads
    * a COLMAP model (binary or text, read by pycolmap) in ``sparse/``, ``sparse/0/`` or the source
      folder itself (or ``recipe.model``), images in ``recipe.images`` (default ``images/``); or
    * a nerfstudio ``transforms.json`` (OpenGL camera axes, converted to OpenCV by negating the camera
      y and z axes) with its ``ply_file_path`` point cloud;
    * optionally ``depth/<stem>.npy`` (z-depth in source units) and ``synth.json`` (eval names).

Validates every file name (relative, inside the source folder with links followed: a file outside
it is not part of the dataset's hash), a binary model's structure (every count fits the file's size,
so pycolmap never allocates for a count the file cannot hold), every image (present, size from the
header equal to the intrinsics before any pixel is decoded, then readable to the last byte, finite
pixels), every pose (finite, a rotation: unit quaternion, orthonormal with determinant +1), the model
(at least ``min_images`` registered images, cameras not all on one line, at least ``min_points``
sparse points) before anything is written, and writes the scene artifact of docs/architecture.md
into a staging folder that becomes ``out`` only at the end.

Normalization (``world = s * R @ (source - c0)``, kept as the float64 4x4 ``world_from_source``):

* **Up** (``recipe.up``):
  - ``"auto"`` (default): the ``"cameras"`` estimate, refined by the plane of the ground layer
    of the sparse points: the points near the ground height found with the camera estimate (the
    band the estimate's error could tilt them into over the footprint), fit robustly (RANSAC with a
    fixed seed over planes within a gate of the camera estimate, then PCA of the inliers in a band
    shrinking to 3 robust sigmas). The gate is the cameras' own precision: 4 x the rms residual
    roll of the right axes / sqrt(N), clipped to [0.5, 10] degrees (10 when the cameras share one
    heading). So the cameras decide which plane is the ground (facades, or a plane through two roofs,
    are never candidates) and the ground's many points average out the cameras' small rolls
    (on the synth city with 1.5 degree roll jitter: 0.2 degrees -> below 0.01 degrees).
  - ``"cameras"``: photographers do not roll the camera, so every camera's right axis
    (x_cam) is horizontal, aerial or street. Up is the direction most orthogonal to all right axes
    (smallest eigenvector of mean x xᵀ). That is exact for aerial circles (the right axes are the
    circle tangents) and street captures that turn. If the right axes are nearly all parallel
    (one heading only) up is sought in the plane orthogonal to that common axis: the direction of
    least spread of the camera centres (a flight line or street is flat), else the mean camera up
    vector (-y_cam), else the mean viewing direction (nadir views).
  - ``"points"``: the normal of the dominant plane of the sparse points (RANSAC with a fixed seed,
    refined by PCA of the inliers): the ground of an aerial capture.
  - ``"source_z"``: the source's +z is up already (e.g. geo-referenced ENU models).
  The sign always comes from the cameras: the mean camera up vector (-y_cam) points up (true for any
  camera that is not upside down: street-level, oblique and aerial); where that is ~0 (nadir views)
  the cameras look down; where that is ~0 too, the cameras are above the median point.
* **Horizontal origin**: the geometric median of the points' horizontal positions (robust, and
  equivariant under rotations, unlike a per-axis median).
* **Ground (z = 0)**: the lowest dense height layer of the points: a histogram of point heights in the
  lower half of the points (bins of 0.5 % of the footprint diameter); the lowest bin holding at least
  half the count of the densest bin is the ground, refined as the median height of the points near
  it.
* **Scale** (``recipe.scale``): ``"auto"`` maps the robust footprint diameter (twice the
  1 - robust_quantile quantile of the points' horizontal distance to the origin) to
  ``recipe.auto_extent`` units; ``"metric"`` keeps source units; a number multiplies them.
* **Azimuth** (``recipe.align_xy``): ``"pca"`` turns the footprint's major principal axis (of the
  points within the robust radius) onto +x, its sign fixed by the third moment; ``"none"`` uses the
  smallest rotation taking up to +z.
* **Pinned frame** (input ``frame``, an earlier scene; ``recipe.frame_from`` in a run): that scene's
  ``world_from_source`` instead of all of the above, checked on the photos both hold, which keep
  its poses (:func:`pinned_frame`, docs/design.md §2.6); scene.json then records it as ``frame``.

Every step is equivariant, so the normalized scene is invariant to a similarity transform of the
input up to a rotation about z (none at all with ``pca`` where the footprint's principal axes are
distinct). Centres and points are made relative to the mean camera centre before any arithmetic, so
sources at 1e6 (UTM) lose nothing beyond float64 rounding of the input itself.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import math
import mmap
import os
import re
import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Literal

import numpy as np

# OpenImageIO must be imported before pycolmap (the other order breaks PNG I/O). pycolmap is
# imported where a COLMAP model is read, not here: every training stage imports this module for the
# scene, and pycolmap's glog handler would turn a worker's normal SIGTERM into a stack trace.
import OpenImageIO as oiio

from workers.common import (BadInput, Checkpointer, add_recipe_args, check_inputs, cli_result, describe, doc,
                            key_dict, load_recipe, read_json, short_repr, staged, write_json)

STAGE = "ingest"
VERSION = 1
SCENE_FORMAT = "cityweb.scene/1"

_PINHOLE_LIKE = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"}
_GL_TO_CV = np.diag([1.0, -1.0, -1.0])  # camera axes: OpenGL (x right, y up, z back) -> OpenCV
_ROTATION_TOL = 1e-3  # |det - 1| and |R^T R - I|: exports rounded to 6 digits are off by ~1e-6
_RUN_REF = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")  # a run id as the store names runs, or latest
# a photo the pinned frame shares must be where the frame has it: within this fraction of the
# footprint diameter, and this much in each entry of its rotation (a new reconstruction moves every
# pose by far more); also the distance within which a point is one of the frame's
_FRAME_TOL = 1e-6


@dataclass(frozen=True)
class Recipe:
    images: str = doc("image folder, relative to the source folder", "images")
    format: Literal["auto", "colmap", "nerfstudio"] = doc(
        "source kind; auto: a COLMAP model if one is found, else transforms.json", "auto")
    model: str = doc("COLMAP model folder relative to the source; empty: the first of sparse/, "
                     "sparse/0/, the source folder itself that holds cameras.bin or cameras.txt", "")
    up: Literal["auto", "cameras", "points", "source_z"] = doc(
        "how up is found: cameras (camera right axes are horizontal), points (dominant plane of the "
        "sparse points), auto (cameras, refined by the dominant plane of the points close to that "
        "estimate), source_z (the source's +z)", "auto")
    align_xy: Literal["pca", "none"] = doc(
        "rotation about z: pca puts the footprint's major axis on +x; none keeps the source azimuth",
        "pca")
    scale: Literal["auto", "metric"] | float = doc(
        "auto: the robust footprint diameter becomes auto_extent units; metric: keep source units; "
        "a number: world units per source unit", "auto")
    auto_extent: float = doc("footprint diameter in world units when scale is auto", 100.0)
    robust_quantile: float = doc(
        "fraction of points ignored at each end when measuring extents (footprint, bounds)", 0.02)
    eval_every: int = doc("every Nth image in name order (the 0th, Nth, ...) is held out for "
                          "evaluation when no eval list is given; 0: none", 8)
    eval_names: tuple[str, ...] = doc(
        "explicit eval image names; empty: synth.json's eval names if present, else eval_every", ())
    min_images: int = doc("fewest registered images accepted", 3)
    min_points: int = doc("fewest sparse points accepted", 1)
    max_image_size: int = doc(
        "photos whose longer side exceeds this many pixels are downscaled to it (box filter, the "
        "intrinsics scaled by the exact size ratios; depth maps take the nearest pixel), so SfM sees "
        "the photos at full resolution and training at this size; 0: every photo as it is", 0)
    frame_from: str | None = doc(
        "keep the world frame of an earlier run of this config (a run id, or latest: its newest "
        "succeeded run) and the block grid of its partition, so new photos do not move them "
        "(docs/design.md §2.6): the orchestrator passes that run's scene as the input frame "
        "(standalone: --frame DIR), and up, align_xy, scale and auto_extent are then not used; "
        "unset: the frame is found from the data", None, key=False)

    def validate(self) -> None:
        if not 0.0 <= self.robust_quantile < 0.5:
            raise BadInput(f"robust_quantile: expected a number in [0, 0.5), got {self.robust_quantile}")
        if self.eval_every < 0:
            raise BadInput(f"eval_every: expected >= 0, got {self.eval_every}")
        if self.min_images < 3:
            raise BadInput(f"min_images: expected >= 3 (fewer cannot span a plane), got {self.min_images}")
        if self.min_points < 1:
            raise BadInput(f"min_points: expected >= 1, got {self.min_points}")
        if self.max_image_size != 0 and self.max_image_size < 16:
            raise BadInput(f"max_image_size: expected 0 (keep) or at least 16 pixels, got {self.max_image_size}")
        if self.auto_extent <= 0:
            raise BadInput(f"auto_extent: expected > 0, got {self.auto_extent}")
        if not isinstance(self.scale, str) and self.scale <= 0:
            raise BadInput(f"scale: expected auto, metric or a number > 0, got {self.scale}")
        if self.frame_from is not None and not _RUN_REF.fullmatch(self.frame_from):
            raise BadInput(f"frame_from: expected a run id or latest, got {short_repr(self.frame_from)}")


# ---------------------------------------------------------------------------------------------
# Scene API


@dataclass
class Camera:
    """One pinhole camera of the scene (OpenCV axes, normalized world frame, pixel centres at +0.5)."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    c2w: np.ndarray  # (3, 4) float64
    split: str = "train"
    image: str = ""  # path relative to root
    sha256: str = ""
    depth: str | None = None  # path relative to root of a float32 HxW z-depth in world units
    root: Path | None = None

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled_K(self, scale: float = 1.0) -> tuple[np.ndarray, int, int]:
        """(K, width, height) of the image downscaled by ``scale`` (as ``scaled_size`` and
        ``load_image(scale)`` give it): the intrinsics scaled by the exact size ratios."""
        w, h = self.scaled_size(scale)
        sx, sy = w / self.width, h / self.height
        return np.array([[self.fx * sx, 0.0, self.cx * sx], [0.0, self.fy * sy, self.cy * sy], [0.0, 0.0, 1.0]]), w, h

    @property
    def center(self) -> np.ndarray:
        return np.asarray(self.c2w[:, 3], dtype=np.float64)

    @property
    def w2c(self) -> np.ndarray:
        R = self.c2w[:, :3]
        return np.hstack([R.T, -R.T @ self.c2w[:, 3:4]])

    def image_path(self) -> Path:
        return (self.root or Path(".")) / self.image

    def scaled_size(self, scale: float = 1.0) -> tuple[int, int]:
        """(width, height) after downscaling by ``scale`` (rounded, at least 1)."""
        return max(1, round(self.width * scale)), max(1, round(self.height * scale))

    def load_image(self, scale: float = 1.0) -> np.ndarray:
        """float32 HxWx3 in [0, 1] (the file's encoded values, no colour conversion)."""
        px = _read_pixels(self.image_path())[0]
        if scale != 1.0:
            w, h = self.scaled_size(scale)
            px = box_resize(px, w, h).get_pixels(oiio.FLOAT).reshape(h, w, 3)
        return np.clip(px, 0.0, 1.0).astype(np.float32, copy=False)

    def load_depth(self) -> np.ndarray | None:
        """float32 HxW z-depth along the optical axis in world units (inf: nothing), or None."""
        if self.depth is None:
            return None
        return np.load((self.root or Path(".")) / self.depth, allow_pickle=False)

    def rays(self, scale: float = 1.0, normalize: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(origins, dirs), each float64 (H', W', 3), one ray per pixel centre of the image downscaled
        by ``scale``. ``normalize``: unit directions (else z_cam = 1, so t is the z-depth)."""
        w, h = self.scaled_size(scale)
        sx, sy = w / self.width, h / self.height
        u = (np.arange(w, dtype=np.float64) + 0.5) / sx
        v = (np.arange(h, dtype=np.float64) + 0.5) / sy
        xc = (u - self.cx) / self.fx
        yc = (v - self.cy) / self.fy
        d = np.empty((h, w, 3))
        d[..., 0] = xc[None, :]
        d[..., 1] = yc[:, None]
        d[..., 2] = 1.0
        d = d @ self.c2w[:, :3].T
        if normalize:
            d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = np.broadcast_to(self.center, d.shape).copy()
        return o, d

    def to_json(self) -> dict:
        return {"name": self.name, "image": self.image, "width": self.width, "height": self.height,
                "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "c2w": np.asarray(self.c2w, dtype=np.float64).tolist(), "split": self.split,
                "sha256": self.sha256, "depth": self.depth}

    @classmethod
    def from_json(cls, d: dict, root: Path | None = None) -> "Camera":
        return cls(name=d["name"], width=int(d["width"]), height=int(d["height"]), fx=float(d["fx"]),
                   fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                   c2w=np.asarray(d["c2w"], dtype=np.float64).reshape(3, 4), split=d["split"],
                   image=d["image"], sha256=d.get("sha256", ""), depth=d.get("depth"), root=root)


@dataclass
class Scene:
    """The ingested scene: cameras (name order), sparse points, the float64 world transform."""

    cameras: list[Camera]
    points: np.ndarray  # (N, 3) float64
    points_rgb: np.ndarray  # (N, 3) uint8
    world_from_source: np.ndarray  # (4, 4) float64
    up_method: str = ""
    bounds: dict = field(default_factory=dict)  # {"min": [x, y, z], "max": [x, y, z]}
    ground_z: float = 0.0
    meta: dict = field(default_factory=dict)  # source, scale, ... (extra keys of scene.json)
    root: Path | None = None

    @property
    def train(self) -> list[Camera]:
        return [c for c in self.cameras if c.split == "train"]

    @property
    def eval(self) -> list[Camera]:
        return [c for c in self.cameras if c.split == "eval"]

    @property
    def eval_offpath(self) -> list[Camera]:
        """Eval views away from the capture path (other radius or altitude): reported apart."""
        names = set(self.meta.get("eval_offpath", ()))
        return [c for c in self.eval if c.name in names]

    @property
    def eval_interleaved(self) -> list[Camera]:
        """Eval views on the capture path, between training views."""
        off = {c.name for c in self.eval_offpath}
        return [c for c in self.eval if c.name not in off]

    @classmethod
    def load(cls, folder: Path | str) -> "Scene":
        folder = Path(folder)
        data = read_json(folder / "scene.json", "scene.json")
        if data.get("format") != SCENE_FORMAT:
            raise BadInput(f"{folder / 'scene.json'}: format {data.get('format')!r}, expected {SCENE_FORMAT!r}")
        try:
            pts = np.load(folder / "points.npy", allow_pickle=False)
            rgb = np.load(folder / "points_rgb.npy", allow_pickle=False)
        except (OSError, ValueError) as e:
            raise BadInput(f"{folder}: cannot read points.npy / points_rgb.npy ({_one_line(e)})") from None
        known = {"format", "world_from_source", "up_method", "cameras", "bounds", "ground_z", "n_points"}
        return cls(cameras=[Camera.from_json(c, folder) for c in data["cameras"]], points=pts,
                   points_rgb=rgb, world_from_source=np.asarray(data["world_from_source"], dtype=np.float64),
                   up_method=data.get("up_method", ""), bounds=data.get("bounds", {}),
                   ground_z=float(data.get("ground_z", 0.0)),
                   meta={k: v for k, v in data.items() if k not in known}, root=folder)

    def save(self, folder: Path | str) -> None:
        """Write scene.json, points.npy, points_rgb.npy into ``folder``; copy each camera's image (and
        depth) file there unless it already is there. Cameras then point into ``folder``."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for cam in self.cameras:
            for attr, sub in (("image", "images"), ("depth", "depth")):
                rel = getattr(cam, attr)
                if rel is None:
                    continue
                src = (cam.root or Path(".")) / rel
                dst_rel = rel if rel.startswith(sub + "/") else f"{sub}/{Path(rel).name}"
                dst = folder / dst_rel
                if not (dst.exists() and os.path.samefile(src, dst)):
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(src, dst)
                setattr(cam, attr, dst_rel)
            cam.root = folder
        np.save(folder / "points.npy", np.ascontiguousarray(self.points, dtype=np.float64))
        np.save(folder / "points_rgb.npy", np.ascontiguousarray(self.points_rgb, dtype=np.uint8))
        obj = dict(self.meta)
        obj.update({"format": SCENE_FORMAT, "world_from_source": self.world_from_source.tolist(),
                    "up_method": self.up_method, "cameras": [c.to_json() for c in self.cameras],
                    "bounds": self.bounds, "ground_z": float(self.ground_z),
                    "n_points": int(len(self.points))})
        write_json(folder / "scene.json", obj)
        self.root = folder

    def summary(self) -> str:
        cams = self.cameras
        sizes = sorted({(c.width, c.height) for c in cams})
        size = ", ".join(f"{w}x{h}" for w, h in sizes[:3]) + (" ..." if len(sizes) > 3 else "")
        lo, hi = self.bounds.get("min", [0, 0, 0]), self.bounds.get("max", [0, 0, 0])
        scale = self.meta.get("scale", {})
        lines = [
            f"scene: {len(cams)} cameras ({len(self.train)} train, {len(self.eval)} eval), {size} px, "
            f"{len(self.points):,} sparse points, source {self.meta.get('source', {}).get('format', '?')}",
            f"  up: {self.up_method}",
            f"  scale: {scale.get('factor', float('nan')):.6g} world units per source unit ({scale.get('mode', '?')})",
            f"  bounds: x [{lo[0]:.2f}, {hi[0]:.2f}]  y [{lo[1]:.2f}, {hi[1]:.2f}]  z [{lo[2]:.2f}, {hi[2]:.2f}]",
        ]
        n_depth = sum(c.depth is not None for c in cams)
        if n_depth:
            lines.append(f"  depth maps: {n_depth}")
        return "\n".join(lines)


def summary(folder: Path | str) -> str:
    """Short text description of a scene artifact folder."""
    return Scene.load(folder).summary()


# ---------------------------------------------------------------------------------------------
# reading sources


@dataclass
class _Raw:
    """A source model before normalization (source frame, OpenCV camera axes)."""

    names: list[str]
    image_paths: list[Path]
    intr: np.ndarray  # (N, 4) fx fy cx cy
    sizes: np.ndarray  # (N, 2) width height
    R: np.ndarray  # (N, 3, 3) camera-to-source rotation
    C: np.ndarray  # (N, 3) camera centres
    points: np.ndarray
    rgb: np.ndarray
    kind: str
    model_file: str  # the file to name in pose errors
    points_file: str
    camera_file: str
    unregistered: int = 0


def _one_line(e: Any) -> str:
    return " ".join(str(e).split())


def _relative_inside(root: Path, rel: str) -> Path | None:
    """``root / rel`` if ``rel`` is a relative path without ``..`` that stays inside ``root`` with
    symlinks followed, else None: a file outside the dataset folder is not part of its hash."""
    pure = PurePosixPath(rel)
    if not rel or pure.is_absolute() or ".." in pure.parts:
        return None
    path = root / rel
    return path if path.resolve().is_relative_to(root.resolve()) else None


def _rotation_problem(R: np.ndarray) -> str | None:
    """Why ``R`` is not a rotation (orthonormal, determinant +1, within ``_ROTATION_TOL``), or None:
    a scaled, sheared, singular or mirrored pose would be written into the scene and train."""
    det = float(np.linalg.det(R))
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if abs(det - 1.0) <= _ROTATION_TOL and off <= _ROTATION_TOL:
        return None
    return (f"a rotation with determinant {det:.6g} (max |R^T R - I| {off:.3g}); expected an orthonormal "
            "rotation with determinant +1")


_U32, _I32, _U64 = struct.Struct("<I"), struct.Struct("<i"), struct.Struct("<Q")


class _Corrupt(Exception):
    """A COLMAP binary record that cannot be what the format says (found by ``_walk_binary``)."""


@functools.cache
def _num_params(model_id: int) -> int:
    """Parameter count of a COLMAP camera model id (pycolmap's table, so new models are known)."""
    import pycolmap

    if model_id >= 0:  # -1 is pycolmap's INVALID
        with contextlib.suppress(ValueError, TypeError, RuntimeError):
            model = pycolmap.CameraModelId(model_id)
            return len(pycolmap.Camera.create_from_model_id(0, model, 1.0, 1, 1).params)
    raise _Corrupt(f"unknown camera model id {model_id}")


def _rig_end(b, o: int) -> int:
    n = _U32.unpack_from(b, o + 4)[0]
    o += 8 + (8 if n else 0)
    for _ in range(max(n - 1, 0)):  # sensor id, has_pose, [pose]; ends at the file's end at most
        o += 9 + (56 if b[o + 8] else 0)
    return o


def _camera_end(b, o: int) -> int:
    return o + 24 + 8 * _num_params(_I32.unpack_from(b, o + 4)[0])


def _frame_end(b, o: int) -> int:
    return o + 68 + 16 * _U32.unpack_from(b, o + 64)[0]


def _image_end(b, o: int) -> int:
    nul = b.find(b"\0", o + 64)
    if nul < 0:
        raise _Corrupt("its name has no terminating NUL")
    return nul + 9 + 24 * _U64.unpack_from(b, nul + 1)[0]


def _point_end(b, o: int) -> int:
    return o + 51 + 8 * _U64.unpack_from(b, o + 43)[0]


# file, record name, fewest bytes a record takes, where a record starting at an offset ends
_COLMAP_BINARY = (("rigs.bin", "rig", 8, _rig_end), ("cameras.bin", "camera", 24, _camera_end),
                  ("frames.bin", "frame", 68, _frame_end), ("images.bin", "image", 73, _image_end),
                  ("points3D.bin", "point", 51, _point_end))


def _walk_binary(path: Path, what: str, smallest: int, end) -> str | None:
    """What is wrong with the structure of one COLMAP binary file, or None: its count must fit
    the file at ``smallest`` bytes a record, and its records must end exactly at the file's end."""
    size = path.stat().st_size
    if size < 8:
        return f"{size} bytes, expected at least the 8-byte count of {what}s"
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as b:
        count = _U64.unpack_from(b, 0)[0]
        if count > (size - 8) // smallest:
            return (f"claims {count} {what}s, at least {count * smallest} bytes, but {size - 8} bytes "
                    "follow the count")
        o = 8
        for i in range(count):
            try:
                o = end(b, o)
            except (struct.error, IndexError):
                o = size + 1
            except _Corrupt as e:
                return f"{what} {i + 1} of {count}: {e}"
            if o > size:
                return f"{what} {i + 1} of {count} runs past the end of the file ({size} bytes)"
    if o != size:
        return f"{size - o} bytes follow its {count} {what}s; expected none"
    return None


def _check_colmap_binary(model_dir: Path) -> None:
    """Refuse a binary model whose structure is broken before pycolmap reads it: pycolmap trusts
    every count (a points3D.bin claiming 2^62 points allocates until memory runs out; random bytes
    end in 'unordered_map::at'). Each record costs a struct read or two, nothing is parsed."""
    for name, what, smallest, end in _COLMAP_BINARY:
        path = model_dir / name
        if path.is_file():
            problem = _walk_binary(path, what, smallest, end)
            if problem:
                raise BadInput(f"{model_dir}: cannot read the COLMAP model ({name}: {problem})")


def _find_colmap(source: Path, model: str) -> Path | None:
    if model:
        p = source / model
        return p if p.is_dir() else None
    for p in (source / "sparse", source / "sparse" / "0", source):
        if (p / "cameras.bin").is_file() or (p / "cameras.txt").is_file():
            return p
    return None


def _scan_text_nonfinite(model_dir: Path) -> str | None:
    """Name the image whose pose in a text model is not finite (pycolmap's text parser refuses it)."""
    for fname in ("images.txt", "frames.txt"):
        p = model_dir / fname
        if not p.is_file():
            continue
        lines = [ln for ln in p.read_text(errors="replace").splitlines() if ln and not ln.startswith("#")]
        step = 2 if fname == "images.txt" else 1
        for ln in lines[::step]:
            toks = ln.split()
            vals = toks[1:8]
            if any(t.lower().lstrip("+-") in ("nan", "inf", "infinity") for t in vals):
                what = f"image {toks[-1]}" if fname == "images.txt" else f"frame {toks[0]}"
                return f"{p}: {what} has a non-finite pose {' '.join(vals)}"
    return None


def _read_colmap(source: Path, model_dir: Path, recipe: Recipe) -> _Raw:
    import pycolmap

    ext = "bin" if (model_dir / "images.bin").is_file() else "txt"
    if ext == "bin":
        _check_colmap_binary(model_dir)
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except (ValueError, RuntimeError, OSError, IndexError, MemoryError) as e:
        msg = _scan_text_nonfinite(model_dir)
        if msg:
            raise BadInput(msg) from None
        why = _one_line(e) or "no message"
        if isinstance(e, IndexError):  # pycolmap's 'unordered_map::at'
            why += "; an id one file refers to is missing from another"
        raise BadInput(f"{model_dir}: cannot read the COLMAP model ({type(e).__name__}: {why})") from None
    images_file, cameras_file = str(model_dir / f"images.{ext}"), str(model_dir / f"cameras.{ext}")
    points_file = str(model_dir / f"points3D.{ext}")
    frames = model_dir / f"frames.{ext}"
    pose_file = str(frames) if frames.is_file() else images_file  # where COLMAP >= 3.12 keeps poses
    img_root = source / recipe.images
    names, paths, intr, sizes, Rs, Cs = [], [], [], [], [], []
    unreg = 0
    for _, im in sorted(rec.images.items(), key=lambda kv: kv[1].name):
        if not im.has_pose:
            unreg += 1
            continue
        cam = rec.cameras[im.camera_id]
        model = cam.model_name
        if model not in _PINHOLE_LIKE:
            raise BadInput(f"{cameras_file}: camera {im.camera_id} has model {model}; expected an "
                           "undistorted pinhole camera (run colmap image_undistorter)")
        params = np.asarray(cam.params, dtype=np.float64)
        extra = params[list(cam.extra_params_idxs())]
        if np.any(extra != 0):
            raise BadInput(f"{cameras_file}: camera {im.camera_id} ({model}) has distortion "
                           f"{extra.tolist()}; expected an undistorted pinhole camera "
                           "(run colmap image_undistorter)")
        K = np.asarray(cam.calibration_matrix(), dtype=np.float64)
        pose = im.cam_from_world()
        M = np.asarray(pose.matrix(), dtype=np.float64)
        if not np.all(np.isfinite(M)):
            raise BadInput(f"{images_file}: image {im.name} has a non-finite pose {M.ravel().tolist()}")
        q_norm = float(np.linalg.norm(pose.rotation.quat))
        if abs(q_norm - 1.0) > _ROTATION_TOL:  # pycolmap does not normalize; a zero one reads as identity
            raise BadInput(f"{pose_file}: image {im.name} has a rotation quaternion of norm {q_norm:.6g}; "
                           "expected a unit quaternion")
        Rcw, t = M[:, :3], M[:, 3]
        path = _relative_inside(img_root, im.name)
        if path is None:
            raise BadInput(f"{images_file}: image name {im.name!r} must be a relative path inside "
                           f"{img_root} (no absolute path, '..' or link leading out of it)")
        names.append(im.name)
        paths.append(path)
        intr.append([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        sizes.append([cam.width, cam.height])
        Rs.append(Rcw.T)
        Cs.append(-Rcw.T @ t)
    pts, rgb = [], []
    for _, p in sorted(rec.points3D.items()):
        pts.append(p.xyz)
        rgb.append(p.color)
    return _Raw(names, paths, np.array(intr).reshape(-1, 4), np.array(sizes, dtype=np.int64).reshape(-1, 2),
                np.array(Rs).reshape(-1, 3, 3), np.array(Cs).reshape(-1, 3),
                np.array(pts, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3),
                f"colmap-{ext}", images_file, points_file, cameras_file, unreg)


def _read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """x, y, z (float or double) and optional red, green, blue (uchar) of a PLY's vertex element."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BadInput(f"{path}: cannot read point cloud ({_one_line(e)})") from None
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise BadInput(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", "replace").splitlines()
    body = data[end + len(b"end_header"):]
    body = body[1:] if body[:1] == b"\n" else body[2:] if body[:2] == b"\r\n" else body
    fmt, n, props, in_vertex, before = None, 0, [], False, 0
    types = {"char": "i1", "uchar": "u1", "int8": "i1", "uint8": "u1", "short": "i2", "ushort": "u2",
             "int16": "i2", "uint16": "u2", "int": "i4", "uint": "u4", "int32": "i4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
    for ln in header:
        t = ln.split()
        if not t:
            continue
        if t[0] == "format":
            fmt = t[1]
        elif t[0] == "element":
            in_vertex = t[1] == "vertex"
            if in_vertex:
                n = int(t[2])
            elif n == 0:
                before += 1
        elif t[0] == "property" and in_vertex:
            if t[1] == "list" or t[1] not in types:
                raise BadInput(f"{path}: unsupported vertex property {' '.join(t[1:])}")
            props.append((t[2], types[t[1]]))
    names = [p[0] for p in props]
    if before or not {"x", "y", "z"} <= set(names):
        raise BadInput(f"{path}: expected a PLY whose first element is vertex with x, y, z")
    try:
        if fmt == "ascii":
            rows = body.decode("ascii").split("\n")[:n]
            arr = np.array([[float(v) for v in r.split()[:len(props)]] for r in rows]).reshape(n, len(props))
            col = {nm: arr[:, i] for i, nm in enumerate(names)}
        elif fmt in ("binary_little_endian", "binary_big_endian"):
            e = "<" if fmt == "binary_little_endian" else ">"
            dt = np.dtype([(nm, e + ty) for nm, ty in props])
            rec = np.frombuffer(body, dtype=dt, count=n)
            col = {nm: rec[nm] for nm in names}
        else:
            raise BadInput(f"{path}: unsupported PLY format {fmt}")
    except (ValueError, IndexError) as e:
        raise BadInput(f"{path}: truncated or corrupt PLY ({_one_line(e)})") from None
    xyz = np.stack([col["x"], col["y"], col["z"]], 1).astype(np.float64)
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([col["red"], col["green"], col["blue"]], 1).astype(np.uint8)
    else:
        rgb = np.full((n, 3), 128, np.uint8)
    return xyz, rgb


def _read_nerfstudio(source: Path, recipe: Recipe) -> _Raw:
    tpath = source / "transforms.json"
    meta = read_json(tpath, "transforms.json")
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise BadInput(f"{tpath}: expected an object with a frames list")
    model = meta.get("camera_model", "OPENCV")
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise BadInput(f"{tpath}: camera_model {model}; expected an undistorted pinhole (OPENCV with zero distortion)")
    img_root = (source / recipe.images).resolve()
    names, paths, intr, sizes, Rs, Cs = [], [], [], [], [], []
    for i, fr in enumerate(meta["frames"]):
        where = f"{tpath}: frames[{i}]"
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise BadInput(f"{where}: expected file_path and transform_matrix")
        get = lambda k: fr.get(k, meta.get(k))  # noqa: E731  (per-frame values override)
        vals = {}
        for k in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            v = get(k)
            if k == "fl_y" and v is None:
                v = get("fl_x")
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise BadInput(f"{where}: {k} must be a finite number, got {v!r}")
            vals[k] = float(v)
        dist = {k: get(k) for k in ("k1", "k2", "k3", "k4", "p1", "p2") if get(k)}
        if dist:
            raise BadInput(f"{where}: distortion {dist}; expected an undistorted pinhole camera")
        try:
            T = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            T = np.full((4, 4), np.nan)
        name = fr["file_path"]
        p = _relative_inside(source, name) if isinstance(name, str) else None
        if p is None:
            raise BadInput(f"{where}: file_path {name!r} must be a relative path inside {source} "
                           "(no absolute path, '..' or link leading out of it)")
        try:
            name = p.resolve().relative_to(img_root).as_posix()
        except ValueError:
            pass
        if T.shape not in ((4, 4), (3, 4)) or not np.all(np.isfinite(T)):
            raise BadInput(f"{where}: image {name} has a non-finite or malformed transform_matrix")
        bad_rotation = _rotation_problem(T[:3, :3])
        if bad_rotation:
            raise BadInput(f"{where}: image {name} has {bad_rotation}")
        names.append(name)
        paths.append(p)
        intr.append([vals["fl_x"], vals["fl_y"], vals["cx"], vals["cy"]])
        sizes.append([int(vals["w"]), int(vals["h"])])
        Rs.append(T[:3, :3] @ _GL_TO_CV)
        Cs.append(T[:3, 3])
    order = sorted(range(len(names)), key=lambda k: names[k])
    ply = meta.get("ply_file_path")
    if ply is None:
        raise BadInput(f"{tpath}: no ply_file_path; sparse points are required")
    ply_path = _relative_inside(source, ply) if isinstance(ply, str) else None
    if ply_path is None:
        raise BadInput(f"{tpath}: ply_file_path {ply!r} must be a relative path inside {source}")
    pts, rgb = _read_ply(ply_path)
    pick = lambda xs: [xs[k] for k in order]  # noqa: E731
    return _Raw(pick(names), pick(paths), np.array(pick(intr)).reshape(-1, 4),
                np.array(pick(sizes), dtype=np.int64).reshape(-1, 2), np.array(pick(Rs)).reshape(-1, 3, 3),
                np.array(pick(Cs)).reshape(-1, 3), pts, rgb, "nerfstudio", str(tpath), str(source / ply),
                str(tpath))


def read_source(source: Path, recipe: Recipe) -> _Raw:
    """The source model (COLMAP or transforms.json) in ``source``, read but not yet checked."""
    if not source.is_dir():
        raise BadInput(f"{source}: source folder not found")
    for key in ("images", "model"):
        rel = getattr(recipe, key)
        if rel and _relative_inside(source, rel) is None:
            raise BadInput(f"{key}: expected a folder inside the source {source}, got {rel!r}")
    model_dir = _find_colmap(source, recipe.model) if recipe.format in ("auto", "colmap") else None
    if model_dir is not None:
        return _read_colmap(source, model_dir, recipe)
    if recipe.format == "colmap":
        where = source / recipe.model if recipe.model else source
        raise BadInput(f"{where}: no COLMAP model (cameras.bin or cameras.txt in sparse/, sparse/0/ or the folder)")
    if (source / "transforms.json").is_file():
        return _read_nerfstudio(source, recipe)
    raise BadInput(f"{source}: expected a COLMAP model (sparse/, sparse/0/ or the folder itself) "
                   "or a transforms.json")


# ---------------------------------------------------------------------------------------------
# validation


def _open_image(path: Path):
    """An open ImageInput: the header is read, no pixel decoded. BadInput naming the file if none."""
    if not path.is_file():
        raise BadInput(f"{path}: image not found")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise BadInput(f"{path}: cannot read image ({_one_line(oiio.geterror()) or 'unknown format'})")
    return inp


def _read_pixels(path: Path) -> tuple[np.ndarray, oiio.ImageSpec]:
    """HxWx3 float32 pixels of an image file; BadInput naming the file if it cannot be read whole."""
    inp = _open_image(path)
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        if px is None:
            raise BadInput(f"{path}: truncated or corrupt image ({_one_line(inp.geterror())})")
    finally:
        inp.close()
    px = np.asarray(px, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    if spec.nchannels == 1 or spec.nchannels == 2:
        px = np.repeat(px[..., :1], 3, axis=2)
    elif spec.nchannels >= 3:
        px = px[..., :3]
    return px, spec


def fit_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """The size a ``width`` x ``height`` photo is trained at: as it is when ``max_size`` is 0 or its
    longer side fits, else scaled so that the longer side is ``max_size`` (rounded, at least 1).

    >>> fit_size(4000, 3000, 1000), fit_size(640, 480, 0), fit_size(100, 50, 160)
    ((1000, 750), (640, 480), (100, 50))
    """
    if max_size <= 0 or max(width, height) <= max_size:
        return width, height
    s = max_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def box_resize(px: np.ndarray, width: int, height: int) -> "oiio.ImageBuf":
    """(H, W, 3) pixels resized to ``width`` x ``height`` with a box filter over each output pixel's
    footprint (an exact mean of k x k pixels for an integer factor k), as an ImageBuf."""
    buf = oiio.ImageBuf(np.ascontiguousarray(px))
    return oiio.ImageBufAlgo.resize(buf, "box", roi=oiio.ROI(0, width, 0, height, 0, 1, 0, 3))


def downscale_image(src: Path, root: Path, rel: str, width: int, height: int) -> str:
    """Write ``src`` resized to ``width`` x ``height`` (box filter over each output pixel's footprint,
    on the file's encoded values like ``Camera.load_image``) under ``root``; returns its path
    relative to ``root``: ``rel``, with .png appended unless it ends so, for 8- and 16-bit sources (in
    that depth), .exr (float) for float ones, so a downscaled photo is never re-encoded lossily."""
    px, spec = _read_pixels(src)
    buf = box_resize(px, width, height)
    base = spec.format.basetype
    fmt, ext = ((oiio.UINT16, ".png") if base == oiio.UINT16 else (oiio.UINT8, ".png")
                if base in (oiio.UINT8, oiio.INT8) else (oiio.FLOAT, ".exr"))
    out = rel if PurePosixPath(rel).suffix.lower() == ext else rel + ext
    if (root / out).exists():
        raise BadInput(f"{src}: its downscaled copy {out} would overwrite another photo's")
    if not buf.write(str(root / out), fmt):
        raise BadInput(f"{src}: cannot write its downscaled copy ({_one_line(buf.geterror())})")
    return out


def nearest_resize(a: np.ndarray, width: int, height: int) -> np.ndarray:
    """``a`` (H, W) at ``height`` x ``width``: each output pixel centre takes the input pixel it
    falls in (a depth map is not averaged across an edge)."""
    if a.shape == (height, width):
        return a
    ys = ((np.arange(height) + 0.5) * a.shape[0] / height).astype(int)
    xs = ((np.arange(width) + 0.5) * a.shape[1] / width).astype(int)
    return a[np.ix_(ys, xs)]


def _check_image_header(path: Path, width: int, height: int, where: str) -> None:
    """Size and channels from the file's header, before any pixel is decoded: a small file can
    claim a huge image (a 1 MB PNG of 20000x20000 decodes to 10 GB in 40 s)."""
    inp = _open_image(path)
    try:
        spec = inp.spec()
        w, h, c = spec.width, spec.height, spec.nchannels
    finally:
        inp.close()
    if (w, h) != (width, height):
        raise BadInput(f"{path}: image is {w}x{h} but {where} expects {width}x{height}")
    if c not in (1, 2, 3, 4):
        raise BadInput(f"{path}: {c} channels; expected gray, RGB or RGBA")


def _validate_image(path: Path) -> str:
    """Decode one image whose header passed ``_check_image_header``; returns its sha256."""
    px, spec = _read_pixels(path)
    if spec.format.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE) and not np.all(np.isfinite(px)):
        raise BadInput(f"{path}: image has non-finite pixel values")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def validate(raw: _Raw, recipe: Recipe, source: Path) -> tuple[list[str], list[Path | None]]:
    """Check the model, every pose, image and depth map of ``raw`` (``BadInput`` naming the file);
    returns each image's content hash and its depth file (None: none)."""
    n = len(raw.names)
    if n < recipe.min_images:
        extra = f" ({raw.unregistered} unregistered)" if raw.unregistered else ""
        raise BadInput(f"{raw.model_file}: {n} registered images{extra}; expected at least "
                       f"min_images {recipe.min_images}")
    dup = sorted({x for x in raw.names if raw.names.count(x) > 1})
    if dup:
        raise BadInput(f"{raw.model_file}: image {dup[0]} is listed twice")
    for i in range(n):
        if not (np.all(np.isfinite(raw.intr[i])) and raw.intr[i, 0] > 0 and raw.intr[i, 1] > 0):
            raise BadInput(f"{raw.camera_file}: image {raw.names[i]} has invalid intrinsics {raw.intr[i].tolist()}")
        if raw.sizes[i, 0] < 1 or raw.sizes[i, 1] < 1:
            raise BadInput(f"{raw.camera_file}: image {raw.names[i]} has size {raw.sizes[i].tolist()}")
        if not (np.all(np.isfinite(raw.R[i])) and np.all(np.isfinite(raw.C[i]))):
            raise BadInput(f"{raw.model_file}: image {raw.names[i]} has a non-finite pose")
    if len(raw.points) < recipe.min_points:
        raise BadInput(f"{raw.points_file}: {len(raw.points)} sparse points; expected at least "
                       f"min_points {recipe.min_points}")
    if not np.all(np.isfinite(raw.points)):
        bad = int(np.argmax(~np.all(np.isfinite(raw.points), axis=1)))
        raise BadInput(f"{raw.points_file}: point {bad} is not finite {raw.points[bad].tolist()}")
    Cc = raw.C - raw.C.mean(0)
    sv = np.linalg.svd(Cc, compute_uv=False)
    if sv[0] <= 1e-12 * max(1.0, float(np.abs(raw.C).max())):
        raise BadInput(f"{raw.model_file}: all {n} cameras are at one point; expected cameras spread "
                       "over an area (degenerate reconstruction)")
    if sv[1] <= 1e-4 * sv[0]:
        raise BadInput(f"{raw.model_file}: all {n} camera centres lie on a line; expected cameras "
                       "spread over an area (degenerate reconstruction)")
    for i in range(n):
        _check_image_header(raw.image_paths[i], int(raw.sizes[i, 0]), int(raw.sizes[i, 1]),
                            f"the intrinsics of {raw.names[i]} in {raw.camera_file}")
    shas, depths = [], []
    for i in range(n):
        shas.append(_validate_image(raw.image_paths[i]))
        dp = source / "depth" / Path(raw.names[i]).with_suffix(".npy")
        if dp.is_file():
            try:
                d = np.load(dp, allow_pickle=False, mmap_mode="r")
            except (OSError, ValueError) as e:
                raise BadInput(f"{dp}: cannot read depth ({_one_line(e)})") from None
            if d.shape != (raw.sizes[i, 1], raw.sizes[i, 0]):
                raise BadInput(f"{dp}: depth is {d.shape}, expected ({raw.sizes[i, 1]}, {raw.sizes[i, 0]})")
            if not np.issubdtype(d.dtype, np.floating):
                raise BadInput(f"{dp}: depth dtype {d.dtype}, expected float")
            if np.isnan(d).any() or (d < 0).any():
                raise BadInput(f"{dp}: depth has NaN or negative values (inf marks sky)")
            depths.append(dp)
        else:
            depths.append(None)
    return shas, depths


# ---------------------------------------------------------------------------------------------
# normalization


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _ransac_plane(P: np.ndarray, scale: float, near: np.ndarray | None = None,
                  max_tilt_deg: float = 10.0) -> tuple[np.ndarray, int, int]:
    """Normal, inlier count and sample size of the dominant plane of the points (RANSAC with a fixed
    seed, refined by PCA of the inliers). With ``near``, only planes whose normal is within
    ``max_tilt_deg`` of it are candidates. Everything is relative to ``scale``, so the result turns
    with the input (equivariant)."""
    rng = np.random.default_rng(0)
    n = len(P)
    if n < 3:
        return np.array([0.0, 0.0, 1.0]), 0, n
    sample = P if n <= 20000 else P[rng.choice(n, 20000, replace=False)]
    thr = 0.01 * scale
    cos_max = math.cos(math.radians(max_tilt_deg))
    best, best_cnt = None, 0
    for _ in range(256):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        nrm = np.cross(b - a, c - a)
        ln = np.linalg.norm(nrm)
        if ln <= 1e-12 * scale * scale:
            continue
        nrm /= ln
        if near is not None and abs(float(nrm @ near)) < cos_max:
            continue
        cnt = int(np.count_nonzero(np.abs((sample - a) @ nrm) < thr))
        if cnt > best_cnt:
            best, best_cnt = (a, nrm), cnt
    if best is None:
        return np.array([0.0, 0.0, 1.0]), 0, len(sample)
    a, nrm = best
    for _ in range(6):  # PCA of the inliers, the band shrinking to 3 robust sigmas of the plane
        r = np.abs((sample - a) @ nrm)
        inl = sample[r < thr]
        if len(inl) < 3:
            break
        a = inl.mean(0)
        new = np.linalg.eigh((inl - a).T @ (inl - a))[1][:, 0]
        nrm = new if new @ nrm >= 0 else -new
        r = np.abs((inl - a) @ nrm)
        thr = min(thr, max(3.0 * 1.4826 * float(np.median(r)), 1e-6 * scale))
    return nrm, best_cnt, len(sample)


def _find_up(C: np.ndarray, R: np.ndarray, P: np.ndarray, method: str) -> tuple[np.ndarray, str, float]:
    """Unit up vector in the (centred) source frame, how it was found, and how far (degrees) a
    ground plane may be from it to refine it (``auto``)."""
    X, Y, Z = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    gate = 10.0  # degrees: how far a ground plane may be from this estimate to refine it (auto)
    if method == "source_z":
        n, how = np.array([0.0, 0.0, 1.0]), "source_z: the source's +z"
    elif method == "points":
        scale = float(np.median(np.linalg.norm(P - C.mean(0), axis=1)))
        n, cnt, _ = _ransac_plane(P, scale)
        if cnt == 0:
            raise BadInput("up=points: the sparse points span no plane; use up: cameras")
        how = "points: normal of the dominant plane of the sparse points"
    else:
        w, V = np.linalg.eigh(X.T @ X / len(X))
        if w[1] > max(1e-6, 10.0 * w[0]):
            n, how = V[:, 0], "cameras: normal of the camera right axes (horizontal)"
            rms_roll = math.degrees(math.sqrt(max(float(w[0]), 0.0)))
            gate = min(10.0, max(0.5, 4.0 * rms_roll / math.sqrt(len(X))))
        else:
            E = V[:, :2]  # plane orthogonal to the common right axis
            Q = C @ E
            w2, V2 = np.linalg.eigh(Q.T @ Q / len(Q))
            total = float(np.sum(C * C) / len(C))
            g = E @ (E.T @ (-Y).mean(0))
            if w2[1] > 1e-4 * total and w2[0] < 0.1 * w2[1]:
                n, how = E @ V2[:, 0], "cameras: one heading; least spread of the camera centres"
            elif np.linalg.norm(g) > 0.3:
                n, how = _unit(g), "cameras: one heading; mean camera up vector"
            else:
                n, how = _unit(E @ (E.T @ (-Z).mean(0))), "cameras: one heading; mean viewing direction (nadir)"
    if method != "source_z":
        up_score = float(np.mean(-Y @ n))
        look_score = float(np.mean(-Z @ n))
        if abs(up_score) > 0.05:
            s, why = np.sign(up_score), "mean camera up vector"
        elif abs(look_score) > 0.05:
            s, why = np.sign(look_score), "cameras look down"
        else:
            s, why = np.sign(float(np.mean(C @ n) - np.median(P @ n)) or 1.0), "cameras above the points"
        n = _unit(n * s)
        how += f"; sign from the {why}"
    return _unit(n), how, gate


def _rotation_to_z(n: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit n to +z (rows: new x, y, z axes in the old frame)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(n @ z)
    if c < -1.0 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    v = np.cross(n, z)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _geometric_median(Q: np.ndarray, scale: float) -> np.ndarray:
    m = Q.mean(0)
    for _ in range(200):
        d = np.maximum(np.linalg.norm(Q - m, axis=1), 1e-12 * scale)
        w = 1.0 / d
        m_new = (w[:, None] * Q).sum(0) / w.sum()
        if np.linalg.norm(m_new - m) <= 1e-13 * scale:
            return m_new
        m = m_new
    return m


def _ground_height(h: np.ndarray, diameter: float, q: float) -> float:
    """Height of the lowest dense layer of points (see module docstring)."""
    lo, mid = np.quantile(h, [q, 0.5])
    w = max(0.005 * diameter, (mid - lo) / 400.0)
    if not w > 0:
        return float(np.median(h))
    nb = max(1, int(math.ceil((mid - lo) / w)))
    counts, _ = np.histogram(h, bins=nb, range=(lo, lo + nb * w))
    k = int(np.argmax(counts >= 0.5 * counts.max()))
    c = lo + (k + 0.5) * w
    near = h[np.abs(h - c) <= w]
    return float(np.median(near)) if len(near) else float(c)


@dataclass
class _Pinned:
    """A pinned world frame (input ``frame``: an earlier scene): its ``world_from_source``, kept
    verbatim, the poses of the photos it shares with the source (checked to agree with the
    source's, then kept bit for bit), its sparse points and what scene.json records of it
    (``frame``)."""

    world_from_source: np.ndarray
    c2w: dict[str, np.ndarray]
    points: np.ndarray  # (M, 3) the earlier scene's sparse points
    tol: float  # world units within which a point is one of those
    record: dict

    def snap(self, P: np.ndarray, window: int = 64) -> np.ndarray:
        """``P`` (N, 3) with each point that lies within ``tol`` (on every axis) of exactly one
        earlier point replaced by it: the points both runs hold, bit for bit as they were. The
        candidates are the earlier points within ``tol`` in x (sorted), at most ``window`` of them."""
        order = np.argsort(self.points[:, 0], kind="stable")
        xs = self.points[order, 0]
        lo = np.searchsorted(xs, P[:, 0] - self.tol, side="left")
        n = np.searchsorted(xs, P[:, 0] + self.tol, side="right") - lo
        match, count = np.zeros(len(P), dtype=np.int64), np.where(n <= window, 0, 2)
        for k in range(min(int(n.max(initial=0)), window)):
            i = np.flatnonzero(k < n)
            near = order[lo[i] + k]
            ok = np.all(np.abs(self.points[near] - P[i]) <= self.tol, axis=1)
            match[i[ok]] = near[ok]
            count[i[ok]] += 1
        out = P.copy()
        out[count == 1] = self.points[match[count == 1]]
        return out


@dataclass
class _Norm:
    s: float
    R: np.ndarray  # (3, 3) source -> world rotation
    c0: np.ndarray  # source point that becomes the origin
    up_method: str
    scale_mode: str
    diameter_source: float
    pinned: _Pinned | None = None

    def matrix(self) -> np.ndarray:
        if self.pinned is not None:
            return self.pinned.world_from_source.copy()
        M = np.eye(4)
        M[:3, :3] = self.s * self.R
        M[:3, 3] = -self.s * self.R @ self.c0
        return M

    def points(self, P: np.ndarray) -> np.ndarray:
        return self.s * (P - self.c0) @ self.R.T


def _level_frame(P: np.ndarray, n: np.ndarray, cam_scale: float, q: float, where: str):
    """Rotation taking n to +z, rotated points, footprint centre, radii, robust radius, ground."""
    R0 = _rotation_to_z(n)
    Pr = P @ R0.T
    gm = _geometric_median(Pr[:, :2], cam_scale)
    r = np.linalg.norm(Pr[:, :2] - gm, axis=1)
    radius = float(np.quantile(r, 1.0 - q))
    if not radius > 1e-9 * cam_scale:
        raise BadInput(f"{where}: the sparse points span no ground area (robust radius {radius:.3g}); "
                       "expected points spread over the scene")
    ground = _ground_height(Pr[:, 2], 2.0 * radius, q)
    return R0, Pr, gm, r, radius, ground


def normalize(raw: _Raw, recipe: Recipe, frame: Path | None = None) -> _Norm:
    """The similarity (rotation, origin, scale) that brings ``raw`` into the scene frame: z up,
    the ground at z = 0, scaled as ``recipe.scale`` says; with ``frame`` (an earlier scene
    folder), that scene's (:func:`pinned_frame`)."""
    if frame is not None:
        return pinned_frame(raw, Path(frame))
    m = raw.C.mean(0)
    C = raw.C - m
    P = raw.points - m
    q = recipe.robust_quantile
    n, how, gate = _find_up(C, raw.R, P, recipe.up if recipe.up != "auto" else "cameras")
    cam_scale = float(np.sqrt(np.mean(np.sum(C * C, 1)))) or 1.0
    R0, Pr, gm, r, radius, ground = _level_frame(P, n, cam_scale, q, raw.points_file)
    if recipe.up == "auto":
        # refine by the plane of the ground layer: the points near the ground height (as far as the
        # camera estimate can tilt them over the footprint), fit robustly, kept within the gate
        diameter = 2.0 * radius
        band = np.abs(Pr[:, 2] - ground) <= max(0.005 * diameter, 0.5 * diameter * math.tan(math.radians(gate)))
        g, cnt, _ = _ransac_plane(P[band], float(np.median(np.linalg.norm(P, axis=1))), near=n,
                                  max_tilt_deg=gate)
        if cnt >= max(30, 0.5 * np.count_nonzero(band)) and abs(float(g @ n)) >= math.cos(math.radians(gate)):
            n = g if g @ n >= 0 else -g
            how = f"auto: {how}; refined by the ground plane of the sparse points (within {gate:.2g} deg)"
            R0, Pr, gm, r, radius, ground = _level_frame(P, n, cam_scale, q, raw.points_file)
        else:
            how = f"auto: {how}; no ground plane within {gate:.2g} deg in the sparse points"
    diameter = 2.0 * radius
    Rz = np.eye(3)
    if recipe.align_xy == "pca":
        inl = Pr[r <= radius, :2] - gm
        w, V = np.linalg.eigh(inl.T @ inl / len(inl))
        e = V[:, 1]
        if np.sum((inl @ e) ** 3) < 0:
            e = -e
        Rz = np.array([[e[0], e[1], 0.0], [-e[1], e[0], 0.0], [0.0, 0.0, 1.0]])
    R = Rz @ R0
    c0 = m + R0.T @ np.array([gm[0], gm[1], ground])
    if recipe.scale == "auto":
        s, mode = recipe.auto_extent / diameter, f"auto: footprint diameter -> {recipe.auto_extent:g}"
    elif recipe.scale == "metric":
        s, mode = 1.0, "metric: source units"
    else:
        s, mode = float(recipe.scale), "fixed factor"
    return _Norm(s, R, c0, how, mode, diameter)


def pinned_frame(raw: _Raw, frame: Path) -> _Norm:
    """The world frame of the earlier scene ``frame`` applied to ``raw`` (docs/design.md §2.6).

    ``s`` is that scene's scale factor, ``R`` its 3x3 over ``s`` and ``c0`` solves its translation,
    so new photos and points land where that run would have put them (to float64 rounding), and its
    ``world_from_source`` is kept verbatim. The frame applies only to the same source coordinates:
    the photos both hold (by name) must be where the frame has them, within ``_FRAME_TOL`` of the
    footprint diameter and of each rotation entry, else bad input (a new reconstruction of the
    photos has coordinates of its own); those photos keep the frame's poses bit for bit, and the
    points it holds its coordinates (:meth:`_Pinned.snap`)."""
    where = frame / "scene.json"
    old = Scene.load(frame)
    try:
        scale = old.meta["scale"]
        s, mode, diameter = float(scale["factor"]), str(scale["mode"]), float(scale["footprint_diameter_source"])
    except (KeyError, TypeError, ValueError):
        raise BadInput(f"{where}: scale: expected factor, mode and footprint_diameter_source (a scene "
                       "written by ingest)") from None
    M = old.world_from_source
    A = M[:3, :3]
    if not (np.all(np.isfinite(M)) and s > 0 and np.array_equal(M[3], [0.0, 0.0, 0.0, 1.0])
            and np.abs(A.T @ A / (s * s) - np.eye(3)).max() <= _ROTATION_TOL and np.linalg.det(A) > 0):
        raise BadInput(f"{where}: world_from_source: expected a similarity of scale {s:g} (scale.factor)")
    R = A / s
    c0 = np.linalg.solve(A, -M[:3, 3])
    known = {c.name: c for c in old.cameras}
    shared = [i for i, n in enumerate(raw.names) if n in known]
    if not shared:
        raise BadInput(f"frame: none of the {len(raw.names)} photos of {raw.model_file} is in {where}; a "
                       "pinned frame applies to the coordinates of the photos it holds (expected some of them)")
    Cw = s * (raw.C[shared] - c0) @ R.T
    Rw = np.einsum("ij,njk->nik", R, raw.R[shared])
    moved = np.linalg.norm(Cw - np.array([known[raw.names[i]].center for i in shared]), axis=1) / (s * diameter)
    turned = np.abs(Rw - np.array([known[raw.names[i]].c2w[:, :3] for i in shared])).max(axis=(1, 2))
    worst = int(np.argmax(np.maximum(moved, turned)))
    if max(moved[worst], turned[worst]) > _FRAME_TOL:
        raise BadInput(f"frame: photo {raw.names[shared[worst]]} of {raw.model_file} is "
                       f"{moved[worst]:.3g} footprints and {turned[worst]:.3g} (rotation entry) from its pose in "
                       f"{where} (expected at most {_FRAME_TOL:g}): the source coordinates moved (a new "
                       "reconstruction?); a pinned frame needs the same ones")
    sha = hashlib.sha256(where.read_bytes()).hexdigest()
    pinned = _Pinned(M.copy(), {raw.names[i]: known[raw.names[i]].c2w.copy() for i in shared}, old.points,
                     _FRAME_TOL * s * diameter, {"scene_sha256": sha, "shared_photos": len(shared)})
    return _Norm(s, R, c0, f"the frame of scene {sha[:12]}: {old.up_method}", mode, diameter, pinned)


def split_views(names: list[str], recipe: Recipe, source: Path,
                model_file: str) -> tuple[list[str], str, list[str]]:
    """Each image's split, how it was chosen, and the eval views off the capture path (the
    procedural town's ``eval_offpath``: scored apart from the interleaved ones)."""
    eval_names = list(recipe.eval_names)
    how = "recipe eval_names"
    offpath: list[str] = []
    if not eval_names and (source / "synth.json").is_file():
        meta = read_json(source / "synth.json", "synth.json")
        for key in ("eval_names", "eval_images", "eval"):
            v = meta.get(key) if isinstance(meta, dict) else None
            if isinstance(v, list) and all(isinstance(x, str) for x in v):
                eval_names, how = v, f"synth.json {key}"
                break
        v = meta.get("eval_offpath") if isinstance(meta, dict) else None
        if v is not None:
            if not (isinstance(v, list) and all(isinstance(x, str) and x in eval_names for x in v)):
                raise BadInput(f"{source / 'synth.json'}: eval_offpath: expected a list of names from "
                               "its eval list")
            offpath = list(v)
    if eval_names:
        known = set(names)
        missing = [x for x in eval_names if x not in known]
        if missing:
            raise BadInput(f"eval_names: image {missing[0]!r} is not in {model_file}")
        ev = set(eval_names)
        split = ["eval" if x in ev else "train" for x in names]
    elif recipe.eval_every > 0:
        split = ["eval" if i % recipe.eval_every == 0 else "train" for i in range(len(names))]
        how = f"every {recipe.eval_every}th image in name order"
    else:
        split, how = ["train"] * len(names), "none held out"
    if "train" not in split:
        raise BadInput(f"eval split: all {len(names)} images are eval ({how}); expected some training images")
    return split, how, offpath


# ---------------------------------------------------------------------------------------------
# stage


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None) -> dict:
    """Read, validate and normalize ``inputs["source"]`` (in the frame of ``inputs["frame"]``, an
    earlier scene, when given); write the scene artifact into ``out``."""
    check_inputs(inputs, "ingest", ["source"], optional=["frame"])
    if recipe.frame_from is not None and "frame" not in inputs:
        raise BadInput(f"frame_from: {recipe.frame_from} names a run, which the orchestrator turns into "
                       "the input frame; standalone, pass that run's scene folder (--frame DIR)")
    source = Path(inputs["source"])
    raw = read_source(source, recipe)
    shas, depths = validate(raw, recipe, source)
    split, split_how, offpath = split_views(raw.names, recipe, source, raw.model_file)
    norm = normalize(raw, recipe, inputs.get("frame"))
    Rw = np.einsum("ij,njk->nik", norm.R, raw.R)
    Cw = norm.points(raw.C)
    Pw = norm.points(raw.points) if norm.pinned is None else norm.pinned.snap(norm.points(raw.points))
    q = recipe.robust_quantile
    bounds = {"min": np.quantile(Pw, q, axis=0).tolist(), "max": np.quantile(Pw, 1 - q, axis=0).tolist()}
    n_downscaled = 0
    with staged(Path(out)) as tmp:
        cams = []
        for i, name in enumerate(raw.names):
            w0, h0 = int(raw.sizes[i, 0]), int(raw.sizes[i, 1])
            w, h = fit_size(w0, h0, recipe.max_image_size)
            rel, sha = f"images/{name}", shas[i]
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            if (w, h) == (w0, h0):
                shutil.copyfile(raw.image_paths[i], tmp / rel)
            else:
                rel = downscale_image(raw.image_paths[i], tmp, rel, w, h)
                sha = _validate_image(tmp / rel)
                n_downscaled += 1
            drel = None
            if depths[i] is not None:
                drel = f"depth/{Path(name).with_suffix('.npy').as_posix()}"
                (tmp / drel).parent.mkdir(parents=True, exist_ok=True)
                d = np.load(depths[i], allow_pickle=False).astype(np.float64) * norm.s
                np.save(tmp / drel, nearest_resize(d, w, h).astype(np.float32))
            sx, sy = w / w0, h / h0
            fx, fy, cx, cy = (float(v) * f for v, f in zip(raw.intr[i], (sx, sy, sx, sy)))
            c2w = np.hstack([Rw[i], Cw[i][:, None]])
            if norm.pinned is not None and name in norm.pinned.c2w:
                c2w = norm.pinned.c2w[name]  # a photo of the pinned frame keeps its pose bit for bit
            cams.append(Camera(name=name, width=w, height=h, fx=fx, fy=fy, cx=cx, cy=cy, c2w=c2w,
                               split=split[i], image=rel, sha256=sha, depth=drel, root=tmp))
        # the recipe as its key sees it: frame_from only says where the input frame came from
        meta = {"source": {"format": raw.kind, "model": os.path.relpath(raw.model_file, source),
                           "unregistered_images": raw.unregistered},
                "scale": {"mode": norm.scale_mode, "factor": norm.s,
                          "footprint_diameter_source": norm.diameter_source},
                "split": split_how, "recipe": key_dict(recipe)}
        if offpath:  # only then: other scenes' scene.json stays byte-identical
            meta["eval_offpath"] = offpath
        if norm.pinned is not None:  # likewise
            meta["frame"] = norm.pinned.record
        scene = Scene(cams, Pw, raw.rgb, norm.matrix(), norm.up_method, bounds, 0.0, meta, tmp)
        scene.save(tmp)
    n_eval = split.count("eval")
    return {"n_cameras": len(cams), "n_train": len(cams) - n_eval, "n_eval": n_eval,
            "n_points": int(len(Pw)), "n_depth": sum(d is not None for d in depths),
            "unregistered_images": raw.unregistered, "scale": norm.s, "up_method": norm.up_method,
            "source_format": raw.kind, "downscaled_images": n_downscaled}


# ---------------------------------------------------------------------------------------------
# CLI


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m workers.ingest", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Ingest a COLMAP model or transforms.json plus images into a normalized scene.",
        epilog="recipe keys:\n" + describe(Recipe, "  "))
    ap.add_argument("--source", required=True, help="source folder (COLMAP model or transforms.json, images/)")
    ap.add_argument("--out", required=True, help="output folder (created; must be empty)")
    ap.add_argument("--frame", help="an earlier scene folder whose world frame to keep (the photos it shares "
                                    "with the source must have the same poses there)")
    add_recipe_args(ap)
    ap.add_argument("--summary", action="store_true", help="print the scene summary after the run")
    args = ap.parse_args(argv)
    inputs = {"source": Path(args.source), **({"frame": Path(args.frame)} if args.frame else {})}
    rc = cli_result(lambda: run(load_recipe(Recipe, args.recipe, args.set, "ingest"), inputs, Path(args.out)))
    if rc == 0 and args.summary:
        print(summary(args.out))
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
