"""citymath.sampling.ray_segments against an independent numeric arc length (docs/design.md §4.2).

The reference is a dense float64 polyline through an independent NumPy copy of MERF's contraction
(every component tied for the max takes the maximal formula), with the chords that straddle a jump
of the contraction (a tie |x_i| = |x_j| > 1 crossed) left out: the arc length of contract(o + t d),
the integral of its speed, which is what the sampler's contracted step measures.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import given, settings, strategies as st

from citymath.sampling import contracted_distance, ray_segments


def _contract(x: np.ndarray) -> np.ndarray:
    a = np.abs(x)
    m = a.max(-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.where(a == m, np.sign(x) * (2.0 - 1.0 / a), x / m)
    return np.where(m > 1.0, y, x)


def _arc_length(o, d, t0: float, t1: float, n: int = 400_000) -> float:
    """Contracted arc length of o + t d for t in [t0, t1]: n chords up to t0 + 100, n more
    geometrically spaced beyond."""
    o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
    near = min(t1, t0 + 100.0)
    t = np.linspace(t0, near, n)
    if t1 > near:
        t = np.concatenate([t, np.geomspace(near, t1, n)[1:]])
    x = o + t[:, None] * d
    a = np.abs(x)
    m = a.max(-1)
    arg = a.argmax(-1)
    region = 2 * arg + (np.take_along_axis(x, arg[:, None], -1)[:, 0] > 0)
    n_max = (a == m[:, None]).sum(-1)
    chord = np.linalg.norm(np.diff(_contract(x), axis=0), axis=1)
    jump = (m[1:] > 1) & (m[:-1] > 1) & ((region[1:] != region[:-1]) | (n_max[1:] != n_max[:-1]))
    return float(chord[~jump].sum())


def _length(o, d, t_max: float) -> float:
    segs = ray_segments(torch.tensor([o], dtype=torch.float64), torch.tensor([d], dtype=torch.float64), 0.0, t_max)
    return float(segs.length[0])


def test_arc_length_through_a_tie_is_the_reported_case():
    # o + t d runs in the +x pyramid (x = 4 is the max) until y = 4 at t = 7, a tie, then in the
    # +y pyramid: contracted (1.75, -0.75 -> 1, 0.05), a jump to (1, 1.75, 0.05), then a straight
    # line towards (0, 2, 0). Up to t = 40 (y = 37) the arc length is
    # 1.75 + (1 - 4/37) sqrt(1.065) = 2.6704; a polyline through contract() at the breakpoints
    # (the tie point (1.75, 1.75, 0.05) included) would measure 4.158 by counting the jump.
    o, d = (4.0, -3.0, 0.2), (0.0, 1.0, 0.0)
    exact = 1.75 + (1.0 - 4.0 / 37.0) * math.sqrt(1.065)
    assert abs(exact - 2.6704) < 1e-4
    assert abs(_arc_length(o, d, 0.0, 40.0, n=2_000_000) - exact) < 1e-5
    assert abs(_length(o, d, 40.0) - exact) < 1e-9
    # the whole ray (to the default t_max = 1e7): 1.75 + (1 - 4/(1e7 - 3)) sqrt(1.065) = 2.78199
    assert abs(_length(o, d, 1e7) - (1.75 + (1.0 - 4.0 / (1e7 - 3.0)) * math.sqrt(1.065))) < 1e-9


def test_arc_length_along_a_tie_plane():
    # x = y = 3 - t/sqrt2 on the whole ray: both components stay on the maximal formula, so the
    # contracted path is (5/3, 5/3, 1/6) -> (1, 1, 0.5) [1.0], the core cube [2 sqrt2], then
    # (-1, -1, 0.5) -> (-2, -2, 0) [1.5]
    o, d = (3.0, 3.0, 0.5), (-math.sqrt(0.5), -math.sqrt(0.5), 0.0)
    exact = 1.0 + 2.0 * math.sqrt(2.0) + 1.5
    assert abs(_arc_length(o, d, 0.0, 1e7) - exact) < 1e-3
    assert abs(_length(o, d, 1e7) - exact) < 1e-6


_coord = st.integers(-12, 12).map(lambda k: k / 2.0)  # half-integers: ties and cube faces are common
_dcomp = st.integers(-3, 3)


@settings(max_examples=40, deadline=None)
@given(o=st.tuples(_coord, _coord, _coord), d=st.tuples(_dcomp, _dcomp, _dcomp).filter(any),
       t_max=st.sampled_from([3.0, 40.0, 1e7]))
def test_arc_length_matches_numeric_integration(o, d, t_max):
    d = np.asarray(d, np.float64)
    d = tuple(d / np.linalg.norm(d))
    assert abs(_length(o, d, t_max) - _arc_length(o, d, 0.0, t_max)) < 2e-3


def test_random_rays_and_contracted_distance():
    g = np.random.default_rng(0)
    o = g.uniform(-5.0, 5.0, (12, 3))
    d = g.normal(size=(12, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    segs = ray_segments(torch.from_numpy(o), torch.from_numpy(d), 0.0, 1e7)
    t = torch.from_numpy(g.uniform(0.5, 30.0, 12))
    partial = contracted_distance(segs, t)
    for k in range(12):
        assert abs(float(segs.length[k]) - _arc_length(o[k], d[k], 0.0, 1e7)) < 2e-3
        assert abs(float(partial[k]) - _arc_length(o[k], d[k], 0.0, float(t[k]))) < 2e-3
