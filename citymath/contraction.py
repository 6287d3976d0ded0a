"""MERF's piecewise-projective scene contraction (docs/design.md §3.4).

All functions take (..., 3) tensors in a block's local frame (the core cell is [-1, 1] in x and
y) and are differentiable with finite values and gradients for every finite input, including
x = 0, the seam ||x||_inf = 1, ties of the max (|x_i| = |x_j| = ||x||_inf) and |x| up to 1e30
(float32) or more.

With m = ||x||_inf:

    contract(x)_j = x_j                                   if m <= 1
                  = x_j / m                               if |x_j| < m, m > 1
                  = (2 - 1/|x_j|) * sign(x_j)             if |x_j| = m > 1

Notes found while implementing:

* The map is continuous across the seam m = 1 but NOT across the tie set {|x_i| = |x_j| = m > 1}
  (measure zero): approaching a tie from |x_i| < m gives y_i -> 1, at the tie y_i = 2 - 1/m.
  Hence its image is not all of [-2, 2]^3 but the core cube plus six slabs
  {1 < |y_k| < 2, |y_j| <= 1}; the "corner" points with two coordinates above 1 in magnitude
  are only reached on ties (on the diagonal |y_i| = |y_k|).  Every tied component gets the max
  formula here (docs/design.md §3.4); MERF's reference code picks one argmax instead.
* The Jacobian is discontinuous across the seam (identity inside, off-diagonal terms outside).
"""

from __future__ import annotations

import math

import torch

__all__ = ["contract", "uncontract", "contract_jacobian", "world_step"]


def _parts(x: torch.Tensor):
    """Shared pieces: |x|, m = ||x||_inf, the outside mask, tied-max mask and safe denominators."""
    a = x.abs()
    m = torch.amax(a, dim=-1, keepdim=True)  # amax splits its gradient evenly among ties
    outside = m > 1
    m_safe = torch.where(outside, m, torch.ones_like(m))
    is_max = (a == m) & outside
    a_safe = torch.where(is_max, a, torch.ones_like(a))
    return a, m, outside, m_safe, is_max, a_safe


def contract(x: torch.Tensor) -> torch.Tensor:
    """MERF contraction of (..., 3) points into [-2, 2]^3.

    Formula (m = ||x||_inf): ``x`` if m <= 1, else ``x_j / m`` for the non-maximal components
    and ``sign(x_j) (2 - 1/|x_j|)`` for the maximal ones.  Safe divisions (both branches of each
    ``where`` are finite) keep values and gradients finite at 0, on the seam, at ties and at 1e30.

    >>> contract(torch.tensor([[0.5, -0.25, 1.0], [4.0, 2.0, -1.0], [1e30, 0.0, 0.0]]))
    tensor([[ 0.5000, -0.2500,  1.0000],
            [ 1.7500,  0.5000, -0.2500],
            [ 2.0000,  0.0000,  0.0000]])
    """
    a, m, outside, m_safe, is_max, a_safe = _parts(x)
    inv_m = torch.reciprocal(m_safe)
    y_far = x * inv_m
    y_max = torch.sign(x) * (2.0 - torch.reciprocal(a_safe))
    y_out = torch.where(is_max, y_max, y_far)
    return torch.where(outside, y_out, x)


def uncontract(y: torch.Tensor, eps: float | None = None) -> torch.Tensor:
    """Inverse of :func:`contract` on (-2, 2)^3.

    With n = ||y||_inf: ``y`` if n <= 1, else ``clamp(y, -1, 1) / (2 - n)``.  This is the exact
    inverse on the image of ``contract`` and its continuous extension to the corner regions
    (two or more |y_j| > 1), which it maps onto tie points.  ``n`` is clamped to ``2 - eps``
    (default: the dtype's machine epsilon times 2) so that points on or beyond the boundary map to
    a large finite point instead of inf.

    >>> uncontract(torch.tensor([[0.5, -0.25, 1.0], [1.75, 0.5, -0.25]]))
    tensor([[ 0.5000, -0.2500,  1.0000],
            [ 4.0000,  2.0000, -1.0000]])
    """
    if eps is None:
        eps = 2.0 * torch.finfo(y.dtype).eps
    n = torch.amax(y.abs(), dim=-1, keepdim=True)
    outside = n > 1
    n_safe = torch.where(outside, n.clamp(max=2.0 - eps), torch.full_like(n, 1.5))
    x_out = y.clamp(-1.0, 1.0) / (2.0 - n_safe)
    return torch.where(outside, x_out, y)


def contract_jacobian(x: torch.Tensor) -> torch.Tensor:
    """Jacobian J[..., i, j] = d contract(x)_i / d x_j, shape (..., 3, 3).

    Inside (m <= 1): the identity.  Outside, with w = d m / d x (``sign(x_k)`` on the maximal
    component; split evenly among ties, as ``torch.amax``'s gradient is):

        J_ij = delta_ij / m - (x_i / m^2) w_j      for non-maximal rows i
        J_ij = delta_ij / x_i^2                     for maximal rows i

    so it equals ``torch.autograd.functional.jacobian(contract, x)`` everywhere, ties included.

    >>> contract_jacobian(torch.tensor([2.0, 1.0, 0.0]))
    tensor([[ 0.2500,  0.0000,  0.0000],
            [-0.2500,  0.5000,  0.0000],
            [ 0.0000,  0.0000,  0.5000]])
    """
    a, m, outside, m_safe, is_max, a_safe = _parts(x)
    inv_m = torch.reciprocal(m_safe)
    n_ties = is_max.sum(dim=-1, keepdim=True).clamp(min=1).to(x.dtype)
    w = torch.where(is_max, torch.sign(x) / n_ties, torch.zeros_like(x))
    inv_a = torch.reciprocal(a_safe)
    diag = torch.where(is_max, inv_a * inv_a, inv_m.expand_as(x))
    coef = torch.where(is_max, torch.zeros_like(x), x * inv_m * inv_m)  # (x_i/m)/m: no overflow
    j_out = torch.diag_embed(diag) - coef.unsqueeze(-1) * w.unsqueeze(-2)
    eye = torch.eye(x.shape[-1], dtype=x.dtype, device=x.device).expand_as(j_out)
    return torch.where(outside.unsqueeze(-1), j_out, eye)


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis without underflow/overflow and with finite gradients."""
    s = torch.amax(v.abs(), dim=-1, keepdim=True)
    nz = s > 0
    s_safe = torch.where(nz, s, torch.ones_like(s))
    q = ((v / s_safe) ** 2).sum(dim=-1, keepdim=True)  # >= 1 where v != 0
    q_safe = torch.where(nz, q, torch.ones_like(q))
    return torch.where(nz, s_safe * torch.sqrt(q_safe), torch.zeros_like(s))


def world_step(x: torch.Tensor, d: torch.Tensor, dt_contracted) -> torch.Tensor:
    """World distance along direction ``d`` at world point ``x`` that moves contract(x) by ``dt``.

    First order, via the Jacobian: ``s = dt / |J(x) d|``.  Computed in a scaled form,
    J d = K d / m with K d = d_i - (x_i/m)(w.d) on non-maximal rows and d_i/m on maximal rows,
    so s = dt * m / |K d| (an exact division; where m / |K d| would overflow, in log space and
    capped just below the dtype's largest value).  Finite, with finite gradients, for all finite
    inputs (also x ~ 1e30, d = 0).  Shapes: x, d (..., 3); dt broadcastable to (...,);
    returns (...,).

    >>> world_step(torch.tensor([[0.5, 0, 0], [2.0, 0, 0]]), torch.tensor([[1.0, 0, 0], [1.0, 0, 0]]), 0.01)
    tensor([0.0100, 0.0400])
    """
    dt = torch.as_tensor(dt_contracted, dtype=x.dtype, device=x.device)
    a, m, outside, m_safe, is_max, a_safe = _parts(x)
    inv_m = torch.reciprocal(m_safe)
    n_ties = is_max.sum(dim=-1, keepdim=True).clamp(min=1).to(x.dtype)
    w = torch.where(is_max, torch.sign(x) / n_ties, torch.zeros_like(x))
    wd = (w * d).sum(dim=-1, keepdim=True)
    # maximal rows: J_ii d_i = d_i / x_i^2 = (d_i / |x_i|) / m with |x_i| = m
    kd = torch.where(is_max, d * torch.reciprocal(a_safe), d - x * inv_m * wd)
    kd = torch.where(outside, kd, d)
    norm = _safe_norm(kd).squeeze(-1)
    m1 = m_safe.squeeze(-1)
    fin = torch.finfo(x.dtype)
    cap = math.log(fin.max) - 1e-3
    log_ratio = torch.log(m1) - torch.log(norm.clamp(min=fin.tiny))
    sat = log_ratio > cap - 1.0  # m / |K d| would (nearly) overflow
    # ordinary case: exact division
    ratio = m1 / torch.where(sat, torch.ones_like(norm), norm)
    direct = (dt * ratio).clamp(-fin.max, fin.max)
    # saturated case: |dt| * m / |K d| in log space, capped below the largest finite value
    nz = dt != 0
    log_dt = torch.log(torch.where(nz, dt.abs(), torch.ones_like(dt)))
    log_far = log_dt + torch.where(sat, log_ratio, torch.zeros_like(log_ratio))
    far = torch.sign(dt) * torch.exp(torch.clamp(log_far, max=cap))
    return torch.where(sat, far, direct)
