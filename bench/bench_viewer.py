"""Frame time of the WebGL2 viewer in headless Chromium, and the viewer screenshots in docs/.

Serves packaged scenes with ``orchestrator.serve``: the analytic city of ``bench/viewer_scene.py``
(built once into ``runs/viewer-demo``; fixed cameras of every level mix) and the trained demo scene
(``configs/scenes/toycity`` after the demo run, or ``--scene DIR``; its held-out and far cameras); opens
the viewer in Debian's Chromium through Playwright (WebGL2 on SwiftShader, i.e. on the CPU), loads
every block a camera needs and then times ``--frames`` frames per (camera, canvas size): the full
frame (LOD cut, visibility order, every block's ray march, blending, the deferred-MLP pass, the
blit to the canvas) until a 1-pixel readback returns, so the GPU work is inside the timing.

    python bench/bench_viewer.py                      # print the table
    python bench/bench_viewer.py --write              # also (re)write "## Viewer" in docs/benchmarks.md
    python bench/bench_viewer.py --screenshots docs   # docs/viewer-*.png of the analytic city (S=64, T=128)

The section is the text from its "## Viewer" heading to the next "## " heading; other sections of
docs/benchmarks.md are left as they are.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import viewer_scene as vs  # noqa: E402
from bench.docs import DOC, write_section  # noqa: E402
from workers.viewer_check import available  # noqa: E402

HEADING = "## Viewer"
TRAINED = ROOT / "configs" / "scenes" / "toycity"  # what `python -m orchestrator run configs/toycity.yaml` exports
CAMERAS = {
    "overview": ((7.0, -7.0, 5.5), (0.0, 0.0, 0.2)),
    "mixed LOD": ((-4.5, -4.5, 1.2), (1.0, 1.0, 0.0)),
    "street": ((0.3, -1.0, 0.5), (0.6, 1.5, 0.4)),
}


def demo_scene(path: Path, S: int = 32, T: int = 64, rays_side: int = 20) -> Path:
    if not (path / "manifest.json").exists():
        import torch

        torch.set_num_threads(1)
        print(f"building the demo scene in {path} (S={S}, T={T}) ...", file=sys.stderr)
        vs.build_scene(path, S=S, T=T, rays_side=rays_side)
    return path


def analytic_cameras() -> dict[str, tuple[np.ndarray, float]]:
    """name -> (c2w, vertical fov in degrees) for the analytic city."""
    return {name: (vs.look_at(eye, target), 50.0) for name, (eye, target) in CAMERAS.items()}


def scene_cameras(scene: Path) -> dict[str, tuple[np.ndarray, float]]:
    """A packaged run's scene: its default camera (the first held-out view) and the far camera of
    workers.viewer_check (beyond the first handover distance)."""
    from workers import viewer_check as vc

    man = json.loads((scene / "manifest.json").read_text())
    view = vc.eval_views(None, man, 1, 1.0)[0]
    out = {"held-out view": (view.c2w, math.degrees(2 * math.atan(view.height / (2 * view.fy))))}
    far = vc.far_view(man, view, view.width, view.height)
    if far is not None:
        out["far (coarse level)"] = (far.c2w, math.degrees(2 * math.atan(far.height / (2 * far.fy))))
    return out


def _view(name: str, c2w: np.ndarray, w: int, h: int, fov: float):
    from workers.viewer_check import View

    k = vs.intrinsics(w, h, fov)
    return View(name, np.asarray(c2w, dtype=np.float64), w, h, k["fx"], k["fy"], k["cx"], k["cy"])


def run_bench(scenes: list[tuple[Path, dict]], sizes, frames: int, exact: bool) -> dict:
    from orchestrator.serve import serve
    from workers.viewer_check import Browser

    load0 = os.getloadavg()[0]
    rows = []
    meta = {}
    for scene, cameras in scenes:
        srv = serve(scene, "127.0.0.1", 0)
        try:
            for w, h in sizes:
                for filt in ([False, True] if exact else [False]):
                    b = Browser(srv.url, w, h, query="&exact_filter=1" if filt else "")
                    try:
                        meta.update(chromium=b.browser.version, gl=b.gl(), accum=b.info["accumFormat"])
                        for name, (c2w, fov) in cameras.items():
                            t0 = time.perf_counter()
                            st = b.draw(_view(name, c2w, w, h, fov))
                            first = time.perf_counter() - t0
                            rows.append({"scene": scene.name, "camera": name, "w": w, "h": h, "exact_filter": filt,
                                         "blocks": len(st["drawn"]), "levels": st["levelsDrawn"],
                                         "resident_mb": st["residentBytes"] / 2 ** 20,
                                         "fetched_mb": st["bytesFetched"] / 2 ** 20, "first_s": first,
                                         **b.benchmark(frames)})
                            print(json.dumps(rows[-1]), file=sys.stderr)
                    finally:
                        b.close()
        finally:
            srv.shutdown()
            srv.server_close()
    meta["load"] = (load0, os.getloadavg()[0])
    return {"rows": rows, **meta}


def _describe(scene: Path) -> str:
    man = json.loads((scene / "manifest.json").read_text())
    s0 = man["blocks"][0]
    return (f"`{scene.name}` ({man['totals']['blocks']} blocks, {len(man['levels'])} levels, "
            f"S={s0['sparse_grid_resolution']}, T={s0['triplane_resolution']}, "
            f"{man['totals']['bytes'] / 2 ** 20:.1f} MB)")


def section(res: dict, scenes: list[Path], frames: int) -> str:
    try:
        cpu = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    except OSError:
        cpu = "?"
    lines = [
        HEADING,
        "",
        f"Generated by `python bench/bench_viewer.py --write`: the WebGL2 viewer (`viewer/`) in headless Chromium "
        f"{res.get('chromium', '?')} through Playwright, WebGL2 on **{res.get('gl', '?')}** (SwiftShader: the GPU is "
        f"emulated on the CPU, {cpu} cores shared with other jobs: load average "
        f"{res.get('load', (0, 0))[0]:.1f} at the start, {res.get('load', (0, 0))[1]:.1f} at the end; {platform.machine()}), accumulation targets "
        f"{res.get('accum', '?')}. Scenes: {'; '.join(_describe(sc) for sc in scenes)}. A frame = LOD cut + visibility order + one ray-march pass per drawn block "
        f"blended front to back + the deferred-MLP pass + blit, timed until a 1-pixel readback returns; median and "
        f"min of {frames} frames after every needed block is resident (deterministic: no jitter). `first` is the "
        f"first frame of that camera including fetching, decoding and uploading its blocks.",
        "",
        "| scene | camera | canvas | filtering | blocks drawn (by level) | resident MB | median ms | min ms | fps (median) | first s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lv = ", ".join(f"L{k}: {v}" for k, v in sorted(r["levels"].items()))
        lines.append(f"| {r['scene']} | {r['camera']} | {r['w']}x{r['h']} | {'exact (texelFetch)' if r['exact_filter'] else 'hardware'} "
                     f"| {r['blocks']} ({lv}) | {r['resident_mb']:.2f} | {r['medianMs']:.1f} | {r['minMs']:.1f} "
                     f"| {1000 / r['medianMs']:.1f} | {r['first_s']:.2f} |")
    lines += [
        "",
        "SwiftShader numbers measure a CPU rasterizer, not a GPU: they scale with pixels x samples per pixel and say "
        "nothing about a laptop GPU except relative costs (per block, per pixel, exact vs hardware filtering). "
        "Time grows with the blocks a ray crosses (each drawn block is one full-screen pass whose rays outside the "
        "block's prism are discarded at once) and with the samples kept by the occupancy grids.",
        "",
    ]
    return "\n".join(lines)


def screenshots(scene: Path, out: Path, w: int = 640, h: int = 400) -> list[Path]:
    """docs/viewer-*.png: the viewer page (canvas and HUD) on fixed views of the analytic city."""
    from orchestrator.serve import serve
    from workers.viewer_check import Browser

    out.mkdir(parents=True, exist_ok=True)
    shots = [
        (out / "viewer-overview.png", _view("overview", vs.look_at(*CAMERAS["overview"]), w, h, 50.0), False),
        (out / "viewer-levels.png", _view("levels", vs.look_at((-5.5, -5.5, 2.2), (0.5, 0.5, 0.0)), w, h, 50.0),
         True),
        (out / "viewer-street.png", _view("street", vs.look_at((2.5, -4.5, 1.2), (0.2, 0.5, 0.3)), w, h, 50.0),
         False),
    ]
    srv = serve(scene, "127.0.0.1", 0)
    try:
        b = Browser(srv.url, w, h, hud=True)
        try:
            paths = b.screenshots(shots)
        finally:
            b.close()
    finally:
        srv.shutdown()
        srv.server_close()
    for path in paths:
        print(f"wrote {path}", file=sys.stderr)
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, action="append", default=[],
                    help="a packaged run's scene folder, timed at its held-out and far cameras (repeatable; "
                         f"default: {TRAINED.relative_to(ROOT)} when it exists); the analytic city "
                         "(runs/viewer-demo) is always timed")
    ap.add_argument("--sizes", default="160x120,320x240", help="canvas sizes WxH, comma separated")
    ap.add_argument("--frames", type=int, default=5, help="timed frames per (camera, size)")
    ap.add_argument("--exact", action="store_true", help="also time exact (texelFetch) filtering")
    ap.add_argument("--write", action="store_true", help=f"write the section into {DOC}")
    ap.add_argument("--screenshots", type=Path, metavar="DIR", help="write viewer-*.png there instead of timing")
    args = ap.parse_args(argv)
    ok, why = available()
    if not ok:
        print(f"error: {why}", file=sys.stderr)
        return 2
    if args.screenshots:
        # the screenshots use a finer bake of the same city (S=64, T=128)
        screenshots(demo_scene(ROOT / "runs" / "viewer-demo-hires", S=64, T=128, rays_side=32), args.screenshots)
        return 0
    trained = args.scene or ([TRAINED] if (TRAINED / "manifest.json").exists() else [])
    scenes = [(demo_scene(ROOT / "runs" / "viewer-demo"), analytic_cameras())]
    scenes += [(sc, scene_cameras(sc)) for sc in trained]
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    res = run_bench(scenes, sizes, args.frames, args.exact)
    text = section(res, [sc for sc, _ in scenes], args.frames)
    print(text)
    if args.write:
        write_section(HEADING, text, DOC)
        print(f"wrote {DOC}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
