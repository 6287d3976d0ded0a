"""Per-image appearance off and on, on photos whose exposure varies and on photos whose does not.

Runs the README's main command on each variant (a shared store: what two variants share, e.g. the
procedural city, is computed once; a rerun only rescores), then tabulates from the run records:

- train_block: held-out PSNR of the blocks' own pixels, mean over blocks, unfitted and fitted;
- refine: the level-0 composite's held-out PSNR and seam PSNR before and after the joint phase,
  unfitted and fitted (the render through the photo's colour transform fitted on the other half of
  the image, docs/design.md §6.9);
- package: the baked scene under the viewer's cut, unfitted and fitted (interleaved views; off-path
  ones apart where the scene has them);
- the stages' summed compute seconds (train_block, refine, bake: what appearance could change).

Variants: ``toycity-exposure`` (configs/toycity-exposure.yaml: +-0.5 stops, +-10 % white balance per
photo) with ``train.appearance`` none, gain and affine; ``toycity`` (no variation) with none and
gain; with ``--town`` also the town (configs/town.yaml, another make of scene) with the same
jitter, none and gain.

    python bench/bench_appearance.py --work DIR [--town] [--write]

About 16 min per variant on 2 cores (AMD EPYC) from an empty store, 45 for each town variant.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.docs import cpu_model, write_section  # noqa: E402
from orchestrator import config as configmod  # noqa: E402
from orchestrator import plan as planmod  # noqa: E402
from orchestrator.cli import open_store  # noqa: E402

HEADING = "## Per-image appearance"
JITTER = ["source.synth.appearance.exposure_stops=0.5", "source.synth.appearance.white_balance=0.1"]

#: (scene label, config, appearance mode, extra --set items)
VARIANTS = [
    ("toycity-exposure", "configs/toycity-exposure.yaml", "none", []),
    ("toycity-exposure", "configs/toycity-exposure.yaml", "gain", []),
    ("toycity-exposure", "configs/toycity-exposure.yaml", "affine", []),
    ("toycity", "configs/toycity.yaml", "none", []),
    ("toycity", "configs/toycity.yaml", "gain", []),
]
TOWN = [("town-exposure", "configs/town.yaml", "none", JITTER), ("town-exposure", "configs/town.yaml", "gain", JITTER)]


def run_variant(config: str, mode: str, sets: list[str], store: Path, log: Path) -> str:
    """Run one variant (the orchestrator's main command); its run id."""
    cmd = [sys.executable, "-m", "orchestrator", "run", str(ROOT / config), "--store", str(store),
           "--set", f"train.appearance={mode}"]
    for s in sets:
        cmd += ["--set", s]
    with log.open("w") as f:
        rc = subprocess.call(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    text = log.read_text()
    m = re.findall(r"^run (\S+) \(\w+\): succeeded", text, re.M)
    if rc != 0 or not m:
        raise SystemExit(f"{config} appearance={mode}: the run failed (rc {rc}); see {log}")
    return m[-1]


def _mean(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def score(store, run_id: str) -> dict:
    """The variant's numbers from its run record."""
    nodes = store.get_run(run_id)["nodes"]
    tb = [n["metrics"] for name, n in nodes.items() if n.get("stage") == planmod.TRAIN_BLOCK]
    ref = nodes.get(planmod.REFINE, {}).get("metrics", {})
    pkg = nodes.get(planmod.PACKAGE, {}).get("metrics", {})
    secs = sum(float(n.get("wall_s") or 0) for n in nodes.values()
               if n.get("stage") in (planmod.TRAIN_BLOCK, planmod.REFINE, planmod.BAKE))
    return {"run": run_id,
            "train_psnr": _mean([m.get("psnr") for m in tb]), "train_psnr_fit": _mean([m.get("psnr_fit") for m in tb]),
            **{k: ref.get(k) for k in ("psnr_before", "psnr_after", "psnr_fit_before", "psnr_fit_after",
                                       "seam_psnr_before", "seam_psnr_after", "seam_psnr_fit_before",
                                       "seam_psnr_fit_after")},
            **{k: pkg.get(k) for k in ("baked_psnr", "baked_psnr_fit", "baked_psnr_offpath", "baked_psnr_fit_offpath")},
            "compute_s": secs}


def _f(v, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table(rows: list[dict]) -> str:
    head = ("| scene | appearance | train_block dB (fitted) | refine after dB (fitted) | seam before -> after dB "
            "(fitted) | baked dB (fitted) | baked off-path dB (fitted) | train+refine+bake s |")
    out = [head, "|" + " --- |" * 8]
    for r in rows:
        out.append(
            f"| {r['scene']} | {r['mode']} | {_f(r['train_psnr'])} ({_f(r['train_psnr_fit'])}) | "
            f"{_f(r['psnr_after'])} ({_f(r['psnr_fit_after'])}) | {_f(r['seam_psnr_before'])} -> "
            f"{_f(r['seam_psnr_after'])} ({_f(r['seam_psnr_fit_before'])} -> {_f(r['seam_psnr_fit_after'])}) | "
            f"{_f(r['baked_psnr'])} ({_f(r['baked_psnr_fit'])}) | {_f(r['baked_psnr_offpath'])} "
            f"({_f(r['baked_psnr_fit_offpath'])}) | {_f(r['compute_s'], 0)} |")
    return "\n".join(out)


def deltas(rows: list[dict]) -> str:
    """Per scene and mode its gain over appearance none, both read alike (unfitted, fitted), and
    the mode read fitted against none as it renders (the protocol of NeRF-W and its successors)."""
    keys = [("psnr_after", "refine after"), ("psnr_fit_after", "fitted"), ("seam_psnr_after", "seam"),
            ("seam_psnr_fit_after", "seam fitted"), ("baked_psnr", "baked"), ("baked_psnr_fit", "baked fitted")]
    out = []
    for scene in dict.fromkeys(r["scene"] for r in rows):
        base = next((r for r in rows if r["scene"] == scene and r["mode"] == "none"), None)
        for r in rows:
            if base is None or r["scene"] != scene or r is base:
                continue
            parts = [f"{label} {r[k] - base[k]:+.2f}" for k, label in keys
                     if r.get(k) is not None and base.get(k) is not None]
            out.append(f"- {scene}, {r['mode']} against none (dB): " + ", ".join(parts))
            # NeRF-W's protocol: the model with per-image codes is scored through the held-out photo's
            # code fitted on the other half; a model without has none and is scored as it renders
            cross = [(f, u, label) for f, u, label in (("psnr_fit_after", "psnr_after", "refine after"),
                                                     ("seam_psnr_fit_after", "seam_psnr_after", "seam"),
                                                     ("baked_psnr_fit", "baked_psnr", "baked"))
                     if r.get(f) is not None and base.get(u) is not None]
            if cross:
                out.append(f"- {scene}, {r['mode']} fitted against none as it renders (dB): "
                           + ", ".join(f"{label} {r[f] - base[u]:+.2f}" for f, u, label in cross))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True, help="folder for the store, logs and results")
    ap.add_argument("--store", type=Path, help="store to use (default WORK/store)")
    ap.add_argument("--town", action="store_true", help="also the town with the same jitter (2 x 45 min)")
    ap.add_argument("--write", action="store_true", help="replace this benchmark's section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    store_path = (args.store or work / "store").resolve()
    rows = []
    t0 = time.perf_counter()
    for scene, config, mode, sets in VARIANTS + (TOWN if args.town else []):
        run_id = run_variant(config, mode, sets, store_path, work / f"{scene}-{mode}.log")
        cfg, base = configmod.load(ROOT / config, store=str(store_path))
        rows.append({"scene": scene, "mode": mode, **score(open_store(cfg, base), run_id)})
        print(json.dumps(rows[-1]), flush=True)
    (work / "results.json").write_text(json.dumps(rows, indent=1))
    text = (f"{HEADING}\n\n`python bench/bench_appearance.py --work DIR{' --town' if args.town else ''}` "
            f"({cpu_model()}; {time.perf_counter() - t0:.0f} s this time, cached variants included). "
            f"Held-out views at full resolution; each PSNR unfitted, and in brackets fitted: the render "
            f"through the held-out photo's affine colour transform fitted on the other half of the image "
            f"(docs/design.md §6.9). Seam: refine's pooled PSNR over pixels whose ray crosses two blocks' "
            f"prisms, before and after the joint phase. Compute: the summed task seconds of train_block, "
            f"refine and bake, as the runs measured them (on a machine shared with other work they vary "
            f"by more than appearance costs: its table is 6 or 12 numbers a photo and one 3 x 4 product a "
            f"ray).\n\n{table(rows)}\n\n{deltas(rows)}\n")
    print(text)
    if args.write:
        write_section(HEADING, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
