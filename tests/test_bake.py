"""Bake stage: byte layout of the MERF asset set, round trip through the files, empty space, the
owned-cell clipping, GR's atlas layout, PNG bytes through OpenImageIO, recipe errors."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch

from citymath import baked_render as br
from workers import bake
from workers.common import BadInput, parse


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def look_at(eye, target=(0.0, 0.0, -0.15)):
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    return np.column_stack([r, np.cross(f, r), f, eye])


K = np.array([[24.0, 0, 12], [0, 24.0, 9], [0, 0, 1]])


def ring_rays(n=6, rad=2.4, z=1.2, w=24, h=18):
    o, d = zip(*[br.camera_rays(K, look_at((rad * math.cos(a), rad * math.sin(a), z)), w, h, 0.0)[:2]
                 for a in np.linspace(0, 2 * math.pi, n, endpoint=False)])
    return np.concatenate(o), np.concatenate(d)


@pytest.fixture(scope="module")
def baked(tmp_path_factory):
    torch.set_num_threads(1)
    src = bake.AnalyticSource(S=32, T=64)
    out = tmp_path_factory.mktemp("baked") / "blk"
    o, d = ring_rays()
    m = bake.bake_block(src, out, bake.Recipe(eval_max_views=0), o_world=o, d_world=d, block_id="B0")
    return src, out, m


def test_round_trip_values_at_voxel_and_texel_centres(baked):
    src, out, m = baked
    blk = bake.load_baked_block(out)
    lo, hi = br.value_ranges(blk.range_density, blk.range_features)
    S, T, B = 32, 64, 8
    # every voxel (incl. the apron) of every stored macroblock: value = the quantized source value
    stored = np.argwhere(blk.block_indices[..., 0] >= 0)
    assert len(stored) == m["n_macroblocks"] > 0
    vox = (stored[:, None, :] * B + np.array(list(itertools.product(range(B), repeat=3)))[None]).reshape(-1, 3)
    zv = -2.0 + (vox + 0.5) * (4.0 / S)
    got, ok = br.grid_lookup(blk, torch.tensor(zv))
    assert bool(ok.all())
    want = bake.quantize(src.grid_values(torch.tensor(zv @ br.VIEWER_FROM_TRAINING.T, dtype=torch.float32)).double().numpy(),
                         lo, hi)
    np.testing.assert_allclose(got.numpy(), lo + want / 255.0 * (hi - lo), atol=1e-9)
    # texel centres of each plane: alive texels hold the quantized plane value, dead ones byte 0
    for k, (a, b) in enumerate(br.PLANE_AXES):
        ia, ib = np.meshgrid(np.arange(T), np.arange(T), indexing="ij")
        uv_v = np.stack([-2.0 + (ia.ravel() + 0.5) * 4.0 / T, -2.0 + (ib.ravel() + 0.5) * 4.0 / T], -1)
        pv = np.zeros((T * T, 3))
        pv[:, a], pv[:, b] = uv_v[:, 0], uv_v[:, 1]
        pt = pv @ br.VIEWER_FROM_TRAINING.T
        j = bake.TRAIN_PLANE_OF_VIEWER_PLANE[k]
        uv_t = pt[:, [x for x in range(3) if x != j]]
        want = bake.quantize(src.plane_values(j, torch.tensor(uv_t, dtype=torch.float32)).double().numpy(), lo, hi)
        have = blk.planes[k].reshape(T * T, 8)
        alive = (have != 0).any(-1)
        assert 0 < alive.sum() < T * T
        np.testing.assert_array_equal(have[alive], want[alive])
        # the bilinear lookup at a texel centre returns exactly that texel
        one = br.BakedBlock(0, T, B, blk.range_density, blk.range_features, None, None,
                            np.where(np.arange(3)[:, None, None, None] == k, blk.planes, 0).astype(np.uint8),
                            blk.occupancy, blk.mlp)
        got = br.plane_lookup(one, torch.tensor(pv)).numpy()
        others = 2 * lo  # the two zero planes contribute vmin each
        np.testing.assert_allclose(got[alive], lo + have[alive] / 255.0 * (hi - lo) + others, atol=1e-9)


def test_scene_params_carries_every_key_merf_reads(baked):
    _, out, m = baked
    p = json.loads((out / "scene_params.json").read_text())
    for k in bake.SCENE_PARAMS_KEYS:
        assert k in p, k
    assert p["triplane_resolution"] == 64 and p["sparse_grid_resolution"] == 32
    assert p["triplane_voxel_size"] == 4 / 64 and p["sparse_grid_voxel_size"] == 4 / 32
    assert p["range_density"] == [-14.0, 14.0] and p["range_features"] == [-7.0, 7.0]
    assert p["data_block_size"] == 8 and p["slice_depth"] == 1 and p["num_slices"] == p["atlas_depth"]
    assert all(v % 9 == 0 for v in (p["atlas_width"], p["atlas_height"], p["atlas_depth"]))
    assert p["atlas_width"] >= p["atlas_height"] >= p["atlas_depth"]
    shapes = [(34, 16), (16, 16), (16, 3)]
    for i, (a, b) in enumerate(shapes):  # [in][out]
        assert len(p[f"{i}_weights"]) == a and all(len(r) == b for r in p[f"{i}_weights"])
        assert len(p[f"{i}_bias"]) == b
    # the files the viewer fetches exist, with the channel counts it assumes
    names = sorted(f.name for f in out.iterdir())
    assert len([n for n in names if n.startswith("sparse_grid_rgb_and_density_")]) == p["num_slices"]
    assert len([n for n in names if n.startswith("sparse_grid_features_")]) == p["num_slices"]
    idx = bake.read_png(out / "sparse_grid_block_indices.png", 3)
    assert idx.shape == (16, 4, 3)
    for f in br.OCCUPANCY_FACTORS:
        v = math.ceil(64 / f)
        g = bake.read_png(out / f"occupancy_grid_{f}.png", 4)
        assert g.shape == (v * v, v, 4) and set(np.unique(g)) <= {0, 1}
        assert (g == g[..., :1]).all()
    for k in range(3):
        assert bake.read_png(out / f"plane_rgb_and_density_{k}.png", 4).shape == (64, 64, 4)
        assert bake.read_png(out / f"plane_features_{k}.png", 4).shape == (64, 64, 4)
    with pytest.raises(BadInput):  # a 3-channel file is not read as 4
        bake.read_png(out / "sparse_grid_block_indices.png", 4)
    # metrics: bytes on disk and the VRAM the viewer allocates
    assert m["bytes"] == sum(f.stat().st_size for f in out.iterdir() if f.name in json.loads((out / "block.json").read_text())["files"])
    W, H, D = p["atlas_width"], p["atlas_height"], p["atlas_depth"]
    occ = sum(math.ceil(64 / f) ** 3 for f in br.OCCUPANCY_FACTORS)
    mlp = 4 * (36 * 16 + 16 * 16 + 16 * 4)
    assert m["vram_bytes"] == W * H * D * 8 + 4 ** 3 * 3 + 3 * 64 * 64 * 8 + occ + mlp


def test_occupancy_grids_are_maxpools_of_each_other(baked):
    _, out, _ = baked
    blk = bake.load_baked_block(out)
    g8 = blk.occupancy[8]
    assert g8.any() and not g8.all()
    for f in (16, 32, 64, 128):
        v = blk.occupancy[f].shape[0]
        r = f // 8
        pad = np.zeros((v * r,) * 3, dtype=bool)
        pad[:g8.shape[0], :g8.shape[1], :g8.shape[2]] = g8
        pooled = pad.reshape(v, r, v, r, v, r).any(axis=(1, 3, 5))
        np.testing.assert_array_equal(blk.occupancy[f], pooled)
    # every stored macroblock holds an occupied cell and vice versa (T/S = 2, B = 8: a macroblock
    # is 2x2x2 cells of the factor-8 grid)
    macro = blk.block_indices[..., 0] >= 0
    np.testing.assert_array_equal(macro, g8.reshape(4, 2, 4, 2, 4, 2).any(axis=(1, 3, 5)))


def test_empty_region_bakes_no_macroblock(tmp_path):
    o, d = ring_rays()
    # an interior block (its cell [-1, 1]^2, so the opaque "sky" at infinity, where the density floor
    # exp(-15) meets infinite distances, is not its own) with one sphere in the (+x, +y) quadrant:
    # no macroblock elsewhere
    cell = (-1.0, 1.0, -1.0, 1.0)
    src = bake.AnalyticSource(spheres=[((0.5, 0.5, 0.0), 0.3, (1.0, 0.0, 0.0))])
    m = bake.bake_block(src, tmp_path / "one", bake.Recipe(eval_max_views=0), o_world=o, d_world=d, owned=cell)
    blk = bake.load_baked_block(tmp_path / "one")
    stored = np.argwhere(blk.block_indices[..., 0] >= 0)
    assert 0 < len(stored) == m["n_macroblocks"]
    lo = -2.0 + stored * 1.0  # macroblock boxes in viewer coordinates (B / S * 4 = 1)
    train_lo = np.stack([-(lo[:, 0] + 1.0), lo[:, 2], lo[:, 1]], -1)  # training-frame box minima
    assert (train_lo[:, 0] + 1.0 >= 0.5 - 0.3 - 0.25).all() and (train_lo[:, 1] + 1.0 >= 0.5 - 0.3 - 0.25).all()
    # nothing at all: no macroblock, all indices empty, every occupancy cell 0, one padding block
    src0 = bake.AnalyticSource(spheres=[])
    m0 = bake.bake_block(src0, tmp_path / "none", bake.Recipe(eval_max_views=0), o_world=o, d_world=d, owned=cell)
    assert m0["n_macroblocks"] == 0 and m0["alive_voxels"] == 0
    b0 = bake.load_baked_block(tmp_path / "none")
    assert (b0.block_indices == -1).all() and not any(g.any() for g in b0.occupancy.values())
    assert b0.atlas.shape[:3] == (9, 9, 9) and (b0.planes == 0).all()
    b0.owned = cell
    img = br.render_camera([b0], K, look_at((2.4, 0.0, 1.2)), 24, 18, None, br.RenderSettings(near=0.0))
    assert (img["alpha"] == 0).all() and np.allclose(img["rgb"], 1.0)


def test_interior_block_bakes_only_its_cell(tmp_path):
    o, d = ring_rays()
    src = bake.AnalyticSource(spheres=[((0.0, 0.0, 0.0), 0.5, (1.0, 0.0, 0.0)), ((1.6, 0.0, 0.0), 0.5, (0.0, 1.0, 0.0))],
                              center=(10.0, 20.0, 0.0), scale=0.5)
    # world owned box of the local core cell [-1, 1]^2: the sphere at local x = 1.6 is outside it
    owned = (8.0, 12.0, 18.0, 22.0)
    o_w, d_w = o / 0.5 + src.center, d
    m = bake.bake_block(src, tmp_path / "in", bake.Recipe(eval_max_views=0), o_world=o_w, d_world=d_w, owned=owned)
    assert m["alive_voxels"] > 0
    blk = bake.load_baked_block(tmp_path / "in")
    cells = np.argwhere(blk.occupancy[8])
    zv = -2.0 + (cells + 0.5) * (4.0 / 64 * 8)
    x_t = -zv[:, 0]  # training x of the cell centres
    assert (np.abs(x_t) <= 1.0 + 0.25).all() and (np.abs(zv[:, 2]) <= 1.0 + 0.25).all()
    meta = json.loads((tmp_path / "in" / "block.json").read_text())
    assert meta["far_field"] is False and meta["owned"] == list(owned)
    # the same block as an outer block unbounded towards +x keeps the outside sphere (far field)
    m2 = bake.bake_block(src, tmp_path / "out", bake.Recipe(eval_max_views=0), o_world=o_w, d_world=d_w,
                         owned=(8.0, None, 18.0, 22.0))
    assert m2["alive_voxels"] > m["alive_voxels"]
    assert json.loads((tmp_path / "out" / "block.json").read_text())["far_field"] is True


def gr_atlas_layout(n, A=9):
    """GR baking.py's loop, verbatim in behaviour (for the comparison)."""
    best, ax, ay = math.inf, None, None
    for a, b in itertools.product(range(1, 255), range(1, 255)):
        az = int(math.ceil(n / (a * b)))
        padded = a * b * az
        if padded < best and az < 255 and a * A <= 2048 and b * A <= 2048 and az * A <= 2048:
            ax, ay, best = a, b, padded
    az = int(math.ceil(n / (ax * ay)))
    return tuple(sorted((ax, ay, az), reverse=True))


@pytest.mark.parametrize("n", [1, 2, 7, 100, 227, 4096, 30000])
def test_atlas_layout_matches_merf(n):
    assert bake.atlas_layout(n, 9) == gr_atlas_layout(n)


def test_png_bytes_survive_oiio(tmp_path):
    rng = np.random.default_rng(0)
    px = rng.integers(0, 256, (5, 7, 4), dtype=np.uint8)
    px[0, 0] = [200, 100, 50, 0]  # colour under zero alpha: OIIO would premultiply it away
    bake.write_png(tmp_path / "a.png", px)
    np.testing.assert_array_equal(bake.read_png(tmp_path / "a.png", 4), px)
    data = (tmp_path / "a.png").read_bytes()
    assert b"gAMA" not in data and b"sRGB" not in data and b"iCCP" not in data


def test_recipe_is_typed_and_documented():
    r = parse(bake.Recipe, {"sparse_grid_resolution": 64, "triplane_resolution": 256}, "bake")
    assert r.sparse_grid_resolution == 64 and r.weight_threshold == 0.005 and r.alpha_threshold == 0.01
    with pytest.raises(BadInput, match="bake.data_blok_size: unknown key"):
        parse(bake.Recipe, {"data_blok_size": 8}, "bake")
    with pytest.raises(BadInput, match="plane_dilation"):
        parse(bake.Recipe, {"plane_dilation": 24}, "bake")
    with pytest.raises(BadInput, match="not a multiple"):
        bake.bake_block(bake.AnalyticSource(S=30, T=60), "/nonexistent/x", bake.Recipe(), o_world=np.zeros((0, 3)),
                        d_world=np.zeros((0, 3)))


def test_submodel_adapter_matches_bake_source_protocol():
    from citymath.field import FieldConfig, SubModel

    cfg = FieldConfig(grid_resolution=16, triplane_resolution=32, grid_levels=2, plane_levels=2,
                      grid_log2_hashmap_size=8, plane_log2_hashmap_size=8)
    model = SubModel(cfg, occupancy_resolution=8, meta={"block": "L0_0_0", "center": [1.0, 2.0, 3.0], "scale": 0.25})
    src = bake.SubModelSource(model)
    assert isinstance(src, bake.BakeSource)
    assert (src.sparse_grid_resolution, src.triplane_resolution, src.scale) == (16, 32, 0.25)
    np.testing.assert_array_equal(src.center, [1.0, 2.0, 3.0])
    w = src.mlp_weights()
    assert np.asarray(w["0_weights"]).shape == (34, 16) and np.asarray(w["2_weights"]).shape == (16, 3)
    p = torch.rand(10, 3) * 4 - 2
    v = src.grid_values(p)
    assert v.shape == (10, 8) and bool((v[:, 0].abs() <= 14).all())


def test_bake_is_deterministic(baked, tmp_path):
    src, out, _ = baked
    o, d = ring_rays()
    bake.bake_block(src, tmp_path / "again", bake.Recipe(eval_max_views=0), o_world=o, d_world=d, block_id="B0")
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(p.name for p in (tmp_path / "again").iterdir())
    for n in names:
        assert (out / n).read_bytes() == (tmp_path / "again" / n).read_bytes(), n


def test_occupancy_renders_start_at_the_block_interval():
    """The model renders each occupancy ray from its entry into the owned prism (transmittance 1
    there, as in the composite), and rays that miss the prism are not rendered at all."""
    calls = []

    class Recorder:
        def render_samples(self, o, d, t_min=None):
            calls.append((np.array(o), np.array(d), np.array(t_min)))
            c = torch.tensor([[0.5, 0.0, 0.0]], dtype=torch.float64).repeat(len(o), 1)
            one = torch.ones(len(o), dtype=torch.float64)
            yield c, 0.5 * one, 50.0 * one, c, torch.as_tensor(d, dtype=torch.float64)

    o_w = np.array([[-5.0, 0.5, 0.5], [-5.0, 9.0, 0.5], [1.0, 0.5, 0.5]])
    d_w = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    owned = (0.0, 2.0, 0.0, 2.0)  # x in [0, 2], y in [0, 2]; local = world (centre 0, scale 1)
    o_l, d_l, t0, t1 = br.block_interval(o_w, d_w, np.zeros(3), np.zeros(3), 1.0, owned)
    alive, info = bake.occupancy_samples(Recorder(), o_l, d_l, t0, t1, 4.0 / 64, bake.Recipe(), br.RenderSettings(),
                                         64)
    (o, d, t_min), = calls
    np.testing.assert_allclose(o, o_w[[0, 2]])          # the ray at y = 9 misses the prism
    np.testing.assert_allclose(t_min, [5.0, 0.0])        # from the prism's face; from the camera inside it
    assert info["n_alive_samples"] == 2 and info["n_rays"] == 3
    # the alive sample at training (0.5, 0, 0) is viewer (-0.5, 0, 0), grid coordinate (23.5, 31.5, 31.5)
    # at R = 64: the 8 voxels around it
    np.testing.assert_array_equal(alive, list(itertools.product((23, 24), (31, 32), (31, 32))))


def test_voxel_set_is_the_unique_rows_of_all_its_chunks():
    """Gathered chunk by chunk as bits, the alive voxels are exactly, and in the same order as,
    ``np.unique`` of every chunk at once (so the bake's assets do not change)."""
    rng = np.random.default_rng(0)
    chunks = [rng.integers(0, 512, size=(int(rng.integers(0, 3000)), 3)) for _ in range(40)]
    chunks += [np.zeros((0, 3), dtype=np.int64), np.full((5, 3), 511)]
    def keys(ijk, R):
        return (ijk[:, 0].astype(np.int64) * R + ijk[:, 1]) * R + ijk[:, 2]

    vs = bake.VoxelSet(512)
    for c in chunks:
        vs.add_keys(keys(c, 512))
    np.testing.assert_array_equal(vs.ijk(), np.unique(np.concatenate(chunks), axis=0))
    big = bake.VoxelSet(2048)  # campus's triplane resolution: keys past 2^32
    big.add_keys(keys(np.array([[2047, 2047, 2047], [2047, 0, 5], [2047, 2047, 2047]]), 2048))
    np.testing.assert_array_equal(big.ijk(), [[2047, 0, 5], [2047, 2047, 2047]])


# ------------------------------------------------------------------ fidelity: rays, empty space, guard

class _Cam:
    def __init__(self, w, h, x):
        self.width, self.height, self.x = w, h, x

    def rays(self):
        o = np.zeros((self.height, self.width, 3))
        o[..., 0] = self.x
        d = np.zeros_like(o)
        d[..., 2] = -1.0
        d[..., 1] = np.arange(self.width * self.height).reshape(self.height, self.width)
        return o, d


def test_occupancy_rays_are_every_pixel_of_the_training_views_evenly_strided():
    from types import SimpleNamespace

    scene = SimpleNamespace(cameras=[_Cam(4, 3, 0.0), _Cam(5, 2, 1.0), _Cam(2, 2, 2.0)])
    block = SimpleNamespace(cameras=[0, 2])  # camera 1 does not see the block
    o, d = bake._training_rays(scene, block, max_rays=1000)
    assert len(o) == 12 + 4 and set(o[:, 0]) == {0.0, 2.0}  # every pixel, not a mask's
    o, d = bake._training_rays(scene, block, max_rays=5)
    assert len(o) == 4  # stride ceil(16 / 5) = 4, its phase carried across the views
    assert o[:, 0].tolist() == [0.0, 0.0, 0.0, 2.0] and d[:, 1].tolist() == [0.0, 4.0, 8.0, 0.0]


class _HalfOccupied(bake.AnalyticSource):
    """The analytic spheres, with a model occupancy that is on only where x < 0 (training frame)."""

    def occupied(self, p):
        return p[:, 0] < 0.0


def test_the_finest_occupancy_grid_is_what_the_model_itself_occupies(tmp_path):
    """Cells of the finest grid stay only where the model's own occupancy is on (the trained
    renderer skips the rest); coarser grids are its max-pools. A source without an occupancy grid
    keeps every alive cell."""
    o, d = ring_rays()
    grids = {}
    for cls in (bake.AnalyticSource, _HalfOccupied):
        out = tmp_path / cls.__name__
        bake.bake_block(cls(S=32, T=64), out, bake.Recipe(eval_max_views=0), o_world=o, d_world=d,
                        block_id="B0")
        grids[cls] = bake.load_baked_block(out)
    full, half = grids[bake.AnalyticSource].occupancy, grids[_HalfOccupied].occupancy
    v = full[4].shape[0]
    x_train = -(-2.0 + (np.arange(v) + 0.5) * 4.0 / v)  # viewer axis 0 is -x
    assert full[4][x_train > 0].any() and not half[4][x_train > 0].any()
    np.testing.assert_array_equal(half[4][x_train < 0], full[4][x_train < 0])
    for f in (8, 16, 32, 64, 128):
        r, g = f // 4, half[f].shape[0]
        pad = np.zeros((g * r,) * 3, dtype=bool)
        pad[:v, :v, :v] = half[4]
        np.testing.assert_array_equal(half[f], pad.reshape(g, r, g, r, g, r).any(axis=(1, 3, 5)))
    macro_half = grids[_HalfOccupied].block_indices[..., 0] >= 0
    assert macro_half.any() and not (macro_half & ~(grids[bake.AnalyticSource].block_indices[..., 0] >= 0)).any()


def test_a_bake_below_min_psnr_fails_naming_the_block():
    from workers.common import QualityError

    m = {"block": "L0_1_1", "psnr_baked_vs_trained": 11.5, "eval_views": 4, "alive_voxels": 10,
         "n_macroblocks": 2}
    with pytest.raises(QualityError, match=r"L0_1_1: baked-vs-trained PSNR 11.50 dB < bake.min_psnr 25 dB"):
        bake.check_fidelity(m, 25.0)
    bake.check_fidelity(m, 0.0)  # 0: never
    bake.check_fidelity({**m, "psnr_baked_vs_trained": 28.0}, 25.0)
    bake.check_fidelity({**m, "psnr_baked_vs_trained": None}, 25.0)  # no eval views: nothing to judge


def test_fill_by_weight_keeps_weighted_texels_and_fills_the_rest():
    v = np.zeros((2, 2, 1))
    v[0, 0] = 0.7
    w = np.array([[1.0, 0.0], [0.0, 0.0]])
    assert np.allclose(bake.fill_by_weight(v, w, np.array([0.1])), 0.7)  # the docstring's example
    rng = np.random.default_rng(0)
    v = rng.random((13, 7, 3))
    assert np.allclose(bake.fill_by_weight(v, np.ones((13, 7)), np.zeros(3)), v)
    assert np.allclose(bake.fill_by_weight(v, np.zeros((13, 7)), np.array([0.2, 0.3, 0.4])), [0.2, 0.3, 0.4])
    half = rng.random((13, 7)) > 0.5
    out = bake.fill_by_weight(np.full((13, 7, 1), 0.6), half.astype(float), np.zeros(1))
    assert np.allclose(out, 0.6)  # a constant field stays constant where it is open


def test_the_floor_is_baked_from_what_lies_above_it_and_round_trips(tmp_path):
    o, d = ring_rays()
    cell = (-1.0, 1.0, -1.0, 1.0)
    # a red disc lying on the ground over the (+x, +y) quadrant and nothing else
    src = bake.AnalyticSource(spheres=[((0.5, 0.5, 0.0), 0.3, (6.0, -6.0, -6.0))])
    recipe = bake.Recipe(eval_max_views=0, floor_resolution=32)
    m = bake.bake_block(src, tmp_path / "f", recipe, o_world=o, d_world=d, owned=cell, floor_at=(cell, 0.0))
    meta = json.loads((tmp_path / "f" / "block.json").read_text())
    assert {"floor_rgb.png", "floor_features.png"} <= set(meta["files"])
    voxel = 4.0 / 64  # T = 64, scale 1
    assert meta["floor"] == {"z": pytest.approx(-4 * voxel), "rect": [-1.0, 1.0, -1.0, 1.0], "width": 32, "height": 32}
    assert 0.8 < m["floor_open_fraction"] < 1.0 and m["bytes_by_kind"]["floor"] > 0
    blk = bake.load_baked_block(tmp_path / "f")
    t = blk.floor.texels
    assert t.shape == (32, 32, 7) and blk.floor.z == pytest.approx(-0.25)
    assert t[24, 24, 0] > 200 and t[24, 24, 1] < 40  # row = y, column = x: the disc is red from above
    assert (t[..., 0] > 150).all()  # the open rest is filled from it, not left white
    # an outer block's floor reaches floor_margin voxels past its cell where the owned box is open
    m2 = bake.bake_block(src, tmp_path / "g", recipe, o_world=o, d_world=d, owned=(None, 1.0, -1.0, 1.0),
                         floor_at=(cell, 0.0))
    f2 = json.loads((tmp_path / "g" / "block.json").read_text())["floor"]
    assert f2["rect"] == [pytest.approx(-1.0 - 32 * voxel), 1.0, -1.0, 1.0]
    assert (f2["width"], f2["height"]) == (32, 16) and m2["floor_texels"] == 32 * 16  # 32 along the longer side
    # a floor described but not there, or not of its size: one-line errors
    (tmp_path / "f" / "floor_features.png").unlink()
    with pytest.raises(BadInput, match=r"floor_features.png: cannot read PNG"):
        bake.load_baked_block(tmp_path / "f")
    with pytest.raises(BadInput, match=r"floor textures are not 32x31"):
        bake.load_floor(tmp_path / "g", {**f2, "height": 31})
    with pytest.raises(BadInput, match=r"floor's description has no 'rect'"):
        bake.load_floor(tmp_path / "g", {"z": 0.0, "width": 32, "height": 16})
    # without the recipe's floor, none
    bake.bake_block(src, tmp_path / "h", bake.Recipe(eval_max_views=0, floor=False), o_world=o, d_world=d,
                    owned=cell, floor_at=(cell, 0.0))
    assert bake.load_baked_block(tmp_path / "h").floor is None
