"""Stage sfm (workers/sfm.py, workers/colmap_sfm.py): photos without poses -> a COLMAP model ingest
reads. The procedural city's rendered views stand in for photos: a third turned into JPEGs with an
EXIF 35 mm focal length, a third into 16-bit TIFFs (one of them resized), a third kept as PNGs, and a
text file beside them. Registration, the model read by ingest, the poses after a similarity fit
against the city's true cameras, byte-identical reruns on several threads, the one-line bad inputs,
the graph and the config of ``source.kind: images``, the plan's cache hit, the cost model."""

from __future__ import annotations

import OpenImageIO as oiio  # noqa: F401  (before pycolmap)

import hashlib
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import yaml

from orchestrator import config, costmodel, plan as planmod
from orchestrator.dag import Driver, State
from orchestrator.store import Store
from workers import colmap_sfm, ingest, sfm, synth
from workers.common import BadInput, parse

TINY = Path(__file__).parent / "configs" / "tiny.yaml"
# tests/test_synth.py's SfM city: one circle of 24 views at 160x120
CITY = {"seed": 1, "n_buildings": 16, "n_trees": 30,
        "capture": {"circles": 1, "images_per_circle": 24, "altitude_m": [85, 85], "radius_m": [115, 115]}}
FX = 80 / math.tan(math.radians(30))  # the city's focal length: 60 degrees across 160 pixels
F35 = round(FX / math.hypot(160, 120) * math.hypot(36, 24))  # its 35 mm equivalent (30 mm)


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("city")
    synth.run(parse(synth.Recipe, CITY, "synth"), {}, out)
    return out


def _truth(city: Path) -> dict[str, np.ndarray]:
    meta = json.loads((city / "synth.json").read_text())
    return {im["name"]: np.array(im["c2w"]) for im in meta["images"]}


@pytest.fixture(scope="module")
def photos(city, tmp_path_factory) -> Path:
    """The city's views as a photo folder (``images/`` inside): 0000.jpg, 0001.tif, 0002.png, ..."""
    root = tmp_path_factory.mktemp("photos")
    (root / "images").mkdir()
    for i, p in enumerate(sorted((city / "images").iterdir())):
        buf = oiio.ImageBuf(str(p))
        if i % 3 == 0:
            buf.specmod().attribute("Exif:FocalLengthIn35mmFilm", F35)
            assert buf.write(str(root / "images" / f"{p.stem}.jpg"))
        elif i % 3 == 1:
            if i == 7:
                buf = oiio.ImageBufAlgo.resize(buf, roi=oiio.ROI(0, 200, 0, 150, 0, 1, 0, 3))
            buf.set_write_format(oiio.UINT16)
            assert buf.write(str(root / "images" / f"{p.stem}.tif"))
        else:
            shutil.copyfile(p, root / "images" / p.name)
    (root / "images" / "notes.txt").write_text("not a photo\n")
    return root


def _run(photos: Path, out: Path, **recipe) -> dict:
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CITYWEB_NUM_CPUS", "2")  # SIFT on two threads: the image ids must still come out in order
        return sfm.run(parse(sfm.Recipe, recipe, "sfm"), {"source": photos}, out)


@pytest.fixture(scope="module")
def posed(photos, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("sfm") / "out"
    return out, _run(photos, out)


def _tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


# ------------------------------------------------------------------------------------ the stage


def test_registers_the_city_from_photos_of_mixed_formats(posed):
    out, metrics = posed
    meta = json.loads((out / "sfm.json").read_text())
    assert metrics["n_images"] == meta["n_images"] == 24 and metrics["ignored_files"] == 1
    assert metrics["registered"] >= 22 and metrics["registered"] == meta["registered"]
    assert metrics["unregistered"] == len(meta["unregistered"]) == 24 - metrics["registered"]
    assert metrics["left_out"].startswith(f"{metrics['unregistered']} unregistered")
    assert metrics["matching"] == meta["matching"]["method"] == "exhaustive"
    assert meta["matching"]["pairs"] == 24 * 23 // 2 and meta["thresholds"] == "small_images"
    # one camera per size and focal prior: the JPEGs' EXIF 35 mm focal, the rest COLMAP's default
    cams = {(c["width"], c["height"], c["prior"]): c for c in meta["cameras"]}
    assert set(cams) == {(160, 120, "exif_35mm"), (160, 120, "default"), (200, 150, "default")}
    assert cams[160, 120, "exif_35mm"]["images"] == 8
    assert cams[160, 120, "exif_35mm"]["prior_focal_px"] == pytest.approx(F35 / 43.2666 * 200, rel=1e-4)
    assert cams[160, 120, "default"]["prior_focal_px"] == pytest.approx(1.2 * 160)
    sources = {p["name"]: p["source"] for p in meta["photos"]}
    assert sources["0000.png"] == "0000.jpg" and sources["0001.png"] == "0001.tif" and sources["0002.png"] == "0002.png"
    images = sorted(p.name for p in (out / "images").iterdir())
    assert images == sorted(p["name"] for p in meta["photos"] if p["registered"])
    assert meta["undistorted"] and sorted(p.name for p in out.iterdir()) == ["images", "sfm.json", "sparse"]
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == metrics["registered"]
    assert {c.model_name for c in rec.cameras.values()} == {"PINHOLE"}  # undistorted
    assert "registered" in sfm.summary(out) and f"of {metrics['pairs']} pairs verified" in sfm.summary(out)


def test_ingest_reads_the_model_as_any_colmap_source(posed, tmp_path):
    out, metrics = posed
    m = ingest.run(ingest.Recipe(), {"source": out}, tmp_path / "scene")
    scene = ingest.Scene.load(tmp_path / "scene")
    assert m["source_format"] == "colmap-bin" and m["n_cameras"] == metrics["registered"] == len(scene.cameras)
    assert m["n_points"] == metrics["n_points3D"] and scene.meta["source"]["model"] == "sparse/0/images.bin"


def test_poses_match_the_true_cameras_after_a_similarity(posed, city):
    out, _ = posed
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    names, (s, _, _), rot, trans = synth.pose_errors(colmap_sfm.registered_c2w(rec), _truth(city))
    assert len(names) == rec.num_reg_images() and s > 0
    # measured: rotation median 0.7 deg (max 1.3), centres median 1.8 m (max 2.7) over a 200 m city
    assert np.median(rot) < 2.0 and rot.max() < 5.0
    assert np.median(trans) < 4.0 and trans.max() < 8.0
    for cam in rec.cameras.values():  # the estimated focal lengths, undistorted: within 10 %
        assert cam.focal_length_x == pytest.approx(FX * cam.width / 160, rel=0.1)


def test_a_rerun_on_several_threads_is_byte_identical(posed, photos, tmp_path):
    out, metrics = posed
    again = _run(photos, tmp_path / "again")
    assert _tree(tmp_path / "again") == _tree(out)
    assert again["registered"] == metrics["registered"]


def test_unrelated_photos_register_nothing(tmp_path):
    rng = np.random.default_rng(0)
    (tmp_path / "noise").mkdir()
    for i in range(3):
        buf = oiio.ImageBuf(oiio.ImageSpec(128, 96, 3, oiio.UINT8))
        buf.set_pixels(oiio.ROI(), (rng.random((96, 128, 3)) * 255).astype(np.uint8))
        buf.write(str(tmp_path / "noise" / f"n{i}.png"))
    with pytest.raises(BadInput, match=r"^sfm: pycolmap registered 0 of 3 images \(needs >= 3: min_registered 3, "
                                       r"min_registered_fraction 0.5\); exhaustive matching") as e:
        _run(tmp_path / "noise", tmp_path / "out")
    assert "\n" not in str(e.value)
    assert [p.name for p in tmp_path.iterdir()] == ["noise"]  # nothing written, no work folder left


def test_bad_photo_folders_are_one_line_errors(photos, tmp_path):
    recipe = sfm.Recipe()
    with pytest.raises(BadInput, match="photo folder not found"):
        sfm.check_source(recipe, tmp_path / "nowhere")
    few = tmp_path / "few"
    few.mkdir()
    (few / "readme.md").write_text("x")
    with pytest.raises(BadInput, match=r"few: no photos \(of 1 files; expected at least 3 photos"):
        sfm.check_source(recipe, few)
    for name in ("0002.png", "0005.png"):
        shutil.copyfile(photos / "images" / name, few / name)
    with pytest.raises(BadInput, match=r"few: 2 photos \(of 3 files"):
        sfm.check_source(recipe, few)
    shutil.copyfile(photos / "images" / "0000.jpg", few / "0002.jpg")
    with pytest.raises(BadInput, match=r"0002.png: same name as 0002.jpg but for the extension"):
        sfm.check_source(recipe, few)
    (few / "0002.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    with pytest.raises(BadInput, match=r"0002.jpg: cannot read the photo"):
        sfm.check_source(recipe, few)
    mixed = tmp_path / "mixed"
    shutil.copytree(photos / "images", mixed)
    sfm.check_source(recipe, mixed)
    with pytest.raises(BadInput, match=r"^camera_mode: single, but 0007.tif is 200x150 and 0000.jpg 160x120"):
        sfm.check_source(sfm.Recipe(camera_mode="single"), mixed)
    for e in (lambda: sfm.Recipe(min_registered=2).validate(),
              lambda: sfm.Recipe(min_registered_fraction=1.5).validate()):
        with pytest.raises(BadInput, match=r"^min_registered(_fraction)?: expected"):
            e()


def test_focal_prior_from_exif():
    def spec(**attrs):
        s = oiio.ImageSpec(4000, 3000, 3, oiio.UINT8)
        for k, v in attrs.items():
            s.attribute(f"Exif:{k}", v)
        return s

    f, how = sfm.focal_prior(spec(FocalLengthIn35mmFilm=28, FocalLength=4.3), 4000, 3000)
    assert how == "exif_35mm" and f == pytest.approx(28 / math.hypot(36, 24) * 5000)
    # 5 mm on a sensor of 1000 px per cm: 500 px per mm, the photo at half the recorded width
    f, how = sfm.focal_prior(spec(FocalLength=5.0, FocalPlaneXResolution=1000.0, FocalPlaneResolutionUnit=3,
                                  PixelXDimension=8000), 4000, 3000)
    assert how == "exif_focal_plane" and f == pytest.approx(5.0 * 100 * 0.5)
    assert sfm.focal_prior(spec(FocalLength=8.0), 4000, 3000, sensor_width_mm=6.4) == (pytest.approx(5000.0),
                                                                                       "sensor_width")
    assert sfm.focal_prior(spec(FocalLength=8.0), 4000, 3000) == (None, "default")
    assert sfm.focal_prior(spec(), 4000, 3000) == (None, "default")


def test_sequential_pairs_and_the_auto_choice():
    seq = colmap_sfm.Settings(matching="sequential", overlap=3)
    # each image with the next 3 and those 1, 2, 4 ahead: {1, 2, 3, 4} ahead, as far as there are images
    assert colmap_sfm.n_pairs(10, seq) == sum(sum(1 for d in (1, 2, 3, 4) if i + d < 10) for i in range(10))
    assert colmap_sfm.n_pairs(10, colmap_sfm.Settings()) == 45
    photos = [sfm.Photo(Path(f"{i}.jpg"), f"{i}.png", 4000, 3000, None, "default") for i in range(101)]
    settings, method, thresholds = sfm.choose_settings(sfm.Recipe(), photos)
    assert (method, thresholds, settings.thresholds) == ("sequential", "colmap", colmap_sfm.COLMAP)
    _, method, _ = sfm.choose_settings(sfm.Recipe(), photos[:100])
    assert method == "exhaustive"


def test_cli_help():
    out = subprocess.run([sys.executable, "-m", "workers.sfm", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "--source" in out.stdout and "exhaustive_max_images (" in out.stdout


# ------------------------------------------------------------------------- the orchestrator side


def _images_config(tmp_path: Path, photos: Path, **sfm_recipe) -> Path:
    data = yaml.safe_load(TINY.read_text())
    data["name"] = "images"
    data["source"] = {"kind": "images", "path": str(photos), **({"sfm": sfm_recipe} if sfm_recipe else {})}
    data["store"] = {"url": str(tmp_path / "store")}
    path = tmp_path / "images.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_the_graph_of_kind_images(photos, tmp_path):
    cfg, base = config.load(_images_config(tmp_path, photos, matching="sequential"))
    plan = planmod.build(cfg, base)
    assert [n.name for n in plan.nodes] == ["sfm", "ingest", "partition"]
    node = plan.node("sfm")
    assert node.inputs == {} and node.external == {"source": str(photos.resolve())}
    assert node.recipe.matching == "sequential" and node.resources == cfg.resources.sfm
    assert plan.node("ingest").inputs == {"source": "sfm"} and plan.node("ingest").external == {}
    assert [x["what"] for x in plan.left_out] == ["synth"] and str(photos.resolve()) in plan.left_out[0]["reason"]
    # the cost model before any stage ran: the photos counted and the first one's size read from the
    # folder (not the campus it assumes without data), sfm a CPU stage
    n_photos = len([p for p in (photos / "images").iterdir() if p.suffix != ".txt"])
    assert costmodel.capture_for(cfg, base) == costmodel.Capture(n_photos, 160, 120, cfg.ingest.eval_every)
    assert costmodel.capture_for(cfg) == costmodel.Capture(eval_every=cfg.ingest.eval_every)
    pred = costmodel.predict(cfg, base=base)
    s = pred.stage("sfm")
    assert s.tasks == 1 and s.seconds > 0 and s.gpus == 0 and "sequential matching" in s.note
    assert f"{n_photos} photos" in s.note and "sfm" in costmodel.report(pred)


@pytest.mark.parametrize("source, message", [
    ({"kind": "images"}, "source: path: required when kind is 'images'"),
    ({"kind": "images", "path": "p", "sfm": {"min_registered": 2}},
     "source.sfm: min_registered: expected at least 3"),
    ({"kind": "images", "path": "p", "sfm": {"matching": "spatial"}},
     "source.sfm.matching: expected one of ['auto', 'exhaustive', 'sequential'], got 'spatial'"),
    ({"kind": "images", "path": "p", "sfm": {"bogus": 1}}, "source.sfm.bogus: unknown key"),
    ({"kind": "photos", "path": "p"}, "source.kind: expected one of ['synth', 'colmap', 'transforms', 'images']"),
])
def test_config_errors(tmp_path, source, message):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"source": source, "store": {"url": str(tmp_path / "store")}}))
    with pytest.raises(BadInput) as e:
        config.load(path)
    assert message in str(e.value) and str(path) in str(e.value) and "\n" not in str(e.value)


def _prefix(cfg_path: Path, run_id: str, cached_only: bool = False):
    cfg, base = config.load(cfg_path)
    store = Store(cfg.store.url)
    store.begin_run(run_id, {"config": str(cfg_path), "name": cfg.name})
    driver = Driver(planmod.build(cfg, base), store, lambda node, folder: [], run_id, use_ray=False,
                    cached_only=cached_only)
    return driver.run(), store


def test_plan_runs_sfm_once_and_shows_what_it_registered(photos, tmp_path):
    src = tmp_path / "photos"
    shutil.copytree(photos, src)
    cfg_path = _images_config(tmp_path, src)
    first, _ = _prefix(cfg_path, "r1")
    assert {n: r.state for n, r in first.items()} == {n: State.DONE for n in ("sfm", "ingest", "partition")}
    assert first["sfm"].metrics["registered"] >= 22 and "left_out" in first["sfm"].metrics
    again, _ = _prefix(cfg_path, "r2")
    assert {r.state for r in again.values()} == {State.CACHED}  # the photos' content is the key
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "plan", str(cfg_path)], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"sfm: registered {first['sfm'].metrics['registered']} of 24 photos (exhaustive matching" in proc.stdout
    assert "inputs: source<-" in proc.stdout and "ingest" in proc.stdout and "synth: the photos come from" in proc.stdout
    with (src / "images" / "0002.png").open("ab") as f:  # one photo changes: sfm's key changes
        f.write(b"\0")
    changed, _ = _prefix(cfg_path, "r3", cached_only=True)
    assert changed["sfm"].state is State.PENDING and changed["ingest"].state is State.PENDING


def test_too_few_registered_in_a_run_fails_sfm_as_bad_input(photos, tmp_path):
    runs, _ = _prefix(_images_config(tmp_path, photos, min_registered_fraction=1.0, min_registered=30), "r1")
    assert runs["sfm"].state is State.FAILED and runs["sfm"].bad_input
    assert re.match(r"sfm: pycolmap registered \d+ of 24 images \(needs >= 30: min_registered 30, "
                    r"min_registered_fraction 1\)", runs["sfm"].error), runs["sfm"].error
    assert runs["ingest"].state is State.CANCELLED and runs["partition"].state is State.CANCELLED
