"""``python -m orchestrator report CONFIG [--run RUN]``: a run's errors against run time, as a page.

``write_report(store, run_record, out_dir)`` writes a self-contained folder that opens from disk
(no external URL, no script):

    index.html   the page: every plot below, with its table
    *.png        the plots (matplotlib, Agg backend)
    report.json  the table every plot is drawn from (``FORMAT``)

What it shows (docs/design.md §12.2), each section from what the run's records hold, else a line
saying "not in this run":

* **Error against wall time per block**: PSNR, SSIM and LPIPS on the held-out views from each
  training node's ``log.jsonl`` (``train_block``, ``lod_distill``, ``refine``: any node whose output
  has one) against that node's wall time (its own clock, evaluations included).
* **Per stage**: the same errors aggregated over a stage's nodes at each common evaluation step
  (PSNR pooled over the nodes' eval pixels when the log has ``psnr_pooled`` and ``eval_pixels``,
  else the mean; SSIM and LPIPS means), drawn on the run's time axis, and the stages' timeline.
  Run records hold each node's compute time (``wall_s``) but no start time, so unless a node record
  carries ``started`` / ``ended`` (epoch seconds) the timeline is the *critical-path schedule*: each
  node starts when its inputs (matched by digest) are done and lasts its measured ``wall_s``;
  cache hits last 0.
* **Baked against trained**: per bake node, PSNR of the baked block against the trained field, and
  of each against the photos (``workers.bake`` metrics), beside the training log's final PSNR; the
  scene-level numbers of ``package`` (its reference renderer on held-out views).
* **Browser against reference**: rows of ``{"view", "psnr"}`` in a node's metrics under
  ``browser_vs_reference`` (or a ``browser_vs_reference.json`` file in its output), e.g. from a
  WebGL2 check; views in package's ``report.json`` that carry ``psnr_browser_vs_reference``.
* **Sizes**: bytes of every node's output tree (the store's manifest sizes), bake bytes and VRAM.
* **Orchestration overhead**: the run record's wall time against the nodes' compute time.
* **Work-precision, rendering**: one trained submodel of the run re-rendered on its held-out rays
  at several samples per ray (``SubModel.step = 4 / samples``): error against a render at 8x the
  trained samples and against the photos, and the time per ray (``render_work_precision``).
* **Work-precision, bake**: bake error against grid resolution and bytes, from the run's bake
  nodes plus any sweep rows passed in ``extra["bake_sweep"]`` (``bench/bench_work_precision.py``).
"""

from __future__ import annotations

import html
import json
import math
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

from citymath.metrics import mse_to_psnr
from orchestrator import plan as planmod

FORMAT = "cityweb.report/1"
METRICS = ("psnr", "ssim", "lpips")
CURVE_KEYS = ("step", "wall_s", "cpu_s", "loss", "eval_views", "rays_per_s", "samples_per_ray")
NOT_IN_RUN = "not in this run"

__all__ = ["write_report", "collect", "read_curve", "aggregate_curves", "schedule",
           "render_work_precision", "plot_bake_work_precision", "plot_render_work_precision", "FORMAT"]


# ------------------------------------------------------------------------------------ reading

def _tree(store, digest: str | None):
    if not digest:
        return None
    try:
        return store.open_tree(digest)
    except Exception:  # noqa: BLE001 - a collected or corrupt output: the report says so
        return None


def _file(store, tree, name: str) -> bytes | None:
    if tree is None or name not in tree.files:
        return None
    try:
        return store.get_bytes(tree.files[name].digest)
    except Exception:  # noqa: BLE001
        return None


def _json_file(store, tree, name: str) -> Any:
    data = _file(store, tree, name)
    if data is None:
        return None
    try:
        return json.loads(data)
    except ValueError:
        return None


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v) if math.isfinite(v) else None


# metric names in the logs of the training stages -> the report's names (refine logs the level-0
# composite as ``l0_*``; lod_distill and refine tag evaluation lines ``"event": "eval"``)
ALIASES = {"psnr": ("psnr", "l0_psnr"), "ssim": ("ssim", "l0_ssim"), "lpips": ("lpips", "l0_lpips"),
           "psnr_pooled": ("psnr_pooled", "l0_psnr_pooled"), "eval_pixels": ("eval_pixels", "l0_pixels", "pixels"),
           "seam_psnr": ("l0_seam_psnr",), "fidelity_psnr": ("fidelity_psnr",),
           "psnr_fit": ("psnr_fit", "l0_psnr_fit"), "seam_psnr_fit": ("l0_seam_psnr_fit",)}


def read_curve(text: str, rays_per_batch: int | None = None) -> list[dict]:
    """The evaluation lines of a ``log.jsonl`` (no ``event`` or ``"event": "eval"``, and a PSNR
    under one of its ``ALIASES``), with ``CURVE_KEYS`` (aliases resolved) plus ``phase``/``tag``
    where logged, and ``train_s`` (training time without evaluations: ``step * rays_per_batch /
    rays_per_s``) when ``rays_per_batch`` is given and the line has ``rays_per_s``."""
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            obj = json.loads(line)
        except ValueError:
            continue
        if not isinstance(obj, dict) or obj.get("event", "eval") != "eval":
            continue
        if not any(k in obj for k in ALIASES["psnr"]):
            continue
        pt = {k: obj.get(k) for k in CURVE_KEYS if k in obj}
        for name, keys in ALIASES.items():
            for k in keys:
                if k in obj:
                    pt[name] = obj[k]
                    break
        for k in ("phase", "tag"):
            if k in obj:
                pt[k] = obj[k]
        rps = _num(obj.get("rays_per_s"))
        if rays_per_batch and rps and _num(obj.get("step")) is not None:
            pt["train_s"] = obj["step"] * rays_per_batch / rps
        out.append(pt)
    return out


def _pool_psnr(points: list[dict]) -> float | None:
    """PSNR of the pooled squared error of several nodes' eval pixels (else the mean PSNR)."""
    if all(_num(p.get("psnr_pooled")) is not None and _num(p.get("eval_pixels")) for p in points):
        px = sum(p["eval_pixels"] for p in points)
        mse = sum(p["eval_pixels"] * 10 ** (-p["psnr_pooled"] / 10) for p in points) / px
        return mse_to_psnr(mse)
    vals = [_num(p.get("psnr")) for p in points]
    vals = [v for v in vals if v is not None]
    return sum(vals) / len(vals) if vals else None


def aggregate_curves(curves: Mapping[str, list[dict]], offsets: Mapping[str, float] | None = None) -> list[dict]:
    """One curve for several nodes' curves (a stage): at every step all of them evaluated, the
    pooled PSNR, mean SSIM / LPIPS, the slowest node's ``wall_s`` (they run in parallel; plus its
    ``offsets`` start when given: ``t_run``), their summed ``wall_s`` (``sum_wall_s``, the serial
    equivalent), summed process CPU time ``cpu_s`` where logged (``sum_cpu_s``) and summed
    ``train_s``. A single node's curve is returned as it is (its steps may repeat across phases)."""
    if not curves:
        return []
    if len(curves) == 1:  # one node (refine): its own points, however its steps repeat across phases
        (name, pts), = curves.items()
        off = (offsets or {}).get(name, 0.0) or 0.0
        return [{**p, "n": 1, "sum_wall_s": p.get("wall_s"), "sum_cpu_s": p.get("cpu_s"),
                 **({"t_run": off + (_num(p.get("wall_s")) or 0.0)} if offsets is not None else {})} for p in pts]
    by_step = [{p["step"]: p for p in c if _num(p.get("step")) is not None} for c in curves.values()]
    names = list(curves)
    common = sorted(set.intersection(*(set(b) for b in by_step))) if by_step else []
    out = []
    for s in common:
        pts = [b[s] for b in by_step]
        row: dict[str, Any] = {"step": s, "n": len(pts), "psnr": _pool_psnr(pts)}
        for k in ("ssim", "lpips"):
            vals = [_num(p.get(k)) for p in pts]
            row[k] = sum(vals) / len(vals) if vals and all(v is not None for v in vals) else None
        walls = [_num(p.get("wall_s")) or 0.0 for p in pts]
        row["wall_s"] = max(walls)
        row["sum_wall_s"] = sum(walls)
        cpus = [_num(p.get("cpu_s")) for p in pts]
        row["sum_cpu_s"] = sum(cpus) if all(c is not None for c in cpus) else None
        if all("train_s" in p for p in pts):
            row["train_s"] = sum(p["train_s"] for p in pts)
        if offsets is not None:
            row["t_run"] = max((offsets.get(n, 0.0) or 0.0) + w for n, w in zip(names, walls))
        if all(_num(p.get("eval_pixels")) for p in pts):
            row["eval_pixels"] = sum(int(p["eval_pixels"]) for p in pts)
        out.append(row)
    return out


def schedule(nodes: Mapping[str, Mapping[str, Any]], created: float | None = None) -> dict[str, dict]:
    """Start and end of every node on the run's time axis (seconds from the run's start).

    Nodes with numeric ``started`` and ``ended`` keep them (minus ``created``); others follow the
    critical-path rule: start when the last input (matched by output digest) ends, last the node's
    ``wall_s`` if it was computed in this run (state ``done`` or ``failed``), 0 if it was a cache
    hit. Returns ``{name: {start, end, measured}}``."""
    producer = {}
    for name, n in nodes.items():
        if n.get("outputs"):
            producer.setdefault(n["outputs"], name)
    deps = {name: sorted({producer[d] for d in (n.get("inputs") or []) if d in producer} - {name})
            for name, n in nodes.items()}
    out: dict[str, dict] = {}

    def visit(name: str, stack: tuple = ()) -> float:
        if name in out:
            return out[name]["end"]
        n = nodes[name]
        st, en = _num(n.get("started")), _num(n.get("ended"))
        if st is not None and en is not None and created is not None:
            out[name] = {"start": st - created, "end": en - created, "measured": True}
            return out[name]["end"]
        start = max((visit(d, stack + (name,)) for d in deps[name] if d not in stack), default=0.0)
        dur = (_num(n.get("wall_s")) or 0.0) if n.get("state") in ("done", "failed") else 0.0
        out[name] = {"start": start, "end": start + dur, "measured": False}
        return out[name]["end"]

    for name in nodes:
        visit(name)
    return out


# ------------------------------------------------------------------------------------ the table

def _stage_rank(stage: str) -> tuple:
    return (planmod.STAGES.index(stage) if stage in planmod.STAGES else len(planmod.STAGES), stage)


def collect(store, run: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> dict:
    """Everything the page shows, as JSON (without the work-precision renders and plot names)."""
    nodes_rec: dict = run.get("nodes", {}) or {}
    created = _num(run.get("created"))
    end = _num(run.get("finished")) or _num(run.get("updated"))
    sched = schedule(nodes_rec, created)
    nodes, curves, bakes, browser, screenshots, package = [], {}, [], [], [], None
    for name in sorted(nodes_rec, key=lambda k: (_stage_rank(nodes_rec[k].get("stage", "")), k)):
        n = nodes_rec[name]
        tree = _tree(store, n.get("outputs"))
        metrics = n.get("metrics") or {}
        nodes.append(_node_row(name, n, tree, metrics, sched[name]))
        curve = _node_curve(store, tree, n)
        if curve is not None:
            curves[name] = curve
        if n.get("stage") == planmod.BAKE or (tree is not None and "bake_log.json" in tree.files):
            bakes.append(_bake_row(store, tree, name, n, metrics))
        rows, shots = _browser_rows(store, tree, name, metrics)
        browser += rows
        screenshots += shots
        if n.get("stage") == planmod.PACKAGE or (tree is not None and "manifest.json" in tree.files
                                                 and "report.json" in tree.files):
            package, rows = _package_rows(store, tree, name)
            browser += rows
    _add_train_log_psnr(bakes, curves)
    stages = _stage_rows(nodes)
    overhead = _overhead(stages, sched, nodes_rec, created, end)
    table = {
        "format": FORMAT,
        "run": {"run_id": run.get("run_id"), "state": run.get("state"), "created": created, "finished": end,
                "wall_s": overhead["run_wall_s"], "host": run.get("host"), "meta": run.get("meta", {}),
                "states": {s: sum(n.get("state") == s for n in nodes_rec.values())
                           for s in sorted({n.get("state") for n in nodes_rec.values() if n.get("state")})}},
        "nodes": nodes, "stages": stages, "curves": curves, "stage_curves": _stage_curves(curves, sched, nodes_rec),
        "overhead": overhead,
        "baked_vs_trained": bakes or None,
        "package": package,
        "browser_vs_reference": browser or None,
        "screenshots": screenshots or None,
        "sizes": {"total_bytes": sum(r["bytes"] or 0 for r in nodes),
                  "by_stage": {s["stage"]: s["bytes"] for s in stages},
                  "bake_bytes": sum(b["bytes"] or 0 for b in bakes) if bakes else None,
                  "bake_vram_bytes": sum(b["vram_bytes"] or 0 for b in bakes) if bakes else None},
        "work_precision": {"render": None, "bake": _bake_work_precision(bakes, extra)},
    }
    if (extra or {}).get("render_sweep"):
        table["work_precision"]["render"] = list(extra["render_sweep"])
    return table


def _node_row(name: str, n: Mapping[str, Any], tree, metrics: Mapping[str, Any], span: Mapping[str, Any]) -> dict:
    """A node's row of the table: its record, its output's size and its place on the timeline."""
    return {"node": name, "stage": n.get("stage"), "block": n.get("block"), "state": n.get("state"),
            "cached": n.get("state") == "cached", "attempts": n.get("attempts"),
            "wall_s": _num(n.get("wall_s")), "key": n.get("key"), "outputs": n.get("outputs"),
            "peak_rss_gb": _num((n.get("usage") or {}).get("peak_rss_gb")),
            "peak_gpu_gb": _num((n.get("usage") or {}).get("peak_gpu_gb")),
            "bytes": tree.size if tree is not None else None,
            "files": len(tree.files) if tree is not None else None,
            "start_s": span["start"], "end_s": span["end"],
            "error": (n.get("error") or "").splitlines()[0] if n.get("error") else None,
            "metrics": {k: v for k, v in metrics.items() if not isinstance(v, (dict, list))}}


def _node_curve(store, tree, n: Mapping[str, Any]) -> dict | None:
    """The evaluations of a node's ``log.jsonl`` (None without a log or without evaluations)."""
    log = _file(store, tree, "log.jsonl")
    if log is None:
        return None
    model = _json_file(store, tree, "model.json") or {}
    rpb = (model.get("recipe") or {}).get("rays_per_batch")
    pts = read_curve(log.decode("utf-8", "replace"), rpb if isinstance(rpb, int) else None)
    return {"stage": n.get("stage"), "block": n.get("block"), "points": pts} if pts else None


def _bake_row(store, tree, name: str, n: Mapping[str, Any], metrics: Mapping[str, Any]) -> dict:
    """A bake node's sizes and PSNRs (its ``bake_log.json`` and metrics)."""
    bl = {**(_json_file(store, tree, "bake_log.json") or {}), **metrics}
    return {"node": name, "block": bl.get("block") or n.get("block"), "level": bl.get("level"),
            "S": bl.get("sparse_grid_resolution"), "T": bl.get("triplane_resolution"),
            "bytes": bl.get("bytes"), "vram_bytes": bl.get("vram_bytes"),
            "psnr_baked_vs_trained": _num(bl.get("psnr_baked_vs_trained")),
            "psnr_baked_vs_gt": _num(bl.get("psnr_baked_vs_gt")),
            "psnr_trained_vs_gt": _num(bl.get("psnr_trained_vs_gt")),
            "wall_s": _num(n.get("wall_s"))}


def _browser_rows(store, tree, name: str, metrics: Mapping[str, Any]) -> tuple[list[dict], list[dict]]:
    """A node's browser-against-reference rows (its metrics, else its ``browser_vs_reference.json``)
    and the screenshots that file lists, in its order."""
    rows = metrics.get("browser_vs_reference")
    shots: list = []
    if not isinstance(rows, list):
        rows = _json_file(store, tree, "browser_vs_reference.json")
        if isinstance(rows, dict):
            shots = [f for f in rows.get("screenshots") or [] if isinstance(f, str)]
            rows = rows.get("views")
    out = []
    if isinstance(rows, list):
        out = [{"node": name, "view": str(r.get("view", r.get("camera", i))), "psnr": _num(r.get("psnr")),
                "psnr_browser_vs_gt": _num(r.get("psnr_browser_vs_gt")),
                "psnr_reference_vs_gt": _num(r.get("psnr_reference_vs_gt")),
                "blocks": len(r["blocks"]) if isinstance(r.get("blocks"), list) else None,
                "frame_ms": _num(r.get("frame_ms"))}
               for i, r in enumerate(rows) if isinstance(r, dict)]
    screenshots = []
    if tree is not None:
        screenshots = [{"node": name, "name": f, "digest": tree.files[f].digest} for f in shots if f in tree.files]
    return out, screenshots


def _package_rows(store, tree, name: str) -> tuple[dict, list[dict]]:
    """A package node's scene-level quality (its manifest and ``report.json``) and the browser rows
    of the views that carry ``psnr_browser_vs_reference``."""
    rep = _json_file(store, tree, "report.json") or {}
    man = _json_file(store, tree, "manifest.json") or {}
    views = [v for v in rep.get("views", []) if isinstance(v, dict)]
    package = {"node": name, "quality": man.get("quality"), "totals": man.get("totals"),
               "views": [{k: v.get(k) for k in ("camera", "width", "height", "psnr", "psnr_fit", "psnr_trained",
                                                "psnr_baked_vs_trained", "psnr_browser_vs_reference")}
                         for v in views]}
    browser = [{"node": name, "view": str(v.get("camera")), "psnr": _num(v["psnr_browser_vs_reference"])}
               for v in views if "psnr_browser_vs_reference" in v]
    return package, browser


def _add_train_log_psnr(bakes: list[dict], curves: Mapping[str, dict]) -> None:
    """The trained PSNR beside each bake: the training log's last evaluation of the same block."""
    final_by_block = {c["block"]: c["points"][-1] for c in curves.values()
                      if c["block"] and c["points"] and c["stage"] in (planmod.TRAIN_BLOCK, planmod.LOD_DISTILL)}
    for b in bakes:
        b["psnr_train_log"] = _num((final_by_block.get(b["block"]) or {}).get("psnr"))


def _stage_rows(nodes: list[dict]) -> list[dict]:
    """Per stage, in pipeline order: node counts by state, compute time, span and bytes."""
    stages = []
    for stage in sorted({r["stage"] or "?" for r in nodes}, key=_stage_rank):
        rs = [r for r in nodes if (r["stage"] or "?") == stage]
        count = {s: sum(r["state"] == s for r in rs) for s in ("done", "cached", "failed", "cancelled",
                                                                "running", "pending")}
        stages.append({"stage": stage, "nodes": len(rs), **count,
                       "compute_s": sum(r["wall_s"] or 0.0 for r in rs if r["state"] in ("done", "failed")),
                       "cached_compute_s": sum(r["wall_s"] or 0.0 for r in rs if r["state"] == "cached"),
                       "start_s": min(r["start_s"] for r in rs), "end_s": max(r["end_s"] for r in rs),
                       "bytes": sum(r["bytes"] or 0 for r in rs)})
    return stages


def _stage_curves(curves: Mapping[str, dict], sched: Mapping[str, dict], nodes_rec: Mapping[str, Any]) -> dict:
    """Per stage, its nodes' curves aggregated on the run's time axis (cache hits marked)."""
    stage_curves = {}
    for stage in sorted({c["stage"] for c in curves.values()}, key=_stage_rank):
        cs = {k: c["points"] for k, c in curves.items() if c["stage"] == stage}
        stage_curves[stage] = aggregate_curves(cs, {k: sched[k]["start"] for k in cs})
        if all(nodes_rec[k].get("state") == "cached" for k in cs):  # times are the original run's
            for row in stage_curves[stage]:
                row["cached"] = True
    return stage_curves


def _overhead(stages: list[dict], sched: Mapping[str, dict], nodes_rec: Mapping[str, Any],
              created: float | None, end: float | None) -> dict:
    """The run's wall time against its nodes' compute time and critical path."""
    compute = sum(s["compute_s"] for s in stages)
    cp = max((v["end"] for v in sched.values()), default=0.0)
    run_wall = (end - created) if end is not None and created is not None else None
    overhead = {"run_wall_s": run_wall, "compute_s": compute, "critical_path_s": cp,
                "cached_compute_s": sum(s["cached_compute_s"] for s in stages),
                "timeline": "measured" if sched and all(v["measured"] or nodes_rec[k].get("state") == "cached"
                                                   for k, v in sched.items()) else "critical path"}
    if run_wall:
        overhead["overhead_vs_serial_compute_s"] = run_wall - compute
        overhead["overhead_share_serial"] = (run_wall - compute) / run_wall
        overhead["overhead_share_critical_path"] = (run_wall - cp) / run_wall
    return overhead


def _bake_work_precision(bakes: list[dict], extra: Mapping[str, Any] | None) -> list[dict] | None:
    """Bake error against size: the run's bakes and the sweep rows of ``extra["bake_sweep"]``."""
    sweep = list((extra or {}).get("bake_sweep") or [])
    wp_bake = [{k: b.get(k) for k in ("block", "S", "T", "bytes", "vram_bytes", "psnr_baked_vs_trained")}
               | {"source": "run"} for b in bakes if b.get("bytes") and b.get("psnr_baked_vs_trained") is not None]
    wp_bake += [dict(r, source=r.get("source", "sweep")) for r in sweep]
    return wp_bake or None


# ------------------------------------------------------------------------------ work-precision

def render_work_precision(submodel: Path, scene: Path, partition: Path, samples: Iterable[int] | None = None,
                          max_rays: int = 4096, ref_factor: int = 8, repeat: int = 1) -> list[dict]:
    """Re-render a trained submodel's held-out rays (its block's eval pixels, evenly strided down to
    ``max_rays``) at several samples per contracted cube edge; returns one row per setting with
    the samples per ray actually marched, the time per ray, PSNR and RMSE against a render at
    ``ref_factor`` x the trained samples and against the photos. The trained setting has
    ``trained: true``."""
    import torch

    from workers.common import parse, read_json
    from workers.submodel import load_submodel
    from workers.blockdata import gather
    from workers.train_block import Recipe

    meta = read_json(Path(submodel) / "model.json", "model.json")
    recipe = parse(Recipe, meta["recipe"], "model.json recipe")
    evals = gather(Path(scene), Path(partition), meta["block"], recipe, log=lambda s: None).evals
    if not evals:
        return []
    o, d, tmin = (torch.cat(x) for x in zip(*(v.local_rays() for v in evals)))
    gt = torch.cat([v.image[v.mask] for v in evals])
    if len(o) > max_rays:
        idx = torch.linspace(0, len(o) - 1, max_rays).round().long()
        o, d, gt, tmin = o[idx], d[idx], gt[idx], tmin[idx]
    model = load_submodel(submodel)
    base = int(recipe.samples)
    spps = sorted({int(s) for s in (samples or (base // 4, base // 2, base, base * 2, base * 4)) if s >= 8})

    def render(spp: int) -> tuple[torch.Tensor, float, float]:
        model.step = 4.0 / spp
        best = math.inf
        for _ in range(max(1, repeat)):
            t0 = time.perf_counter()
            out = model.render_rays(o, d, background=1.0, early_stop=recipe.early_stop, chunk=8192, t_min=tmin)
            best = min(best, time.perf_counter() - t0)
        return out["rgb"].clamp(0, 1), best, out["n_samples"] / len(o)

    ref, ref_s, ref_n = render(base * ref_factor)
    rows = []
    for spp in spps:
        rgb, sec, n = render(spp)
        mse_ref = float(((rgb - ref) ** 2).mean())
        mse_gt = float(((rgb - gt) ** 2).mean())
        rows.append({"block": meta["block"], "samples": spp, "trained": spp == base, "samples_per_ray": n,
                     "us_per_ray": 1e6 * sec / len(o), "rays": len(o),
                     "psnr_vs_ref": mse_to_psnr(mse_ref), "rmse_vs_ref": math.sqrt(mse_ref),
                     "psnr_vs_gt": mse_to_psnr(mse_gt),
                     "ref_samples": base * ref_factor, "ref_samples_per_ray": ref_n,
                     "threads": torch.get_num_threads()})
    model.step = 4.0 / base
    return rows


def _render_wp_for_run(store, table: dict, nodes_rec: Mapping[str, Any], **kw) -> tuple[list[dict] | None, str]:
    """Work-precision rows from the run's first trained block submodel (and why not, if none)."""
    by_digest = {n.get("outputs"): n for n in nodes_rec.values() if n.get("outputs")}
    for row in table["nodes"]:
        if row["stage"] != planmod.TRAIN_BLOCK or row["state"] not in ("done", "cached") or not row["outputs"]:
            continue
        n = nodes_rec[row["node"]]
        ins = {by_digest[d].get("stage"): d for d in (n.get("inputs") or []) if d in by_digest}
        if planmod.GATHER in ins:  # trained from its gathered data: the scene and partition are the gather's
            ins = {by_digest[d].get("stage"): d for d in (by_digest[ins[planmod.GATHER]].get("inputs") or [])
                   if d in by_digest}
        if planmod.INGEST not in ins or planmod.PARTITION not in ins:
            continue
        try:
            return render_work_precision(store.materialize(row["outputs"]), store.materialize(ins[planmod.INGEST]),
                                         store.materialize(ins[planmod.PARTITION]), **kw), row["node"]
        except Exception as e:  # noqa: BLE001 - the rest of the report still stands
            return None, f"{row['node']}: {type(e).__name__}: {e}"
    return None, "no trained block submodel in this run"


# ------------------------------------------------------------------------------------- plots

def pyplot():
    """matplotlib's pyplot on the file-only Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` as a PNG at 90 dpi, without the Software tag (the bytes do not name the
    matplotlib version), and close it."""
    fig.savefig(path, dpi=90, format="png", metadata={"Software": None})
    pyplot().close(fig)
    return path


def _colors(keys: Iterable[str]) -> dict[str, Any]:
    plt = pyplot()
    cmap = plt.get_cmap("tab10")
    return {k: cmap(i % 10) for i, k in enumerate(keys)}


def plot_error_vs_time_blocks(curves: Mapping[str, dict], path: Path) -> Path | None:
    if not curves:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    col = _colors(curves)
    styles = {planmod.TRAIN_BLOCK: "-", planmod.LOD_DISTILL: "--", planmod.REFINE: ":"}
    for ax, m in zip(axes, METRICS):
        any_ = False
        for name, c in curves.items():
            pts = [(p["wall_s"], p[m]) for p in c["points"] if _num(p.get(m)) is not None
                   and _num(p.get("wall_s")) is not None]
            if pts:
                any_ = True
                ax.plot(*zip(*pts), styles.get(c["stage"], "-"), marker="o", ms=3, color=col[name], label=name)
        ax.set_xlabel("node wall time (s)")
        ax.set_ylabel(m.upper() + (" (dB)" if m == "psnr" else ""))
        ax.set_title(f"{m.upper()} on held-out views")
        if not any_:
            ax.text(0.5, 0.5, f"{m.upper()} not logged", ha="center", va="center", transform=ax.transAxes)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_error_vs_time_stages(table: dict, path: Path) -> Path | None:
    nodes = table["nodes"]
    if not nodes:
        return None
    plt = pyplot()
    fig, (ax, gantt) = plt.subplots(2, 1, figsize=(11, 7), height_ratios=[3, 2], sharex=True)
    stages = [s["stage"] for s in table["stages"]]
    col = _colors(stages)
    drawn = False
    for stage, rows in table["stage_curves"].items():
        pts = [(r["t_run"], r["psnr"]) for r in rows if r.get("psnr") is not None and "t_run" in r]
        if pts:
            drawn = True
            cached = any(r.get("cached") for r in rows)
            ax.plot(*zip(*pts), ":o" if cached else "-o", ms=3, color=col.get(stage),
                    label=f"{stage} (pooled over its nodes)" + (" (cache hits: times of the run that computed them)"
                                                                if cached else ""))
    for b in table.get("baked_vs_trained") or []:
        row = next((r for r in nodes if r["node"] == b["node"]), None)
        if row and b.get("psnr_baked_vs_gt") is not None:
            drawn = True
            ax.plot(row["end_s"], b["psnr_baked_vs_gt"], "s", color=col.get(planmod.BAKE), ms=6)
    pkg = table.get("package") or {}
    q = pkg.get("quality") or {}
    if q.get("baked_psnr") is not None:
        row = next((r for r in nodes if r["node"] == pkg["node"]), None)
        if row:
            drawn = True
            ax.plot(row["end_s"], q["baked_psnr"], "*", color=col.get(planmod.PACKAGE), ms=12,
                    label=f"{planmod.PACKAGE} (baked scene)")
    if not drawn:
        ax.text(0.5, 0.5, "no stage logged errors in this run", ha="center", va="center", transform=ax.transAxes)
    ax.set_ylabel("PSNR (dB), held-out views")
    ax.set_title("Error against run time, per stage (squares: bake, baked vs photo)")
    ax.grid(alpha=0.3)
    if drawn:
        ax.legend(fontsize=8, loc="best")
    for i, r in enumerate(nodes):
        width = max(r["end_s"] - r["start_s"], 0.0)
        gantt.barh(i, width if width > 0 else 0.001, left=r["start_s"], color=col.get(r["stage"] or "?"),
                   hatch="//" if r["cached"] else None, edgecolor="k", linewidth=0.4)
    gantt.set_yticks(range(len(nodes)), [f"{r['node']} ({r['state']})" for r in nodes], fontsize=7)
    gantt.invert_yaxis()
    how = table["overhead"]["timeline"]
    gantt.set_xlabel("run time (s), " + ("measured" if how == "measured" else
                                         "critical-path schedule of measured node times; cache hits take 0"))
    gantt.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_stage_times(table: dict, path: Path) -> Path | None:
    stages = table["stages"]
    if not stages:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    names = [s["stage"] for s in stages]
    x = range(len(names))
    ax.bar([i - 0.2 for i in x], [s["compute_s"] for s in stages], 0.4, label="computed in this run")
    ax.bar([i + 0.2 for i in x], [s["cached_compute_s"] for s in stages], 0.4, label="cache hits (their original time)")
    ax.set_xticks(list(x), names)
    ax.set_ylabel("summed node compute time (s)")
    ov = table["overhead"]
    title = "Compute time per stage"
    if ov.get("run_wall_s"):
        title += f"; run wall {ov['run_wall_s']:.1f} s, critical path {ov['critical_path_s']:.1f} s"
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_baked_vs_trained(table: dict, path: Path) -> Path | None:
    bakes = table.get("baked_vs_trained") or []
    if not bakes:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(8, 1.5 * len(bakes) + 5), 3.8))
    keys = [("psnr_train_log", "trained vs photo (training eval)"), ("psnr_trained_vs_gt", "trained vs photo (bake eval)"),
            ("psnr_baked_vs_gt", "baked vs photo"), ("psnr_baked_vs_trained", "baked vs trained")]
    w = 0.8 / len(keys)
    for j, (k, label) in enumerate(keys):
        ax.bar([i + (j - 1.5) * w for i in range(len(bakes))], [b.get(k) or 0.0 for b in bakes], w, label=label)
    ax.set_xticks(range(len(bakes)), [str(b["block"]) for b in bakes])
    q = (table.get("package") or {}).get("quality") or {}
    if q.get("baked_psnr") is not None:
        ax.axhline(q["baked_psnr"], color="k", ls="--", lw=1, label="package: baked scene vs photo")
    if q.get("trained_psnr") is not None:
        ax.axhline(q["trained_psnr"], color="gray", ls=":", lw=1, label="package: trained composite vs photo")
    ax.set_ylabel("PSNR (dB)")
    ax.set_title("Baked against trained, per block")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_browser(table: dict, path: Path) -> Path | None:
    rows = [r for r in table.get("browser_vs_reference") or [] if r.get("psnr") is not None]
    if not rows:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(max(6, 0.8 * len(rows) + 2), 3.4))
    ax.bar(range(len(rows)), [r["psnr"] for r in rows])
    ax.set_xticks(range(len(rows)), [r["view"] for r in rows], rotation=30, fontsize=7)
    ax.set_ylabel("PSNR (dB), browser vs reference")
    ax.set_title("Browser against the reference renderer")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_sizes(table: dict, path: Path) -> Path | None:
    rows = [r for r in table["nodes"] if r.get("bytes")]
    if not rows:
        return None
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 0.3 * len(rows) + 1.6))
    col = _colors([s["stage"] for s in table["stages"]])
    ax.barh(range(len(rows)), [r["bytes"] for r in rows], color=[col.get(r["stage"] or "?") for r in rows])
    for b in table.get("baked_vs_trained") or []:
        i = next((k for k, r in enumerate(rows) if r["node"] == b["node"]), None)
        if i is not None and b.get("vram_bytes"):
            ax.plot(b["vram_bytes"], i, "kx", ms=6)
    ax.set_yticks(range(len(rows)), [r["node"] for r in rows], fontsize=7)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("bytes of the output artifact (x: estimated VRAM of a baked block)")
    ax.set_title("Sizes")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_render_work_precision(rows: list[dict], path: Path) -> Path | None:
    """Rendering error against samples per ray and against time per ray (one line per block)."""
    rows = [r for r in rows or [] if r.get("psnr_vs_ref") is not None]
    if not rows:
        return None
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    for blk in sorted({str(r.get("block")) for r in rows}):
        rs = sorted((r for r in rows if str(r.get("block")) == blk), key=lambda r: r["samples"])
        for ax, xk in ((a, "samples_per_ray"), (b, "us_per_ray")):
            ax.plot([r[xk] for r in rs], [r["rmse_vs_ref"] for r in rs], "-o", ms=4, label=f"{blk}: vs {rs[0]['ref_samples']}-sample render")
            ax.plot([r[xk] for r in rs], [10 ** (-r["psnr_vs_gt"] / 20) for r in rs], "--s", ms=4, label=f"{blk}: vs photo")
            tr = [r for r in rs if r.get("trained")]
            if tr:
                ax.plot([tr[0][xk]], [tr[0]["rmse_vs_ref"]], "k*", ms=10)
    from matplotlib.ticker import NullFormatter

    for ax, xl in ((a, "samples marched per ray"), (b, "time per ray (us)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(xl)
        ax.set_ylabel("RMSE (colour in [0, 1])")
        ax.grid(alpha=0.3, which="both")
    a.set_title("Rendering error against samples per ray (star: trained setting)", fontsize=9)
    b.set_title("... against time", fontsize=9)
    a.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_bake_work_precision(rows: list[dict], path: Path) -> Path | None:
    """Bake error (PSNR baked vs trained) against bytes and against grid resolution S; rows:
    ``{block, S, T, bytes, psnr_baked_vs_trained, source?}``, one line per (block, source)."""
    rows = [r for r in rows or [] if r.get("psnr_baked_vs_trained") is not None and r.get("bytes")]
    if not rows:
        return None
    plt = pyplot()
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
    groups = sorted({(str(r.get("block")), str(r.get("source", ""))) for r in rows})
    for blk, src in groups:
        rs = sorted((r for r in rows if (str(r.get("block")), str(r.get("source", ""))) == (blk, src)),
                    key=lambda r: (r.get("S") or 0, r["bytes"]))
        label = f"{blk}" + (f" ({src})" if src else "")
        a.plot([r["bytes"] for r in rs], [r["psnr_baked_vs_trained"] for r in rs], "-o", ms=4, label=label)
        if all(r.get("S") for r in rs):
            b.plot([r["S"] for r in rs], [r["psnr_baked_vs_trained"] for r in rs], "-o", ms=4, label=label)
    from matplotlib.ticker import NullFormatter

    a.set_xscale("log")
    a.xaxis.set_minor_formatter(NullFormatter())
    a.set_xlabel("bytes on disk")
    b.set_xscale("log", base=2)
    b.set_xlabel("sparse grid resolution S (triplanes T as baked)")
    for ax in (a, b):
        ax.set_ylabel("PSNR baked vs trained (dB)")
        ax.grid(alpha=0.3, which="both")
    a.set_title("Bake error against bytes", fontsize=9)
    b.set_title("Bake error against grid resolution", fontsize=9)
    a.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------- html

def _fmt(v: Any, digits: int = 3) -> str:
    if v is None:
        return "&ndash;"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return html.escape(str(v))
        return f"{v:.{digits}g}" if abs(v) < 1e-3 or abs(v) >= 1e5 else f"{v:.{digits}f}".rstrip("0").rstrip(".")
    return html.escape(str(v))


def _bytes(v: Any) -> str:
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return "&ndash;"
    for unit in ("B", "KiB", "MiB", "GiB"):
        if abs(v) < 1024 or unit == "GiB":
            return f"{v:.0f} {unit}" if unit == "B" else f"{v:.1f} {unit}"
        v /= 1024
    return str(v)


def _table(rows: list[dict], cols: list[tuple[str, str]], fmt: Mapping[str, Any] | None = None) -> str:
    fmt = fmt or {}
    head = "".join(f"<th>{html.escape(label)}</th>" for _, label in cols)
    body = "".join("<tr>" + "".join(f"<td>{fmt.get(k, _fmt)(r.get(k))}</td>" for k, _ in cols) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _img(plots: Mapping[str, str | None], key: str, alt: str, why: str = NOT_IN_RUN) -> str:
    name = plots.get(key)
    if not name:
        return f'<p class="absent">{html.escape(alt)}: {html.escape(why)}.</p>'
    return f'<figure><img src="{html.escape(name)}" alt="{html.escape(alt)}"><figcaption>{html.escape(alt)}</figcaption></figure>'


_CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1250px;color:#222}
table{border-collapse:collapse;font-size:12px;margin:.5em 0 1em}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}
th{background:#eee}td:first-child,th:first-child{text-align:left}img{max-width:100%;border:1px solid #ddd}
figure{margin:.5em 0 1.2em}figcaption{font-size:12px;color:#555}.absent{color:#a33;font-style:italic}
code{background:#f4f4f4;padding:0 3px}h2{border-bottom:1px solid #ccc;margin-top:1.6em}"""


def _when(t: float | None) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t)) if t else "&ndash;"


def _html(table: dict) -> str:
    sections = (_html_head, _html_blocks, _html_stages, _html_bake, _html_package, _html_browser, _html_sizes,
                _html_work_precision, _html_nodes)
    return "\n".join(part for section in sections for part in section(table))


def _html_head(table: dict) -> list[str]:
    """The page's head and the run's summary line."""
    run, ov = table["run"], table["overhead"]
    return [f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>cityweb run "
            f"{html.escape(str(run['run_id']))}</title><style>{_CSS}</style></head><body>",
            f"<h1>Run <code>{html.escape(str(run['run_id']))}</code>: {html.escape(str(run['state']))}</h1>",
            f"<p>Created {_when(run['created'])}, finished {_when(run['finished'])}; run wall time "
            f"{_fmt(ov.get('run_wall_s'))} s, node compute {_fmt(ov['compute_s'])} s, critical path "
            f"{_fmt(ov['critical_path_s'])} s. Nodes: "
            + ", ".join(f"{v} {html.escape(k)}" for k, v in run["states"].items())
            + f". Config: <code>{html.escape(str(run['meta'].get('config', '?')))}</code>. "
            "The numbers of every plot are in <a href=\"report.json\">report.json</a>.</p>"]


def _html_blocks(table: dict) -> list[str]:
    """Error against wall time per block: the plot and each curve's last evaluation."""
    s = ["<h2>Error against wall time, per block</h2>",
         "<p>Held-out views of each block (its own pixels), from each training node's <code>log.jsonl</code>; "
         "time is the node's own clock, evaluations included.</p>",
         _img(table["plots"], "error_vs_time_blocks", "PSNR, SSIM, LPIPS against wall time per block",
              "no node of this run logged evaluations")]
    if table["curves"]:
        rows = []
        for name, c in table["curves"].items():
            last = c["points"][-1]
            rows.append({"node": name, "stage": c["stage"], "evals": len(c["points"]), **{k: last.get(k) for k in
                         ("step", "wall_s", "train_s", "loss", "psnr", "ssim", "lpips")}})
        s.append(_table(rows, [("node", "node"), ("stage", "stage"), ("evals", "evals"), ("step", "last step"),
                               ("wall_s", "wall s"), ("train_s", "train s (no evals)"), ("loss", "loss"),
                               ("psnr", "PSNR dB"), ("ssim", "SSIM"), ("lpips", "LPIPS")]))
    return s


def _html_stages(table: dict) -> list[str]:
    """Error against run time per stage, the stages' table and times, the orchestration overhead."""
    ov, plots = table["overhead"], table["plots"]
    return ["<h2>Error against run time, per stage</h2>",
            "<p>Each stage's errors pooled over its nodes at the steps all of them evaluated, placed on the "
            "run's time axis; below, every node's span (hatched: cache hit). "
            + ("Times are the nodes' recorded start and end." if ov["timeline"] == "measured" else
               "Run records hold compute times, not start times: the timeline is the critical-path schedule "
               "(a node starts when its inputs are done), a lower bound of the real one on finite workers.")
            + "</p>",
            _img(plots, "error_vs_time_stages", "Error against run time per stage, and the timeline"),
            _table(table["stages"], [("stage", "stage"), ("nodes", "nodes"), ("done", "done"), ("cached", "cached"),
                                     ("failed", "failed"), ("cancelled", "cancelled"), ("compute_s", "compute s"),
                                     ("cached_compute_s", "saved by cache s"), ("start_s", "start s"),
                                     ("end_s", "end s"), ("bytes", "bytes")], {"bytes": _bytes}),
            _img(plots, "stage_times", "Compute time per stage"),
            "<h3>Orchestration overhead</h3>",
            _table([ov], [("run_wall_s", "run wall s"), ("compute_s", "node compute s"),
                          ("critical_path_s", "critical path s"),
                          ("overhead_vs_serial_compute_s", "wall - compute s"),
                          ("overhead_share_serial", "share (1 worker)"),
                          ("overhead_share_critical_path", "share (vs critical path)")]),
            "<p>Run wall time is the run record's span (driver, Ray start, store reads and writes, task "
            "start-up, scheduling); node compute is the stages' own <code>wall_s</code>. With one worker the "
            "overhead is wall - compute; with more, the critical path bounds the compute part from below.</p>"]


def _html_bake(table: dict) -> list[str]:
    """Baked against trained, per bake node."""
    s = ["<h2>Baked against trained</h2>"]
    if table["baked_vs_trained"]:
        s += [_img(table["plots"], "baked_vs_trained", "Baked against trained per block"),
              _table(table["baked_vs_trained"], [("block", "block"), ("S", "S"), ("T", "T"), ("bytes", "bytes"),
                                                 ("vram_bytes", "VRAM est."), ("psnr_train_log", "trained dB (log)"),
                                                 ("psnr_trained_vs_gt", "trained vs photo dB"),
                                                 ("psnr_baked_vs_gt", "baked vs photo dB"),
                                                 ("psnr_baked_vs_trained", "baked vs trained dB"),
                                                 ("wall_s", "bake s")], {"bytes": _bytes, "vram_bytes": _bytes})]
    else:
        s.append(f'<p class="absent">Bake: {NOT_IN_RUN}.</p>')
    return s


def _html_package(table: dict) -> list[str]:
    """The package's quality report (still under "Baked against trained"): the scene against the
    photos and the trained fields, per view."""
    pkg = table["package"]
    if not pkg:
        return [f'<p class="absent">Package (scene-level quality report): {NOT_IN_RUN}.</p>']
    q = pkg.get("quality") or {}
    scale = q.get("eval_scale", 1.0)
    at = "full resolution" if scale == 1 else f"scale {_fmt(scale)}"
    s = [f"<p>Package (reference renderer, the viewer's level-of-detail cut, held-out views at {at}; PSNR "
         f"unfitted, the render against the photo, unless marked fitted): "
         f"baked scene {_fmt(q.get('baked_psnr'))} dB (quarter scale {_fmt(q.get('baked_psnr_quarter'))} dB; "
         f"fitted to each photo's colour transform on the other half of the image, docs/design.md §6.9: "
         f"{_fmt(q.get('baked_psnr_fit'))} dB), "
         f"trained composite {_fmt(q.get('trained_psnr'))} dB ({_fmt(q.get('baked_minus_trained_db'))} dB)"
         + (f"; off the capture path: baked {_fmt(q.get('baked_psnr_offpath'))} dB, trained "
            f"{_fmt(q.get('trained_psnr_offpath'))} dB" if q.get("views_offpath") else "")
         + f"; background pixels inside the footprint {q.get('background_px_in_footprint', 'n/a')} "
         f"(the fields' own, before the blocks' floors: {q.get('background_px_in_footprint_fields', 'n/a')}); "
         f"{_bytes((pkg.get('totals') or {}).get('bytes'))}, "
         f"VRAM {_bytes((pkg.get('totals') or {}).get('vram_bytes'))}.</p>"]
    if pkg["views"]:
        rows = [{**v, "kind": "off-path" if v.get("offpath") else "interleaved",
                 "psnr_quarter": (v.get("quarter") or {}).get("psnr")} for v in pkg["views"]]
        s.append(_table(rows, [("camera", "view"), ("kind", "kind"), ("width", "w"), ("height", "h"),
                               ("psnr", "baked dB"), ("psnr_fit", "baked dB, fitted"),
                               ("psnr_quarter", "baked dB (1/4)"),
                               ("psnr_trained", "trained dB"),
                               ("psnr_baked_vs_trained", "baked vs trained dB"),
                               ("background_px_in_footprint", "holes px"),
                               ("background_px_in_footprint_fields", "fields' holes px")]))
    return s


def _html_browser(table: dict) -> list[str]:
    """Browser against reference: the plot, the rows and the screenshots."""
    s = ["<h2>Browser against reference</h2>"]
    if table["browser_vs_reference"]:
        s += [_img(table["plots"], "browser_vs_reference", "Browser against reference"),
              _table(table["browser_vs_reference"], [("node", "node"), ("view", "view"), ("blocks", "blocks"),
                                                      ("psnr", "browser vs reference dB"),
                                                      ("psnr_browser_vs_gt", "browser vs photo dB"),
                                                      ("psnr_reference_vs_gt", "reference vs photo dB"),
                                                      ("frame_ms", "frame ms (SwiftShader)")])]
    else:
        s.append(f'<p class="absent">Browser against reference: {NOT_IN_RUN} (no node recorded '
                 "<code>browser_vs_reference</code>).</p>")
    for shot in table.get("screenshots") or []:
        if shot.get("file"):
            s.append(f'<figure><img src="{html.escape(shot["file"])}" alt="viewer screenshot">'
                     f'<figcaption>{html.escape(shot["node"])}: {html.escape(shot["name"])}</figcaption></figure>')
    return s


def _html_sizes(table: dict) -> list[str]:
    """The bytes of every node's output, and of the baked blocks."""
    return ["<h2>Sizes</h2>", _img(table["plots"], "sizes", "Bytes of every node's output"),
            f"<p>Total {_bytes(table['sizes']['total_bytes'])} over all nodes' outputs (not deduplicated)"
            + (f"; baked blocks {_bytes(table['sizes']['bake_bytes'])}, estimated VRAM "
               f"{_bytes(table['sizes']['bake_vram_bytes'])}" if table['sizes']['bake_bytes'] else "")
            + ".</p>"]


def _html_work_precision(table: dict) -> list[str]:
    """Work-precision of rendering (error against samples per ray and time) and of the bake."""
    wp, plots = table["work_precision"], table["plots"]
    s = ["<h2>Work&ndash;precision</h2>", "<h3>Rendering: error against samples per ray and time</h3>"]
    if wp["render"]:
        r0 = wp["render"][0]
        s += [f"<p>Block {html.escape(str(r0['block']))}: {r0['rays']} held-out rays re-rendered at several "
              f"sampling steps; reference: {r0['ref_samples']} samples per cube edge "
              f"({_fmt(r0['ref_samples_per_ray'])} marched per ray); {r0['threads']} thread(s).</p>",
              _img(plots, "render_work_precision", "Rendering error against samples per ray and time"),
              _table(wp["render"], [("samples", "samples / edge"), ("trained", "trained"),
                                    ("samples_per_ray", "marched / ray"), ("us_per_ray", "us / ray"),
                                    ("psnr_vs_ref", "PSNR vs ref dB"), ("rmse_vs_ref", "RMSE vs ref"),
                                    ("psnr_vs_gt", "PSNR vs photo dB")])]
    else:
        s.append(f'<p class="absent">Rendering work&ndash;precision: {html.escape(wp.get("render_note") or NOT_IN_RUN)}.</p>')
    s.append("<h3>Bake: error against grid resolution and bytes</h3>")
    if wp["bake"]:
        s += [_img(plots, "bake_work_precision", "Bake error against grid resolution and bytes"),
              _table(wp["bake"], [("source", "from"), ("block", "block"), ("S", "S"), ("T", "T"), ("bytes", "bytes"),
                                  ("psnr_baked_vs_trained", "baked vs trained dB")], {"bytes": _bytes})]
    else:
        s.append(f'<p class="absent">Bake work&ndash;precision: {NOT_IN_RUN}.</p>')
    return s


def _html_nodes(table: dict) -> list[str]:
    """Every node's row, and the end of the page."""
    return ["<h2>Nodes</h2>",
            _table(table["nodes"], [("node", "node"), ("stage", "stage"), ("state", "state"), ("attempts", "attempts"),
                                    ("wall_s", "compute s"), ("start_s", "start s"), ("end_s", "end s"),
                                    ("peak_rss_gb", "peak RSS GB"), ("peak_gpu_gb", "peak GPU GB"), ("bytes", "bytes"), ("files", "files"), ("error", "error")], {"bytes": _bytes}),
            "</body></html>"]


# --------------------------------------------------------------------------------------- entry

def _clean(obj: Any) -> Any:
    """JSON-safe: non-finite floats become null."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def write_report(store, run_record: Mapping[str, Any], out_dir: str | Path, *, work_precision: bool = True,
                 extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``out_dir/index.html`` (+ PNG plots + ``report.json``) for one run; returns the page.

    ``work_precision``: re-render one trained submodel of the run at several samples per ray (a few
    seconds on the CPU demo). ``extra``: ``{"bake_sweep": rows, "render_sweep": rows}`` from a
    benchmark, drawn with the run's own points."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = collect(store, run_record, extra)
    if work_precision and table["work_precision"]["render"] is None:
        rows, note = _render_wp_for_run(store, table, run_record.get("nodes", {}) or {})
        table["work_precision"]["render"] = rows or None
        if rows:
            table["work_precision"]["render_source"] = note
        else:
            table["work_precision"]["render_note"] = note
    elif not work_precision and table["work_precision"]["render"] is None:
        table["work_precision"]["render_note"] = "not computed (work_precision=False)"
    plotters = {
        "error_vs_time_blocks": lambda p: plot_error_vs_time_blocks(table["curves"], p),
        "error_vs_time_stages": lambda p: plot_error_vs_time_stages(table, p),
        "stage_times": lambda p: plot_stage_times(table, p),
        "baked_vs_trained": lambda p: plot_baked_vs_trained(table, p),
        "browser_vs_reference": lambda p: plot_browser(table, p),
        "sizes": lambda p: plot_sizes(table, p),
        "render_work_precision": lambda p: plot_render_work_precision(table["work_precision"]["render"], p),
        "bake_work_precision": lambda p: plot_bake_work_precision(table["work_precision"]["bake"], p),
    }
    table["plots"] = {}
    for key, fn in plotters.items():
        path = out / f"{key}.png"
        path.unlink(missing_ok=True)  # a stale plot of an earlier report must not survive
        table["plots"][key] = path.name if fn(path) is not None else None
    for shot in table["screenshots"] or []:  # copied beside the page: the report reads offline
        dest = out / "screenshots" / f"{shot['node']}-{Path(shot['name']).name}"
        try:
            data = store.get_bytes(shot["digest"])
        except Exception:  # noqa: BLE001 - a collected output: the page says nothing of it
            shot["file"] = None
            continue
        dest.parent.mkdir(exist_ok=True)
        dest.write_bytes(data)
        shot["file"] = dest.relative_to(out).as_posix()
    (out / "report.json").write_text(json.dumps(_clean(table), indent=1, sort_keys=True, allow_nan=False,
                                                default=str))
    index = out / "index.html"
    index.write_text(_html(table), encoding="utf-8")
    return index
