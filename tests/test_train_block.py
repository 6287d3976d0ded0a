"""The per-block training stage (workers.train_block) on a tiny procedural city."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import OpenImageIO  # noqa: F401  (before pycolmap, which the workers import)

from workers import blockdata, rays, submodel, train_block as tb
from workers.common import BadInput, FolderCheckpointer, parse

TINY = {
    "grid_resolution": 32, "triplane_resolution": 64, "grid_levels": 4, "grid_log2_hashmap_size": 12,
    "grid_base_resolution": 4, "plane_levels": 4, "plane_log2_hashmap_size": 12, "plane_base_resolution": 8,
    "mlp_width": 16, "samples": 96, "occupancy_resolution": 32, "rays_per_batch": 256, "sparsity_points": 256,
    "lpips": False,
}


def make_city(root: Path, width: int = 48, height: int = 36, appearance: dict | None = None) -> dict:
    """synth -> ingest -> partition (2 x 1 blocks) of a 16-view city photographed at width x height
    (``appearance``: the synth recipe's per-photo exposure jitter)."""
    from workers import ingest, partition, synth

    for d in ("synth", "scene", "part"):
        (root / d).mkdir(parents=True)
    rec = parse(synth.Recipe, {
        "width": width, "height": height, "supersample": 1, "n_buildings": 6, "n_trees": 8, "extent_m": 100.0,
        "footprint_m": [10.0, 20.0], "height_range_m": [8.0, 30.0], "points_per_image": 64, "eval_every": 4,
        "capture": {"circles": 2, "images_per_circle": 8, "altitude_m": [50.0, 80.0], "radius_m": [90.0, 70.0]},
        **({"appearance": appearance} if appearance else {})})
    synth.run(rec, {}, root / "synth")
    ingest.run(ingest.Recipe(), {"source": root / "synth"}, root / "scene")
    partition.run(parse(partition.Recipe, {"grid": [2, 1], "min_cameras": 2, "min_rays_per_camera": 16}),
                  {"scene": root / "scene"}, root / "part")
    return {"scene": root / "scene", "partition": root / "part"}


@pytest.fixture(scope="module")
def tiny_city(tmp_path_factory):
    """The 48 x 36 pixel city."""
    return make_city(tmp_path_factory.mktemp("tinycity"))


@pytest.fixture
def one_thread(monkeypatch):
    """Deterministic settings: one thread (train_block takes its thread count from OMP_NUM_THREADS)."""
    n = torch.get_num_threads()
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _recipe(**kw) -> tb.Recipe:
    return parse(tb.Recipe, {**TINY, "block": "L0_0_0", **kw})


def _lines(folder: Path) -> list[dict]:
    return [json.loads(x) for x in (folder / "log.jsonl").read_text().splitlines() if x.strip()]


def _tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(path))


class _StopAfter:
    """A checkpointer that dies right after saving step ``k`` (a crashed task)."""

    class Died(Exception):
        pass

    def __init__(self, inner: FolderCheckpointer, k: int):
        self.inner, self.k = inner, k

    def latest(self):
        return self.inner.latest()

    def save(self, step, folder):
        self.inner.save(step, folder)
        if step == self.k:
            raise self.Died(step)


def test_loss_falls_and_eval_psnr_rises(tiny_city, tmp_path, one_thread, monkeypatch):
    # also: LPIPS unavailable is said in the log and training goes on
    from citymath import metrics

    monkeypatch.setattr(metrics, "load_lpips", lambda device="cpu": (None, "LPIPS unavailable: test"))
    out = tmp_path / "out"
    # the first evaluation comes early: a 64-step model of this 48x36 city learns its colours in
    # about 12 steps and its geometry much later
    m = tb.run(_recipe(steps=64, eval_every=8, lpips=True, lr_warmup=4), tiny_city, out)
    lines = _lines(out)
    evals = [x for x in lines if "psnr" in x]
    assert [x["step"] for x in evals] == [8, 16, 24, 32, 40, 48, 56, 64]
    assert evals[-1]["loss"] < 0.8 * evals[0]["loss"]
    assert evals[-1]["psnr"] > evals[0]["psnr"] + 0.5
    assert all(x["wall_s"] >= 0 and x["cpu_s"] >= 0 and x["ssim"] is not None for x in evals)
    assert all(x["lpips"] is None for x in evals)
    assert any(x.get("event") == "lpips_unavailable" for x in lines)
    assert m["psnr"] == evals[-1]["psnr"] and m["steps"] == 64
    for k in ("rays_per_s", "samples_per_s", "samples_per_ray"):
        assert evals[-1][k] > 0


def test_resume_is_bit_identical(tiny_city, tmp_path, one_thread):
    rec = _recipe(steps=18, eval_every=6, ckpt_every=6)
    tb.run(rec, tiny_city, tmp_path / "a", FolderCheckpointer(tmp_path / "ck_a"))
    ck = FolderCheckpointer(tmp_path / "ck_b")
    with pytest.raises(_StopAfter.Died):
        tb.run(rec, tiny_city, tmp_path / "b1", _StopAfter(ck, 12))
    assert ck.latest().name == "step_00000012"
    tb.run(rec, tiny_city, tmp_path / "b2", ck)
    a, b = _tensors(tmp_path / "a" / "model.safetensors"), _tensors(tmp_path / "b2" / "model.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    la, lb = _lines(tmp_path / "a"), _lines(tmp_path / "b2")
    ev_a = [(x["step"], x["psnr"], x["loss"]) for x in la if "psnr" in x]
    ev_b = [(x["step"], x["psnr"], x["loss"]) for x in lb if "psnr" in x]
    assert ev_a == ev_b  # the log carries the evals from before the interruption too
    assert any(x.get("event") == "resumed" and x["from_step"] == 12 for x in lb)


def test_bad_checkpoints_are_refused(tiny_city, tmp_path, one_thread):
    rec = _recipe(steps=4, eval_every=0, ckpt_every=2)
    ck = FolderCheckpointer(tmp_path / "ck", keep=5)
    tb.run(rec, tiny_city, tmp_path / "a", ck)
    good = ck.latest()
    state = good / "state.safetensors"
    data = state.read_bytes()
    # another recipe
    with pytest.raises(BadInput, match="state.safetensors.*another recipe"):
        tb.run(_recipe(steps=4, eval_every=0, ckpt_every=2, lr=2e-2), tiny_city, tmp_path / "b", ck)
    # truncated
    state.write_bytes(data[: len(data) // 2])
    with pytest.raises(BadInput, match=str(state)):
        tb.run(rec, tiny_city, tmp_path / "c", ck)
    # garbage
    state.write_bytes(b"\x00" * 64)
    with pytest.raises(BadInput, match=str(state)):
        tb.run(rec, tiny_city, tmp_path / "d", ck)
    # missing
    state.unlink()
    with pytest.raises(BadInput, match="state.safetensors: checkpoint file missing"):
        tb.run(rec, tiny_city, tmp_path / "e", ck)


def test_submodel_artifact_and_api(tiny_city, tmp_path, one_thread):
    out = tmp_path / "m"
    tb.run(_recipe(steps=6, eval_every=0), tiny_city, out)
    meta = json.loads((out / "model.json").read_text())
    assert meta["block"] == "L0_0_0" and meta["format"] == submodel.MODEL_FORMAT
    assert len(meta["local_frame"]["center"]) == 3 and meta["local_frame"]["scale"] > 0
    assert meta["range_density"] == [-14.0, 14.0] and meta["range_features"] == [-7.0, 7.0]
    weights = _tensors(out / "model.safetensors")
    assert not any(k.startswith("optim") or k.startswith("rng") for k in weights)
    model = submodel.load_submodel(out)
    p = torch.rand(10, 3) * 4 - 2
    g = model.grid_values(p)
    pl = [model.plane_values(k, p[:, list(ax)]) for k, ax in enumerate(meta["plane_axes"])]
    assert g.shape == (10, 8) and all(x.shape == (10, 8) for x in pl)
    assert torch.allclose(model.values(p), g + sum(pl), atol=1e-5)
    o = torch.tensor([[0.0, 0.0, 3.0]]).expand(5, 3)
    d = torch.nn.functional.normalize(torch.tensor([[0.1, 0.0, -1.0]]).expand(5, 3), dim=-1)
    with torch.no_grad():
        r = model.render_rays(o, d)
    for k in ("rgb", "rgb_diffuse", "features", "opacity"):
        assert torch.isfinite(r[k]).all()
    assert model.meta["block"] == "L0_0_0"


def test_pixel_rays_are_the_cameras_rays_at_the_masked_pixels(tiny_city):
    """Rays on demand (workers.rays.PixelRays) give what Camera.rays and the photo give at the
    block's masked pixels, in 7 bytes a pixel."""
    from workers.ingest import Scene

    scene = Scene.load(tiny_city["scene"])
    _, block, _ = blockdata.find_block(tiny_city["partition"], "L0_0_0")
    bm = rays.BlockMasks(tiny_city["partition"], "L0_0_0")
    masks = {k: bm.get(k, scene.cameras[k]) for k in block.cameras}
    px = rays.PixelRays.from_masks(scene, block.cameras, masks.get, lambda k: 0.5 + k)
    assert len(px) == sum(int(m.sum()) for m in masks.values()) > 0
    per_pixel = px.pix.element_size() + px.rgb8.shape[1] * px.rgb8.element_size()
    assert per_pixel == 7 and len(px.starts) == len(px.cams) + 1
    rs = px.take(torch.arange(len(px)))
    o_ref, d_ref, c_ref, n_ref = [], [], [], []
    for k in block.cameras:
        cam, m = scene.cameras[k], masks[k]
        o, d = cam.rays()
        o_ref.append(o[m]), d_ref.append(d[m]), c_ref.append(cam.load_image()[m]), n_ref.append(np.full(m.sum(), 0.5 + k))
    assert torch.equal(rs.o, torch.from_numpy(np.concatenate(o_ref)))
    np.testing.assert_allclose(rs.d.numpy(), np.concatenate(d_ref), rtol=0, atol=1e-15)
    np.testing.assert_allclose(rs.rgb.numpy(), np.concatenate(c_ref), rtol=0, atol=1e-7)
    assert torch.equal(rs.near, torch.from_numpy(np.concatenate(n_ref)))
    # a random draw is the same rays as the whole set indexed
    idx = torch.randint(0, len(px), (100,), generator=torch.Generator().manual_seed(0))
    sub = px.take(idx)
    assert torch.equal(sub.o, rs.o[idx]) and torch.equal(sub.d, rs.d[idx]) and torch.equal(sub.rgb, rs.rgb[idx])


def test_a_pixel_cache_smaller_than_the_block_holds_a_uniform_subset(tiny_city):
    """``limit`` (a stage's pixel_cache_mb): exactly that many of the block's pixels, each camera's
    share about its share of the pixels, the same subset for the same seed."""
    from workers.ingest import Scene

    scene = Scene.load(tiny_city["scene"])
    _, info, _ = blockdata.find_block(tiny_city["partition"], "L0_0_0")  # info: the partition's block
    bm = rays.BlockMasks(tiny_city["partition"], "L0_0_0")
    masks = {k: bm.get(k, scene.cameras[k]) for k in info.cameras}
    full = rays.PixelRays.from_masks(scene, info.cameras, masks.get, lambda k: 0.0)
    n = len(full) // 3
    sub = rays.PixelRays.from_masks(scene, info.cameras, masks.get, lambda k: 0.0, limit=n, seed=1)
    again = rays.PixelRays.from_masks(scene, info.cameras, masks.get, lambda k: 0.0, limit=n, seed=1)
    other = rays.PixelRays.from_masks(scene, info.cameras, masks.get, lambda k: 0.0, limit=n, seed=2)
    assert len(sub) == n and torch.equal(sub.pix, again.pix) and not torch.equal(sub.pix, other.pix)
    for a, k in enumerate(info.cameras):
        got = sub.pix[sub.starts[a]:sub.starts[a + 1]].numpy()
        assert np.all(np.diff(got) > 0) and masks[k].reshape(-1)[got].all()  # the camera's own pixels
        share = masks[k].sum() / len(full)
        assert abs(len(got) - share * n) <= 5 * np.sqrt(share * n) + 2
        assert torch.equal(sub.rgb8[sub.starts[a]:sub.starts[a + 1]],
                           torch.from_numpy(rays.photo_u8(scene.cameras[k]).reshape(-1, 3)[got]))
    assert len(rays.PixelRays.from_masks(scene, info.cameras, masks.get, lambda k: 0.0, limit=len(full))) == len(full)
    # find: where a camera's image pixels are held (a camera whose share is empty holds none)
    flat = np.flatnonzero(masks[info.cameras[0]].reshape(-1))
    where, ok = sub.find(0, flat)
    assert torch.equal(sub.pix[torch.from_numpy(where)], torch.from_numpy(flat[ok]).int()) and 0 < ok.sum() < len(ok)
    one = rays.PixelRays.from_masks(scene, info.cameras[:2], masks.get, lambda k: 0.0, limit=1, seed=0)
    empty = next(a for a in range(2) if one.starts[a] == one.starts[a + 1])
    where, ok = one.find(empty, np.flatnonzero(masks[info.cameras[empty]].reshape(-1)))
    assert len(where) == 0 and not ok.any()


def test_train_block_within_its_pixel_cache(tiny_city):
    """A block with more pixels than its cache trains on the subset; its sparse depth targets are those
    of the held pixels, the same values as with the whole set."""
    whole = _recipe()
    all_rays = blockdata.gather(tiny_city["scene"], tiny_city["partition"], whole.block, whole, log=lambda s: None).rays
    small = _recipe(pixel_cache_mb=len(all_rays) // 2 * rays.PIXEL_BYTES / 1e6)
    rs_ = blockdata.gather(tiny_city["scene"], tiny_city["partition"], small.block, small, log=lambda s: None).rays
    assert len(rs_) == rays.cache_pixels(small.pixel_cache_mb) < len(all_rays)
    key = lambda r, i: (int(r.pixels.camera_of(torch.tensor([i]))), int(r.pixels.pix[i]))
    whole_depth = {key(all_rays, int(i)): float(v) for i, v in zip(all_rays.depth_idx, all_rays.depth_s)}
    held = {key(rs_, i) for i in range(len(rs_))}
    got = {key(rs_, int(i)): float(v) for i, v in zip(rs_.depth_idx, rs_.depth_s)}
    assert got and got == {k: v for k, v in whole_depth.items() if k in held}
    with pytest.raises(BadInput, match="pixel_cache_mb: .* fewer than one batch"):
        _recipe(pixel_cache_mb=0.001)


def test_a_batch_is_the_block_local_ray_with_its_depth_target(tiny_city):
    rec = _recipe()
    data = blockdata.gather(tiny_city["scene"], tiny_city["partition"], rec.block, rec, log=lambda s: None)
    info, rs_, evals = data.info, data.rays, data.evals
    assert len(rs_.depth_idx) > 0 and bool(torch.all(rs_.depth_idx[1:] > rs_.depth_idx[:-1]))
    idx = torch.cat([rs_.depth_idx[:5], torch.tensor([0, len(rs_) - 1])])
    b = rs_.batch(idx)
    world = rs_.pixels.take(idx)
    np.testing.assert_allclose(b.origins.numpy(), ((world.o.numpy() - info.center) * info.scale), atol=1e-6)
    np.testing.assert_allclose(b.dirs.norm(dim=-1).numpy(), 1.0, atol=1e-6)
    assert torch.equal(b.depth_s[:5], rs_.depth_s[:5])
    has = set(rs_.depth_idx.tolist())
    for j, k in enumerate(idx[5:].tolist()):
        assert (k in has) == bool(torch.isfinite(b.depth_s[5 + j]))
    o, d, t_min = evals[0].local_rays()
    assert o.shape == d.shape == (int(evals[0].mask.sum()), 3) and (t_min > 0).all()


def test_sparse_depth_targets_visibility():
    class Cam:
        width, height, fx, fy, cx, cy = 8, 8, 8.0, 8.0, 4.0, 4.0
        c2w = np.hstack([np.diag([1.0, -1.0, -1.0]), [[0.0], [0.0], [10.0]]])  # looking down -z
        center = np.array([0.0, 0.0, 10.0])

    pts = np.array([[0.0, 0.0, 5.0], [0.01, 0.01, 0.0], [3.0, 3.0, 0.0]])  # a near point hides a far one
    t, near = rays.sparse_depth_targets(pts, Cam, np.zeros(3), 1.0)
    got = sorted(np.round(t[np.isfinite(t)], 3).tolist())
    assert 5.0 in got and 10.0 not in got and near == pytest.approx(0.8 * 5.0)
    # a height field taller than the segment to a point hides it
    hf = blockdata.HeightField(np.array([[2.0, 2.0, 9.0]]), 0.0, 1.5)
    t2, _ = rays.sparse_depth_targets(pts[2:], Cam, np.zeros(3), 1.0, hf)
    assert not np.isfinite(t2).any()


def test_recipe_and_input_errors(tiny_city, tmp_path, one_thread):
    with pytest.raises(BadInput, match="stepz: unknown key"):
        parse(tb.Recipe, {"stepz": 3})
    with pytest.raises(BadInput, match="steps: expected an integer"):
        parse(tb.Recipe, {"steps": "ten"})
    with pytest.raises(BadInput, match="block"):
        tb.run(_recipe(), tiny_city, tmp_path / "x", block_id="L0_1_0")
    with pytest.raises(BadInput, match=r"partition.json: block 'nope' not found"):
        tb.run(_recipe(block="nope"), tiny_city, tmp_path / "y")
    with pytest.raises(BadInput, match="required"):
        tb.run(tb.Recipe(), tiny_city, tmp_path / "z")


def test_cli_help_and_run(tiny_city, tmp_path, one_thread, capsys):
    r = subprocess.run([sys.executable, "-m", "workers.train_block", "--help"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and "--scene" in r.stdout and "rays_per_batch" in r.stdout
    cfg = tmp_path / "train.yaml"
    cfg.write_text(json.dumps({"train": {**TINY, "steps": 2, "eval_every": 0}}))
    base = ["--scene", str(tiny_city["scene"]), "--partition", str(tiny_city["partition"]), "--block", "L0_1_0"]
    assert tb.main(base + ["--out", str(tmp_path / "o"), "--config", str(cfg), "--threads", "1"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["block"] == "L0_1_0"
    assert (tmp_path / "o" / "model.safetensors").is_file()
    bad = tmp_path / "bad.yaml"
    bad.write_text("stepz: 3\n")
    assert tb.main(base + ["--out", str(tmp_path / "o2"), "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "stepz" in err and not (tmp_path / "o2").exists()


def _peak_rss_mb(cmd: list[str]) -> float:
    """Peak RSS (MB) of one child process, from its own rusage."""
    import os

    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, ru = os.wait4(proc.pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, proc.stderr.read().decode()[-2000:]
    return ru.ru_maxrss / 1024


@pytest.mark.slow
def test_a_task_memory_does_not_grow_with_the_photos(tmp_path):
    """The same city photographed at 64x48 and at 256x192 (16x the pixels): the standalone
    train_block's peak RSS grows by the compact pixels (7 bytes each) and the photos, not by a
    float64 ray per pixel (measured: +16 MB; with float64 rays +111 MB)."""
    peaks = {}
    for w, h in ((64, 48), (256, 192)):
        root = tmp_path / f"c{w}"
        city = make_city(root, w, h)
        sets = [f"{k}={v}" for k, v in {**TINY, "steps": 4, "eval_every": 0}.items()]
        peaks[w] = _peak_rss_mb([sys.executable, "-m", "workers.train_block", "--scene", str(city["scene"]),
                                 "--partition", str(city["partition"]), "--block", "L0_0_0", "--out", str(root / "tb"),
                                 "--threads", "1", *[a for s in sets for a in ("--set", s)]])
    assert peaks[256] - peaks[64] < 40, peaks
