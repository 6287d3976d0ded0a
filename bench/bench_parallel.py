"""Block-parallel training and orchestration: four ratios, each measured side by side in one run.

1. **Blocks against a monolith** of equal total parameters and compute, on a small procedural city:
   ``workers.train_block`` on a 2x2 partition (four blocks) against the same city as one block (1x1),
   whose hash tables are 4x larger (log2 size + 2), grid and plane resolutions 2x finer, with 4x
   the steps at the same rays per step (so equal rays, and about equal samples, processed in total).
   The five trainings run as one-thread subprocesses two at a time, the monolith in one lane and
   the four blocks one after another in the other, so both see the same machine load. Error is on
   the held-out views (``log.jsonl``); the blocks' PSNR pools their squared errors over their eval
   pixels. Time is training time without the evaluations (``step * rays / rays_per_s``), summed
   over the blocks (the same compute on one core) and, for four workers, the slowest block.
2. **1 against 2 Ray workers**: the path of ``python -m orchestrator run`` (``orchestrator.cli``:
   cache-first pass, embedded Ray, ``orchestrator.dag.Driver``) with the graph cut after
   train_block, on a 2x2 city with embedded Ray of ``num_cpus`` 1 and 2 (``num_cpus: 1`` per
   task), stores seeded with the same cached prefix, so only the four block trainings run.
3. **Orchestration overhead**, from those runs' records: run wall time (driver, Ray start, store,
   task start-up) against the nodes' compute time (their ``wall_s``), and the process's own start.
4. **A cache-hit rerun** of the 2-worker run against that full run.

    python bench/bench_parallel.py            # print the section
    python bench/bench_parallel.py --write    # also (re)write it in docs/benchmarks.md (+ a plot)
    python bench/bench_parallel.py --quick    # a smoke run (tiny sizes; numbers meaningless)

The section is the text from its heading to the next "## " heading; other sections of
docs/benchmarks.md are left as they are.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.docs import DOC, write_section  # noqa: E402

from orchestrator import report  # noqa: E402

HEADING = "## Block-parallel training and orchestration"
PLOT_DIR = ROOT / "docs" / "bench_parallel"
SNAPSHOT = ("orchestrator", "workers", "citymath", "bench")  # what the benchmark runs, copied at its start

SYNTH = {"seed": 3, "width": 64, "height": 48, "supersample": 1, "n_buildings": 10, "n_trees": 10,
         "capture": {"circles": 2, "images_per_circle": 12}}
PARTITION = {"min_block_pixels": 2.0, "min_cameras": 2}
BLOCK = {"steps": 80, "rays_per_batch": 256, "eval_every": 20, "ckpt_every": 0, "eval_max_views": 0,
         "lpips": True, "grid_resolution": 32, "triplane_resolution": 64, "grid_log2_hashmap_size": 13,
         "plane_log2_hashmap_size": 13, "occupancy_resolution": 32, "samples": 64}
RAY_TRAIN = {"steps": 40, "eval_every": 20, "ckpt_every": 20, "lpips": False}
QUICK = {"steps": 8, "eval_every": 4, "rays_per_batch": 128}


def load_avg() -> str:
    return " ".join(f"{v:.2f}" for v in os.getloadavg())


def monolith(block: dict, n_blocks: int) -> dict:
    """The one-block recipe of equal parameters and compute: tables x n_blocks, resolutions x
    sqrt(n_blocks) (the core cell is that much wider), steps x n_blocks at the same batch."""
    k = {4: 2, 1: 0, 16: 4}[n_blocks]  # log2 of the table growth
    side = 2 ** (k // 2)
    return {**block, "steps": block["steps"] * n_blocks, "eval_every": block["eval_every"] * n_blocks,
            "grid_resolution": block["grid_resolution"] * side, "triplane_resolution": block["triplane_resolution"] * side,
            "grid_log2_hashmap_size": block["grid_log2_hashmap_size"] + k,
            "plane_log2_hashmap_size": block["plane_log2_hashmap_size"] + k}


# ------------------------------------------------------------------------------- 1. blocks vs one

def prepare(work: Path, synth_recipe: dict) -> dict[str, Path]:
    from workers import ingest, partition, synth
    from workers.common import parse

    synth.run(parse(synth.Recipe, synth_recipe, "synth"), {}, work / "synth")
    ingest.run(parse(ingest.Recipe, {}, "ingest"), {"source": work / "synth"}, work / "scene")
    out = {"scene": work / "scene"}
    for name, grid in (("p22", [2, 2]), ("p11", [1, 1])):
        partition.run(parse(partition.Recipe, {**PARTITION, "grid": grid}, "partition"), {"scene": work / "scene"},
                      work / name)
        out[name] = work / name
    return out


def _blocks(part: Path) -> list[str]:
    pj = json.loads((part / "partition.json").read_text())
    return [b["id"] for b in pj["blocks"] if b["level"] == 0]


def _train_cmd(data, part: str, block: str, recipe: dict, out: Path) -> list[str]:
    cfg = out.with_suffix(".yaml")
    cfg.write_text(yaml.safe_dump(recipe))
    return [sys.executable, "-m", "workers.train_block", "--scene", str(data["scene"]), "--partition",
            str(data[part]), "--block", block, "--out", str(out), "--config", str(cfg), "--threads", "1"]


def run_lanes(jobs: list[tuple[str, list[str]]], lanes: int, logdir: Path) -> dict[str, float]:
    """Run commands ``lanes`` at a time, in order; returns each one's wall seconds."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    pending, running, walls = list(jobs), {}, {}
    while pending or running:
        while pending and len(running) < lanes:
            name, cmd = pending.pop(0)
            log = open(logdir / f"{name}.log", "w")
            running[name] = (subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT),
                             time.perf_counter(), log)
        time.sleep(0.2)
        for name in list(running):
            p, t0, log = running[name]
            if p.poll() is not None:
                log.close()
                if p.returncode != 0:
                    raise RuntimeError(f"{name} failed ({p.returncode}); see {logdir / (name + '.log')}")
                walls[name] = time.perf_counter() - t0
                del running[name]
    return walls


def _params(folder: Path) -> int:
    from safetensors import safe_open

    with safe_open(str(folder / "model.safetensors"), framework="pt") as f:
        return sum(_numel(f.get_slice(k).get_shape()) for k in f.keys() if not k.startswith("occupancy."))


def _numel(shape) -> int:
    n = 1
    for s in shape:
        n *= int(s)
    return n


def _curve(folder: Path, rays_per_batch: int) -> list[dict]:
    pts = report.read_curve((folder / "log.jsonl").read_text(), rays_per_batch)
    for p in pts:
        p["samples"] = p["step"] * rays_per_batch * (p.get("samples_per_ray") or 0.0)
    return pts


def _interp(xs: list[float], ys: list[float], x: float) -> float | None:
    if not xs or x < xs[0] or x > xs[-1]:
        return None
    for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
        if x0 <= x <= x1:
            return y0 if x1 == x0 else y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return ys[-1]


def _time_to(xs: list[float], ys: list[float], target: float) -> float | None:
    """First x at which the piecewise-linear curve reaches ``target`` (None: never)."""
    for i, (x, y) in enumerate(zip(xs, ys)):
        if y >= target:
            if i == 0:
                return x
            x0, y0 = xs[i - 1], ys[i - 1]
            return x0 + (x - x0) * (target - y0) / (y - y0)
    return None


def constant_colour_psnr(scene: Path, part: Path, blocks: list[str], recipe: dict) -> float:
    """PSNR of predicting each block's mean training colour on its eval pixels, pooled over the
    blocks as the training logs pool theirs: the level a model must beat to have learned anything."""
    from citymath.metrics import mse_to_psnr
    from workers import blockdata, train_block
    from workers.common import parse

    se, n = 0.0, 0
    for b in blocks:
        rec = parse(train_block.Recipe, {**recipe, "block": b}, "train")
        data = blockdata.gather(scene, part, b, rec, log=lambda s: None)
        rays, evals = data.rays, data.evals
        mean = rays.pixels.rgb8.float().mean(0) / 255.0
        for v in evals:
            se += float(((v.image[v.mask] - mean) ** 2).sum())
            n += int(v.mask.sum()) * 3
    return mse_to_psnr(se / n) if n else float("nan")


def bench_blocks_vs_monolith(work: Path, quick: bool) -> dict:
    block = {**BLOCK, **(QUICK if quick else {})}
    work.mkdir(parents=True, exist_ok=True)
    data = prepare(work, SYNTH)
    ids = _blocks(data["p22"])
    mono = monolith(block, len(ids))
    jobs = [("monolith", _train_cmd(data, "p11", _blocks(data["p11"])[0], mono, work / "out_monolith"))]
    jobs += [(b, _train_cmd(data, "p22", b, block, work / f"out_{b}")) for b in ids]
    load0 = load_avg()
    t0 = time.perf_counter()
    walls = run_lanes(jobs, 2, work)
    elapsed = time.perf_counter() - t0
    rpb = block["rays_per_batch"]
    curves = {b: _curve(work / f"out_{b}", rpb) for b in ids}
    agg = report.aggregate_curves(curves)
    for row in agg:
        row["samples"] = sum(next(p for p in curves[b] if p["step"] == row["step"])["samples"] for b in ids)
        row["train_s_max"] = max(next(p for p in curves[b] if p["step"] == row["step"])["train_s"] for b in ids)
    mc = _curve(work / "out_monolith", rpb)
    have_cpu = all(r.get("sum_cpu_s") is not None for r in agg) and all(p.get("cpu_s") is not None for p in mc)
    # the blocks' step k is the monolith's step n*k: same compute
    n = len(ids)
    res = {"blocks": ids, "block_recipe": block, "monolith_recipe": mono, "load_before": load0,
           "load_after": load_avg(), "elapsed_s": elapsed, "process_wall_s": walls,
           "params_blocks": sum(_params(work / f"out_{b}") for b in ids),
           "params_monolith": _params(work / "out_monolith"),
           "blocks_curve": agg, "monolith_curve": mc,
           "rays_blocks": n * block["steps"] * rpb, "rays_monolith": mono["steps"] * rpb,
           "samples_blocks": agg[-1]["samples"], "samples_monolith": mc[-1]["samples"],
           "train_s_blocks": agg[-1]["train_s"], "train_s_blocks_max": agg[-1]["train_s_max"],
           "train_s_monolith": mc[-1]["train_s"],
           "wall_s_blocks": sum(walls[b] for b in ids), "wall_s_monolith": walls["monolith"],
           "final_psnr_blocks": agg[-1]["psnr"], "final_psnr_monolith": mc[-1]["psnr"],
           "final_ssim_blocks": agg[-1]["ssim"], "final_ssim_monolith": mc[-1]["ssim"],
           "final_lpips_blocks": agg[-1]["lpips"], "final_lpips_monolith": mc[-1]["lpips"]}
    res["baseline_psnr_blocks"] = constant_colour_psnr(data["scene"], data["p22"], ids, block)
    res["baseline_psnr_monolith"] = constant_colour_psnr(data["scene"], data["p11"], _blocks(data["p11"]), mono)
    bx, by = [r["train_s"] for r in agg], [r["psnr"] for r in agg]
    bxm = [r["train_s_max"] for r in agg]
    mx, my = [p["train_s"] for p in mc], [p["psnr"] for p in mc]
    target = min(max(by), max(my))
    res["target_psnr"] = target
    res["time_to_target_blocks"] = _time_to(bx, by, target)
    res["time_to_target_blocks_parallel"] = _time_to(bxm, by, target)
    res["time_to_target_monolith"] = _time_to(mx, my, target)
    if have_cpu:  # process CPU time: what the training cost, whatever else the machine ran
        cx, cm = [r["sum_cpu_s"] for r in agg], [p["cpu_s"] for p in mc]
        res.update(cpu_s_blocks=cx[-1], cpu_s_monolith=cm[-1], time_to_target_blocks_cpu=_time_to(cx, by, target),
                   time_to_target_monolith_cpu=_time_to(cm, my, target))
        c_same = min(cx[-1], cm[-1])
        res.update(same_cpu_s=c_same, psnr_at_same_cpu_blocks=_interp([0.0] + cx, [by[0]] + by, c_same),
                   psnr_at_same_cpu_monolith=_interp(cm, my, c_same))
    t_same = min(bx[-1], mx[-1])
    res["same_time_s"] = t_same
    res["psnr_at_same_time_blocks"] = _interp([0.0] + bx, [by[0]] + by, t_same) if t_same >= bx[0] else None
    res["psnr_at_same_time_monolith"] = _interp(mx, my, t_same)
    s_same = min(res["samples_blocks"], res["samples_monolith"])
    res["same_samples"] = s_same
    res["psnr_at_same_samples_blocks"] = _interp([r["samples"] for r in agg], by, s_same)
    res["psnr_at_same_samples_monolith"] = _interp([p["samples"] for p in mc], my, s_same)
    return res


def plot_blocks_vs_monolith(res: dict, path: Path) -> Path:
    plt = report.pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    agg, mc = res["blocks_curve"], res["monolith_curve"]
    for ax, m in zip(axes, ("psnr", "ssim", "lpips")):
        if all(r.get(m) is not None for r in agg):
            ax.plot([r["train_s"] for r in agg], [r[m] for r in agg], "-o", label=f"{len(res['blocks'])} blocks, summed time (1 core)")
            ax.plot([r["train_s_max"] for r in agg], [r[m] for r in agg], "--o", label=f"{len(res['blocks'])} blocks on {len(res['blocks'])} workers")
        if all(p.get(m) is not None for p in mc):
            ax.plot([p["train_s"] for p in mc], [p[m] for p in mc], "-s", label="monolith (equal params, compute)")
        ax.set_xlabel("training time (s, evaluations excluded)")
        ax.set_ylabel(m.upper())
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("Block-parallel against monolithic training, held-out views", fontsize=10)
    fig.tight_layout()
    return report.save_figure(fig, path)


# ------------------------------------------------------------------------- 2-4. Ray and the store

def _config(work: Path, name: str, workers: int, train: dict) -> Path:
    cfg = {"name": name, "source": {"kind": "synth", "synth": SYNTH}, "partition": {**PARTITION, "grid": [2, 2]},
           "train": train, "store": {"url": f"store_{name}"},
           "ray": {"num_cpus": workers, "dashboard": False}, "resources": {"train_block": {"num_cpus": 1}}}
    path = work / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _latest_run(store_dir: Path) -> dict:
    from orchestrator.store import Store

    runs = [r for r in Store(str(store_dir)).list_runs() if r["run_id"].startswith("run-")]
    return runs[-1]


def list_schedule(durations: list[float], workers: int) -> float:
    """Makespan of greedy list scheduling (in the given order) on ``workers`` identical workers."""
    free = [0.0] * workers
    for d in durations:
        i = free.index(min(free))
        free[i] += d
    return max(free) if durations else 0.0


def _run_stats(rec: dict, workers: int, proc_wall: float) -> dict:
    nodes = rec["nodes"].values()
    done = [n for n in nodes if n["state"] == "done"]
    compute = sum(n["wall_s"] for n in done)
    run_wall = rec["finished"] - rec["created"]
    ideal = list_schedule([n["wall_s"] for n in done], workers)
    return {"run_id": rec["run_id"], "workers": workers, "process_wall_s": proc_wall, "run_wall_s": run_wall,
            "done": len(done), "cached": sum(n["state"] == "cached" for n in nodes), "compute_s": compute,
            "ideal_makespan_s": ideal, "overhead_s": run_wall - ideal,
            "overhead_share": (run_wall - ideal) / run_wall if run_wall > 0 else None,
            "process_start_s": proc_wall - run_wall,
            "mean_node_s": compute / len(done) if done else None}


def ray_run(cfg_path: str, prefix_only: bool = False) -> int:
    """``python -m orchestrator run`` (``orchestrator.cli.run_graph``: cache-first pass without Ray,
    then embedded Ray and the driver) with the graph cut after train_block: the stages this
    benchmark times. ``prefix_only``: synth, ingest and partition in-process (what ``plan``
    computes)."""
    from orchestrator import cli, config, monitor

    cfg, base = config.load(cfg_path)
    store = cli.open_store(cfg, base)
    run_id = f"{'prefix' if prefix_only else 'run'}-{cfg.name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    store.begin_run(run_id, {"config": str(Path(cfg_path).resolve()), "graph": "through train_block (bench)"})
    t0 = time.time()
    stages = ("synth", "ingest", "partition") + (() if prefix_only else ("train_block",))
    runs, _, _ = cli.run_graph(cfg, base, store, run_id, use_ray=not prefix_only, stages=stages,
                               progress=False)
    ok = all(r.state.value in ("done", "cached") for r in runs.values())
    store.finish_run(run_id, "succeeded" if ok else "failed")
    print(monitor.summary(runs, time.time() - t0))
    return 0 if ok else 1


def _bench_cli(args: list[str], logdir: Path, name: str) -> float:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    env.pop("RAY_ADDRESS", None)
    t0 = time.perf_counter()
    with open(logdir / f"{name}.log", "w") as log:
        p = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args], stdout=log,
                           stderr=subprocess.STDOUT, env=env, cwd=ROOT, timeout=1800)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({p.returncode}); see {logdir / (name + '.log')}")
    return wall


def bench_ray(work: Path, quick: bool) -> dict:
    train = {**BLOCK, **RAY_TRAIN, **(QUICK if quick else {})}
    work.mkdir(parents=True, exist_ok=True)
    cfgs = {w: _config(work, f"w{w}", w, train) for w in (1, 2)}
    # one cached prefix (synth, ingest, partition) for both stores
    t_plan = _bench_cli(["--ray-run", str(cfgs[1]), "--prefix-only"], work, "prefix")
    shutil.move(work / "store_w1", work / "store_prefix")
    out: dict = {"train_recipe": train, "prefix_process_s": t_plan, "load": {}, "retries": []}
    for w in (1, 2):
        for attempt in (1, 2):  # a Ray that dies under us (another user's `ray stop`) gets one retry
            shutil.rmtree(work / f"store_w{w}", ignore_errors=True)
            shutil.copytree(work / "store_prefix", work / f"store_w{w}")  # no checkpoints of a failed try
            out["load"][f"w{w}_before"] = load_avg()
            try:
                wall = _bench_cli(["--ray-run", str(cfgs[w])], work, f"run_w{w}" + ("" if attempt == 1 else "_retry"))
                break
            except RuntimeError as e:
                if attempt == 2:
                    raise
                out["retries"].append(f"w{w}: {e}")
                print(f"retrying: {e}", file=sys.stderr)
        out[f"w{w}"] = _run_stats(_latest_run(work / f"store_w{w}"), w, wall)
    out["load"]["cached_before"] = load_avg()
    wall = _bench_cli(["--ray-run", str(cfgs[2])], work, "rerun_w2")
    out["cached"] = _run_stats(_latest_run(work / "store_w2"), 2, wall)
    out["load"]["after"] = load_avg()
    from orchestrator.store import Store

    st = Store(str(work / "store_w2"))
    full = [r for r in st.list_runs() if r["run_id"] == out["w2"]["run_id"]][0]
    out["report"] = str(report.write_report(st, full, work / "report_w2", work_precision=False))
    return out


# ------------------------------------------------------------------------------------- output

def _f(v, d=2) -> str:
    return "n/a" if v is None else f"{v:.{d}f}"


def _ratio(a, b, d=2) -> str:
    return "n/a" if a is None or b is None or b == 0 else f"{a / b:.{d}f}"


def section(a: dict, r: dict, argv: list[str], total_s: float, plot: str | None, wp: dict | None = None) -> str:
    import torch

    n = len(a["blocks"])
    b, m = a["block_recipe"], a["monolith_recipe"]
    w1, w2, c = r["w1"], r["w2"], r["cached"]
    lines = [
        HEADING, "",
        f"Generated by `python bench/bench_parallel.py {' '.join(argv)}` in {total_s:.0f} s "
        f"(torch {torch.__version__}, {platform.machine()}, {os.cpu_count()} CPUs shared with other work; "
        f"load average (1, 5, 15 min) {a['load_before']} at the start, {r['load']['after']} at the end). "
        "Every ratio is measured side by side in this one run.", "",
        f"### Blocks against one monolithic model ({n} blocks of a 2x2 grid vs 1x1)", "",
        f"Procedural city: {SYNTH['capture']['circles'] * SYNTH['capture']['images_per_circle']} aerial views at "
        f"{SYNTH['width']}x{SYNTH['height']} (every 8th held out). Blocks: grid {b['grid_resolution']}, planes "
        f"{b['triplane_resolution']}, hash tables 2^{b['grid_log2_hashmap_size']}, {b['steps']} steps; monolith: "
        f"grid {m['grid_resolution']}, planes {m['triplane_resolution']}, tables 2^{m['grid_log2_hashmap_size']}, "
        f"{m['steps']} steps; {b['rays_per_batch']} rays per step, {b['samples']} samples per contracted edge, "
        "one thread each, the monolith and the blocks in two lanes at the same time. "
        "PSNR/SSIM/LPIPS on the held-out views (blocks: pooled over each block's own eval pixels, which "
        "overlap where a ray crosses several prisms; monolith: every pixel once). Time: training time, "
        "evaluations excluded.", "",
        "| | blocks | monolith | ratio (monolith / blocks) |", "|---|---|---|---|",
        f"| parameters | {a['params_blocks']:,} | {a['params_monolith']:,} | {_ratio(a['params_monolith'], a['params_blocks'])} |",
        f"| rays processed | {a['rays_blocks']:,} | {a['rays_monolith']:,} | {_ratio(a['rays_monolith'], a['rays_blocks'])} |",
        f"| samples processed | {a['samples_blocks']:,.0f} | {a['samples_monolith']:,.0f} | {_ratio(a['samples_monolith'], a['samples_blocks'])} |",
        f"| training time, s (blocks summed) | {_f(a['train_s_blocks'], 1)} | {_f(a['train_s_monolith'], 1)} | {_ratio(a['train_s_monolith'], a['train_s_blocks'])} |",
        f"| training time, s ({n} workers: slowest block) | {_f(a['train_s_blocks_max'], 1)} | {_f(a['train_s_monolith'], 1)} | {_ratio(a['train_s_monolith'], a['train_s_blocks_max'])} |",
        f"| process wall time incl. set-up and evals, s (summed) | {_f(a['wall_s_blocks'], 1)} | {_f(a['wall_s_monolith'], 1)} | {_ratio(a['wall_s_monolith'], a['wall_s_blocks'])} |",
        f"| final PSNR, dB | {_f(a['final_psnr_blocks'])} | {_f(a['final_psnr_monolith'])} | {_f(None if a['final_psnr_monolith'] is None else a['final_psnr_monolith'] - a['final_psnr_blocks'])} dB |",
        f"| constant colour (mean training colour) on the same pixels, dB | {_f(a['baseline_psnr_blocks'])} | "
        f"{_f(a['baseline_psnr_monolith'])} | |",
        f"| final SSIM | {_f(a['final_ssim_blocks'], 3)} | {_f(a['final_ssim_monolith'], 3)} | |",
        f"| final LPIPS | {_f(a['final_lpips_blocks'], 3)} | {_f(a['final_lpips_monolith'], 3)} | |",
        f"| time to {a['target_psnr']:.2f} dB (the best PSNR both reach), s, blocks summed | "
        f"{_f(a['time_to_target_blocks'], 1)} | {_f(a['time_to_target_monolith'], 1)} | "
        f"{_ratio(a['time_to_target_monolith'], a['time_to_target_blocks'])} |",
        f"| ... on {n} workers | {_f(a['time_to_target_blocks_parallel'], 1)} | {_f(a['time_to_target_monolith'], 1)} | "
        f"{_ratio(a['time_to_target_monolith'], a['time_to_target_blocks_parallel'])} |",
        f"| PSNR at the same training time ({a['same_time_s']:.1f} s), dB | {_f(a['psnr_at_same_time_blocks'])} | "
        f"{_f(a['psnr_at_same_time_monolith'])} | "
        f"{_f(None if None in (a['psnr_at_same_time_blocks'], a['psnr_at_same_time_monolith']) else a['psnr_at_same_time_monolith'] - a['psnr_at_same_time_blocks'])} dB |",
        *([f"| process CPU time (training and evals), s | {_f(a['cpu_s_blocks'], 1)} | {_f(a['cpu_s_monolith'], 1)} | "
           f"{_ratio(a['cpu_s_monolith'], a['cpu_s_blocks'])} |",
           f"| CPU time to {a['target_psnr']:.2f} dB, s | {_f(a['time_to_target_blocks_cpu'], 1)} | "
           f"{_f(a['time_to_target_monolith_cpu'], 1)} | {_ratio(a['time_to_target_monolith_cpu'], a['time_to_target_blocks_cpu'])} |",
           f"| PSNR at the same CPU time ({a['same_cpu_s']:.1f} s), dB | {_f(a['psnr_at_same_cpu_blocks'])} | "
           f"{_f(a['psnr_at_same_cpu_monolith'])} | "
           f"{_f(None if None in (a['psnr_at_same_cpu_blocks'], a['psnr_at_same_cpu_monolith']) else a['psnr_at_same_cpu_monolith'] - a['psnr_at_same_cpu_blocks'])} dB |"]
          if "cpu_s_blocks" in a else []),
        f"| PSNR at the same samples processed, dB | {_f(a['psnr_at_same_samples_blocks'])} | "
        f"{_f(a['psnr_at_same_samples_monolith'])} | "
        f"{_f(None if None in (a['psnr_at_same_samples_blocks'], a['psnr_at_same_samples_monolith']) else a['psnr_at_same_samples_monolith'] - a['psnr_at_same_samples_blocks'])} dB |",
        "",
        *(["**Read with care:** both models end within 3 dB of the constant colour on these pixels: at "
            f"this budget ({a['rays_blocks']:,} rays in all) training has only begun, so the PSNR ratios are "
            "early-training ratios; the parameter, ray, sample and time ratios hold as measured.", ""]
          if max(a["final_psnr_blocks"], a["final_psnr_monolith"]) < max(a["baseline_psnr_blocks"], a["baseline_psnr_monolith"]) + 3
          else []),
        "Curves (step: blocks PSNR / monolith PSNR at the same total rays): "
        + ", ".join(f"{row['step']}: {_f(row['psnr'])} / {_f(mp['psnr'])}"
                    for row, mp in zip(a["blocks_curve"], a["monolith_curve"])) + ".", "",
    ]
    if plot:
        lines += [f"![blocks against monolith]({plot})", ""]
    lines += [
        "### 1 against 2 Ray workers, orchestration overhead, cache-hit rerun", "",
        f"The path of `python -m orchestrator run` (cache-first pass without Ray, embedded Ray, the driver, "
        "the store) with the graph cut after train_block, on the same city as a 2x2 grid "
        f"({r['train_recipe']['steps']} steps per block, {r['train_recipe']['rays_per_batch']} rays per step, "
        f"checkpoints into the store every {r['train_recipe']['ckpt_every']}), embedded Ray with `num_cpus` 1 and 2 "
        "and `num_cpus: 1` per task; both stores start from the same cached prefix (synth, ingest, partition), "
        "so each run computes the four blocks. Run wall: the run record's span "
        "(from before Ray starts to after it stops); ideal: greedy list schedule of the measured node "
        "times on the workers; overhead: run wall - ideal (driver, Ray start-up, worker imports, store "
        "I/O, scheduling); process start: Python and imports before the run record opens.", "",
        "| | 1 worker | 2 workers | cache-hit rerun (2) |", "|---|---|---|---|",
        f"| load average before | {r['load']['w1_before']} | {r['load']['w2_before']} | {r['load']['cached_before']} |",
        f"| nodes computed / cached | {w1['done']} / {w1['cached']} | {w2['done']} / {w2['cached']} | {c['done']} / {c['cached']} |",
        f"| process wall, s | {_f(w1['process_wall_s'], 1)} | {_f(w2['process_wall_s'], 1)} | {_f(c['process_wall_s'], 1)} |",
        f"| run wall (record), s | {_f(w1['run_wall_s'], 1)} | {_f(w2['run_wall_s'], 1)} | {_f(c['run_wall_s'], 2)} |",
        f"| node compute, summed, s | {_f(w1['compute_s'], 1)} | {_f(w2['compute_s'], 1)} | {_f(c['compute_s'], 1)} |",
        f"| mean block compute, s | {_f(w1['mean_node_s'], 1)} | {_f(w2['mean_node_s'], 1)} | |",
        f"| ideal makespan, s | {_f(w1['ideal_makespan_s'], 1)} | {_f(w2['ideal_makespan_s'], 1)} | 0 |",
        f"| orchestration overhead, s (share of run wall) | {_f(w1['overhead_s'], 1)} ({_f(100 * w1['overhead_share'], 0)} %) | "
        f"{_f(w2['overhead_s'], 1)} ({_f(100 * w2['overhead_share'], 0)} %) | {_f(c['run_wall_s'], 2)} (100 %) |",
        f"| process start before the run record, s | {_f(w1['process_start_s'], 1)} | {_f(w2['process_start_s'], 1)} | {_f(c['process_start_s'], 1)} |",
        "",
        f"Speed-up of 2 workers over 1: run wall {_ratio(w1['run_wall_s'], w2['run_wall_s'])}x, process wall "
        f"{_ratio(w1['process_wall_s'], w2['process_wall_s'])}x; a block's compute took "
        f"{_ratio(w2['mean_node_s'], w1['mean_node_s'])}x as long with two running at once. "
        f"Cache-hit rerun against the full 2-worker run: process wall {_ratio(w2['process_wall_s'], c['process_wall_s'], 1)}x "
        f"faster, run record {_ratio(w2['run_wall_s'], c['run_wall_s'], 0)}x (no Ray: every node is found in the store).",
        "",
        *([f"Retried after Ray died under the run (another process on the machine): {'; '.join(r['retries'])}.", ""]
          if r.get("retries") else []),
    ]
    if wp:
        from bench import bench_work_precision as bwp

        lines += ["### Work-precision of a trained block (what `orchestrator report` draws)", "",
                  f"Block {a['blocks'][0]} of the 2x2 run above.", "",
                  bwp.markdown(wp, "bench_parallel" if plot else None)]
    return "\n".join(lines)


def write_plots(a: dict, wp: dict | None) -> str:
    """The section's PNGs into docs/bench_parallel/ (only with the section, so they always match it)."""
    PLOT_DIR.mkdir(parents=True, exist_ok=True)
    plot_blocks_vs_monolith(a, PLOT_DIR / "blocks_vs_monolith.png")
    if wp:
        report.plot_render_work_precision(wp.get("render"), PLOT_DIR / "render_work_precision.png")
        report.plot_bake_work_precision(wp.get("bake"), PLOT_DIR / "bake_work_precision.png")
    return "bench_parallel/blocks_vs_monolith.png"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="(re)write the section in docs/benchmarks.md")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke run)")
    ap.add_argument("--work", type=Path, help="work folder (default: a temporary one, removed)")
    ap.add_argument("--only", choices=("blocks", "ray"), help="run one part")
    ap.add_argument("--ray-run", metavar="CONFIG", help=argparse.SUPPRESS)  # the timed run, a subprocess
    ap.add_argument("--prefix-only", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--doc-root", type=Path, help=argparse.SUPPRESS)  # set when running from the snapshot
    ap.add_argument("--from-results", type=Path, help="rewrite the section from a results.json of an earlier run")
    args = ap.parse_args(argv)
    if args.ray_run:
        return ray_run(args.ray_run, args.prefix_only)
    if args.from_results:
        res = json.loads(args.from_results.read_text())
        plot = write_plots(res["blocks"], res.get("work_precision")) if args.write else None
        text = section(res["blocks"], res["ray"], res.get("shown", ["--write"]), res["total_s"], plot,
                       res.get("work_precision"))
        print(text)
        if args.write:
            write_section(HEADING, text, DOC)
        return 0
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_parallel_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.doc_root is None:
        # The tree is edited while we measure (other people's work): run a frozen copy of the code,
        # so every run of the comparison sees the same stages, cache keys and C++ kernel.
        snap = work / "src"
        shutil.rmtree(snap, ignore_errors=True)
        for d in SNAPSHOT:
            shutil.copytree(ROOT / d, snap / d, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        env = {**os.environ, "PYTHONPATH": str(snap)}
        cmd = [sys.executable, str(snap / "bench" / Path(__file__).name), *argv, "--work", str(work),
               "--doc-root", str(ROOT)]
        try:
            return subprocess.run(cmd, env=env, cwd=snap).returncode
        finally:
            if args.work is None:
                shutil.rmtree(work, ignore_errors=True)
    global PLOT_DIR
    doc, PLOT_DIR = args.doc_root / "docs" / "benchmarks.md", args.doc_root / "docs" / "bench_parallel"
    shown = [x for x in ("--write", "--quick") if getattr(args, x[2:])] + (["--only", args.only] if args.only else [])
    from citymath import hashgrid

    hashgrid.load_extension()  # build the (frozen) C++ kernel before anything is timed
    t0 = time.perf_counter()
    a = bench_blocks_vs_monolith(work / "blocks", args.quick) if args.only != "ray" else None
    print(f"blocks vs monolith: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    wp = None
    if a is not None:
        from bench import bench_work_precision as bwp

        blocks = work / "blocks"
        wp = bwp.measure(blocks / f"out_{a['blocks'][0]}", blocks / "scene", blocks / "p22", work / "wp")
        print(f"work-precision: done at {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    (work / "results.json").write_text(json.dumps({"blocks": a, "work_precision": wp}, indent=1, default=str))
    r = bench_ray(work / "ray", args.quick) if args.only != "blocks" else None
    total = time.perf_counter() - t0
    (work / "results.json").write_text(json.dumps({"blocks": a, "ray": r, "work_precision": wp, "total_s": total,
                                                   "shown": shown}, indent=1, default=str))
    print(f"results: {work / 'results.json'}", file=sys.stderr)
    if a is None or r is None:
        print(json.dumps({"blocks": a, "ray": r}, indent=1, default=str))
        return 0
    plot = write_plots(a, wp) if args.write else None
    text = section(a, r, shown, total, plot, wp)
    print(text)
    if args.write:
        write_section(HEADING, text, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
