"""A block's gathered data (workers.blockdata, stage workers.gather): what train_block reads, saved
bit for bit, and unchanged by a photo that does not see the block."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import OpenImageIO  # noqa: F401  (before pycolmap, which the workers import)

from test_train_block import TINY, make_city
from orchestrator.dag import tree_digest
from workers import blockdata, gather, partition, train_block as tb
from workers.common import BadInput, parse
from workers.ingest import Scene


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    return make_city(tmp_path_factory.mktemp("blockdata"))


def recipe(**kw) -> tb.Recipe:
    return parse(tb.Recipe, {**TINY, "block": "L0_0_0", "steps": 6, "eval_every": 3, "ckpt_every": 0, **kw})


def gathered(city, out: Path, block: str = "L0_0_0", **kw) -> Path:
    gather.run(gather.from_train(recipe(**kw), block), {"scene": city["scene"], "partition": city["partition"]}, out)
    return out


def test_saved_data_is_the_gathered_data_bit_for_bit(city, tmp_path):
    rec = recipe()
    a = blockdata.gather(city["scene"], city["partition"], "L0_0_0", rec, log=lambda s: None)
    b = blockdata.BlockData.load(gathered(city, tmp_path / "d"))
    assert b.info.id == a.info.id and np.array_equal(b.info.center, a.info.center) and b.info.scale == a.info.scale
    assert b.ground_local == a.ground_local and torch.equal(b.prior, a.prior) and a.prior.any()
    pa, pb = a.rays.pixels, b.rays.pixels
    for k in ("starts", "pix", "rgb8", "near", "intr", "pose", "width"):
        assert torch.equal(getattr(pa, k), getattr(pb, k)), k
    assert torch.equal(a.rays.depth_idx, b.rays.depth_idx) and torch.equal(a.rays.depth_s, b.rays.depth_s)
    assert [c.name for c in pa.cams] == [c.name for c in pb.cams]
    idx = torch.arange(0, len(a.rays), 7)
    ra, rb = a.rays.batch(idx), b.rays.batch(idx)
    for f in dataclasses.fields(ra):  # bit for bit (the depth targets are NaN where a ray has none)
        torch.testing.assert_close(getattr(ra, f.name), getattr(rb, f.name), rtol=0, atol=0, equal_nan=True)
    assert len(a.evals) == len(b.evals) > 0
    for va, vb in zip(a.evals, b.evals):
        assert va.name == vb.name and torch.equal(va.image, vb.image) and torch.equal(va.mask, vb.mask)
        assert all(torch.equal(x, y) for x, y in zip(va.local_rays(), vb.local_rays()))
    # deterministic bytes: gathering again gives the same tree
    assert tree_digest(gathered(city, tmp_path / "again")) == tree_digest(tmp_path / "d")


def test_training_from_the_gathered_data_is_training_from_the_scene(city, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rec = recipe()
        tb.run(rec, {"scene": city["scene"], "partition": city["partition"]}, tmp_path / "direct")
        tb.run(rec, {"data": gathered(city, tmp_path / "d")}, tmp_path / "via")
    finally:
        torch.set_num_threads(n)
    assert (tmp_path / "direct" / "model.safetensors").read_bytes() == (tmp_path / "via" / "model.safetensors").read_bytes()
    ma, mb = (json.loads((tmp_path / d / "model.json").read_text())["metrics"] for d in ("direct", "via"))
    assert ma["psnr"] == mb["psnr"] and ma["train_rays"] == mb["train_rays"]


def test_data_of_another_block_or_recipe_is_refused(city, tmp_path):
    d = gathered(city, tmp_path / "d")
    with pytest.raises(BadInput, match="data of block 'L0_0_0', expected 'L0_1_0'"):
        tb.load_data(recipe(block="L0_1_0"), {"data": d})
    with pytest.raises(BadInput, match="gathered with another recipe: occupancy_resolution 32 .recipe: 64."):
        tb.load_data(recipe(occupancy_resolution=64), {"data": d})
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "data.json").write_text(json.dumps({"format": "cityweb.block_data/1"}))
    with pytest.raises(BadInput, match="data.npz: not a block's data"):
        blockdata.BlockData.load(tmp_path / "bad")
    assert gather.main(["--scene", str(city["scene"]), "--partition", str(city["partition"]), "--block", "L9_9_9",
                        "--out", str(tmp_path / "none")]) == 2
    assert not (tmp_path / "none").exists() or not any((tmp_path / "none").iterdir())
    # train_block takes the data or the scene and partition, not both and not neither
    for extra in (["--data", str(d), "--scene", str(city["scene"]), "--partition", str(city["partition"])], []):
        assert tb.main([*extra, "--block", "L0_0_0", "--out", str(tmp_path / "both")]) == 2


def _block_boxes(part_dir: Path) -> dict[str, list]:
    return {b["id"]: b for b in json.loads((part_dir / "partition.json").read_text())["blocks"] if b["level"] == 0}


def test_a_photo_that_does_not_see_a_block_leaves_its_data_byte_identical(city, tmp_path):
    """A new low photo looking straight down onto one block, named to sort among the old photos (so
    every later camera index shifts), on the pinned grid: the other block's data is the same bytes,
    the seen block's is not."""
    scene = Scene.load(city["scene"])
    blocks = _block_boxes(city["partition"])
    seen = "L0_1_0" if "L0_1_0" in blocks else sorted(blocks)[-1]
    other = next(b for b in sorted(blocks) if b != seen)
    x0, x1, y0, y1 = blocks[seen]["cell"]
    old = scene.cameras[3]
    R = np.diag([1.0, -1.0, -1.0])  # looking down, image x along world x
    centre = [(x0 + x1) / 2, (y0 + y1) / 2, 12.0]
    new = dataclasses.replace(old, name=old.name.replace(".", "a."), c2w=np.hstack([R, np.array(centre)[:, None]]),
                              split="train", fx=old.fx * 3, fy=old.fy * 3)
    scene.cameras.insert(4, new)
    # in the first scene's frame, as ingest with that scene as its frame records it
    scene.meta["frame"] = {"scene_sha256": hashlib.sha256((city["scene"] / "scene.json").read_bytes()).hexdigest()}
    scene.save(tmp_path / "scene2")
    part_rec = parse(partition.Recipe, {"grid": [2, 1], "min_cameras": 2, "min_rays_per_camera": 16})
    partition.run(part_rec, {"scene": tmp_path / "scene2", "grid": city["partition"]}, tmp_path / "part2")
    city2 = {"scene": tmp_path / "scene2", "partition": tmp_path / "part2"}
    b2 = _block_boxes(tmp_path / "part2")
    names2 = [c.name for c in Scene.load(tmp_path / "scene2").cameras]
    assert new.name in [names2[k] for k in b2[seen]["cameras"]]
    assert new.name not in [names2[k] for k in b2[other]["cameras"] + b2[other].get("eval_cameras", [])]
    assert tree_digest(gathered(city, tmp_path / "o1", other)) == tree_digest(gathered(city2, tmp_path / "o2", other))
    assert tree_digest(gathered(city, tmp_path / "s1", seen)) != tree_digest(gathered(city2, tmp_path / "s2", seen))


def test_a_warm_start_begins_from_the_earlier_submodel(city, tmp_path, monkeypatch):
    from workers.submodel import load_submodel

    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    d = gathered(city, tmp_path / "d")
    tb.run(recipe(), {"data": d}, tmp_path / "cold")
    still = recipe(steps=1, lr=1e-20, lr_final=1e-20)  # one step that cannot move a weight
    tb.run(still, {"data": d, "warm": tmp_path / "cold"}, tmp_path / "warm")
    tb.run(still, {"data": d}, tmp_path / "fresh")
    a, w, f = (load_submodel(tmp_path / k).state_dict() for k in ("cold", "warm", "fresh"))
    assert all(torch.allclose(w[k], a[k], atol=1e-6) for k in a)
    assert not all(torch.allclose(f[k], a[k], atol=1e-6) for k in a)
    start = json.loads((tmp_path / "warm" / "log.jsonl").read_text().splitlines()[0])
    assert start["event"] == "start" and start["warm"] is True
    with pytest.raises(BadInput, match="another field architecture"):
        tb.run(recipe(steps=1, mlp_width=8), {"data": d, "warm": tmp_path / "cold"}, tmp_path / "other")
    with pytest.raises(BadInput, match="block 'L0_0_0', expected 'L0_1_0'"):
        tb.run(recipe(block="L0_1_0", steps=1), {"data": gathered(city, tmp_path / "d1", "L0_1_0"),
                                                 "warm": tmp_path / "cold"}, tmp_path / "elsewhere")
    # another block's data as the earlier data: one line, nothing written
    with pytest.raises(BadInput, match=r"block 'L0_1_0', expected 'L0_0_0' \(input warm_data\)") as e:
        tb.run(still, {"data": d, "warm": tmp_path / "cold", "warm_data": tmp_path / "d1"}, tmp_path / "wrong")
    assert "\n" not in str(e.value) and not (tmp_path / "wrong").exists()
    with pytest.raises(BadInput, match="block 'L0_1_0', expected 'L0_0_0'") as e:
        gather.run(gather.from_train(recipe(), "L0_0_0"), {"scene": city["scene"], "partition": city["partition"],
                                                           "earlier": tmp_path / "d1"}, tmp_path / "g")
    assert "\n" not in str(e.value) and not (tmp_path / "g").exists()


def _with_cameras(data: blockdata.BlockData, cams: list, rgb8: torch.Tensor) -> blockdata.BlockData:
    px = data.rays.pixels
    pixels = blockdata.PixelRays(cams, px.starts, px.pix, rgb8, px.near.numpy())
    rays = blockdata.Rays(pixels, data.rays.center, data.rays.scale, data.rays.depth_idx, data.rays.depth_s)
    return dataclasses.replace(data, rays=rays)


def test_fresh_cameras_are_the_photos_new_moved_or_reshot_since_the_earlier_data(city, tmp_path):
    """A warm start's fresh photos: the same data has none; a camera moved (its pose) or re-shot (a
    colour at a pixel both hold) is fresh, and so is every camera an earlier data lacks."""
    data = blockdata.BlockData.load(gathered(city, tmp_path / "d"))
    px = data.rays.pixels
    assert len(px.cams) >= 3
    assert blockdata.fresh_cameras(data, data) == []
    cams = list(px.cams)
    c2w = cams[0].c2w.copy()
    c2w[0, 3] += 1e-9
    cams[0] = dataclasses.replace(cams[0], c2w=c2w)
    rgb8 = px.rgb8.clone()
    rgb8[int(px.starts[2])] ^= 1  # one bit of one pixel of the third photo
    assert blockdata.fresh_cameras(_with_cameras(data, cams, rgb8), data) == [0, 2]
    renamed = [dataclasses.replace(c, name=f"x{c.name}") if k == 1 else c for k, c in enumerate(px.cams)]
    assert blockdata.fresh_cameras(_with_cameras(data, renamed, px.rgb8), data) == [1]


def test_a_warm_start_draws_its_fresh_share_from_the_fresh_photos(city, tmp_path):
    """fresh_share of each batch from the fresh cameras' rays, the rest uniform; without fresh
    cameras, or trained cold, the draws are the uniform ones, bit for bit."""
    data = blockdata.BlockData.load(gathered(city, tmp_path / "d"))
    px = data.rays.pixels
    cpu = torch.device("cpu")

    def draws(rec, warm, fresh):
        t = tb.Trainer(rec, data.info, data.rays, data.evals, data.prior, cpu, lambda s: None, warm=warm, fresh=fresh)
        return t.draw(1000)

    rec = recipe(fresh_share=0.25)
    fresh = [1, 3] if len(px.cams) > 3 else [1]
    idx = draws(rec, True, fresh)
    slot = px.camera_of(idx)
    assert torch.isin(slot[:250], torch.tensor(fresh)).all()
    for k in fresh:  # each fresh photo in its share of the fresh rays
        assert (slot[:250] == k).any()
    assert not torch.isin(slot[250:], torch.tensor(fresh)).all()
    uniform = draws(rec, False, fresh)
    assert torch.equal(uniform, draws(rec, True, []))
    assert torch.equal(uniform, draws(recipe(fresh_share=0.0), True, fresh))


def test_points_beyond_a_block_leave_its_own_content_as_it_was(city, tmp_path):
    """Sparse points added in the far part of another block change this block's data (its prior's
    far field, near bounds, depth targets) but not its own content, which a gather under a pinned
    frame keeps (``same_own_content``); a point added inside its prism changes it."""
    blocks = _block_boxes(city["partition"])
    me, other = "L0_0_0", next(b for b in sorted(blocks) if b != "L0_0_0")
    before = blockdata.BlockData.load(gathered(city, tmp_path / "d0", me))

    def with_points(name, xyz):
        scene = Scene.load(city["scene"])
        scene.points = np.concatenate([scene.points, np.asarray(xyz, dtype=np.float64)])
        scene.points_rgb = np.concatenate([scene.points_rgb, np.zeros((len(xyz), 3), dtype=np.uint8)])
        scene.meta["frame"] = {"scene_sha256": hashlib.sha256((city["scene"] / "scene.json").read_bytes()).hexdigest()}
        scene.save(tmp_path / name)
        part_rec = parse(partition.Recipe, {"grid": [2, 1], "min_cameras": 2, "min_rays_per_camera": 16})
        partition.run(part_rec, {"scene": tmp_path / name, "grid": city["partition"]}, tmp_path / f"{name}-part")
        c = {"scene": tmp_path / name, "partition": tmp_path / f"{name}-part"}
        return blockdata.BlockData.load(gathered(c, tmp_path / f"{name}-data", me))

    x0, x1, y0, y1 = blocks[other]["cell"]
    my = (y0 + y1) / 2
    far_x = x1 - 0.1 * (x1 - x0) if blocks[other]["owned"][0] is not None else x0 + 0.1 * (x1 - x0)
    rng = np.random.default_rng(0)
    far = np.column_stack([np.full(40, far_x), my + rng.uniform(-1, 1, 40) * 0.3 * (y1 - y0), rng.uniform(0.5, 3.0, 40)])
    away = with_points("far", far)
    assert blockdata.same_own_content(away, before) and away.own_points == before.own_points
    assert not (torch.equal(away.prior, before.prior) and torch.equal(away.rays.pixels.near, before.rays.pixels.near)
                and torch.equal(away.rays.depth_s, before.rays.depth_s))  # the data itself did change
    c0, c1, c2, c3 = blocks[me]["cell"]
    z0, z1 = blocks[me]["z_range"]
    inside = np.array([[(c0 + c1) / 2, (c2 + c3) / 2, (z0 + z1) / 2]])
    near = with_points("inside", inside)
    assert not blockdata.same_own_content(near, before) and near.own_points != before.own_points
    assert blockdata.same_own_content(before, before)
