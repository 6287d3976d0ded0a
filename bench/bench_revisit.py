"""A visit back to a procedural city (the demo's by default): what retrains, what it costs, and how the
changed building looks.

Three runs of configs/toycity.yaml in one store: the first visit (the demo); a visit back
(``source.synth.revisit=1``: one building raised and re-coloured, 8 new photos of it, every 4th held
out) on the first run's frame and grid with warm starts (``ingest.frame_from``,
``train.warm_start``); and the same visit back without the pin, so every block trains from scratch
(the full retrain). Tabulated per run: train_block nodes computed and cached, wall time, the baked
scene's PSNR on the first visit's held-out views and on the new held-out photos of the changed
building, and how many bakes of untouched blocks came out byte-identical to the first run's. The
warm run's ``plan`` (which blocks train and why) is printed first.

    python bench/bench_revisit.py --work DIR [--config YAML] [--store PATH] [--set KEY=VALUE ...] [--write]

Three demo runs (about 25 min on 2 cores, AMD EPYC, after the demo itself); WORK/runs.json
keeps the runs that computed, per set of overrides, so a rerun only rescores.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.bench_sfm import orchestrator, package_views, run_id_of  # noqa: E402
from bench.docs import cpu_model, write_section  # noqa: E402
from orchestrator import config as configmod  # noqa: E402
from orchestrator import plan as planmod  # noqa: E402
from orchestrator.cli import open_store  # noqa: E402

HEADING = "## A visit back: new photos of one changed building"
CONFIG = ROOT / "configs" / "toycity.yaml"
BACK = ["--set", "source.synth.revisit=1"]


def scored(store, rec: dict, names: list[str]) -> dict[str, float]:
    """The packaged scene of run ``rec`` from the scene's cameras ``names`` (the reference renderer,
    the viewer's LOD cut, full resolution): PSNR against each photo. Package scores a few held-out
    views; the changed building's new ones are scored here."""
    from citymath.metrics import psnr_np
    from workers.ingest import Scene
    from workers.package import render_view

    site = Path(store.materialize(rec["nodes"][planmod.PACKAGE]["outputs"]))
    cams = {c.name: c for c in Scene.load(store.materialize(rec["nodes"][planmod.INGEST]["outputs"])).cameras}
    out = {}
    for n in names:
        K, w, h = cams[n].scaled_K(1.0)
        out[n] = psnr_np(render_view(site, K, cams[n].c2w, w, h)["rgb"], cams[n].load_image())
    return out


def _exists(store, value) -> bool:
    """A run id whose record is in the store, or the plan's text (any string that is no run id)."""
    if not value:
        return False
    if value.startswith("training:"):
        return True
    try:
        store.get_run(value)
        return True
    except Exception:  # noqa: BLE001 - gone or never there: run again
        return False


def counts(rec: dict, stage: str) -> tuple[int, int]:
    """(computed, cached) nodes of ``stage`` in a run record."""
    states = [n.get("state") for n in rec["nodes"].values() if n.get("stage") == stage]
    return states.count("done"), states.count("cached")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--config", type=Path, default=CONFIG, help="a synth config (default: the demo's); another "
                    "config's results get their own section")
    ap.add_argument("--store", type=Path, help="store to use (default WORK/store; the demo's: its first run is cached)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override for every run")
    ap.add_argument("--write", action="store_true", help="replace this benchmark's section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    store_path = (args.store or work / "store").resolve()
    common = ["--store", str(store_path), *[x for kv in args.set for x in ("--set", kv)]]
    config = args.config.resolve()
    cfg, base = configmod.load(config, store=str(store_path))
    if cfg.source.kind != "synth":
        raise SystemExit(f"{config}: a visit back needs the procedural city (source.kind synth)")
    heading = HEADING if config == CONFIG.resolve() else f"{HEADING} ({cfg.name})"
    store = open_store(cfg, base)
    # the runs that computed (a rerun of the bench would find every node cached): kept per override set
    book = work / "runs.json"
    runs = json.loads(book.read_text()) if book.exists() else {}
    tag = " ".join(([] if config == CONFIG.resolve() else [str(config)]) + args.set) or "-"
    ids = runs.get(tag, {})
    if not all(_exists(store, ids.get(k)) for k in ("first", "warm", "full", "plan")):
        ids = {"first": run_id_of(orchestrator(["run", str(config), *common], work / "first.log"))}
        warm_sets = [*BACK, "--set", f"ingest.frame_from={ids['first']}", "--set", "train.warm_start=true",
                     "--set", "refine.warm_start=true"]
        plan_text = subprocess.run([sys.executable, "-m", "orchestrator", "plan", str(config), *common, *warm_sets],
                                   cwd=ROOT, capture_output=True, text=True, check=True).stdout
        ids["plan"] = plan_text[plan_text.index("training:"):].split("\n\n")[0]
        ids["warm"] = run_id_of(orchestrator(["run", str(config), *common, *warm_sets], work / "warm.log"))
        ids["full"] = run_id_of(orchestrator(["run", str(config), *common, *BACK], work / "full.log"))
        runs[tag] = ids
        book.write_text(json.dumps(runs, indent=1, sort_keys=True) + "\n")
    training = ids["plan"]
    first, warm, full = ids["first"], ids["warm"], ids["full"]
    print(training)
    recs = {k: store.get_run(r) for k, r in (("first", first), ("warm", warm), ("full", full))}
    synth_dir = Path(store.materialize(recs["warm"]["nodes"][planmod.SYNTH]["outputs"]))
    visit = json.loads((synth_dir / "synth.json").read_text())["revisit"][0]
    views = {k: package_views(store, r) for k, r in recs.items()}
    old_eval = sorted(views["first"])
    unchanged = [n for n in old_eval if n not in set(visit["stale"])]  # views that do not see the building
    new_eval = list(visit["eval"])
    for k in ("warm", "full"):
        views[k].update(scored(store, recs[k], new_eval))
    first_bakes = {n: v["outputs"] for n, v in recs["first"]["nodes"].items() if v.get("stage") == planmod.BAKE}
    rows = []
    for k, r in recs.items():
        tc, tk = counts(r, planmod.TRAIN_BLOCK)
        same = sum(1 for n, v in r["nodes"].items() if v.get("stage") == planmod.BAKE and first_bakes.get(n) == v["outputs"])
        new = f"{np.mean([views[k][n] for n in new_eval]):.2f}" if k != "first" and new_eval else "-"
        old = np.mean([views[k][n] for n in old_eval if n in views[k]])
        kept = f"{np.mean([views[k][n] for n in unchanged]):.2f}" if unchanged else "-"
        wall = r["finished"] - r["created"]
        rows.append(f"| {k} | `{r['run_id']}` | {tc} / {tk} | {wall:.0f} | {old:.2f} | {kept} | {new} | "
                    f"{same} of {len(first_bakes)} |")
    sets = "".join(f" --set {kv}" for kv in args.set)
    default = config == CONFIG.resolve()
    where = "" if default else f" --config {config.relative_to(ROOT) if config.is_relative_to(ROOT) else config}"
    city = "The demo city" if default else f"The city of {config.name}"
    text = (f"{heading}\n\n`python bench/bench_revisit.py --work DIR{where}{sets}` ({cpu_model()}). {city}, then a visit "
            f"back (`source.synth.revisit=1`: building {visit['building']} raised from {visit['height_m'][0]:.1f} m to "
            f"{visit['height_m'][1]:.1f} m and re-coloured, {len(visit['views'])} new photos of it, held out "
            f"{', '.join(visit['eval'])}) on the first run's frame with warm starts, and the same visit back "
            "without the pin (every block from scratch). Baked scene, PSNR at full resolution; old views: the first "
            "visit's held-out photos (the changed building is in some of them, as it now stands only in the new "
            "photos); unchanged views: "
            + ("the one of them that does not see it" if len(unchanged) == 1 else f"the {len(unchanged)} of them that do not see it")
            + "; new views: the held-out new "
            "photos of the changed building.\n\n"
            "The warm run's plan:\n\n```\n" + training + "\n```\n\n"
            "| run | id | train_block computed / cached | wall s | old views dB | unchanged views dB | new views dB | "
            "bakes identical to the first run's |\n"
            "| --- | --- | --- | --- | --- | --- | --- | --- |\n" + "\n".join(rows) + "\n")
    print(text)
    if args.write:
        write_section(heading, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
