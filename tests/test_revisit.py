"""A city that changes (issue 21, docs/design.md §2.6): the procedural city's visits back (synth
``revisit``), ingest in a pinned frame (input ``frame``), the partition on a pinned grid (input
``grid``), and ``ingest.frame_from`` resolved by the orchestrator into those inputs."""

from __future__ import annotations

import OpenImageIO as oiio  # noqa: F401  (before pycolmap)

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from conftest import World, aerial_world, look_at, random_similarity, write_capture
from test_orchestrator import tiny_config
from test_synth import TINY, _files, _meta, _recipe
from orchestrator import config, plan as planmod
from orchestrator.dag import Driver, State, node_key
from orchestrator.store import Store
from workers import ingest, partition, synth
from workers.common import BadInput, parse

# ------------------------------------------------------------------------------------ synth revisit


@pytest.fixture(scope="module")
def visits(tmp_path_factory) -> tuple[synth.Recipe, Path, Path]:
    """The tiny city on its first visit and on a visit back (revisit 1)."""
    root = tmp_path_factory.mktemp("revisit")
    first, back = _recipe(TINY, {}), _recipe(TINY, {"revisit": 1})
    synth.run(first, {}, root / "first")
    synth.run(back, {}, root / "back")
    return back, root / "first", root / "back"


def test_revisit_zero_is_the_city_as_before():
    recipe = _recipe(TINY, {})
    assert recipe.revisit == 0 and synth.later_visits(synth.build_city(recipe), recipe) == []
    recorded = synth.recipe_json(recipe)
    assert "revisit" not in recorded and "revisit_views" not in recorded  # synth.json byte-identical
    assert "revisit" in synth.recipe_json(_recipe(TINY, {"revisit": 1}))
    assert "revisit_elevation" not in synth.recipe_json(_recipe(TINY, {"revisit": 1}))  # at its default
    assert synth.recipe_json(_recipe(TINY, {"revisit": 1, "revisit_elevation": 70}))["revisit_elevation"] == 70


def test_steeper_new_photos_look_down_at_their_building_at_that_angle():
    """revisit_elevation: the angle of each new photo's centre above the building's mid-height,
    seen from the building (the camera looks at that point)."""
    for elevation in (35.0, 70.0):
        recipe = _recipe(TINY, {"revisit": 1, "revisit_elevation": elevation})
        [v] = synth.later_visits(synth.build_city(recipe), recipe)
        pitch = [np.degrees(np.arcsin(-c.R[2, 2])) for c in v.cams]  # R[:, 2]: the view direction
        # a view that would stand inside something is lifted, so it looks down more steeply
        assert min(pitch) == pytest.approx(elevation, abs=0.5) and np.median(pitch) < elevation + 0.5


def test_revisit_keeps_the_old_photos_and_adds_new_ones_of_the_changed_building(visits):
    recipe, first, back = visits
    old, new = _files(first), _files(back)
    n0 = _recipe(TINY, {}).n_images
    assert recipe.n_images == n0 + recipe.revisit_views == 17
    for i in range(n0):  # the first visit's photos and depth maps, byte for byte
        for rel in (f"images/{i:04d}.png", f"depth/{i:04d}.npy"):
            assert new[rel] == old[rel], rel
    assert sorted(p.name for p in (back / "images").iterdir()) == [f"{i:04d}.png" for i in range(17)]
    meta = _meta(back)
    [rv] = meta["revisit"]
    names = [f"{i:04d}.png" for i in range(n0, 17)]
    assert rv["visit"] == 1 and rv["views"] == names
    assert [im["kind"] for im in meta["images"][n0:]] == ["revisit"] * 8
    assert all(im.get("visit") == 1 for im in meta["images"][n0:])
    assert all("visit" not in im for im in meta["images"][:n0])
    # the held-out split: the old photos' as before, and every 4th new photo
    assert meta["eval"] == _meta(first)["eval"] + [names[0], names[4]] == _meta(first)["eval"] + rv["eval"]
    assert meta["images"][:n0] == _meta(first)["images"]  # old entries (poses, splits) unchanged
    # the building changed: raised and re-coloured, and every new photo sees it as it now stands
    city = synth.build_city(recipe)
    [v] = synth.later_visits(city, recipe)
    b = v.building
    assert rv["building"] == b and rv["height_m"][1] == pytest.approx(synth.REVISIT_RAISE * rv["height_m"][0])
    assert not np.allclose(city.bld["wall"][b], v.city.bld["wall"][b])
    assert all(synth.shows_building(v.city, c, b) for c in v.cams)
    # a stale photo shows the building as it was: rendered in the changed city it differs
    assert rv["stale"] and set(rv["stale"]) <= {f"{i:04d}.png" for i in range(n0)}
    cams = [c for c, _ in synth.make_cameras(city, recipe)]
    i = int(rv["stale"][0][:4])
    assert not np.array_equal(synth.render(v.city, recipe, cams[i])[0], synth.render(city, recipe, cams[i])[0])
    assert parse(synth.Recipe, meta["recipe"], "synth") == recipe
    # the COLMAP model holds every photo; the old points keep their coordinates
    rec0, rec1 = pycolmap.Reconstruction(str(first / "sparse")), pycolmap.Reconstruction(str(back / "sparse"))
    assert rec1.num_images() == 17 and rec1.num_points3D() > rec0.num_points3D()
    xyz0 = np.array([p.xyz for _, p in sorted(rec0.points3D.items())])
    xyz1 = np.array([p.xyz for _, p in sorted(rec1.points3D.items())])
    np.testing.assert_array_equal(xyz1[:len(xyz0)], xyz0)


@pytest.mark.parametrize("data, key", [
    ({"revisit": -1}, "revisit"),
    ({"revisit": 1, "revisit_views": 0}, "revisit_views"),
    ({"revisit": 11, "n_buildings": 10}, "revisit"),
    ({"revisit": 1, "revisit_elevation": 90}, "revisit_elevation"),
])
def test_bad_revisit_is_one_line(data, key):
    with pytest.raises(BadInput) as e:
        parse(synth.Recipe, {**TINY, **data}, "synth")
    assert "\n" not in str(e.value) and key in str(e.value)


# ------------------------------------------------------------------------------- ingest: pinned frame


def superset(world: World, n_new: int = 8) -> World:
    """``world`` with ``n_new`` more photos of one corner and more points there (a visit back):
    an estimated frame moves (its origin is the points' median), a pinned one must not."""
    rng = np.random.default_rng(7)
    corner = np.array([40.0, 15.0, 0.0])
    Cs = np.array([corner + [25.0 * np.cos(a), 25.0 * np.sin(a), 30.0]
                   for a in np.linspace(0, 2 * np.pi, n_new, endpoint=False)])
    Rs = np.array([look_at(C, corner) for C in Cs])
    extra = np.column_stack([corner[0] + rng.uniform(-12, 12, 600), corner[1] + rng.uniform(-12, 12, 600),
                             rng.uniform(0.0, 20.0, 600)])
    return World(world.names + [f"new_{k:03d}.png" for k in range(n_new)],
                 np.concatenate([world.sizes, world.sizes[:n_new]]), np.concatenate([world.intr, world.intr[:n_new]]),
                 np.concatenate([world.R, Rs]), np.concatenate([world.C, Cs]),
                 np.concatenate([world.points, extra]), np.concatenate([world.rgb, world.rgb[:600]]),
                 world.camera_ids + world.camera_ids[:n_new])


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """(root, first visit's scene, second visit's source): a capture and a superset of it, in the
    same source coordinates (UTM-like offset, rotated and scaled); the second ingested in the first
    one's frame (``pinned``, through the CLI) and on its own (``free``)."""
    root = tmp_path_factory.mktemp("frame")
    rng = np.random.default_rng(11)
    world = aerial_world(seed=5, size=(48, 36))
    sim = random_similarity(rng, max_t=1e5)
    write_capture(root / "src0", world.transformed(*sim))
    write_capture(root / "src1", superset(world).transformed(*sim))
    ingest.run(ingest.Recipe(), {"source": root / "src0"}, root / "scene0")
    ingest.run(ingest.Recipe(), {"source": root / "src1"}, root / "free")
    assert ingest.main(["--source", str(root / "src1"), "--out", str(root / "pinned"),
                        "--frame", str(root / "scene0")]) == 0
    return root, root / "scene0", root / "src1"


def test_pinned_frame_keeps_the_earlier_world_from_source_poses_and_points(captures):
    root, scene0, src1 = captures
    a, free, b = (ingest.Scene.load(p) for p in (scene0, root / "free", root / "pinned"))
    assert not np.allclose(free.world_from_source, a.world_from_source)  # estimated afresh, it moves
    np.testing.assert_array_equal(b.world_from_source, a.world_from_source)
    assert b.meta["scale"] == a.meta["scale"] and b.up_method.endswith(a.up_method)
    old = {c.name: c for c in a.cameras}
    assert len(b.cameras) == len(a.cameras) + 8
    for c in b.cameras:
        if c.name in old:  # the photos both hold: their poses bit for bit, splits as before
            np.testing.assert_array_equal(c.c2w, old[c.name].c2w)
            assert c.split == old[c.name].split
    n = len(a.points)
    np.testing.assert_array_equal(b.points[:n], a.points)  # the old points, bit for bit
    # the new photos land where the first run would have put them
    M = a.world_from_source
    raw = ingest.read_source(src1, ingest.Recipe())
    assert raw.names == [c.name for c in b.cameras]
    np.testing.assert_allclose(np.array([c.center for c in b.cameras]), raw.C @ M[:3, :3].T + M[:3, 3],
                               rtol=0, atol=1e-9)
    record = json.loads((root / "pinned" / "scene.json").read_text())
    assert record["frame"]["shared_photos"] == len(a.cameras) and "frame_from" not in record["recipe"]
    assert "frame" not in json.loads((scene0 / "scene.json").read_text())


def test_a_frame_that_cannot_apply_is_one_line(captures, tmp_path, make_capture):
    root, scene0, src1 = captures
    # a new reconstruction: the same photos in other coordinates
    world = superset(aerial_world(seed=5, size=(48, 36)))
    moved = make_capture(world.transformed(*random_similarity(np.random.default_rng(2))))
    other = make_capture(dataclasses.replace(world, names=[f"x{n}" for n in world.names]))
    for src, says in ((moved.path, "source coordinates moved"), (other.path, "none of the")):
        with pytest.raises(BadInput) as e:
            ingest.run(ingest.Recipe(), {"source": src, "frame": scene0}, tmp_path / "out")
        assert "\n" not in str(e.value) and says in str(e.value)
        assert not (tmp_path / "out").exists()
    with pytest.raises(BadInput, match="frame_from: latest names a run.*--frame DIR"):
        ingest.run(parse(ingest.Recipe, {"frame_from": "latest"}, "ingest"), {"source": src1}, tmp_path / "o2")
    with pytest.raises(BadInput, match="frame_from: expected a run id or latest"):
        parse(ingest.Recipe, {"frame_from": "../x"}, "ingest")


# ------------------------------------------------------------------------------ partition: pinned grid


def test_pinned_grid_keeps_the_earlier_levels(captures):
    root, scene0, src1 = captures
    recipe = parse(partition.Recipe, {"grid": [3, 2], "min_block_pixels": 4.0, "min_cameras": 2}, "partition")
    partition.run(recipe, {"scene": scene0}, root / "p0")
    partition.run(recipe, {"scene": root / "free"}, root / "pfree")
    assert partition.main(["--scene", str(root / "pinned"), "--grid", str(root / "p0"), "--out", str(root / "p1"),
                           "--set", "grid=[3,2]", "--set", "min_block_pixels=4", "--set", "min_cameras=2"]) == 0
    p0, pfree, p1 = (json.loads((root / k / "partition.json").read_text()) for k in ("p0", "pfree", "p1"))
    assert p1["levels"] == p0["levels"] and p1["footprint"] == p0["footprint"]
    assert pfree["levels"] != p0["levels"]  # without the pin the new photos move the grid
    assert p1["grid_from"]["partition_sha256"] and "grid_from" not in p0
    # the blocks are cut again for the new scene: the new photos train the blocks they see
    n_old = len(ingest.Scene.load(scene0).cameras)
    new = {k for b in p1["blocks"] for k in b["cameras"] + b["eval_cameras"] if k >= n_old}
    assert new
    with pytest.raises(BadInput) as e:  # a grid in another frame
        partition.run(recipe, {"scene": root / "free", "grid": root / "p0"}, root / "bad")
    assert "\n" not in str(e.value) and "was cut from scene" in str(e.value)


# --------------------------------------------------------------------- orchestrator: ingest.frame_from


def prefix(cfg_path: Path, run_id: str, sets: tuple[str, ...] = ()) -> tuple[planmod.Plan, dict, Store]:
    """The graph's prefix (synth, ingest, partition) run in-process as a run of the store."""
    cfg, base = config.load(cfg_path, sets=sets)
    store = Store(cfg.store.url)
    plan = planmod.build(cfg, base, planmod.resolve_frame(cfg, store))
    store.begin_run(run_id, {"config": str(cfg_path), "name": cfg.name})
    runs = Driver(plan, store, lambda node, folder: [], run_id, use_ray=False).run()
    store.finish_run(run_id, "succeeded")
    return plan, runs, store


def scene_and_levels(store: Store, runs: dict):
    scene = ingest.Scene.load(store.materialize(runs["ingest"].digest))
    levels = json.loads((store.materialize(runs["partition"].digest) / "partition.json").read_text())["levels"]
    return scene, levels


def test_frame_from_pins_the_earlier_runs_frame_and_grid(tmp_path):
    path = tiny_config(tmp_path)
    r1, r2, r3, rf = (f"tiny-20250101-00000{k}-1" for k in range(1, 5))
    _, first, store = prefix(path, r1)
    back = ("source.synth.revisit=1",)
    plan, second, _ = prefix(path, r2, back + ("ingest.frame_from=latest",))
    ing, part = plan.node("ingest"), plan.node("partition")
    assert ing.pinned == {"frame": planmod.Pinned(r1, "ingest", first["ingest"].digest)}
    assert part.pinned == {"grid": planmod.Pinned(r1, "partition", first["partition"].digest)}
    text = planmod.describe(plan)
    assert f"frame<-ingest@{r1}" in text and f"grid<-partition@{r1}" in text
    s1, l1 = scene_and_levels(store, first)
    s2, l2 = scene_and_levels(store, second)
    assert len(s2.cameras) == len(s1.cameras) + 8
    np.testing.assert_array_equal(s2.world_from_source, s1.world_from_source)
    assert l2 == l1
    rec = store.get_run(r2)["nodes"]
    assert rec["ingest"]["pinned"]["frame"] == {"run_id": r1, "node": "ingest", "digest": first["ingest"].digest}
    assert first["ingest"].digest in rec["ingest"]["inputs"]  # a gc root while this run is kept
    # without the pin the revisit's frame and grid move; the pin is what keys the ingest apart
    plan_f, free, _ = prefix(path, rf, back)
    sf, lf = scene_and_levels(store, free)
    assert not np.array_equal(sf.world_from_source, s1.world_from_source) and lf != l1
    assert free["ingest"].key != second["ingest"].key
    assert node_key(plan_f.node("ingest"), {"source": free["synth"].digest}) == free["ingest"].key
    # pinning a pinned run passes its pins on: the same inputs, so every node is a cache hit
    plan3, third, _ = prefix(path, r3, back + (f"ingest.frame_from={r2}",))
    assert plan3.node("ingest").pinned == ing.pinned and plan3.node("partition").pinned == part.pinned
    assert {n: r.state for n, r in third.items()} == {n: State.CACHED for n in third}


def test_bad_pins_are_one_line(tmp_path):
    path = tiny_config(tmp_path)
    cfg, base = config.load(path)
    store = Store(cfg.store.url)

    def pin(value: str) -> str:
        with pytest.raises(BadInput) as e:
            planmod.resolve_frame(dataclasses.replace(cfg, ingest=dataclasses.replace(cfg.ingest, frame_from=value)),
                                  store)
        assert "\n" not in str(e.value) and str(e.value).startswith(f"ingest.frame_from: {value}: ")
        return str(e.value)

    assert "no succeeded run of 'tiny'" in pin("latest")
    assert "no such run" in pin("tiny-20250101-000000-9")
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "f").write_text("x")
    tree = store.put_tree(tmp_path / "t")
    nodes = {"ingest": {"state": "done", "outputs": tree}, "partition": {"state": "done", "outputs": tree}}
    for run_id, meta, state in (("tiny-20250101-000001-1", {"name": "tiny"}, "failed"),
                                ("other-20250101-000002-1", {"name": "other"}, "succeeded"),
                                ("plan-tiny-20250101-000003-1", {"name": "tiny", "plan": True}, "succeeded"),
                                ("tiny-20250101-000004-1", {"name": "tiny"}, "succeeded")):
        store.begin_run(run_id, meta)
        store.update_run(run_id, nodes if run_id != "tiny-20250101-000004-1" else {"ingest": nodes["ingest"]})
        store.finish_run(run_id, state)
    assert "failed, expected a succeeded run" in pin("tiny-20250101-000001-1")
    assert "of config 'other', not 'tiny'" in pin("other-20250101-000002-1")
    assert "a plan's record" in pin("plan-tiny-20250101-000003-1")
    assert "partition output of run tiny-20250101-000004-1 is not in the store" in pin("latest")


def test_plan_with_a_bad_pin_is_one_line_and_creates_no_store(tmp_path):
    path = tiny_config(tmp_path, ingest={"frame_from": "latest"})
    proc = subprocess.run([sys.executable, "-m", "orchestrator", "plan", str(path)], capture_output=True,
                          text=True, cwd=tmp_path, timeout=300)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "ingest.frame_from: latest: the store" in lines[0]
    assert not (tmp_path / "store").exists()


def test_frame_from_on_a_users_dataset_is_checked_before_it_is_stored(captures, tmp_path, make_capture):
    """A dataset folder is checked by ingest's own checks before any of it is stored (§10.1): with
    a pin, in the pinned frame, so a source whose coordinates moved fails there, as bad input."""
    root, scene0, src1 = captures
    part = {"grid": [3, 2], "min_block_pixels": 4.0, "min_cameras": 2}
    path = tiny_config(tmp_path, source={"kind": "colmap", "path": str(root / "src0")}, partition=part)
    _, first, store = prefix(path, "tiny-20250101-000001-1")
    path = tiny_config(tmp_path, source={"kind": "colmap", "path": str(src1)}, partition=part,
                       ingest={"frame_from": "latest"})
    _, second, _ = prefix(path, "tiny-20250101-000002-1")
    s1, l1 = scene_and_levels(store, first)
    s2, l2 = scene_and_levels(store, second)
    np.testing.assert_array_equal(s2.world_from_source, s1.world_from_source)
    assert l2 == l1 and len(s2.cameras) == len(s1.cameras) + 8
    world = superset(aerial_world(seed=5, size=(48, 36)))
    moved = make_capture(world.transformed(*random_similarity(np.random.default_rng(2))))
    path = tiny_config(tmp_path, source={"kind": "colmap", "path": str(moved.path)}, partition=part,
                       ingest={"frame_from": "latest"})
    cfg, base = config.load(path)
    plan = planmod.build(cfg, base, planmod.resolve_frame(cfg, store))
    store.begin_run("tiny-20250101-000003-1", {"name": "tiny"})
    runs = Driver(plan, store, lambda node, folder: [], "tiny-20250101-000003-1", use_ray=False).run()
    assert runs["ingest"].state is State.FAILED and runs["ingest"].bad_input
    assert "source coordinates moved" in runs["ingest"].error and "\n" not in runs["ingest"].error
    assert runs["ingest"].attempts == 0  # refused by the preflight, before the task


# ------------------------------------------------------------- plan: which blocks train, and why


def train_prefix(cfg_path: Path, run_id: str, sets: tuple[str, ...] = ()) -> dict:
    """The graph through train_block (synth .. gather, train_block) in-process, as a run of the store."""
    cfg, base = config.load(cfg_path, sets=sets)
    store = Store(cfg.store.url)
    plan = planmod.build(cfg, base, planmod.resolve_frame(cfg, store))
    plan.warm = planmod.resolve_warm(cfg, store)  # as run builds it
    keep = (planmod.SYNTH, planmod.INGEST, planmod.PARTITION, planmod.GATHER, planmod.TRAIN_BLOCK)

    def expand(node, folder):
        return [n for n in planmod.expand(cfg, plan, node, folder) if n.stage in keep]

    store.begin_run(run_id, {"config": str(cfg_path), "name": cfg.name})
    runs = Driver(plan, store, expand, run_id, use_ray=False).run()
    store.finish_run(run_id, "succeeded")
    return runs


def plan_text(cfg_path: Path, *sets: str, capsys) -> str:
    from orchestrator import cli

    args = ["plan", str(cfg_path)] + [x for kv in sets for x in ("--set", kv)]
    assert cli.main(args) == 0
    return capsys.readouterr().out


def test_plan_says_which_blocks_are_cached_and_why_the_others_train(tmp_path, capsys):
    path = tiny_config(tmp_path, train={"steps": 2, "eval_every": 0, "ckpt_every": 0})
    first = train_prefix(path, "tiny-20250101-000001-1")
    trains = sorted(n for n in first if n.startswith("train_block["))
    assert trains
    same = plan_text(path, capsys=capsys)
    assert f"training: {len(trains)} of {len(trains)} blocks cached, 0 to train" in same
    # a visit back on the pinned frame: the blocks the new photos see train, and the plan names them
    back = plan_text(path, "source.synth.revisit=1", "ingest.frame_from=latest", capsys=capsys)
    cfg, _ = config.load(path, sets=("source.synth.revisit=1",))
    n_old = len(ingest.Scene.load(Store(cfg.store.url).materialize(first["ingest"].digest)).cameras)
    new = {f"{k:04d}.png" for k in range(n_old, n_old + cfg.source.synth.revisit_views)}
    lines = {ln.split()[0]: ln for ln in back.splitlines() if ln.startswith("  train_block[")}
    assert sorted(lines) == trains
    seen = [n for n, ln in lines.items() if "new photo" in ln]
    assert seen and all(any(p in lines[n] for p in new) or " more" in lines[n] for n in seen)
    for n, ln in lines.items():
        assert ln.split()[1] in ("cached", "trains:")
    # without the pin the new photos move the frame: every block trains, and the plan says why
    free = plan_text(path, "source.synth.revisit=1", capsys=capsys)
    assert f"training: 0 of {len(trains)} blocks cached, {len(trains)} to train" in free
    assert free.count("the frame is not pinned (ingest.frame_from)") >= len(trains)


def test_warm_start_trains_only_the_changed_blocks_from_their_earlier_submodels(tmp_path):
    path = tiny_config(tmp_path, train={"steps": 2, "eval_every": 0, "ckpt_every": 0})
    r1 = "tiny-20250101-000001-1"
    first = train_prefix(path, r1)
    again = train_prefix(path, "tiny-20250101-000002-1", ("train.warm_start=true", "train.warm_fresh_share=0.3"))
    assert all(r.state is State.CACHED for r in again.values())  # nothing changed: the warm knobs change no key
    back = ("source.synth.revisit=1", "ingest.frame_from=latest", "train.warm_start=true", "train.warm_steps=1")
    second = train_prefix(path, "tiny-20250101-000003-1", back)
    store = Store(config.load(path)[0].store.url)
    warm = fresh = 0
    new_photos = set(json.loads((store.materialize(second["synth"].digest) / "synth.json").read_text())
                     ["revisit"][0]["views"])
    for name, r in second.items():
        if not name.startswith("train_block["):
            continue
        if r.state is State.CACHED:
            assert second[name.replace("train_block", "gather")].digest == first[name.replace("train_block", "gather")].digest
            continue
        assert r.state is State.DONE and r.node.recipe.steps == 1
        assert r.node.recipe.fresh_share == 0.5 and first[name].node.recipe.fresh_share == 0.0
        # the newest run that has the block's submodel: the second, which found it in the store
        assert r.node.pinned["warm"] == planmod.Pinned("tiny-20250101-000002-1", name, first[name].digest)
        gname = name.replace("train_block", "gather")
        assert r.node.pinned["warm_data"] == planmod.Pinned("tiny-20250101-000002-1", gname, first[gname].digest)
        meta = json.loads((store.materialize(r.digest) / "model.json").read_text())
        assert meta["metrics"]["steps"] == 1
        start = json.loads((store.materialize(r.digest) / "log.jsonl").read_text().splitlines()[0])
        fresh += bool(start["fresh_photos"])
        assert set(start["fresh_photos"]) <= new_photos
        warm += 1
    assert warm >= 1 and fresh >= 1  # the new photos, fresh to the blocks they see
    rec = store.get_run("tiny-20250101-000003-1")["nodes"]
    assert any("warm" in (n.get("pinned") or {}) for n in rec.values())


def test_a_warm_refinement_freezes_the_blocks_whose_submodels_did_not_change(tmp_path):
    """The whole graph, then a visit back with both warm starts: refine reads the earlier model set,
    freezes exactly the blocks whose submodel input is the one it refined then, and their bakes
    are the first run's bytes."""
    from test_orchestrator import run_inline

    path = tiny_config(tmp_path, train={"steps": 2, "eval_every": 0, "ckpt_every": 0},
                       refine={"mlp_steps": 2, "steps": 2, "ckpt_every": 0}, browser_check="off",
                       partition={"grid": [3, 3]})
    first, store = run_inline(path, "tiny-20250101-000001-1")
    # steep new photos of the changed building: they see some blocks of the 3x3 grid, not all
    back = ("source.synth.revisit=1", "source.synth.revisit_elevation=70", "ingest.frame_from=latest",
            "train.warm_start=true", "train.warm_steps=1", "refine.warm_start=true", "refine.warm_steps=1")
    cfg, base = config.load(path, sets=back)
    plan = planmod.build(cfg, base, planmod.resolve_frame(cfg, store))
    plan.warm = planmod.resolve_warm(cfg, store)
    assert set(plan.warm) == {n for n in first if n.startswith("train_block[")} | {"refine"}
    store.begin_run("tiny-20250101-000002-1", {"config": str(path), "name": cfg.name})
    second = Driver(plan, store, lambda node, folder: planmod.expand(cfg, plan, node, folder),
                    "tiny-20250101-000002-1", use_ray=False).run()
    ref = second["refine"]
    assert ref.state is State.DONE and ref.node.pinned["earlier"].digest == first["refine"].digest
    same = sorted(k[len("model:"):] for k, v in ref.node.inputs.items() if k.startswith("model:")
                  and second[v].digest == first[v].digest)
    assert list(ref.node.recipe.frozen) == same and ref.node.recipe.mlp_steps == 0
    trained = [n for n in second if n.startswith("train_block[")]
    cached = [n for n in trained if second[n].state is State.CACHED]
    assert 0 < len(cached) < len(trained)  # some blocks untouched, some retrained
    assert sorted(f"train_block[{b}]" for b in same) == sorted(cached)
    for n in trained:  # a cached block's data is its earlier data, byte for byte (the gather kept it)
        g = n.replace("train_block", "gather")
        assert (second[g].digest == first[g].digest) == (n in cached)
        assert second[g].node.pinned["earlier"].digest == first[g].digest
    for b in same:
        assert second[f"bake[{b}]"].digest == first[f"bake[{b}]"].digest
