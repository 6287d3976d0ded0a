"""Per-image appearance (citymath.appearance): the table against its formula, the fit and the
cross-fitted score on extreme inputs, train_block and refine with appearance on (resume, the
artifacts, the shared table), and the procedural city's exposure jitter."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from citymath.appearance import AppearanceTable, apply, cross_fit, fit, merge
from citymath.metrics import psnr
from workers import refine as rf
from workers import train_block as tb
from workers.common import BadInput, FolderCheckpointer, parse


def _transform(rng: np.random.Generator, mode: str) -> torch.Tensor:
    a = np.diag(rng.uniform(0.6, 1.4, 3)) if mode == "gain" else np.eye(3) + rng.uniform(-0.2, 0.2, (3, 3))
    return torch.tensor(np.concatenate([a, rng.uniform(-0.1, 0.1, (3, 1))], axis=1), dtype=torch.float32)


# ------------------------------------------------------------------------------------ the table


@pytest.mark.parametrize("mode", ["gain", "affine"])
def test_the_table_is_its_formula_and_starts_at_identity(mode):
    names = ["a", "b", "c"]
    t = AppearanceTable(names, mode)
    rgb = torch.rand(50, 3, generator=torch.Generator().manual_seed(0))
    idx = torch.randint(0, 3, (50,), generator=torch.Generator().manual_seed(1))
    assert torch.equal(t(rgb, idx), rgb) and float(t.penalty().detach()) == 0.0
    init = {n: _transform(np.random.default_rng(i), mode).tolist() for i, n in enumerate(names)}
    t = AppearanceTable(names, mode, init)
    ref = torch.stack([apply(rgb[k], torch.tensor(init[names[int(idx[k])]])) for k in range(50)])
    assert torch.allclose(t(rgb, idx), ref, atol=1e-6)
    assert torch.allclose(t.matrices(), torch.tensor([init[n] for n in names]), atol=1e-6)


def test_gain_mode_learns_no_cross_channel_terms():
    t = AppearanceTable(["a"], "gain")
    rgb = torch.rand(64, 3, generator=torch.Generator().manual_seed(0))
    loss = ((t(rgb, torch.zeros(64, dtype=torch.long)) - rgb[:, [1, 2, 0]]) ** 2).mean()
    loss.backward()
    off = ~torch.eye(3, dtype=torch.bool)
    assert float(t.delta.grad[0][off].abs().max()) == 0.0 and float(t.delta.grad[0].diag().abs().max()) > 0


def test_merge_weights_blocks_by_their_pixels_and_skips_empty_ones():
    eye = [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]]
    two = [[2.0, 0, 0, 0.5], [0, 1.0, 0, 0], [0, 0, 1.0, 0]]
    got = merge([{"images": {"x": {"transform": eye, "pixels": 300}, "y": {"transform": two, "pixels": 0}}},
                 {"images": {"x": {"transform": two, "pixels": 100}}}])
    assert got.keys() == {"x"}
    assert np.allclose(got["x"][0], [1.25, 0, 0, 0.125])


# --------------------------------------------------------------------------------------- the fit


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), mode=st.sampled_from(["gain", "affine"]), n=st.integers(12, 4000))
def test_fit_recovers_a_transform_from_any_sample(seed, mode, n):
    rng = np.random.default_rng(seed)
    pred = torch.tensor(rng.uniform(0, 1, (n, 3)), dtype=torch.float32)
    t = _transform(rng, mode)
    got = fit(pred, apply(pred, t), mode, ridge=1e-7)
    assert torch.allclose(got, t, atol=2e-3), (got, t)


@pytest.mark.parametrize("mode", ["gain", "affine"])
def test_fit_of_a_flat_or_empty_region_stays_finite_near_identity(mode):
    flat = torch.full((500, 3), 0.5)
    for pred, gt in ((flat, flat * 0.9), (torch.zeros(0, 3), torch.zeros(0, 3)),
                     (torch.zeros(10, 3), torch.ones(10, 3)), (torch.ones(10, 3), torch.ones(10, 3))):
        t = fit(pred, gt, mode)
        assert torch.isfinite(t).all()
        if len(pred):
            assert torch.allclose(apply(pred, t), gt.clamp(0, 1), atol=0.02)  # it explains the region
    assert torch.equal(fit(torch.zeros(0, 3), torch.zeros(0, 3), mode)[:, :3], torch.eye(3))


def test_cross_fit_scores_each_half_with_the_other_halfs_transform():
    g = torch.Generator().manual_seed(3)
    render = 0.2 + 0.6 * torch.rand(20, 30, 3, generator=g)  # the photo unclipped: exactly affine
    t = _transform(np.random.default_rng(0), "affine")
    photo = apply(render, t).clamp(0, 1)
    assert psnr(cross_fit(render, photo), photo) > 50 > psnr(render, photo)
    # a pixel's own photo value never enters its transform: change the left half, the left stays
    other = photo.clone()
    other[:, :15] = torch.rand(20, 15, 3, generator=g)
    assert torch.equal(cross_fit(render, other)[:, :15], cross_fit(render, photo)[:, :15])
    # a half with too few masked pixels to fit from leaves the other half as rendered
    mask = torch.zeros(20, 30, dtype=torch.bool)
    mask[:, :15] = True
    out = cross_fit(render, photo, mask)
    assert torch.equal(out[:, :15], render[:, :15]) and not torch.equal(out[:, 15:], render[:, 15:])


# ------------------------------------------------------------------------ the procedural city


def _linear(path) -> np.ndarray:
    import OpenImageIO as oiio

    c = oiio.ImageInput.open(str(path)).read_image("uint8").astype(np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def test_synth_exposure_jitter_is_each_photos_gain_recorded_and_off_by_default(jittered_city, tmp_path):
    from test_train_block import make_city

    from workers import synth

    make_city(tmp_path / "plain")
    plain = json.loads((tmp_path / "plain" / "synth" / "synth.json").read_text())
    assert "appearance" not in plain["recipe"] and all("exposure_stops" not in im for im in plain["images"])
    root = jittered_city["scene"].parent / "synth"
    meta = json.loads((root / "synth.json").read_text())
    assert meta["recipe"]["appearance"]["exposure_stops"] == 0.5
    for im in meta["images"][:4]:  # the photo is the plain one times its gain in linear radiance
        a, b = _linear(root / "images" / im["name"]), _linear(tmp_path / "plain" / "synth" / "images" / im["name"])
        ok = (b > 0.05) & (a < 0.95) & (b < 0.95)
        gain = 2.0 ** im["exposure_stops"] * np.array(im["white_balance"])
        for c in range(3):
            assert np.median(a[..., c][ok[..., c]] / b[..., c][ok[..., c]]) == pytest.approx(gain[c], rel=0.02)
    draws = [synth.photo_appearance(synth.Appearance(0.5, 0.1, 2), i) for i in range(200)]
    e, wb = np.array([d[0] for d in draws]), np.array([d[1] for d in draws])
    assert np.abs(e).max() <= 0.5 and e.std() > 0.2 and np.abs(wb - 1).max() <= 0.1 and wb.std() > 0.04
    with pytest.raises(BadInput, match="appearance.exposure_stops"):
        synth.Recipe(appearance=synth.Appearance(exposure_stops=-1)).validate()


# ----------------------------------------------------------------------- train_block and refine


@pytest.fixture(scope="module")
def jittered_city(tmp_path_factory):
    """The 16-view 48 x 36 city of test_train_block, every photo with its own exposure."""
    from test_train_block import make_city

    return make_city(tmp_path_factory.mktemp("jitter"), appearance={"exposure_stops": 0.5, "white_balance": 0.1})


def _recipe(**kw) -> tb.Recipe:
    from test_train_block import TINY

    return parse(tb.Recipe, {**TINY, "block": "L0_0_0", "appearance": "gain", **kw})


def test_train_block_learns_the_photos_exposure_and_resumes_exactly(jittered_city, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rec = _recipe(steps=18, eval_every=6, ckpt_every=6)
        m = tb.run(rec, jittered_city, tmp_path / "a", FolderCheckpointer(tmp_path / "ck_a"))
        ck = FolderCheckpointer(tmp_path / "ck_b")

        class Died(Exception):
            pass

        class StopAt12:
            def latest(self):
                return ck.latest()

            def save(self, step, folder):
                ck.save(step, folder)
                if step == 12:
                    raise Died

        with pytest.raises(Died):
            tb.run(rec, jittered_city, tmp_path / "b1", StopAt12())
        tb.run(rec, jittered_city, tmp_path / "b2", ck)
    finally:
        torch.set_num_threads(n)
    a = json.loads((tmp_path / "a" / "appearance.json").read_text())
    b = json.loads((tmp_path / "b2" / "appearance.json").read_text())
    assert a == b and a["mode"] == "gain"
    assert m["psnr_fit"] is not None and m["psnr_fit"] >= m["psnr"] - 0.5
    scene = json.loads((jittered_city["scene"] / "scene.json").read_text())
    trained = {c["name"] for c in scene["cameras"] if c["split"] == "train"}
    assert set(a["images"]) <= trained and all(e["pixels"] > 0 for e in a["images"].values())
    assert any(abs(e["transform"][0][0] - 1) > 1e-4 for e in a["images"].values())
    assert all(e["transform"][0][1] == 0 for e in a["images"].values())  # gain: no cross terms


def test_refine_shares_one_table_started_from_the_blocks(tmp_path):
    from test_lod_distill import build_chain
    from test_refine import FAST

    torch.set_num_threads(1)
    chain = build_chain(tmp_path / "chain", (2, 1))
    inputs = {"scene": chain["scene"], "partition": chain["partition"]}
    scene = json.loads((chain["scene"] / "scene.json").read_text())
    names = [c["name"] for c in scene["cameras"] if c["split"] == "train"]
    eye = np.eye(3, 4)
    for i, (bid, folder) in enumerate(sorted(chain["models"].items())):
        copy = tmp_path / "models" / bid
        shutil.copytree(folder, copy)
        inputs[f"model:{bid}"] = copy
        if bid.startswith("L0_"):
            t = eye.copy()
            t[0, 0] = 1.0 + 0.2 * (i + 1)
            (copy / "appearance.json").write_text(json.dumps(
                {"mode": "affine", "images": {n: {"transform": t.tolist(), "pixels": 100 * (i + 1)} for n in names}}))
    r = parse(rf.Recipe, {**FAST, "steps": 0}, "refine")
    m = rf.run(r, inputs, tmp_path / "set", log=lambda s: None)
    out = json.loads((tmp_path / "set" / "appearance.json").read_text())
    assert m["appearance"] and out["mode"] == "affine"
    gains = {round(e["transform"][0][0], 4) for e in out["images"].values()}
    assert gains == {round((1.2 * 100 + 1.4 * 200) / 300, 4)}  # the pixel-weighted mean, no step taken
    # trained jointly: the one table moves, fields and MLP with it, and resumes from a checkpoint
    r2 = parse(rf.Recipe, {**FAST, "steps": 3, "ckpt_every": 2, "eval_lod": False}, "refine")
    ck = FolderCheckpointer(tmp_path / "ck")
    rf.run(r2, inputs, tmp_path / "s2", ck, log=lambda s: None)
    again = rf.run(r2, inputs, tmp_path / "s3", ck, log=lambda s: None)
    assert again["steps"] == 3
    assert json.loads((tmp_path / "s2" / "appearance.json").read_text()) == \
        json.loads((tmp_path / "s3" / "appearance.json").read_text())
    # blocks that disagree on the mode are one line
    (inputs["model:L0_0_0"] / "appearance.json").write_text(json.dumps({"mode": "gain", "images": {}}))
    with pytest.raises(BadInput, match="different appearance modes"):
        rf.Refiner(r, inputs, torch.device("cpu"), lambda s: None)
