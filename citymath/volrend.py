"""Volume rendering on packed rays, full and block-based (docs/design.md §4.1, §5.1), after
nerfacc's volrend.

Packed layout: samples of all rays are concatenated, sorted by ray (and by t within a ray);
``ray_indices`` (S,) long gives each sample's ray, ``n_rays`` the number of rays (rays with no
samples are allowed).  ``sigma`` (S,) density, ``delta`` (S,) interval length, ``values`` (S, C).

Numerics: optical depth tau_i = sigma_i delta_i; alpha_i = -expm1(-tau_i); transmittance
T_i = exp(-sum_{j<i} tau_j) by a *segmented exclusive prefix sum* (Hillis-Steele scan masked by
the position within the segment: every partial sum stays inside one ray, so a large optical depth
on one ray never swamps the next ray's sums as a global cumsum-minus-offset would, and rounding
grows like log2(M) instead of M).  Never a running product of (1 - alpha).  tau is clamped to
1e30 so sums stay finite; values and gradients are finite for sigma up to 1e10, delta down to
1e-12, alpha = 0, alpha = 1, thousands of samples per ray, and empty rays.
"""

from __future__ import annotations

import torch

__all__ = [
    "segment_positions",
    "exclusive_segment_sum",
    "alpha_from_density",
    "transmittance_from_density",
    "weights_from_density",
    "accumulate",
    "render_full",
    "render_blocks",
    "blend_blocks",
]

_TAU_MAX = 1e30


def segment_positions(seg: torch.Tensor) -> torch.Tensor:
    """Position of each element within its run of equal ``seg`` values.

    >>> segment_positions(torch.tensor([0, 0, 0, 2, 2, 3]))
    tensor([0, 1, 2, 0, 1, 0])
    """
    n = seg.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=seg.device)
    ar = torch.arange(n, device=seg.device)
    is_start = torch.ones(n, dtype=torch.bool, device=seg.device)
    is_start[1:] = seg[1:] != seg[:-1]
    start = torch.cummax(torch.where(is_start, ar, torch.zeros_like(ar)), dim=0).values
    return ar - start


def exclusive_segment_sum(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Exclusive prefix sum of ``x`` within segments; ``pos`` = :func:`segment_positions`.

    out_i = sum of x_j over earlier j of the same segment.  Hillis-Steele: shift by one within
    the segment, then for off = 1, 2, 4, ...: y_i += y_{i-off} where pos_i >= off.  Differentiable.

    >>> exclusive_segment_sum(torch.tensor([1., 2., 3., 10., 20.]), torch.tensor([0, 1, 2, 0, 1]))
    tensor([ 0.,  1.,  3.,  0., 10.])
    """
    n = x.shape[0]
    if n == 0:
        return x.clone()
    y = torch.cat([torch.zeros_like(x[:1]), x[:-1]])
    y = torch.where(pos > 0, y, torch.zeros_like(y))
    length = int(pos.max()) + 1
    off = 1
    while off < length:
        shifted = torch.cat([torch.zeros_like(y[:off]), y[:-off]])
        y = y + torch.where(pos >= off, shifted, torch.zeros_like(shifted))
        off *= 2
    return y


def _tau(sigma: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    return (sigma * delta).clamp(max=_TAU_MAX)


def _check_sorted(ray_indices: torch.Tensor) -> None:
    if ray_indices.numel() > 1 and bool((ray_indices[1:] < ray_indices[:-1]).any()):
        raise ValueError("ray_indices must be sorted (samples packed ray by ray)")


def alpha_from_density(sigma: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """alpha = 1 - exp(-sigma delta), computed as -expm1(-sigma delta) (exact for tiny sigma delta).

    >>> alpha_from_density(torch.tensor([0.0, 1e-3, 1.0, 1e10]), torch.tensor([1.0, 1e-6, 1.0, 1e-12]))
    tensor([0.0000e+00, 1.0000e-09, 6.3212e-01, 9.9502e-03])
    """
    return -torch.expm1(-_tau(sigma, delta))


def transmittance_from_density(sigma, delta, ray_indices, n_rays: int) -> torch.Tensor:
    """Exclusive transmittance T_i = exp(-sum_{j<i, same ray} sigma_j delta_j), shape (S,).

    >>> transmittance_from_density(torch.tensor([1., 1., 2.]), torch.tensor([1., 1., 0.5]),
    ...                            torch.tensor([0, 0, 1]), 2)
    tensor([1.0000, 0.3679, 1.0000])
    """
    _check_sorted(ray_indices)
    tau = _tau(sigma, delta)
    return torch.exp(-exclusive_segment_sum(tau, segment_positions(ray_indices)))


def weights_from_density(sigma, delta, ray_indices, n_rays: int):
    """Rendering weights w_i = T_i alpha_i; returns (weights, transmittance, alpha), each (S,).

    >>> w, t, a = weights_from_density(torch.tensor([1., 1.]), torch.tensor([1., 1.]), torch.tensor([0, 0]), 1)
    >>> w
    tensor([0.6321, 0.2325])
    """
    t = transmittance_from_density(sigma, delta, ray_indices, n_rays)
    a = alpha_from_density(sigma, delta)
    return t * a, t, a


def accumulate(weights, values, ray_indices, n_rays: int) -> torch.Tensor:
    """Per-ray sums out_r = sum_{i in r} w_i v_i (segment sum by ``index_add``).

    The sums are accumulated in float64 for float32 (and half) inputs and rounded once: a
    sequential float32 sum of thousands of samples would otherwise dominate the error budget.

    ``values`` (S, C) gives (n_rays, C); (S,) gives (n_rays,); None accumulates the weights
    alone into (n_rays, 1), as nerfacc does.

    >>> accumulate(torch.tensor([0.5, 0.5, 1.0]), torch.tensor([[1., 0.], [0., 1.], [2., 2.]]),
    ...            torch.tensor([0, 0, 2]), 3)
    tensor([[0.5000, 0.5000],
            [0.0000, 0.0000],
            [2.0000, 2.0000]])
    """
    if values is None:
        src = weights[:, None]
    else:
        src = weights.reshape(weights.shape[0], *([1] * (values.dim() - 1))) * values
    acc = torch.float64 if src.dtype in (torch.float16, torch.bfloat16, torch.float32) else src.dtype
    out = torch.zeros((n_rays,) + tuple(src.shape[1:]), dtype=acc, device=src.device)
    return out.index_add(0, ray_indices, src.to(acc)).to(src.dtype)


def render_full(sigma, delta, values, ray_indices, n_rays: int):
    """Full volume rendering: C_r = sum_i T_i alpha_i c_i, opacity_r = 1 - exp(-sum_i tau_i).

    Returns (colour/features (n_rays, C), opacity (n_rays,)); opacity equals sum_i w_i exactly in
    exact arithmetic and is computed as -expm1(-sum tau) (accurate for small and near-1 values).

    >>> c, a = render_full(torch.tensor([1., 1.]), torch.tensor([1., 1.]), torch.tensor([[1.], [0.]]),
    ...                    torch.tensor([0, 0]), 2)
    >>> c, a
    (tensor([[0.6321],
            [0.0000]]), tensor([0.8647, 0.0000]))
    """
    w, _, _ = weights_from_density(sigma, delta, ray_indices, n_rays)
    colour = accumulate(w, values, ray_indices, n_rays)
    tau_sum = accumulate(_tau(sigma, delta), None, ray_indices, n_rays)[:, 0]
    return colour, -torch.expm1(-tau_sum)


def render_blocks(sigma, delta, values, ray_indices, block_ids, n_rays: int, n_blocks: int,
                  return_optical_depth: bool = False):
    """Block-based rendering: every block renders its own samples of each ray alone.

        C^k_r = sum_{i in (r,k)} T^k_i alpha_i c_i,   T^k_i = exp(-sum_{j<i, j in (r,k)} tau_j)
        alpha^k_r = 1 - exp(-sum_{i in (r,k)} tau_i)

    Returns (C^k (n_rays, n_blocks, C), alpha^k (n_rays, n_blocks)), plus the optical depths
    tau^k (n_rays, n_blocks) if ``return_optical_depth`` (pass them to :func:`blend_blocks` to
    blend in log space, exact even where alpha^k rounds to 1).  A block's samples of a ray are
    normally consecutive (a ray crosses a prism once); if not, they are gathered in ray order
    by a stable sort first.  Blocks with no samples on a ray give C^k = 0, alpha^k = 0.

    >>> c, a = render_blocks(torch.tensor([1., 1.]), torch.tensor([1., 1.]), torch.tensor([[1.], [1.]]),
    ...                      torch.tensor([0, 0]), torch.tensor([0, 1]), 1, 2)
    >>> c[..., 0], a
    (tensor([[0.6321, 0.6321]]), tensor([[0.6321, 0.6321]]))
    """
    _check_sorted(ray_indices)
    s = sigma.shape[0]
    if s and (int(block_ids.min()) < 0 or int(block_ids.max()) >= n_blocks):
        raise ValueError(f"block_ids must lie in [0, {n_blocks})")
    key = ray_indices.long() * n_blocks + block_ids.long()
    if s:
        is_start = torch.ones(s, dtype=torch.bool, device=key.device)
        is_start[1:] = key[1:] != key[:-1]
        runs = torch.zeros(n_rays * n_blocks, dtype=torch.long, device=key.device)
        runs.index_add_(0, key, is_start.long())
        if int(runs.max()) > 1:  # some block's samples are split on a ray: gather them
            perm = torch.sort(key, stable=True).indices
            key, sigma, delta, values = key[perm], sigma[perm], delta[perm], values[perm]
    tau = _tau(sigma, delta)
    t = torch.exp(-exclusive_segment_sum(tau, segment_positions(key)))
    w = t * (-torch.expm1(-tau))
    nk = n_rays * n_blocks
    colours = accumulate(w, values, key, nk).reshape((n_rays, n_blocks) + tuple(values.shape[1:]))
    depth = accumulate(tau, None, key, nk)[:, 0].reshape(n_rays, n_blocks)
    alphas = -torch.expm1(-depth)
    if return_optical_depth:
        return colours, alphas, depth
    return colours, alphas


def blend_blocks(colors, alphas, order, optical_depth=None):
    """Front-to-back blend of per-block renders: C = sum_k prod_{j<k}(1 - alpha^j) C^k.

    ``colors`` (n_rays, n_blocks, C), ``alphas`` (n_rays, n_blocks), ``order`` (n_rays, K) long:
    per ray the block visited k-th (K <= n_blocks; entries < 0 are padding and skipped).
    Returns (C (n_rays, C), alpha (n_rays,)) with alpha = sum_k T^k alpha^k = 1 - prod_k(1 - alpha^k).
    The exclusive product T^k is a cumulative product over the few blocks of a ray (K factors,
    relative error <= K eps; its backward is exact at alpha = 1); if ``optical_depth`` (from
    :func:`render_blocks`) is given, T^k = exp(-exclusive cumsum of tau) instead, which is the
    full-rendering transmittance to the last bit of the optical depth.  When ``order`` is the
    ray's crossing order this equals :func:`render_full` to float32 rounding.

    >>> c, a = blend_blocks(torch.tensor([[[0.5], [0.5]]]), torch.tensor([[0.5, 0.5]]), torch.tensor([[0, 1]]))
    >>> c, a
    (tensor([[0.7500]]), tensor([0.7500]))
    """
    order = order.long()
    valid = order >= 0
    idx = order.clamp(min=0)
    a = torch.gather(alphas, 1, idx)
    a = torch.where(valid, a, torch.zeros_like(a))
    cidx = idx.reshape(idx.shape + (1,) * (colors.dim() - 2)).expand(idx.shape + colors.shape[2:])
    c = torch.gather(colors, 1, cidx)
    c = torch.where(valid.reshape(valid.shape + (1,) * (colors.dim() - 2)), c, torch.zeros_like(c))
    if optical_depth is not None:
        tau = torch.gather(optical_depth, 1, idx)
        tau = torch.where(valid, tau, torch.zeros_like(tau))
        excl = torch.cat([torch.zeros_like(tau[:, :1]), torch.cumsum(tau[:, :-1], dim=1)], dim=1)
        trans = torch.exp(-excl)
    else:
        one_minus = 1.0 - a
        trans = torch.cat([torch.ones_like(a[:, :1]), torch.cumprod(one_minus[:, :-1], dim=1)], dim=1)
    tw = trans.reshape(trans.shape + (1,) * (colors.dim() - 2))
    return (tw * c).sum(dim=1), (trans * a).sum(dim=1)
