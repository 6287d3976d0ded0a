"""citymath.composite: several submodels rendered with block-based volume rendering.

Checked against full volume rendering of the union of the blocks' owned samples (the derivation of
docs/design.md §5.1 is the thing under test), ownership (half-open, one owner per sample), the per-ray order
(against the geometric crossing order and against geometry.visibility_order), the seam and inside
masks, the MLP mixture and gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from citymath.composite import (Placed, blend_order, composite, first_sample_t, geometric_order, inside_mask, owns,
                                seam_mask)
from citymath.field import FieldConfig, SubModel
from citymath.geometry import visibility_order
from citymath.volrend import render_full

TINY = FieldConfig(grid_resolution=16, triplane_resolution=16, grid_levels=2, grid_log2_hashmap_size=8,
                   grid_base_resolution=4, plane_levels=2, plane_log2_hashmap_size=8, plane_base_resolution=4,
                   mlp_width=8, init_density=0.5, quantize=False)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_model(seed: int) -> SubModel:
    torch.manual_seed(seed)
    m = SubModel(TINY, occupancy_resolution=8, step=4.0 / 48)
    m.occupancy.seed[:] = True  # every cell occupied: no culling
    m.occupancy.refresh()
    m.eval()
    return m


def grid_cut(nx=2, ny=2, cell=10.0, origin=(-10.0, -10.0)):
    """A nx x ny grid of blocks with unbounded outer ring, each in its own local frame."""
    blocks = []
    for i in range(nx):
        for j in range(ny):
            x0, y0 = origin[0] + i * cell, origin[1] + j * cell
            owned = (None if i == 0 else x0, None if i == nx - 1 else x0 + cell,
                     None if j == 0 else y0, None if j == ny - 1 else y0 + cell)
            blocks.append(Placed(tiny_model(10 * i + j), (x0 + cell / 2, y0 + cell / 2, 2.0), 2.0 / cell, owned,
                                 f"L0_{i}_{j}"))
    return blocks


def camera_rays(center, n=64, seed=0, target=(0.0, 0.0, 0.0), spread=12.0):
    g = np.random.default_rng(seed)
    c = np.asarray(center, dtype=np.float64)
    t = np.asarray(target) + g.uniform(-spread, spread, (n, 3)) * [1, 1, 0.2]
    d = t - c
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return torch.from_numpy(np.broadcast_to(c, d.shape).copy()), torch.from_numpy(d)


def test_block_based_equals_full_rendering_of_the_owned_samples():
    cut = grid_cut()
    o, d = camera_rays((-25.0, -18.0, 20.0), n=96)
    out = composite(cut, o, d, 0.0, 0.0, None, keep_parts=True, early_stop=0.0)
    parts = out["parts"]
    ray = torch.cat([p["ray"] for p in parts])
    t = torch.cat([p["t"] for p in parts])
    perm = torch.sort(t, stable=True).indices
    perm = perm[torch.sort(ray[perm], stable=True).indices]
    sigma = torch.cat([p["sigma"] for p in parts])[perm]
    delta = torch.cat([p["delta"] for p in parts])[perm]
    vals = torch.cat([torch.cat([p["rgb"], p["feat"]], 1) for p in parts])[perm]
    ref, ref_a = render_full(sigma, delta, vals, ray[perm], o.shape[0])
    assert out["n_samples"] > 500 and (out["block_alpha"] > 0).sum(1).max() >= 2  # rays really cross blocks
    torch.testing.assert_close(out["diffuse"], ref[:, :3], atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(out["features"], ref[:, 3:7], atol=2e-6, rtol=1e-5)
    torch.testing.assert_close(out["opacity"], ref_a, atol=2e-6, rtol=1e-5)
    assert torch.isfinite(out["rgb"]).all()
    # blend weights of the blocks sum to the opacity
    torch.testing.assert_close(out["block_weight"].sum(1), out["opacity"], atol=2e-6, rtol=1e-5)


def test_every_sample_has_exactly_its_owner():
    cut = grid_cut()
    o, d = camera_rays((3.0, -30.0, 15.0), n=64, seed=1)
    out = composite(cut, o, d, 0.0, 1.0, None, keep_parts=True)
    for k, p in enumerate(out["parts"]):
        xy = o[p["ray"]][:, :2] + p["t"][:, None] * d[p["ray"]][:, :2]
        for j, pb in enumerate(cut):
            inside = owns(pb.owned, xy[:, 0], xy[:, 1])
            assert bool(inside.all()) if j == k else not bool(inside.any())


def test_boundary_points_are_half_open():
    box = (0.0, 1.0, None, 2.0)
    x = torch.tensor([0.0, 1.0, np.nextafter(1.0, 0.0), -1e-300, 0.5, math.nan], dtype=torch.float64)
    y = torch.tensor([-1e300, 0.0, 1.999, 0.0, 2.0, 0.0], dtype=torch.float64)
    assert owns(box, x, y).tolist() == [True, False, True, False, False, False]


def test_order_is_the_crossing_order_and_agrees_with_visibility_order():
    cut = grid_cut(3, 2)
    cam = (-23.0, 7.0, 25.0)
    o, d = camera_rays(cam, n=128, seed=2, target=(5.0, 0.0, 0.0), spread=15.0)
    out = composite(cut, o, d, 0.0, 1.0, None, keep_parts=True, early_stop=0.0)
    geo = geometric_order(o, d, torch.zeros(len(o), dtype=torch.float64), [pb.owned for pb in cut])
    rects = [[-math.inf if pb.owned[0] is None else pb.owned[0], math.inf if pb.owned[1] is None else pb.owned[1],
              -math.inf if pb.owned[2] is None else pb.owned[2], math.inf if pb.owned[3] is None else pb.owned[3]]
             for pb in cut]
    vis = visibility_order(cam[:2], rects).tolist()
    pos = {b: i for i, b in enumerate(vis)}
    for r in range(len(o)):
        got = [int(b) for b in out["order"][r] if b >= 0]
        crossed = [int(b) for b in geo[r] if b >= 0]
        assert got == [b for b in crossed if b in got]  # sampled blocks, in crossing order
        assert [pos[b] for b in crossed] == sorted(pos[b] for b in crossed)  # visibility order agrees


def test_blend_order_pads_missing_blocks():
    ray = torch.tensor([0, 0, 0, 1])
    blk = torch.tensor([2, 2, 0, 1])
    t = torch.tensor([1.0, 2.0, 3.0, 0.5], dtype=torch.float64)
    assert blend_order(first_sample_t(ray, blk, t, 3, 3)).tolist() == [[2, 0, -1], [1, -1, -1], [-1, -1, -1]]


def test_seam_and_inside_masks():
    boxes = [(None, 0.0, None, None), (0.0, None, None, None)]
    o = torch.tensor([[-5.0, 0, 10], [-8.0, 0, 10], [-5.0, 0, 10], [0.0, 0, 10], [-5.0, 0, 10]], dtype=torch.float64)
    d = torch.tensor([[0.0, 0, -1], [1.0, 0, -1], [0.1, 0, -1], [0.0, 0, -1], [1.0, 0, 0]], dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True)
    near = torch.zeros(5, dtype=torch.float64)
    # vertical: one block; diagonal: crosses x = 0 at z = 2; shallow: meets the slab at x < 0 only;
    # vertical in the face x = 0: one owner (half-open, the right block); horizontal above the slab: no seam
    assert seam_mask(o, d, near, boxes, 0.0, 5.0).tolist() == [False, True, False, False, False]
    assert inside_mask(o, d, near, boxes[0], 0.0, 5.0).tolist() == [True, False, True, False, False]
    assert inside_mask(o, d, near, boxes[1], 0.0, 5.0).tolist() == [False, False, False, True, False]
    # the near bound cuts the segment: starting past the crossing, no seam
    assert not seam_mask(o[1:2], d[1:2], torch.tensor([12.0], dtype=torch.float64), boxes, 0.0, 5.0).any()
    assert inside_mask(o, d, near, (None,) * 4, 0.0, 5.0).all()


def test_mixture_of_identical_mlps_is_that_mlp():
    cut = grid_cut()
    for pb in cut[1:]:
        pb.model.deferred.load_state_dict(cut[0].model.deferred.state_dict())
    o, d = camera_rays((-25.0, -18.0, 20.0), n=32)
    a = composite(cut, o, d, 0.0, 1.0, "mixture")
    b = composite(cut, o, d, 0.0, 1.0, cut[0].model.deferred)
    torch.testing.assert_close(a["rgb"], b["rgb"], atol=1e-6, rtol=1e-6)
    assert not torch.allclose(a["rgb"], a["rgb_diffuse"])


def test_gradients_reach_every_crossed_block_and_chunks_agree():
    cut = grid_cut()
    o, d = camera_rays((-25.0, -18.0, 20.0), n=48)
    out = composite(cut, o, d, 0.0, 1.0, "mixture", grad=True)
    out["rgb"].sum().backward()
    for pb in cut:
        g = [p.grad for p in pb.model.field.parameters() if p.grad is not None]
        assert g and any(float(x.abs().sum()) > 0 for x in g)
    ch = composite(cut, o, d, 0.0, 1.0, "mixture", chunk=7)
    torch.testing.assert_close(ch["rgb"], out["rgb"].detach(), atol=1e-6, rtol=1e-6)
    assert not ch["rgb"].requires_grad


def test_far_precision_frames_and_empty_rays():
    # city coordinates ~1e6 m: the float64 subtraction keeps the same samples as a frame near 0
    cut0 = grid_cut()
    cut1 = grid_cut(origin=(1e6 - 10.0, 2e6 - 10.0))
    for a, b in zip(cut0, cut1):
        b.model.load_state_dict(a.model.state_dict())
    o, d = camera_rays((-25.0, -18.0, 20.0), n=32)
    r0 = composite(cut0, o, d, 0.0, 1.0, None)
    r1 = composite(cut1, o + torch.tensor([1e6, 2e6, 0.0], dtype=torch.float64), d, 0.0, 1.0, None)
    torch.testing.assert_close(r0["rgb"], r1["rgb"], atol=1e-4, rtol=1e-4)
    # a ray pointing away from everything: no samples, background only
    away = composite(cut0, o[:1], torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), 1e9, 0.25, None)
    assert away["n_samples"] == 0 and torch.allclose(away["rgb"], torch.full((1, 3), 0.25))


def test_renders_of_disjoint_block_sets_concatenate_into_the_cut():
    """What a group of workers does (workers.group): each renders its own blocks alone, the renders
    are put back in cut order, and the blend of the whole equals composite() on all blocks - also
    the mixture of the blocks' own MLPs summed share by share, and the gradients of every block."""
    from citymath.composite import BlockRenders, mixture_residual, render_each

    cut = grid_cut()
    for pb in cut:
        pb.model.requires_grad_(True)
    o, d = camera_rays((-25.0, -18.0, 20.0), n=80, seed=3)
    bg = torch.rand(80, 3, generator=torch.Generator().manual_seed(0))
    shares = [[0, 3], [1, 2]]  # two workers' cut positions

    def render(o, d, t_min, jitter, early_stop, grad):
        parts = [render_each([cut[k] for k in pos], o, d, t_min, jitter, early_stop, grad) for pos in shares]
        order = [k for pos in shares for k in pos]
        inv = [order.index(k) for k in range(len(cut))]

        def whole(name):
            return torch.cat([getattr(p, name) for p in parts], 1)[:, inv]

        br = BlockRenders(whole("colours"), whole("alphas"), whole("tau"), whole("first_t"),
                          sum(p.n_samples for p in parts))
        mixes = [mixture_residual([cut[k].model for k in pos], pos) for pos in shares]
        return br, lambda *a: sum(mix(*a) for mix in mixes)

    for mlp in (None, "mixture", cut[2].model.deferred):
        ref = composite(cut, o, d, 0.0, bg, mlp, grad=True)
        got = composite(cut, o, d, 0.0, bg, mlp, grad=True, render=render)
        for k in ("rgb", "opacity", "depth", "block_weight", "order"):
            assert torch.allclose(got[k].float(), ref[k].float(), atol=1e-6), (mlp, k)
        assert got["n_samples"] == ref["n_samples"]
        g_ref = torch.autograd.grad(ref["rgb"].sum(), [p for pb in cut for p in pb.model.field.parameters()])
        g_got = torch.autograd.grad(got["rgb"].sum(), [p for pb in cut for p in pb.model.field.parameters()])
        for a, b in zip(g_ref, g_got):
            assert torch.allclose(a, b, atol=1e-6)
