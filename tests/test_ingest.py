"""ingest: source formats, normalization invariance, split, Camera API, bad input."""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from conftest import World, aerial_world, look_at, random_similarity, street_world, write_colmap, write_png
from workers import ingest
from workers.common import BadInput, parse


def ingest_to(src: Path, out: Path, **recipe) -> ingest.Scene:
    ingest.run(parse(ingest.Recipe, recipe, "ingest"), {"source": src}, out)
    return ingest.Scene.load(out)


def centres(scene: ingest.Scene) -> np.ndarray:
    return np.array([c.center for c in scene.cameras])


def pairwise(X: np.ndarray) -> np.ndarray:
    return np.linalg.norm(X[:, None] - X[None], axis=-1)


# ------------------------------------------------------------------------------ source formats


def test_colmap_binary_text_and_transforms_json_give_the_same_scene(make_capture, tmp_path):
    rng = np.random.default_rng(3)
    world = aerial_world(seed=3).transformed(*random_similarity(rng, max_t=1e5))
    variants = [("bin", "sparse"), ("txt", "sparse/0"), ("bin", "root"), ("nerfstudio", "sparse")]
    scenes = []
    for k, (fmt, layout) in enumerate(variants):
        cap = make_capture(world, fmt=fmt, layout=layout)
        scenes.append(ingest_to(cap.path, tmp_path / f"scene{k}"))
    ref = scenes[0]
    assert ref.meta["source"]["format"] == "colmap-bin"
    assert [s.meta["source"]["format"] for s in scenes[1:]] == ["colmap-txt", "colmap-bin", "nerfstudio"]
    for s in scenes[1:]:
        assert [c.name for c in s.cameras] == [c.name for c in ref.cameras]
        assert [c.split for c in s.cameras] == [c.split for c in ref.cameras]
        assert [c.sha256 for c in s.cameras] == [c.sha256 for c in ref.cameras]
        for a, b in zip(s.cameras, ref.cameras):
            np.testing.assert_allclose(a.K, b.K, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a.c2w, b.c2w, rtol=0, atol=1e-9)
            assert (a.width, a.height) == (b.width, b.height)
        np.testing.assert_allclose(s.points, ref.points, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(s.points_rgb, ref.points_rgb)
        np.testing.assert_allclose(s.world_from_source, ref.world_from_source, rtol=1e-9, atol=1e-9)
    # the source itself is recovered through world_from_source (float64 kept)
    M = ref.world_from_source
    src = np.array(world.C)
    got = (np.linalg.inv(M) @ np.c_[centres(ref), np.ones(len(src))].T).T[:, :3]
    order = np.argsort(world.names)
    np.testing.assert_allclose(got, src[order], rtol=0, atol=1e-9 * np.abs(src).max())


def test_scene_save_load_round_trip(make_capture, tmp_path):
    cap = make_capture(aerial_world(seed=1), depth=True)
    a = ingest_to(cap.path, tmp_path / "a")
    a.save(tmp_path / "b")
    b = ingest.Scene.load(tmp_path / "b")
    assert (tmp_path / "b" / "images" / a.cameras[0].name).is_file()
    assert (tmp_path / "b" / a.cameras[0].depth).is_file()
    assert json.loads((tmp_path / "a" / "scene.json").read_text()) == json.loads((tmp_path / "b" / "scene.json").read_text())
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(b.cameras[2].load_image(), a.cameras[2].load_image())


def test_scene_json_follows_the_contract(make_capture, tmp_path):
    cap = make_capture(street_world(seed=2))
    ingest_to(cap.path, tmp_path / "s")
    d = json.loads((tmp_path / "s" / "scene.json").read_text())
    assert d["format"] == "cityweb.scene/1"
    assert np.asarray(d["world_from_source"]).shape == (4, 4)
    assert set(d["bounds"]) == {"min", "max"} and d["n_points"] == len(np.load(tmp_path / "s" / "points.npy"))
    cam = d["cameras"][0]
    assert {"name", "image", "width", "height", "fx", "fy", "cx", "cy", "c2w", "split", "sha256"} <= set(cam)
    assert np.asarray(cam["c2w"]).shape == (3, 4)
    assert (tmp_path / "s" / cam["image"]).is_file()
    assert np.load(tmp_path / "s" / "points.npy").dtype == np.float64
    assert np.load(tmp_path / "s" / "points_rgb.npy").dtype == np.uint8
    assert d["up_method"].startswith("auto: cameras") and "refined by the ground plane" in d["up_method"]


# ------------------------------------------------------------------------------ normalization


@pytest.mark.parametrize("kind,seed", [("aerial", 0), ("aerial", 1), ("street", 0), ("street", 1)])
def test_normalization_is_invariant_to_a_similarity(kind, seed, make_capture, tmp_path):
    world = (aerial_world if kind == "aerial" else street_world)(seed=seed)
    ref = ingest_to(make_capture(world).path, tmp_path / "ref")
    C0 = centres(ref)
    rng = np.random.default_rng(100 + seed)
    for k in range(3):
        s, Q, t = random_similarity(rng, max_t=1e6, log_s=(-1.0, 1.0))
        scene = ingest_to(make_capture(world.transformed(s, Q, t)).path, tmp_path / f"t{k}")
        C = centres(scene)
        tol = 1e-9 * 100.0  # auto scale: the footprint diameter is 100 units
        np.testing.assert_allclose(pairwise(C), pairwise(C0), rtol=0, atol=tol)
        np.testing.assert_allclose(C[:, 2], C0[:, 2], rtol=0, atol=tol)
        # viewing directions agree in elevation, the sparse points too
        Z0 = np.array([c.c2w[:, 2] for c in ref.cameras])
        Z = np.array([c.c2w[:, 2] for c in scene.cameras])
        np.testing.assert_allclose(Z[:, 2], Z0[:, 2], rtol=0, atol=1e-9)
        np.testing.assert_allclose(scene.points[:, 2], ref.points[:, 2], rtol=0, atol=tol)
        # with pca alignment, the rotation about z is fixed too (footprint 2:1)
        np.testing.assert_allclose(C, C0, rtol=0, atol=1e-7)


@pytest.mark.parametrize("kind", ["aerial", "street"])
def test_normalization_recovers_up_ground_and_scale(kind, make_capture, tmp_path):
    world = (aerial_world if kind == "aerial" else street_world)(seed=5)
    s, Q, t = random_similarity(np.random.default_rng(7), max_t=1e6)
    scene = ingest_to(make_capture(world.transformed(s, Q, t)).path, tmp_path / "n")
    C = centres(scene)
    order = np.argsort(world.names)
    true = world.C[order]
    factor = scene.meta["scale"]["factor"] * s  # world units per ground-truth metre
    np.testing.assert_allclose(pairwise(C), factor * pairwise(true), rtol=1e-9, atol=1e-9)
    # heights above the true ground (z = 0; the ground points carry 2 cm of noise)
    np.testing.assert_allclose(C[:, 2], factor * true[:, 2], rtol=0, atol=0.01 * factor)
    # camera up vectors (-y) have their true elevation: up is right to 1e-4 rad (the ground points
    # that refine it carry 2 cm of noise)
    up = np.array([-c.c2w[:, 1] for c in scene.cameras])
    np.testing.assert_allclose(up[:, 2], world.R[order][:, 2, 1] * -1, atol=1e-4)
    # robust footprint diameter -> auto_extent
    r = np.linalg.norm(scene.points[:, :2] - np.median(scene.points[:, :2], 0), axis=1)
    assert 80 < 2 * np.quantile(r, 0.98) < 120
    assert abs(np.median(scene.points[:, 2])) < 0.5 * factor  # most points on the ground


def test_metric_and_fixed_scale(make_capture, tmp_path):
    world = aerial_world(seed=2)
    cap = make_capture(world)
    m = ingest_to(cap.path, tmp_path / "m", scale="metric")
    f = ingest_to(cap.path, tmp_path / "f", scale=2.5)
    order = np.argsort(world.names)
    np.testing.assert_allclose(pairwise(centres(m)), pairwise(world.C[order]), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(pairwise(centres(f)), 2.5 * pairwise(world.C[order]), rtol=1e-12, atol=1e-9)
    assert m.meta["scale"]["factor"] == 1.0 and abs(np.linalg.det(m.world_from_source[:3, :3]) - 1) < 1e-12


@pytest.mark.parametrize("up", ["cameras", "points", "source_z"])
def test_other_up_methods(up, make_capture, tmp_path):
    world = aerial_world(seed=4)
    scene = ingest_to(make_capture(world).path, tmp_path / up, up=up)
    order = np.argsort(world.names)
    z_true = world.R[order][:, 2, 2]  # elevation of the viewing directions
    z = np.array([c.c2w[2, 2] for c in scene.cameras])
    np.testing.assert_allclose(z, z_true, atol=2e-3 if up == "points" else 1e-12)  # exact: no roll
    assert scene.up_method.startswith(up)


def tilt_deg(scene: ingest.Scene) -> float:
    """Angle between the normalized +z and the true up (+z of the ground-truth source)."""
    n = scene.world_from_source[2, :3]
    return float(np.degrees(np.arccos(min(1.0, n[2] / np.linalg.norm(n)))))


def test_auto_up_averages_out_camera_roll(make_capture, tmp_path):
    world = aerial_world(seed=8, roll_deg=1.5)
    cap = make_capture(world)
    cams = ingest_to(cap.path, tmp_path / "c", up="cameras")
    auto = ingest_to(cap.path, tmp_path / "a")
    assert 0.01 < tilt_deg(cams) < 1.5
    assert tilt_deg(auto) < 0.01


def test_auto_up_ignores_facades(make_capture, tmp_path):
    world = street_world(seed=3, n_ground=60)  # few ground points, many on walls
    scene = ingest_to(make_capture(world).path, tmp_path / "s")
    assert tilt_deg(scene) < 0.05
    order = np.argsort(world.names)
    factor = scene.meta["scale"]["factor"]
    np.testing.assert_allclose(centres(scene)[:, 2], factor * world.C[order][:, 2], atol=0.02 * factor)


def _one_heading_world(nadir: bool) -> World:
    """All cameras share one heading: nadir views over a lawnmower grid, or a street with cars."""
    base = street_world(seed=0)
    Cs, Rs = [], []
    rng = np.random.default_rng(0)
    for k in range(16):
        if nadir:
            C = np.array([-40.0 + 10 * (k % 8), -10.0 + 20 * (k // 8), 60.0])
            R = np.array([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]])  # looks down, x along +y
        else:
            C = np.array([-40.0 + 5 * k, rng.uniform(-2, 2), 1.6])  # a flat street
            R = look_at(C, C + np.array([1.0, 0.0, rng.uniform(-0.1, 0.1)]))
        Cs.append(C)
        Rs.append(R)
    n = len(Cs)
    return World(base.names[:n], base.sizes[:n], base.intr[:n], np.array(Rs), np.array(Cs),
                 base.points, base.rgb, base.camera_ids[:n])


@pytest.mark.parametrize("nadir", [True, False])
def test_up_when_all_cameras_share_one_heading(nadir, make_capture, tmp_path):
    world = _one_heading_world(nadir)
    s, Q, t = random_similarity(np.random.default_rng(1), max_t=1e4)
    scene = ingest_to(make_capture(world.transformed(s, Q, t)).path, tmp_path / "n")
    factor = scene.meta["scale"]["factor"] * s
    np.testing.assert_allclose(centres(scene)[:, 2], factor * world.C[:, 2], atol=0.02 * factor)
    assert "one heading" in scene.up_method


def test_depth_is_copied_in_world_units(make_capture, tmp_path):
    world = aerial_world(seed=6)
    s, Q, t = random_similarity(np.random.default_rng(2), max_t=10.0)
    cap = make_capture(world.transformed(s, Q, t), depth=True)
    scene = ingest_to(cap.path, tmp_path / "d")
    cam = scene.cameras[3]
    src = np.load(cap.path / "depth" / (Path(cam.name).stem + ".npy"))
    got = cam.load_depth()
    assert got.dtype == np.float32 and got.shape == (cam.height, cam.width)
    assert np.isinf(got[0, 0])
    fin = np.isfinite(src)
    np.testing.assert_allclose(got[fin], src[fin] * scene.meta["scale"]["factor"], rtol=1e-6)


def test_max_image_size_downscales_photos_intrinsics_and_depth(make_capture, tmp_path):
    world = aerial_world(seed=6, size=(64, 48))
    cap = make_capture(world, depth=True)
    full = ingest_to(cap.path, tmp_path / "full")
    small = ingest_to(cap.path, tmp_path / "small", max_image_size=16)
    assert ingest_to(cap.path, tmp_path / "fits", max_image_size=64).cameras[0].image == full.cameras[0].image
    for a, b in zip(full.cameras, small.cameras):
        assert (b.width, b.height) == (16, 12) and b.name == a.name and b.image.endswith(".png")
        K, w, h = a.scaled_K(0.25)  # the same camera, as the full scene scales it
        np.testing.assert_allclose(b.K, K, rtol=1e-12)
        np.testing.assert_array_equal(b.c2w, a.c2w)
        # box filter of the photo, quantized once to the source's 8 bits
        np.testing.assert_allclose(b.load_image(), a.load_image(0.25), atol=0.5 / 255 + 1e-6)
        d = a.load_depth()
        np.testing.assert_array_equal(b.load_depth(), d[2::4, 2::4])
    # the small photo's pixel (0, 0) covers the full one's 4x4 corner: its ray hits the corner's centre
    a, b = full.cameras[2], small.cameras[2]
    o, d = b.rays()
    p = (o[0, 0] + 7.0 * d[0, 0] - a.center) @ a.c2w[:, :3]
    np.testing.assert_allclose(p[:2] / p[2] * [a.fx, a.fy] + [a.cx, a.cy], [2.0, 2.0], atol=1e-9)
    assert small.meta["recipe"]["max_image_size"] == 16
    with pytest.raises(BadInput, match="max_image_size"):
        ingest_to(cap.path, tmp_path / "bad", max_image_size=8)


# ------------------------------------------------------------------------------ split


def test_split_every_nth_and_explicit(make_capture, tmp_path):
    world = aerial_world(seed=0)
    cap = make_capture(world)
    a = ingest_to(cap.path, tmp_path / "a")
    assert [c.name for c in a.eval] == [world.names[i] for i in (0, 8, 16)]
    b = ingest_to(cap.path, tmp_path / "b", eval_names=[world.names[3]])
    assert [c.name for c in b.eval] == [world.names[3]]
    c = ingest_to(cap.path, tmp_path / "c", eval_every=0)
    assert not c.eval
    with pytest.raises(BadInput, match="nope.png"):
        ingest_to(cap.path, tmp_path / "d", eval_names=["nope.png"])


def test_split_from_synth_json(make_capture, tmp_path):
    world = aerial_world(seed=0)
    world.eval_names = [world.names[1], world.names[5]]
    scene = ingest_to(make_capture(world).path, tmp_path / "s")
    assert [c.name for c in scene.eval] == world.eval_names
    assert scene.meta["split"] == "synth.json eval_names"


# ------------------------------------------------------------------------------ Camera API


def test_camera_rays_pass_through_pixel_centres(make_capture, tmp_path):
    scene = ingest_to(make_capture(aerial_world(seed=0, size=(40, 30))).path, tmp_path / "s")
    cam = scene.cameras[1]
    for scale in (1.0, 0.5):
        o, d = cam.rays(scale)
        w, h = cam.scaled_size(scale)
        assert o.shape == d.shape == (h, w, 3) and d.dtype == np.float64
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
        p = o + 7.0 * d
        cam_pts = (p - cam.center) @ cam.c2w[:, :3]
        uv = cam_pts[..., :2] / cam_pts[..., 2:] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        uu, vv = np.meshgrid((np.arange(w) + 0.5) * cam.width / w, (np.arange(h) + 0.5) * cam.height / h)
        np.testing.assert_allclose(uv[..., 0], uu, atol=1e-9)
        np.testing.assert_allclose(uv[..., 1], vv, atol=1e-9)
    _, dz = cam.rays(normalize=False)
    np.testing.assert_allclose(dz @ cam.c2w[:, 2], 1.0, atol=1e-12)
    img = cam.load_image()
    assert img.dtype == np.float32 and img.shape == (30, 40, 3) and 0 <= img.min() and img.max() <= 1
    assert cam.load_image(0.5).shape == (15, 20, 3)
    np.testing.assert_allclose(cam.K @ cam.w2c @ np.r_[cam.center + cam.c2w[:, 2], 1.0],
                               [cam.cx, cam.cy, 1.0], atol=1e-9)


# ------------------------------------------------------------------------------ bad input


def run_cli(src: Path, out: Path, *extra: str, capsys=None) -> tuple[int, str]:
    rc = ingest.main(["--source", str(src), "--out", str(out), *extra])
    err = capsys.readouterr().err if capsys else ""
    return rc, err


def assert_one_line_error(rc: int, err: str, *names: str) -> None:
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for n in names:
        assert n in lines[0], lines[0]


def _break(kind: str, cap) -> str:
    """Damage a capture; returns the file name the error must mention."""
    name = cap.world.names[2]
    img = cap.path / "images" / name
    if kind == "missing image":
        img.unlink()
    elif kind == "truncated image":
        data = img.read_bytes()
        img.write_bytes(data[: len(data) // 2])
    elif kind == "unreadable image":
        img.write_bytes(b"not an image at all")
    elif kind == "wrong size":
        write_png(img, np.zeros((10, 12, 3), np.uint8))
    elif kind == "nan pose":
        w = cap.world
        C = w.C.copy()
        C[2, 1] = np.nan
        shutil.rmtree(cap.path / "sparse")
        write_colmap(cap.path / "sparse", World(w.names, w.sizes, w.intr, w.R, C, w.points, w.rgb, w.camera_ids))
        return "images.bin"
    elif kind == "nan pose text":
        w = cap.world
        C = w.C.copy()
        C[2, 1] = np.nan
        shutil.rmtree(cap.path / "sparse")
        write_colmap(cap.path / "sparse", World(w.names, w.sizes, w.intr, w.R, C, w.points, w.rgb, w.camera_ids), text=True)
        return "images.txt"
    elif kind in ("empty model", "cameras on a line", "no points", "distortion"):
        w = cap.world
        shutil.rmtree(cap.path / "sparse")
        if kind == "empty model":
            w = World(w.names[:2], w.sizes[:2], w.intr[:2], w.R[:2], w.C[:2], w.points, w.rgb, w.camera_ids[:2])
        elif kind == "cameras on a line":
            C = np.array([[3.0 * k, 2.0 * k, 50.0] for k in range(len(w.names))])
            w = World(w.names, w.sizes, w.intr, w.R, C, w.points, w.rgb, w.camera_ids)
        elif kind == "no points":
            w = World(w.names, w.sizes, w.intr, w.R, w.C, w.points[:0], w.rgb[:0], w.camera_ids)
        write_colmap(cap.path / "sparse", w)
        if kind == "distortion":
            import pycolmap  # after OpenImageIO (imported by conftest)
            rec = pycolmap.Reconstruction(str(cap.path / "sparse"))
            cam = rec.cameras[1]
            fx, fy, cx, cy = cam.params
            new = pycolmap.Camera(model="OPENCV", width=cam.width, height=cam.height,
                                  params=[fx, fy, cx, cy, 0.1, 0.0, 0.0, 0.0], camera_id=1)
            rec.cameras[1] = new
            rec.write_binary(str(cap.path / "sparse"))
            return "cameras.bin"
        return {"empty model": "images.bin", "cameras on a line": "images.bin", "no points": "points3D.bin"}[kind]
    return name


@pytest.mark.parametrize("kind", ["missing image", "truncated image", "unreadable image", "wrong size",
                                  "nan pose", "nan pose text", "empty model", "cameras on a line",
                                  "no points", "distortion"])
def test_bad_input_is_one_line_naming_the_file_and_writes_nothing(kind, make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0))
    needle = _break(kind, cap)
    out = tmp_path / "out"
    rc, err = run_cli(cap.path, out, capsys=capsys)
    assert_one_line_error(rc, err, needle)
    expect = {"missing image": "not found", "truncated image": "truncated", "wrong size": "expects 32x24",
              "nan pose": "non-finite", "nan pose text": "non-finite", "empty model": "min_images",
              "cameras on a line": "line", "no points": "0 sparse points", "distortion": "distortion"}
    assert expect.get(kind, "") in err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.tmp")]


def test_non_finite_pixels(make_capture, tmp_path, capsys):
    import OpenImageIO as oiio

    world = aerial_world(seed=0)
    world.names = [n.replace(".png", ".exr") for n in world.names]
    cap = make_capture(world)
    bad = cap.path / "images" / world.names[4]
    px = np.full((24, 32, 3), 0.5, np.float32)
    px[3, 4, 1] = np.nan
    o = oiio.ImageOutput.create(str(bad))
    o.open(str(bad), oiio.ImageSpec(32, 24, 3, "float"))
    o.write_image(px)
    o.close()
    rc, err = run_cli(cap.path, tmp_path / "out", capsys=capsys)
    assert_one_line_error(rc, err, world.names[4], "non-finite pixel")


def test_cli_refuses_a_non_empty_out_and_bad_recipe_keys(make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0))
    out = tmp_path / "out"
    out.mkdir()
    (out / "x").write_text("x")
    assert_one_line_error(*run_cli(cap.path, out, capsys=capsys), "must be empty")
    assert_one_line_error(*run_cli(cap.path, tmp_path / "o2", "--set", "scael=auto", capsys=capsys), "scael")
    assert_one_line_error(*run_cli(cap.path, tmp_path / "o3", "--set", "up=sideways", capsys=capsys), "up")
    assert_one_line_error(*run_cli(tmp_path / "nowhere", tmp_path / "o4", capsys=capsys), "nowhere")


def test_cli_success_prints_metrics_and_summary(make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0))
    rc = ingest.main(["--source", str(cap.path), "--out", str(tmp_path / "ok"), "--summary",
                      "--set", "eval_every=4"])
    out = capsys.readouterr().out
    assert rc == 0
    metrics = json.loads(out.splitlines()[0])
    assert metrics["n_cameras"] == 20 and metrics["n_eval"] == 5
    assert "20 cameras (15 train, 5 eval)" in out


# ---------------------------------- file names, rotations, binary model structure (see test_bad_input.py)


def test_image_linked_out_of_the_images_folder_is_refused(make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0))
    name = cap.world.names[2]
    img = cap.path / "images" / name
    outside = tmp_path / "outside.png"
    shutil.move(img, outside)
    img.symlink_to(outside)
    assert_one_line_error(*run_cli(cap.path, tmp_path / "out", capsys=capsys), "images.bin", repr(name),
                          "link leading out")
    assert not (tmp_path / "out").exists()


def test_image_linked_inside_the_images_folder_is_accepted(make_capture, tmp_path):
    cap = make_capture(aerial_world(seed=0))
    img = cap.path / "images" / cap.world.names[2]
    (cap.path / "images" / "sub").mkdir()
    shutil.move(img, cap.path / "images" / "sub" / "x.png")
    img.symlink_to(Path("sub") / "x.png")
    assert len(ingest_to(cap.path, tmp_path / "scene").cameras) == 20


@pytest.mark.parametrize("file_path", ["/etc/x.png", "../x.png", "images/../../x.png", 7])
def test_transforms_file_path_outside_the_source_is_refused(file_path, make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0), fmt="nerfstudio")
    meta = json.loads((cap.path / "transforms.json").read_text())
    meta["frames"][5]["file_path"] = file_path
    (cap.path / "transforms.json").write_text(json.dumps(meta))
    assert_one_line_error(*run_cli(cap.path, tmp_path / "out", capsys=capsys), "transforms.json: frames[5]",
                          f"file_path {file_path!r} must be a relative path inside")


def test_transforms_ply_outside_the_source_is_refused(make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0), fmt="nerfstudio")
    meta = json.loads((cap.path / "transforms.json").read_text())
    meta["ply_file_path"] = str(cap.path / "sparse_pc.ply")  # absolute, even though it is inside
    (cap.path / "transforms.json").write_text(json.dumps(meta))
    assert_one_line_error(*run_cli(cap.path, tmp_path / "out", capsys=capsys), "ply_file_path")


@pytest.mark.parametrize("key, value", [("images", "../elsewhere"), ("images", "/tmp"), ("model", "../m")])
def test_recipe_folders_outside_the_source_are_refused(key, value, make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0))
    assert_one_line_error(*run_cli(cap.path, tmp_path / "out", "--set", f"{key}={value}", capsys=capsys),
                          f"{key}: expected a folder inside the source", repr(value))


def test_transforms_rotation_rounded_to_six_digits_is_accepted(make_capture, tmp_path):
    cap = make_capture(aerial_world(seed=0), fmt="nerfstudio")
    meta = json.loads((cap.path / "transforms.json").read_text())
    for fr in meta["frames"]:
        fr["transform_matrix"] = np.round(fr["transform_matrix"], 6).tolist()
    (cap.path / "transforms.json").write_text(json.dumps(meta))
    assert len(ingest_to(cap.path, tmp_path / "scene").cameras) == 20


@pytest.mark.parametrize("T, det", [(np.diag([1.0, -1.0, 1.0]), "-1"), (np.diag([1.0, 1.0, 1.01]), "1.01"),
                                    (np.array([[1.0, 0.2, 0], [0, 1, 0], [0, 0, 1]]), "1")])
def test_transforms_mirror_scale_and_shear_are_refused(T, det, make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0), fmt="nerfstudio")
    meta = json.loads((cap.path / "transforms.json").read_text())
    M = np.array(meta["frames"][1]["transform_matrix"])
    M[:3, :3] = M[:3, :3] @ T
    meta["frames"][1]["transform_matrix"] = M.tolist()
    (cap.path / "transforms.json").write_text(json.dumps(meta))
    assert_one_line_error(*run_cli(cap.path, tmp_path / "out", capsys=capsys), "frames[1]", "img_001.png",
                          f"determinant {det} ")


@pytest.mark.parametrize("scale, norm", [(0.0, "0"), (3.0, "3")])
def test_colmap_quaternion_must_be_a_unit_one(scale, norm, make_capture, tmp_path, capsys):
    """pycolmap does not normalize what it reads: a zero quaternion would read as the identity."""
    cap = make_capture(aerial_world(seed=0))
    f = cap.path / "sparse" / "frames.bin"
    b = bytearray(f.read_bytes())
    q = struct.unpack_from("<4d", b, 16)  # first frame: count (8), frame id, rig id, then w x y z
    struct.pack_into("<4d", b, 16, *(scale * v for v in q))
    f.write_bytes(b)
    assert_one_line_error(*run_cli(cap.path, tmp_path / "out", capsys=capsys), "frames.bin", "img_000.png",
                          f"quaternion of norm {norm};")


def _patch(path: Path, offset: int, fmt: str, *values) -> None:
    b = bytearray(path.read_bytes())
    struct.pack_into(fmt, b, offset, *values)
    path.write_bytes(b)


@pytest.mark.parametrize("damage, says", [
    ("track past the end", "points3D.bin: point 1 of 1840 runs past the end of the file"),
    ("trailing bytes", "images.bin: 2 bytes follow its 20 images; expected none"),
    ("unknown camera model", "cameras.bin: camera 1 of 2: unknown camera model id 99"),
    ("short file", "rigs.bin: 3 bytes, expected at least the 8-byte count of rigs"),
    ("name without end", "images.bin: image 20 of 20: its name has no terminating NUL"),
    ("dangling image id", "IndexError: unordered_map::at; an id one file refers to is missing"),
])
def test_colmap_binary_structure_is_checked_before_pycolmap(damage, says, make_capture, tmp_path, capsys):
    cap = make_capture(aerial_world(seed=0))
    sparse = cap.path / "sparse"
    if damage == "track past the end":
        _patch(sparse / "points3D.bin", 8 + 43, "<Q", 1 << 40)
    elif damage == "trailing bytes":
        (sparse / "images.bin").write_bytes((sparse / "images.bin").read_bytes() + b"\0\0")
    elif damage == "unknown camera model":
        _patch(sparse / "cameras.bin", 8 + 4, "<i", 99)
    elif damage == "short file":
        (sparse / "rigs.bin").write_bytes(b"\0\0\0")
    elif damage == "name without end":  # the last image: its name runs to the end of the file
        data = (sparse / "images.bin").read_bytes()
        (sparse / "images.bin").write_bytes(data[:data.rindex(b"img_019.png") + 11])
    else:
        _patch(sparse / "images.bin", 8, "<I", 999)  # structurally fine, but no frame holds image 999
    rc, err = run_cli(cap.path, tmp_path / "out", capsys=capsys)
    assert_one_line_error(rc, err, f"{sparse}: cannot read the COLMAP model", says)


def test_colmap_binary_walk_knows_every_camera_model(tmp_path):
    import pycolmap  # after OpenImageIO (imported by conftest)

    rec = pycolmap.Reconstruction()
    models = [m for m in pycolmap.CameraModelId.__members__.values() if int(m) >= 0]
    for k, m in enumerate(models):
        rec.add_camera_with_trivial_rig(pycolmap.Camera.create_from_model_id(k + 1, m, 10.0, 8, 6))
    rec.write_binary(str(tmp_path))
    for name, what, smallest, end in ingest._COLMAP_BINARY:
        assert ingest._walk_binary(tmp_path / name, what, smallest, end) is None, name


@pytest.mark.parametrize("name, fmt, written", [("a.png", "uint16", "a.png"), ("b.jpg", "uint8", "b.jpg.png"),
                                                 ("c.exr", "float", "c.exr")])
def test_downscaled_copy_keeps_the_bit_depth(name, fmt, written, tmp_path):
    import OpenImageIO as oiio

    px = np.random.default_rng(0).random((8, 12, 3)).astype(np.float32)
    src = tmp_path / name
    out = oiio.ImageOutput.create(str(src))
    out.open(str(src), oiio.ImageSpec(12, 8, 3, fmt))
    out.write_image(px)
    out.close()
    (tmp_path / "root").mkdir()
    rel = ingest.downscale_image(src, tmp_path / "root", name, 6, 4)
    assert rel == written
    def read(path):
        inp = oiio.ImageInput.open(str(path))
        spec, pixels = inp.spec(), inp.read_image(oiio.FLOAT)
        inp.close()
        return pixels, spec

    got, spec = read(tmp_path / "root" / rel)
    assert spec.format.basetype == {"uint16": oiio.UINT16, "uint8": oiio.UINT8, "float": oiio.FLOAT}[fmt]
    box = read(src)[0].reshape(4, 2, 6, 2, 3).mean(axis=(1, 3))  # as decoded (jpeg: lossy)
    np.testing.assert_allclose(got, box, atol={"uint16": 1e-4, "uint8": 0.5 / 255 + 1e-6, "float": 1e-6}[fmt])
    with pytest.raises(BadInput, match="overwrite"):
        ingest.downscale_image(src, tmp_path / "root", name, 6, 4)
