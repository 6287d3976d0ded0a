"""Stage ``viewer_check``: the packaged scene in the WebGL2 viewer against the reference renderer.

Inputs: ``site`` (the ``package`` output: manifest.json and blocks/), ``viewer`` (the viewer folder
the site is served with; part of the key, so a viewer change reruns the check) and, optionally,
``scene`` (workers.ingest: the held-out cameras and their photos; without it the manifest's default
camera is the one view).

For each of the first ``views`` held-out cameras, at ``scale`` of the photo size: the scene and
the viewer are served on 127.0.0.1 for the check's duration (GET only, an ephemeral port),
headless Chromium (WebGL2 on SwiftShader, driven by Playwright) renders the camera
deterministically (no jitter, no progressive averaging) and reads back the float image; ``citymath.baked_render`` renders the blocks the viewer drew (its
level-of-detail cut minus frustum-culled blocks) with the manifest's rules. The check records the
PSNR of browser against reference and of both against the photo, whether the viewer's cut equals
the reference rule's (``citymath.baked_render.lod_cut``), the time of the first frame (fetching,
decoding and uploading the blocks included) and of a resident frame. Any view below ``psnr_min``
fails the stage: the browser does not draw what the bake means.

Output:

    browser_vs_reference.json   {"views": [{view, psnr, psnr_browser_vs_gt, psnr_reference_vs_gt,
                                 blocks, levels, cut_matches, width, height, first_s, frame_ms}],
                                 "chromium", "gl", "accum", "psnr_min", "screenshots": [paths]}
    views/<view>_{browser,reference}.png   the compared images (8-bit)
    screenshots/*.png           the viewer page (canvas and HUD) at ``screenshot_size``: ``view``
                                (the first held-out camera), ``blocks`` (the same with level
                                colouring) and, with two or more levels, ``far`` (from beyond the
                                first handover distance: the coarse level)

Chromium is Debian's (``/usr/bin/chromium``, or ``$CITYWEB_CHROMIUM``); ``available()`` says whether
this machine can run the check, and the plan leaves the stage out (``browser_check: auto``) or
refuses to start (``on``) when it cannot. A browser that does not start is an OSError (the driver
retries the task); a view below ``psnr_min`` is ``CheckFailed`` (not retried).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import http.server
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from workers.common import (BadInput, Checkpointer, add_recipe_args, check_inputs, cli_result, describe, doc,
                            empty_output, load_recipe, read_json, write_json)

STAGE = "viewer_check"
VERSION = 2  # 2: browser_vs_reference.json lists the screenshots
CHROME_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--no-first-run", "--disable-quic"]


class CheckFailed(RuntimeError):
    """The browser does not draw what the reference renderer draws (not retried: it is no accident)."""


def chromium_path() -> str:
    return os.environ.get("CITYWEB_CHROMIUM", "/usr/bin/chromium")


def available() -> tuple[bool, str]:
    """(True, '') when Chromium and Playwright are here, else (False, why)."""
    if not os.path.isfile(chromium_path()):
        return False, f"{chromium_path()} not found (apt-get install -y chromium)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return False, "Playwright for Python is not installed (pip install playwright)"
    return True, ""


@dataclass(frozen=True)
class Recipe:
    """Which views are compared and how large the screenshots are."""

    views: int = doc("held-out cameras compared (the first N of the capture's eval split)", 4)
    scale: float = doc("image scale of the compared renders (of the photo size)", 0.5)
    psnr_min: float = doc("the stage fails when browser vs reference is below this on any view, dB", 35.0)
    screenshot_size: tuple[int, int] = doc("width, height of the screenshots (0, 0: none)", (480, 360))

    def validate(self) -> None:
        if self.views < 1:
            raise BadInput(f"views: expected >= 1, got {self.views}")
        if not 0 < self.scale <= 1:
            raise BadInput(f"scale: expected in (0, 1], got {self.scale}")
        w, h = self.screenshot_size
        if w < 0 or h < 0 or (w == 0) != (h == 0):
            raise BadInput(f"screenshot_size: expected two positive sizes or 0, 0; got {[w, h]}")


# --------------------------------------------------------------------------- cameras


@dataclass(frozen=True)
class View:
    """A pinhole camera in the viewer's terms: OpenCV c2w (3x4, world z up) and intrinsics."""

    name: str
    c2w: np.ndarray
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    photo: Any = None  # workers.ingest.Camera when a photo exists

    def intrinsics(self) -> dict:
        return {"width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy}

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def resized(self, width: int, height: int) -> "View":
        """The same pose and vertical field of view on another canvas (centred principal point)."""
        f = self.fy * height / self.height
        return View(self.name, self.c2w, width, height, f, f, width / 2, height / 2)


def eval_views(scene_dir: Path | None, manifest: dict, n: int, scale: float) -> list[View]:
    """The first ``n`` held-out cameras of the capture at ``scale`` (or the manifest's default)."""
    if scene_dir is not None:
        from workers.ingest import Scene

        cams = [c for c in Scene.load(scene_dir).cameras if c.split == "eval"][:n]
        out = []
        for c in cams:
            w, h = c.scaled_size(scale)
            sx, sy = w / c.width, h / c.height
            out.append(View(Path(c.name).stem, np.asarray(c.c2w, np.float64), w, h, c.fx * sx, c.fy * sy,
                            c.cx * sx, c.cy * sy, photo=c))
        if out:
            return out
    d = manifest["default_camera"]
    w, h = max(1, round(d["width"] * scale)), max(1, round(d["height"] * scale))
    sx, sy = w / d["width"], h / d["height"]
    return [View(Path(d["name"]).stem, np.asarray(d["c2w"], np.float64), w, h, d["fx"] * sx, d["fy"] * sy,
                 d["cx"] * sx, d["cy"] * sy)]


def look_at(eye, target) -> np.ndarray:
    """OpenCV camera-to-world 3x4 (x right, y down, z forward) looking from ``eye`` at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    f = target - eye
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r) if np.linalg.norm(r) > 1e-9 else np.array([1.0, 0.0, 0.0])
    return np.concatenate([np.stack([r, np.cross(f, r), f], axis=1), eye[:, None]], axis=1)


def far_view(manifest: dict, like: View, width: int, height: int) -> View | None:
    """A camera beyond the first handover distance, framing the whole footprint (None: one level)."""
    lv = manifest["levels"]
    if len(lv) < 2 or lv[0]["handover_distance"] is None:
        return None
    x0, y0 = lv[0]["origin"]
    cx, cy = lv[0]["cell"]
    size = np.array([lv[0]["nx"] * cx, lv[0]["ny"] * cy])
    target = np.array([x0 + size[0] / 2, y0 + size[1] / 2, 0.0])
    d = like.c2w[:, 3] - target
    d /= np.linalg.norm(d)
    half = 0.6 * float(np.linalg.norm(size))  # half the footprint's diagonal, with a margin
    # lod_cut measures from the coarse block's box: stand beyond the handover distance from all of it
    dist = 1.05 * lv[0]["handover_distance"] + half + max(b["z_range"][1] for b in manifest["blocks"])
    f = 0.5 * height / (half / dist)
    return View("far", look_at(target + dist * d, target), width, height, f, f, width / 2, height / 2)


# --------------------------------------------------------------------------- browser


class Browser:
    """One headless Chromium page on the served site: ``draw`` renders a view and returns the viewer's
    frame stats, ``pixels`` reads the float image back."""

    def __init__(self, url: str, width: int, height: int, hud: bool = False, query: str = ""):
        from playwright.sync_api import Error as PlaywrightError, sync_playwright

        self._pw = sync_playwright().start()
        try:
            self.browser = self._pw.chromium.launch(executable_path=chromium_path(), headless=True,
                                                    args=CHROME_ARGS, timeout=180_000)
            self.page = self.browser.new_page(viewport={"width": max(width, 200) + 20,
                                                        "height": max(height, 150) + 20})
            self.page.set_default_timeout(300_000)  # SwiftShader on a loaded CPU is slow, not broken
            self.errors: list[str] = []
            self.page.on("pageerror", lambda e: self.errors.append(str(e)))
            self.page.goto(f"{url}/viewer/index.html?manifest=/scene/manifest.json&static=1&deterministic=1"
                           f"&w={width}&h={height}&hud={int(hud)}{query}")
            self.info = self.page.evaluate("window.cityweb.ready")
            self._raise_errors()
        except PlaywrightError as e:
            self.close()
            # a browser that does not start or load is an accident of the machine: an OSError, so the
            # driver's failure policy retries the task
            raise ConnectionError(f"viewer_check: Chromium did not start or load the viewer: {e}") from e
        except BaseException:
            self.close()
            raise

    def _raise_errors(self) -> None:
        if self.errors:
            raise RuntimeError(f"viewer page errors: {self.errors}")

    def gl(self) -> str:
        return self.page.evaluate("""() => {
            const gl = document.createElement('canvas').getContext('webgl2');
            const e = gl.getExtension('WEBGL_debug_renderer_info');
            return e ? gl.getParameter(e.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
        }""")

    def draw(self, view: View, level_colors: bool = False) -> dict:
        self.page.evaluate(f"window.cityweb.setLevelColors({'true' if level_colors else 'false'})")
        st = self.page.evaluate("([p, k]) => { window.cityweb.setCamera(p, k); return window.cityweb.renderOnce(); }",
                                [view.c2w.tolist(), view.intrinsics()])
        self._raise_errors()
        return st

    def pixels(self) -> np.ndarray:
        px = self.page.evaluate("() => window.cityweb.readPixels()")
        return np.asarray(px["data"], dtype=np.float32).reshape(px["height"], px["width"], 4)[..., :3]

    def benchmark(self, n: int = 3) -> dict:
        """``n`` timed frames of the current view: meanMs, medianMs, minMs, maxMs."""
        return self.page.evaluate("(n) => window.cityweb.benchmark(n)", n)

    def screenshots(self, shots: list[tuple[Path, View, bool]]) -> list[Path]:
        """The page (canvas and HUD) as PNG for each (path, view, level colours); the page is resized
        to the views' canvas (all of one size)."""
        w, h = shots[0][1].width, shots[0][1].height
        self.page.set_viewport_size({"width": w, "height": h})
        for path, view, colors in shots:
            self.draw(view, level_colors=colors)
            self.page.evaluate("window.cityweb.renderOnce()")  # the HUD shows this frame's time
            self.page.screenshot(path=str(path), timeout=300_000)
        return [path for path, _, _ in shots]

    def close(self) -> None:
        try:
            if getattr(self, "browser", None) is not None:
                with contextlib.suppress(Exception):  # a crashed browser cannot be closed, only left
                    self.browser.close()
        finally:
            self._pw.stop()


@contextlib.contextmanager
def site_server(site: Path, viewer: Path):
    """``/scene/`` and ``/viewer/`` over HTTP on 127.0.0.1 (the layout ``orchestrator.serve`` gives
    a user), GET only, nothing outside the two folders (symlinks out of them included); yields the
    base URL."""
    tops = (Path(site).resolve(), Path(viewer).resolve())
    with tempfile.TemporaryDirectory(prefix="cityweb-check-") as root:
        os.symlink(tops[0], Path(root) / "scene")
        os.symlink(tops[1], Path(root) / "viewer")

        class Quiet(http.server.SimpleHTTPRequestHandler):
            def translate_path(self, path):
                p = Path(super().translate_path(path)).resolve()
                inside = any(p == t or t in p.parents for t in tops)
                return str(p) if inside else str(Path(root) / "missing")

            def log_message(self, *args):
                pass

        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=root))
        threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        try:
            yield f"http://127.0.0.1:{srv.server_address[1]}"
        finally:
            srv.shutdown()
            srv.server_close()


def _to8(img: np.ndarray) -> np.ndarray:
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


# --------------------------------------------------------------------------- the stage


def run(recipe: Recipe, inputs: dict[str, Path], out: Path, ckpt: Checkpointer | None = None) -> dict:
    t_start = time.perf_counter()
    check_inputs(inputs, "viewer_check", ["site", "viewer"], ["scene"])
    ok, why = available()
    if not ok:  # the machine, not the input: never a rollback of the run; retried (another node may have it)
        raise FileNotFoundError(f"viewer_check: {why} on {os.uname().nodename}")
    from citymath import baked_render as br
    from citymath.metrics import psnr_np
    from workers import package
    from workers.bake import write_png

    site, out = Path(inputs["site"]), Path(out)
    manifest, blocks = package.load_scene_blocks(site)
    index = {b["id"]: i for i, b in enumerate(manifest["blocks"])}
    views = eval_views(inputs.get("scene"), manifest, recipe.views, recipe.scale)
    (out / "views").mkdir(parents=True)
    rows = []
    with site_server(site, inputs["viewer"]) as url:
        w, h = views[0].width, views[0].height
        page = Browser(url, w, h)
        try:
            meta = {"chromium": page.browser.version, "gl": page.gl(), "accum": page.info["accumFormat"]}
            for v in views:
                if (v.width, v.height) != (w, h):
                    v = v.resized(w, h)  # one canvas size for the page
                t0 = time.perf_counter()
                st = page.draw(v)
                first = time.perf_counter() - t0
                if not st["complete"]:
                    raise RuntimeError(f"viewer_check: view {v.name}: the frame is incomplete ({st})")
                img = page.pixels()
                ms = float(page.benchmark()["medianMs"])
                ids = [d["id"] for d in st["drawn"]]
                sel = [blocks[index[i]] for i in ids]
                ref = br.render_camera(sel, v.K(), v.c2w, v.width, v.height, package.scene_mlp(manifest, sel),
                                       package.render_settings(manifest))["rgb"]
                cut = {manifest["blocks"][i]["id"] for i in br.lod_cut(manifest["blocks"], manifest["levels"],
                                                                         v.c2w[:, 3])}
                row = {"view": v.name, "width": v.width, "height": v.height, "blocks": ids,
                       "levels": sorted({manifest["blocks"][index[i]]["level"] for i in ids}),
                       "cut_matches": set(st["cut"]) == cut, "psnr": psnr_np(img, ref),
                       "first_s": first, "frame_ms": ms}
                if v.photo is not None:
                    gt = v.photo.load_image(v.width / v.photo.width)
                    if gt.shape[:2] == img.shape[:2]:
                        row["psnr_browser_vs_gt"] = psnr_np(img, gt)
                        row["psnr_reference_vs_gt"] = psnr_np(ref, gt)
                write_png(out / "views" / f"{v.name}_browser.png", _to8(img))
                write_png(out / "views" / f"{v.name}_reference.png", _to8(ref))
                rows.append(row)
                print(f"viewer_check {v.name}: {len(ids)} blocks, browser vs reference {row['psnr']:.2f} dB, "
                      f"first frame {first:.1f} s, frame {ms:.0f} ms", file=sys.stderr, flush=True)
        finally:
            page.close()
        shots = screenshots(url, manifest, views[0], recipe.screenshot_size, out / "screenshots")
    write_json(out / "browser_vs_reference.json", {"views": rows, **meta, "psnr_min": recipe.psnr_min,
                                                   "screenshots": [p.relative_to(out).as_posix() for p in shots]})
    worst = min(rows, key=lambda r: r["psnr"])
    bad = [r for r in rows if not r["cut_matches"]]
    if bad:
        raise CheckFailed(f"viewer_check: view {bad[0]['view']}: the viewer's level-of-detail cut differs "
                           "from citymath.baked_render.lod_cut")
    if worst["psnr"] < recipe.psnr_min:
        raise CheckFailed(f"viewer_check: view {worst['view']}: browser vs reference {worst['psnr']:.2f} dB "
                           f"< psnr_min {recipe.psnr_min} (python -m workers.viewer_check keeps the compared images)")
    return {"views": len(rows), "psnr_min_view": worst["psnr"],
            "psnr_mean": float(np.mean([r["psnr"] for r in rows])),
            "frame_ms_median": float(np.median([r["frame_ms"] for r in rows])),
            "screenshots": len(shots), "gl": meta["gl"], "wall_s": time.perf_counter() - t_start}


def screenshots(url: str, manifest: dict, first: View, size: tuple[int, int], folder: Path) -> list[Path]:
    """The viewer page with its HUD: the first held-out view, the same with level colours, and far."""
    w, h = size
    if w == 0:
        return []
    folder.mkdir(parents=True)
    view = first.resized(w, h)
    shots = [(folder / "view.png", view, False), (folder / "blocks.png", view, True)]
    far = far_view(manifest, first, w, h)
    if far is not None:
        shots.append((folder / "far.png", far, True))
    b = Browser(url, w, h, hud=True)
    try:
        return b.screenshots(shots)
    finally:
        b.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m workers.viewer_check",
        description="Render a packaged scene in headless Chromium and compare it with the reference renderer.",
        epilog="recipe keys (YAML/JSON file or --set KEY=VALUE):\n" + describe(Recipe, "  "),
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", help="output folder (created; must be empty)")
    p.add_argument("--site", required=True, help="packaged scene folder (workers.package output)")
    p.add_argument("--scene", help="scene folder (ingest): the held-out cameras and photos")
    p.add_argument("--viewer", default=str(Path(__file__).resolve().parents[1] / "viewer"),
                   help="viewer folder (default: this repository's viewer/)")
    add_recipe_args(p, "viewer_check")
    args = p.parse_args(argv)

    def body() -> dict:
        recipe = load_recipe(Recipe, args.recipe, args.set, "viewer_check", section="viewer_check")
        inputs = {"site": Path(args.site), "viewer": Path(args.viewer)}
        if args.scene:
            inputs["scene"] = Path(args.scene)
        read_json(inputs["site"] / "manifest.json", "manifest.json")
        return run(recipe, inputs, empty_output(args.out))

    try:
        return cli_result(body)
    except CheckFailed as e:
        print(f"error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
