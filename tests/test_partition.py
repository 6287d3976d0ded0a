"""partition: ownership, ray assignment (brute force), LOD levels, min-cameras rule, bad input."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import aerial_world, look_at, street_world, write_capture
from workers import ingest, partition
from citymath.projection import box_image_hull
from workers import common
from workers.common import BadInput, parse

FAST = dict(min_block_pixels=4.0)  # the test images are tiny (48x36)


def make_partition(scene: Path, out: Path, **recipe) -> partition.Partition:
    partition.run(parse(partition.Recipe, {**FAST, **recipe}, "partition"), {"scene": scene}, out)
    return partition.Partition.load(out)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pscene")
    cap = write_capture(root / "src", aerial_world(size=(48, 36)))
    ingest.run(ingest.Recipe(), {"source": cap.path}, root / "scene")
    return root / "scene"


@pytest.fixture(scope="module")
def full(scene_dir, tmp_path_factory) -> partition.Partition:
    """5x3 grid, all LOD levels (5x3, 3x2, 2x1, 1x1)."""
    return make_partition(scene_dir, tmp_path_factory.mktemp("full") / "p", grid=[5, 3], lod="full")


@pytest.fixture(scope="module")
def merged(tmp_path_factory) -> partition.Partition:
    """Narrow views of the middle of a wide footprint: outer blocks are merged or dropped."""
    root = tmp_path_factory.mktemp("narrow")
    world = aerial_world(size=(48, 36), rings=((40.0, 50.0, 12),), focal=60.0, half=(90.0, 40.0))
    cap = write_capture(root / "src", world)
    ingest.run(ingest.Recipe(), {"source": cap.path}, root / "scene")
    return make_partition(root / "scene", root / "p", grid=[6, 4], min_cameras=8, lod="full")


# ------------------------------------------------------------------------------ ownership


def coords(edges: np.ndarray):
    special = [float(v) for v in edges] + [float(np.nextafter(v, -np.inf)) for v in edges] + [
        float(np.nextafter(v, np.inf)) for v in edges] + [0.0, -0.0, 1e300, -1e300, 1e15, -1e15]
    return st.one_of(st.sampled_from(special), st.floats(-200, 200),
                     st.floats(allow_nan=False, allow_infinity=False))


def check_exactly_one(part: partition.Partition, level: int, x: float, y: float, allow_dropped=False):
    k = int(part.owner(x, y, level))
    holders = [b.id for b in part.level_blocks(level) if b.contains(x, y)]
    if k == -1:
        assert allow_dropped and not holders
        return
    assert part.blocks[k].level == level
    assert holders == [part.blocks[k].id], (x, y, holders, part.blocks[k].id)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_every_point_has_exactly_one_owner_per_level(full, data):
    level = data.draw(st.integers(0, len(full.levels) - 1))
    lv = full.levels[level]
    x = data.draw(coords(lv.edges(0)))
    y = data.draw(coords(lv.edges(1)))
    check_exactly_one(full, level, x, y)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_ownership_after_merges_and_drops(merged, data):
    level = data.draw(st.integers(0, len(merged.levels) - 1))
    lv = merged.levels[level]
    x = data.draw(coords(lv.edges(0)))
    y = data.draw(coords(lv.edges(1)))
    check_exactly_one(merged, level, x, y, allow_dropped=True)


def test_owner_is_vectorized_and_handles_nan(full):
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-80, 80, (7, 11)), rng.uniform(-50, 50, (7, 11))
    got = full.owner(x, y)
    assert got.shape == (7, 11)
    assert all(got[i, j] == full.owner(x[i, j], y[i, j]) for i in range(7) for j in range(11))
    assert full.owner(np.nan, 0.0) == -1
    corner = full.blocks[int(full.owner(np.inf, -np.inf))]
    assert corner.id == "L0_4_0"
    assert full.owner_ids([1e300], [1e300])[0] == "L0_4_2"


def test_levels_form_a_quadtree(full):
    assert [(lv.nx, lv.ny) for lv in full.levels] == [(5, 3), (3, 2), (2, 1), (1, 1)]
    for lv in full.levels[1:]:
        np.testing.assert_array_equal(lv.cell, np.array(full.levels[0].cell) * 2 ** lv.level)
    for b in full.blocks:
        for c in b.children:
            child = full.block(c)
            assert child.parent == b.id and child.level == b.level - 1
            x0, x1, y0, y1 = child.cell
            assert b.cell[0] <= x0 and x1 <= b.cell[1] and b.cell[2] <= y0 and y1 <= b.cell[3]
        if b.level > 0:
            assert b.children
    # nested ownership: the parent of the owner at level l owns the point at level l + 1
    rng = np.random.default_rng(1)
    x, y = rng.uniform(-100, 100, 2000), rng.uniform(-60, 60, 2000)
    for lv in full.levels[:-1]:
        lo = full.owner(x, y, lv.level)
        hi = full.owner(x, y, lv.level + 1)
        assert all(full.blocks[a].parent == full.blocks[b].id for a, b in zip(lo, hi))


def test_block_local_frame(full):
    for b in full.blocks:
        x0, x1, y0, y1 = b.cell
        corners = np.array([[x0, y0, b.center[2]], [x1, y1, b.center[2]]])
        loc = b.to_local(corners)
        assert loc.dtype == np.float32
        assert np.isclose(max(np.abs(loc[:, 0]).max(), np.abs(loc[:, 1]).max()), 1.0, atol=1e-6)
        assert b.scale == pytest.approx(2.0 / max(x1 - x0, y1 - y0))
        assert b.z_range[0] < 0.0 < b.z_range[1]


# ------------------------------------------------------------------------------ rays


def brute_force(o, d, box, n=500):
    """Pixels whose ray has a sample point inside the (closed) box: ``n`` samples spread over the
    part of the ray (t >= 0) between the box's z planes, where alone it can be inside."""
    zlo, zhi = box[4], box[5]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (zlo - o[2]) / d[:, 2], (zhi - o[2]) / d[:, 2]
    t0 = np.maximum(np.fmin(ta, tb), 0.0)
    t1 = np.minimum(np.fmax(ta, tb), 1e4)  # horizontal rays: far enough for these scenes
    hit = np.zeros(len(d), bool)
    ok = np.nonzero(t1 > t0)[0]
    u = np.linspace(0.0, 1.0, n)
    lo, hi = box[0::2], box[1::2]
    for s in range(0, len(ok), 64):
        k = ok[s:s + 64]
        t = t0[k, None] + (t1 - t0)[k, None] * u[None, :]
        p = o + t[..., None] * d[k, None, :]
        hit[k] = np.all((p >= lo) & (p <= hi), axis=-1).any(1)
    return hit


def prism_of(b: partition.Block, lv: partition.Level, margin: float) -> np.ndarray:
    mx, my = margin * lv.cell[0], margin * lv.cell[1]
    x0, x1, y0, y1 = b.owned
    return np.array([-np.inf if x0 is None else x0 - mx, np.inf if x1 is None else x1 + mx,
                     -np.inf if y0 is None else y0 - my, np.inf if y1 is None else y1 + my, *b.z_range])


def test_each_camera_trains_the_blocks_it_sees(scene_dir, tmp_path):
    part = make_partition(scene_dir, tmp_path / "p", grid=[3, 2], far_rays=False, lod="none",
                          min_cameras=1)
    scene = ingest.Scene.load(scene_dir)
    lv = part.levels[0]
    min_rays = part.meta["recipe"]["min_rays_per_camera"]
    checked = 0
    for k in (1, 6, 13):  # training cameras of both rings
        cam = scene.cameras[k]
        assert cam.split == "train"
        o, d = cam.rays()
        o, d = o.reshape(-1, 3)[0], d.reshape(-1, 3)
        for b in part.level_blocks(0):
            bf = brute_force(o, d, prism_of(b, lv, 0.1))
            if k in b.cameras:
                m = part.mask(b.id, k).ravel()
                assert np.all(m[bf]), "a pixel whose ray passes through the block is not assigned"
                assert np.count_nonzero(m & ~bf) <= 0.02 * max(1, m.sum())  # grazing segments
                checked += 1
            else:
                assert bf.sum() < min_rays
    assert checked >= 6


def test_far_rays_train_the_outer_block_they_leave_through(scene_dir, tmp_path):
    part = make_partition(scene_dir, tmp_path / "p", grid=[3, 2], lod="none", min_cameras=1)
    bare = make_partition(scene_dir, tmp_path / "q", grid=[3, 2], lod="none", min_cameras=1, far_rays=False)
    scene = ingest.Scene.load(scene_dir)
    assert part.meta["unassigned_ray_fraction"] <= bare.meta["unassigned_ray_fraction"]
    for k in part.blocks[0].cameras[:4]:
        cam = scene.cameras[k]
        _, d = cam.rays()
        d = d.reshape(-1, 3)
        masks = {b.id: part.mask(b.id, k).ravel() for b in part.blocks if k in b.cameras}
        plain = {b.id: bare.mask(b.id, k).ravel() for b in bare.blocks if k in b.cameras}
        any_hit = np.any(list(plain.values()), axis=0)
        for bid, m in masks.items():
            extra = m & ~plain[bid]
            assert not np.any(extra & any_hit)
            if extra.any():
                far = part.owner(1e12 * np.sign(d[extra, 0]), 1e12 * np.sign(d[extra, 1]))
                assert np.all(far == part._index[bid])


def per_pixel_masks(scene: ingest.Scene, part: partition.Partition) -> dict:
    """The assignment rule evaluated on every pixel (the partition's first implementation, which
    stored these masks bit by bit): {(block, camera): mask} and {block: (cameras, rays, eval)}."""
    r = part.meta["recipe"]
    masks, lists = {}, {b.id: ([], [], []) for b in part.blocks}
    for k, cam in enumerate(scene.cameras):
        o, d = cam.rays(normalize=False)
        o, d = o.reshape(-1, 3)[0], d.reshape(-1, 3)
        for lv in part.levels:
            bl = part.level_blocks(lv.level)
            hit = partition.prism_hits(o, d, np.array([prism_of(b, lv, r["margin"]) for b in bl]))
            nohit = ~hit.any(1)
            ic = int(np.clip(np.searchsorted(lv.edges(0)[1:-1], o[0], side="right"), 0, lv.nx - 1))
            jc = int(np.clip(np.searchsorted(lv.edges(1)[1:-1], o[1], side="right"), 0, lv.ny - 1))
            fi = np.where(d[:, 0] > 0, lv.nx - 1, np.where(d[:, 0] < 0, 0, ic))
            fj = np.where(d[:, 1] > 0, lv.ny - 1, np.where(d[:, 1] < 0, 0, jc))
            far = np.where(nohit, part.owner_table(lv.level)[fi, fj], -1)
            for a, b in enumerate(bl):
                if hit[:, a].sum() < r["min_rays_per_camera"]:
                    continue
                m = hit[:, a] | (far == part.blocks.index(b)) if r["far_rays"] else hit[:, a]
                masks[b.id, k] = m
                cams, rays, evals = lists[b.id]
                if cam.split == "train":
                    cams.append(k)
                    rays.append(int(m.sum()))
                else:
                    evals.append(k)
    return masks, lists


def assert_same_as_per_pixel(scene_dir: Path, part: partition.Partition) -> int:
    scene = ingest.Scene.load(scene_dir)
    masks, lists = per_pixel_masks(scene, part)
    for b in part.blocks:
        assert (b.cameras, b.camera_rays, b.eval_cameras) == lists[b.id], b.id
    for (bid, k), m in masks.items():
        assert np.array_equal(part.mask(bid, k).ravel(), m), (bid, k)
    return sum(int(m.sum()) for m in masks.values())


def test_training_pixels_are_those_of_the_per_pixel_rule(full, scene_dir):
    """Pixel runs from the projected prisms select exactly the pixels that testing every pixel's ray
    selects: aerial views, all LOD levels, far rays on."""
    assert assert_same_as_per_pixel(scene_dir, full) > 10_000


def test_per_pixel_rule_with_sky_and_far_rays(tmp_path):
    """Street-level views looking slightly up: many rays cross no prism (far rays), and cameras
    stand inside the outer blocks' prisms."""
    cap = write_capture(tmp_path / "src", street_world(size=(40, 30)))
    ingest.run(ingest.Recipe(), {"source": cap.path}, tmp_path / "scene")
    part = make_partition(tmp_path / "scene", tmp_path / "p", grid=[3, 2], min_cameras=1, lod="full")
    assert part.meta["unassigned_ray_fraction"] < 0.5
    assert assert_same_as_per_pixel(tmp_path / "scene", part) > 5_000


def test_per_pixel_rule_on_the_demo_city(tmp_path):
    """The demo's procedural city (configs/toycity.yaml's synth and partition, at 64x48)."""
    from workers import synth

    rec = parse(synth.Recipe, {"seed": 0, "width": 64, "height": 48, "supersample": 1}, "synth")
    synth.run(rec, {}, tmp_path / "synth")
    ingest.run(ingest.Recipe(), {"source": tmp_path / "synth"}, tmp_path / "scene")
    part = make_partition(tmp_path / "scene", tmp_path / "p", grid=[2, 2])
    assert len(part.blocks) == 5
    assert assert_same_as_per_pixel(tmp_path / "scene", part) > 100_000


def test_partition_over_processes_equals_serial(scene_dir, tmp_path, monkeypatch):
    make_partition(scene_dir, tmp_path / "serial", grid=[3, 2], lod="full")
    monkeypatch.setattr(partition, "TASK_WORK_S", 1e-3)
    monkeypatch.setenv("CITYWEB_NUM_CPUS", "2")
    calls = []
    real = common.parallel_map

    def spy(fn, items, min_items=None):
        calls.append((len(items), min_items))
        return real(fn, items, min_items)

    monkeypatch.setattr(partition, "parallel_map", spy)
    make_partition(scene_dir, tmp_path / "pool", grid=[3, 2], lod="full")
    assert calls and max(n for n, _ in calls) >= 8 and all(m == 1 for _, m in calls)
    for a in sorted((tmp_path / "serial").rglob("*.npz")):
        assert a.read_bytes() == (tmp_path / "pool" / a.relative_to(tmp_path / "serial")).read_bytes()
    assert (tmp_path / "serial" / "partition.json").read_text() == (tmp_path / "pool" / "partition.json").read_text()


def test_parallel_map_keeps_order(monkeypatch):
    monkeypatch.setattr(common, "MIN_ITEMS_PER_TASK", 2)
    monkeypatch.setenv("CITYWEB_NUM_CPUS", "3")
    assert common.parallel_map(abs, list(range(-10, 0))) == list(range(10, 0, -1))


@st.composite
def camera_and_box(draw):
    C = np.array([draw(st.floats(-50, 50)), draw(st.floats(-50, 50)), draw(st.floats(0.5, 80))])
    target = np.array([draw(st.floats(-60, 60)), draw(st.floats(-60, 60)), draw(st.floats(-10, 40))])
    if np.linalg.norm(target - C) < 1 or np.linalg.norm((target - C)[:2]) < 1e-3:
        target = C + np.array([1.0, 0.5, -0.3])
    R = look_at(C, target, draw(st.floats(-0.5, 0.5)))
    f = draw(st.floats(8, 80))
    lo = [draw(st.floats(-40, 30)) for _ in range(3)]
    ext = [draw(st.floats(0.5, 40)) for _ in range(3)]
    box = np.array([lo[0], lo[0] + ext[0], lo[1], lo[1] + ext[1], lo[2], lo[2] + ext[2]])
    for a in range(4):
        if draw(st.booleans()):
            box[a] = -np.inf if a % 2 == 0 else np.inf
    cam = ingest.Camera(name="c", width=draw(st.integers(8, 48)), height=draw(st.integers(8, 40)), fx=f,
                        fy=f * draw(st.floats(0.9, 1.1)), cx=draw(st.floats(0, 40)), cy=draw(st.floats(0, 30)),
                        c2w=np.concatenate([R, C[:, None]], 1), split="train", image="c.png")
    return cam, box


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(camera_and_box())
def test_box_spans_equal_every_pixel_tested(cb):
    """Random cameras (inside, beside, above boxes; looking anywhere) and boxes with infinite sides."""
    cam, box = cb
    o, d = cam.rays(normalize=False)
    ref = partition.prism_hits(o.reshape(-1, 3)[0], d.reshape(-1, 3), box[None])[:, 0].reshape(cam.height, cam.width)
    lo, hi = partition.box_spans(cam, box[None])
    cols = np.arange(cam.width)[None, :]
    got = (cols >= lo[0][:, None]) & (cols < hi[0][:, None])
    assert np.array_equal(got, ref)


def test_box_hull_of_a_cube_in_front():
    hull = box_image_hull([-.5, .5, -.5, .5, 9.5, 10.5], np.zeros(3), np.eye(3), 100, 100, 50, 50, 100, 100)
    assert np.allclose(hull.min(0), 50 - 50 / 9.5) and np.allclose(hull.max(0), 50 + 50 / 9.5)
    assert len(box_image_hull([-1, 1, -1, 1, -5, -2], np.zeros(3), np.eye(3), 100, 100, 50, 50, 100, 100)) == 0
    # beside the image: outside the view, though in front
    assert len(box_image_hull([20, 21, -.5, .5, 9.5, 10.5], np.zeros(3), np.eye(3), 100, 100, 50, 50, 100, 100)) == 0


def test_camera_lists_and_masks(full, scene_dir):
    scene = ingest.Scene.load(scene_dir)
    rays = json.loads((full.root / "partition.json").read_text())
    assert rays["format"] == "cityweb.partition/2"
    for b in full.blocks:
        assert b.cameras == sorted(b.cameras) and len(b.camera_rays) == len(b.cameras)
        assert all(scene.cameras[k].split == "train" for k in b.cameras)
        assert all(scene.cameras[k].split == "eval" for k in b.eval_cameras)
        with np.load(full.root / "masks" / f"{b.id}.npz") as z:
            assert sorted(z.files) == sorted(f"cam_{k}" for k in b.cameras + b.eval_cameras)
        for k, n in zip(b.cameras[:3], b.camera_rays[:3]):
            m = full.mask(b.id, k)
            assert m.shape == (scene.cameras[k].height, scene.cameras[k].width)
            assert m.sum() == n >= 64
        assert b.n_rays == sum(b.camera_rays)


def test_artifacts_are_deterministic(scene_dir, tmp_path):
    digests = []
    for k in range(2):
        make_partition(scene_dir, tmp_path / f"p{k}", grid=[2, 2])
        files = sorted(p for p in (tmp_path / f"p{k}").rglob("*") if p.is_file())
        digests.append({p.relative_to(tmp_path / f"p{k}").as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                        for p in files})
    assert digests[0] == digests[1] and "masks/L0_0_0.npz" in digests[0]


# ------------------------------------------------------------------------------ levels and rules


def test_one_block_scene(scene_dir, tmp_path):
    part = make_partition(scene_dir, tmp_path / "p")
    assert len(part.blocks) == 1 and len(part.levels) == 1
    b = part.blocks[0]
    assert b.owned == (None, None, None, None) and b.parent is None and not b.children
    assert part.left_out == [{"what": "LOD levels", "reason": "the scene fits one block"}]
    assert np.all(part.owner([-1e300, 0.0, 1e300], [5.0, -1e300, 1e300]) == 0)
    assert "LOD levels: the scene fits one block" in part.summary()


def test_lod_rule_uses_viewing_distances(full, scene_dir, tmp_path):
    auto = make_partition(scene_dir, tmp_path / "auto", grid=[5, 3])
    lod = auto.meta["lod"]
    expect = min(4, 1 + int(np.floor(np.log2(lod["d_hi"] / lod["d_lo"]))))
    assert len(auto.levels) == expect < 4
    reasons = {e["what"]: e["reason"] for e in auto.left_out}
    for l in range(expect, 4):
        assert reasons[f"LOD level {l}"].startswith("no viewing distance needs it")
    none = make_partition(scene_dir, tmp_path / "none", grid=[5, 3], lod="none")
    assert len(none.levels) == 1 and {e["reason"] for e in none.left_out} == {"lod: none"}
    capped = make_partition(scene_dir, tmp_path / "capped", grid=[5, 3], lod="full", max_levels=2)
    assert len(capped.levels) == 2 and "max_levels 2" in capped.summary()
    assert len(full.levels) == 4 and not [e for e in full.left_out if e["what"].startswith("LOD")]


def test_more_levels_when_the_capture_has_near_and_far_views(tmp_path):
    near_far = aerial_world(size=(48, 36), rings=((60.0, 12.0, 10), (70.0, 250.0, 10)), focal=40.0)
    cap = write_capture(tmp_path / "src", near_far)
    ingest.run(ingest.Recipe(), {"source": cap.path}, tmp_path / "scene")
    part = make_partition(tmp_path / "scene", tmp_path / "p", grid=[8, 4], min_cameras=1, min_block_pixels=1.0)
    assert len(part.levels) >= 3


def test_min_cameras_merges_or_drops_and_says_so(merged):
    msgs = {e["what"]: e for e in merged.left_out if e["what"].startswith("block L0")}
    assert any("merged into" in e["reason"] for e in msgs.values())
    assert any("dropped" in e["reason"] for e in msgs.values())
    for what, e in msgs.items():
        assert "< min_cameras 8" in e["reason"]
        if "dropped" in e["reason"]:
            assert len(e["owned"]) == 4
        else:
            target = e["reason"].split("merged into ")[1]
            assert target in merged._index or f"block {target}" in msgs
    lv = merged.levels[0]
    xe, ye = lv.edges(0), lv.edges(1)
    cells = np.zeros((lv.nx, lv.ny), int)
    for b in merged.level_blocks(0):
        assert len(b.cameras) >= 8
        i0, i1, j0, j1 = b.span
        assert b.cell == pytest.approx((xe[i0], xe[i1], ye[j0], ye[j1]))  # a rectangle of cells
        assert i0 >> 1 == (i1 - 1) >> 1 and j0 >> 1 == (j1 - 1) >> 1  # inside one LOD parent
        assert b.parent is not None and b.id in merged.block(b.parent).children
        cells[i0:i1, j0:j1] += 1
    assert cells.max() == 1
    # the cells no block covers are exactly those of the dropped blocks: owner -1 there, said so
    for i, j in zip(*np.nonzero(cells == 0)):
        x, y = (xe[i] + xe[i + 1]) / 2, (ye[j] + ye[j + 1]) / 2
        assert merged.owner(x, y) == -1
        assert any(_inside(e["owned"], x, y) for e in msgs.values() if "dropped" in e["reason"])
    assert "dropped" in merged.summary()


def _inside(owned, x, y):
    x0, x1, y0, y1 = owned
    return (x0 is None or x >= x0) and (x1 is None or x < x1) and (y0 is None or y >= y0) and (y1 is None or y < y1)


def test_block_size_m(scene_dir, tmp_path):
    part = make_partition(scene_dir, tmp_path / "p", block_size_m=30.0, lod="none")
    lv = part.levels[0]
    fp = part.meta["footprint"]
    ext = np.array(fp["max"]) - np.array(fp["min"])
    assert (lv.nx, lv.ny) == tuple(int(np.ceil(e / 30.0)) for e in ext)
    assert lv.cell == (30.0, 30.0)
    centre = (np.array(fp["max"]) + np.array(fp["min"])) / 2
    np.testing.assert_allclose([lv.origin[0] + lv.nx * 15.0, lv.origin[1] + lv.ny * 15.0], centre)


def test_footprint_from_views(scene_dir, tmp_path):
    part = make_partition(scene_dir, tmp_path / "p", grid=[2, 2], footprint="views")
    fp = part.meta["footprint"]
    assert np.all(np.array(fp["max"]) > np.array(fp["min"]))


# ------------------------------------------------------------------------------ bad input


def run_cli(scene: Path, out: Path, *extra: str) -> int:
    return partition.main(["--scene", str(scene), "--out", str(out), *extra])


def one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def test_grid_finer_than_the_cameras_support(scene_dir, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli(scene_dir, out, "--set", "grid=[40, 20]") == 2
    line = one_line(capsys.readouterr().err)
    assert "partition.grid [40, 20]" in line and "finer than the cameras can support" in line
    assert not out.exists() and not list(tmp_path.iterdir())
    # the default min_block_pixels refuses 6x3 on 48x36 images, after the ray pass
    assert run_cli(scene_dir, out, "--set", "grid=[6, 3]") == 2
    line = one_line(capsys.readouterr().err)
    assert "pixels in the views that see it" in line
    assert not list(tmp_path.iterdir())


def test_bad_recipes_and_inputs(scene_dir, tmp_path, capsys):
    assert run_cli(scene_dir, tmp_path / "a", "--set", "grid=[2, 2]", "--set", "block_size_m=10") == 2
    assert "give one, not both" in one_line(capsys.readouterr().err)
    assert run_cli(scene_dir, tmp_path / "b", "--set", "gird=[2, 2]") == 2
    assert "gird" in one_line(capsys.readouterr().err)
    assert run_cli(tmp_path / "nowhere", tmp_path / "c") == 2
    assert "scene.json" in one_line(capsys.readouterr().err)
    with pytest.raises(BadInput, match="min_cameras"):
        make_partition(scene_dir, tmp_path / "d", min_cameras=100)


def test_cli_success_and_summary(scene_dir, tmp_path, capsys):
    assert run_cli(scene_dir, tmp_path / "ok", "--set", "grid=[2, 2]", "--set", "min_block_pixels=4",
                   "--summary") == 0
    out = capsys.readouterr().out
    metrics = json.loads(out.splitlines()[0])
    assert metrics["grid"] == [2, 2] and metrics["n_blocks"] == sum(metrics["blocks_per_level"])
    assert "partition: 2x2 grid" in out and "L0_1_1" in out and "cameras" in out


def test_partition_work_grows_with_rows_not_pixels(tmp_path, monkeypatch):
    """The same capture at 4x the width and height (16x the pixels): the exact ray tests the partition
    runs grow about 4x (the prisms' outlines), and the stored runs about 4x (the rows)."""
    tested = []
    real = partition.prism_hits

    def counting(o, d, boxes):
        tested[-1] += len(d) * len(boxes)
        return real(o, d, boxes)

    monkeypatch.setattr(partition, "prism_hits", counting)
    sizes = {}
    for w, h in ((32, 24), (128, 96)):
        cap = write_capture(tmp_path / f"src{w}", aerial_world(size=(w, h), focal=30.0 * w / 32))
        ingest.run(ingest.Recipe(), {"source": cap.path}, tmp_path / f"scene{w}")
        tested.append(0)
        part = make_partition(tmp_path / f"scene{w}", tmp_path / f"p{w}", grid=[3, 2], lod="full")
        runs = 0
        for b in part.blocks:
            with np.load(part.root / "masks" / f"{b.id}.npz") as z:
                runs += sum(len(z[k]) for k in z.files)
        sizes[w] = (tested[-1], runs, sum(b.n_rays for b in part.blocks))
    (t0, r0, n0), (t1, r1, n1) = sizes[32], sizes[128]
    assert 14 < n1 / n0 < 18  # 16x the assigned pixels
    assert t1 / t0 < 6 and r1 / r0 < 6, sizes
