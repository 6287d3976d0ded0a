"""Hash encoding: the C++ fast path against the plain-torch reference, exactness at grid
vertices, gradients, level masking, the build (cache, concurrency, fallback), CUDA."""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from citymath import hashgrid as hg

ROOT = Path(__file__).resolve().parents[1]

needs_ext = pytest.mark.skipif(
    not hg.load_extension(), reason=f"C++ kernel unavailable: {hg._ext_state.get('error')}"
)
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@pytest.fixture(params=["simd", "scalar"])
def code_path(request):
    """Run a fast-path test through the AVX2 code and through the scalar code."""
    if not hg.load_extension():
        pytest.skip("no C++ kernel")
    ops = torch.ops.cityweb_hashgrid
    if request.param == "simd" and ops.info() != "avx2":
        pytest.skip(f"no AVX2 path here: {ops.info()}")
    prev = ops.set_simd(request.param == "simd")
    yield request.param
    ops.set_simd(prev)


def table_for(n_levels, size, n_feat, dtype=torch.float32, seed=0):
    """Values of order 1 (not 1e-4) so that differences are visible."""
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n_levels, size, n_feat, generator=g, dtype=dtype)


def vertex_index(v, res, dim, size, dense):
    """The documented index of integer vertex v (python ints: independent of torch)."""
    if dense:
        return sum(int(v[d]) * (res + 1) ** d for d in range(dim))
    h = 0
    for d in range(dim):
        h ^= int(v[d]) * hg.PRIMES[d]
    return (h % 2**32) % size


def points(n, dim, seed=0, dtype=torch.float32):
    """Random points plus the awkward ones: corners and faces of the cube, just inside."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, dim, generator=g, dtype=torch.float64)
    special = torch.tensor([0.0, 1.0, 0.5, 1e-7, 1 - 1e-7, 0.25, 0.75], dtype=torch.float64)
    idx = torch.randint(0, len(special), (n // 4, dim), generator=g)
    x[: n // 4] = special[idx]
    if n >= 2:
        x[-2:] = torch.tensor([[0.0] * dim, [1.0] * dim], dtype=torch.float64)
    return x.to(dtype)


# configurations: (dim, n_levels, log2 size, base, max) with both dense and hashed levels
CONFIGS = [
    (3, 16, 19, 16, 2048),  # the default: 5 dense + 11 hashed
    (3, 6, 12, 4, 64),
    (2, 8, 12, 8, 512),  # triplane-style 2-D grid
    (2, 16, 19, 16, 2048),
]

# the same with 2^17 tables (4 dense + 12 hashed levels in 3-D) to keep the tests quick
BWD_CONFIGS = [(d, l, min(s, 17), b, m) for d, l, s, b, m in CONFIGS]


def grid(dim, n_levels, log2, base, maxr, n_feat=2, impl="auto", seed=0):
    torch.manual_seed(seed)
    return hg.HashGrid(
        n_levels=n_levels, n_features=n_feat, log2_hashmap_size=log2, base_resolution=base,
        max_resolution=maxr, dim=dim, impl=impl,
    )


# ------------------------------------------------------------------------------ layout


def test_resolutions_geometric_floor():
    r = hg.level_resolutions(16, 16, 2048)
    assert r[0] == 16 and r[-1] == 2048 and len(r) == 16
    b = math.exp((math.log(2048) - math.log(16)) / 15)
    assert all(r[l] == math.floor(16 * b**l + 1e-6) for l in range(16))
    assert all(a < c for a, c in zip(r, r[1:]))
    assert hg.level_resolutions(5, 16, 256) == (16, 32, 64, 128, 256)
    assert hg.level_resolutions(1, 8, 8) == (8,)
    with pytest.raises(ValueError):
        hg.level_resolutions(4, 32, 16)


def test_dense_where_the_grid_fits():
    g = hg.HashGrid()
    assert g.table.shape == (16, 2**19, 2)
    assert g.dense == tuple((r + 1) ** 3 <= 2**19 for r in g.resolutions)
    assert sum(g.dense) == 5 and g.dense[:5] == (True,) * 5
    g2 = hg.HashGrid(dim=2)
    assert sum(g2.dense) == 12  # (res+1)^2 <= 2^19 up to res = 723: 16 .. 560
    assert g.output_dim == 32


def test_init_uniform_small():
    g = hg.HashGrid(log2_hashmap_size=14)
    t = g.table.detach()
    assert t.dtype == torch.float32
    assert t.abs().max() <= 1e-4 and t.std() > 1e-5


def test_bad_arguments():
    with pytest.raises(ValueError):
        hg.HashGrid(dim=4)
    with pytest.raises(ValueError):
        hg.HashGrid(impl="cuda-magic")
    g = hg.HashGrid(log2_hashmap_size=10, n_levels=4, max_resolution=64)
    with pytest.raises(ValueError):
        g(torch.rand(4, 2))
    with pytest.raises(ValueError):
        g.set_active_levels(5)
    with pytest.raises(ValueError):
        g(torch.rand(4, 3), level_mask=[True, False])


# ------------------------------------------------------------------------------ exactness


@pytest.mark.parametrize("impl", ["reference", "fast"])
@pytest.mark.parametrize("dim", [2, 3])
def test_exact_at_vertices_power_of_two(impl, dim):
    """Resolutions 16..256 (powers of two): x = v / res is exact in float32, so each level's
    feature must equal its table row bit for bit, dense (coarse) and hashed (fine) levels."""
    if impl == "fast" and not hg.load_extension():
        pytest.skip("no C++ kernel")
    log2 = 13
    res = hg.level_resolutions(5, 16, 256)
    size = 2**log2
    dense = hg.dense_levels(res, dim, size)
    assert any(dense) and not all(dense)
    table = table_for(5, size, 3)
    g = torch.Generator().manual_seed(3)
    for l, r in enumerate(res):
        v = torch.randint(0, r + 1, (200, dim), generator=g)
        v[0] = 0
        v[1] = r  # x = 0 and x = 1 exactly
        x = (v.double() / r).float()
        out = hg.hash_encode(x, table, res, dense, impl=impl)[:, l * 3 : (l + 1) * 3]
        want = torch.stack(
            [table[l, vertex_index(vi, r, dim, size, dense[l])] for vi in v.tolist()]
        )
        assert torch.equal(out, want), (l, r, dense[l])


@pytest.mark.parametrize("impl", ["reference", "fast"])
@pytest.mark.parametrize("dim,n_levels,log2,base,maxr", CONFIGS)
def test_near_exact_at_vertices_any_resolution(impl, dim, n_levels, log2, base, maxr):
    """For other resolutions float32(v / res) * res is within an ulp of v: the feature is the
    vertex's row up to that rounding; x = 0 and x = 1 are exact."""
    if impl == "fast" and not hg.load_extension():
        pytest.skip("no C++ kernel")
    res = hg.level_resolutions(n_levels, base, maxr)
    size = 2**log2
    dense = hg.dense_levels(res, dim, size)
    table = table_for(n_levels, size, 2)
    g = torch.Generator().manual_seed(4)
    for l in range(0, n_levels, 3):
        r = res[l]
        v = torch.randint(0, r + 1, (100, dim), generator=g)
        v[0], v[1] = 0, r
        x = (v.double() / r).float()
        out = hg.hash_encode(x, table, res, dense, impl=impl)[:, l * 2 : (l + 1) * 2]
        want = torch.stack(
            [table[l, vertex_index(vi, r, dim, size, dense[l])] for vi in v.tolist()]
        )
        tol = 4 * r * 2**-24 * 8  # |dx*res| <= ~ulp(res) times the spread of 8 corner values
        assert (out - want).abs().max() <= tol, (l, r)
        assert torch.equal(out[:2], want[:2])


# ------------------------------------------------------------------------------ fast == reference


# n_feat 1, 2, 4, 8 take the SIMD code, 3 the generic scalar code; wide features only with the
# small tables, to keep memory and time down
FWD_CASES = [(*c, f) for c in CONFIGS for f in (1, 2, 3, 4, 8) if c[2] <= 16 or f <= 2]


@needs_ext
@pytest.mark.parametrize("dim,n_levels,log2,base,maxr,n_feat", FWD_CASES)
def test_fast_matches_reference_forward(dim, n_levels, log2, base, maxr, n_feat, code_path):
    res = hg.level_resolutions(n_levels, base, maxr)
    table = table_for(n_levels, 2**log2, n_feat)
    x = points(3000, dim)
    ref = hg.hash_encode_reference(x, table, res)
    fast = hg.hash_encode_fast(x, table, res)
    assert fast.shape == (3000, n_levels * n_feat) and fast.dtype == torch.float32
    torch.testing.assert_close(fast, ref, rtol=1e-6, atol=1e-6)
    assert torch.isfinite(fast).all()


@needs_ext
@pytest.mark.parametrize("dim,n_levels,log2,base,maxr", BWD_CONFIGS)
@pytest.mark.parametrize("n_feat", [2, 3])
def test_fast_matches_reference_backward(dim, n_levels, log2, base, maxr, n_feat, code_path):
    res = hg.level_resolutions(n_levels, base, maxr)
    t0 = table_for(n_levels, 2**log2, n_feat)
    x0 = points(3000, dim, seed=1)
    gout = torch.randn(3000, n_levels * n_feat, generator=torch.Generator().manual_seed(2))
    grads = {}
    for name, fn in (("ref", hg.hash_encode_reference), ("fast", hg.hash_encode_fast)):
        t = t0.clone().requires_grad_()
        x = x0.clone().requires_grad_()
        fn(x, t, res).backward(gout)
        grads[name] = (t.grad, x.grad)
    (tr, xr), (tf, xf) = grads["ref"], grads["fast"]
    torch.testing.assert_close(tf, tr, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(xf, xr, rtol=1e-4, atol=1e-3 * xr.abs().max().item())
    assert torch.isfinite(tf).all() and torch.isfinite(xf).all()


@needs_ext
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dim=st.sampled_from([2, 3]),
    n_levels=st.integers(1, 6),
    log2=st.integers(4, 12),
    base=st.integers(1, 16),
    growth=st.integers(1, 40),
    n_feat=st.sampled_from([1, 2, 4, 5]),
    n=st.integers(0, 300),
    seed=st.integers(0, 2**16),
    mask_bits=st.integers(0, 63),
)
def test_fast_matches_reference_property(dim, n_levels, log2, base, growth, n_feat, n, seed, mask_bits):
    res = hg.level_resolutions(n_levels, base, base * growth)
    mask = [bool((mask_bits >> l) & 1) or l == 0 for l in range(n_levels)]
    t = table_for(n_levels, 2**log2, n_feat, seed=seed).requires_grad_()
    x = points(n, dim, seed=seed)
    gout = torch.randn(n, n_levels * n_feat, generator=torch.Generator().manual_seed(seed))
    ref = hg.hash_encode_reference(x, t, res, level_mask=mask)
    (gr,) = torch.autograd.grad(ref, t, gout) if n else (torch.zeros_like(t),)
    fast = hg.hash_encode_fast(x, t, res, level_mask=mask)
    (gf,) = torch.autograd.grad(fast, t, gout) if n else (torch.zeros_like(t),)
    torch.testing.assert_close(fast, ref, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(gf, gr, rtol=1e-5, atol=1e-5)


@needs_ext
@pytest.mark.parametrize("dim,n_feat", [(3, 2), (2, 2), (3, 1), (3, 4), (2, 8)])
def test_fast_forward_bit_identical_to_reference(dim, n_feat, code_path):
    """Same float operations in the same order: the default grid agrees to the last bit."""
    g = grid(dim, 16, 19 if n_feat <= 2 else 15, 16, 2048, n_feat=n_feat, impl="fast")
    with torch.no_grad():
        g.table.normal_()
    x = points(20000 + 3, dim, seed=5)  # not a multiple of the SIMD batch: tails too
    assert torch.equal(g(x), hg.hash_encode_reference(x, g.table, g.resolutions, g.dense))


@needs_ext
def test_fast_outside_unit_cube_matches_reference():
    """Out-of-range points extrapolate the border cell the same way (and stay in bounds)."""
    res = hg.level_resolutions(6, 4, 64)
    t = table_for(6, 2**12, 2)
    x = torch.tensor([[-0.1, 0.5, 1.2], [2.0, -3.0, 0.0], [1.0001, 0.9999, -0.0]])
    torch.testing.assert_close(
        hg.hash_encode_fast(x, t, res), hg.hash_encode_reference(x, t, res), rtol=1e-6, atol=1e-6
    )


@needs_ext
def test_fast_nan_input_is_memory_safe():
    res = hg.level_resolutions(4, 4, 64)
    t = table_for(4, 2**10, 2)
    x = torch.tensor([[float("nan"), 0.5, 0.5], [float("inf"), -float("inf"), 0.5]])
    out = hg.hash_encode_fast(x, t, res)  # must not crash; values are meaningless
    assert out.shape == (2, 8)


# ------------------------------------------------------------------------------ gradcheck


def _tiny(dim):
    res = hg.level_resolutions(3, 2, 7)  # res 2, 3, 7
    size = 2**5  # dim 3: 27 dense, 64 and 512 hashed; dim 2: 9, 16 dense, 64 hashed
    t = table_for(3, size, 2, dtype=torch.float64).requires_grad_()
    g = torch.Generator().manual_seed(7)
    # keep points away from cell faces, where the x-derivative jumps
    x = (torch.rand(6, dim, generator=g, dtype=torch.float64) * 0.8 + 0.1)
    x = x.requires_grad_()
    return x, t, res


@pytest.mark.parametrize("dim", [2, 3])
def test_gradcheck_reference(dim):
    x, t, res = _tiny(dim)
    assert torch.autograd.gradcheck(lambda x, t: hg.hash_encode_reference(x, t, res), (x, t))


@needs_ext
@pytest.mark.parametrize("dim", [2, 3])
def test_gradcheck_fast(dim):
    x, t, res = _tiny(dim)
    assert torch.autograd.gradcheck(lambda x, t: hg.hash_encode_fast(x, t, res), (x, t))


@needs_ext
def test_gradcheck_fast_masked():
    x, t, res = _tiny(3)
    f = lambda x, t: hg.hash_encode_fast(x, t, res, level_mask=[True, False, True])  # noqa: E731
    assert torch.autograd.gradcheck(f, (x, t))


# ------------------------------------------------------------------------------ robustness


@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_no_nan_or_inf_default_grid(impl):
    if impl == "fast" and not hg.load_extension():
        pytest.skip("no C++ kernel")
    g = grid(3, 16, 19, 16, 2048, impl=impl)
    x = points(4096, 3, seed=9)
    x[:10] = torch.tensor([0.0, 1.0, 0.0]).expand(10, 3)
    x.requires_grad_()
    y = g(x)
    assert torch.isfinite(y).all()
    y.square().sum().backward()
    assert torch.isfinite(g.table.grad).all() and torch.isfinite(x.grad).all()


@needs_ext
def test_table_grad_only_touches_used_rows():
    """Dense levels write only their (res+1)^dim rows; the gradient of a single point hits at
    most 2^dim rows per level with weights summing to one."""
    g = grid(3, 16, 19, 16, 2048, impl="fast")
    x = torch.tensor([[0.3, 0.6, 0.9]])
    g(x).sum().backward()
    gt = g.table.grad
    for l, (r, d) in enumerate(zip(g.resolutions, g.dense)):
        nz = gt[l].abs().sum(1).nonzero().flatten()
        assert 1 <= len(nz) <= 8
        if d:
            assert nz.max() < (r + 1) ** 3
        torch.testing.assert_close(gt[l].sum(0), torch.tensor([1.0, 1.0]))


# ------------------------------------------------------------------------------ level masking


@pytest.mark.parametrize("impl", ["reference", "fast"])
def test_set_active_levels(impl):
    if impl == "fast" and not hg.load_extension():
        pytest.skip("no C++ kernel")
    g = grid(3, 8, 14, 8, 512, n_feat=2, impl=impl)
    with torch.no_grad():
        g.table.normal_()
    x = points(500, 3)
    full = g(x)
    g.set_active_levels(3)
    part = g(x)
    assert torch.equal(part[:, :6], full[:, :6])
    assert (part[:, 6:] == 0).all()
    part.sum().backward()
    assert (g.table.grad[3:] == 0).all() and (g.table.grad[:3] != 0).any()
    g.set_active_levels(0)
    assert (g(x) == 0).all()
    g.set_active_levels(8)
    assert torch.equal(g(x), full)


@needs_ext
def test_level_mask_argument_fast_equals_reference():
    g = grid(2, 8, 12, 8, 512)
    with torch.no_grad():
        g.table.normal_()
    x = points(400, 2)
    mask = [True, False, True, True, False, False, True, False]
    y = g(x, level_mask=mask)
    ref = hg.hash_encode_reference(x, g.table, g.resolutions, g.dense, level_mask=mask)
    torch.testing.assert_close(y, ref, rtol=1e-6, atol=1e-6)
    for l, m in enumerate(mask):
        assert m or (y[:, 2 * l : 2 * l + 2] == 0).all()
    g.set_active_levels(4)  # combined with the mask: only levels 0, 2, 3 remain
    y2 = g(x, level_mask=torch.tensor(mask))
    assert (y2[:, 8:] == 0).all() and torch.equal(y2[:, :8], y[:, :8])


# ------------------------------------------------------------------------------ module, dtypes


@needs_ext
def test_kernel_reports_its_code_path():
    assert torch.ops.cityweb_hashgrid.info() in (
        "avx2", "scalar (no AVX2 on this CPU)", "scalar (built without SIMD)"
    )


@needs_ext
def test_module_auto_uses_fast_and_float64_works():
    g = grid(3, 4, 10, 4, 32).double()
    x = points(100, 3, dtype=torch.float64)
    y = g(x)
    assert y.dtype == torch.float64
    assert "FastHashEncode" in y.grad_fn.name()
    assert "FastHashEncode" not in grid(3, 4, 10, 4, 32, impl="reference")(x.float()).grad_fn.name()
    torch.testing.assert_close(y, hg.hash_encode_reference(x, g.table, g.resolutions))
    g32 = grid(3, 4, 10, 4, 32)
    assert g32(x).dtype == torch.float32  # x is cast to the table's dtype


def test_empty_batch():
    for impl in ("reference", "fast"):
        g = grid(3, 4, 10, 4, 32, impl=impl)
        y = g(torch.zeros(0, 3))
        assert y.shape == (0, 8)


def test_batched_torch_path_matches_reference_on_cpu():
    """The CUDA path (batched torch ops) checked here on the CPU."""
    for dim, n_levels, log2, base, maxr in CONFIGS[1:3]:
        res = hg.level_resolutions(n_levels, base, maxr)
        t = table_for(n_levels, 2**log2, 2).requires_grad_()
        x = points(500, dim)
        mask = [l % 3 != 1 for l in range(n_levels)]
        gout = torch.randn(500, n_levels * 2)
        for m in (None, mask):
            a = hg.hash_encode_batched(x, t, res, level_mask=m)
            (ga,) = torch.autograd.grad(a, t, gout)
            b = hg.hash_encode_reference(x, t, res, level_mask=m)
            (gb,) = torch.autograd.grad(b, t, gout)
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
            torch.testing.assert_close(ga, gb, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------ build


def test_fallback_to_reference_when_build_fails(monkeypatch, caplog, tmp_path):
    saved = dict(hg._ext_state)
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    monkeypatch.setattr(hg, "_build", lambda d: (_ for _ in ()).throw(RuntimeError("no compiler")))
    hg._ext_state.clear()
    try:
        with caplog.at_level(logging.WARNING, logger="citymath.hashgrid"):
            assert hg.load_extension() is False
        assert "falling back" in caplog.text and "no compiler" in caplog.text
        g = grid(3, 4, 10, 4, 32, impl="auto")
        x = points(50, 3)
        torch.testing.assert_close(g(x), hg.hash_encode_reference(x, g.table, g.resolutions))
        with pytest.raises(RuntimeError):
            hg.hash_encode_fast(x, g.table, g.resolutions)
    finally:
        hg._ext_state.clear()
        hg._ext_state.update(saved)


_CHILD = textwrap.dedent(
    """
    import sys, torch
    from citymath import hashgrid as hg
    ok = hg.load_extension()
    res = hg.level_resolutions(4, 4, 64)
    t = torch.randn(4, 2**10, 2, generator=torch.Generator().manual_seed(0))
    x = torch.rand(300, 3, generator=torch.Generator().manual_seed(1))
    same = ok and torch.equal(hg.hash_encode_fast(x, t, res), hg.hash_encode_reference(x, t, res))
    print("RESULT", ok, same, hg._ext_state.get("error"))
    """
)


def _spawn(tmp_path, **env):
    e = dict(os.environ, TORCH_EXTENSIONS_DIR=str(tmp_path), **env)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return subprocess.Popen(
        [sys.executable, "-c", _CHILD], env=e, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True,
    )


@pytest.mark.slow
def test_concurrent_first_builds_share_one_cache(tmp_path, monkeypatch):
    """Three processes build into an empty cache at once, with a stale torch lock file left by
    a 'crashed' builder: all load the kernel, one build is kept, later processes only load."""
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    build_dir = hg._build_dir()
    build_dir.mkdir(parents=True)
    (build_dir / "lock").write_text("")  # stale baton: would make torch's load() wait forever
    procs = [_spawn(tmp_path) for _ in range(3)]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out
        assert "RESULT True True" in out, out
    assert (build_dir / "built").exists()
    assert [p.name for p in tmp_path.iterdir()] == [build_dir.name]
    # a later process only loads: no compiler run (fast)
    p = _spawn(tmp_path, CXX="/nonexistent-compiler", PATH="/nonexistent")
    out = p.communicate(timeout=300)[0]
    assert "RESULT True True" in out, out


@pytest.mark.slow
def test_build_without_ninja(tmp_path):
    p = _spawn(tmp_path, CITYWEB_HASHGRID_BUILD="gxx")
    out = p.communicate(timeout=900)[0]
    assert p.returncode == 0 and "RESULT True True" in out, out
    (d,) = list(tmp_path.iterdir())
    assert (d / "cityweb_hashgrid.so").exists() and not (d / "build.ninja").exists()


# ------------------------------------------------------------------------------ CUDA


@pytest.mark.gpu
@cuda
@pytest.mark.parametrize("dim", [2, 3])
def test_cuda_matches_cpu_reference(dim):
    g = grid(dim, 16, 19, 16, 2048)
    with torch.no_grad():
        g.table.normal_()
    x = points(5000, dim)
    gout = torch.randn(5000, 32)
    ref = hg.hash_encode_reference(x, g.table, g.resolutions, g.dense)
    (gref,) = torch.autograd.grad(ref, g.table, gout)
    gc = g.cuda()
    for impl in ("auto", "fast", "reference"):
        gc.impl = impl
        y = gc(x.cuda())
        (gy,) = torch.autograd.grad(y, gc.table, gout.cuda())
        assert y.is_cuda and torch.isfinite(y).all()
        torch.testing.assert_close(y.cpu(), ref, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(gy.cpu(), gref, rtol=1e-4, atol=1e-4)


@pytest.mark.gpu
@cuda
def test_cuda_level_mask_and_vertices():
    g = grid(3, 5, 12, 16, 256).cuda()
    g.set_active_levels(2)
    x = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], device="cuda")
    y = g(x)
    assert (y[:, 4:] == 0).all()
    torch.testing.assert_close(y[0, :2], g.table[0, 0])
