"""The MERF submodel field, its sampler and the deferred MLP (citymath.field, sampling, deferred_mlp)."""

from __future__ import annotations

import math

import pytest
import torch

from citymath.contraction import contract
from citymath.deferred_mlp import N_INPUTS, DeferredMLP, encode_direction
from citymath.field import PLANE_AXES, FieldConfig, MERFField, SubModel, quantize
from citymath.sampling import OccupancyGrid, contracted_distance, ray_segments, sample_rays

torch.set_flush_denormal(True)

SMALL = FieldConfig(grid_resolution=32, triplane_resolution=64, grid_levels=4, grid_log2_hashmap_size=12,
                    grid_base_resolution=4, plane_levels=4, plane_log2_hashmap_size=12, plane_base_resolution=8,
                    mlp_width=16)


def _rays(n=64, seed=0, outside=True):
    g = torch.Generator().manual_seed(seed)
    if outside:
        o = torch.randn(n, 3, generator=g) * 0.5 + torch.tensor([2.5, -1.5, 2.0])
        target = torch.rand(n, 3, generator=g) * 2 - 1
        target[:, 2] = 0.0
        d = target - o
    else:
        o = torch.rand(n, 3, generator=g) * 1.6 - 0.8
        d = torch.randn(n, 3, generator=g)
    return o, d / d.norm(dim=-1, keepdim=True)


# ----------------------------------------------------------------------------------- quantization


def test_quantize_on_byte_lattice_with_straight_through_gradient():
    raw = torch.linspace(-6, 6, 101, requires_grad=True)
    v = quantize(raw, torch.tensor(-7.0), torch.tensor(7.0))
    q = (v.detach() + 7.0) / 14.0 * 255.0
    assert torch.allclose(q, q.round(), atol=1e-3)
    v.sum().backward()
    s = torch.sigmoid(raw.detach())
    assert torch.allclose(raw.grad, 14.0 * s * (1 - s), rtol=1e-5)


def test_quantize_disabled_is_smooth():
    raw = torch.tensor([0.1234])
    v = quantize(raw, torch.tensor(-14.0), torch.tensor(14.0), enabled=False)
    assert torch.allclose(v, -14 + 28 * torch.sigmoid(raw))


# ----------------------------------------------------------------------------------------- field


def test_values_are_grid_plus_three_planes_and_finite():
    torch.manual_seed(0)
    f = MERFField(SMALL)
    p = torch.rand(50, 3) * 4 - 2
    v = f.values(p)
    assert v.shape == (50, 8)
    s = f.grid_values(p)
    for k in range(3):
        s = s + f.plane_values(k, p[:, list(PLANE_AXES[k])])
    assert torch.allclose(v, s, atol=1e-5)
    sigma, rgb, feat = f.activate(v)
    assert torch.isfinite(sigma).all() and (sigma > 0).all()
    assert ((rgb >= 0) & (rgb <= 1)).all() and feat.shape == (50, 4)
    # the initial density is the configured pre-activation, to 8-bit precision
    assert torch.allclose(v[:, 0], torch.full((50,), SMALL.init_density), atol=0.5)


def test_no_planes_config():
    f = MERFField(FieldConfig(grid_resolution=32, triplane_resolution=0, grid_levels=3, grid_log2_hashmap_size=10,
                              grid_base_resolution=4))
    p = torch.rand(10, 3) * 4 - 2
    assert torch.allclose(f.values(p), f.grid_values(p))
    assert torch.equal(f.plane_values(1, p[:, :2]), torch.zeros(10, 8))


def test_simulated_lattice_matches_field_on_voxel_centres():
    torch.manual_seed(1)
    cfg = FieldConfig(grid_resolution=16, triplane_resolution=0, grid_levels=3, grid_log2_hashmap_size=10,
                      grid_base_resolution=4, simulate_lattice=True)
    f = MERFField(cfg)
    with torch.no_grad():
        for p in f.parameters():
            p.normal_(0, 0.5)
    v = 4.0 / 16
    i = torch.randint(1, 15, (20, 3)).double()
    centres = ((i + 0.5) * v - 2.0).float()
    assert torch.allclose(f.values(centres), f.grid_values(centres), atol=1e-4)
    # halfway between two centres: the mean of the two (trilinear)
    a, b = centres[:1], centres[:1] + torch.tensor([[v, 0, 0]])
    mid = 0.5 * (a + b)
    assert torch.allclose(f.values(mid), 0.5 * (f.grid_values(a) + f.grid_values(b)), atol=1e-4)


def test_lattice_tables_equal_the_simulated_lattice_and_follow_parameter_updates():
    """The frozen fast path (tables of centre values, interpolated) equals the reference
    (``_grid_lattice`` / ``_plane_lattice``) everywhere, the clamped border and beyond it included;
    an optimizer step drops the tables."""
    import dataclasses

    torch.manual_seed(2)
    f = MERFField(dataclasses.replace(SMALL, simulate_lattice=True))
    with torch.no_grad():
        for p in f.parameters():
            p.normal_(0, 0.5)
    pts = torch.cat([torch.rand(3000, 3) * 4.2 - 2.1,
                     torch.tensor([[-2.0, -2.0, -2.0], [2.0, 2.0, 2.0], [-1.9999, 1.9999, 0.0], [2.5, -3.0, 0.1]])])
    with torch.no_grad():
        ref = f.values(pts)  # parameters trainable: the reference path
    f.requires_grad_(False)
    with torch.no_grad():
        fast = f.values(pts)
    assert f.lattice_tables() is f.lattice_tables() and torch.allclose(fast, ref, atol=1e-5)
    f.requires_grad_(True)
    opt = torch.optim.SGD(f.parameters(), lr=0.1)
    f.values(pts[:64]).square().sum().backward()
    opt.step()
    with torch.no_grad():
        ref2 = f.values(pts)
    f.requires_grad_(False)
    with torch.no_grad():
        fast2 = f.values(pts)
    assert not torch.allclose(ref2, ref) and torch.allclose(fast2, ref2, atol=1e-5)


def test_level_fraction_coarse_to_fine():
    f = MERFField(SMALL)
    f.set_level_fraction(0.25)
    assert f.grid_enc.active_levels == 1 and all(e.active_levels == 1 for e in f.plane_enc)
    f.set_level_fraction(1.0)
    assert f.grid_enc.active_levels == SMALL.grid_levels


# -------------------------------------------------------------------------------------- sampling


@pytest.mark.parametrize("outside", [True, False])
def test_samples_have_uniform_contracted_steps(outside):
    o, d = _rays(40, outside=outside)
    step = 4.0 / 128
    s = sample_rays(o, d, step, None, t_min=0.0)
    ri = s.ray_indices
    assert (ri[1:] >= ri[:-1]).all()
    same = ri[1:] == ri[:-1]
    assert (s.t0[1:][same] >= s.t0[:-1][same] - 1e-6).all()
    assert (s.delta > 0).all()
    x0 = o.double()[ri] + s.t0.double()[:, None] * d.double()[ri]
    x1 = o.double()[ri] + s.t1.double()[:, None] * d.double()[ri]
    chord = (contract(x1) - contract(x0)).norm(dim=-1)
    # away from the (few) region breakpoints a step is exactly `step` in contracted space
    assert (torch.abs(chord - step) < 1e-4).float().mean() > 0.95
    # arc-length coordinates advance by the step
    assert torch.allclose(s.s1 - s.s0, torch.full_like(s.s0, step), atol=1e-5)
    # positions are the contraction of the ray at the interval (up to the projective midpoint shift)
    xm = o.double()[ri] + 0.5 * (s.t0 + s.t1).double()[:, None] * d.double()[ri]
    err = (contract(xm) - s.positions.double()).norm(dim=-1)
    assert (err < step).float().mean() > 0.98


def test_ray_segments_total_length_and_inverse():
    o = torch.tensor([[0.0, 0.0, 10.0], [0.2, 0.0, 0.0], [3.0, 3.0, 0.5]])
    d = torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [-1.0, -1.0, 0.0]])
    d = d / d.norm(dim=-1, keepdim=True)
    segs = ray_segments(o, d)
    # straight down from z = 10 (contracted 1.9) through the core cube to z = -inf (-2)
    assert abs(float(segs.length[0]) - 3.9) < 1e-6
    # from inside along +x: 0.8 inside, then 1 -> 2 outside
    assert abs(float(segs.length[1]) - 1.8) < 1e-6
    t = torch.tensor([9.0, 0.5, 1.0])
    cd = contracted_distance(segs, t)
    assert abs(float(cd[0]) - 0.9) < 1e-6 and abs(float(cd[1]) - 0.5) < 1e-6
    # along the diagonal tie |x| = |y| the ray stays finite and monotone
    assert torch.isfinite(segs.cum).all() and (segs.cum[:, 1:] >= segs.cum[:, :-1]).all()


def test_axis_aligned_and_degenerate_rays_are_finite():
    o = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [5.0, 0.0, 0.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    s = sample_rays(o, d, 0.05, None)
    assert len(s) > 0
    for v in (s.t0, s.t1, s.s0, s.positions):
        assert torch.isfinite(v).all()


def test_occupancy_filter_is_exact_subset_and_coarse_pass_is_conservative():
    o, d = _rays(64)
    g = OccupancyGrid(32, 4.0 / 256)
    pts = contract(torch.rand(300, 3) * 2 - 1) * torch.tensor([1.0, 1.0, 0.2])
    g.seed_points(pts, dilate=1)
    jit = torch.rand(64, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    full = sample_rays(o, d, 4.0 / 256, None, jitter=jit)
    keep = g.lookup(full.positions)
    for coarse in (1, 4, 8):
        s = sample_rays(o, d, 4.0 / 256, g, jitter=jit, coarse=coarse)
        assert torch.equal(s.ray_indices, full.ray_indices[keep])
        assert torch.allclose(s.t0, full.t0[keep]) and torch.allclose(s.positions, full.positions[keep])
        assert s.n_candidates == full.n_candidates


def test_occupancy_grid_update_seed_limit_and_state():
    g = OccupancyGrid(8, 0.1, threshold=0.5)
    p = torch.tensor([[0.1, 0.1, 0.1], [-1.9, -1.9, -1.9]])
    g.update(p, torch.tensor([10.0, 1e-3]))
    assert bool(g.lookup(p[:1])) and not bool(g.lookup(p[1:]))
    g.update(p[:0], torch.zeros(0), decay=0.01)  # 10 * 0.01 * 0.1 < 0.5
    assert not bool(g.lookup(p[:1]))
    g.seed_shell(1)
    assert bool(g.lookup(p[1:]))
    g.set_limit(torch.zeros(8, 8, 8, dtype=torch.bool))
    assert not bool(g.occupied.any())
    g2 = OccupancyGrid(8, 0.1, threshold=0.5)
    g2.load_state_dict(g.state_dict())
    assert torch.equal(g2.density, g.density) and torch.equal(g2.seed, g.seed)
    pts = g.random_points(100, torch.Generator().manual_seed(0), occupied_only=False)
    assert pts.shape == (100, 3) and (pts.abs() <= 2).all()


def test_occupancy_grid_prior_seed_stop_and_fixed_cells():
    g = OccupancyGrid(8, 0.1, threshold=0.5)
    prior = torch.zeros(8, 8, 8, dtype=torch.bool)
    prior[4:, 4:, 4:] = True
    inside, outside = torch.tensor([[1.0, 1.0, 1.0]]), torch.tensor([[-1.0, -1.0, -1.0]])
    g.set_prior(prior, prior)  # the prior is occupied while the seed is used, and bounds the grid
    assert torch.equal(g.occupied, prior) and g.use_seed
    g.update(torch.cat([inside, outside]), torch.tensor([1e-3, 100.0]), refresh=False)
    assert torch.equal(g.occupied, prior)  # no refresh: occupied is as it was
    g.refresh()
    assert bool(g.lookup(inside)) and not bool(g.lookup(outside))  # dense outside, but not in the limit
    g.stop_seed()  # the density test alone, within the limit
    assert not g.use_seed and not bool(g.occupied.any())
    g.set_limit(None)
    assert bool(g.lookup(outside)) and int(g.occupied.sum()) == 1
    cells = torch.zeros(8, 8, 8, dtype=torch.bool)
    cells[0, 0, 0] = True
    g.set_occupied(cells)  # exactly these cells, whatever the density
    assert torch.equal(g.occupied, cells)


# ------------------------------------------------------------------------------------ rendering


def test_render_rays_shapes_ranges_and_gradients():
    torch.manual_seed(0)
    m = SubModel(SMALL, occupancy_resolution=16, step=4.0 / 64)
    m.occupancy.seed_points(torch.zeros(1, 3), dilate=4)
    o, d = _rays(32)
    out = m.render_rays(o, d, background=torch.rand(32, 3), early_stop=1e-4)
    for k, shape in (("rgb", (32, 3)), ("rgb_diffuse", (32, 3)), ("features", (32, 4)), ("opacity", (32,))):
        assert out[k].shape == shape and torch.isfinite(out[k]).all()
    assert ((out["opacity"] >= 0) & (out["opacity"] <= 1 + 1e-5)).all()
    (out["rgb"].sum() + out["opacity"].sum()).backward()
    grads = [p.grad for p in m.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("frozen", [False, True])
def test_density_weights_are_render_rays_numbers_exactly(frozen):
    """The bake's occupancy pass (density only; a frozen lattice field reads only the density of its
    tables) gives bit for bit the samples, densities and weights of the full render."""
    import dataclasses

    torch.manual_seed(3)
    m = SubModel(dataclasses.replace(SMALL, simulate_lattice=True), occupancy_resolution=16, step=4.0 / 64)
    with torch.no_grad():
        for p in m.field.parameters():
            p.normal_(0, 0.5)
    m.occupancy.seed_points(torch.zeros(1, 3), dilate=6)
    if frozen:
        m.requires_grad_(False)
    o, d = _rays(48)
    t_min = torch.rand(48) * 0.3
    with torch.no_grad():
        full = m.render_rays(o, d, t_min=t_min)
        s, sigma, w = m.density_weights(o, d, t_min=t_min)
    assert len(s) == len(full["samples"]) > 100
    assert torch.equal(s.positions, full["samples"].positions) and torch.equal(sigma, full["sigma"])
    assert torch.equal(w, full["weights"])


def test_render_rays_empty_occupancy_gives_background():
    m = SubModel(SMALL, occupancy_resolution=16, step=4.0 / 64)
    o, d = _rays(8)
    out = m.render_rays(o, d, background=torch.tensor([0.2, 0.4, 0.6]))
    assert out["n_samples"] == 0
    assert torch.allclose(out["rgb_diffuse"], torch.tensor([0.2, 0.4, 0.6]).expand(8, 3))
    assert torch.equal(out["opacity"], torch.zeros(8))


def test_render_chunked_matches_unchunked():
    torch.manual_seed(0)
    m = SubModel(SMALL, occupancy_resolution=16, step=4.0 / 64)
    m.occupancy.seed_points(torch.zeros(1, 3), dilate=4)
    o, d = _rays(20)
    with torch.no_grad():
        a = m.render_rays(o, d, early_stop=0.0)
    b = m.render_rays(o, d, early_stop=0.0, chunk=7)
    assert torch.allclose(a["rgb"], b["rgb"], atol=1e-6)


def test_lambertian_has_no_deferred_mlp():
    cfg = FieldConfig(**{**SMALL.to_json(), "lambertian": True})
    m = SubModel(cfg, occupancy_resolution=16, step=4.0 / 64)
    assert m.deferred is None
    m.occupancy.seed_points(torch.zeros(1, 3), dilate=4)
    o, d = _rays(4)
    out = m.render_rays(o, d)
    assert torch.equal(out["rgb"], out["rgb_diffuse"])


# ---------------------------------------------------------------------------------- deferred MLP


def test_direction_encoding_order():
    d = torch.tensor([[0.6, 0.0, 0.8]])
    e = encode_direction(d)
    assert e.shape == (1, 27)
    assert torch.allclose(e[0, :3], d[0])
    # sin(2^k d) ordered by k then component, then the cosines
    assert torch.allclose(e[0, 3:6], torch.sin(d[0]))
    assert torch.allclose(e[0, 6:9], torch.sin(2 * d[0]))
    assert torch.allclose(e[0, 15:18], torch.cos(d[0]), atol=1e-6)
    assert torch.allclose(e[0, 24:27], torch.cos(8 * d[0]), atol=1e-6)


def test_deferred_mlp_residual_and_export_layout():
    mlp = DeferredMLP()
    out = mlp(torch.rand(5, 3), torch.rand(5, 4), torch.nn.functional.normalize(torch.randn(5, 3), dim=-1))
    assert out.shape == (5, 3) and ((out > 0) & (out < 1)).all()
    w = mlp.export_weights()
    assert len(w["0_weights"]) == N_INPUTS == 34 and len(w["0_weights"][0]) == 16
    assert len(w["1_weights"]) == 16 and len(w["2_weights"][0]) == 3 and len(w["2_bias"]) == 3
    # y = x W + b with W laid out [in][out]
    x = torch.rand(1, 34)
    y = x @ torch.tensor(w["0_weights"]) + torch.tensor(w["0_bias"])
    assert torch.allclose(y, mlp.layers[0](x), atol=1e-5)
    assert math.isfinite(sum(w["2_bias"]))

