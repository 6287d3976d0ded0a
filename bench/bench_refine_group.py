"""Joint refinement on 1 and on N Ray Train workers (docs/design.md §7.3, issue 19), side by side.

For the newest succeeded run of the config in its store, the refine stage's inputs (the scene, the
partition, every block's submodel) are refined again with the config's recipe, once per worker
count, each in a fresh process (``python -m workers.refine --set workers=N``): wall time, time
per joint step, peak RSS per worker (the single process's own; each Ray Train worker's from its
metrics), bytes exchanged per joint step and the PSNR and seam PSNR after the same steps.

    python bench/bench_refine_group.py configs/toycity.yaml [--workers 1,2] [--store PATH] [--write]

Prints a markdown table; ``--write`` replaces docs/benchmarks.md's section "Joint refinement on
several workers" (the reading below the table is kept by hand).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_fidelity import newest_run  # noqa: E402
from bench.docs import cpu_model, write_section  # noqa: E402
from orchestrator import config as configmod, plan as planmod  # noqa: E402
from orchestrator.cli import open_store  # noqa: E402
from workers.partition import Partition  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SECTION = "## Joint refinement on several workers"


def refine_inputs(store, run_id: str) -> tuple[Path, Path, dict[str, Path]]:
    """(scene, partition, {block: submodel folder}) of the run's refine node."""
    nodes = store.get_run(run_id)["nodes"]
    scene = store.materialize(nodes[planmod.INGEST]["outputs"])
    part_dir = store.materialize(nodes[planmod.PARTITION]["outputs"])
    models = {}
    for b in Partition.load(part_dir).blocks:
        stage = planmod.TRAIN_BLOCK if b.level == 0 else planmod.LOD_DISTILL
        models[b.id] = store.materialize(nodes[f"{stage}[{b.id}]"]["outputs"])
    return scene, part_dir, models


def run_once(cfg_path: Path, scene: Path, part: Path, models: dict[str, Path], workers: int, work: Path) -> dict:
    """One refinement in a fresh process: its metrics, wall time and (one worker) peak RSS."""
    out = work / f"out-{workers}"
    cmd = [sys.executable, "-m", "workers.refine", "--scene", str(scene), "--partition", str(part),
           "--out", str(out), "--recipe", str(cfg_path), "--set", f"workers={workers}"]
    for bid, folder in models.items():
        cmd += ["--model", f"{bid}={folder}"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1" if workers > 1 else str(os.cpu_count())}
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    stdout, stderr = proc.stdout.read(), proc.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"workers={workers} failed:\n{stderr[-3000:]}")
    metrics = json.loads(stdout.strip().splitlines()[-1])
    lines = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    after = next(x for x in reversed(lines) if x.get("event") == "eval")
    own_peak = usage.ru_maxrss * 1024 / 1e9
    peaks = metrics.get("worker_peaks_rss_gb") or [own_peak]
    return {"workers": workers, "wall_s": wall, "step_s": after["train_s"] / max(1, metrics["steps"]),
            "peaks_gb": peaks, "driver_gb": own_peak if workers > 1 else None,
            "exchange_mb": metrics.get("exchange_mb_per_step", 0.0), "psnr": metrics["psnr_after"],
            "seam_psnr": metrics["seam_psnr_after"], "steps": metrics["steps"], "blocks": metrics.get("worker_blocks")}


def table(rows: list[dict], name: str, seconds: float) -> str:
    out = [SECTION, "", f"Measured by `python bench/bench_refine_group.py configs/{name}.yaml` in {seconds:.0f} s "
           f"({cpu_model()}); the refine stage's inputs of the newest succeeded {name} run, its recipe, each "
           "worker count in a fresh process (`python -m workers.refine --set workers=N`; N > 1 starts a local "
           "Ray and a Ray Train group of N one-thread workers, N = 1 uses every core).", "",
           "| workers | wall s | s per joint step | peak RSS per worker GB | exchanged per step MB | PSNR after | "
           "seam PSNR after | blocks per worker |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        blocks = "all" if not r["blocks"] else " / ".join(",".join(b) for b in r["blocks"])
        out.append(f"| {r['workers']} | {r['wall_s']:.0f} | {r['step_s']:.3f} | "
                   f"{' / '.join(f'{p:.2f}' for p in r['peaks_gb'])} | {r['exchange_mb']:.3f} | {r['psnr']:.3f} | "
                   f"{r['seam_psnr']:.3f} | {blocks} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--store", help="store path (default: the config's)")
    ap.add_argument("--write", action="store_true", help=f"replace docs/benchmarks.md's section {SECTION[3:]!r}")
    args = ap.parse_args(argv)
    cfg, base = configmod.load(args.config, store=args.store)
    store = open_store(cfg, base)
    run_id = newest_run(store, cfg.name)
    scene, part, models = refine_inputs(store, run_id)
    t0 = time.perf_counter()
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-refine-group-") as tmp:
        for n in (int(x) for x in args.workers.split(",")):
            rows.append(run_once(args.config.resolve(), scene, part, models, n, Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    text = table(rows, cfg.name, time.perf_counter() - t0)
    print(text)
    if args.write:
        write_section(SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
