"""Training losses of the MERF submodel (docs/design.md §6.5), on packed samples (nerfacc layout).

Packed samples: flat tensors over all samples of a batch of rays, ``ray_indices`` (S,) long sorted
ascending (the samples of a ray are contiguous and ordered front to back). All losses return scalar
tensors; every one is finite for empty inputs (zero) and for rays without samples.

- ``charbonnier``: sqrt((x - y)^2 + eps^2), mean (City-on-Web eps 5e-3).
- ``distortion``: mip-NeRF 360's L_dist = sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (s1_i - s0_i), on
  sample intervals [s0, s1] in a ray coordinate (here: contracted arc length), computed in O(S)
  with per-ray prefix sums; mean over rays.
- ``sparsity``: mean(1 - exp(-sigma * step)) at random points: the opacity a sample of length
  ``step`` would have there; pushes empty space to zero density.
- ``accumulation_entropy``: binary cross-entropy of the opacity with itself, -(a log a + (1-a) log(1-a)):
  pushes each ray's opacity to 0 or 1.
- ``sparse_depth``: per ray with a target (from a sparse SfM point), the weight that lies farther than
  a window from the target, softly (quadratic inside the window, 1 outside), plus the weight the ray
  misses altogether (its transmittance past the last sample): sum_i w_i min(((s_i - s*)/window)^2, 1)
  + (1 - opacity); mean over rays with targets.
"""

from __future__ import annotations

import torch

__all__ = ["charbonnier", "distortion", "sparsity", "accumulation_entropy", "sparse_depth", "segment_starts"]


def charbonnier(pred: torch.Tensor, target: torch.Tensor, eps: float = 5e-3) -> torch.Tensor:
    return torch.sqrt((pred - target) ** 2 + eps * eps).mean()


def segment_starts(ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Index of each ray's first sample in the packed arrays, (n_rays + 1,) with the total at the end."""
    counts = torch.bincount(ray_indices, minlength=n_rays)
    return torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])


def _exclusive_segment_cumsum(x: torch.Tensor, ray_indices: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """Per-ray exclusive prefix sum of packed ``x`` (float64 inside for precision)."""
    c = torch.cumsum(x.double(), 0)
    c = torch.cat([c.new_zeros(1), c])  # c[k] = sum of x[:k]
    excl = c[:-1] - c[starts[ray_indices]]
    return excl.to(x.dtype)


def distortion(weights: torch.Tensor, s0: torch.Tensor, s1: torch.Tensor, ray_indices: torch.Tensor,
               n_rays: int) -> torch.Tensor:
    if weights.numel() == 0 or n_rays == 0:
        return weights.sum() * 0.0
    starts = segment_starts(ray_indices, n_rays)
    mid = 0.5 * (s0 + s1)
    w_before = _exclusive_segment_cumsum(weights, ray_indices, starts)
    wm_before = _exclusive_segment_cumsum(weights * mid, ray_indices, starts)
    # sum_{i,j} w_i w_j |m_i - m_j| = 2 sum_i w_i (m_i W_<i - (wm)_<i)  (samples sorted by m)
    inter = 2.0 * weights * (mid * w_before - wm_before)
    intra = weights * weights * (s1 - s0) / 3.0
    return (inter + intra).sum() / n_rays


def sparsity(sigma: torch.Tensor, step: torch.Tensor | float) -> torch.Tensor:
    if sigma.numel() == 0:
        return sigma.sum() * 0.0
    return (1.0 - torch.exp(-sigma * step)).mean()


def accumulation_entropy(opacity: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    if opacity.numel() == 0:
        return opacity.sum() * 0.0
    a = opacity.clamp(eps, 1.0 - eps)
    return -(a * torch.log(a) + (1.0 - a) * torch.log(1.0 - a)).mean()


def sparse_depth(weights: torch.Tensor, s_mid: torch.Tensor, ray_indices: torch.Tensor, opacity: torch.Tensor,
                 target: torch.Tensor, window: float) -> torch.Tensor:
    """``target`` (n_rays,) in the same ray coordinate as ``s_mid``, NaN where a ray has none."""
    has = torch.isfinite(target)
    n = int(has.sum())
    if n == 0:
        return opacity.sum() * 0.0
    tgt = torch.where(has, target, torch.zeros_like(target))
    r = ((s_mid - tgt[ray_indices]) / window) ** 2
    per = torch.zeros_like(opacity).index_add_(0, ray_indices, weights * r.clamp(max=1.0))
    per = per + (1.0 - opacity)
    return per[has].sum() / n
