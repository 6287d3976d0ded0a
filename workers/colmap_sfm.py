"""pycolmap's structure from motion as the stages drive it: ``workers.synth`` (``sfm: true``, the
rendered views with their known intrinsics) and ``workers.sfm`` (a folder of photos).

One pipeline (:func:`reconstruct`), all on the CPU: SIFT features (Lowe, "Distinctive Image Features
from Scale-Invariant Keypoints", IJCV 2004), matching of the pairs that :func:`pairs` names
(exhaustive, or sequential in name order), geometric verification, and COLMAP's incremental mapping
(Schönberger and Frahm, "Structure-from-Motion Revisited", CVPR 2016). Each :class:`CameraGroup` is
extracted on its own, so its images share one camera (intrinsics estimated together).

Determinism: SIFT with several threads writes the images to the database in the order they finish,
so their ids (and with them the pairs' order, the mapper's choices and the model's bytes) would
change from run to run; :func:`canonical_image_ids` renumbers them by name within each group before
matching. Matching with several threads is deterministic (each pair is its own job, RANSAC seeded);
the mapper runs on ``mapper_threads`` (1: deterministic; bundle adjustment on more threads is not).

OpenImageIO is imported before pycolmap (the other order breaks PNG I/O), and pycolmap only inside
the functions: its glog handler would turn a worker's normal SIGTERM into a stack trace
(workers/ingest.py).
"""

from __future__ import annotations

import OpenImageIO as oiio  # noqa: F401  (must be imported before pycolmap: PNG I/O crashes otherwise)

import contextlib
import shutil
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np


@dataclass(frozen=True)
class CameraGroup:
    """Images that share one camera: ``model`` a COLMAP camera model name, ``params`` its
    parameters as COLMAP spells them (``"f, cx, cy"``), or empty for COLMAP's own prior
    (``Settings.default_focal_factor`` x the image's longer side, the principal point at the centre)."""

    names: tuple[str, ...]
    model: str
    params: str = ""


@dataclass(frozen=True)
class Thresholds:
    """How much evidence the pipeline asks for: SIFT's detector and the mapper's minimum matches,
    inliers and angles."""

    max_num_features: int
    peak_threshold: float
    min_num_matches: int
    init_min_num_inliers: int
    init_min_tri_angle: float
    abs_pose_min_num_inliers: int
    abs_pose_min_inlier_ratio: float


#: COLMAP's own defaults, made for photos of a megapixel or more.
COLMAP = Thresholds(max_num_features=8192, peak_threshold=0.02 / 3, min_num_matches=15, init_min_num_inliers=100,
                    init_min_tri_angle=16.0, abs_pose_min_num_inliers=30, abs_pose_min_inlier_ratio=0.25)
#: Small images (the procedural city at 160x120) give few features: a lower detector threshold and
#: thinner evidence; with COLMAP's defaults the synth city's 24 views split into many small models.
SMALL_IMAGES = Thresholds(max_num_features=4096, peak_threshold=0.004, min_num_matches=10, init_min_num_inliers=30,
                          init_min_tri_angle=4.0, abs_pose_min_num_inliers=12, abs_pose_min_inlier_ratio=0.1)


@dataclass(frozen=True)
class Settings:
    """How :func:`reconstruct` runs. ``matching``: ``exhaustive`` (every pair) or ``sequential``
    (each image with the ``overlap`` next ones in name order, and with quadratic overlap the ones
    2^k further); ``refine_intrinsics`` false keeps the given intrinsics in bundle adjustment;
    ``multiple_models``: after the first model stalls, start another from the images left."""

    thresholds: Thresholds = COLMAP
    matching: str = "exhaustive"
    overlap: int = 10
    quadratic_overlap: bool = True
    refine_intrinsics: bool = True
    multiple_models: bool = True
    min_model_size: int = 3
    default_focal_factor: float = 1.2
    max_image_size: int = 3200
    seed: int = 0
    threads: int = 1         # SIFT extraction and matching
    mapper_threads: int = 1  # incremental mapping (1: deterministic)


class SfmFailed(RuntimeError):
    """pycolmap raised (from C++); the message is its first line."""


@contextlib.contextmanager
def quiet_logs() -> Iterator[None]:
    """COLMAP's INFO lines (hundreds per run) off while the block runs."""
    import pycolmap

    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def canonical_image_ids(db: Path) -> None:
    """Renumber the images of a fresh feature database (no matches yet) by name within each camera:
    a camera's images keep their set of ids, the smallest id going to the first name. Each image's
    keypoints and descriptors move with it; its trivial frame (id = image id, one per image, the
    camera's rig) stays, since the camera is the same; there are no pose priors (the PNGs carry no
    GPS). COLMAP's schema (>= 3.12: rigs and frames); tests/test_sfm.py checks that two runs with
    SIFT on several threads give the same bytes."""
    con = sqlite3.connect(str(db))
    try:
        rows = con.execute("SELECT image_id, name, camera_id FROM images").fetchall()
        by_camera: dict[int, list[tuple[int, str]]] = {}
        for image_id, name, camera_id in rows:
            by_camera.setdefault(camera_id, []).append((image_id, name))
        moves = {}
        for items in by_camera.values():
            for old, new in zip((i for i, _ in sorted(items, key=lambda x: x[1])), sorted(i for i, _ in items)):
                if old != new:
                    moves[old] = new
        if not moves:
            return
        shift = 1 << 30  # two steps, so that no id is ever taken twice (ids are unique keys)
        with con:
            for table in ("images", "keypoints", "descriptors"):
                con.executemany(f"UPDATE {table} SET image_id = ? WHERE image_id = ?",
                                [(new + shift, old) for old, new in moves.items()])
                con.execute(f"UPDATE {table} SET image_id = image_id - ? WHERE image_id >= ?", (shift, shift))
    finally:
        con.close()


def _extraction(s: Settings):
    import pycolmap

    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = s.threads
    ext.use_gpu = False
    ext.max_image_size = s.max_image_size
    ext.sift.max_num_features = s.thresholds.max_num_features
    ext.sift.peak_threshold = s.thresholds.peak_threshold
    return ext


def mapper_options(s: Settings):
    """The ``pycolmap.IncrementalPipelineOptions`` of :func:`reconstruct`."""
    import pycolmap

    t = s.thresholds
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = s.mapper_threads
    opts.random_seed = s.seed
    opts.multiple_models = s.multiple_models
    opts.min_model_size = s.min_model_size
    if not s.refine_intrinsics:
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
    opts.min_num_matches = t.min_num_matches
    opts.mapper.init_min_num_inliers = t.init_min_num_inliers
    opts.mapper.init_min_tri_angle = t.init_min_tri_angle
    opts.mapper.abs_pose_min_num_inliers = t.abs_pose_min_num_inliers
    opts.mapper.abs_pose_min_inlier_ratio = t.abs_pose_min_inlier_ratio
    return opts


def n_pairs(n: int, s: Settings) -> int:
    """How many image pairs the matching of ``n`` images looks at."""
    if s.matching == "exhaustive":
        return n * (n - 1) // 2
    ahead = set(range(1, s.overlap + 1))  # image i with i + d for each d ahead that exists
    if s.quadratic_overlap:
        ahead |= {1 << k for k in range(s.overlap)}
    return sum(max(0, n - d) for d in ahead)


def reconstruct(image_dir: Path, groups: list[CameraGroup], work: Path, s: Settings,
                times: dict[str, float] | None = None) -> list:
    """Run the pipeline on the images of ``groups`` (names relative to ``image_dir``) in the empty
    folder ``work``; returns every model pycolmap built (``pycolmap.Reconstruction``), the one with
    the most registered images first (ties: the one whose first image name comes first).
    ``SfmFailed`` when pycolmap raises. ``times`` gets the wall and process CPU seconds of each
    phase: ``extract_s``, ``match_s``, ``map_s`` and ``extract_cpu_s``, ``match_cpu_s``, ``map_cpu_s``."""
    import pycolmap

    db = work / "database.db"
    pycolmap.set_random_seed(s.seed)
    times = {} if times is None else times
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        with quiet_logs():
            for g in groups:
                reader = pycolmap.ImageReaderOptions()
                reader.camera_model = g.model
                reader.camera_params = g.params
                reader.default_focal_length_factor = s.default_focal_factor
                pycolmap.extract_features(db, image_dir, image_names=list(g.names),
                                          camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                          extraction_options=_extraction(s), device=pycolmap.Device.cpu)
            canonical_image_ids(db)
            t1, c1 = time.perf_counter(), time.process_time()
            times.update(extract_s=t1 - t0, extract_cpu_s=c1 - c0)
            match = pycolmap.FeatureMatchingOptions()
            match.num_threads = s.threads
            match.use_gpu = False
            verify = pycolmap.TwoViewGeometryOptions()
            verify.ransac.random_seed = s.seed
            if s.matching == "exhaustive":
                pycolmap.match_exhaustive(db, matching_options=match, verification_options=verify,
                                          device=pycolmap.Device.cpu)
            else:
                pairing = pycolmap.SequentialPairingOptions()
                pairing.overlap = s.overlap
                pairing.quadratic_overlap = s.quadratic_overlap
                pairing.loop_detection = False  # needs a vocabulary tree file (docs/design.md §2.5)
                pycolmap.match_sequential(db, matching_options=match, pairing_options=pairing,
                                          verification_options=verify, device=pycolmap.Device.cpu)
            t2, c2 = time.perf_counter(), time.process_time()
            times.update(match_s=t2 - t1, match_cpu_s=c2 - c1)
            (work / "sfm").mkdir()
            maps = pycolmap.incremental_mapping(db, image_dir, work / "sfm", options=mapper_options(s))
            times.update(map_s=time.perf_counter() - t2, map_cpu_s=time.process_time() - c2)
    except Exception as e:  # pycolmap raises RuntimeError/ValueError from C++
        raise SfmFailed(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    recs = list(maps.values())
    return sorted(recs, key=lambda r: (-r.num_reg_images(), min((im.name for im in registered(r)), default="")))


def registered(rec) -> list:
    """The images of a model that have a pose, in name order."""
    return sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)


def registered_c2w(rec) -> dict[str, np.ndarray]:
    """Image name -> 3x4 camera-to-world matrix (OpenCV axes) of every registered image."""
    return {im.name: np.asarray(im.cam_from_world().inverse().matrix(), np.float64) for im in registered(rec)}


def verified_pairs(work: Path) -> int:
    """Image pairs that passed geometric verification in :func:`reconstruct`'s database."""
    con = sqlite3.connect(str(work / "database.db"))
    try:
        return int(con.execute("SELECT COUNT(*) FROM two_view_geometries WHERE rows > 0").fetchone()[0])
    finally:
        con.close()


def mean_features(work: Path) -> float:
    """SIFT features per image in :func:`reconstruct`'s database."""
    con = sqlite3.connect(str(work / "database.db"))
    try:
        return float(con.execute("SELECT AVG(rows) FROM keypoints").fetchone()[0] or 0.0)
    finally:
        con.close()


def undistort(rec, image_dir: Path, out: Path, work: Path, threads: int = 1) -> None:
    """COLMAP's image undistorter: ``out/images/`` (the registered images resampled to pinhole
    cameras, without blank pixels) and ``out/sparse/0/`` (the model with PINHOLE cameras, binary)."""
    import pycolmap

    model, dest = work / "undistort_in", work / "undistort_out"
    model.mkdir()
    rec.write_binary(str(model))
    try:
        with quiet_logs():
            pycolmap.undistort_images(dest, model, image_dir, num_threads=threads)
    except Exception as e:  # noqa: BLE001 - from C++
        raise SfmFailed(str(e).splitlines()[0] if str(e) else type(e).__name__) from None
    (out / "sparse").mkdir(parents=True, exist_ok=True)
    shutil.move(dest / "images", out / "images")
    shutil.move(dest / "sparse", out / "sparse" / "0")
