"""Hash-grid training-step benchmark: reference (per-level torch) against the fast path.

One step = hash encoding (16 levels, 2 features, 2^19 or 2^17 entries, 3-D) -> MLP 32-64-64-8
(ReLU) -> MSE loss -> backward -> Adam step. The encoding alone (forward + table gradient) is
timed as well. The implementations run side by side in one process, interleaved repetition by
repetition; the median is reported as samples per second, for each thread count asked for
(default 2, then 1). Before timing, one step of each is compared on the same batch (features,
loss, table gradient), so the speed-up is at equal results.

    python bench/bench_hashgrid.py                # print the markdown section
    python bench/bench_hashgrid.py --write        # also (re)write it into docs/benchmarks.md

The section is the text from its "## Hash grid" heading to the next "## " heading; other
sections of docs/benchmarks.md are left as they are. About a minute on an idle 2-core machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.docs import DOC, write_section  # noqa: E402

from citymath import hashgrid as hg  # noqa: E402

HEADING = "## Hash grid"
IMPLS = ("reference", "fast")
LABELS = {
    "reference": "(a) reference: per-level torch, 8 gathers + weighted sum",
    "fast": "(b) fast: fused C++/OpenMP kernel",
}


def machine() -> dict:
    info = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "l3": "?"}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        fields = {k.strip(): v.strip() for k, _, v in (ln.partition(":") for ln in out.splitlines())}
        info.update(
            cpu=fields.get("Model name", info["cpu"]),
            cores=fields.get("CPU(s)", info["cores"]),
            l3=fields.get("L3 cache", "?"),
            flags="avx2" if "avx2" in fields.get("Flags", "").split() else "no avx2",
        )
    except Exception:
        pass
    info.update(torch=torch.__version__, python=platform.python_version(), kernel=hg.kernel_info())
    return info


class Model(torch.nn.Module):
    def __init__(self, log2_size: int, impl: str):
        super().__init__()
        self.enc = hg.HashGrid(
            n_levels=16, n_features=2, log2_hashmap_size=log2_size, base_resolution=16,
            max_resolution=2048, dim=3, impl=impl,
        )
        self.mlp = torch.nn.Sequential(
            torch.nn.Linear(32, 64), torch.nn.ReLU(),
            torch.nn.Linear(64, 64), torch.nn.ReLU(),
            torch.nn.Linear(64, 8),
        )

    def forward(self, x):
        return self.mlp(self.enc(x))


def make(log2_size: int, impl: str, seed: int = 0):
    torch.manual_seed(seed)
    m = Model(log2_size, impl)
    opt = torch.optim.Adam(m.parameters(), lr=1e-2, eps=1e-15, fused=True)
    return m, opt


def train_step(m, opt, x, y, gout):
    opt.zero_grad(set_to_none=True)
    loss = torch.nn.functional.mse_loss(m(x), y)
    loss.backward()
    opt.step()


def encode_step(m, opt, x, y, gout):
    m.enc.table.grad = None
    m.enc(x).backward(gout)


KINDS = {"step": train_step, "encode": encode_step}


def equality(log2_size: int, x, y) -> dict:
    """One step of each implementation from the same initial weights on the same batch."""
    out = {}
    for impl in IMPLS:
        m, _ = make(log2_size, impl)
        feat = m.enc(x)
        loss = torch.nn.functional.mse_loss(m.mlp(feat), y)
        loss.backward()
        out[impl] = (feat.detach(), loss.item(), m.enc.table.grad.clone())
    (fr, lr_, gr), (ff, lf, gf) = out["reference"], out["fast"]
    return {
        "n": x.shape[0],
        "feat_max_abs": (fr - ff).abs().max().item(),
        "feat_scale": fr.abs().max().item(),
        "feat_equal": torch.equal(fr, ff),
        "loss_rel": abs(lr_ - lf) / abs(lr_),
        "grad_rel": (gr - gf).abs().max().item() / max(gr.abs().max().item(), 1e-30),
    }


def breakdown(log2_size: int, x, y, reps: int) -> dict:
    """Median wall time of the parts of a fast-path step."""
    m, opt = make(log2_size, "fast")
    t = {"enc_fwd": [], "mlp": [], "enc_bwd": [], "adam": []}
    for _ in range(reps + 1):
        opt.zero_grad(set_to_none=True)
        t1 = time.perf_counter()
        feat = m.enc(x)
        t2 = time.perf_counter()
        f = feat.detach().requires_grad_()
        torch.nn.functional.mse_loss(m.mlp(f), y).backward()
        t3 = time.perf_counter()
        feat.backward(f.grad)
        t4 = time.perf_counter()
        opt.step()
        t5 = time.perf_counter()
        for k, v in zip(t, (t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            t[k].append(v)
    return {k: statistics.median(v[1:]) for k, v in t.items()}


def run(batch: int, reps: int, sizes: list[int], threads: int) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(1)
    x = torch.rand(batch, 3)
    y = torch.rand(batch, 8)
    gout = torch.randn(batch, 32) * 1e-3
    models = {(s, i): make(s, i) for s in sizes for i in IMPLS}
    cases = [(s, i, k) for s in sizes for i in IMPLS for k in KINDS]
    for s, i, k in cases:  # warm-up (and the one-time kernel build)
        KINDS[k](*models[(s, i)], x, y, gout)
    wall = {c: [] for c in cases}
    cpu = {c: [] for c in cases}
    load0 = os.getloadavg()[0]
    for _ in range(reps):  # interleaved: every case once per repetition
        for c in cases:
            s, i, k = c
            c0, t0 = time.process_time(), time.perf_counter()
            KINDS[k](*models[(s, i)], x, y, gout)
            wall[c].append(time.perf_counter() - t0)
            cpu[c].append(time.process_time() - c0)
    return {
        "threads": threads,
        "wall": {c: statistics.median(v) for c, v in wall.items()},
        "cpu": {c: statistics.median(v) for c, v in cpu.items()},
        "load": (load0, os.getloadavg()[0]),
        "parts": {s: breakdown(s, x, y, max(3, reps)) for s in sizes},
    }


def section(results: list[dict], equal: dict, mach: dict, batch: int, reps: int, wall: float) -> str:
    sizes = sorted({c[0] for c in results[0]["wall"]}, reverse=True)
    lines = [
        HEADING,
        "",
        f"Generated by `python bench/bench_hashgrid.py --write` ({time.strftime('%Y-%m-%d')}, "
        f"took {wall:.0f} s).",
        "",
        f"- Machine: {mach['cpu']}, {mach['cores']} CPUs ({mach.get('flags', '?')}, "
        f"L3 {mach['l3']}); torch {mach['torch']}, Python {mach['python']}; kernel code path: "
        f"{mach['kernel']}; `torch.set_flush_denormal(True)`.",
        f"- Step: encode {batch} random points (3-D, 16 levels, 2 features, base 16, max 2048) "
        "-> MLP 32-64-64-8 (ReLU) -> MSE -> backward -> Adam (fused, lr 1e-2, eps 1e-15). "
        "Encode: the encoding's forward and table gradient alone. Median of "
        f"{reps} interleaved repetitions after one warm-up; CPU = process CPU time.",
        "- Fast path: one C++/OpenMP kernel per direction (`citymath/csrc/hashgrid.cpp`); "
        "forward: index math, weights and gathers fused, AVX2 for 8 points at a time, work "
        "items (level, 2048 points) handed out dynamically in level-major order; backward: "
        "the table gradient is a scatter-add partitioned by level across threads (no atomics, "
        "no per-thread copies), each level zeroed by its owner thread.",
        "- The machine is shared with other jobs: the load average is given with each table. "
        "Above the core count, threads wait for time slices at every parallel region, which "
        "inflates everything and the reference's ~2000 small ops per step most; the "
        "1-thread CPU-time ratio is the least disturbed number.",
    ]
    for r in results:
        w, c = r["wall"], r["cpu"]
        lines += [
            "",
            f"### {r['threads']} thread{'s' if r['threads'] > 1 else ''} "
            f"(load average {r['load'][0]:.1f} -> {r['load'][1]:.1f})",
            "",
            "| implementation | table | what | wall ms | M samples/s | speed-up | CPU s | CPU speed-up |",
            "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        for s in sizes:
            for k in KINDS:
                for i in IMPLS:
                    t, ct = w[(s, i, k)], c[(s, i, k)]
                    rt, rc = w[(s, "reference", k)], c[(s, "reference", k)]
                    lines.append(
                        f"| {LABELS[i]} | 2^{s} | {k} | {t * 1e3:.0f} | {batch / t / 1e6:.3f} | "
                        f"**{rt / t:.1f}x** | {ct:.2f} | {rc / ct:.1f}x |"
                    )
        lines += [
            "",
            "Fast-path step by part (median wall ms): "
            + "; ".join(
                f"2^{s}: encode fwd {p['enc_fwd'] * 1e3:.0f}, MLP fwd+bwd {p['mlp'] * 1e3:.0f}, "
                f"encode bwd {p['enc_bwd'] * 1e3:.0f}, Adam {p['adam'] * 1e3:.0f}"
                for s, p in ((s, r["parts"][s]) for s in sizes)
            )
            + ".",
        ]
    lines += [
        "",
        f"Equal results (one step from the same weights on {next(iter(equal.values()))['n']} "
        "points): "
        + "; ".join(
            f"2^{s}: features {'bit-identical' if e['feat_equal'] else 'max abs diff %.1e' % e['feat_max_abs']}"
            f" (values up to {e['feat_scale']:.1e}), loss rel. diff {e['loss_rel']:.1e}, "
            f"table gradient max abs diff / max {e['grad_rel']:.1e}"
            for s, e in equal.items()
        )
        + ". The fast forward does the reference's float operations in the same order; the "
        "table gradients differ only in the order of summation.",
        "",
        "Dense levels ((res+1)^3 <= T, indexed without hashing): "
        + ", ".join(
            f"{sum(hg.dense_levels(hg.level_resolutions(16, 16, 2048), 3, 2**s))} of 16 at 2^{s}"
            for s in sizes
        )
        + ". The step's MLP and Adam (over every table entry) cost the same in both rows and "
        "bound the end-to-end ratio; the encode rows show the kernel's own ratio.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=1 << 17, help="points per step")
    ap.add_argument("--reps", type=int, default=5, help="interleaved timed repetitions")
    ap.add_argument("--threads", default="2,1", help="thread counts, comma-separated")
    ap.add_argument("--sizes", default="19,17", help="log2 table sizes")
    ap.add_argument("--write", action="store_true", help=f"write the section into {DOC}")
    args = ap.parse_args(argv)
    torch.set_flush_denormal(True)
    t0 = time.perf_counter()
    if not hg.load_extension():
        print(f"error: fast path {hg.kernel_info()}", file=sys.stderr)
        return 1
    sizes = [int(s) for s in args.sizes.split(",")]
    threads = [int(t) for t in args.threads.split(",")]
    results = [run(args.batch, args.reps, sizes, t) for t in threads]
    torch.set_num_threads(threads[0])
    n_eq = min(args.batch, 1 << 16)
    g = torch.Generator().manual_seed(2)
    xe, ye = torch.rand(n_eq, 3, generator=g), torch.rand(n_eq, 8, generator=g)
    equal = {s: equality(s, xe, ye) for s in sizes}
    text = section(results, equal, machine(), args.batch, args.reps, time.perf_counter() - t0)
    print(text)
    if args.write:
        write_section(HEADING, text, DOC)
        print(f"wrote {DOC}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
