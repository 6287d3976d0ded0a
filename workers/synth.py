"""The procedural scenes: ground-truth datasets the whole pipeline can be tested on.

``run(recipe, {}, out)`` builds a scene from ``recipe.seed`` in one of two makes (``style``):

- ``city`` (default, the toycity): non-repeating textured ground with an irregular grid of roads,
  sidewalks and plazas; buildings scattered off the roads with window facades, roofs and setback
  towers, some of them glossy; trees; sky.
- ``town``: a ``town.grid`` x ``town.grid`` lattice of box buildings on a ``town.pitch_m`` pitch with
  straight streets between, high-contrast facades (dark glass in a bright wall, one row of windows
  per ``town.floor_m`` floor), multi-octave noise on roofs and ground, trees between the buildings,
  some glossy roofs; eval-only views off the capture path (``town.offpath_*``); SfM-like sparse
  points (few, only on textured pixels); the COLMAP model shifted by a georeference offset
  (``town.offset_m``), as a UTM-referenced export would be.

The town is a preset by composition: its layout lives in the ``town`` sub-recipe (every field with
a town default), used only when ``style`` is ``town``; the top-level layout fields (``extent_m``,
``n_buildings``, ``height_range_m``, ``footprint_m``, ``tower_fraction``, ``n_trees``,
``glossy_fraction``, ``points_per_image``) are the city's and the town ignores them. So
``style: town`` alone gives the town, a config's explicit ``town.*`` keys win over its defaults,
and the shared keys (image size, camera, capture, sun, eval_every, COLMAP format, sfm) mean the
same for both. A city recipe's output is byte-identical to what it was before the town existed
(its ``synth.json`` leaves out ``style`` and ``town``).

It flies a circular aerial capture at several altitudes around the scene (optionally adds
street-level views, and for the town the off-path eval views after all others), ray-casts every
view exactly (vectorized numpy: ground plane, yawed boxes, ellipsoids, nearest hit, sun shadows,
Blinn-Phong highlights) and writes

- ``images/NNNN.png``: sRGB 8-bit RGB through OpenImageIO,
- ``depth/NNNN.npy``: float32 z-depth along the optical axis of each pixel centre, inf for sky,
- ``sparse/``: a COLMAP model through pycolmap (PINHOLE camera, true ``cam_from_world`` poses and
  points3D sampled from the depth maps with multi-view tracks; binary by default, text on request)
  or, with ``sfm``, the model that pycolmap's own SfM estimates from the rendered images; for the
  town in coordinates shifted by ``town.offset_m`` (float64),
- ``synth.json``: the recipe, the camera, every view's true ``c2w`` (never shifted), kind and
  split, the eval names (``eval``: every held-out view, off-path ones included, so a reader of
  ``eval`` never trains on them) and, for the town, ``eval_offpath`` (the off-path subset of
  ``eval``) and ``world_from_source`` (the 4x4 that takes the shifted model back to the true frame).

Visits back (``revisit`` > 0, docs/design.md §2.6): the city changes and is photographed again.
Visit k finds one more building changed, the one nearest a hashed point of the middle of the
scene (:func:`revisit_building`): raised by ``REVISIT_RAISE`` (a tower with it) and given the
wall and roof colours of its palette farthest from its own and a new window pattern
(:func:`changed_city`). The photos of the earlier visits are kept as they were taken, byte for byte
(their images, depth maps and poses; a second visit does not reshoot the city), and visit k appends
``revisit_views`` photos of its building, rendered in the city as it then stands, from a ring around
it at moderate altitude (:func:`revisit_cameras`). So the dataset holds stale photos of the changed
building, as new photos of one street beside an old capture do. Held out: the earlier photos as
before (``eval_every`` on their indices), and every ``REVISIT_EVAL_EVERY``-th new photo of each visit
(the 0th, 4th, ...; none when ``eval_every`` is 0). Sparse points are seeded in every capture view,
the new ones included (after the earlier ones, which keep their coordinates). ``synth.json`` gets
``revisit``: per visit the building, its height before and after, its new photos, their held-out
ones, and the earlier photos that see the building (``stale``: a pixel-centre ray hits it as it was
photographed or as it now stands); each new photo's entry in ``images`` has ``kind: revisit`` and
its ``visit``. With ``revisit: 0`` the output is byte-identical to the one before revisits existed.

Frames: world z up, metres, origin at the centre of the scene footprint, ground at z = 0; cameras
OpenCV (x right, y down, z forward), pixel centres at +0.5.
"""

from __future__ import annotations

import OpenImageIO as oiio  # noqa: F401  (must be imported before pycolmap: PNG I/O crashes otherwise)

import argparse
import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from workers.common import (BadInput, add_recipe_args, cli_result, describe, doc, empty_output, load_recipe, to_dict,
                            write_json)

STAGE = "synth"
VERSION = 1
FORMAT = "cityweb.synth/1"


# --------------------------------------------------------------------------------------- recipe


@dataclass(frozen=True)
class Capture:
    """Where the cameras are."""

    circles: int = doc("number of aerial circles around the city centre", 3)
    images_per_circle: int = doc("views per aerial circle (evenly spaced in azimuth, jittered)", 16)
    altitude_m: tuple[float, float] = doc(
        "altitude above the ground of the lowest and of the highest circle (circles evenly spaced "
        "between; one circle uses the first)", (60.0, 110.0))
    radius_m: tuple[float, float] = doc(
        "horizontal radius of the lowest and of the highest circle", (140.0, 100.0))
    jitter_m: float = doc("uniform random offset of each camera position, per axis, metres", 4.0)
    look_jitter_m: float = doc("uniform random offset of each look-at point around the centre", 10.0)
    roll_jitter_deg: float = doc("uniform random camera roll, degrees", 1.5)
    street_views: int = doc("street-level views on the roads, appended after the aerial views", 0)
    street_height_m: float = doc("height of the street-level cameras above the ground", 1.7)


@dataclass(frozen=True)
class Town:
    """The town's layout (used when style is 'town'; see the module docstring)."""

    grid: int = doc("buildings per side of the square lattice", 7)
    pitch_m: float = doc("distance between neighbouring building centres, metres; the streets run "
                         "midway between, so the town's side is grid * pitch_m", 28.0)
    street_m: float = doc("asphalt width of the streets, metres (2 m sidewalks beside it)", 7.0)
    footprint_m: tuple[float, float] = doc(
        "building side range, metres (each side drawn on its own; at most pitch_m - street_m, so "
        "buildings stay off the asphalt)", (12.0, 19.0))
    height_range_m: tuple[float, float] = doc("building height range, metres", (8.0, 60.0))
    floor_m: float = doc("floor height, metres: one row of windows per floor (+-5 % per building)",
                         3.5)
    n_trees: int = doc("number of trees, between the buildings off the asphalt", 40)
    glossy_fraction: float = doc("fraction of buildings with glossy roofs (and windows)", 0.3)
    points_per_image: int = doc(
        "sparse points seeded in each capture view (off-path views only observe them), SfM-like: "
        "few, and only on textured pixels", 60)
    texture_fraction: float = doc(
        "points are seeded only on this most textured fraction of the surface pixels in each cell of "
        "a 10 x 10 grid over a view (by the smaller eigenvalue of the local structure tensor, where "
        "a feature detector fires)", 0.25)
    offset_m: tuple[float, float, float] = doc(
        "georeference offset added to every coordinate of the COLMAP model (a UTM-like export); "
        "synth.json stays in the true frame", (500000.0, 4000000.0, 0.0))
    offpath_views: int = doc(
        "eval-only views off the capture path, appended after all others, looking at the centre", 8)
    offpath_radius_m: float = doc("horizontal radius of the off-path views", 60.0)
    offpath_altitude_m: float = doc("altitude above the ground of the off-path views", 45.0)


@dataclass(frozen=True)
class Appearance:
    """Each photo's own exposure and white balance, as an auto-exposure camera takes them over a
    capture: the photo's linear radiance times ``2^e`` (e uniform in +-``exposure_stops``) and a
    per-channel gain uniform in 1 +- ``white_balance``, before the sRGB encoding. The draws of every
    photo are in synth.json (``images[i].exposure_stops``, ``.white_balance``)."""

    exposure_stops: float = doc("half-range of each photo's exposure offset, stops (0: none)", 0.0)
    white_balance: float = doc("half-range of each photo's per-channel gain around 1 (0: none)", 0.0)
    seed: int = doc("seed of the per-photo draws", 0)

    @property
    def on(self) -> bool:
        return self.exposure_stops > 0 or self.white_balance > 0


#: the new photos' default elevation (docs/design.md §2.6), left out of synth.json as before it existed
REVISIT_ELEVATION = 35.0


@dataclass(frozen=True)
class Recipe:
    """The procedural scene and its capture (defaults: the 'toycity' demo scene)."""

    seed: int = doc("random seed: the same seed gives byte-identical output", 0)
    style: Literal["city", "town"] = doc(
        "make of the scene: 'city' (the toycity: irregular roads, scattered buildings; the layout "
        "keys below) or 'town' (a grid of box buildings; its layout is the town section)", "city")
    extent_m: float = doc("side of the square city footprint, metres (the ground plane is infinite)",
                          200.0)
    n_buildings: int = doc("number of buildings (placed without overlap off roads and plazas)", 24)
    height_range_m: tuple[float, float] = doc("building height range, metres", (8.0, 60.0))
    footprint_m: tuple[float, float] = doc("building footprint side range, metres", (10.0, 28.0))
    tower_fraction: float = doc("fraction of buildings with a setback tower on their roof", 0.3)
    n_trees: int = doc("number of trees (ellipsoid crowns on box trunks)", 60)
    glossy_fraction: float = doc(
        "fraction of buildings with glossy roofs and windows (Blinn-Phong highlight of the sun)", 0.4)
    width: int = doc("image width, pixels", 160)
    height: int = doc("image height, pixels", 120)
    fov_deg: float = doc("horizontal field of view, degrees", 60.0)
    supersample: int = doc("anti-aliasing: supersample x supersample rays per pixel for RGB "
                           "(depth is always the pixel-centre ray)", 2)
    shadows: bool = doc("cast sun shadows", True)
    sun_azimuth_deg: float = doc("sun azimuth, degrees counter-clockwise from +x", 35.0)
    sun_elevation_deg: float = doc("sun elevation above the horizon, degrees", 42.0)
    capture: Capture = doc("camera placement", default_factory=Capture)
    town: Town = doc("the town's layout, used when style is 'town' (the city keys above are then "
                     "unused)", default_factory=Town)
    eval_every: int = doc("hold out every N-th view (index % N == 0) for evaluation; 0: none", 8)
    points_per_image: int = doc(
        "sparse points sampled from each view's depth map into points3D (with their tracks in "
        "every view that sees them)", 96)
    colmap_format: Literal["binary", "text"] = doc("format of the COLMAP model in sparse/", "binary")
    sfm: bool = doc("estimate the poses with pycolmap's SfM (SIFT, exhaustive matching, "
                    "incremental mapping) and write that model instead of the true one", False)
    appearance: Appearance = doc("per-photo exposure and white-balance variation (none by default)",
                                 default_factory=Appearance)
    sfm_align: bool = doc("with sfm: transform the estimated model onto the true frame (similarity "
                          "fit of camera centres) before writing it", True)
    revisit: int = doc(
        "visits back to the city after the first (0: the first visit only): each changes one more "
        "building (raised, re-coloured) and adds revisit_views new photos of it; the earlier photos "
        "are kept byte for byte (see the module docstring)", 0)
    revisit_views: int = doc("new photos per visit back, on a ring around its changed building", 8)
    revisit_elevation: float = doc("elevation of those photos above the building's mid-height, in degrees: "
                                   "at 35 they see the district behind it to the horizon's edge, steeper "
                                   "ones less of it", REVISIT_ELEVATION)

    @property
    def n_images(self) -> int:
        c = self.capture
        return (c.circles * c.images_per_circle + c.street_views + self.n_offpath
                + self.revisit * self.revisit_views)

    @property
    def n_offpath(self) -> int:
        return self.town.offpath_views if self.style == "town" else 0

    def validate(self) -> None:
        c = self.capture

        def need(ok: bool, key: str, what: str, value: Any) -> None:
            if not ok:
                raise BadInput(f"{key}: expected {what}, got {value!r}")

        need(self.seed >= 0, "seed", "an integer >= 0", self.seed)
        need(self.extent_m > 0, "extent_m", "a positive city side in metres", self.extent_m)
        need(self.n_buildings >= 0, "n_buildings", "a count >= 0", self.n_buildings)
        lo, hi = self.height_range_m
        need(0 < lo <= hi, "height_range_m", "[low, high] with 0 < low <= high", list(self.height_range_m))
        lo, hi = self.footprint_m
        need(0 < lo <= hi <= self.extent_m / 2, "footprint_m",
             f"[low, high] with 0 < low <= high <= extent_m / 2 = {self.extent_m / 2:g}",
             list(self.footprint_m))
        need(0 <= self.tower_fraction <= 1, "tower_fraction", "a fraction in [0, 1]", self.tower_fraction)
        need(self.n_trees >= 0, "n_trees", "a count >= 0", self.n_trees)
        need(0 <= self.glossy_fraction <= 1, "glossy_fraction", "a fraction in [0, 1]",
             self.glossy_fraction)
        need(self.width >= 8, "width", "an image width >= 8 pixels", self.width)
        need(self.height >= 8, "height", "an image height >= 8 pixels", self.height)
        need(1 <= self.fov_deg <= 170, "fov_deg", "a field of view in [1, 170] degrees", self.fov_deg)
        need(1 <= self.supersample <= 4, "supersample", "an integer in [1, 4]", self.supersample)
        need(0 < self.sun_elevation_deg <= 90, "sun_elevation_deg", "an elevation in (0, 90]",
             self.sun_elevation_deg)
        need(c.circles >= 0, "capture.circles", "a count >= 0", c.circles)
        need(c.images_per_circle >= 0, "capture.images_per_circle", "a count >= 0", c.images_per_circle)
        need(c.street_views >= 0, "capture.street_views", "a count >= 0", c.street_views)
        need(self.n_images - self.n_offpath >= 1, "capture",
             "at least one view (circles * images_per_circle + street_views)", self.n_images)
        need(min(c.altitude_m) > 0, "capture.altitude_m", "positive altitudes", list(c.altitude_m))
        need(min(c.radius_m) >= 0, "capture.radius_m", "radii >= 0", list(c.radius_m))
        for key in ("jitter_m", "look_jitter_m", "roll_jitter_deg"):
            need(getattr(c, key) >= 0, f"capture.{key}", "a value >= 0", getattr(c, key))
        need(c.street_height_m > 0, "capture.street_height_m", "a positive height", c.street_height_m)
        need(self.eval_every >= 0, "eval_every", "an integer >= 0 (0: no held-out views)",
             self.eval_every)
        need(self.eval_every != 1, "eval_every",
             "not 1 (that holds out every view and leaves none to train on)", self.eval_every)
        need(self.points_per_image >= 0, "points_per_image", "a count >= 0", self.points_per_image)
        if self.sfm:
            need(self.n_images >= 3, "capture", "at least 3 views for sfm", self.n_images)
        a = self.appearance
        need(0 <= a.exposure_stops <= 4, "appearance.exposure_stops", "stops in [0, 4]", a.exposure_stops)
        need(0 <= a.white_balance < 0.5, "appearance.white_balance", "a fraction in [0, 0.5)", a.white_balance)
        need(a.seed >= 0, "appearance.seed", "an integer >= 0", a.seed)
        need(self.revisit >= 0, "revisit", "a number of visits back >= 0", self.revisit)
        need(self.revisit_views >= 1, "revisit_views", "a count >= 1", self.revisit_views)
        need(10 <= self.revisit_elevation <= 85, "revisit_elevation", "degrees in [10, 85]", self.revisit_elevation)
        n_buildings = self.town.grid ** 2 if self.style == "town" else self.n_buildings
        need(self.revisit <= n_buildings, "revisit",
             f"at most the number of buildings ({n_buildings}): each visit back changes one more", self.revisit)
        self._validate_town(need)

    def _validate_town(self, need) -> None:
        t = self.town
        need(t.grid >= 1, "town.grid", "a count >= 1", t.grid)
        need(t.pitch_m > 0, "town.pitch_m", "a positive pitch in metres", t.pitch_m)
        need(0 <= t.street_m < t.pitch_m, "town.street_m", f"a width in [0, pitch_m = {t.pitch_m:g})",
             t.street_m)
        lo, hi = t.footprint_m
        room = t.pitch_m - t.street_m
        need(0 < lo <= hi <= room, "town.footprint_m",
             f"[low, high] with 0 < low <= high <= pitch_m - street_m = {room:g}", list(t.footprint_m))
        lo, hi = t.height_range_m
        need(0 < lo <= hi, "town.height_range_m", "[low, high] with 0 < low <= high",
             list(t.height_range_m))
        need(t.floor_m >= 1, "town.floor_m", "a floor height >= 1 metre", t.floor_m)
        need(t.n_trees >= 0, "town.n_trees", "a count >= 0", t.n_trees)
        need(0 <= t.glossy_fraction <= 1, "town.glossy_fraction", "a fraction in [0, 1]", t.glossy_fraction)
        need(t.points_per_image >= 0, "town.points_per_image", "a count >= 0", t.points_per_image)
        need(0 < t.texture_fraction <= 1, "town.texture_fraction", "a fraction in (0, 1]",
             t.texture_fraction)
        need(t.offpath_views >= 0, "town.offpath_views", "a count >= 0", t.offpath_views)
        need(t.offpath_radius_m >= 0, "town.offpath_radius_m", "a radius >= 0", t.offpath_radius_m)
        need(t.offpath_altitude_m > 0, "town.offpath_altitude_m", "a positive altitude",
             t.offpath_altitude_m)


# ----------------------------------------------------------------------------------- hashing, noise


def _mix(h: np.ndarray) -> np.ndarray:
    """lowbias32 integer finaliser (uint32 in, uint32 out)."""
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x7FEB352D)
    h = h ^ (h >> np.uint32(15))
    h = h * np.uint32(0x846CA68B)
    return h ^ (h >> np.uint32(16))


_PRIMES = (0x8DA6B343, 0xD8163841, 0xCB1AB31F, 0x9E3779B1, 0x85EBCA77)


def hash_u32(seed: int, *ints: Any) -> np.ndarray:
    """A well-mixed uint32 per element of the broadcast integer arrays (no period below 2**32)."""
    with np.errstate(over="ignore"):
        h = np.atleast_1d(np.asarray((seed * 0x9E3779B9 + 0x632BE5AB) & 0xFFFFFFFF, dtype=np.uint32))
        for k, a in enumerate(ints):
            a = (np.atleast_1d(np.asarray(a)).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)
            h = _mix(h ^ (a * np.uint32(_PRIMES[k % len(_PRIMES)])))
        return h


def hash01(seed: int, *ints: Any) -> np.ndarray:
    return hash_u32(seed, *ints).astype(np.float64) * (1.0 / 4294967296.0)


def _fade(t: np.ndarray) -> np.ndarray:
    return t * t * t * (t * (t * 6 - 15) + 10)


def value_noise2(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] on the integer lattice (hash-based, never repeats)."""
    fx, fy = np.floor(x), np.floor(y)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    u, v = _fade(x - fx), _fade(y - fy)
    a = hash01(seed, ix, iy)
    b = hash01(seed, ix + 1, iy)
    c = hash01(seed, ix, iy + 1)
    d = hash01(seed, ix + 1, iy + 1)
    return (a + (b - a) * u) + ((c + (d - c) * u) - (a + (b - a) * u)) * v


def value_noise3(x: np.ndarray, y: np.ndarray, z: np.ndarray, seed: int) -> np.ndarray:
    fx, fy, fz = np.floor(x), np.floor(y), np.floor(z)
    ix, iy, iz = fx.astype(np.int64), fy.astype(np.int64), fz.astype(np.int64)
    u, v, w = _fade(x - fx), _fade(y - fy), _fade(z - fz)
    out = 0.0
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                wgt = (u if dx else 1 - u) * (v if dy else 1 - v) * (w if dz else 1 - w)
                out = out + wgt * hash01(seed, ix + dx, iy + dy, iz + dz)
    return out


def fbm2(x: np.ndarray, y: np.ndarray, seed: int, scale: float, octaves: int,
         gain: float = 0.5) -> np.ndarray:
    """Multi-octave value noise, zero mean, roughly in [-1, 1]; wavelength of octave 0 = scale.

    Each octave is rotated and offset so that no lattice direction or spacing is shared.
    """
    total = np.zeros(np.broadcast(x, y).shape)
    amp, norm, f = 1.0, 0.0, 1.0 / scale
    for k in range(octaves):
        ang = 0.61 + 1.13 * k
        ca, sa = math.cos(ang), math.sin(ang)
        xr = (ca * x - sa * y) * f + 17.31 * k
        yr = (sa * x + ca * y) * f - 9.73 * k
        total = total + amp * (value_noise2(xr, yr, seed + 7919 * k) * 2 - 1)
        norm += amp
        amp *= gain
        f *= 2.07
    return total / norm


def fbm3(p: np.ndarray, seed: int, scale: float, octaves: int) -> np.ndarray:
    total = np.zeros(p.shape[:-1])
    amp, norm, f = 1.0, 0.0, 1.0 / scale
    for k in range(octaves):
        total = total + amp * (value_noise3(p[..., 0] * f + 3.1 * k, p[..., 1] * f - 5.7 * k,
                                            p[..., 2] * f + 1.9 * k, seed + 104729 * k) * 2 - 1)
        norm += amp
        amp *= 0.5
        f *= 2.11
    return total / norm


# ------------------------------------------------------------------------------------- the city


@dataclass
class City:
    """The scene as arrays. Boxes span [z0, z1] over a footprint yawed about z."""

    extent: float
    sun: np.ndarray                      # (3,) unit vector towards the sun
    roads: np.ndarray                    # (R, 5): px, py, ux, uy (unit direction), half width
    plazas: np.ndarray                   # (P, 3): cx, cy, radius
    box_c: np.ndarray                    # (B, 2) footprint centre
    box_cs: np.ndarray                   # (B, 2) cos, sin of yaw
    box_h: np.ndarray                    # (B, 2) half sizes in the box frame
    box_z: np.ndarray                    # (B, 2) z0, z1
    box_kind: np.ndarray                 # (B,) 0 building, 1 tower, 2 trunk
    box_owner: np.ndarray                # (B,) building index (kinds 0, 1) or tree index (2)
    ell_c: np.ndarray                    # (E, 3) crown centres
    ell_r: np.ndarray                    # (E, 3) crown radii
    bld: dict[str, np.ndarray]           # per-building appearance
    tree: dict[str, np.ndarray]          # per-tree appearance
    style: str = "city"                  # the recipe's style: picks the facade pattern

    @property
    def n_buildings(self) -> int:
        return int(len(self.bld["wall"]))

    def box_corners(self) -> np.ndarray:
        """(B, 8, 3) corners of every box."""
        sx = np.array([-1, 1, 1, -1, -1, 1, 1, -1], float)
        sy = np.array([-1, -1, 1, 1, -1, -1, 1, 1], float)
        lx = sx[None] * self.box_h[:, :1]
        ly = sy[None] * self.box_h[:, 1:]
        c, s = self.box_cs[:, :1], self.box_cs[:, 1:]
        x = self.box_c[:, :1] + c * lx - s * ly
        y = self.box_c[:, 1:] + s * lx + c * ly
        z = np.where(np.arange(8)[None] < 4, self.box_z[:, :1], self.box_z[:, 1:])
        return np.stack([x, y, z], -1)

    def ell_corners(self) -> np.ndarray:
        s = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], float)
        return self.ell_c[:, None] + s[None] * self.ell_r[:, None]

    def bounds(self) -> dict[str, list[float]]:
        zmax = float(max(self.box_z[:, 1].max(initial=0.0),
                         (self.ell_c[:, 2] + self.ell_r[:, 2]).max(initial=0.0)))
        e = self.extent / 2
        return {"min": [-e, -e, 0.0], "max": [e, e, zmax]}


def _rect_line_gap(c, cs, h, road) -> float:
    """Distance between a yawed rectangle and a road's centre line, minus the road half width."""
    px, py, ux, uy, hw = road
    nx, ny = -uy, ux
    dist = abs(nx * (c[0] - px) + ny * (c[1] - py))
    ax = (cs[0], cs[1])
    ay = (-cs[1], cs[0])
    support = h[0] * abs(nx * ax[0] + ny * ax[1]) + h[1] * abs(nx * ay[0] + ny * ay[1])
    return dist - support - hw


def _rects_overlap(c1, cs1, h1, c2, cs2, h2, margin: float) -> bool:
    """Separating-axis test of two yawed rectangles grown by margin."""
    axes = [(cs1[0], cs1[1]), (-cs1[1], cs1[0]), (cs2[0], cs2[1]), (-cs2[1], cs2[0])]
    d = (c2[0] - c1[0], c2[1] - c1[1])
    for ax in axes:
        r1 = (h1[0] + margin) * abs(ax[0] * cs1[0] + ax[1] * cs1[1]) + \
             (h1[1] + margin) * abs(-ax[0] * cs1[1] + ax[1] * cs1[0])
        r2 = h2[0] * abs(ax[0] * cs2[0] + ax[1] * cs2[1]) + h2[1] * abs(-ax[0] * cs2[1] + ax[1] * cs2[0])
        if abs(d[0] * ax[0] + d[1] * ax[1]) > r1 + r2:
            return False
    return True


def _rect_point_dist(c, cs, h, p) -> float:
    dx, dy = p[0] - c[0], p[1] - c[1]
    lx, ly = cs[0] * dx + cs[1] * dy, -cs[1] * dx + cs[0] * dy
    qx, qy = max(abs(lx) - h[0], 0.0), max(abs(ly) - h[1], 0.0)
    return math.hypot(qx, qy)


_WALLS = np.array([[0.62, 0.56, 0.47], [0.55, 0.55, 0.55], [0.50, 0.27, 0.20], [0.72, 0.70, 0.66],
                   [0.40, 0.45, 0.52], [0.60, 0.48, 0.35], [0.35, 0.35, 0.38], [0.66, 0.60, 0.52]])
_GLASS = np.array([[0.10, 0.16, 0.24], [0.06, 0.08, 0.10], [0.12, 0.20, 0.20], [0.20, 0.16, 0.12],
                   [0.14, 0.18, 0.28]])
_ROOFS = np.array([[0.32, 0.32, 0.31], [0.16, 0.16, 0.17], [0.24, 0.34, 0.16], [0.48, 0.26, 0.18],
                   [0.42, 0.40, 0.36]])
_GLOSSY_ROOFS = np.array([[0.30, 0.36, 0.42], [0.22, 0.38, 0.34], [0.45, 0.45, 0.47],
                          [0.42, 0.20, 0.16]])


def _sun(recipe: Recipe) -> np.ndarray:
    az, el = math.radians(recipe.sun_azimuth_deg), math.radians(recipe.sun_elevation_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def build_city(recipe: Recipe) -> City:
    """The scene geometry and appearance, a deterministic function of the recipe (the town's
    when its style is 'town')."""
    if recipe.style == "town":
        return build_town(recipe)
    rng = np.random.default_rng([recipe.seed, 1])
    E = recipe.extent_m
    half = E / 2
    sun = _sun(recipe)

    # Roads: an irregular grid of avenues plus one diagonal, all infinite lines.
    roads = []
    scale = E / 200.0
    for axis in (0, 1):
        pos = -half + rng.uniform(22, 40) * scale
        while pos < half - 15 * scale:
            hw = rng.uniform(2.5, 5.0) * max(scale, 0.25)
            if axis == 0:
                roads.append((pos, 0.0, 0.0, 1.0, hw))
            else:
                roads.append((0.0, pos, 1.0, 0.0, hw))
            pos += rng.uniform(45, 80) * scale
    ang = rng.uniform(0.5, 1.1) * (1 if rng.random() < 0.5 else -1)
    roads.append((rng.uniform(-0.2, 0.2) * E, rng.uniform(-0.2, 0.2) * E, math.cos(ang), math.sin(ang),
                  rng.uniform(3.0, 4.5) * max(scale, 0.25)))
    roads = np.array(roads, float).reshape(-1, 5)
    plazas = []
    for _ in range(2):
        plazas.append((rng.uniform(-0.35, 0.35) * E, rng.uniform(-0.35, 0.35) * E,
                       rng.uniform(9, 16) * max(scale, 0.25)))
    plazas = np.array(plazas, float).reshape(-1, 3)

    # Buildings: rejection sampling off roads (with a sidewalk), plazas and each other.
    lo, hi = recipe.footprint_m
    hlo, hhi = recipe.height_range_m
    placed: list[tuple] = []
    tries = 0
    while len(placed) < recipe.n_buildings:
        tries += 1
        if tries > 400 * max(recipe.n_buildings, 1) + 2000:
            raise BadInput(f"n_buildings: {recipe.n_buildings} buildings of footprint_m "
                           f"{list(recipe.footprint_m)} do not fit in extent_m {E:g} "
                           f"(placed {len(placed)}); lower one or enlarge the city")
        w, d = rng.uniform(lo, hi, 2)
        h = np.array([w / 2, d / 2])
        yaw = 0.0 if rng.random() < 0.6 else rng.uniform(-0.5, 0.5)
        cs = np.array([math.cos(yaw), math.sin(yaw)])
        ext = abs(cs[0]) * h[0] + abs(cs[1]) * h[1], abs(cs[1]) * h[0] + abs(cs[0]) * h[1]
        if ext[0] > half - 1 or ext[1] > half - 1:
            continue
        c = np.array([rng.uniform(-half + ext[0] + 1, half - ext[0] - 1),
                      rng.uniform(-half + ext[1] + 1, half - ext[1] - 1)])
        if any(_rect_line_gap(c, cs, h, r) < 2.0 for r in roads):
            continue
        if any(_rect_point_dist(c, cs, h, p[:2]) < p[2] + 2.0 for p in plazas):
            continue
        if any(_rects_overlap(c, cs, h, q[0], q[1], q[2], 3.0) for q in placed):
            continue
        # Taller towards the centre, with a long tail of low buildings.
        r = min(1.0, float(np.hypot(*c)) / (half * 1.2))
        u = rng.random() ** 1.6 * (1.0 - 0.55 * r) + 0.2 * rng.random() * (1 - r)
        height = hlo + (hhi - hlo) * min(u, 1.0)
        placed.append((c, cs, h, height))

    nb = len(placed)
    bkeys = rng.integers(0, 2**31, size=max(nb, 1))[:nb]
    glossy = np.zeros(nb, bool)
    if nb:
        order = rng.permutation(nb)
        glossy[order[: int(round(recipe.glossy_fraction * nb))]] = True
    bld = {
        "wall": _WALLS[rng.integers(0, len(_WALLS), nb)] * rng.uniform(0.85, 1.15, (nb, 1)),
        "glass": _GLASS[rng.integers(0, len(_GLASS), nb)] * rng.uniform(0.8, 1.2, (nb, 1)),
        "roof": np.where(glossy[:, None], _GLOSSY_ROOFS[rng.integers(0, len(_GLOSSY_ROOFS), nb)],
                         _ROOFS[rng.integers(0, len(_ROOFS), nb)]) * rng.uniform(0.85, 1.15, (nb, 1)),
        "floor_h": rng.uniform(3.0, 4.2, nb),
        "col_w": rng.uniform(2.2, 4.0, nb),
        "win": np.stack([rng.uniform(0.4, 0.75, nb), rng.uniform(0.35, 0.65, nb)], -1),
        "glossy": glossy,
        "key": bkeys.astype(np.int64),
    }

    boxes = []  # (cx, cy, cos, sin, hx, hy, z0, z1, kind, owner)
    for i, (c, cs, h, height) in enumerate(placed):
        if rng.random() < recipe.tower_fraction and height > hlo + 6:
            base = height * rng.uniform(0.35, 0.6)
            boxes.append((c[0], c[1], cs[0], cs[1], h[0], h[1], 0.0, base, 0, i))
            f = rng.uniform(0.4, 0.7, 2)
            th = h * f
            off = (h - th) * rng.uniform(-0.8, 0.8, 2)
            tc = c + np.array([cs[0] * off[0] - cs[1] * off[1], cs[1] * off[0] + cs[0] * off[1]])
            boxes.append((tc[0], tc[1], cs[0], cs[1], th[0], th[1], base, height, 1, i))
        else:
            boxes.append((c[0], c[1], cs[0], cs[1], h[0], h[1], 0.0, height, 0, i))

    ell_c, ell_r, tree = _add_trees(rng, recipe.n_trees, E, roads, placed, boxes, "n_trees", f"extent_m {E:g}")
    b = np.array(boxes, float).reshape(-1, 10)
    return City(extent=E, sun=sun, roads=roads, plazas=plazas, box_c=b[:, 0:2], box_cs=b[:, 2:4],
                box_h=b[:, 4:6], box_z=b[:, 6:8], box_kind=b[:, 8].astype(np.int64),
                box_owner=b[:, 9].astype(np.int64), ell_c=ell_c, ell_r=ell_r, bld=bld, tree=tree)


def _add_trees(rng, n_trees: int, E: float, roads: np.ndarray, placed: list[tuple], boxes: list[tuple],
               key: str, room: str):
    """Trees off the roads and clear of the buildings (crowns may overhang the roads): their trunks
    appended to ``boxes``; returns the crowns (centres, radii) and the per-tree appearance."""
    half = E / 2
    scale = E / 200.0
    trees = []
    tries = 0
    while len(trees) < n_trees:
        tries += 1
        if tries > 400 * max(n_trees, 1) + 2000:
            raise BadInput(f"{key}: {n_trees} trees do not fit in {room} (placed {len(trees)})")
        rad = rng.uniform(1.8, 4.2) * max(min(scale, 1.0), 0.3)
        if trees and rng.random() < 0.45:   # clusters along streets and in parks
            p = np.array(trees[rng.integers(len(trees))][0]) + rng.normal(0, 2.5 * rad, 2)
        else:
            p = rng.uniform(-half + rad, half - rad, 2)
        if np.any(np.abs(p) > half - rad):
            continue
        if any(abs(-r[3] * (p[0] - r[0]) + r[2] * (p[1] - r[1])) < r[4] + 0.8 for r in roads):
            continue
        if any(_rect_point_dist(q[0], q[1], q[2], p) < rad + 0.8 for q in placed):
            continue
        trunk_h = rng.uniform(1.6, 3.5)
        rz = rad * rng.uniform(0.85, 1.4)
        trees.append((p, rad, rz, trunk_h))
    nt = len(trees)
    ell_c = np.array([[t[0][0], t[0][1], t[3] + 0.8 * t[2]] for t in trees], float).reshape(-1, 3)
    ell_r = np.array([[t[1], t[1], t[2]] for t in trees], float).reshape(-1, 3)
    for j, (p, rad, rz, trunk_h) in enumerate(trees):
        tw = rng.uniform(0.18, 0.32)
        boxes.append((p[0], p[1], 1.0, 0.0, tw, tw, 0.0, trunk_h + 0.5 * rz, 2, j))
    tree = {
        "leaf": np.stack([rng.uniform(0.07, 0.16, nt), rng.uniform(0.17, 0.30, nt),
                          rng.uniform(0.04, 0.10, nt)], -1).reshape(-1, 3),
        "key": rng.integers(0, 2**31, size=max(nt, 1))[:nt].astype(np.int64),
    }
    return ell_c, ell_r, tree


_TOWN_WALLS = np.array([[0.62, 0.59, 0.53], [0.58, 0.58, 0.56], [0.64, 0.56, 0.46], [0.56, 0.50, 0.44],
                        [0.59, 0.62, 0.64], [0.66, 0.62, 0.56]])
_TOWN_GLASS = np.array([[0.030, 0.040, 0.060], [0.020, 0.030, 0.030], [0.040, 0.050, 0.080],
                        [0.050, 0.040, 0.030]])


def build_town(recipe: Recipe) -> City:
    """The town (style 'town'): box buildings on a regular lattice with grid streets between,
    in the same primitives as the city so the same ray caster and shader render it."""
    t = recipe.town
    rng = np.random.default_rng([recipe.seed, 5])
    E = t.grid * t.pitch_m
    half = E / 2
    lines = -half + t.pitch_m * np.arange(t.grid + 1)
    hw = t.street_m / 2
    roads = np.array([(x, 0.0, 0.0, 1.0, hw) for x in lines] + [(0.0, y, 1.0, 0.0, hw) for y in lines])
    placed, boxes = _town_buildings(rng, t, half)
    nb = len(placed)
    glossy = np.zeros(nb, bool)
    glossy[rng.permutation(nb)[: int(round(t.glossy_fraction * nb))]] = True
    bld = {
        "wall": _TOWN_WALLS[rng.integers(0, len(_TOWN_WALLS), nb)] * rng.uniform(0.92, 1.08, (nb, 1)),
        "glass": _TOWN_GLASS[rng.integers(0, len(_TOWN_GLASS), nb)],
        "roof": np.where(glossy[:, None], _GLOSSY_ROOFS[rng.integers(0, len(_GLOSSY_ROOFS), nb)],
                         _ROOFS[rng.integers(0, len(_ROOFS), nb)]) * rng.uniform(0.85, 1.15, (nb, 1)),
        "floor_h": t.floor_m * rng.uniform(0.95, 1.05, nb),
        "col_w": rng.uniform(2.4, 3.4, nb),
        "win": np.stack([rng.uniform(0.45, 0.7, nb), rng.uniform(0.4, 0.6, nb)], -1),
        "glossy": glossy,
        "key": rng.integers(0, 2**31, size=nb).astype(np.int64),
    }
    ell_c, ell_r, tree = _add_trees(rng, t.n_trees, E, roads, placed, boxes, "town.n_trees",
                                    f"the {t.grid}x{t.grid} town between its buildings")
    b = np.array(boxes, float).reshape(-1, 10)
    return City(extent=E, sun=_sun(recipe), roads=roads, plazas=np.zeros((0, 3)), box_c=b[:, 0:2],
                box_cs=b[:, 2:4], box_h=b[:, 4:6], box_z=b[:, 6:8], box_kind=b[:, 8].astype(np.int64),
                box_owner=b[:, 9].astype(np.int64), ell_c=ell_c, ell_r=ell_r, bld=bld, tree=tree,
                style="town")


def _town_buildings(rng, t: Town, half: float) -> tuple[list[tuple], list[tuple]]:
    """One axis-aligned box per lattice cell, its sides and height drawn per building and its
    centre jittered within the room the streets leave (so the street walls are not one line)."""
    lo, hi = t.footprint_m
    hlo, hhi = t.height_range_m
    placed, boxes = [], []
    for i in range(t.grid):
        for j in range(t.grid):
            h = rng.uniform(lo, hi, 2) / 2
            slack = np.maximum((t.pitch_m - t.street_m) / 2 - h, 0.0)
            c = -half + t.pitch_m * (np.array([i, j]) + 0.5) + rng.uniform(-0.5, 0.5, 2) * slack
            height = rng.uniform(hlo, hhi)
            placed.append((c, np.array([1.0, 0.0]), h, height))
            boxes.append((c[0], c[1], 1.0, 0.0, h[0], h[1], 0.0, height, 0, len(placed) - 1))
    return placed, boxes


# ----------------------------------------------------------------------------------- visits back

#: a visit back raises its building's boxes (a tower and its base with them) by this factor
REVISIT_RAISE = 1.5
#: of a visit's new photos, the 0th, 4th, 8th, ... are held out (when eval_every is not 0)
REVISIT_EVAL_EVERY = 4


@dataclass
class Visit:
    """A visit back (``recipe.revisit``): the city as it then stands, with building ``building``
    changed, and the new photos taken of it."""

    number: int
    building: int
    city: City
    cams: list[Camera]


def _building_boxes(city: City, b: int) -> np.ndarray:
    """Indices of building ``b``'s boxes (its base and, if it has one, its tower)."""
    return np.flatnonzero((city.box_owner == b) & (city.box_kind < 2))


def revisit_building(city: City, recipe: Recipe, visit: int, taken: set[int]) -> int:
    """The building that visit ``visit`` finds changed: of those not changed before, the one whose
    footprint centre is nearest a hashed point of the middle 60 % of the scene's side."""
    p = (hash01(recipe.seed, 0x5EE, visit, np.arange(2)) * 2.0 - 1.0) * 0.3 * city.extent
    base = np.flatnonzero(city.box_kind == 0)
    free = base[~np.isin(city.box_owner[base], sorted(taken))]
    d = np.hypot(city.box_c[free, 0] - p[0], city.box_c[free, 1] - p[1])
    return int(city.box_owner[free[int(np.argmin(d))]])


def changed_city(city: City, b: int) -> City:
    """The city with building ``b`` raised by ``REVISIT_RAISE`` and re-coloured: the wall and roof
    colours of its palette farthest from its own, and a new window key (window sizes, lights)."""
    box_z = city.box_z.copy()
    box_z[_building_boxes(city, b)] *= REVISIT_RAISE
    bld = {k: v.copy() for k, v in city.bld.items()}
    for part, palette in (("wall", _TOWN_WALLS if city.style == "town" else _WALLS), ("roof", _ROOFS)):
        bld[part][b] = palette[int(np.argmax(np.sum((palette - bld[part][b]) ** 2, axis=1)))]
    bld["key"][b] = int(hash_u32(int(bld["key"][b]), b)[0] >> np.uint32(1))
    return replace(city, box_z=box_z, bld=bld)


def revisit_cameras(city: City, recipe: Recipe, visit: int, b: int) -> list[Camera]:
    """``revisit_views`` photos of building ``b`` of ``city`` (as it stands after the change): on a
    ring around it, evenly spaced in azimuth (jittered, with the capture's roll jitter),
    ``revisit_elevation`` degrees above the building's mid-height at 1.9 times its size (the larger of its height and footprint
    diagonal: it fills about half the view), each looking at its centre at mid-height; a view that
    would stand inside something is lifted above it, as the aerial views are."""
    rng = np.random.default_rng([recipe.seed, 6, visit])
    boxes = _building_boxes(city, b)
    base = boxes[city.box_kind[boxes] == 0][0]
    top = float(city.box_z[boxes, 1].max())
    size = max(top, 2.0 * float(np.hypot(*city.box_h[base])))
    target = np.array([city.box_c[base, 0], city.box_c[base, 1], top / 2])
    dist, elev = 1.9 * size, math.radians(recipe.revisit_elevation)
    fx, fy, cx, cy = intrinsics(recipe)
    n = recipe.revisit_views
    phase = rng.uniform(0, 2 * math.pi)
    cams = []
    for j in range(n):
        phi = phase + 2 * math.pi * (j + rng.uniform(-0.25, 0.25)) / n
        C = target + dist * np.array([math.cos(elev) * math.cos(phi), math.cos(elev) * math.sin(phi),
                                      math.sin(elev)])
        for _ in range(100):
            hit = _inside_any(city, C, 2.0)
            if hit is None:
                break
            C[2] = (city.box_z[hit, 1] if hit >= 0 else city.ell_c[-1 - hit, 2] + city.ell_r[-1 - hit, 2]) + 3.0
        roll = math.radians(rng.uniform(-1, 1) * recipe.capture.roll_jitter_deg)
        cams.append(Camera(_look_at(C, target, roll), C, fx, fy, cx, cy, recipe.width, recipe.height))
    return cams


def later_visits(city: City, recipe: Recipe) -> list[Visit]:
    """The visits back, in order: visit k changes one more building of visit k - 1's city."""
    visits: list[Visit] = []
    for k in range(1, recipe.revisit + 1):
        b = revisit_building(city, recipe, k, {v.building for v in visits})
        city = changed_city(city, b)
        visits.append(Visit(k, b, city, revisit_cameras(city, recipe, k, b)))
    return visits


def shows_building(city: City, cam: Camera, b: int) -> bool:
    """Whether a pixel-centre ray of ``cam`` first hits building ``b`` of ``city``."""
    _, _, kind, idx, _ = cast(city, cam, 1)
    hit = idx[kind == BOX]
    return bool(np.any((city.box_owner[hit] == b) & (city.box_kind[hit] < 2)))


# ----------------------------------------------------------------------------------- ray casting

_EPS = 1e-4
SKY, GROUND, BOX, ELLIPSOID = 0, 1, 2, 3


def _safe(d: np.ndarray) -> np.ndarray:
    return np.where(np.abs(d) < 1e-12, np.where(d < 0, -1e-12, 1e-12), d)


def _box_slab(city: City, b: int, o: np.ndarray, d: np.ndarray):
    """Entry t (inf on a miss) and entry face of rays o + t d (o: (..., 3) or (3,)) with box b.

    Faces: 0 +x, 1 -x, 2 +y, 3 -y (box frame), 4 top, 5 bottom.
    """
    c, s = city.box_cs[b]
    ox, oy = o[..., 0] - city.box_c[b, 0], o[..., 1] - city.box_c[b, 1]
    lox, loy = c * ox + s * oy, -s * ox + c * oy
    ldx = _safe(c * d[..., 0] + s * d[..., 1])
    ldy = _safe(-s * d[..., 0] + c * d[..., 1])
    ldz = _safe(d[..., 2])
    hx, hy = city.box_h[b]
    z0, z1 = city.box_z[b]
    ix, iy, iz = 1 / ldx, 1 / ldy, 1 / ldz
    ax, bx = (-hx - lox) * ix, (hx - lox) * ix
    ay, by = (-hy - loy) * iy, (hy - loy) * iy
    az, bz = (z0 - o[..., 2]) * iz, (z1 - o[..., 2]) * iz
    nx, fx = np.minimum(ax, bx), np.maximum(ax, bx)
    ny, fy = np.minimum(ay, by), np.maximum(ay, by)
    nz, fz = np.minimum(az, bz), np.maximum(az, bz)
    tn = np.maximum(np.maximum(nx, ny), nz)
    tf = np.minimum(np.minimum(fx, fy), fz)
    hit = (tn <= tf) & (tn > _EPS)
    t = np.where(hit, tn, np.inf)
    face = np.where(tn == nx, np.where(ldx < 0, 0, 1),
                    np.where(tn == ny, np.where(ldy < 0, 2, 3), np.where(ldz < 0, 4, 5)))
    return t, face


def _ell_hit(city: City, e: int, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    r = city.ell_r[e]
    oo = (o - city.ell_c[e]) / r
    dd = d / r
    a = np.sum(dd * dd, -1)
    bb = np.sum(oo * dd, -1)
    cc = np.sum(oo * oo, -1) - 1.0
    disc = bb * bb - a * cc
    with np.errstate(invalid="ignore"):
        t = (-bb - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > _EPS), t, np.inf)


@dataclass
class Camera:
    """Pinhole camera, OpenCV axes; ``R`` = world_from_camera rotation, ``C`` = centre."""

    R: np.ndarray
    C: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def c2w(self) -> np.ndarray:
        return np.concatenate([self.R, self.C[:, None]], 1)

    def rays(self, ss: int) -> np.ndarray:
        """(H*ss, W*ss, 3) world directions of sub-pixel centres, scaled to camera z = 1."""
        u = (np.arange(self.width * ss) + 0.5) / ss
        v = (np.arange(self.height * ss) + 0.5) / ss
        x = (u - self.cx) / self.fx
        y = (v - self.cy) / self.fy
        cam = np.stack(np.broadcast_arrays(x[None, :], y[:, None], np.ones((1, 1))), -1)
        return cam @ self.R.T

    def project(self, X: np.ndarray):
        """Pixel coordinates (N, 2) and camera z (N,) of world points (N, 3)."""
        p = _rows_times(X - self.C, self.R.T)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], -1)
        return uv, p[:, 2]


def _screen_rect(cam: Camera, corners: np.ndarray, ss: int):
    """Sub-pixel index rectangle (r0, r1, c0, c1) covering the projection of a convex hull."""
    uv, z = cam.project(corners)
    H, W = cam.height * ss, cam.width * ss
    if np.any(z <= 1e-6):
        if np.all(z <= 1e-6):
            return None
        return 0, H, 0, W
    cu = uv[:, 0] * ss - 0.5
    cv = uv[:, 1] * ss - 0.5
    c0, c1 = max(int(math.floor(cu.min())) - 1, 0), min(int(math.ceil(cu.max())) + 2, W)
    r0, r1 = max(int(math.floor(cv.min())) - 1, 0), min(int(math.ceil(cv.max())) + 2, H)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def cast(city: City, cam: Camera, ss: int):
    """Nearest hit of every sub-pixel ray: z-depth t (inf: sky), kind, primitive index, box face."""
    D = cam.rays(ss)
    o = cam.C
    shape = D.shape[:2]
    t = np.full(shape, np.inf)
    kind = np.zeros(shape, np.int8)
    idx = np.zeros(shape, np.int64)
    face = np.zeros(shape, np.int8)
    if o[2] > 0:
        with np.errstate(divide="ignore"):
            tg = np.where(D[..., 2] < 0, -o[2] / np.minimum(D[..., 2], -1e-300), np.inf)
        t = np.where(tg > _EPS, tg, np.inf)
        kind[np.isfinite(t)] = GROUND
    corners = city.box_corners()
    for b in range(len(city.box_c)):
        rect = _screen_rect(cam, corners[b], ss)
        if rect is None:
            continue
        sl = (slice(rect[0], rect[1]), slice(rect[2], rect[3]))
        tb, fb = _box_slab(city, b, o, D[sl])
        better = tb < t[sl]
        if better.any():
            t[sl] = np.where(better, tb, t[sl])
            kind[sl][better] = BOX
            idx[sl][better] = b
            face[sl][better] = fb[better]
    ecorners = city.ell_corners()
    for e in range(len(city.ell_c)):
        rect = _screen_rect(cam, ecorners[e], ss)
        if rect is None:
            continue
        sl = (slice(rect[0], rect[1]), slice(rect[2], rect[3]))
        te = _ell_hit(city, e, o, D[sl])
        better = te < t[sl]
        if better.any():
            t[sl] = np.where(better, te, t[sl])
            kind[sl][better] = ELLIPSOID
            idx[sl][better] = e
    return D, t, kind, idx, face


def sun_visible(city: City, P: np.ndarray) -> np.ndarray:
    """(N,) bool: the sun is not blocked from points P (N, 3) (already offset off their surface)."""
    L = city.sun
    a = np.cross(L, [0.0, 0.0, 1.0] if abs(L[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    bvec = np.cross(L, a)
    pa, pb, pl = P @ a, P @ bvec, P @ L
    order = np.argsort(pa, kind="stable")
    sa = pa[order]
    lit = np.ones(len(P), bool)
    Ld = np.broadcast_to(L, (1, 3))
    for corners, test in ((city.box_corners(), "box"), (city.ell_corners(), "ell")):
        for i in range(len(corners)):
            ca, cb, cl = corners[i] @ a, corners[i] @ bvec, corners[i] @ L
            lo, hi = np.searchsorted(sa, [ca.min(), ca.max()])
            if lo >= hi:
                continue
            cand = order[lo:hi]
            cand = cand[(pb[cand] >= cb.min()) & (pb[cand] <= cb.max()) & (pl[cand] <= cl.max()) & lit[cand]]
            if not len(cand):
                continue
            if test == "box":
                th, _ = _box_slab(city, i, P[cand], Ld)
            else:
                th = _ell_hit(city, i, P[cand], Ld)
            lit[cand[np.isfinite(th)]] = False
    return lit


# --------------------------------------------------------------------------------------- shading


def _srgb(lin: np.ndarray) -> np.ndarray:
    lin = np.clip(lin, 0.0, 1.0)
    return np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)


def ground_albedo(city: City, x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Linear albedo (N, 3) of the ground at world (x, y) (1-D arrays): land use, roads,
    sidewalks, plazas inside the city, large fields outside it."""
    x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
    half = city.extent / 2
    outside = np.maximum(np.abs(x), np.abs(y)) - half
    land = fbm2(x, y, seed + 11, 55.0, 3)
    grass = np.array([0.13, 0.22, 0.07])
    dirt = np.array([0.30, 0.25, 0.18])
    paved = np.array([0.27, 0.26, 0.25])
    w_grass = np.clip(0.5 + 1.6 * land, 0, 1)[..., None]
    w_paved = np.clip(1.5 * fbm2(x, y, seed + 12, 80.0, 2) + 0.1, 0, 1)[..., None] * (outside < 0)[..., None]
    base = grass * w_grass + dirt * (1 - w_grass)
    base = base * (1 - w_paved) + paved * w_paved
    # Detail: fine octaves only inside the city (keeps the far countryside from aliasing).
    coarse = fbm2(x, y, seed + 13, 9.0, 3)
    fine = fbm2(x, y, seed + 14, 1.6, 3) * np.clip(1 - outside / 30.0, 0, 1)
    base = base * (1 + 0.35 * coarse + 0.3 * fine)[..., None]
    # Country fields outside the city: large hashed patches.
    col = base
    out_i = np.flatnonzero(outside > 0)
    if len(out_i):
        xo, yo = x[out_i], y[out_i]
        fx, fy = np.floor(xo / 37.0 + 0.3 * fbm2(xo, yo, seed + 15, 60, 2)), np.floor(yo / 29.0)
        patch = hash01(seed + 16, fx, fy)
        p2 = hash01(seed + 18, fx, fy)
        field = np.stack([0.08 + 0.20 * patch, 0.14 + 0.12 * p2, 0.05 + 0.08 * (1 - patch)], -1)
        wout = np.clip(outside[out_i] / 25.0, 0, 1)[:, None]
        col[out_i] = base[out_i] * (1 - wout) + field * (1 + 0.3 * coarse[out_i, None]) * wout
    # Plazas: paving slabs with hashed colours and a ring.
    for k, (px, py, pr) in enumerate(city.plazas):
        dist = np.hypot(x - px, y - py)
        i = np.flatnonzero(dist < pr)
        if len(i):
            qx, qy = (x[i] - px) / 1.3, (y[i] - py) / 1.3
            sx, sy = np.floor(qx), np.floor(qy)
            tile = hash01(seed + 17 + k, sx, sy)
            joint = np.minimum(qx - sx, qy - sy) < 0.06
            c = np.array([0.50, 0.46, 0.40]) * (0.7 + 0.5 * tile)[:, None]
            c = np.where(joint[:, None], c * 0.6, c)
            ring = np.abs(dist[i] - 0.55 * pr) < 0.5
            c = np.where(ring[:, None], np.array([0.25, 0.24, 0.26]), c)
            col[i] = c * (1 + 0.15 * fine[i, None])
    # Roads: sidewalks of hashed slabs first, then asphalt with wear, kerbs and a dashed centre
    # line on wide roads (asphalt wins at crossings).
    frames = []
    for k, (px, py, ux, uy, hw) in enumerate(city.roads):
        across = -uy * (x - px) + ux * (y - py)
        i = np.flatnonzero((np.abs(across) < hw + 2.0))
        along = ux * (x[i] - px) + uy * (y[i] - py)
        frames.append((i, across[i], along))
        side = (np.abs(across[i]) >= hw) & (outside[i] < 0)
        if side.any():
            j = i[side]
            slab = hash01(seed + 31 + k, np.floor(along[side] / 1.5), np.floor(across[j] / 1.0))
            col[j] = np.array([0.40, 0.39, 0.37]) * (0.75 + 0.45 * slab)[:, None]
    for k, (px, py, ux, uy, hw) in enumerate(city.roads):
        i, across, along = frames[k]
        on = np.abs(across) < hw
        if not on.any():
            continue
        j, ac, al = i[on], across[on], along[on]
        a = np.abs(ac)
        wear = fbm2(al, ac, seed + 41 + k, 6.0, 3)
        asphalt = np.array([0.09, 0.09, 0.10]) * (1 + 0.45 * wear + 0.35 * fine[j])[:, None]
        patch = hash01(seed + 51 + k, np.floor(al / 7.0), np.floor(ac / 2.0)) < 0.12
        asphalt = np.where(patch[:, None], asphalt * 1.5, asphalt)
        asphalt = np.where((a > hw - 0.3)[:, None], np.array([0.50, 0.50, 0.48]), asphalt)
        if hw > 3.5:
            dash = hash01(seed + 61 + k, np.floor(al / 3.0)) < 0.6
            asphalt = np.where(((a < 0.12) & dash)[:, None], np.array([0.70, 0.66, 0.50]), asphalt)
        col[j] = asphalt
    return col


def facade_albedo(city: City, seed: int, b: np.ndarray, f: np.ndarray, u: np.ndarray,
                  v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear albedo (N, 3) and window mask (N,) of side faces f (0..3) of building boxes b at
    facade coordinates u (metres along the face) and v (metres above the box bottom).

    Windows sit on a per-building grid (floor height, column width), but each window's colour,
    size, curtain and light come from a hash of (building, box, face, column, row), and the wall
    carries grime noise and streaks: no two windows or wall patches look the same.
    """
    bi = city.box_owner[b]
    key = city.bld["key"][bi]
    hx, hy = city.box_h[b, 0], city.box_h[b, 1]
    length = np.where(f < 2, 2 * hy, 2 * hx)
    top = city.box_z[b, 1] - city.box_z[b, 0]
    fh = city.bld["floor_h"][bi]
    g_h = np.where(city.box_kind[b] == 0, fh * 1.35, 0.0)   # taller shop floor at street level
    ncol = np.maximum(np.round(length / city.bld["col_w"][bi]), 1)
    cw = length / ncol
    col = np.clip(np.floor(u / cw), 0, ncol - 1)
    fu = u / cw - col
    row = np.where(v < g_h, 0, 1 + np.floor((v - g_h) / fh))
    fv = np.where(v < g_h, v / np.maximum(g_h, 1e-9), (v - g_h) / fh - (row - 1))
    hwin = hash01(seed + 101, key, b, f, col, row)
    hwin2 = hash01(seed + 102, key, b, f, col, row)
    shop = (row == 0) & (g_h > 0)
    wx = np.where(shop, 0.82, city.bld["win"][bi, 0] * (0.85 + 0.3 * hwin2))
    wy = np.where(shop, 0.62, city.bld["win"][bi, 1] * (0.85 + 0.3 * hwin))
    hwin3 = hash01(seed + 105, key, b, f, col, row)
    cu = 0.5 + np.where(shop, 0.0, 0.16 * (hwin3 - 0.5) * (1 - wx))   # jittered window centre
    window = (np.abs(fu - cu) < wx / 2) & (np.abs(fv - 0.5) < wy / 2) & (v < top - 0.9) & (hwin2 > 0.06)
    # Blinds pulled down over a hashed part of some windows.
    blind = window & (hwin3 > 0.45) & (fv > 0.5 + wy / 2 - wy * (hwin3 - 0.45) * 1.6)
    grime = fbm2(u + (key % 1000) * 31.7, v, seed + 103, 1.3, 3)
    streak = fbm2((u + 13.1 * b) * 4.0, v * 0.25, seed + 104, 1.0, 2)
    wall = city.bld["wall"][bi] * (1 + 0.22 * grime + 0.12 * streak)[:, None]
    glass = city.bld["glass"][bi] * (0.55 + 0.9 * hwin)[:, None]
    curtain = hwin2 > 0.8
    glass = np.where(curtain[:, None], np.array([0.55, 0.48, 0.36]) * (0.6 + 0.6 * hwin[:, None]), glass)
    glass = np.where((hwin > 0.93)[:, None], np.array([0.85, 0.75, 0.45]), glass)
    glass = np.where(blind[:, None], np.array([0.62, 0.58, 0.50]) * (0.5 + 0.8 * hwin2[:, None]), glass)
    return np.where(window[:, None], glass, wall), window & ~blind


def town_facade_albedo(city: City, seed: int, b: np.ndarray, f: np.ndarray, u: np.ndarray,
                       v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The town's facades, same contract as ``facade_albedo``: a regular grid of dark windows in
    a bright wall, one row per floor from the ground up (strong, repeatable corners for SfM), each
    window's darkness hashed per (building, face, column, row) and the wall under multi-octave
    grime, so the pattern is regular but no two patches are identical."""
    bi = city.box_owner[b]
    key = city.bld["key"][bi]
    length = np.where(f < 2, 2 * city.box_h[b, 1], 2 * city.box_h[b, 0])
    top = city.box_z[b, 1] - city.box_z[b, 0]
    fh = city.bld["floor_h"][bi]
    ncol = np.maximum(np.round(length / city.bld["col_w"][bi]), 1)
    cw = length / ncol
    col = np.clip(np.floor(u / cw), 0, ncol - 1)
    row = np.floor(v / fh)
    fu, fv = u / cw - col, v / fh - row
    wx, wy = city.bld["win"][bi, 0], city.bld["win"][bi, 1]
    window = (np.abs(fu - 0.5) < wx / 2) & (np.abs(fv - 0.55) < wy / 2) & (v < top - 1.0)
    dark = hash01(seed + 201, key, b, f, col, row)
    glass = city.bld["glass"][bi] * (0.6 + 0.8 * dark)[:, None]
    grime = fbm2(u + (key % 1000) * 31.7, v, seed + 203, 1.5, 4)
    wall = city.bld["wall"][bi] * (1 + 0.15 * grime)[:, None]
    return np.where(window[:, None], glass, wall), window


def shade(city: City, recipe: Recipe, o: np.ndarray, D: np.ndarray, t: np.ndarray, kind: np.ndarray,
          idx: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Linear RGB (N, 3) of flattened rays."""
    seed = recipe.seed
    n = len(t)
    Dn = D / np.linalg.norm(D, axis=-1, keepdims=True)
    rgb = np.zeros((n, 3))
    L = city.sun
    sun_col = np.array([1.0, 0.95, 0.86]) * 2.0
    # Sky: a gradient with a glow around the sun.
    sky = kind == SKY
    if sky.any():
        e = np.clip(Dn[sky, 2], 0, 1)[:, None]
        c = np.array([0.78, 0.83, 0.90]) * (1 - e) ** 2 + np.array([0.28, 0.45, 0.80]) * (1 - (1 - e) ** 2)
        glow = np.clip(Dn[sky] @ L, 0, 1)[:, None] ** 48
        rgb[sky] = c + 0.7 * glow * np.array([1.0, 0.9, 0.7])
    hit = ~sky
    if not hit.any():
        return rgb
    tt = t[hit]
    P = o + tt[:, None] * D[hit]
    V = -Dn[hit]
    k, ix, fc = kind[hit], idx[hit], face[hit]
    m = len(P)
    N = np.zeros((m, 3))
    alb = np.zeros((m, 3))
    ks = np.zeros(m)
    shin = np.full(m, 32.0)

    g = k == GROUND
    if g.any():
        N[g] = [0.0, 0.0, 1.0]
        alb[g] = ground_albedo(city, P[g, 0], P[g, 1], seed)

    bx = k == BOX
    if bx.any():
        b = ix[bx]
        f = fc[bx]
        p = P[bx]
        c, s = city.box_cs[b, 0], city.box_cs[b, 1]
        dx, dy = p[:, 0] - city.box_c[b, 0], p[:, 1] - city.box_c[b, 1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        hx, hy = city.box_h[b, 0], city.box_h[b, 1]
        nlx = np.select([f == 0, f == 1], [1.0, -1.0], 0.0)
        nly = np.select([f == 2, f == 3], [1.0, -1.0], 0.0)
        nz = np.select([f == 4, f == 5], [1.0, -1.0], 0.0)
        N[bx] = np.stack([c * nlx - s * nly, s * nlx + c * nly, nz], -1)
        owner = city.box_owner[b]
        bk = city.box_kind[b]
        trunk = bk == 2
        bi = np.where(trunk, 0, owner)
        nbld = city.n_buildings
        bi = np.minimum(bi, max(nbld - 1, 0))
        a_b = np.zeros((len(b), 3))
        ks_b = np.zeros(len(b))
        sh_b = np.full(len(b), 32.0)
        key = city.bld["key"][bi] if nbld else np.zeros(len(b), np.int64)
        side = (f < 4) & ~trunk
        if side.any():
            # Facade coordinates: u along the face from one corner, v up from the box bottom.
            u = np.select([f == 0, f == 1, f == 2], [ly + hy, hy - ly, hx - lx], lx + hx)[side]
            facade = town_facade_albedo if city.style == "town" else facade_albedo
            fa, win = facade(city, seed, b[side], f[side], u, p[side, 2] - city.box_z[b[side], 0])
            a_b[side] = fa
            gl = city.bld["glossy"][bi[side]]
            ks_b[side] = np.where(win & gl, 0.9, 0.0)
            sh_b[side] = 90.0
        roof = (f >= 4) & ~trunk
        if roof.any():
            rk = key[roof]
            rx, ry = lx[roof], ly[roof]
            n1 = fbm2(rx + (rk % 977), ry, seed + 111, 2.5, 4)
            rc = city.bld["roof"][bi[roof]] * (1 + 0.3 * n1)[:, None]
            edge = np.minimum(hx[roof] - np.abs(rx), hy[roof] - np.abs(ry)) < 0.5
            rc = np.where(edge[:, None], city.bld["wall"][bi[roof]] * 0.9, rc)
            cx_, cy_ = np.floor(rx / 3.1), np.floor(ry / 3.1)
            vent = (hash01(seed + 112, rk, cx_, cy_) < 0.1) & \
                   (np.maximum(np.abs(rx / 3.1 - cx_ - 0.5), np.abs(ry / 3.1 - cy_ - 0.5)) < 0.3)
            rc = np.where(vent[:, None], rc * 0.45 + 0.1, rc)
            a_b[roof] = rc
            gl = city.bld["glossy"][bi[roof]]
            ks_b[roof] = np.where(gl & ~edge & ~vent, 0.7, 0.0)
            sh_b[roof] = np.where(gl, 40.0, 16.0)
        if trunk.any():
            tk = city.tree["key"][owner[trunk]]
            n2 = fbm2(p[trunk, 2] * 3.0 + (tk % 613), lx[trunk] + ly[trunk], seed + 121, 1.0, 2)
            a_b[trunk] = np.array([0.22, 0.15, 0.09]) * (1 + 0.35 * n2)[:, None]
        alb[bx], ks[bx], shin[bx] = a_b, ks_b, sh_b

    el = k == ELLIPSOID
    if el.any():
        e = ix[el]
        q = (P[el] - city.ell_c[e]) / city.ell_r[e]
        nn = q / city.ell_r[e]
        N[el] = nn / np.linalg.norm(nn, axis=-1, keepdims=True)
        tk = city.tree["key"][e]
        pp = P[el] + (tk % 1009)[:, None] * np.array([1.0, 0.37, 0.11])
        leaf = fbm3(pp, seed + 131, 0.9, 3)
        clump = fbm3(pp, seed + 132, 2.6, 2)
        gap = (clump < -0.35)[:, None]
        lc = city.tree["leaf"][e] * (1 + 0.55 * leaf + 0.35 * clump)[:, None]
        alb[el] = np.where(gap, lc * 0.45, lc)

    alb = np.clip(alb, 0.0, 1.0)
    ndl = np.clip(N @ L, 0, None)
    if recipe.shadows:
        vis = np.zeros(m, bool)
        front = ndl > 0
        if front.any():
            vis[front] = sun_visible(city, P[front] + 0.02 * N[front])
    else:
        vis = np.ones(m, bool)
    amb = np.array([0.34, 0.38, 0.46])[None] * (0.55 + 0.45 * N[:, 2:3]) + \
        np.array([0.10, 0.09, 0.07])[None] * (0.5 - 0.5 * N[:, 2:3])
    direct = (ndl * vis)[:, None] * sun_col
    Hh = V + L
    Hh /= np.maximum(np.linalg.norm(Hh, axis=-1, keepdims=True), 1e-12)
    spec = ks * np.power(np.clip(np.sum(N * Hh, -1), 0, 1), shin) * vis * (ndl > 0)
    rgb[hit] = alb * (amb + direct) + spec[:, None] * sun_col
    return rgb


def photo_appearance(a: Appearance, i: int) -> tuple[float, np.ndarray]:
    """Photo ``i``'s exposure offset (stops) and per-channel white-balance gains."""
    u = hash01(a.seed, i, np.arange(4))
    return float((2 * u[0] - 1) * a.exposure_stops), 1.0 + (2 * u[1:] - 1) * a.white_balance


def render(city: City, recipe: Recipe, cam: Camera, gain: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 sRGB and (H, W) float32 z-depth of one view; ``gain`` (3,) scales the linear
    radiance (the photo's exposure and white balance)."""
    ss = recipe.supersample
    D, t, kind, idx, face = cast(city, cam, ss)
    H, W = cam.height, cam.width
    lin = shade(city, recipe, cam.C, D.reshape(-1, 3), t.ravel(), kind.ravel(), idx.ravel(), face.ravel())
    lin = lin.reshape(H, ss, W, ss, 3).mean(axis=(1, 3))
    if gain is not None:
        lin = lin * gain
    rgb = np.clip(np.round(_srgb(lin) * 255.0), 0, 255).astype(np.uint8)
    if ss == 1:
        depth = t
    else:
        depth = cast(city, cam, 1)[1]
    return rgb, depth.astype(np.float32)


# --------------------------------------------------------------------------------------- cameras


def _length(v: np.ndarray) -> float:
    """|v| of a 3-vector without BLAS (``np.linalg.norm`` is a BLAS dot: see ``_rows_times``)."""
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _look_at(C: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    f = target - C
    f /= _length(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    if _length(r) < 1e-9:
        r = np.array([1.0, 0.0, 0.0])
    r /= _length(r)
    d = np.cross(f, r)
    cr, sr = math.cos(roll), math.sin(roll)
    r, d = cr * r + sr * d, -sr * r + cr * d
    return np.stack([r, d, f], 1)


def intrinsics(recipe: Recipe) -> tuple[float, float, float, float]:
    fx = (recipe.width / 2) / math.tan(math.radians(recipe.fov_deg) / 2)
    return fx, fx, recipe.width / 2, recipe.height / 2


def _inside_any(city: City, C: np.ndarray, margin: float) -> int | None:
    for b in range(len(city.box_c)):
        c, s = city.box_cs[b]
        dx, dy = C[0] - city.box_c[b, 0], C[1] - city.box_c[b, 1]
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        if abs(lx) < city.box_h[b, 0] + margin and abs(ly) < city.box_h[b, 1] + margin and \
                city.box_z[b, 0] - margin < C[2] < city.box_z[b, 1] + margin:
            return b
    for e in range(len(city.ell_c)):
        if np.sum(((C - city.ell_c[e]) / (city.ell_r[e] + margin)) ** 2) < 1:
            return -1 - e
    return None


def make_cameras(city: City, recipe: Recipe) -> list[tuple[Camera, str]]:
    """The capture: (camera, kind) with kind 'aerial', 'street' or 'offpath', in that order."""
    cap = recipe.capture
    rng = np.random.default_rng([recipe.seed, 2])
    fx, fy, cx, cy = intrinsics(recipe)
    cams: list[tuple[Camera, str]] = []
    for k in range(cap.circles):
        w = k / (cap.circles - 1) if cap.circles > 1 else 0.0
        alt = cap.altitude_m[0] + w * (cap.altitude_m[1] - cap.altitude_m[0])
        rad = cap.radius_m[0] + w * (cap.radius_m[1] - cap.radius_m[0])
        phase = rng.uniform(0, 2 * math.pi)
        for j in range(cap.images_per_circle):
            phi = phase + 2 * math.pi * j / max(cap.images_per_circle, 1) + \
                rng.uniform(-0.25, 0.25) * 2 * math.pi / max(cap.images_per_circle, 1)
            C = np.array([rad * math.cos(phi), rad * math.sin(phi), alt]) + rng.uniform(-1, 1, 3) * cap.jitter_m
            C[2] = max(C[2], 1.0)
            for _ in range(100):
                hit = _inside_any(city, C, 2.0)
                if hit is None:
                    break
                C[2] = (city.box_z[hit, 1] if hit >= 0 else
                        city.ell_c[-1 - hit, 2] + city.ell_r[-1 - hit, 2]) + 3.0
            target = np.array([*rng.uniform(-1, 1, 2) * cap.look_jitter_m, 0.0])
            if np.linalg.norm(target[:2] - C[:2]) < 1e-6:
                target[0] += 1.0
            roll = math.radians(rng.uniform(-1, 1) * cap.roll_jitter_deg)
            cams.append((Camera(_look_at(C, target, roll), C, fx, fy, cx, cy, recipe.width, recipe.height),
                         "aerial"))
    half = city.extent / 2
    streets = [r for r in city.roads]
    for j in range(cap.street_views):
        for _ in range(1000):
            px, py, ux, uy, hw = streets[rng.integers(len(streets))]
            s = rng.uniform(-half, half)
            lat = rng.uniform(-0.6, 0.6) * hw
            C = np.array([px + ux * s - uy * lat, py + uy * s + ux * lat, cap.street_height_m])
            if np.max(np.abs(C[:2])) < half * 0.9 and _inside_any(city, C, 0.5) is None:
                break
        sign = 1.0 if rng.random() < 0.5 else -1.0
        yaw = math.atan2(uy * sign, ux * sign) + rng.uniform(-0.35, 0.35)
        pitch = math.radians(rng.uniform(2, 12))
        fwd = np.array([math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)])
        roll = math.radians(rng.uniform(-1, 1) * cap.roll_jitter_deg)
        cams.append((Camera(_look_at(C, C + fwd, roll), C, fx, fy, cx, cy, recipe.width, recipe.height),
                     "street"))
    return cams + offpath_cameras(city, recipe)


_OFFPATH_CLEAR_M = 3.0


def offpath_cameras(city: City, recipe: Recipe) -> list[tuple[Camera, str]]:
    """The town's eval-only views off the capture path: a ring at its own radius and altitude,
    looking at the centre. Each view slides along the ring (never up: its altitude is what makes
    it off-path), within 3/8 of the spacing so the views stay spread, to the spot with the most
    room from the buildings: a view pressed against a facade would show nothing else."""
    n = recipe.n_offpath
    if n == 0:
        return []
    t = recipe.town
    rng = np.random.default_rng([recipe.seed, 4])
    fx, fy, cx, cy = intrinsics(recipe)
    phase = rng.uniform(0, 2 * math.pi)
    step = 2 * math.pi / n
    slides = [0] + [sign * k for k in range(1, 25) for sign in (1, -1)]
    cams = []
    for j in range(n):
        ring = [np.array([t.offpath_radius_m * math.cos(phase + step * (j + k / 64)),
                          t.offpath_radius_m * math.sin(phase + step * (j + k / 64)), t.offpath_altitude_m])
                for k in slides]
        room = [_clearance(city, C) if _inside_any(city, C, 2.0) is None else -math.inf for C in ring]
        best = int(np.argmax(room))
        if room[best] < _OFFPATH_CLEAR_M:
            raise BadInput(f"town.offpath_radius_m: no spot {_OFFPATH_CLEAR_M:g} m clear of the buildings "
                           f"at radius {t.offpath_radius_m:g} m, altitude {t.offpath_altitude_m:g} m near azimuth "
                           f"{math.degrees(phase + step * j) % 360:.0f} deg (change the radius or altitude)")
        C = ring[best]
        cams.append((Camera(_look_at(C, np.zeros(3), 0.0), C, fx, fy, cx, cy, recipe.width, recipe.height),
                     "offpath"))
    return cams


def _clearance(city: City, C: np.ndarray) -> float:
    """Distance from the point C to the nearest building box (towers included, trunks not)."""
    best = math.inf
    for b in np.flatnonzero(city.box_kind < 2):
        across = _rect_point_dist(city.box_c[b], city.box_cs[b], city.box_h[b], C[:2])
        up = max(C[2] - city.box_z[b, 1], city.box_z[b, 0] - C[2], 0.0)
        best = min(best, math.hypot(across, up))
    return best


# ----------------------------------------------------------------------------------------- COLMAP


def _rows_times(x: np.ndarray, M: np.ndarray) -> np.ndarray:
    """``x @ M.T`` for x (..., 3) and M (3, 3) as exact elementwise products and sums. BLAS picks its
    kernel by CPU (AVX-512 or AVX2, with or without FMA), so ``@`` differs in the last bit between
    machines; the sparse model's float64 poses and points must not (the store keys what follows
    by their digest, and tests pin it). The images and depth maps are quantized and stay exact anyway."""
    return x[..., 0, None] * M[:, 0] + x[..., 1, None] * M[:, 1] + x[..., 2, None] * M[:, 2]


def _w2c(cam_c2w: np.ndarray) -> np.ndarray:
    R, C = cam_c2w[:, :3], cam_c2w[:, 3]
    return np.concatenate([R.T, -_rows_times(C, R.T)[:, None]], 1)


def texture_score(image: np.ndarray) -> np.ndarray:
    """(H, W) smaller eigenvalue of the 3x3 structure tensor of the luminance in [0, 1]
    (Shi-Tomasi): high only where the image varies in two directions, where SfM features fire."""
    lum = image.astype(np.float64) @ np.array([0.3, 0.59, 0.11]) / 255.0
    gy, gx = np.gradient(lum)

    def box3(a: np.ndarray) -> np.ndarray:
        return np.lib.stride_tricks.sliding_window_view(np.pad(a, 1, mode="edge"), (3, 3)).sum((-1, -2))

    a, b, c = box3(gx * gx), box3(gx * gy), box3(gy * gy)
    return (a + c) / 2 - np.sqrt(((a - c) / 2) ** 2 + b * b)


_MIN_TEXTURE = 1e-4   # below this (a few grey levels of corner contrast) no detector would fire


def textured_pixels(image: np.ndarray, ok: np.ndarray, fraction: float) -> np.ndarray:
    """(H, W) bool: in each cell of a 10 x 10 grid over the image, the ``fraction`` most textured
    of its ``ok`` pixels, never a flat one. Ranking per cell, as feature detectors bucket their
    responses, keeps the points spread: the ground's noise still gets its share beside the far
    stronger window corners (ingest finds the ground plane in those points)."""
    score = texture_score(image)
    out = np.zeros_like(ok)
    H, W = ok.shape
    ch, cw = -(-H // 10), -(-W // 10)
    for r in range(0, H, ch):
        for c in range(0, W, cw):
            cell = (slice(r, r + ch), slice(c, c + cw))
            m = ok[cell]
            if m.any():
                cut = max(float(np.quantile(score[cell][m], 1.0 - fraction)), _MIN_TEXTURE)
                out[cell] = m & (score[cell] >= cut)
    return out


def sample_points(recipe: Recipe, cams: list[Camera], depths: list[np.ndarray], images: list[np.ndarray],
                  extent: float, seeds: list[int]):
    """Surface points from the depth maps of the views ``seeds`` (in that order) with their tracks.

    Returns (xyz (P, 3), rgb (P, 3) uint8, keypoints per view [(K_i, 2)], tracks [[(view, kp idx)]]).
    The city seeds anywhere on its surfaces within 1.5 x its footprint, the town only on textured
    pixels (``textured_pixels``), as an SfM model would hold them. A point is observed by every
    view that projects it inside the image, in front of the camera and unoccluded (its depth agrees
    with that view's depth map).
    """
    rng = np.random.default_rng([recipe.seed, 3])
    lim = 0.75 * extent
    town = recipe.style == "town"
    per_view = recipe.town.points_per_image if town else recipe.points_per_image
    kps: list[list[np.ndarray]] = [[] for _ in cams]
    counts = [0] * len(cams)
    xyz_all, rgb_all, tracks = [], [], []
    for i in seeds:
        if per_view == 0:
            break
        cam, depth = cams[i], depths[i]
        H, W = depth.shape
        vv, uu = np.mgrid[0:H, 0:W]
        ray = np.stack([(uu + 0.5 - cam.cx) / cam.fx, (vv + 0.5 - cam.cy) / cam.fy, np.ones_like(uu, float)], -1)
        fin = np.isfinite(depth)
        X = cam.C + _rows_times(ray * np.where(fin, depth, 0.0)[..., None].astype(np.float64), cam.R)
        ok = fin & (np.abs(X[..., 0]) <= lim) & (np.abs(X[..., 1]) <= lim)
        if town:
            ok = textured_pixels(images[i], ok, recipe.town.texture_fraction)
        cand = np.flatnonzero(ok.ravel())
        if not len(cand):
            continue
        pick = np.sort(rng.choice(cand, size=min(per_view, len(cand)), replace=False))
        Xp = X.reshape(-1, 3)[pick]
        seed_uv = np.stack([uu.ravel()[pick] + 0.5, vv.ravel()[pick] + 0.5], -1).astype(np.float64)
        obs = _observe(cams, depths, i, seed_uv, Xp, kps, counts)
        rgb = images[i].reshape(-1, 3)[pick]
        for q in range(len(pick)):
            xyz_all.append(Xp[q])
            rgb_all.append(rgb[q])
            tracks.append(obs[q])
    xyz = np.array(xyz_all, float).reshape(-1, 3)
    rgbs = np.array(rgb_all, np.uint8).reshape(-1, 3)
    kp_arrays = [np.array(k, float).reshape(-1, 2) for k in kps]
    return xyz, rgbs, kp_arrays, tracks


def _observe(cams: list[Camera], depths: list[np.ndarray], i: int, seed_uv: np.ndarray, Xp: np.ndarray,
             kps: list[list[np.ndarray]], counts: list[int]) -> list[list[tuple[int, int]]]:
    """The track of each point Xp seeded at pixel centres seed_uv of view i: every view that sees
    it, its keypoint appended to ``kps`` (and ``counts``) of that view."""
    obs: list[list[tuple[int, int]]] = [[] for _ in Xp]
    for j, (cj, dj) in enumerate(zip(cams, depths)):
        H, W = dj.shape
        if j == i:
            uv = seed_uv
            good = np.ones(len(Xp), bool)
        else:
            uv, z = cj.project(Xp)
            good = (z > 1e-3) & np.all(np.isfinite(uv), -1)
            good &= (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
            r = np.clip(np.floor(np.nan_to_num(uv[:, 1])).astype(np.int64), 0, H - 1)
            c = np.clip(np.floor(np.nan_to_num(uv[:, 0])).astype(np.int64), 0, W - 1)
            dz = dj[r, c].astype(np.float64)
            good &= np.isfinite(dz) & (np.abs(dz - z) < 0.02 * np.abs(z) + 0.1)
        for q in np.flatnonzero(good):
            obs[q].append((j, counts[j]))
            kps[j].append(uv[q])
            counts[j] += 1
    return obs


def georef_offset(recipe: Recipe) -> np.ndarray | None:
    """The float64 offset the COLMAP model's coordinates carry (None: the true frame)."""
    return np.array(recipe.town.offset_m, np.float64) if recipe.style == "town" else None


def build_reconstruction(recipe: Recipe, cams: list[Camera], names: list[str], xyz, rgb, kps, tracks,
                         offset: np.ndarray | None = None):
    """A pycolmap.Reconstruction: one PINHOLE camera (trivial rig), one trivial frame per view,
    in coordinates shifted by ``offset`` (model = true + offset, in float64) when given."""
    import pycolmap

    fx, fy, cx, cy = intrinsics(recipe)
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(camera_id=1, model="PINHOLE", width=recipe.width, height=recipe.height,
                             params=[fx, fy, cx, cy])
    rec.add_camera_with_trivial_rig(camera)
    for i, (cam, name) in enumerate(zip(cams, names)):
        w2c = _w2c(cam.c2w)
        if offset is not None:
            w2c[:, 3] = w2c[:, 3] - _rows_times(offset, w2c[:, :3])
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(w2c[:, :3]), w2c[:, 3])
        img = pycolmap.Image(name=name, keypoints=kps[i], camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pose)
    for p in range(len(xyz)):
        if len(tracks[p]) < 1:
            continue
        tr = pycolmap.Track()
        for j, k in tracks[p]:
            tr.add_element(j + 1, k)
        rec.add_point3D(xyz[p] if offset is None else xyz[p] + offset, tr, rgb[p])
    return rec


def write_model(rec, folder: Path, fmt: str) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    if fmt == "text":
        rec.write_text(str(folder))
    else:
        rec.write_binary(str(folder))


def write_png(path: Path, rgb: np.ndarray) -> None:
    h, w, _ = rgb.shape
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise RuntimeError(f"{path}: OpenImageIO cannot write PNG ({oiio.geterror()})")
    spec = oiio.ImageSpec(w, h, 3, oiio.UINT8)
    if not out.open(str(path), spec):
        raise RuntimeError(f"{path}: {out.geterror()}")
    out.write_image(np.ascontiguousarray(rgb))
    out.close()


# -------------------------------------------------------------------------------------------- SfM


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum |s R src + t - dst|^2 (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    E = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        E[2, 2] = -1
    R = U @ E @ Vt
    var = np.mean(np.sum(a * a, 1))
    s = float(np.trace(np.diag(S) @ E) / var) if var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


def pose_errors(est_c2w: dict[str, np.ndarray], true_c2w: dict[str, np.ndarray]):
    """Align estimated camera centres to the truth by a similarity; per-view errors after it."""
    names = sorted(set(est_c2w) & set(true_c2w))
    src = np.array([est_c2w[n][:, 3] for n in names])
    dst = np.array([true_c2w[n][:, 3] for n in names])
    s, R, t = umeyama(src, dst)
    rot, trans = [], []
    for n in names:
        Ra = R @ est_c2w[n][:, :3]
        Ca = s * R @ est_c2w[n][:, 3] + t
        cosang = (np.trace(Ra.T @ true_c2w[n][:, :3]) - 1) / 2
        rot.append(math.degrees(math.acos(min(1.0, max(-1.0, cosang)))))
        trans.append(float(np.linalg.norm(Ca - true_c2w[n][:, 3])))
    return names, (s, R, t), np.array(rot), np.array(trans)


def run_sfm(recipe: Recipe, image_dir: Path, names: list[str], true_c2w: dict[str, np.ndarray], work: Path):
    """pycolmap SIFT + exhaustive matching + incremental mapping with the known intrinsics
    (workers.colmap_sfm, with its thresholds for small images)."""
    import pycolmap

    from workers import colmap_sfm

    fx, fy, cx, cy = intrinsics(recipe)
    group = colmap_sfm.CameraGroup(tuple(names), "PINHOLE", f"{fx!r},{fy!r},{cx!r},{cy!r}")
    settings = colmap_sfm.Settings(thresholds=colmap_sfm.SMALL_IMAGES, refine_intrinsics=False, multiple_models=False,
                                   seed=recipe.seed, threads=2, mapper_threads=1)
    try:
        maps = colmap_sfm.reconstruct(image_dir, [group], work, settings)
    except colmap_sfm.SfmFailed as e:
        raise BadInput(f"sfm: pycolmap's SfM failed on the rendered images: {e}") from None
    if not maps:
        raise BadInput(f"sfm: pycolmap's incremental mapping built no model from {len(names)} views "
                       f"of {recipe.width}x{recipe.height} (try more or larger images)")
    rec = maps[0]
    est = colmap_sfm.registered_c2w(rec)
    if len(est) < 3:
        raise BadInput(f"sfm: pycolmap registered {len(est)} of {len(names)} views (needs >= 3)")
    reg, (s, R, t), rot, trans = pose_errors(est, true_c2w)
    truth_from_sfm = np.eye(4)
    truth_from_sfm[:3, :3] = s * R
    truth_from_sfm[:3, 3] = t
    if recipe.sfm_align:
        rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
    stats = {
        "registered": len(reg), "total": len(names),
        "unregistered": sorted(set(names) - set(reg)),
        "rot_err_deg": {"mean": float(rot.mean()), "median": float(np.median(rot)), "max": float(rot.max())},
        "trans_err_m": {"mean": float(trans.mean()), "median": float(np.median(trans)),
                        "max": float(trans.max())},
        "scale": s, "truth_from_sfm": truth_from_sfm.tolist(), "aligned": recipe.sfm_align,
        "n_points3D": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
    }
    return rec, stats


# -------------------------------------------------------------------------------------------- run


def recipe_json(recipe: Recipe) -> dict:
    """The recipe as synth.json records it: a city's without ``style`` and ``town``, so the
    city's synth.json is byte-identical to the one written before the town existed (parsing it
    back gives the same recipe)."""
    data = to_dict(recipe)
    if recipe.style == "city":
        del data["style"], data["town"]
    if not recipe.appearance.on:  # likewise byte-identical to the synth.json before appearance
        del data["appearance"]
    if not recipe.revisit:  # and to the one before revisits
        del data["revisit"], data["revisit_views"]
    if not recipe.revisit or recipe.revisit_elevation == REVISIT_ELEVATION:  # and before the elevation
        del data["revisit_elevation"]
    return data


def revisit_record(v: Visit, cities: list[City], cams: list[Camera], names: list[str], visit_of: list[int],
                   split: list[str]) -> dict:
    """synth.json's entry of visit back ``v`` (see the module docstring)."""
    before, boxes = cities[v.number - 1], _building_boxes(v.city, v.building)
    new = [n for n, k in zip(names, visit_of) if k == v.number]
    stale = [n for i, (n, k) in enumerate(zip(names, visit_of)) if k < v.number and (
        shows_building(cities[k], cams[i], v.building) or shows_building(v.city, cams[i], v.building))]
    return {"visit": v.number, "building": v.building,
            "center": before.box_c[boxes[before.box_kind[boxes] == 0][0]].tolist(),
            "height_m": [float(before.box_z[boxes, 1].max()), float(v.city.box_z[boxes, 1].max())],
            "wall": v.city.bld["wall"][v.building].tolist(), "views": new,
            "eval": [n for n in new if split[names.index(n)] == "eval"], "stale": stale}


def pycolmap_translation(offset: np.ndarray):
    """The pycolmap.Sim3d that adds ``offset`` to every coordinate."""
    import pycolmap

    return pycolmap.Sim3d(1.0, pycolmap.Rotation3d(np.eye(3)), offset)


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt=None) -> dict:
    """Generate the scene and its capture into ``out`` (see the module docstring)."""
    recipe.validate()
    if inputs:
        raise BadInput(f"synth: takes no inputs, got {sorted(inputs)}")
    out = Path(out)
    t0 = time.perf_counter()
    city = build_city(recipe)
    cams_k = make_cameras(city, recipe)
    visits = later_visits(city, recipe)
    visit_of = [0] * len(cams_k)  # the visit each photo is taken on (its city: cities[visit])
    cities = [city] + [v.city for v in visits]
    for v in visits:
        cams_k += [(c, "revisit") for c in v.cams]
        visit_of += [v.number] * len(v.cams)
    cams = [c for c, _ in cams_k]
    names = [f"{i:04d}.png" for i in range(len(cams))]
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    images, depths = [], []
    t1, c1 = time.perf_counter(), time.process_time()
    looks = [photo_appearance(recipe.appearance, i) for i in range(len(cams))] if recipe.appearance.on else None
    for i, (cam, name) in enumerate(zip(cams, names)):
        rgb, depth = render(cities[visit_of[i]], recipe, cam,
                            None if looks is None else (2.0 ** looks[i][0]) * looks[i][1])
        write_png(out / "images" / name, rgb)
        np.save(out / "depth" / (Path(name).stem + ".npy"), depth)
        images.append(rgb)
        depths.append(depth)
    render_s, render_cpu_s = time.perf_counter() - t1, time.process_time() - c1

    kinds = [k for _, k in cams_k]
    first = {v: visit_of.index(v) for v in set(visit_of)}  # a visit's first photo

    def held_out(i: int, kind: str) -> bool:
        if kind == "offpath":
            return True
        if not recipe.eval_every:
            return False
        if visit_of[i] == 0:
            return i % recipe.eval_every == 0
        return (i - first[visit_of[i]]) % REVISIT_EVAL_EVERY == 0

    split = ["eval" if held_out(i, k) else "train" for i, k in enumerate(kinds)]
    true_c2w = {n: c.c2w for n, c in zip(names, cams)}
    offset = georef_offset(recipe)
    sfm_stats = None
    if recipe.sfm:
        with tempfile.TemporaryDirectory(prefix="synth_sfm_") as tmp:
            rec, sfm_stats = run_sfm(recipe, out / "images", names, true_c2w, Path(tmp))
            if offset is not None:
                rec.transform(pycolmap_translation(offset))
            write_model(rec, out / "sparse", recipe.colmap_format)
        n_points = sfm_stats["n_points3D"]
        print(f"sfm: registered {sfm_stats['registered']}/{sfm_stats['total']} views; pose error after "
              f"similarity alignment: rotation mean {sfm_stats['rot_err_deg']['mean']:.3f} deg "
              f"(max {sfm_stats['rot_err_deg']['max']:.3f}), translation mean "
              f"{sfm_stats['trans_err_m']['mean']:.3f} m (max {sfm_stats['trans_err_m']['max']:.3f})")
    else:
        xyz, rgb, kps, tracks = sample_points(recipe, cams, depths, images, city.extent,
                                              [i for i, k in enumerate(kinds) if k != "offpath"])
        rec = build_reconstruction(recipe, cams, names, xyz, rgb, kps, tracks, offset)
        write_model(rec, out / "sparse", recipe.colmap_format)
        n_points = int(rec.num_points3D())

    fx, fy, cx, cy = intrinsics(recipe)
    world_from_source = np.eye(4)
    if offset is not None:
        world_from_source[:3, 3] = 0.0 - offset
    meta = {
        "format": FORMAT,
        "stage_version": VERSION,
        "recipe": recipe_json(recipe),
        "units": "m",
        "up": [0.0, 0.0, 1.0],
        "ground_z": 0.0,
        "world_from_source": world_from_source.tolist(),
        "bounds": cities[-1].bounds(),
        "sun": city.sun.tolist(),
        "camera": {"model": "PINHOLE", "width": recipe.width, "height": recipe.height,
                   "fx": fx, "fy": fy, "cx": cx, "cy": cy},
        "images": [{"name": n, "image_id": i + 1, "depth": f"depth/{Path(n).stem}.npy", "split": s,
                    "kind": k, "c2w": c.c2w.tolist(), **({"visit": visit_of[i]} if visit_of[i] else {}),
                    **({} if looks is None else {"exposure_stops": looks[i][0],
                                                 "white_balance": [float(v) for v in looks[i][1]]})}
                   for i, (n, s, (c, k)) in enumerate(zip(names, split, cams_k))],
        "eval": [n for n, s in zip(names, split) if s == "eval"],
        "sparse": {"format": recipe.colmap_format, "poses": "sfm" if recipe.sfm else "truth",
                   "n_points3D": n_points},
        "scene": {"n_buildings": city.n_buildings, "n_boxes": int(len(city.box_c)),
                  "n_trees": int(len(city.ell_c)), "n_glossy": int(city.bld["glossy"].sum())},
    }
    if sfm_stats is not None:
        meta["sfm"] = sfm_stats
    if recipe.style == "town":
        meta["eval_offpath"] = [n for n, k in zip(names, kinds) if k == "offpath"]
    if visits:
        meta["revisit"] = [revisit_record(v, cities, cams, names, visit_of, split) for v in visits]
    write_json(out / "synth.json", meta)
    metrics = {"n_images": len(cams), "n_eval": meta["eval"].__len__(), "n_points3D": n_points,
               "render_s": round(render_s, 3),
               "render_cpu_s": round(render_cpu_s, 3), "wall_s": round(time.perf_counter() - t0, 3)}
    if recipe.style == "town":
        metrics["n_eval_offpath"] = len(meta["eval_offpath"])
    if visits:
        metrics["n_revisit_views"] = sum(len(v.cams) for v in visits)
    if sfm_stats is not None:
        metrics.update({"sfm_registered": sfm_stats["registered"],
                        "sfm_rot_err_deg": sfm_stats["rot_err_deg"]["mean"],
                        "sfm_trans_err_m": sfm_stats["trans_err_m"]["mean"]})
    return metrics


# -------------------------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m workers.synth",
        description="Generate the procedural city: images/, depth/, sparse/ (COLMAP) and synth.json.",
        epilog="recipe keys (YAML file or --set KEY=VALUE):\n" + describe(Recipe, "  "),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output folder (created; must be empty unless --overwrite)")
    add_recipe_args(p)
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--sfm", action="store_true", default=None, help="estimate the poses with pycolmap's SfM")
    p.add_argument("--colmap-format", choices=["binary", "text"], help="COLMAP model format")
    p.add_argument("--overwrite", action="store_true", help="empty the output folder first")
    args = p.parse_args(argv)

    def body() -> dict:
        recipe = load_recipe(Recipe, args.recipe, args.set, "synth",
                             extra={"seed": args.seed, "sfm": args.sfm, "colmap_format": args.colmap_format})
        out = Path(args.out)
        if args.overwrite and out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        return run(recipe, {}, empty_output(out))

    return cli_result(body)


if __name__ == "__main__":
    sys.exit(main())
