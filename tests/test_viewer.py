"""The WebGL2 viewer in headless Chromium (SwiftShader) against the Python reference renderer.

A small analytic city (bench/viewer_scene.py: 4 x 4 level-0 blocks under 2 x 2 level-1 blocks, baked
by workers.bake, manifest valid against workers/schemas/manifest.schema.json) is served by
orchestrator.serve; the viewer renders fixed cameras (deterministic: no jitter, no progressive
averaging) and citymath.baked_render renders the same draw list. Also: the viewer's level-of-detail
cut and visibility order against the Python rules, per-block MLPs, determinism, and a scripted
fly-through under a memory budget.
"""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from workers.viewer_check import CHROME_ARGS, chromium_path

CHROMIUM = chromium_path()
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

pytestmark = [pytest.mark.browser, pytest.mark.slow]
if not os.path.exists(CHROMIUM) and not os.environ.get("CI"):  # CI installs it: never skip there
    pytest.skip(f"{CHROMIUM} not found: the browser tests need Debian's chromium", allow_module_level=True)
import playwright.sync_api as playwright_sync  # noqa: E402

from bench import viewer_scene as vs  # noqa: E402
from citymath import baked_render as br  # noqa: E402
from citymath.geometry import visibility_order  # noqa: E402
from citymath.metrics import psnr_np  # noqa: E402

W, H = 64, 48
K = vs.intrinsics(W, H, 50.0)
CAMERAS = {  # name: (eye, target); levels the LOD rule must pick
    "overview": ((7.0, -7.0, 5.5), (0.0, 0.0, 0.2)),        # level 1 only
    "mixed": ((-4.5, -4.5, 1.2), (1.0, 1.0, 0.0)),          # level 0 near, level 1 far
    "street": ((0.3, -1.0, 0.5), (0.6, 1.5, 0.4)),          # level 0 only
    "shaft": ((1.2, -1.6, 1.3), (vs.PIT[0], vs.PIT[1], 0.0)),  # level 0, down the shaft to the floor
}
PSNR_MIN = 35.0


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("viewer_scene")
    vs.build_scene(root)
    torch.set_num_threads(n)
    return root


@pytest.fixture(scope="module")
def server(scene):
    from orchestrator.serve import serve

    srv = serve(scene, "127.0.0.1", 0)
    yield srv
    srv.shutdown()
    srv.server_close()


@pytest.fixture(scope="module")
def browser():
    with playwright_sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROME_ARGS)
        yield b
        b.close()


def open_viewer(browser, server, manifest="manifest.json", query=""):
    page = browser.new_page(viewport={"width": 160, "height": 120})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server.url}/viewer/index.html?manifest=/scene/{manifest}&static=1&deterministic=1"
              f"&w={W}&h={H}&hud=0{query}")
    info = page.evaluate("window.cityweb.ready")
    assert not errors, errors
    return page, info


def render(page, c2w, k=K):
    st = page.evaluate("([p, k]) => { window.cityweb.setCamera(p, k); return window.cityweb.renderOnce(); }",
                       [np.asarray(c2w).tolist(), k])
    px = page.evaluate("() => window.cityweb.readPixels()")
    img = np.asarray(px["data"], dtype=np.float32).reshape(px["height"], px["width"], 4)[..., :3]
    return st, img


@pytest.fixture(scope="module")
def shared_page(browser, server):
    page, info = open_viewer(browser, server)
    yield page, info
    page.close()


def test_viewer_reports_float_targets_and_manifest(shared_page):
    page, info = shared_page
    assert info["accumFormat"] in ("RGBA32F", "RGBA16F")
    ext = page.evaluate("() => !!document.createElement('canvas').getContext('webgl2')"
                        ".getExtension('EXT_color_buffer_float')")
    assert ext, "EXT_color_buffer_float is not available in this Chromium"
    assert info["blocks"] == 20 and info["levels"] == [0, 1]
    assert info["mlpMode"] == "shared" and info["mlp"] == [34, 16, 16, 3]
    assert info["render"]["near"] == 0.05


@pytest.mark.parametrize("name", list(CAMERAS))
def test_render_matches_reference(shared_page, scene, name):
    page, _ = shared_page
    eye, target = CAMERAS[name]
    c2w = vs.look_at(eye, target)
    st, img = render(page, c2w)
    assert st["complete"], st
    ids = [d["id"] for d in st["drawn"]]
    man = json.loads((scene / "manifest.json").read_text())
    # the LOD cut is the reference rule's (citymath.baked_render.lod_cut), minus frustum-culled blocks
    cut = {man["blocks"][i]["id"] for i in br.lod_cut(man["blocks"], man["levels"], np.asarray(eye))}
    assert set(st["cut"]) == cut
    assert set(ids) <= cut
    levels = {d["level"] for d in st["drawn"]}
    assert levels == {"overview": {1}, "mixed": {0, 1}, "street": {0}, "shaft": {0}}[name]
    # the draw order is the exact visibility order of the owned rectangles
    by = {b["id"]: b for b in man["blocks"]}
    rects = [[(-math.inf if v is None else v) if i % 2 == 0 else (math.inf if v is None else v)
              for i, v in enumerate(by[b]["owned"])] for b in ids]
    order = visibility_order(np.asarray(eye[:2]), rects).tolist()
    assert order == list(range(len(ids))), (ids, order)
    ref = vs.reference_render(scene, ids, K, c2w)
    if name == "shaft":  # rays down the shaft end on a floor (rule 7b): it shows, and the browser draws it
        assert (ref["alpha_fields"] < 0.5).sum() >= 10 and (ref["alpha"] == 1.0).all()
    p = psnr_np(img, ref["rgb"])
    print(f"\n[viewer] {name}: {len(ids)} blocks drawn (levels {sorted(levels)}), PSNR {p:.1f} dB vs reference")
    assert p >= PSNR_MIN, f"{name}: PSNR {p:.2f} dB < {PSNR_MIN}"
    assert np.isfinite(img).all()


def test_per_block_mlps_match_reference(browser, server, scene):
    page, info = open_viewer(browser, server, "manifest_per_block.json")
    try:
        assert info["mlpMode"] == "per_block"
        eye, target = CAMERAS["mixed"]
        c2w = vs.look_at(eye, target)
        st, img = render(page, c2w)
        ids = [d["id"] for d in st["drawn"]]
        ref = vs.reference_render(scene, ids, K, c2w, "manifest_per_block.json")
        p = psnr_np(img, ref["rgb"])
        print(f"\n[viewer] per-block MLPs, mixed: PSNR {p:.1f} dB")
        assert p >= PSNR_MIN
    finally:
        page.close()


def test_render_is_deterministic_and_level_colours_change_it(shared_page):
    page, _ = shared_page
    c2w = vs.look_at(*CAMERAS["mixed"])
    _, a = render(page, c2w)
    _, b = render(page, c2w)
    assert np.array_equal(a, b)
    page.evaluate("window.cityweb.setLevelColors(true)")
    st, c = render(page, c2w)
    page.evaluate("window.cityweb.setLevelColors(false)")
    assert st["levelColors"] and np.abs(c - a).mean() > 0.01


def test_js_visibility_order_matches_python(shared_page):
    page, _ = shared_page
    rng = np.random.default_rng(3)
    cases = []
    for _ in range(30):  # random quadtree-like cuts of [-4, 4]^2 with unbounded outer ring
        rects = [[-8.0, 0.0, -8.0, 0.0], [0.0, 8.0, -8.0, 0.0], [-8.0, 0.0, 0.0, 8.0]]
        for x0 in (0.0, 4.0):
            for y0 in (0.0, 4.0):
                rects.append([x0, x0 + 4.0, y0, y0 + 4.0])
        k = int(rng.integers(0, len(rects)))
        x0, x1, y0, y1 = rects.pop(k)
        mx, my = (x0 + x1) / 2, (y0 + y1) / 2
        rects += [[x0, mx, y0, my], [mx, x1, y0, my], [x0, mx, my, y1], [mx, x1, my, y1]]
        rects = [[-math.inf if v == -8.0 else math.inf if v == 8.0 else v for v in r] for r in rects]
        cam = rng.uniform(-9, 9, 2).tolist()
        if rng.random() < 0.2:
            cam[0] = float(rng.choice([0.0, 4.0, mx]))  # on a split line
        cases.append((cam, rects))
    js = page.evaluate("""async (cases) => {
        const m = await import('/viewer/order.js');
        const fix = (r) => r.map((v) => v === null ? NaN : v);
        return cases.map(([c, rs]) => m.visibilityOrder(c, rs.map((r) => r.map((v) => v === 'inf' ? Infinity : v === '-inf' ? -Infinity : v))));
    }""", [(c, [[("inf" if v == math.inf else "-inf" if v == -math.inf else v) for v in r] for r in rs]) for c, rs in cases])
    for (cam, rects), got in zip(cases, js):
        assert got == visibility_order(np.asarray(cam), rects).tolist()


def test_fly_through_stays_within_budget(browser, server, scene):
    man = json.loads((scene / "manifest.json").read_text())
    vram = {b["id"]: b["vram_bytes"] for b in man["blocks"]}
    disk = {b["id"]: b["bytes"] for b in man["blocks"]}
    l0_bytes = sum(v for k, v in disk.items() if k.startswith("L0_"))
    budget = int(5.5 * max(vram.values()))
    page, _ = open_viewer(browser, server, query=f"&budget={budget}")
    try:
        # close-up first, on a fresh cache: what does it cost?
        st, _ = render(page, vs.look_at((-3.0, -3.2, 1.5), (-2.95, -2.9, 0.0)))
        closeup = st["bytesFetched"]
        assert st["complete"] and st["levelsDrawn"].get("0", 0) >= 1
        # then a path: up and out, across the district low, and back
        path = [((-3.0, -3.0, 3.0 + 0.8 * i), (-1.0 + 0.3 * i, -1.0 + 0.3 * i, 0.0)) for i in range(4)]
        path += [((-4.0 + 1.1 * i, -1.0 + 0.15 * i, 1.3), (-2.0 + 1.1 * i, 1.5, 0.2)) for i in range(8)]
        path += [((4.5, 3.0 + 0.5 * i, 1.5 + 0.8 * i), (2.0, 2.0, 0.0)) for i in range(4)]
        path += [((6.5, -6.5, 5.0), (0.0, 0.0, 0.2))]
        log = []
        for eye, target in path:
            st, img = render(page, vs.look_at(eye, target))
            log.append(st)
            assert st["residentBytes"] <= budget, st
            assert st["peakResidentBytes"] <= budget, st
            assert st["loadFailures"] == 0, st["errors"]
            assert np.isfinite(img).all()
        final = log[-1]
        print(f"\n[viewer] fly-through: budget {budget} B, close-up fetched {closeup} B of {l0_bytes} B for all "
              f"level-0 blocks; path fetched {final['bytesFetched']} B, {final['blocksLoaded']} loads, "
              f"{final['blocksEvicted']} evictions, peak {final['peakResidentBytes']} B / "
              f"{final['peakResidentBlocks']} blocks")
        assert closeup < 0.35 * l0_bytes  # a quarter of the finest level (and 1/8 of the levels' total)
        assert final["blocksEvicted"] > 0  # the budget forced the LRU to work
        assert max(s["residentBlocks"] for s in log) <= budget // min(vram.values())
    finally:
        page.close()


def test_orbit_and_fly_controls(shared_page):
    page, _ = shared_page
    r = page.evaluate("""async () => {
        const { Controls } = await import('/viewer/controls.js');
        const el = document.createElement('div');
        document.body.appendChild(el);
        el.setPointerCapture = () => {};
        let changes = 0;
        const c = new Controls(el, () => { changes++; });
        c.set([10, 0, 5], [0, 0, 0]);
        const v0 = c.view();
        const ev = (type, x, y, button = 0) => el.dispatchEvent(new PointerEvent(type, { clientX: x, clientY: y, button, pointerId: 1 }));
        ev('pointerdown', 100, 100); ev('pointermove', 160, 90); ev('pointerup', 160, 90);
        const v1 = c.view();                      // orbit: same target and radius, new eye
        el.dispatchEvent(new WheelEvent('wheel', { deltaY: 100 }));
        const r1 = c.radius;
        c.setMode('fly');
        const e0 = c.view().eye;
        c.keys.add('w');
        const moved = c.update(0.5);
        const e1 = c.view().eye;
        c.keys.clear();
        return { v0, v1, r0: 10 * Math.hypot(1, 0.5), r1, e0, e1, moved, changes, mode: c.mode };
    }""")
    dist = lambda a, b: math.dist(a, b)  # noqa: E731
    assert dist(r["v1"]["target"], [0, 0, 0]) < 1e-9 and dist(r["v0"]["eye"], r["v1"]["eye"]) > 0.1
    assert abs(dist(r["v1"]["eye"], [0, 0, 0]) - r["r0"]) < 1e-6
    assert r["r1"] > r["r0"]                       # wheel down zooms out
    assert r["mode"] == "fly" and r["moved"] and dist(r["e0"], r["e1"]) > 0.1
    assert r["changes"] >= 3


def test_block_cache_lru_and_budget(shared_page):
    """BlockCache with fake loads: in-flight reservations count, LRU eviction outside the kept set,
    exact sizes re-reserved before upload, budget refusals retried later, never above budget."""
    page, _ = shared_page
    r = page.evaluate("""async () => {
        const { BlockCache } = await import('/viewer/blocks.js');
        const freed = [], peaks = [];
        let cache;
        const load = async (b, reserve) => {
            await new Promise((res) => setTimeout(res, 5));
            reserve(b.exact, 10);                 // exact bytes known after decoding
            peaks.push(cache.residentBytes);
            return { gpu: { id: b.id }, bytes: b.exact };
        };
        cache = new BlockCache({ budget: 100, load, free: (g) => freed.push(g.id), maxInFlight: 2 });
        const B = (id, vram, exact = vram) => ({ id, vram, exact });
        const a = B('a', 40), b = B('b', 40), c = B('c', 40), d = B('d', 30, 50), big = B('big', 150);
        cache.request([a, b, c]);                 // c waits: 2 in flight max
        const inflight = cache.inFlight, reserved = cache.residentBytes;
        await cache.idle();
        cache.request([a, b, c]);                 // c: a, b are kept -> refused (no room)
        await cache.idle();
        const afterC = cache.entries.has('c');
        cache.touch('a');
        cache.request([c], new Set(['c']));       // evicts the least recently used: b
        await cache.idle();
        cache.request([big]);                     // larger than the budget: refused
        cache.request([d], new Set(['d']));       // reserves 30, then needs 50: evicts more
        await cache.idle();
        return { inflight, reserved, afterC, freed, resident: [...cache.entries.keys()].sort(),
                 bytes: cache.residentBytes, peak: cache.counters.peakResidentBytes, peaks,
                 refused: cache.counters.refusedOverBudget, fetched: cache.counters.bytesFetched,
                 failures: cache.counters.loadFailures };
    }""")
    assert r["inflight"] == 2 and r["reserved"] == 80
    assert not r["afterC"]
    assert r["freed"][0] == "b"
    assert r["bytes"] <= 100 and r["peak"] <= 100 and max(r["peaks"]) <= 100
    assert "d" in r["resident"] and "big" not in r["resident"]
    assert r["refused"] >= 2 and r["failures"] == 0


def test_viewer_check_stage_records_and_gates(scene, tmp_path):
    """workers.viewer_check on the analytic city: the comparison is recorded (images, JSON,
    screenshots, the far camera past the handover), and a view below psnr_min fails the stage."""
    from workers import viewer_check as vc

    man = json.loads((scene / "manifest.json").read_text())
    like = vc.View("v", vs.look_at((4.0, -4.0, 2.0), (0.0, 0.0, 0.0)), 64, 48, **{k: v for k, v in K.items()
                                                                                  if k in ("fx", "fy", "cx", "cy")})
    far = vc.far_view(man, like, 64, 48)
    cut = br.lod_cut(man["blocks"], man["levels"], far.c2w[:, 3])
    assert {man["blocks"][i]["level"] for i in cut} == {1}  # beyond the handover: the coarse level only

    # the stage's own CLI, in a process of its own (this one already drives a Playwright browser)
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "workers.viewer_check", str(tmp_path / "out"), "--site", str(scene),
                           "--set", "views=1", "--set", "scale=0.25", "--set", "psnr_min=300",
                           "--set", "screenshot_size=[120, 90]"], capture_output=True, text=True, timeout=600,
                          cwd=ROOT)
    assert proc.returncode == 1 and "psnr_min 300" in proc.stderr.strip().splitlines()[-1]  # none matches to 300 dB
    rows = json.loads((tmp_path / "out" / "browser_vs_reference.json").read_text())["views"]
    assert len(rows) == 1 and rows[0]["psnr"] >= PSNR_MIN and rows[0]["cut_matches"]
    assert (tmp_path / "out" / "views" / f"{rows[0]['view']}_browser.png").is_file()
    assert sorted(p.name for p in (tmp_path / "out" / "screenshots").iterdir()) == ["blocks.png", "far.png",
                                                                                      "view.png"]


def test_a_browser_that_does_not_start_is_retried(tmp_path, monkeypatch):
    """Chromium failing to start is an accident of the machine: an OSError, which the driver's
    failure policy retries (a view below psnr_min is not: CheckFailed)."""
    from orchestrator.dag import should_retry
    from workers import viewer_check as vc

    broken = tmp_path / "chromium"
    broken.write_text("#!/bin/sh\nexit 1\n")
    broken.chmod(0o755)
    monkeypatch.setenv("CITYWEB_CHROMIUM", str(broken))
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1) as pool, pytest.raises(ConnectionError, match="did not start") as e:
        # a thread of its own: this module's browser fixture holds Playwright's loop in this one
        pool.submit(vc.Browser, "http://127.0.0.1:9", 64, 48).result()
    assert should_retry(e.value, attempts=1, max_retries=2)
    assert not should_retry(vc.CheckFailed("view v: 20 dB < psnr_min 35"), attempts=1, max_retries=2)
    # a node without Chromium: a machine error (retried elsewhere), never bad input (a rollback)
    monkeypatch.setenv("CITYWEB_CHROMIUM", str(tmp_path / "absent"))
    with pytest.raises(FileNotFoundError, match=r"absent not found .* on ") as e:
        vc.run(vc.Recipe(), {"site": tmp_path, "viewer": ROOT / "viewer"}, tmp_path / "out")
    assert should_retry(e.value, attempts=1, max_retries=2)


def test_hud_shows_the_time_until_the_gpu_is_done(browser, server):
    """The animation loop's HUD: frames per second from the time until a frame is done (a 1-pixel
    readback every 30 frames here, timer_query=0), the CPU's submit time apart and labelled; under
    SwiftShader the frame takes longer than its submission."""
    page = browser.new_page(viewport={"width": 160, "height": 120})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server.url}/viewer/index.html?manifest=/scene/manifest.json&w={W}&h={H}&timer_query=0")
    page.evaluate("window.cityweb.ready")
    page.wait_for_function("() => / fps \\(/.test(document.querySelector('#hud .stats').textContent)",
                           timeout=120_000)
    text = page.evaluate("() => document.querySelector('#hud .stats').textContent")
    st = page.evaluate("() => window.cityweb.stats()")
    page.close()
    assert not errors, errors
    first = text.splitlines()[0]
    assert "until the GPU is done; readback every 30 frames" in first, text
    assert "to submit" in text.splitlines()[1], text
    assert st["frameTimeMethod"] == "readback every 30 frames"
    assert st["frameMs"] > st["submitMs"] > 0
    assert abs(st["fps"] - 1000 / st["frameMs"]) < 1e-6
