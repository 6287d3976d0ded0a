"""Per-image appearance: the colour transform a photo's exposure and white balance apply (docs/design.md §6.9).

A photo i sees the scene's neutral colour c through its own affine colour transform

    c_i = (I + D_i) c + b_i,        D_i in R^{3x3}, b_i in R^3,

learned in training beside the fields (NeRF-W's per-image appearance; 3DGS's per-image affine
exposure), pulled towards identity, and dropped at render time: baked assets and the viewer are
appearance-neutral. ``mode`` picks the family: ``gain`` keeps D_i diagonal (a per-channel gain and
offset: exposure and white balance on an sRGB photo, 6 numbers), ``affine`` the full 3 x 4 (12
numbers: also a camera's colour matrix).

Scoring a neutral render against a held-out photo with its own exposure measures the photo's
exposure, not the scene: :func:`cross_fit` fits the held-out photo's transform on one half of the
image and applies it to the other half (both ways, so every pixel is scored by a transform fitted
without it), the protocol of NeRF-W and its successors; the unfitted score is reported beside it.
"""

from __future__ import annotations

import torch
from torch import nn

MODES = ("none", "gain", "affine")


def _check_mode(mode: str) -> None:
    if mode not in MODES[1:]:
        raise ValueError(f"appearance mode: expected 'gain' or 'affine', got {mode!r}")


class AppearanceTable(nn.Module):
    """Per-image colour transforms ``c_i = (I + D_i) c + b_i`` for ``names`` (one row each).

    Starts at identity (or ``init``: name -> 3 x 4 ``[A | b]``, e.g. the blocks' own tables that the
    joint refinement merges). ``penalty`` is ``mean_i (|D_i|_F^2 + |b_i|^2)``, the pull to identity.

    >>> t = AppearanceTable(["a.png", "b.png"], "gain")
    >>> with torch.no_grad():
    ...     t.delta[1] = torch.diag(torch.tensor([0.5, 0.0, 0.0]))
    >>> t(torch.tensor([[0.4, 0.4, 0.4], [0.4, 0.4, 0.4]]), torch.tensor([0, 1])).tolist()
    [[0.4000000059604645, 0.4000000059604645, 0.4000000059604645], [0.6000000238418579, 0.4000000059604645, 0.4000000059604645]]
    """

    def __init__(self, names: list[str], mode: str, init: dict[str, list] | None = None):
        super().__init__()
        _check_mode(mode)
        self.names = list(names)
        self.mode = mode
        n = len(self.names)
        delta = torch.zeros(n, 3, 3)
        bias = torch.zeros(n, 3)
        for i, name in enumerate(self.names):
            if init and name in init:
                m = torch.tensor(init[name], dtype=torch.float32).view(3, 4)
                delta[i] = m[:, :3] - torch.eye(3)
                bias[i] = m[:, 3]
        self.register_buffer("mask", torch.eye(3) if mode == "gain" else torch.ones(3, 3))
        self.delta = nn.Parameter(delta * self.mask)
        self.bias = nn.Parameter(bias)

    def forward(self, rgb: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        """(R, 3) colours seen by images ``index`` (R,) -> (R, 3)."""
        d = (self.delta * self.mask)[index]
        return rgb + torch.einsum("rij,rj->ri", d, rgb) + self.bias[index]

    def penalty(self) -> torch.Tensor:
        return ((self.delta * self.mask) ** 2).sum((1, 2)).mean() + (self.bias ** 2).sum(1).mean()

    def matrices(self) -> torch.Tensor:
        """(n, 3, 4) ``[I + D_i | b_i]``."""
        a = torch.eye(3) + (self.delta * self.mask).detach().cpu()
        return torch.cat([a, self.bias.detach().cpu()[:, :, None]], dim=2)

    def to_json(self, counts: dict[str, int] | None = None) -> dict:
        """``{"mode", "images": {name: {"transform": 3 x 4, "pixels": n}}}`` (the artifact's
        ``appearance.json``; ``pixels``: how many training pixels of the image saw the table)."""
        m = self.matrices()
        return {"mode": self.mode,
                "images": {n: {"transform": [[float(v) for v in row] for row in m[i]],
                               **({"pixels": int(counts.get(n, 0))} if counts is not None else {})}
                           for i, n in enumerate(self.names)}}


def merge(tables: list[dict]) -> dict[str, list]:
    """One transform per image from several ``to_json`` tables (the blocks'): the mean of the
    blocks' 3 x 4 transforms weighted by the pixels each fitted on (equal weights where a table has
    no counts).

    >>> a = {"images": {"x": {"transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "pixels": 3}}}
    >>> b = {"images": {"x": {"transform": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "pixels": 1}}}
    >>> merge([a, b])["x"][0]
    [1.25, 0.0, 0.0, 0.0]
    """
    acc: dict[str, tuple[torch.Tensor, float]] = {}
    for t in tables:
        for name, e in t.get("images", {}).items():
            w = float(e.get("pixels", 1))
            if w <= 0:
                continue
            m = torch.tensor(e["transform"], dtype=torch.float64) * w
            s, tw = acc.get(name, (torch.zeros(3, 4, dtype=torch.float64), 0.0))
            acc[name] = (s + m, tw + w)
    return {n: (s / w).tolist() for n, (s, w) in acc.items()}


def fit(pred: torch.Tensor, gt: torch.Tensor, mode: str = "affine", ridge: float = 1e-4) -> torch.Tensor:
    """The (3, 4) transform ``[A | b]`` that best maps ``pred`` (N, 3) onto ``gt`` (N, 3) in least
    squares, with a ridge of ``ridge`` x N towards identity (a flat or tiny region stays near it).

    >>> p = torch.rand(100, 3, generator=torch.Generator().manual_seed(0))
    >>> t = fit(p, 0.8 * p + 0.1)
    >>> [round(float(v), 3) for v in (t[0, 0], t[0, 1], t[0, 3])]
    [0.8, 0.0, 0.1]
    """
    _check_mode(mode)
    p = pred.double().reshape(-1, 3)
    g = gt.double().reshape(-1, 3)
    n = p.shape[0]
    lam = ridge * max(n, 1)
    x = torch.cat([p, torch.ones(n, 1, dtype=torch.float64)], dim=1)  # (N, 4)
    prior = torch.cat([torch.eye(3, dtype=torch.float64), torch.zeros(3, 1, dtype=torch.float64)], dim=1)
    out = torch.empty(3, 4, dtype=torch.float64)
    if mode == "affine":
        lhs = x.T @ x + lam * torch.eye(4, dtype=torch.float64)
        rhs = x.T @ g + lam * prior.T
        out = torch.linalg.solve(lhs, rhs).T
    else:
        out = prior.clone()
        for c in range(3):
            xc = x[:, [c, 3]]
            lhs = xc.T @ xc + lam * torch.eye(2, dtype=torch.float64)
            rhs = xc.T @ g[:, c] + lam * prior[c, [c, 3]]
            a, b = torch.linalg.solve(lhs, rhs)
            out[c, c], out[c, 3] = a, b
    return out.float()


def apply(rgb: torch.Tensor, transform: torch.Tensor) -> torch.Tensor:
    """``rgb`` (..., 3) through a (3, 4) ``[A | b]``: ``A rgb + b``."""
    t = transform.to(rgb)
    return rgb @ t[:, :3].T + t[:, 3]


#: fewest pixels in the fitting half of an image; below, that half is scored unfitted
MIN_FIT_PIXELS = 64


def cross_fit(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None = None,
              mode: str = "affine") -> torch.Tensor:
    """``pred`` (H, W, 3) with the held-out photo's colour transform applied, fitted on the other
    half of the image: columns ``< W/2`` take the transform fitted on the masked pixels of columns
    ``>= W/2`` and the other way round (a half with fewer than :data:`MIN_FIT_PIXELS` fitting pixels
    leaves the other unfitted). Score the result like the render; every pixel's transform was fitted
    without it.

    >>> g = torch.rand(16, 16, 3, generator=torch.Generator().manual_seed(1))
    >>> bool((cross_fit(g, 0.5 * g + 0.2) - (0.5 * g + 0.2)).abs().max() < 1e-3)
    True
    """
    h, w = pred.shape[:2]
    m = torch.ones(h, w, dtype=torch.bool) if mask is None else mask.bool()
    cols = torch.arange(w)
    left = (cols < w // 2)[None, :].expand(h, w)
    out = pred.clone()
    for half in (left, ~left):
        src = (~half) & m
        if int(src.sum()) < MIN_FIT_PIXELS:
            continue
        t = fit(pred[src], gt[src], mode)
        out[half] = apply(pred[half].float(), t).to(pred.dtype).clamp(0, 1)
    return out
