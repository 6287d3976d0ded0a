"""A timed train_block on the demo city, on whatever device the process gets (CUDA when present).

Computes the demo's prefix (synth, ingest, partition) in this process, then trains one level-0
block for ``--steps`` steps through the worker's own entry point (``workers.train_block.run``)
and prints what the cost model's GPU constant is calibrated from (``orchestrator/costmodel.py``,
``GPU_GATHERS_PER_S``): field samples per second of the training loop and corner gathers per
second (samples/s x ``costmodel.gathers_per_sample`` of the recipe), with the peak device memory.

    python bench/gpu_check.py [--config configs/toycity.yaml] [--block L0_0_0] [--steps 200]

``scripts/gpu_check.sh`` runs it after the GPU tests; the numbers go to docs/benchmarks.md by hand.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from orchestrator import cli, config, costmodel  # noqa: E402
from orchestrator.usage import PeakMemory  # noqa: E402
from workers import train_block  # noqa: E402


def prefix(cfg, base) -> tuple[Path, Path]:
    """(scene folder, partition folder) of ``cfg``, computed in this process or found in the store."""
    store = cli.open_store(cfg, base)
    run_id = f"gpu-check-{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    store.begin_run(run_id, {"config": cfg.name, "graph": "prefix (gpu_check)"})
    runs, _, _ = cli.run_graph(cfg, base, store, run_id, use_ray=False, progress=False,
                               stages=("synth", "ingest", "partition"))
    ok = all(r.state.value in ("done", "cached") for r in runs.values())
    store.finish_run(run_id, "succeeded" if ok else "failed")
    if not ok:
        raise SystemExit("the prefix failed: " + "; ".join(f"{n}: {r.error}" for n, r in runs.items() if r.error))
    return store.materialize(runs["ingest"].digest), store.materialize(runs["partition"].digest)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/toycity.yaml")
    ap.add_argument("--block", default="L0_0_0")
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args(argv)
    cfg, base = config.load(args.config)
    scene, part = prefix(cfg, base)
    recipe = dataclasses.replace(cfg.train, block=args.block, steps=args.steps, eval_every=0, ckpt_every=0,
                                 lpips=False)
    with tempfile.TemporaryDirectory() as tmp, PeakMemory() as peak:
        t0 = time.perf_counter()
        metrics = train_block.run(recipe, {"scene": scene, "partition": part}, Path(tmp) / "out")
        wall = time.perf_counter() - t0
    samples_per_s = metrics["rays_per_s"] * metrics["samples_per_ray"]
    per_sample = costmodel.gathers_per_sample(recipe)
    result = {"device": metrics["device"], "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
              "block": args.block, "steps": metrics["steps"], "rays_per_batch": recipe.rays_per_batch,
              "wall_s": round(wall, 2), "rays_per_s": round(metrics["rays_per_s"], 1),
              "samples_per_ray": round(metrics["samples_per_ray"], 2), "samples_per_s": round(samples_per_s, 1),
              "gathers_per_sample": per_sample, "gathers_per_s": float(f"{samples_per_s * per_sample:.4g}"),
              "psnr": metrics["psnr"], **peak.as_dict()}
    print(json.dumps(result, indent=1))
    print(f"CITYWEB_GPU_GATHERS_PER_S={result['gathers_per_s']:.3g}  (cost model constant today: "
          f"{costmodel.GPU_GATHERS_PER_S:.3g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
