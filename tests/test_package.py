"""Package stage: the manifest (schema-validated on write, invalid ones refused), the folder layout,
LOD handover, the deferred-MLP mode, the quality report, bad inputs, the CLI."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

from citymath import baked_render as br
from workers import bake, ingest, package
from workers.common import BadInput


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


W, H = 24, 18
K = np.array([[22.0, 0, 12], [0, 22.0, 9], [0, 0, 1]])
# the world: two spheres, one per level-0 block (cells [-2, 0] x [-1, 1] and [0, 2] x [-1, 1])
SPHERES = [((-1.0, 0.0, 0.0), 0.5, (2.0, -1.0, -1.0)), ((1.0, 0.2, 0.0), 0.45, (-1.0, 2.0, -1.0))]
BLOCKS = {  # id: (level, ij, cell, owned, center, scale, parent, children)
    "L0_0_0": (0, (0, 0), (-2.0, 0.0, -1.0, 1.0), (None, 0.0, None, None), (-1.0, 0.0, 0.0), 1.0, "L1_0_0", []),
    "L0_1_0": (0, (1, 0), (0.0, 2.0, -1.0, 1.0), (0.0, None, None, None), (1.0, 0.0, 0.0), 1.0, "L1_0_0", []),
    "L1_0_0": (1, (0, 0), (-2.0, 2.0, -1.0, 1.0), (None, None, None, None), (0.0, 0.0, 0.0), 0.5, None,
               ["L0_0_0", "L0_1_0"]),
}


def look_at(eye):
    eye = np.asarray(eye, dtype=np.float64)
    f = np.array([0.0, 0.0, 0.0]) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    return np.column_stack([r, np.cross(f, r), f, eye])


def source_for(bid, seed=0):
    level, ij, cell, owned, center, scale, parent, children = BLOCKS[bid]
    c = np.asarray(center)
    sph = [(tuple((np.asarray(p) - c) * scale), r * scale, rgb) for p, r, rgb in SPHERES]
    return bake.AnalyticSource(spheres=sph, S=32, T=64, center=center, scale=scale, seed=seed)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    torch.set_num_threads(1)
    from workers.ingest import Camera, Scene
    from workers.partition import Block, Level, Partition

    root = tmp_path_factory.mktemp("pkg")
    cams = [look_at((4.0 * math.cos(a), 4.0 * math.sin(a), 2.5)) for a in np.linspace(0, 2 * math.pi, 7, endpoint=False)]
    (root / "scene" / "images").mkdir(parents=True)
    # the photos: the analytic world rendered directly with the reference rules (level 0 fields)
    lv0 = [b for b in BLOCKS if BLOCKS[b][0] == 0]
    fake = [br.BakedBlock(32, 64, 8, (-14, 14), (-7, 7), None, None, None, {}, {}, center=np.array(BLOCKS[b][4]),
                          scale=BLOCKS[b][5], owned=package._owned_inf(BLOCKS[b][3])) for b in lv0]
    fns = [bake.source_field_fn(source_for(b)) for b in lv0]
    cameras = []
    for i, c2w in enumerate(cams):
        split = "eval" if i % 3 == 0 else "train"
        img = br.render_camera(fake, K, c2w, W, H, source_for(lv0[0]).mlp_weights(), br.RenderSettings(near=0.2),
                               field_fns=fns)["rgb"]
        bake.write_png(root / "scene" / "images" / f"v{i}.png", np.rint(img * 255).astype(np.uint8))
        cameras.append(Camera(name=f"v{i}", width=W, height=H, fx=22.0, fy=22.0, cx=12.0, cy=9.0, c2w=c2w,
                              split=split, image=f"images/v{i}.png", root=root / "scene"))
    scene = Scene(cameras=cameras, points=np.zeros((1, 3)), points_rgb=np.zeros((1, 3), np.uint8),
                  world_from_source=np.diag([2.0, 2.0, 2.0, 1.0]), up_method="test")
    scene.save(root / "scene")
    train = [i for i, c in enumerate(cameras) if c.split == "train"]
    evals = [i for i, c in enumerate(cameras) if c.split == "eval"]
    blocks = [Block(id=b, level=v[0], ij=v[1], span=(v[1][0], v[1][0] + 1, 0, 1), cell=v[2], owned=v[3], z_range=(-0.6, 0.6),
                    center=v[4], scale=v[5], parent=v[6], children=v[7], cameras=train, eval_cameras=evals)
              for b, v in BLOCKS.items()]
    levels = [Level(0, (-2.0, -1.0), (2.0, 2.0), 2, 1), Level(1, (-2.0, -1.0), (4.0, 2.0), 1, 1)]
    (root / "part").mkdir()
    Partition(levels, blocks, [], {"image_sizes": [[W, H]] * len(cameras)}).save(root / "part")
    # occupancy from every view (held-out ones too): this test is about packaging, and a held-out view
    # looking where no training view looked sees unbaked (white) far field
    o, d = zip(*[br.camera_rays(K, c, W, H, 0.0)[:2] for c in cams])
    o, d = np.concatenate(o), np.concatenate(d)
    baked = {}
    for b, v in BLOCKS.items():
        bake.bake_block(source_for(b), root / b, bake.Recipe(eval_max_views=0), o_world=o, d_world=d, owned=v[3],
                        block_id=b, level=v[0])
        baked[f"block:{b}"] = root / b
    return root, baked


def test_package_writes_a_valid_manifest_and_the_viewer_layout(world, tmp_path):
    root, baked = world
    m = package.run(package.Recipe(eval_max_views=2, eval_scale=1.0),
                    {"scene": root / "scene", "partition": root / "part", **baked}, tmp_path / "out")
    man = package.load_manifest(tmp_path / "out")  # validates against the schema
    assert m["blocks"] == 3 and m["levels"] == 2 and m["deferred_mlp"] == "shared"
    assert man["format"] == "cityweb.manifest/1"
    assert man["frame"]["viewer_from_training"] == br.VIEWER_FROM_TRAINING.tolist()
    assert man["world_from_source"][0][0] == 2.0
    ids = {b["id"]: b for b in man["blocks"]}
    assert set(ids) == set(BLOCKS)
    a = ids["L0_0_0"]
    assert a["owned"] == [None, 0.0, None, None] and a["center"] == [-1.0, 0.0, 0.0] and a["parent"] == "L1_0_0"
    assert ids["L1_0_0"]["children"] == ["L0_0_0", "L0_1_0"] and a["far_field"] is True
    for b in man["blocks"]:
        folder = tmp_path / "out" / b["assets"]
        assert sorted(p.name for p in folder.iterdir()) == sorted(b["files"])
        assert b["bytes"] == sum((folder / n).stat().st_size for n in b["files"])
        assert b["vram_bytes"] > 0 and "scene_params.json" in b["files"]
    assert man["totals"]["bytes"] == sum(b["bytes"] for b in man["blocks"])
    # handover: level 0 hands over where a level-1 texel (4 / (64 * 0.5) = 0.125) covers 1 px at 1080p, 35 deg
    f_ref = 540 / math.tan(math.radians(17.5))
    lv = {x["level"]: x for x in man["levels"]}
    assert lv[0]["voxel_size"] == pytest.approx(4 / 64) and lv[1]["voxel_size"] == pytest.approx(0.125)
    assert lv[0]["handover_distance"] == pytest.approx(0.125 * f_ref) and lv[1]["handover_distance"] is None
    assert man["deferred_mlp"]["weights"]["0_weights"] == source_for("L0_0_0").mlp_weights()["0_weights"]
    assert man["default_camera"]["name"] == "v0" and man["default_camera"]["width"] == W
    # the quality report: the reference render of the baked scene against the direct render
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert len(rep["views"]) == 2 and rep["views"][0]["blocks"] == ["L0_0_0", "L0_1_0"]
    assert man["quality"]["baked_psnr"] >= 28.0, man["quality"]
    # far away the LOD cut switches to level 1
    far = package.render_view(tmp_path / "out", K, look_at((0.0, -3000.0, 50.0)), 8, 6)
    assert far["blocks"] == ["L1_0_0"]


def test_the_blocks_floors_travel_into_the_manifest_and_back(world, tmp_path):
    root, _ = world
    o, d = br.camera_rays(K, look_at((4.0, 0.0, 2.5)), W, H, 0.0)[:2]
    floored = {}
    for b, v in BLOCKS.items():
        bake.bake_block(source_for(b), tmp_path / b, bake.Recipe(eval_max_views=0, floor_resolution=16), o_world=o,
                        d_world=d, owned=v[3], block_id=b, level=v[0], floor_at=(v[2], 0.0))
        floored[f"block:{b}"] = tmp_path / b
    package.run(package.Recipe(eval_max_views=0), {"scene": root / "scene", "partition": root / "part", **floored},
                tmp_path / "out")
    man, blocks = package.load_scene_blocks(tmp_path / "out")  # the packaged folders hold no block.json
    for entry, blk in zip(man["blocks"], blocks):
        own = json.loads((tmp_path / entry["id"] / "block.json").read_text())["floor"]
        assert entry["floor"] == own and {"floor_rgb.png", "floor_features.png"} <= set(entry["files"])
        src = bake.load_baked_block(tmp_path / entry["id"]).floor
        assert blk.floor.z == src.z and blk.floor.rect == src.rect and (blk.floor.texels == src.texels).all()


def test_per_block_mlps_without_refinement(world, tmp_path):
    root, baked = world
    other = root / "L0_1_0_seed1"
    src = source_for("L0_1_0", seed=1)
    o, d = br.camera_rays(K, look_at((4.0, 0.0, 2.5)), W, H, 0.0)[:2]
    bake.bake_block(src, other, bake.Recipe(eval_max_views=0), o_world=o, d_world=d, owned=BLOCKS["L0_1_0"][3],
                    block_id="L0_1_0")
    inputs = {"scene": root / "scene", "partition": root / "part", "block:L0_0_0": baked["block:L0_0_0"],
              "block:L0_1_0": other}
    m = package.run(package.Recipe(eval_max_views=0), inputs, tmp_path / "out")
    man = package.load_manifest(tmp_path / "out")
    assert m["deferred_mlp"] == "per_block" and man["deferred_mlp"]["weights"] is None
    assert [e["what"] for e in man["left_out"]] == ["block L1_0_0"]
    assert all(b["parent"] is None for b in man["blocks"])  # the parent was not packaged
    r = package.render_view(tmp_path / "out", K, look_at((4.0, 1.0, 2.5)), W, H)
    assert set(np.unique(r["dominant_block"])) <= {0, 1}


def valid_manifest(world, tmp_path):
    root, baked = world
    package.run(package.Recipe(eval_max_views=0), {"scene": root / "scene", "partition": root / "part", **baked},
                tmp_path / "v")
    return json.loads((tmp_path / "v" / "manifest.json").read_text())


@pytest.mark.parametrize("mutate, where", [
    (lambda m: m.pop("blocks"), "(root)"),
    (lambda m: m.update(format="cityweb.manifest/2"), "format"),
    (lambda m: m["blocks"][0].update(scale=-1.0), "blocks/0/scale"),
    (lambda m: m["blocks"][0].update(owned=[0, 1, 2]), "blocks/0/owned"),
    (lambda m: m["blocks"][1].update(assets="../../etc"), "blocks/1/assets"),
    (lambda m: m["render"].update(background=[2, 0, 0]), "render/background/0"),
    (lambda m: m["levels"][0].pop("handover_distance"), "levels/0"),
    (lambda m: m["deferred_mlp"].update(mode="magic"), "deferred_mlp/mode"),
    (lambda m: m.update(extra=1), "(root)"),
])
def test_invalid_manifests_are_refused(world, tmp_path, mutate, where):
    m = valid_manifest(world, tmp_path)
    package.validate_manifest(m)
    bad = copy.deepcopy(m)
    mutate(bad)
    with pytest.raises(BadInput) as e:
        package.write_manifest(tmp_path, bad)
    msg = str(e.value)
    assert "\n" not in msg and f": {where}:" in msg, msg
    assert not (tmp_path / "manifest.json").exists()


def test_bad_inputs_are_one_line_errors(world, tmp_path):
    root, baked = world
    base = {"scene": root / "scene", "partition": root / "part"}
    with pytest.raises(BadInput, match="no baked blocks"):
        package.run(package.Recipe(), base, tmp_path / "a")
    with pytest.raises(BadInput, match="block:L9: no such block"):
        package.run(package.Recipe(), {**base, "block:L9": baked["block:L0_0_0"]}, tmp_path / "b")
    with pytest.raises(BadInput, match="expected 'L0_1_0'"):
        package.run(package.Recipe(), {**base, "block:L0_1_0": baked["block:L0_0_0"]}, tmp_path / "c")
    with pytest.raises(BadInput, match="unknown input 'blocks'"):
        package.run(package.Recipe(), {**base, "blocks": root}, tmp_path / "d")


def test_cli(world, tmp_path, capsys):
    root, baked = world
    args = [str(tmp_path / "o"), "--scene", str(root / "scene"), "--partition", str(root / "part"),
            "--set", "eval_max_views=0"] + sum((["--block", str(v)] for v in baked.values()), [])
    assert package.main(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["blocks"] == 3
    assert package.main(args) == 2  # the output folder is not empty now
    assert "error:" in capsys.readouterr().err
    assert package.main(args[:1] + ["--scene", str(root / "scene"), "--partition", str(root / "part"),
                                    "--set", "handover_pixels=0"]) == 2


def test_report_compares_baked_with_the_trained_composite(world, tmp_path, monkeypatch):
    root, baked = world
    # stand-ins for submodel:<id> inputs: the analytic fields the blocks were baked from
    monkeypatch.setattr(package, "_trained_fields",
                        lambda inputs, man: {b: bake.source_field_fn(source_for(b)) for b in BLOCKS})
    m = package.run(package.Recipe(eval_max_views=1, eval_scale=1.0),
                    {"scene": root / "scene", "partition": root / "part", **baked}, tmp_path / "out")
    q = package.load_manifest(tmp_path / "out")["quality"]
    assert q["trained_psnr"] == pytest.approx(m["trained_psnr"]) and q["trained_psnr"] > 35  # = the photos' source
    assert abs(q["baked_minus_trained_db"]) == pytest.approx(abs(q["baked_psnr"] - q["trained_psnr"]))
    view = json.loads((tmp_path / "out" / "report.json").read_text())["views"][0]
    assert view["psnr_baked_vs_trained"] >= 28.0


def test_quality_reports_offpath_apart_and_the_guard_names_the_worst_view():
    from workers.common import QualityError

    def view(name, off, psnr, trained, bvt, holes):
        return {"camera": name, "offpath": off, "psnr": psnr, "psnr_trained": trained,
                "psnr_baked_vs_trained": bvt, "blocks": ["L0_0_0", "L1_0_0"],
                "background_px_in_footprint": holes, "quarter": {"psnr": psnr + 1.0}}

    views = [view("a", False, 20.0, 20.5, 30.0, 0), view("b", False, 22.0, 22.5, 20.0, 3),
             view("c", True, 15.0, 16.0, 24.0, 1)]
    q = package._quality(views, 1.0)
    assert q["views"] == 2 and q["views_offpath"] == 1
    assert q["baked_psnr"] == 21.0 and q["baked_psnr_quarter"] == 22.0 and q["trained_psnr"] == 21.5
    assert q["baked_psnr_offpath"] == 15.0 and q["trained_psnr_offpath"] == 16.0
    assert q["baked_vs_trained_psnr"] == pytest.approx(74.0 / 3) and q["background_px_in_footprint"] == 4
    package.check_scene(q, views, 20.0)
    with pytest.raises(QualityError, match=r"24.67 dB .* < package.min_psnr 25 dB \(worst view b: 20.00 dB, "
                                           r"blocks L0_0_0, L1_0_0\)"):
        package.check_scene(q, views, 25.0)
    package.check_scene(q, views, 0.0)


def test_footprint_pixels_are_surfaces_inside_the_block_grid():
    from types import SimpleNamespace

    class Cam:  # looking straight down from z = 10 over x in [-2, 2): one pixel per metre
        width, height = 4, 2

        def load_depth(self):
            return np.array([[10.0, 10.0, np.inf, 10.0], [10.0, 10.0, 10.0, 10.0]], dtype=np.float32)

        def rays(self, normalize=True):
            o = np.tile([0.0, 0.0, 10.0], (2, 4, 1))
            d = np.zeros((2, 4, 3))
            d[..., 0] = (np.arange(4) - 1.5) / 10.0
            d[..., 2] = -1.0
            return o, d

    part = SimpleNamespace(levels=[SimpleNamespace(origin=(-1.0, -1.0), cell=(1.0, 2.0), nx=2, ny=1)])
    seen = package.footprint_pixels(Cam(), part)
    # x = -1.5 and 1.5 fall outside [-1, 1]; the sky (inf) is never a surface
    assert seen.tolist() == [[False, True, False, False], [False, True, True, False]]
    assert ingest.nearest_resize(seen, 2, 1).tolist() == [[True, False]]
    empty = Cam()
    empty.load_depth = lambda: None
    assert package.footprint_pixels(empty, part) is None
