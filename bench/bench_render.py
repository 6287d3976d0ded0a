"""Work-precision of packed volume rendering: full vs block-based, float32 vs float64.

For rays through haze and a sharp surface (the setting of docs/design.md §5.1: 7 channels = RGB + 4
features, blocks = consecutive runs of samples), times render_full and render_blocks +
blend_blocks (forward, forward+backward) and reports, against samples per ray,

* the float32 arithmetic error of each method against the same samples in float64,
* the error of a float32 running product of (1 - alpha) (what docs/design.md §4.1 rules out),
* the discretization error against a 16384-samples-per-ray float64 render of the same rays.

    python bench/bench_render.py                  # writes docs/bench_render.md
    python bench/bench_render.py --spp 16,256 --budget 65536 --out -
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from citymath.volrend import alpha_from_density, blend_blocks, render_blocks, render_full

C = 7


def scene(n_rays: int, spp: int, gen_seed: int = 0, dtype=torch.float64):
    """Packed samples on t in [0, 4]: haze 0.05 plus a Gaussian shell of peak 400 at a random depth."""
    g1 = torch.Generator().manual_seed(gen_seed)
    g2 = torch.Generator().manual_seed(gen_seed + 1)  # separate streams: ray k is the same for any n_rays
    t_s = 1.0 + 2.5 * torch.rand(n_rays, 1, generator=g1, dtype=torch.float64)
    colour = torch.rand(n_rays, 1, C, generator=g2, dtype=torch.float64)
    t = (torch.arange(spp, dtype=torch.float64) + 0.5) * (4.0 / spp)
    t = t.expand(n_rays, spp)
    sigma = 0.05 + 400.0 * torch.exp(-(((t - t_s) / 0.03) ** 2))
    values = 0.5 + 0.5 * torch.sin(3.0 * t[..., None] + 6.28 * colour)
    delta = torch.full_like(t, 4.0 / spp)
    ray = torch.arange(n_rays).repeat_interleave(spp)
    return sigma.reshape(-1).to(dtype), delta.reshape(-1).to(dtype), values.reshape(-1, C).to(dtype), ray, t.reshape(-1)


def timed(fn, repeat: int) -> float:
    fn()  # warm-up
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spp", default="16,64,256,1024,4096", help="comma-separated samples per ray")
    ap.add_argument("--budget", type=int, default=2**18, help="samples per row (rays = budget / spp)")
    ap.add_argument("--blocks", type=int, default=8, help="blocks per ray")
    ap.add_argument("--repeat", type=int, default=5, help="timing repeats (median)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--ref-rays", type=int, default=64, help="rays for the discretization reference")
    ap.add_argument("--out", default="docs/bench_render.md", help="markdown output ('-' = stdout only)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    spps = [int(s) for s in args.spp.split(",")]

    # discretization reference: the same rays, 16384 samples, float64
    ref_spp = 16384
    s, d, v, r, _ = scene(args.ref_rays, ref_spp)
    c_conv, _ = render_full(s, d, v, r, args.ref_rays)

    rows = []
    for spp in spps:
        n_rays = max(args.ref_rays, args.budget // spp)
        s64, d64, v64, ray, t = scene(n_rays, spp)
        blk = torch.clamp((t / 4.0 * args.blocks).long(), max=args.blocks - 1)
        order = torch.arange(args.blocks).repeat(n_rays, 1)
        s32, d32, v32 = s64.float(), d64.float(), v64.float()

        def full(s_=s32, d_=d32, v_=v32):
            return render_full(s_, d_, v_, ray, n_rays)

        def blocks(s_=s32, d_=d32, v_=v32):
            ck, ak = render_blocks(s_, d_, v_, ray, blk, n_rays, args.blocks)
            return blend_blocks(ck, ak, order)

        def with_grad(fn):
            def run():
                sg, vg = s32.clone().requires_grad_(), v32.clone().requires_grad_()
                c, a = fn(sg, d32, vg)
                (c.sum() + a.sum()).backward()
            return run

        ms = [timed(full, args.repeat), timed(blocks, args.repeat),
              timed(with_grad(full), args.repeat), timed(with_grad(blocks), args.repeat)]
        c64, _ = render_full(s64, d64, v64, ray, n_rays)
        err = lambda c: (c.double() - c64).abs().max().item()  # noqa: E731
        alpha = alpha_from_density(s32, d32).reshape(n_rays, spp)
        t_prod = torch.cat([torch.ones(n_rays, 1), torch.cumprod(1 - alpha, 1)[:, :-1]], 1)
        c_prod = ((t_prod * alpha)[..., None] * v32.reshape(n_rays, spp, C)).double().sum(1)
        disc = (c64[: args.ref_rays] - c_conv).abs().max().item()
        rows.append((spp, n_rays, n_rays * spp, *ms, err(full()[0]), err(blocks()[0]), err(c_prod), disc))
        print(f"spp {spp}: done", file=sys.stderr)

    head = ("| spp | rays | samples | full fwd ms | blocks fwd ms | full f+b ms | blocks f+b ms "
            "| f32 err full | f32 err blocks | f32 err cumprod(1-a) | discretization err |")
    lines = [
        "# Volume rendering: work and precision",
        "",
        f"Generated by `python bench/bench_render.py {' '.join(argv if argv is not None else sys.argv[1:])}`"
        f" (torch {torch.__version__}, {args.threads} CPU thread(s), {platform.machine()}, "
        f"{args.blocks} blocks per ray, {C} channels).",
        "Errors are max abs over rays and channels (values in [0, 1]); `f32 err` is float32 against the same",
        "samples in float64; `discretization err` is float64 against 16384 samples per ray "
        f"({args.ref_rays} rays).",
        "",
        head,
        "|" + "|".join(["---"] * (head.count("|") - 1)) + "|",
    ]
    for row in rows:
        spp, n, S, a, b, c, dd, e1, e2, e3, e4 = row
        lines.append(f"| {spp} | {n} | {S} | {a:.1f} | {b:.1f} | {c:.1f} | {dd:.1f} "
                     f"| {e1:.1e} | {e2:.1e} | {e3:.1e} | {e4:.1e} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out != "-":
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
