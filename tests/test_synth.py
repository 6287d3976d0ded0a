"""The procedural city (workers/synth.py): determinism, COLMAP round trips, depth against the
geometry, non-repeating textures, the capture, bad recipes, and (slow) pycolmap's own SfM; the
town style: its grid layout and facades, off-path eval views, the georeferenced model, the
SfM-like sparse points, and the city's output pinned to its bytes from before the town."""

from __future__ import annotations

import OpenImageIO as oiio  # noqa: F401  (before pycolmap)

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from workers import synth
from workers.common import BadInput, parse

TINY = {
    "seed": 3, "n_buildings": 10, "n_trees": 12, "width": 40, "height": 30, "supersample": 1,
    "points_per_image": 24,
    "capture": {"circles": 2, "images_per_circle": 4, "street_views": 1},
}


def tiny(**over) -> synth.Recipe:
    return _recipe(TINY, over)


def _recipe(base: dict, over: dict) -> synth.Recipe:
    """``base`` with ``over`` merged in (one level deep), parsed as a synth recipe."""
    data = json.loads(json.dumps(base))
    for k, v in over.items():
        if isinstance(v, dict):
            data.setdefault(k, {}).update(v)
        else:
            data[k] = v
    return parse(synth.Recipe, data, "synth")


@pytest.fixture(scope="module")
def tiny_out(tmp_path_factory) -> tuple[synth.Recipe, Path, dict]:
    recipe = tiny()
    out = tmp_path_factory.mktemp("synth_a")
    metrics = synth.run(recipe, {}, out)
    return recipe, out, metrics


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _meta(out: Path) -> dict:
    return json.loads((out / "synth.json").read_text())


# ------------------------------------------------------------------------------------ layout, determinism


def test_layout_and_metrics(tiny_out):
    recipe, out, metrics = tiny_out
    meta = _meta(out)
    n = recipe.n_images
    assert n == 9 and metrics["n_images"] == n
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"{i:04d}.png" for i in range(n)]
    assert sorted(p.name for p in (out / "depth").iterdir()) == [f"{i:04d}.npy" for i in range(n)]
    assert {"cameras.bin", "images.bin", "points3D.bin"} <= {p.name for p in (out / "sparse").iterdir()}
    assert meta["format"] == "cityweb.synth/1" and meta["recipe"]["seed"] == 3
    assert [im["name"] for im in meta["images"]] == [f"{i:04d}.png" for i in range(n)]
    assert meta["eval"] == ["0000.png", "0008.png"]            # every 8th view
    assert [im["split"] for im in meta["images"]].count("eval") == 2
    assert [im["kind"] for im in meta["images"]] == ["aerial"] * 8 + ["street"]
    img = oiio.ImageBuf(str(out / "images" / "0000.png"))
    spec = img.spec()
    assert (spec.width, spec.height, spec.nchannels, spec.format) == (40, 30, 3, oiio.TypeDesc("uint8"))
    depth = np.load(out / "depth" / "0000.npy")
    assert depth.dtype == np.float32 and depth.shape == (30, 40)


def test_same_seed_same_bytes_other_seed_differs(tiny_out, tmp_path):
    recipe, out, _ = tiny_out
    again = tmp_path / "b"
    synth.run(recipe, {}, again)
    a, b = _files(out), _files(again)
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    other = tmp_path / "c"
    synth.run(dataclasses.replace(recipe, seed=4), {}, other)
    assert (other / "images" / "0001.png").read_bytes() != a["images/0001.png"]


# ----------------------------------------------------------------------------------------------- COLMAP


def _check_model(model_dir: Path, out: Path, recipe: synth.Recipe) -> None:
    rec = pycolmap.Reconstruction(str(model_dir))
    meta = _meta(out)
    assert rec.num_cameras() == 1 and rec.num_images() == recipe.n_images
    cam = rec.camera(1)
    assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (recipe.width, recipe.height)
    c = meta["camera"]
    assert np.allclose(cam.params, [c["fx"], c["fy"], c["cx"], c["cy"]], rtol=0, atol=1e-12)
    by_name = {im["name"]: im for im in meta["images"]}
    for _, img in rec.images.items():
        truth = np.array(by_name[img.name]["c2w"])
        assert img.image_id == by_name[img.name]["image_id"] and img.has_pose
        w2c = img.cam_from_world().matrix()
        expect = np.concatenate([truth[:, :3].T, -truth[:, :3].T @ truth[:, 3:]], 1)
        assert np.abs(w2c - expect).max() < 1e-9
        assert np.abs(img.cam_from_world().inverse().matrix() - truth).max() < 1e-9
    assert rec.num_points3D() > 0 and rec.num_points3D() == meta["sparse"]["n_points3D"]
    multi = 0
    for pid, pt in rec.points3D.items():
        elems = pt.track.elements
        multi += len(elems) > 1
        for el in elems:
            img = rec.image(el.image_id)
            assert img.points2D[el.point2D_idx].point3D_id == pid
            uv = img.project_point(pt.xyz)
            assert np.abs(uv - img.points2D[el.point2D_idx].xy).max() < 1e-6
    assert multi > 0.5 * rec.num_points3D()          # tracks span several views
    assert rec.compute_mean_reprojection_error() < 1e-6


def test_colmap_binary_round_trip(tiny_out):
    recipe, out, _ = tiny_out
    _check_model(out / "sparse", out, recipe)


def test_colmap_text_round_trip(tmp_path):
    recipe = tiny(colmap_format="text", capture={"circles": 1, "street_views": 0})
    synth.run(recipe, {}, tmp_path)
    names = {p.name for p in (tmp_path / "sparse").iterdir()}
    assert {"cameras.txt", "images.txt", "points3D.txt"} <= names and not any(n.endswith(".bin") for n in names)
    _check_model(tmp_path / "sparse", tmp_path, recipe)


# ------------------------------------------------------------------------------------------------- depth


def _surface_distance(city: synth.City, p: np.ndarray) -> np.ndarray:
    """Distance of points (N, 3) to the nearest primitive surface, computed without ray casting."""
    best = np.abs(p[:, 2])                                            # ground plane
    for b in range(len(city.box_c)):
        c, s = city.box_cs[b]
        dx, dy = p[:, 0] - city.box_c[b, 0], p[:, 1] - city.box_c[b, 1]
        q = np.stack([np.abs(c * dx + s * dy) - city.box_h[b, 0], np.abs(-s * dx + c * dy) - city.box_h[b, 1],
                      np.abs(p[:, 2] - city.box_z[b].mean()) - (city.box_z[b, 1] - city.box_z[b, 0]) / 2], -1)
        sdf = np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)
        best = np.minimum(best, np.abs(sdf))
    for e in range(len(city.ell_c)):
        k = np.linalg.norm((p - city.ell_c[e]) / city.ell_r[e], axis=-1)
        best = np.minimum(best, np.abs(k - 1) * city.ell_r[e].min())   # exact on the surface
    return best


def test_depth_lies_on_the_geometry(tiny_out):
    recipe, out, _ = tiny_out
    city = synth.build_city(recipe)
    meta = _meta(out)
    c = meta["camera"]
    rng = np.random.default_rng(0)
    n_sky = n_hit = 0
    for im in meta["images"]:
        depth = np.load(out / im["depth"]).astype(np.float64)
        c2w = np.array(im["c2w"])
        v, u = np.mgrid[0:recipe.height, 0:recipe.width]
        ray = np.stack([(u + 0.5 - c["cx"]) / c["fx"], (v + 0.5 - c["cy"]) / c["fy"], np.ones(u.shape)], -1)
        d = ray.reshape(-1, 3) @ c2w[:, :3].T
        z = depth.ravel()
        sky = ~np.isfinite(z)
        assert np.all(d[sky, 2] >= 0)                  # only rays that never reach the ground see sky
        n_sky += sky.sum()
        pick = rng.choice(np.flatnonzero(~sky), size=40, replace=False)
        p = c2w[:, 3] + z[pick, None] * d[pick]
        dist = _surface_distance(city, p)
        assert np.all(dist < 1e-5 * z[pick] + 1e-4), dist.max()
        n_hit += len(pick)
    assert n_sky > 0 and n_hit > 0


def test_culled_cast_equals_brute_force():
    recipe = tiny()
    city = synth.build_city(recipe)
    cams = [c for c, _ in synth.make_cameras(city, recipe)]
    for cam in (cams[0], cams[-1]):                       # aerial and street level
        D, t, *_ = synth.cast(city, cam, 1)
        best = np.where(D[..., 2] < 0, -cam.C[2] / np.minimum(D[..., 2], -1e-300), np.inf)
        for b in range(len(city.box_c)):
            best = np.minimum(best, synth._box_slab(city, b, cam.C, D)[0])
        for e in range(len(city.ell_c)):
            best = np.minimum(best, synth._ell_hit(city, e, cam.C, D))
        assert np.array_equal(best, t)


# -------------------------------------------------------------------------------------------- textures


def _autocorr(a: np.ndarray) -> np.ndarray:
    """Normalized autocorrelation over lags up to half the size (each lag by its overlap)."""
    a = a - a.mean()
    n0, n1 = a.shape
    f = np.fft.fft2(a, s=(2 * n0, 2 * n1))
    c = np.fft.ifft2(np.abs(f) ** 2).real
    cnt = np.fft.ifft2(np.abs(np.fft.fft2(np.ones_like(a), s=(2 * n0, 2 * n1))) ** 2).real
    c = np.fft.fftshift(c / np.maximum(cnt, 1) / a.var())
    return c[n0 // 2: n0 // 2 + n0, n1 // 2: n1 // 2 + n1]


def _peak_off_zero(a: np.ndarray, step: float, min_lag: float) -> float:
    c = _autocorr(a)
    n0, n1 = a.shape
    yy, xx = np.mgrid[0:n0, 0:n1]
    lag = np.hypot((yy - n0 // 2) * step, (xx - n1 // 2) * step)
    return float(c[lag > min_lag].max())


def test_ground_texture_does_not_repeat():
    recipe = synth.Recipe()
    city = synth.build_city(recipe)
    step, n = 0.5, 192
    xs = -48 + step * np.arange(n)
    x, y = np.meshgrid(xs, xs)
    lum = synth.ground_albedo(city, x.ravel(), y.ravel(), recipe.seed).reshape(n, n, 3) @ [0.3, 0.59, 0.11]
    k = 5                                                   # high-pass: what a descriptor sees
    pad = np.pad(lum, k // 2, mode="edge")
    blur = np.lib.stride_tricks.sliding_window_view(pad, (k, k)).mean((-1, -2))
    for img in (lum, lum - blur):
        assert _peak_off_zero(img, step, 6.0) < 0.6
        control = np.tile(img[:32, :32], (6, 6))            # a tiled texture is caught
        assert _peak_off_zero(control, step, 6.0) > 0.95
    noise = synth.fbm2(x, y, 13, 9.0, 5)
    assert _peak_off_zero(noise, step, 10.0) < 0.3


def test_facades_do_not_repeat():
    recipe = synth.Recipe()
    city = synth.build_city(recipe)
    tall = np.flatnonzero(city.box_kind < 2)
    b = tall[np.argmax((city.box_z[tall, 1] - city.box_z[tall, 0]) * city.box_h[tall, 1])]
    step = 0.1
    us = np.arange(0, 2 * city.box_h[b, 1], step)
    vs = np.arange(0, city.box_z[b, 1] - city.box_z[b, 0], step)
    u, v = np.meshgrid(us, vs)
    alb, win = synth.facade_albedo(city, recipe.seed, np.full(u.size, b), np.zeros(u.size, int), u.ravel(), v.ravel())
    lum = (alb @ [0.3, 0.59, 0.11]).reshape(u.shape)
    assert _peak_off_zero(lum, step, 1.0) < 0.6
    # Per-window colours come from a hash: many distinct window colours on one face.
    colours = np.unique(np.round(alb[win], 3), axis=0)
    assert len(colours) > 50


def test_hash_and_noise_have_no_period():
    x = np.arange(0, 4096)
    h = synth.hash01(0, x, 7)
    assert 0.45 < h.mean() < 0.55 and len(np.unique(h)) == len(h)
    for period in (1, 2, 64, 256, 1024):
        assert not np.allclose(h[:-period], h[period:])


# -------------------------------------------------------------------------------------- scene, capture


def test_default_recipe_is_the_toycity():
    recipe = synth.Recipe()
    assert 40 <= recipe.n_images <= 64 and (recipe.width, recipe.height) == (160, 120)
    city = synth.build_city(recipe)
    assert city.n_buildings >= 16 and len(city.ell_c) >= 20 and city.bld["glossy"].sum() >= 4
    heights = city.box_z[city.box_kind < 2, 1]
    assert heights.max() - heights.min() > 25
    bounds = city.bounds()
    assert bounds["max"][0] - bounds["min"][0] == pytest.approx(200.0)
    cams = synth.make_cameras(city, recipe)
    alt = sorted({round(c.C[2] / 10) for c, _ in cams})
    assert len(alt) >= 3                                    # several altitudes
    for cam, _ in cams:
        assert np.allclose(cam.R.T @ cam.R, np.eye(3), atol=1e-12) and np.linalg.det(cam.R) > 0
        fwd = cam.R[:, 2]
        assert fwd[2] < -0.2                                # looking down at the city
        to_centre = -cam.C / np.linalg.norm(cam.C)
        assert fwd @ to_centre > 0.9
        assert synth._inside_any(city, cam.C, 0.0) is None


def test_glossy_surfaces_are_view_dependent():
    recipe = synth.Recipe()
    city = synth.build_city(recipe)
    L = city.sun

    def roof_colour(building: int, view: np.ndarray) -> np.ndarray:
        b = int(np.flatnonzero((city.box_owner == building) & (city.box_kind < 2))[-1])
        hx, hy = city.box_h[b] * 0.3
        p = np.array([city.box_c[b, 0], city.box_c[b, 1], city.box_z[b, 1]])
        p[:2] += [city.box_cs[b, 0] * hx - city.box_cs[b, 1] * hy, city.box_cs[b, 1] * hx + city.box_cs[b, 0] * hy]
        o = p + 50 * view
        col = synth.shade(city, dataclasses.replace(recipe, shadows=False), o, -view[None], np.array([50.0]),
                          np.array([synth.BOX]), np.array([b]), np.array([4]))
        return col[0]

    mirror = np.array([-L[0], -L[1], L[2]])            # the sun reflected by a horizontal roof
    away = np.array([-mirror[0], -mirror[1], mirror[2]])
    glossy = int(np.flatnonzero(city.bld["glossy"])[0])
    matte = int(np.flatnonzero(~city.bld["glossy"])[0])
    assert np.abs(roof_colour(glossy, mirror) - roof_colour(glossy, away)).max() > 0.3
    assert np.allclose(roof_colour(matte, mirror), roof_colour(matte, away))


def test_street_views_and_sky(tiny_out):
    recipe, out, _ = tiny_out
    meta = _meta(out)
    street = [im for im in meta["images"] if im["kind"] == "street"]
    assert len(street) == 1
    c2w = np.array(street[0]["c2w"])
    assert c2w[2, 3] == pytest.approx(recipe.capture.street_height_m)
    depth = np.load(out / street[0]["depth"])
    assert np.isinf(depth).any() and np.isfinite(depth).any()


# ------------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize("data,key", [
    ({"extent_m": -5}, "extent_m"),
    ({"width": 0}, "width"),
    ({"height_range_m": [30, 10]}, "height_range_m"),
    ({"footprint_m": [-1, 10]}, "footprint_m"),
    ({"n_trees": -1}, "n_trees"),
    ({"n_buildings": -2}, "n_buildings"),
    ({"glossy_fraction": 1.5}, "glossy_fraction"),
    ({"capture": {"circles": 0, "street_views": 0}}, "capture"),
    ({"capture": {"images_per_circle": -1}}, "capture.images_per_circle"),
    ({"capture": {"altitude_m": [-10, 50]}}, "capture.altitude_m"),
    ({"eval_every": 1}, "eval_every"),
    ({"colmap_format": "xml"}, "colmap_format"),
    ({"fov_deg": "wide"}, "fov_deg"),
    ({"colour": "red"}, "colour"),
    ({"style": "village"}, "style"),
    ({"town": {"grid": 0}}, "town.grid"),
    ({"town": {"footprint_m": [10, 25]}}, "town.footprint_m"),
    ({"town": {"street_m": 30}}, "town.street_m"),
    ({"town": {"texture_fraction": 0}}, "town.texture_fraction"),
    ({"town": {"offpath_altitude_m": 0}}, "town.offpath_altitude_m"),
    ({"town": {"offset_m": [1, 2]}}, "town.offset_m"),
])
def test_bad_recipe_is_one_line(data, key):
    with pytest.raises(BadInput) as e:
        parse(synth.Recipe, data, "synth")
    msg = str(e.value)
    assert "\n" not in msg and key in msg


def test_bad_direct_recipe_and_overfull_city(tmp_path):
    with pytest.raises(BadInput, match="extent_m"):
        synth.run(synth.Recipe(extent_m=-1.0), {}, tmp_path)
    assert not any(tmp_path.iterdir())                      # nothing written
    with pytest.raises(BadInput, match="n_buildings.*do not fit"):
        synth.build_city(synth.Recipe(extent_m=60.0, n_buildings=40, footprint_m=(20.0, 25.0)))
    with pytest.raises(BadInput, match="no inputs"):
        synth.run(tiny(), {"x": tmp_path}, tmp_path)


def test_cli(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        synth.main(["--help"])
    assert e.value.code == 0
    help_text = capsys.readouterr().out
    assert "capture" in help_text and "images_per_circle" in help_text and "colmap_format" in help_text
    assert synth.main([str(tmp_path / "x"), "--set", "width=-3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "width" in err and "\n" not in err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "f").write_text("x")
    assert synth.main([str(tmp_path / "full")]) == 2
    assert "not empty" in capsys.readouterr().err
    out = tmp_path / "ok"
    args = [str(out), "--seed", "5", "--colmap-format", "text"]
    for k, v in [("n_buildings", 4), ("n_trees", 3), ("width", 16), ("height", 12), ("supersample", 1),
                 ("capture.circles", 1), ("capture.images_per_circle", 2), ("points_per_image", 4)]:
        args += ["--set", f"{k}={v}"]
    assert synth.main(args) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["n_images"] == 2
    assert (out / "sparse" / "images.txt").exists() and _meta(out)["recipe"]["seed"] == 5


# ------------------------------------------------------------------------------------------------ SfM


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    dst = 2.5 * src @ q.T + [1.0, -2.0, 3.0]
    s, r, t = synth.umeyama(src, dst)
    assert s == pytest.approx(2.5) and np.allclose(r, q) and np.allclose(t, [1, -2, 3])


@pytest.mark.slow
def test_sfm_recovers_the_poses(tmp_path):
    recipe = parse(synth.Recipe, {
        "seed": 1, "n_buildings": 16, "n_trees": 30, "sfm": True,
        "capture": {"circles": 1, "images_per_circle": 24, "altitude_m": [85, 85], "radius_m": [115, 115]},
    }, "synth")
    metrics = synth.run(recipe, {}, tmp_path)
    meta = _meta(tmp_path)
    assert meta["sparse"]["poses"] == "sfm"
    assert metrics["sfm_registered"] >= 18
    assert meta["sfm"]["rot_err_deg"]["median"] < 3.0 and meta["sfm"]["trans_err_m"]["median"] < 5.0
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert rec.num_reg_images() == metrics["sfm_registered"]
    # Aligned onto the true frame: centres near the truth.
    truth = {im["name"]: np.array(im["c2w"]) for im in meta["images"]}
    err = [np.linalg.norm(img.projection_center() - truth[img.name][:, 3])
           for _, img in rec.images.items() if img.has_pose]
    assert np.median(err) < 5.0


# ----------------------------------------------------------------------------------------------- town

# The city's tiny output: sha256 over "path\0sha256(file)\n" of every file in path order (images,
# depth, sparse/*.bin, synth.json). Its images and depth maps are as they were before the town style
# existed; the float64 poses and points changed in their last bits once synth stopped using BLAS for
# them (the digest had depended on the CPU's BLAS kernel: see test_output_does_not_depend_on_the_blas_kernel).
TINY_CITY_DIGEST = "94504353c6d9c567f08656f9f0b1f367f07248a9832e6899995b43a38306287c"

TOWN = {
    "style": "town", "seed": 2, "width": 40, "height": 30, "supersample": 1,
    "capture": {"circles": 2, "images_per_circle": 4, "altitude_m": [70.0, 120.0], "radius_m": [105.0, 150.0]},
    "town": {"offpath_views": 3, "points_per_image": 20},
}


def town(**over) -> synth.Recipe:
    return _recipe(TOWN, over)


@pytest.fixture(scope="module")
def town_out(tmp_path_factory) -> tuple[synth.Recipe, Path, dict]:
    recipe = town()
    out = tmp_path_factory.mktemp("town_a")
    return recipe, out, synth.run(recipe, {}, out)


def _tree_digest(folder: Path) -> str:
    h = hashlib.sha256()
    for rel, data in sorted(_files(folder).items()):
        h.update(f"{rel}\0{hashlib.sha256(data).hexdigest()}\n".encode())
    return h.hexdigest()


@pytest.mark.slow
def test_output_does_not_depend_on_the_blas_kernel(tmp_path):
    """OpenBLAS picks its kernel by CPU; with an older one forced, synth writes the same bytes (on an
    AVX-512 machine np.linalg.norm and @ gave other last bits for the poses than with AVX2)."""
    code = ("import sys, hashlib; sys.path[:0] = [sys.argv[1], sys.argv[2]]; import test_synth as ts; "
            "from pathlib import Path; from workers import synth; out = Path(sys.argv[3]); "
            "synth.run(ts.tiny(), {}, out); print(ts._tree_digest(out))")
    got = set()
    for core in ("", "Haswell", "Sandybridge"):
        env = {**os.environ, "OPENBLAS_CORETYPE": core} if core else dict(os.environ)
        p = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent), str(Path(__file__).parents[1]),
                            str(tmp_path / (core or "native"))], capture_output=True, text=True, env=env, timeout=300)
        assert p.returncode == 0, p.stderr[-2000:]
        got.add(p.stdout.split()[-1])
    assert got == {TINY_CITY_DIGEST}


def test_city_output_is_unchanged_by_the_town(tiny_out):
    recipe, out, _ = tiny_out
    assert recipe.style == "city"
    assert _tree_digest(out) == TINY_CITY_DIGEST
    recorded = _meta(out)["recipe"]
    assert "style" not in recorded and "town" not in recorded
    assert parse(synth.Recipe, recorded, "synth") == recipe


def test_town_is_a_grid_of_box_buildings(town_out):
    recipe, out, _ = town_out
    t = recipe.town
    city = synth.build_city(recipe)
    assert city.style == "town" and city.n_buildings == t.grid ** 2 == 49
    bld = np.flatnonzero(city.box_kind < 2)
    assert len(bld) == 49 and np.all(city.box_kind[bld] == 0) and np.all(city.box_cs[bld] == [1.0, 0.0])
    half = t.grid * t.pitch_m / 2
    cell = (city.box_c[bld] + half) / t.pitch_m - 0.5               # lattice coordinates
    assert sorted(map(tuple, np.round(cell).astype(int).tolist())) == [(i, j) for i in range(7) for j in range(7)]
    # Off the asphalt: every building inside its cell minus the half streets.
    room = (t.pitch_m - t.street_m) / 2
    assert np.all(np.abs(cell - np.round(cell)) * t.pitch_m + city.box_h[bld] <= room + 1e-9)
    sides = 2 * city.box_h[bld]
    assert sides.min() >= t.footprint_m[0] and sides.max() <= t.footprint_m[1]
    heights = city.box_z[bld, 1]
    assert heights.min() >= 8.0 and heights.max() <= 60.0 and heights.max() - heights.min() > 35
    assert len(city.roads) == 2 * (t.grid + 1) and city.bounds()["max"][0] == pytest.approx(half)
    assert len(city.ell_c) == t.n_trees and 0 < city.bld["glossy"].sum() < 49
    for p in city.ell_c:                                              # trees between the buildings
        assert min(synth._rect_point_dist(city.box_c[b], city.box_cs[b], city.box_h[b], p[:2]) for b in bld) > 0.8
        assert np.min(np.abs(np.concatenate([p[0] - city.roads[:, 0], p[1] - city.roads[:, 1]]))) > t.street_m / 2
    # The views see buildings.
    seen = [np.mean(np.load(out / im["depth"]) < 200) for im in _meta(out)["images"]]
    assert min(seen) > 0.2


def test_town_facades_are_high_contrast_window_grids():
    recipe = town()
    city = synth.build_city(recipe)
    b = int(np.argmax(city.box_z[:, 1] * (city.box_kind == 0)))
    top = city.box_z[b, 1]
    u, v = np.meshgrid(np.arange(0, 2 * city.box_h[b, 1], 0.05), np.arange(0, top, 0.05))
    alb, win = synth.town_facade_albedo(city, recipe.seed, np.full(u.size, b), np.zeros(u.size, int),
                                        u.ravel(), v.ravel())
    lum = alb @ [0.3, 0.59, 0.11]
    assert np.percentile(lum[~win], 5) > 8 * np.percentile(lum[win], 95)      # dark glass, bright wall
    rows = win.reshape(u.shape).any(1).astype(int)                            # one window row a floor
    n_rows = int(np.sum(np.diff(rows) == 1) + rows[0])
    fh = city.bld["floor_h"][city.box_owner[b]]
    assert abs(fh - 3.5) <= 0.2 and n_rows in (int(top // fh), int(top // fh) + 1)


def test_town_offpath_views_are_eval_only(town_out, tmp_path):
    from workers import ingest

    recipe, out, metrics = town_out
    meta = _meta(out)
    t = recipe.town
    n = recipe.n_images
    assert n == 8 + 3 and metrics["n_images"] == n and metrics["n_eval_offpath"] == 3
    offpath = [im for im in meta["images"] if im["kind"] == "offpath"]
    assert meta["eval_offpath"] == [im["name"] for im in offpath] == [f"{i:04d}.png" for i in (8, 9, 10)]
    assert meta["eval"] == ["0000.png", *meta["eval_offpath"]]      # interleaved, then off-path
    city = synth.build_city(recipe)
    for im in meta["images"]:
        c2w = np.array(im["c2w"])
        C, fwd = c2w[:, 3], c2w[:, 2]
        radius = np.hypot(C[0], C[1])
        if im["kind"] == "offpath":
            assert im["split"] == "eval"
            assert radius == pytest.approx(t.offpath_radius_m, abs=1e-9)
            assert C[2] == pytest.approx(t.offpath_altitude_m, abs=1e-9)
            assert fwd @ (-C / np.linalg.norm(C)) == pytest.approx(1.0, abs=1e-12)   # at the centre
            assert synth._clearance(city, C) >= synth._OFFPATH_CLEAR_M
        else:
            assert im["kind"] == "aerial" and radius > 90 and C[2] > 60
    scene = ingest.run(parse(ingest.Recipe, {}, "ingest"), {"source": out}, tmp_path / "scene")
    assert scene["n_eval"] == 4
    split = {c["name"]: c["split"] for c in json.loads((tmp_path / "scene" / "scene.json").read_text())["cameras"]}
    assert all(split[name] == "eval" for name in meta["eval_offpath"])
    loaded = ingest.Scene.load(tmp_path / "scene")  # the scene keeps which eval views are off-path
    assert [c.name for c in loaded.eval_offpath] == meta["eval_offpath"]
    assert [c.name for c in loaded.eval_interleaved] == ["0000.png"]


def test_town_model_is_georeferenced(town_out):
    recipe, out, _ = town_out
    meta = _meta(out)
    offset = np.array(recipe.town.offset_m)
    assert offset.tolist() == [500000.0, 4000000.0, 0.0]
    assert np.array_equal(np.array(meta["world_from_source"])[:3, 3], -offset)
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    truth = {im["name"]: np.array(im["c2w"]) for im in meta["images"]}
    assert rec.num_images() == recipe.n_images
    for _, img in rec.images.items():
        c2w = img.cam_from_world().inverse().matrix()
        assert np.abs(c2w[:, :3] - truth[img.name][:, :3]).max() < 1e-12
        assert np.abs(c2w[:, 3] - offset - truth[img.name][:, 3]).max() < 1e-6
    xyz = np.array([pt.xyz for _, pt in rec.points3D.items()])
    assert np.all(np.abs(xyz[:, :2]).min(0) > offset[:2] - 1000)          # all shifted
    local = xyz - offset
    dist = _surface_distance(synth.build_city(recipe), local)
    assert dist.max() < 1e-4
    assert rec.compute_mean_reprojection_error() < 1e-6


def test_town_points_are_few_and_on_texture(town_out):
    recipe, out, _ = town_out
    meta = _meta(out)
    rec = pycolmap.Reconstruction(str(out / "sparse"))
    n_capture = recipe.n_images - recipe.n_offpath
    assert 0.5 * n_capture * 20 <= rec.num_points3D() <= n_capture * 20   # town.points_per_image a view
    offpath_ids = {im["image_id"] for im in meta["images"] if im["kind"] == "offpath"}
    scores = {}
    for im in meta["images"]:
        score = synth.texture_score(oiio.ImageBuf(str(out / "images" / im["name"])).get_pixels(oiio.UINT8))
        scores[im["image_id"]] = (score, np.sort(score[np.isfinite(np.load(out / im["depth"]))]))
    ranks, multi = [], 0
    for _, pt in rec.points3D.items():
        seed = None
        for el in pt.track.elements:
            xy = rec.image(el.image_id).points2D[el.point2D_idx].xy - 0.5
            if np.abs(xy - np.round(xy)).max() < 1e-9:                  # the seed: a pixel centre
                seed = el.image_id, int(round(xy[1])), int(round(xy[0]))
                break
        assert seed is not None and seed[0] not in offpath_ids          # seeded in a capture view
        score, ordered = scores[seed[0]]
        value = score[seed[1], seed[2]]
        assert value >= synth._MIN_TEXTURE                               # never on a flat pixel
        ranks.append(np.searchsorted(ordered, value) / len(ordered))
        multi += pt.track.length() > 1
    assert np.median(ranks) > 0.7                 # among the most textured (uniform seeding: 0.5)
    assert multi > 0.5 * rec.num_points3D()


def test_town_same_seed_same_bytes(town_out, tmp_path):
    recipe, out, _ = town_out
    synth.run(recipe, {}, tmp_path / "b")
    assert _tree_digest(tmp_path / "b") == _tree_digest(out)
    synth.run(dataclasses.replace(recipe, seed=5), {}, tmp_path / "c")
    assert (tmp_path / "c" / "images" / "0001.png").read_bytes() != (out / "images" / "0001.png").read_bytes()


def test_town_config():
    from orchestrator import config

    root = Path(__file__).resolve().parents[1] / "configs"
    cfg, _ = config.load(root / "town.yaml")
    toy, _ = config.load(root / "toycity.yaml")
    r = cfg.source.synth
    assert cfg.name == "town" and r.style == "town" and (r.width, r.height) == (200, 150)
    assert r.n_images == 72 + 8 and r.capture.circles == 2 and r.town.offpath_views == 8
    for section in ("train", "lod", "refine", "bake", "partition", "store"):
        assert getattr(cfg, section) == getattr(toy, section), section
