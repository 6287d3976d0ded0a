"""citymath.volrend: block-based == full rendering, float64 references, extremes, gradients."""

import doctest

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings, strategies as st

import citymath.volrend as vr
from citymath.geometry import cell_of, grid_order
from citymath.volrend import (accumulate, alpha_from_density, blend_blocks, exclusive_segment_sum, render_blocks,
                              render_full, segment_positions, transmittance_from_density, weights_from_density)

EPS32 = float(torch.finfo(torch.float32).eps)
# Colours/features lie in [0, 1] and weights sum to <= 1, so errors are absolute: a few ulps of
# 1.0.  Worst seen over 900 random/mixed/extreme cases and rays of up to 20000 samples: 1.5 eps
# (full vs float64, blocks vs float64, blocks vs full); 8 eps = 9.5e-7 leaves a 5x margin.
ATOL = 8 * EPS32


# --------------------------------------------------------------------------- generators


def _sigma_delta(rng, n, regime):
    """Per-sample sigma, delta from a mixture of ordinary and extreme regimes."""
    kind = rng.integers(0, 7, n) if regime == "mixed" else np.full(n, {"plain": 1, "extreme": 6}[regime])
    sigma = np.where(kind == 0, 0.0, rng.uniform(0, 5, n))
    sigma = np.where(kind == 2, 10 ** rng.uniform(-6, 10, n), sigma)
    sigma = np.where(kind == 3, 1e10, sigma)
    delta = np.where(rng.random(n) < 0.15, 1e-12, 10 ** rng.uniform(-4, 0, n))
    delta = np.where(kind == 3, np.where(rng.random(n) < 0.5, 1e-12, 1.0), delta)
    # alpha within 1e-7 of 1: tau = -log(u * 1e-7)
    sigma = np.where(kind == 4, -np.log(rng.uniform(0.05, 1, n) * 1e-7) / delta, sigma)
    sigma = np.where(kind == 5, 1e10, sigma)  # alpha == 1 exactly in float32 unless delta tiny
    delta = np.where(kind == 5, 1.0, delta)
    sigma = np.where(kind == 6, rng.choice([0.0, 1e10, 16.2, 1e-3], n), sigma)
    delta = np.where(kind == 6, rng.choice([1e-12, 1.0, 1e-3], n), delta)
    return sigma, delta


def _packed(seed, n_rays, max_samples, n_blocks, regime, channels=3):
    """Random packed rays; each ray's samples are split into runs of distinct blocks.

    Returns float32 torch tensors and, per ray, the crossing order of its blocks.
    """
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, max_samples + 1, n_rays)
    counts[rng.random(n_rays) < 0.2] = 0  # empty rays
    ray = np.repeat(np.arange(n_rays), counts)
    s = int(counts.sum())
    sigma, delta = _sigma_delta(rng, s, regime)
    values = rng.random((s, channels))
    blocks = np.zeros(s, np.int64)
    orders = np.full((n_rays, n_blocks), -1, np.int64)
    start = 0
    for r, c in enumerate(counts):
        perm = rng.permutation(n_blocks)
        k = int(rng.integers(1, n_blocks + 1))
        cuts = np.sort(rng.choice(np.arange(1, c), size=min(k - 1, max(c - 1, 0)), replace=False)) if c > 1 else []
        seg = np.split(np.arange(c), cuts)
        for q, idx in enumerate(seg):
            blocks[start + idx] = perm[q]
        used = [perm[q] for q, idx in enumerate(seg) if len(idx)]
        rest = [b for b in perm if b not in used]
        orders[r] = used + rest
        start += c
    f32 = lambda a: torch.tensor(a, dtype=torch.float32)  # noqa: E731
    return f32(sigma), f32(delta), f32(values), torch.tensor(ray), torch.tensor(blocks), torch.tensor(orders)


def _reference(sigma, delta, values, ray, n_rays):
    """Naive float64 per-ray loop of docs/design.md §5.1 (from the float32 inputs, cast exactly)."""
    sigma, delta, values = (x.double().numpy() for x in (sigma, delta, values))
    ray = ray.numpy()
    out = np.zeros((n_rays, values.shape[1]))
    opac = np.zeros(n_rays)
    for r in range(n_rays):
        m = ray == r
        tau = sigma[m] * delta[m]
        trans = np.exp(-np.concatenate([[0.0], np.cumsum(tau)[:-1]]))
        w = trans * -np.expm1(-tau)
        out[r] = (w[:, None] * values[m]).sum(0)
        opac[r] = -np.expm1(-tau.sum())
    return out, opac


def _close(a, b, atol=ATOL):
    a = a.detach().double() if isinstance(a, torch.Tensor) else torch.as_tensor(a, dtype=torch.float64)
    b = b.detach().double() if isinstance(b, torch.Tensor) else torch.as_tensor(b, dtype=torch.float64)
    assert torch.isfinite(a).all() and torch.isfinite(b).all()
    err = (a - b).abs().max().item() if a.numel() else 0.0
    assert err <= atol, f"max abs error {err:.3g} > {atol:.3g}"


CASES = st.tuples(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(0, 60), st.integers(1, 6),
                  st.sampled_from(["plain", "mixed", "extreme"]))


# --------------------------------------------------------------------------- basics


def test_doctests():
    assert doctest.testmod(vr).failed == 0


def test_segment_scan_matches_loop():
    rng = np.random.default_rng(0)
    seg = torch.tensor(np.sort(rng.integers(0, 40, 3000)))
    x = torch.tensor(rng.random(3000))
    pos = segment_positions(seg)
    got = exclusive_segment_sum(x, pos)
    want = np.zeros(3000)
    for i in range(1, 3000):
        want[i] = want[i - 1] + x[i - 1].item() if seg[i] == seg[i - 1] else 0.0
    assert torch.allclose(got, torch.tensor(want), atol=1e-10)
    assert exclusive_segment_sum(torch.zeros(0), torch.zeros(0, dtype=torch.long)).shape == (0,)


def test_alpha_extremes():
    sigma = torch.tensor([0.0, 1e10, 1e10, 1e-30, 16.2, 1e10])
    delta = torch.tensor([1.0, 1e-12, 1.0, 1e-12, 1.0, 1e30])
    a = alpha_from_density(sigma, delta)
    assert torch.isfinite(a).all() and (a >= 0).all() and (a <= 1).all()
    assert a[0] == 0 and a[2] == 1 and a[5] == 1
    assert torch.isclose(a[1], torch.tensor(-np.expm1(-1e-2), dtype=torch.float32), rtol=1e-6)
    assert a[3] > 0  # no cancellation for tiny sigma delta (1e-42 is a float32 denormal)
    assert 1 - a[4] < 2e-7


def test_unsorted_ray_indices_rejected():
    with pytest.raises(ValueError, match="sorted"):
        transmittance_from_density(torch.ones(3), torch.ones(3), torch.tensor([1, 0, 1]), 2)


def test_empty_inputs():
    z = torch.zeros(0)
    c, a = render_full(z, z, torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 4)
    assert c.shape == (4, 3) and a.shape == (4,) and not c.any() and not a.any()
    ck, ak = render_blocks(z, z, torch.zeros(0, 3), torch.zeros(0, dtype=torch.long),
                           torch.zeros(0, dtype=torch.long), 4, 3)
    assert ck.shape == (4, 3, 3) and ak.shape == (4, 3)
    cb, ab = blend_blocks(ck, ak, torch.arange(3).repeat(4, 1))
    assert not cb.any() and not ab.any()


def test_segment_sums_do_not_leak_between_rays():
    """A huge optical depth on ray 0 must not swamp ray 1 (the global-cumsum-minus-offset trap)."""
    sigma = torch.tensor([1e10, 1e10, 1e10, 100.0, 200.0, 300.0, 100.0])
    delta = torch.tensor([1.0, 1.0, 1.0, 1e-2, 1e-2, 1e-2, 1e-2])
    ray = torch.tensor([0, 0, 0, 1, 1, 1, 1])
    t = transmittance_from_density(sigma, delta, ray, 2)
    want = torch.tensor(np.exp(-np.array([0.0, 1.0, 3.0, 6.0])))
    assert torch.allclose(t[3:].double(), want, rtol=1e-6, atol=0)
    # the naive formulation (global cumsum minus the ray's offset) loses ray 1 completely
    tau = sigma * delta
    cs = torch.cumsum(tau, 0)
    naive = torch.exp(-(cs - tau - cs[2]))
    assert not torch.allclose(naive[3:].double(), want, rtol=1e-2)


def test_weights_and_accumulate_shapes():
    sigma, delta, values, ray, blocks, order = _packed(0, 4, 10, 3, "plain")
    w, t, a = weights_from_density(sigma, delta, ray, 4)
    assert w.shape == t.shape == a.shape == sigma.shape
    assert accumulate(w, values, ray, 4).shape == (4, 3)
    assert accumulate(w, None, ray, 4).shape == (4, 1)
    assert accumulate(w, values[:, 0], ray, 4).shape == (4,)
    assert torch.allclose(accumulate(w, None, ray, 4)[:, 0], render_full(sigma, delta, values, ray, 4)[1], atol=1e-6)


# --------------------------------------------------------------------------- properties


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(CASES)
def test_full_matches_float64_reference(case):
    seed, n_rays, max_s, n_blocks, regime = case
    sigma, delta, values, ray, _, _ = _packed(seed, n_rays, max_s, n_blocks, regime)
    c, a = render_full(sigma, delta, values, ray, n_rays)
    c_ref, a_ref = _reference(sigma, delta, values, ray, n_rays)
    _close(c, c_ref)
    _close(a, a_ref)
    # float64 through the same code matches the naive loop to float64 rounding
    c64, a64 = render_full(sigma.double(), delta.double(), values.double(), ray, n_rays)
    _close(c64, c_ref, 1e-12)
    _close(a64, a_ref, 1e-12)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(CASES)
def test_blocks_then_blend_equals_full(case):
    seed, n_rays, max_s, n_blocks, regime = case
    sigma, delta, values, ray, blocks, order = _packed(seed, n_rays, max_s, n_blocks, regime)
    c_full, a_full = render_full(sigma, delta, values, ray, n_rays)
    ck, ak, tk = render_blocks(sigma, delta, values, ray, blocks, n_rays, n_blocks, return_optical_depth=True)
    assert ck.shape == (n_rays, n_blocks, 3) and ak.shape == (n_rays, n_blocks)
    c_ref, a_ref = _reference(sigma, delta, values, ray, n_rays)
    for od in (None, tk):
        c, a = blend_blocks(ck, ak, order, optical_depth=od)
        _close(c, c_full)
        _close(a, a_full)
        _close(c, c_ref)
        _close(a, a_ref)
    c64k, a64k = render_blocks(sigma.double(), delta.double(), values.double(), ray, blocks, n_rays, n_blocks)
    c64, a64 = blend_blocks(c64k, a64k, order)
    _close(c64, c_ref, 1e-12)
    _close(a64, a_ref, 1e-12)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(CASES)
def test_no_nan_or_inf_in_gradients(case):
    seed, n_rays, max_s, n_blocks, regime = case
    sigma, delta, values, ray, blocks, order = _packed(seed, n_rays, max_s, n_blocks, regime)
    g = torch.Generator().manual_seed(seed % 1000)
    wc, wa = torch.randn(n_rays, 3, generator=g), torch.randn(n_rays, generator=g)
    for path in ("full", "blocks", "blocks_log"):
        s_, d_, v_ = (x.clone().requires_grad_() for x in (sigma, delta, values))
        if path == "full":
            c, a = render_full(s_, d_, v_, ray, n_rays)
        else:
            ck, ak, tk = render_blocks(s_, d_, v_, ray, blocks, n_rays, n_blocks, return_optical_depth=True)
            c, a = blend_blocks(ck, ak, order, optical_depth=tk if path == "blocks_log" else None)
        ((c * wc).sum() + (a * wa).sum()).backward()
        for x in (s_, d_, v_):
            assert torch.isfinite(x.grad).all(), path


def test_gradients_of_both_paths_agree():
    sigma, delta, values, ray, blocks, order = _packed(7, 5, 40, 4, "plain")
    args = [x.double().requires_grad_() for x in (sigma, delta, values)]
    c, a = render_full(*args, ray, 5)
    grads_full = torch.autograd.grad(c.sum() + a.sum(), args)
    args2 = [x.double().requires_grad_() for x in (sigma, delta, values)]
    ck, ak = render_blocks(*args2, ray, blocks, 5, 4)
    cb, ab = blend_blocks(ck, ak, order)
    grads_blk = torch.autograd.grad(cb.sum() + ab.sum(), args2)
    for g1, g2 in zip(grads_full, grads_blk):
        assert torch.allclose(g1, g2, atol=1e-10, rtol=1e-8)


def test_gradcheck_small():
    sigma, delta, values, ray, blocks, order = _packed(3, 3, 6, 3, "plain")
    sigma = sigma.double().requires_grad_()
    values = values.double().requires_grad_()
    delta = delta.double()

    def f(s, v):
        ck, ak = render_blocks(s, delta, v, ray, blocks, 3, 3)
        return blend_blocks(ck, ak, order)

    assert torch.autograd.gradcheck(f, (sigma, values))


# --------------------------------------------------------------------------- extremes


def test_thousands_of_samples_per_ray():
    rng = np.random.default_rng(11)
    n_rays, m, n_blocks = 4, 5000, 8
    ray = torch.arange(n_rays).repeat_interleave(m)
    # rays 0, 1: a thin medium (total optical depth ~ 3) so every sample matters;
    # rays 2, 3: near-empty space (alpha ~ 2e-8 per sample, below float32's 1 - alpha resolution)
    # in front of an opaque surface -- the case where a running product of (1 - alpha) fails.
    sigma = rng.uniform(0, 2, (n_rays, m)) * 0.6
    sigma[2:] = rng.uniform(1, 3, (2, m)) * 2e-5
    sigma[2:, -1] = 1e10
    sigma = torch.tensor(sigma.ravel(), dtype=torch.float32)
    delta = torch.full((n_rays * m,), 1e-3)
    values = torch.tensor(rng.random((n_rays * m, 7)), dtype=torch.float32)
    blocks = torch.tensor(np.tile(np.repeat(np.arange(n_blocks), m // n_blocks), n_rays))
    order = torch.arange(n_blocks).repeat(n_rays, 1)
    c_ref, a_ref = _reference(sigma, delta, values, ray, n_rays)
    c, a = render_full(sigma, delta, values, ray, n_rays)
    _close(c, c_ref)
    _close(a, a_ref)
    ck, ak = render_blocks(sigma, delta, values, ray, blocks, n_rays, n_blocks)
    cb, ab = blend_blocks(ck, ak, order)
    _close(cb, c_ref)
    _close(ab, a_ref)
    # the running product that docs/design.md §4.1 rules out is much worse there
    alpha = alpha_from_density(sigma, delta).reshape(n_rays, m)
    t_prod = torch.cat([torch.ones(n_rays, 1), torch.cumprod(1 - alpha, 1)[:, :-1]], 1)
    c_prod = ((t_prod * alpha)[..., None] * values.reshape(n_rays, m, 7)).double().sum(1)
    err_prod = (c_prod - torch.tensor(c_ref)).abs()[2:].max().item()
    err_sum = (c.double() - torch.tensor(c_ref)).abs()[2:].max().item()
    assert err_prod > 1e-5 > ATOL > 10 * err_sum


def test_alpha_one_blocks_hide_what_is_behind():
    # ray 0: block 1 fully opaque (alpha == 1 exactly), block 2 behind it must contribute nothing
    sigma = torch.tensor([0.5, 1e10, 3.0, 3.0])
    delta = torch.tensor([0.1, 1.0, 0.1, 0.1])
    values = torch.tensor([[0.2], [0.7], [1.0], [1.0]])
    ray = torch.zeros(4, dtype=torch.long)
    blocks = torch.tensor([0, 1, 2, 2])
    s_ = sigma.clone().requires_grad_()
    ck, ak = render_blocks(s_, delta, values, ray, blocks, 1, 3)
    assert ak[0, 1] == 1.0
    c, a = blend_blocks(ck, ak, torch.tensor([[0, 1, 2]]))
    assert a[0] == 1.0
    want = (1 - np.exp(-0.05)) * 0.2 + np.exp(-0.05) * 0.7
    assert abs(c[0, 0].item() - want) < 1e-6
    c.sum().backward()
    assert torch.isfinite(s_.grad).all() and s_.grad[2:].abs().max() == 0


def test_split_block_runs_are_gathered():
    """A block whose samples on a ray are not consecutive still renders its samples alone."""
    sigma = torch.tensor([1.0, 2.0, 0.5, 1.5])
    delta = torch.tensor([0.5, 0.25, 1.0, 0.3])
    values = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    ray = torch.zeros(4, dtype=torch.long)
    blocks = torch.tensor([0, 1, 0, 1])
    ck, ak = render_blocks(sigma, delta, values, ray, blocks, 1, 2)
    for k, idx in ((0, [0, 2]), (1, [1, 3])):
        c, a = render_full(sigma[idx], delta[idx], values[idx], torch.zeros(2, dtype=torch.long), 1)
        assert torch.allclose(ck[0, k], c[0]) and torch.allclose(ak[0, k], a[0])


def test_order_padding_is_skipped():
    ck = torch.rand(2, 3, 4)
    ak = torch.rand(2, 3)
    c, a = blend_blocks(ck, ak, torch.tensor([[2, 0, -1], [1, -1, -1]]))
    assert torch.allclose(c[0], ck[0, 2] + (1 - ak[0, 2]) * ck[0, 0])
    assert torch.allclose(a[0], ak[0, 2] + (1 - ak[0, 2]) * ak[0, 0])
    assert torch.allclose(c[1], ck[1, 1]) and torch.allclose(a[1], ak[1, 1])


@pytest.mark.parametrize("kind", ["random", "along_face", "through_corners", "vertical"])
def test_grid_rays_with_boundary_samples(kind):
    """End to end: samples owned by half-open cells, blended in Manhattan order == full render.

    Rays start at the camera; sample points include exact boundary crossings (t where x or y
    equals a boundary), rays lying in a block face, and rays through grid corners.
    """
    rng = np.random.default_rng({"random": 0, "along_face": 1, "through_corners": 2, "vertical": 3}[kind])
    origin, cell, nx, ny = (-2.0, -1.0), (1.0, 0.5), 4, 5
    cam = np.array([-0.5, 0.25, 3.0]) if kind != "along_face" else np.array([-1.0, 0.1, 3.0])
    n_rays = 24
    dirs = rng.normal(size=(n_rays, 3))
    if kind == "along_face":
        dirs[:, 0] = 0.0  # stays in the plane x = -1 (a block face)
    if kind == "through_corners":
        cam = np.array([-1.0, 0.0, 3.0])
        dirs[:, :2] = np.array(cell) * rng.choice([-1, 1], (n_rays, 2))
    if kind == "vertical":
        dirs[:, :2] = 0.0
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ts_all, rays = [], []
    for r in range(n_rays):
        t = np.sort(rng.uniform(0, 6, 40))
        d = dirs[r]
        for a in range(2):  # exact boundary crossings
            if d[a] != 0:
                b = np.arange(-3, 8)
                tb = ((origin[a] + b * cell[a]) - cam[a]) / d[a]
                t = np.sort(np.concatenate([t, tb[(tb > 0) & (tb < 6)]]))
        ts_all.append(t)
        rays.append(np.full(len(t), r))
    ray = torch.tensor(np.concatenate(rays))
    t = np.concatenate(ts_all)
    pts = cam[None] + t[:, None] * dirs[ray.numpy()]
    i, j = cell_of(pts[:, 0], pts[:, 1], origin, cell, nx, ny)
    blocks = torch.tensor(i * ny + j)
    go = grid_order(cam, origin, cell, nx, ny)
    order = torch.tensor(go[:, 0] * ny + go[:, 1]).repeat(n_rays, 1)
    s = len(t)
    sigma = torch.tensor(rng.choice([0.0, 0.7, 5.0, 1e10], s, p=[0.3, 0.4, 0.25, 0.05]), dtype=torch.float32)
    delta = torch.tensor(np.where(rng.random(s) < 0.2, 1e-12, 0.15), dtype=torch.float32)
    values = torch.tensor(rng.random((s, 7)), dtype=torch.float32)
    c_full, a_full = render_full(sigma, delta, values, ray, n_rays)
    ck, ak = render_blocks(sigma, delta, values, ray, blocks, n_rays, nx * ny)
    c, a = blend_blocks(ck, ak, order)
    _close(c, c_full)
    _close(a, a_full)
    c_ref, a_ref = _reference(sigma, delta, values, ray, n_rays)
    _close(c, c_ref)
