"""Photos alone (``source.kind: images``) against the same run on the true poses.

The demo city is rendered at ``--size``; one run takes its true COLMAP model (configs/toycity.yaml),
the other only its photos (a folder of PNGs: the ``sfm`` stage poses them with pycolmap). Both hold
out the same views (the true run's held-out views that SfM registered, named to ingest), so their
package reports score the same photos. Tabulated: SfM's registration and its pose error after a
similarity fit to the truth (rotation, camera centre; also in pixels at the photos' focal length),
and per held-out view the baked scene's PSNR in both runs.

    python bench/bench_sfm.py --work DIR [--size 160x120] [--store PATH] [--write]

Two demo runs (about 16 min each at 160x120 on 2 cores, AMD EPYC; a rerun only rescores).
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.docs import cpu_model, write_section  # noqa: E402
from orchestrator import config as configmod  # noqa: E402
from orchestrator import plan as planmod  # noqa: E402
from orchestrator.cli import open_store  # noqa: E402

HEADING = "## Photos alone: structure from motion against the true poses, {size}"
CONFIG = ROOT / "configs" / "toycity.yaml"


def orchestrator(args: list[str], log: Path) -> str:
    with log.open("w") as f:
        rc = subprocess.call([sys.executable, "-m", "orchestrator", *args], cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    text = log.read_text()
    if rc != 0:
        raise SystemExit(f"orchestrator {' '.join(args[:2])} failed (rc {rc}); see {log}")
    return text


def run_id_of(text: str) -> str:
    return re.findall(r"^run (\S+) \(\w+\): succeeded", text, re.M)[-1]


def package_views(store, rec) -> dict[str, float]:
    d = Path(store.materialize(rec["nodes"][planmod.PACKAGE]["outputs"]))
    return {v["camera"]: v["psnr"] for v in json.loads((d / "report.json").read_text())["views"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--size", default="160x120", help="photo size WxH")
    ap.add_argument("--store", type=Path, help="store to use (default WORK/store)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config override for both runs (e.g. smaller budgets at a larger size)")
    ap.add_argument("--write", action="store_true", help="replace this benchmark's section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.split("x"))
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    store_path = (args.store or work / "store").resolve()
    size = [] if (w, h) == (160, 120) else ["--set", f"source.synth.width={w}", "--set", f"source.synth.height={h}"]
    size += [x for kv in args.set for x in ("--set", kv)]
    # the true poses: the demo's own run
    truth = run_id_of(orchestrator(["run", str(CONFIG), "--store", str(store_path), *size], work / f"truth-{w}x{h}.log"))
    cfg, base = configmod.load(CONFIG, store=str(store_path))
    store = open_store(cfg, base)
    rec_t = store.get_run(truth)
    synth_dir = Path(store.materialize(rec_t["nodes"][planmod.SYNTH]["outputs"]))
    meta = json.loads((synth_dir / "synth.json").read_text())
    photos = work / f"photos-{w}x{h}"
    if not photos.exists():
        photos.mkdir()
        for p in sorted((synth_dir / "images").iterdir()):
            shutil.copyfile(p, photos / p.name)
    # the photos alone: sfm on its own first (deterministic: the run's sfm node computes the same) to
    # learn which held-out views register
    from workers import sfm as sfm_stage

    sfm_dir = work / f"sfm-{w}x{h}"
    if not (sfm_dir / "sfm.json").exists():
        shutil.rmtree(sfm_dir, ignore_errors=True)
        sfm_stage.run(cfg.source.sfm, {"source": photos}, sfm_dir)
    import pycolmap  # after OpenImageIO (workers.sfm imports it): the other order breaks PNG I/O

    from workers.synth import pose_errors

    rec = pycolmap.Reconstruction(str(sfm_dir / "sparse" / "0"))
    est = {im.name: im.cam_from_world().inverse().matrix() for _, im in rec.images.items() if im.has_pose}
    held = [n for n in meta["eval"] if n in est]
    cfg_i = work / f"photos-{w}x{h}.yaml"
    cfg_i.write_text(CONFIG.read_text().replace("name: toycity", f"name: toycity-photos-{w}x{h}", 1)
                     .replace("  kind: synth", f"  kind: images\n  path: {photos}", 1))
    photos_run = run_id_of(orchestrator(["run", str(cfg_i), "--store", str(store_path), *size,
                                         "--set", f"ingest.eval_names=[{','.join(held)}]"],
                                        work / f"photos-{w}x{h}.log"))
    sfm_node = store.get_run(photos_run)["nodes"][planmod.SFM]
    truth_c2w = {im["name"]: np.array(im["c2w"]) for im in meta["images"]}
    _, _, rot, trans = pose_errors(est, truth_c2w)
    fx = meta["camera"]["fx"]
    dist = float(np.median([np.linalg.norm(truth_c2w[n][:, 3]) for n in est]))  # camera to the city centre
    v_t, v_i = package_views(store, rec_t), package_views(store, store.get_run(photos_run))
    common = [n for n in held if n in v_t and n in v_i]
    rows = [f"| {n} | {v_t[n]:.2f} | {v_i[n]:.2f} | {v_i[n] - v_t[n]:+.2f} |" for n in common]
    mean_t = float(np.mean([v_t[n] for n in common]))
    mean_i = float(np.mean([v_i[n] for n in common]))
    m = sfm_node["metrics"]
    from workers.ingest import fit_size

    tw, th = fit_size(w, h, configmod.load(CONFIG, sets=args.set)[0].ingest.max_image_size)
    sets = "".join(f" --set {kv}" for kv in args.set)
    heading = HEADING.format(size=f"{w}x{h}")
    text = (f"{heading}\n\n`python bench/bench_sfm.py --work DIR --size {w}x{h}{sets}` ({cpu_model()}). The demo city at "
            f"{w}x{h}: run `{truth}` on its true poses, run `{photos_run}` on its photos alone. SfM registered "
            f"{m['registered']} of {m['n_images']} photos ({m['matching']} matching, {m['n_points3D']} points, "
            f"reprojection error {m['reprojection_error_px']:.2f} px, {m['wall_s']:.1f} s); pose error after a "
            f"similarity fit to the truth: rotation median {np.median(rot):.3f} deg (max {rot.max():.3f}; "
            f"{math.radians(float(np.median(rot))) * fx:.2f} px at the focal length {fx:.0f} px), camera centre "
            f"median {np.median(trans):.2f} m (max {trans.max():.2f}; {float(np.median(trans)) / dist * fx:.2f} px "
            f"at the median camera distance {dist:.0f} m). Baked scene, held-out views both runs hold out "
            f"(at the size the scenes train on, {tw}x{th}):\n\n| view | true poses dB | photos alone dB | difference |\n| --- | --- | --- | --- |\n"
            + "\n".join(rows) + f"\n| mean | {mean_t:.2f} | {mean_i:.2f} | {mean_i - mean_t:+.2f} |\n")
    print(text)
    if args.write:
        write_section(heading, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
