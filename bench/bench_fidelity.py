"""Where the fidelity of independently trained blocks goes, on held-out views at full resolution.

For the level-0 submodels of a run (as train_block left them: before refinement), on every held-out
view of a scene with ground-truth depth (the procedural scenes), per pixel:

- **composite**: all blocks blended in visibility order, each keeping only the samples it owns, with
  the mixture of the blocks' own MLPs (refine's "before" rendering, docs/design.md §5);
- **oracle**: the block that owns the pixel's true surface point, rendered alone along the whole ray
  (its far field included), i.e. what that block learned for the pixel;
- **owned only**: the same block alone with only its owned samples.

composite < oracle means the blend loses what the blocks learned (far fields in front of
neighbours, seams); owned only < oracle means a block explains its own surfaces with density outside
its owned prism, which the composite drops. The weight of the oracle render is split by the distance
of each sample relative to the true surface: *front* (< 0.9 of it: fog), *at* (0.9-1.1) and
*behind* (> 1.1), and the share of *behind* that lies under the ground. *holes*: pixels that see
the footprint whose composite opacity is below 0.5.

    python bench/bench_fidelity.py configs/town.yaml [--run RUN_ID ...] [--store PATH] [--write]

``--run`` (repeatable) scores those runs side by side (default: the newest succeeded run of the
config); ``--write`` replaces this benchmark's section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.docs import cpu_model, write_section  # noqa: E402
from citymath.composite import composite, owns  # noqa: E402
from citymath.metrics import mse_to_psnr  # noqa: E402
from orchestrator import plan as planmod  # noqa: E402
from orchestrator.cli import open_store  # noqa: E402
from orchestrator.store import StoreError, is_plan_record, run_config_name  # noqa: E402
from orchestrator import config as configmod  # noqa: E402
from workers.ingest import Scene  # noqa: E402
from workers.partition import Partition  # noqa: E402
from workers.rays import NearBounds, make_view  # noqa: E402
from workers.submodel import load_block_model, placed, submodel_folder  # noqa: E402

HEADING = "## Fidelity of independently trained blocks"


def newest_run(store, name: str) -> str:
    runs = [r for r in store.list_runs() if r.get("state") == "succeeded" and not is_plan_record(r)
            and run_config_name(r) == name]
    if not runs:
        raise SystemExit(f"no succeeded run of {name!r} in the store: run it first")
    return runs[-1]["run_id"]


def load_run(store, run_id: str):
    """(scene, level-0 blocks, their Placed submodels as train_block wrote them) of a run."""
    nodes = store.get_run(run_id)["nodes"]
    scene = Scene.load(store.materialize(nodes[planmod.INGEST]["outputs"]))
    part = Partition.load(store.materialize(nodes[planmod.PARTITION]["outputs"]))
    blocks = part.level_blocks(0)
    cut = []
    for b in blocks:
        node = nodes[planmod.node_name(planmod.TRAIN_BLOCK, b.id)]
        folder = submodel_folder(store.materialize(node["outputs"]), b.id)
        cut.append(placed(b, load_block_model(folder, b, node["outputs"][:12], "cpu")))
    return scene, blocks, cut


def owner_of(xy: np.ndarray, blocks) -> np.ndarray:
    """(N,) index of the block owning each world (x, y); -1 where none does."""
    x = torch.from_numpy(xy[:, 0])
    y = torch.from_numpy(xy[:, 1])
    out = np.full(len(xy), -1)
    for k, b in enumerate(blocks):
        out[owns(b.owned, x, y).numpy()] = k
    return out


class Tally:
    """Pooled squared errors and weight shares over views."""

    def __init__(self):
        self.se = {"composite": 0.0, "oracle": 0.0, "owned only": 0.0}
        self.n = 0
        self.w = np.zeros(5)  # front, at, behind, behind below ground, pixels
        self.holes = 0
        self.views = 0

    def row(self) -> dict:
        px = max(self.w[4], 1)
        out = {k: mse_to_psnr(v / max(self.n, 1)) for k, v in self.se.items()}
        out.update(front=self.w[0] / px, at=self.w[1] / px, behind=self.w[2] / px,
                   below=self.w[3] / max(self.w[2], 1e-12), holes=self.holes, views=self.views)
        return out


@torch.no_grad()
def score_view(scene, blocks, cut, k: int, near: NearBounds, tally: Tally) -> None:
    cam = scene.cameras[k]
    depth = cam.load_depth()
    if depth is None:
        raise SystemExit(f"{cam.name}: no depth map (this benchmark needs a procedural scene)")
    v = make_view(scene, k, 1.0, near)
    gt = v.image.reshape(-1, 3)
    vo, vd = v.rays()
    out = composite(cut, vo, vd, v.near, 1.0, "mixture", chunk=8192)
    o, d_z = cam.rays(1.0, normalize=False)  # z_cam = 1: t is the z-depth
    z = depth.reshape(-1)
    hit = np.isfinite(z)
    surf = (o + d_z * depth[..., None]).reshape(-1, 3)
    t_true = z * np.linalg.norm(d_z.reshape(-1, 3), axis=-1)
    own = owner_of(surf[:, :2], blocks)
    own[~hit] = -1
    oracle = torch.ones_like(gt)
    owned_only = torch.ones_like(gt)
    ground = float(scene.ground_z)
    for j, (b, pb) in enumerate(zip(blocks, cut)):
        rows = np.nonzero(own == j)[0]
        if len(rows) == 0:
            continue
        r = torch.from_numpy(rows)
        m = pb.model
        alone = m.render_rays(pb.to_local(vo[r]), vd[r].float(), background=1.0, early_stop=0.0,
                              t_min=v.near * pb.scale)
        oracle[r] = alone["rgb"].clamp(0, 1)
        owned_only[r] = composite([pb], vo[r], vd[r], v.near, 1.0, "mixture", chunk=8192)["rgb"].clamp(0, 1)
        smp, w = alone["samples"], alone["weights"]
        t_mid = (0.5 * (smp.t0 + smp.t1)).double() / pb.scale
        rel = t_mid / torch.from_numpy(t_true[rows])[smp.ray_indices]
        z_mid = vo[r][smp.ray_indices, 2] + t_mid * vd[r][smp.ray_indices, 2]
        behind = rel > 1.1
        tally.w += [float(w[rel < 0.9].sum()), float(w[(rel >= 0.9) & (rel <= 1.1)].sum()),
                    float(w[behind].sum()), float(w[behind & (z_mid < ground - 1.0)].sum()), len(rows)]
    for key, img in (("composite", out["rgb"].clamp(0, 1)), ("oracle", oracle), ("owned only", owned_only)):
        tally.se[key] += float(((img - gt) ** 2).sum())
    tally.n += gt.numel()
    tally.holes += int(((out["opacity"] < 0.5).numpy() & hit).sum())
    tally.views += 1


def score_run(store, run_id: str) -> dict[str, dict]:
    scene, blocks, cut = load_run(store, run_id)
    near = NearBounds(scene)
    off = {c.name for c in scene.eval_offpath}
    tallies = {"interleaved": Tally(), "off the capture path": Tally()}
    for k, cam in enumerate(scene.cameras):
        if cam.split == "eval":
            score_view(scene, blocks, cut, k, near, tallies["off the capture path" if cam.name in off else "interleaved"])
    return {name: t.row() for name, t in tallies.items() if t.views}


def table(results: dict[str, dict[str, dict]]) -> str:
    lines = ["| run | views | composite dB | oracle dB | owned only dB | front | at | behind (below ground) | holes px |",
             "|---|---|---|---|---|---|---|---|---|"]
    for run_id, groups in results.items():
        for name, r in groups.items():
            lines.append(f"| `{run_id}` | {r['views']} {name} | {r['composite']:.2f} | {r['oracle']:.2f} | "
                         f"{r['owned only']:.2f} | {r['front']:.3f} | {r['at']:.3f} | {r['behind']:.3f} "
                         f"({r['below']:.0%}) | {r['holes']:,} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("configs", nargs="+", help="run configs (a procedural source)")
    ap.add_argument("--run", action="append", default=[], help="run id to score (repeatable; default: newest)")
    ap.add_argument("--store", default=None, help="store URL or path instead of the config's")
    ap.add_argument("--write", action="store_true", help="replace this section of docs/benchmarks.md")
    args = ap.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    t0 = time.time()
    sections = []
    for path in args.configs:
        cfg, base = configmod.load(path, args.store)
        store = open_store(cfg, base)
        try:
            runs = [r for r in args.run if run_config_name(store.get_run(r)) == cfg.name]
        except StoreError as e:
            raise SystemExit(f"--run: {e}") from None
        runs = runs or [newest_run(store, cfg.name)]
        results = {}
        for run_id in runs:
            results[run_id] = score_run(store, run_id)
            print(f"{run_id}: " + "; ".join(f"{g} composite {r['composite']:.2f} dB, oracle {r['oracle']:.2f} dB, "
                                             f"owned only {r['owned only']:.2f} dB, holes {r['holes']}"
                                             for g, r in results[run_id].items()), flush=True)
        sections.append(f"### {cfg.name}\n\n{table(results)}")
    cmd = "python bench/bench_fidelity.py " + " ".join(args.configs) + "".join(f" --run {r}" for r in args.run)
    intro = "\n\n".join(__doc__.split("\n\n")[1:4])
    text = (f"{HEADING}\n\nGenerated by `{cmd}` in {time.time() - t0:.0f} s "
            f"({cpu_model()}, {torch.get_num_threads()} threads).\n\n{intro}\n\n"
            + "\n\n".join(sections))
    if args.write:
        write_section(HEADING, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
