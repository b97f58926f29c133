"""``VesselPath``'s per-step lookups run on Python floats; NumPy's formulas are the reference
(``np.interp`` for the radius, the clamped linear interpolation for the point), over random paths
with repeated vertices (zero-length segments, as in real SWC files) and arc lengths off the path."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from vascsim.navigation import VesselPath


def _path(rng, m: int, dup: bool) -> VesselPath:
    P = np.cumsum(rng.normal(0.0, 1.0, (m, 3)), axis=0)
    if dup and m > 3:
        k = int(rng.integers(1, m - 1))
        P[k] = P[k - 1]                      # a zero-length segment
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    return VesselPath(points=P, s=s, radius=rng.random(m) + 0.5, branch=np.zeros(m, np.int64), branches=[0],
                      nodes=[0, 1], joints=[], target=P[-1])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), m=st.integers(2, 40), dup=st.booleans())
def test_float_lookups_equal_numpys(seed, m, dup):
    rng = np.random.default_rng(seed)
    path = _path(rng, m, dup)
    S = path.s
    xs = np.concatenate([rng.uniform(-3.0, S[-1] + 3.0, 50), S, S - 1e-12, S + 1e-12, [0.0, S[-1], -np.inf, np.inf]])
    for x in xs:
        assert path.radius_at(x) == float(np.interp(x, S, path.radius)), x
        s = min(max(float(x), 0.0), float(S[-1]))
        i = min(max(int(S.searchsorted(s, side="right")) - 1, 0), len(S) - 2)
        ds = float(S[i + 1]) - float(S[i])
        t = 0.0 if ds <= 0 else (s - float(S[i])) / ds
        ref = (1 - t) * path.points[i] + t * path.points[i + 1]
        np.testing.assert_array_equal(path.at(x), ref)
        assert path.at_xyz(x) == tuple(ref.tolist())
    assert math.isnan(path.radius_at(float("nan")))
