"""Time and peak memory of every stage against the cost model, on the procedural city at two sizes.

For each image size (default 160x120 and 640x480: the same 48 views, 16x the pixels), the demo's
recipes (``configs/toycity.yaml``) with short budgets (``BUDGETS``) run end to end under
``python -m orchestrator run`` in a fresh store. Per node: the time and peak RSS the run record
holds (``orchestrator.usage``), the cost model's prediction for that node
(``orchestrator.costmodel.predict_run``: what ``plan``, ``status`` and the run's end table show) and
their ratios. Then, standalone on the same scenes, the two numbers a task's data path decides: the
peak RSS of ``python -m workers.train_block`` (20 steps) and the wall time of
``python -m workers.partition``.

    python bench/bench_scale.py [--sizes 160x120,640x480] [--work DIR] [--write]
    python bench/bench_scale.py --work DIR --rescore [--write]

``--write`` replaces this benchmark's section of docs/benchmarks.md. The measurements stay in
``--work`` (the stores, ``results-WxH.json``); ``--rescore`` scores them again against the cost
model as it is now, running nothing (a recalibration is checked on the same measurements).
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

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.docs import cpu_model, write_section  # noqa: E402

HEADING = "## Stage cost against the cost model at two image sizes"
BUDGETS = {
    "train": {"steps": 100, "eval_every": 0, "ckpt_every": 0, "eval_max_views": 2},
    "lod": {"steps": 50, "eval_max_views": 2},
    "refine": {"mlp_steps": 100, "steps": 30, "eval_max_views": 2},
    # a 100-step field is fog the bake cannot hold: this benchmark measures cost, not the guards
    "bake": {"occupancy_max_rays": 1 << 20, "eval_max_views": 2, "min_psnr": 0},
    "package": {"eval_max_views": 2, "min_psnr": 0},
}
STANDALONE_TRAIN = ["--set", "steps=20", "--set", "eval_every=0", "--set", "rays_per_batch=1024"]


def bench_config(work: Path, w: int, h: int) -> Path:
    data = yaml.safe_load((ROOT / "configs" / "toycity.yaml").read_text())
    data["name"] = f"scale-{w}x{h}"
    data["source"]["synth"].update(width=w, height=h)
    for section, values in BUDGETS.items():
        data.setdefault(section, {}).update(values)
    data["store"] = {"url": str(work / f"store-{w}x{h}")}
    data["browser_check"] = "off"
    path = work / f"scale-{w}x{h}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def timed(cmd: list[str], log: Path) -> tuple[int, float, float]:
    """(exit status, wall seconds, peak RSS in GB) of one child process (its own rusage)."""
    t0 = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        _, status, ru = os.wait4(proc.pid, 0)
    return os.waitstatus_to_exitcode(status), time.perf_counter() - t0, ru.ru_maxrss * 1024 / 1e9


def run_size(work: Path, w: int, h: int) -> dict:
    """Measure one size: the run, then the standalone stages; the numbers go to
    ``results-WxH.json`` in ``work`` beside the run's store (:func:`score` reads both)."""
    from orchestrator import config, plan as planmod
    from orchestrator.cli import open_store

    cfg_path = bench_config(work, w, h)
    rc, wall, _ = timed([sys.executable, "-m", "orchestrator", "run", str(cfg_path)], work / f"run-{w}x{h}.log")
    if rc != 0:
        raise SystemExit(f"the {w}x{h} run failed: see {work / f'run-{w}x{h}.log'}")
    cfg, base = config.load(cfg_path)
    store = open_store(cfg, base)
    nodes = _run_record(store)["nodes"]
    scene = store.materialize(nodes[planmod.INGEST]["outputs"])
    part = store.materialize(nodes[planmod.PARTITION]["outputs"])
    with tempfile.TemporaryDirectory(dir=work) as tmp:
        rc_p, part_s, _ = timed([sys.executable, "-m", "workers.partition", "--scene", str(scene), "--out",
                                 f"{tmp}/part", "--set", "grid=[2,2]"], work / f"partition-{w}x{h}.log")
        rc_t, train_s, train_gb = timed([sys.executable, "-m", "workers.train_block", "--scene", str(scene),
                                         "--partition", str(part), "--block", "L0_0_0", "--out", f"{tmp}/tb",
                                         *STANDALONE_TRAIN], work / f"train_block-{w}x{h}.log")
    if rc_p or rc_t:
        raise SystemExit(f"a standalone stage failed at {w}x{h}: see the logs in {work}")
    measured = {"size": f"{w}x{h}", "run_wall_s": wall, "partition_s": part_s, "train_block_s": train_s,
                "train_block_peak_gb": train_gb}
    (work / f"results-{w}x{h}.json").write_text(json.dumps(measured, indent=1))
    return score(work, w, h)


def _run_record(store) -> dict:
    from orchestrator.store import is_plan_record

    return [r for r in store.list_runs() if not is_plan_record(r)][-1]


def score(work: Path, w: int, h: int) -> dict:
    """One size's table: each node's time and peak RSS from the run record, the cost model's
    prediction for it now (``node_predictions``, what ``status`` shows), and the standalone numbers."""
    from orchestrator import config
    from orchestrator.cli import node_predictions, open_store

    cfg, base = config.load(work / f"scale-{w}x{h}.yaml")
    store = open_store(cfg, base)
    nodes = _run_record(store)["nodes"]
    pred = node_predictions(cfg, base, store, {k: n.get("outputs") for k, n in nodes.items()})
    rows = []
    for name, n in nodes.items():
        ps, pg = pred.get(name, (None, None))
        rows.append({"node": name, "time_s": n.get("wall_s"), "pred_s": ps,
                     "peak_gb": (n.get("usage") or {}).get("peak_rss_gb"), "pred_gb": pg})
    return {**json.loads((work / f"results-{w}x{h}.json").read_text()), "nodes": rows}


def _f(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def _ratio(a, b) -> str:
    return "-" if a is None or not b else f"{a / b:.2f}"


def markdown(results: list[dict], seconds: float, rescored: bool = False) -> str:
    how = ("measured by `python bench/bench_scale.py --work DIR` in {s:.0f} s, predictions from the cost model "
           "as of `--rescore` ({cpu})" if rescored else "generated by `python bench/bench_scale.py --write` in "
           "{s:.0f} s ({cpu})").format(s=seconds, cpu=cpu_model())
    lines = [HEADING, "",
             f"{how[0].upper() + how[1:]}. The demo's "
             f"recipes with short budgets ({', '.join(f'{s}: ' + ', '.join(f'{k} {v}' for k, v in b.items()) for s, b in BUDGETS.items())}), "
             "one embedded-Ray run per size in a fresh store; measured: the run record (node wall time, peak RSS "
             "of the task's process); predicted: `orchestrator.costmodel` for the same node (what `plan` and the "
             "end table show). Ratios are measured / predicted.", ""]
    for r in results:
        lines += [f"### {r['size']} (run wall {r['run_wall_s']:.0f} s)", "",
                  "| node | time s | predicted s | ratio | peak RSS GB | predicted GB | ratio |",
                  "|---|---|---|---|---|---|---|"]
        for n in r["nodes"]:
            lines.append(f"| {n['node']} | {_f(n['time_s'], '.1f')} | {_f(n['pred_s'], '.1f')} | "
                         f"{_ratio(n['time_s'], n['pred_s'])} | {_f(n['peak_gb'], '.2f')} | {_f(n['pred_gb'], '.2f')} | "
                         f"{_ratio(n['peak_gb'], n['pred_gb'])} |")
        lines.append("")
    if len(results) >= 2:
        a, b = results[0], results[-1]
        lines += ["### Standalone: what the data path decides", "",
                  f"| | {a['size']} | {b['size']} | growth |", "|---|---|---|---|",
                  f"| `python -m workers.train_block` (20 steps) peak RSS, MB | {1e3 * a['train_block_peak_gb']:.0f} | "
                  f"{1e3 * b['train_block_peak_gb']:.0f} | +{1e3 * (b['train_block_peak_gb'] - a['train_block_peak_gb']):.0f} MB |",
                  f"| `python -m workers.partition` wall, s | {a['partition_s']:.1f} | {b['partition_s']:.1f} | "
                  f"{b['partition_s'] / a['partition_s']:.1f}x |", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="160x120,640x480", help="comma-separated WxH image sizes")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--write", action="store_true", help="replace this section of docs/benchmarks.md")
    ap.add_argument("--rescore", action="store_true",
                    help="run nothing: score the measurements kept in --work against the cost model as it is now")
    args = ap.parse_args(argv)
    if args.rescore and args.work is None:
        raise SystemExit("--rescore needs --work (the folder of an earlier run of this benchmark)")
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    results = [score(work, w, h) if args.rescore else run_size(work, w, h) for w, h in sizes]
    if args.rescore:
        seconds = json.loads((work / "seconds.json").read_text())["seconds"]
    else:
        seconds = time.perf_counter() - t0
        (work / "seconds.json").write_text(json.dumps({"seconds": seconds}))
    text = markdown(results, seconds, rescored=args.rescore)
    print(text)
    if args.write:
        write_section(HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
