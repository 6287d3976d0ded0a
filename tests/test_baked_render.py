"""The reference renderer (citymath.baked_render): its march against dense quadrature, the contracted
polyline across the contraction's jumps, block blending order, the deferred MLP, the LOD cut, and a
baked analytic scene against direct rendering of the analytic field."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from citymath import baked_render as br
from citymath.contraction import contract
from citymath.deferred_mlp import DeferredMLP
from workers import bake


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # the 2 shared cores: OpenMP spinning costs more than it gains here
    yield
    torch.set_num_threads(n)


def blobs(c: torch.Tensor):
    """A smooth test field in training contracted coordinates (no far-field density)."""
    x = c.double()
    dens = torch.full((x.shape[0],), -40.0, dtype=torch.float64)
    for ctr, r in (((0.2, 0.1, 0.0), 0.35), ((-0.5, -0.3, 0.2), 0.25)):
        q2 = ((x - torch.tensor(ctr, dtype=torch.float64)) ** 2).sum(-1) / r ** 2
        dens = torch.logaddexp(dens, 4.0 - 3.0 * q2)
    v = torch.zeros(x.shape[0], 8, dtype=torch.float64)
    v[:, 0] = dens
    v[:, 1:4] = torch.stack([2 * x[:, 0], -x[:, 1], x[:, 2] + 0.5], -1)
    v[:, 4:8] = x[:, :1]
    return v, torch.ones(x.shape[0], dtype=torch.bool)


def dense_render(o, d, t0, t1, n=40000):
    """Reference quadrature: midpoint rule on a fine uniform world grid in [t0, t1]."""
    out = []
    for oi, di, a, b in zip(o, d, t0, t1):
        ts = a + (np.arange(n) + 0.5) * (b - a) / n
        dt = (b - a) / n
        x = torch.tensor(oi[None] + ts[:, None] * di[None])
        v, _ = blobs(contract(x))
        sig = torch.exp(v[:, 0].clamp(-14, 14) - 1).numpy()
        tau = sig * dt
        T = np.exp(-(np.cumsum(tau) - tau))
        w = T * -np.expm1(-tau)
        rgb = (w[:, None] * (1 / (1 + np.exp(-v[:, 1:4].numpy())))).sum(0)
        out.append(np.concatenate([rgb, [w.sum()]]))
    return np.array(out)


def test_march_matches_dense_quadrature():
    rng = np.random.default_rng(0)
    o = np.array([[2.5, 0.3, 0.4], [-0.1, 2.2, -0.3], [0.0, 0.0, 0.0], [1.5, 1.5, 1.5], [3.0, -2.0, 0.1]])
    target = rng.normal(0, 0.1, (5, 3))
    d = target - o
    d[2] = [1.0, 0.2, -0.1]  # starts inside a blob
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t0, t1 = np.zeros(5), np.full(5, 6.0)
    settings = br.RenderSettings(alpha_skip=0.0, vis_stop=0.0)
    out = br.march(o, d, t0, t1, 4.0 / 2048, blobs, settings)
    ref = dense_render(o, d, t0, t1)
    np.testing.assert_allclose(out["rgb"], ref[:, :3], atol=3e-3)
    np.testing.assert_allclose(out["alpha"], ref[:, 3], atol=3e-3)
    assert out["alpha"][4] < 1e-6 or ref[4, 3] > 1e-6  # a ray missing both blobs stays empty


def test_polyline_skips_the_contraction_jump():
    # a far-field ray from the x-dominant into the y-dominant pyramid: contract() jumps at |x| = |y|
    o = torch.tensor([[4.0, -3.0, 0.2]], dtype=torch.float64)
    d = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    t0, t1 = torch.tensor([0.0]), torch.tensor([40.0])
    ta, tb, ca, cb, wa, wb, cum = br._polyline(o, d, t0.double(), t1.double())
    # reference: fine samples of contract(x(t)) (none exactly on the tie, where the contraction's formula
    # gives a corner point), summing the steps that do not cross a region boundary
    ts = torch.linspace(0, 40, 400001, dtype=torch.float64) + 1.234e-6
    c = contract(o + ts[:, None] * d)
    x = o + ts[:, None] * d
    dom = x.abs().argmax(-1)
    step = (c[1:] - c[:-1]).norm(dim=-1)
    same = (dom[1:] == dom[:-1]) & ((x[1:].abs().amax(-1) > 1) == (x[:-1].abs().amax(-1) > 1))
    ref = float(step[same].sum())
    assert abs(float(cum[0, -1]) - ref) < 1e-4
    # walking the jump (or contract() at the tie breakpoint) would add about 0.75-1.5
    assert float(cum[0, -1]) < float(step.sum()) - 0.5
    assert abs(float(cum[0, -1]) - (1.75 + math.hypot(1 - 4 / 37, 0.25 - 1 / 37, 0.05 - 0.2 / 37))) < 1e-9


def test_lattice_and_intervals_are_exact():
    o = np.array([[0.3, -0.2, 0.1]])
    d = np.array([[0.6, 0.64, 0.48]])
    pts = []
    br.march(o, d, [0.0], [1e7], 0.05, lambda c: (torch.zeros(c.shape[0], 8, dtype=torch.float64),
                                                 torch.ones(c.shape[0], dtype=torch.bool)),
             br.RenderSettings(), pts)
    c = pts[0][0]
    # midpoints 0.025, 0.075, ... of contracted arc length; the first samples sit in the unit cube
    first = torch.tensor(o[0]) + 0.025 * torch.tensor(d[0])
    assert torch.allclose(c[0], first, atol=1e-12)
    assert c.shape[0] == math.ceil(float(br._polyline(torch.tensor(o), torch.tensor(d), torch.tensor([0.0], dtype=torch.float64),
                                                      torch.tensor([1e7], dtype=torch.float64))[-1][0, -1]) / 0.05)


def test_blocks_blend_front_to_back_like_one_field():
    """Two blocks splitting space at x = 0 (world) blend to the same image as one block."""
    def block(owned, center):
        return br.BakedBlock(32, 64, 8, (-14, 14), (-7, 7), None, None, None, {}, {}, center=np.array(center),
                             scale=1.0, owned=owned)

    whole = [block((-math.inf, math.inf, -math.inf, math.inf), (0.0, 0.0, 0.0))]
    halves = [block((-math.inf, 0.0, -math.inf, math.inf), (0.0, 0.0, 0.0)),
              block((0.0, math.inf, -math.inf, math.inf), (0.0, 0.0, 0.0))]
    K = np.array([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]])
    eye = np.array([2.5, 0.4, 1.0])
    f = -eye / np.linalg.norm(eye)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    c2w = np.column_stack([r, np.cross(f, r), f, eye])
    s = br.RenderSettings(near=0.0, step_mult=8, alpha_skip=0.0, vis_stop=0.0)
    one = br.render_camera(whole, K, c2w, 16, 12, None, s, field_fns=[blobs])
    two = br.render_camera(halves, K, c2w, 16, 12, None, s, field_fns=[blobs, blobs])
    assert two["alpha"].max() > 0.5
    np.testing.assert_allclose(two["rgb"], one["rgb"], atol=1e-2)
    # the wrong order (back block first) is visibly wrong where both blocks are on the ray
    from citymath.geometry import visibility_order

    good = visibility_order(eye[:2], [b.owned for b in halves]).tolist()
    assert good == [1, 0]  # the camera is on the x > 0 side
    bad = br.render_camera(halves, K, c2w, 16, 12, None, s, field_fns=[blobs, blobs], order=good[::-1])
    assert np.abs(bad["rgb"] - one["rgb"]).max() > 0.05


def test_deferred_mlp_matches_the_training_module():
    torch.manual_seed(0)
    m = DeferredMLP()
    with torch.no_grad():
        for layer in m.layers:
            layer.weight.normal_(0, 0.5)
            layer.bias.normal_(0, 0.5)
    rgb, feat = torch.rand(50, 3) * 0.9 + 0.05, torch.rand(50, 4) * 0.9 + 0.05
    d = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    d = torch.where(d.abs() < 1e-3, torch.full_like(d, 1e-3), d)
    ref = m(rgb, feat, d).detach().numpy()
    got = br.deferred_mlp(m.export_weights(), rgb.numpy(), feat.numpy(), d.numpy(), input_zero=0.0)
    np.testing.assert_allclose(got, ref, atol=1e-5)


def test_lod_cut_refines_near_the_camera():
    blocks = [{"id": "c", "level": 1, "cell": [0, 2, 0, 2], "z_range": [0, 1], "children": ["a", "b"]},
              {"id": "a", "level": 0, "cell": [0, 1, 0, 2], "z_range": [0, 1], "children": []},
              {"id": "b", "level": 0, "cell": [1, 2, 0, 2], "z_range": [0, 1], "children": []}]
    levels = [{"level": 0, "handover_distance": 5.0}, {"level": 1, "handover_distance": None}]
    assert br.lod_cut(blocks, levels, [1.0, 1.0, 3.0]) == [1, 2]
    assert br.lod_cut(blocks, levels, [1.0, 1.0, 7.0]) == [0]


def test_baked_analytic_scene_matches_direct_rendering(tmp_path):
    """Bake -> files -> load -> render vs the analytic field rendered directly with the same rules.
    Stated tolerance: PSNR >= 30 dB, mean |error| <= 0.02 (S = 32, T = 64: 8-bit quantization and
    trilinear/bilinear interpolation of a smooth field, plus occupancy culling)."""
    src = bake.AnalyticSource(S=32, T=64)
    K = np.array([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])

    def cam(a, z=1.2, rad=2.4):
        eye = np.array([rad * math.cos(a), rad * math.sin(a), z])
        f = np.array([0.0, 0.0, -0.15]) - eye
        f /= np.linalg.norm(f)
        r = np.cross(f, [0, 0, 1.0])
        r /= np.linalg.norm(r)
        return np.column_stack([r, np.cross(f, r), f, eye])

    train = [cam(a) for a in np.linspace(0, 2 * math.pi, 8, endpoint=False)] + [cam(0.3, 2.0, 1.5)]
    o, d = zip(*[br.camera_rays(K, c, 32, 24, 0.0)[:2] for c in train])
    rec = bake.Recipe(eval_max_views=0)
    m = bake.bake_block(src, tmp_path / "b", rec, o_world=np.concatenate(o), d_world=np.concatenate(d))
    assert 0 < m["n_macroblocks"] < m["n_macroblocks_total"]
    blk = bake.load_baked_block(tmp_path / "b")
    test = cam(0.4, 1.0)
    s = br.RenderSettings(near=0.0)
    got = br.render_camera([blk], K, test, 32, 24, blk.mlp, s)
    ref = br.render_camera([blk], K, test, 32, 24, src.mlp_weights(), s,
                           field_fns=[bake.source_field_fn(src)])
    err = np.abs(got["rgb"] - ref["rgb"])
    psnr = -10 * math.log10(float((err ** 2).mean()))
    assert psnr >= 30.0, psnr
    assert err.mean() <= 0.02


def test_floor_crossing_and_lookup_follow_their_examples():
    fl = br.Floor(z=-1.0, rect=(-5.0, 5.0, -5.0, 5.0), texels=np.zeros((2, 2, 7), np.uint8))
    o = np.array([[0, 0, 10.0], [0, 0, 10.0], [0, 0, -2.0], [40, 0, 10.0], [0, 0, 10.0]])
    d = np.array([[0, 0, -1.0], [0, 0, 1.0], [0, 0, -1.0], [0, 0, -1.0], [0.28, 0, -0.96]])
    t1, hit, xy = br.floor_crossing(fl, o, d, np.zeros(5), np.full(5, 2.0), 0.1)
    # straight down: local 1.1; going up, starting under the floor, crossing outside: no floor
    assert hit.tolist() == [True, False, False, False, True]
    assert t1[0] == pytest.approx(1.1) and xy[0] == pytest.approx([0.0, 0.0]) and t1[1:4].tolist() == [2.0] * 3
    assert t1[4] == pytest.approx(1.1 / 0.96) and xy[4] == pytest.approx([0.28 * 11 / 0.96, 0.0])
    # a crossing after the block's interval (the ray has left the block) is not this block's
    assert not br.floor_crossing(fl, o[:1], d[:1], np.zeros(1), np.full(1, 1.0), 0.1)[1].any()
    tex = np.zeros((1, 2, 7), np.uint8)
    tex[0, 1] = 255
    f2 = br.Floor(z=0.0, rect=(0.0, 2.0, 0.0, 1.0), texels=tex)
    v = br.floor_lookup(f2, [[1.0, 0.5], [0.2, 0.5], [1.9, 0.9], [0.75, 0.1]])
    assert v[:, 0] == pytest.approx([0.5, 0.0, 1.0, 0.25])


def _look_at(eye, target):
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0, 0, 1.0])
    r /= np.linalg.norm(r)
    return np.column_stack([r, np.cross(f, r), f, eye])


def test_a_floor_ends_the_rays_the_fields_leave_open_and_keeps_the_rest():
    cell = (-1.0, 1.0, -1.0, 1.0)
    K = np.array([[16.0, 0, 12], [0, 16.0, 9], [0, 0, 1]])
    c2w = _look_at((0.0, -1.2, 0.9), (0.0, 0.0, -0.1))
    tex = np.zeros((4, 4, 7), np.uint8)
    tex[..., :3] = (40, 200, 90)
    fl = br.Floor(z=-0.2, rect=cell, texels=tex)
    sphere = bake.AnalyticSource(spheres=[((0.0, 0.0, 0.1), 0.9, (1.0, 0.0, 0.0))])
    for src in (bake.AnalyticSource(spheres=[]), sphere):
        blk = br.BakedBlock(32, 64, 8, (-14, 14), (-7, 7), None, None, None, {}, {}, owned=cell, floor=fl)
        fn = bake.source_field_fn(src)
        on = br.render_camera([blk], K, c2w, 24, 18, None, br.RenderSettings(near=0.0), field_fns=[fn])
        off = br.render_camera([blk], K, c2w, 24, 18, None, br.RenderSettings(near=0.0, floor=False), field_fns=[fn])
        _, hit, _ = br.floor_crossing(fl, *br.camera_rays(K, c2w, 24, 18, 0.0)[:2], np.zeros(24 * 18),
                                      np.full(24 * 18, 1e7), 1.0)
        hit = hit.reshape(18, 24)
        assert 50 < hit.sum() < 24 * 18
        assert (on["alpha"][hit] == 1.0).all() and np.allclose(on["alpha"][~hit], off["alpha"][~hit])
        # the fields' own opacity: up to the floor (where they end), all of it elsewhere
        assert np.allclose(on["alpha_fields"][~hit], off["alpha"][~hit])
        assert (on["alpha_fields"] <= off["alpha"] + 1e-12).all()
        if not src.spheres:  # nothing but the floor: its colour wherever the ray meets it
            assert np.allclose(on["rgb"][hit], tex[0, 0, :3] / 255.0, atol=1e-12)
            assert np.allclose(on["rgb"][~hit], 1.0) and (on["alpha_fields"] == 0).all()
    solid = off["alpha"] > 0.99  # on the sphere the floor changes next to nothing
    assert solid.sum() > 20 and np.abs(on["rgb"][solid] - off["rgb"][solid]).max() < 0.02
