"""Lumen and wall proxies: analytic truth on straight tubes, a Y and a loop."""

import math

import numpy as np
import pytest

from recon.errors import InputError
from scenes._geometry import point_segment_distance, round_cone_sdf
from scenes.proxies import (ProxyParams, centerline_sections, lumen_proxies, ring_metrics, wall_proxies)

from _scene_graphs import loop, straight_tube, y_bifurcation

INSTR = 0.014 * 25.4  # thinnest instrument of the tests: a 0.014" wire, mm


def _brute_round_cone_sdf(x, a, b, ra, rb, n=4001):
    """Distance to a round cone from its 2-D convex hull outline (exact up to the outline's chords)."""
    from matplotlib.path import Path
    from scipy.spatial import ConvexHull

    L = np.linalg.norm(b - a)
    w = (b - a) / L
    th = np.linspace(0, 2 * np.pi, n)
    P = np.concatenate([np.c_[ra * np.cos(th), ra * np.sin(th)], np.c_[L + rb * np.cos(th), rb * np.sin(th)]])
    poly = P[ConvexHull(P).vertices]
    xa = (x - a) @ w
    ya = np.linalg.norm((x - a) - xa[:, None] * w, axis=1)
    q = np.c_[xa, ya]
    A, B = poly, np.roll(poly, -1, axis=0)
    d = np.full(len(q), np.inf)
    for s0, s1 in zip(A, B):
        ab = s1 - s0
        t = np.clip(((q - s0) @ ab) / (ab @ ab), 0, 1)
        d = np.minimum(d, np.linalg.norm(q - (s0 + t[:, None] * ab), axis=1))
    d[Path(poly).contains_points(q)] *= -1
    return d


@pytest.mark.parametrize("ra,rb", [(1.0, 0.5), (0.7, 0.7), (0.3, 1.2)])
def test_round_cone_sdf_matches_hull_outline(ra, rb):
    rng = np.random.default_rng(1)
    a, b = np.array([0.0, 1.0, -1.0]), np.array([2.5, -0.5, 1.0])
    x = rng.uniform(-3, 4, (1500, 3))
    n = len(x)
    d = round_cone_sdf(x, np.tile(a, (n, 1)), np.tile(b, (n, 1)), np.full(n, ra), np.full(n, rb))
    # tolerance: the 4001-gon outline's chord sag, r (1 - cos(pi / 4001)) < 1e-6 mm
    np.testing.assert_allclose(d, _brute_round_cone_sdf(x, a, b, ra, rb), atol=2e-6)


def test_lumen_proxies_one_per_section_pair_with_provenance():
    g = y_bifurcation()
    sec = centerline_sections(g)
    lp = lumen_proxies(sec)
    assert len(lp) == sum(len(s.s) - 1 for s in sec.values())
    for bid, s in sec.items():
        sel = lp.branch == bid
        np.testing.assert_array_equal(lp.segment[sel], np.arange(len(s.s) - 1))
        np.testing.assert_allclose(lp.p0[sel], s.centers[:-1])
        np.testing.assert_allclose(lp.p1[sel], s.centers[1:])
        np.testing.assert_allclose(lp.r0[sel], s.radii[:-1])
        np.testing.assert_allclose(lp.s1[sel], s.s[1:])
    # the graph's branch polylines are the centrelines: s is their arc length
    for bid, b in g.branches.items():
        assert lp.s1[lp.branch == bid][-1] == pytest.approx(b.length)


def test_merge_keeps_dropped_sections_within_tolerance():
    g = loop()
    sec = centerline_sections(g)
    full = lumen_proxies(sec)
    tol = 0.05
    lp = lumen_proxies(sec, merge_tol_mm=tol)
    assert len(lp) < len(full)
    for bid, s in sec.items():
        sel = np.nonzero(lp.branch == bid)[0]
        for j in sel:
            inner = np.arange(lp.sec0[j] + 1, lp.sec1[j])
            if not len(inner):
                continue
            c = s.centers[inner]
            off = point_segment_distance(c, np.broadcast_to(lp.p0[j], c.shape), np.broadcast_to(lp.p1[j], c.shape))
            assert np.all(off <= tol + 1e-9)
    # a straight constant-radius tube merges into one proxy
    st = lumen_proxies(centerline_sections(straight_tube()), merge_tol_mm=1e-6)
    assert len(st) == 1


def test_straight_tube_rings_are_closed_and_tangent_to_the_lumen():
    g = straight_tube(radius=2.0)
    sec = centerline_sections(g)
    lp = lumen_proxies(sec)
    params = ProxyParams()
    wp = wall_proxies(sec, g, lp, thinnest_instrument_mm=INSTR, params=params)
    K = wp.ring_count[0]
    assert len(wp) == K * len(lp)                      # no cut, no dome on a lone tube
    w = params.wall_radius_frac * 2.0
    np.testing.assert_allclose(wp.radius, w)
    for p in (wp.p0, wp.p1):                           # every axis point at r + w from the centreline
        np.testing.assert_allclose(np.linalg.norm(p[:, :2], axis=1), 2.0 + w, rtol=1e-12)
    gap, env, _ = ring_metrics(2.0, w, K)
    assert gap < 0 and wp.report["gap_below_instrument"]
    assert env <= params.envelope_frac * 2.0 + 1e-12
    _, env_prev, _ = ring_metrics(2.0, w, K - 1)
    assert env_prev > params.envelope_frac * 2.0       # K is the smallest count that meets the target
    # numeric inner envelope: march out from the axis between two neighbours until a wall is hit
    th = math.pi / K
    ray = np.array([math.cos(th), math.sin(th), 0.0])
    rho = np.linspace(0, 4, 40001)
    x = rho[:, None] * ray + np.array([0, 0, 30.0])
    j = np.nonzero(np.abs(0.5 * (wp.p0[:, 2] + wp.p1[:, 2]) - 30.0) < 3.0)[0]
    d = np.min([point_segment_distance(x, np.broadcast_to(wp.p0[i], x.shape), np.broadcast_to(wp.p1[i], x.shape))
                - wp.radius[i] for i in j], axis=0)
    first_hit = rho[np.argmax(d <= 0)]
    assert first_hit - 2.0 == pytest.approx(float(env), abs=2e-4)   # ray step 1e-4 mm


def test_ring_count_keeps_a_thin_wire_out_of_the_seams_of_a_wide_vessel():
    """A 0.014" wire (radius 0.178 mm) in a 7.6 mm aorta: 14 capsules meet envelope_frac, but the
    wire's axis could rest 0.45 mm past the lumen wall in a seam (more than its radius: an escape
    for the harness). The ring count rises until the axis stays within half a radius; a 0.035"
    wire keeps the 14."""
    g = straight_tube(radius=7.6)
    sec = centerline_sections(g)
    lp = lumen_proxies(sec)
    params = ProxyParams()
    w = params.wall_radius_frac * 7.6
    counts = {}
    for instr in (0.3556, 0.889):
        wp = wall_proxies(sec, g, lp, thinnest_instrument_mm=instr, params=params, measure_gaps=False)
        K, a = wp.ring_count[0], 0.5 * instr
        _, env, env_a = ring_metrics(7.6, w, K, a)
        assert env <= params.envelope_frac * 7.6 + 1e-12
        assert env_a - a <= params.instrument_excursion_frac * a + 1e-12
        assert wp.report["instrument_axis_excursion_max_mm"] == pytest.approx(env_a - a, abs=1e-9)
        _, env_p, env_ap = ring_metrics(7.6, w, K - 1, a)          # K is the smallest that meets both
        assert env_p > params.envelope_frac * 7.6 or env_ap - a > params.instrument_excursion_frac * a
        counts[instr] = K
    _, _, thin_at_14 = ring_metrics(7.6, w, 14, 0.178)
    assert thin_at_14 - 0.178 > 0.178                      # what 14 capsules would allow
    assert counts[0.889] == 14 and counts[0.3556] == 21


def _max_penetration_into_other_lumens(wp, lp, samples=41):
    t = np.linspace(0, 1, samples)
    worst = 0.0
    for i in range(len(wp)):
        x = wp.p0[i] + t[:, None] * (wp.p1[i] - wp.p0[i])
        other = lp.branch != wp.branch[i]
        if not np.any(other):
            continue
        P0, P1, R0, R1 = lp.p0[other], lp.p1[other], lp.r0[other], lp.r1[other]
        d = round_cone_sdf(np.repeat(x, len(P0), axis=0), np.tile(P0, (len(x), 1)), np.tile(P1, (len(x), 1)),
                           np.tile(R0, len(x)), np.tile(R1, len(x)))
        pen = wp.radius[i] - d
        tol = 0.05 * np.minimum(np.tile(R0, len(x)), np.tile(R1, len(x)))
        worst = max(worst, float((pen - tol).max()))
    return worst


@pytest.mark.parametrize("make", [y_bifurcation, loop], ids=["Y", "loop"])
def test_walls_leave_branch_entrances_open_and_seal_junctions(make):
    g = make()
    sec = centerline_sections(g)
    lp = lumen_proxies(sec)
    wp = wall_proxies(sec, g, lp, thinnest_instrument_mm=INSTR)
    rep = wp.report
    assert rep["removed_capsules"] > 0 and rep["cut_capsules"] > 0   # entrances were opened
    assert np.any(wp.kind != 0)                                        # domes close the shared ends
    # brute force over every (wall sample, other-branch proxy) pair: nothing blocks an entrance
    # beyond the stated tolerance (5 % of that branch's radius), up to the 41-sample resolution
    step = float(np.max(np.linalg.norm(wp.p1 - wp.p0, axis=1))) / 40
    assert _max_penetration_into_other_lumens(wp, lp) <= step
    assert rep["entrance_intrusion_max_mm"] <= rep["entrance_tol_max_mm"] + 1e-12
    # no gap an instrument could pass through, at junctions included
    assert rep["junction_gap_samples"] > 100
    assert rep["gap_max_mm"] < INSTR and rep["gap_below_instrument"]


def test_junction_gap_detects_a_missing_dome():
    """The sampled gap measure is not vacuous: without domes the Y's junction leaks (with wall
    capsules of half the lumen radius; fatter ones, the default, close this Y even without)."""
    from scenes.proxies import WallProxies, _junction_gaps

    g = y_bifurcation()
    sec = centerline_sections(g)
    lp = lumen_proxies(sec)
    wp = wall_proxies(sec, g, lp, thinnest_instrument_mm=INSTR, params=ProxyParams(wall_radius_frac=0.5))
    keep = wp.kind == 0
    bare = WallProxies(*(getattr(wp, k)[keep] for k in ("p0", "p1", "radius", "branch", "segment", "ring", "piece",
                                                        "kind", "level")), wp.ring_count, {})
    near = {(int(b), int(s)) for b, s in zip(lp.branch, lp.segment)}
    ends = [(0, sec[0].centers[-1], 2.0, 1.0, wp.ring_count[0])]
    assert _junction_gaps(bare, lp, near, ends, 0.5 * INSTR)["junction_gap_max_mm"] > 0.1
    assert _junction_gaps(wp, lp, near, ends, 0.5 * INSTR)["junction_gap_max_mm"] < INSTR


def test_open_end_is_not_a_gap():
    """Past the plane of an open end's wall ring is the vessel's own opening, not a gap in its
    wall: with the end section's tangent tilted 30 degrees against its segment's axis, the lumen's
    sides reach past the ring on one side, where the sampler once found no wall (a demo phantom
    reported 1.96 mm against its 0.889 mm wire); wall_proxies now leaves those samples out."""
    from scenes.proxies import _junction_gaps

    g = straight_tube(radius=2.0, n=7)               # 10 mm sections, both ends open (degree 1)
    sec = centerline_sections(g)
    s = sec[0]
    a = math.radians(30.0)
    s.tangents[0] = [math.sin(a), 0.0, math.cos(a)]  # ups stay (1, 0, 0): perpendicular
    lp = lumen_proxies(sec)
    wp = wall_proxies(sec, g, lp, thinnest_instrument_mm=INSTR, params=ProxyParams(wall_radius_frac=0.5))
    assert wp.report["ring_gap_max_mm"] < 0            # every ring is closed
    near = {(int(b), int(k)) for b, k in zip(lp.branch, lp.segment)}
    w = 1.0
    ends = [(s.centers[0], -s.tangents[0], 2 * (2.0 + w)), (s.centers[-1], s.tangents[-1], 2 * (2.0 + w))]
    # without the end planes the sampler sees no wall within reach past the tilted ring ...
    assert _junction_gaps(wp, lp, near, [], 0.5 * INSTR)["junction_gap_max_mm"] >= INSTR
    # ... with them, the tube's sides are closed everywhere
    out = _junction_gaps(wp, lp, near, [], 0.5 * INSTR, ends)
    assert out["junction_gap_samples"] > 1000 and out["junction_gap_max_mm"] < INSTR


def test_end_section_inside_its_neighbour_is_dropped():
    """A branch whose last cross-section lies inside the one before (a pinch at a node) keeps
    its lumen union and gets no wall ring running inward through the bigger sphere: such a ring
    left the sphere's far side bare (1.3 mm gap on a demo phantom) and, with w from the pinch's
    radius, inflated the branch's ring count."""
    from recon.sections import BranchSections

    g = straight_tube(radius=2.0, n=7)
    sec = centerline_sections(g)
    s = sec[0]
    ref = wall_proxies(sec, g, lumen_proxies(sec), thinnest_instrument_mm=INSTR)
    c = s.centers.copy()
    c[-1] = c[-2] + 0.5 * (c[-1] - c[-2]) / np.linalg.norm(c[-1] - c[-2])   # 0.5 mm on, radius 0.3
    r = s.radii.copy()
    r[-1] = 0.3
    pinched = {0: BranchSections(0, s.s.copy(), c, s.tangents.copy(), s.ups.copy(), r)}
    lp = lumen_proxies(pinched)
    assert len(lp) == len(c) - 2 and lp.sec1[-1] == len(c) - 2
    wp = wall_proxies(pinched, g, lp, thinnest_instrument_mm=INSTR)
    assert wp.ring_count[0] == ref.ring_count[0]
    for p in (wp.p0, wp.p1):                           # every axis point at r + w from the centreline
        np.testing.assert_allclose(np.linalg.norm(p[:, :2], axis=1), 2.0 + wp.radius, rtol=1e-12)


def test_bad_parameters_raise_input_errors():
    g = straight_tube()
    sec = centerline_sections(g)
    with pytest.raises(InputError, match="merge_tol_mm"):
        lumen_proxies(sec, merge_tol_mm=-1)
    with pytest.raises(InputError, match="ring_min"):
        ProxyParams(ring_min=2)
    with pytest.raises(InputError, match="thinnest_instrument_mm"):
        wall_proxies(sec, g, lumen_proxies(sec), thinnest_instrument_mm=0)
    with pytest.raises(InputError, match="sections"):
        lumen_proxies({})


def _arch_with_a_small_branch():
    """A 12 mm vessel (an aortic arch's size) with a 3 mm branch leaving it at 50 degrees."""
    from recon.graph import VascularGraph

    g = VascularGraph()
    a, j, b = (g.add_node(p) for p in ([0, 0, 0], [60, 0, 0], [120, 0, 0]))
    t = math.radians(50.0)
    e = g.add_node([60 + 40 * math.cos(t), 40 * math.sin(t), 0.0])
    g.add_branch(a, j, np.linspace([0, 0, 0], [60, 0, 0], 31), 12.0)
    g.add_branch(j, b, np.linspace([60, 0, 0], [120, 0, 0], 31), 12.0)
    g.add_branch(j, e, np.linspace([60, 0, 0], [60 + 40 * math.cos(t), 40 * math.sin(t), 0], 41), 3.0)
    return g.validate()


def test_gap_samples_next_to_a_wide_vessel_are_outside_every_lumen():
    """Where a small branch leaves a wide vessel, the mid-surface samples of the gap measure are
    outside the lumen union (exactly: the nearest cones by axis midpoint, all the small branch's,
    once took points deep inside the wide lumen for wall and reported a false gap wider than the
    wire, 4.5 mm on a reconstructed aortic arch)."""
    from scenes._geometry import union_sdf
    from scenes.proxies import _junction_samples

    g = _arch_with_a_small_branch()
    sec = centerline_sections(g)
    lp = lumen_proxies(sec)
    wp = wall_proxies(sec, g, lp, thinnest_instrument_mm=0.889, params=ProxyParams(patch_clearance_frac=None))
    assert wp.report["gap_below_instrument"] and wp.report["gap_max_mm"] < 0.5 * 0.889
    near = {(int(b), int(k)) for b, k in zip(lp.branch, lp.sec0)}
    q, wq, _, sq = _junction_samples(wp, lp, near, [])
    exact = union_sdf(q, lp.p0, lp.p1, lp.r0, lp.r1, reach=50.0)[0]
    assert len(q) > 1000
    np.testing.assert_allclose(np.minimum(sq, 50.0), exact, atol=1e-9)
    assert np.all(exact >= 0.98 * wq - 1e-9)


def test_patch_spheres_close_a_junction_gap():
    """Thin wall capsules and one-capsule domes leave a Y's junction a gap wider than the patch
    target (a quarter of a 0.014" wire's radius of clearance); patch spheres close it, reach into no
    lumen and leave the entrances open; every other wall capsule is the unpatched one."""
    from scenes._geometry import union_sdf

    g = y_bifurcation()
    sec = centerline_sections(g)
    lp = lumen_proxies(sec)
    kw = dict(wall_radius_frac=0.25, dome_segments=1)
    bare = wall_proxies(sec, g, lp, thinnest_instrument_mm=INSTR, params=ProxyParams(patch_clearance_frac=None, **kw))
    wp = wall_proxies(sec, g, lp, thinnest_instrument_mm=INSTR, params=ProxyParams(**kw))
    target_gap = 2 * 0.25 * 0.5 * INSTR
    assert bare.report["gap_max_mm"] > target_gap
    rep = wp.report
    assert rep["patch_spheres"] > 0 and rep["patch_gaps_left"] == 0 and rep["count"] == len(wp)
    assert rep["gap_max_mm"] <= target_gap + 1e-12 and rep["gap_below_instrument"]
    patch = wp.kind == 3
    assert np.count_nonzero(patch) == rep["patch_spheres"]
    np.testing.assert_array_equal(wp.p0[patch], wp.p1[patch])
    sd = union_sdf(wp.p0[patch], lp.p0, lp.p1, lp.r0, lp.r1, reach=50.0)[0]
    assert np.all(sd >= wp.radius[patch] - 1e-9)          # no patch reaches into a lumen
    for k in ("p0", "p1", "radius", "branch", "kind"):
        np.testing.assert_array_equal(getattr(wp, k)[~patch], getattr(bare, k))
    step = float(np.max(np.linalg.norm(wp.p1 - wp.p0, axis=1))) / 40
    assert _max_penetration_into_other_lumens(wp, lp) <= step
    # measured afresh on the final walls, every segment's mid-surface sampled: no gap left
    from scenes._geometry import min_capsule_clearance
    from scenes.proxies import _junction_samples

    near = {(int(b), int(k)) for b, k in zip(lp.branch, lp.sec0)}
    q, _, _, _ = _junction_samples(wp, lp, near, [])
    clear = min_capsule_clearance(q, wp.p0, wp.p1, wp.radius, reach=INSTR, chunk=20_000)
    assert len(q) > 1000 and 2 * np.max(np.maximum(clear, 0)) <= target_gap + 1e-9


def test_union_distance_is_exact_next_to_wide_and_narrow_cones():
    """``union_sdf_knn`` against the brute force over random unions mixing a few wide, long
    cones with many narrow, short ones (where the nearest axis midpoints mislead), points inside
    and outside."""
    from hypothesis import given, settings, strategies as st

    from scenes._geometry import union_sdf, union_sdf_knn

    @settings(max_examples=25, deadline=None)
    @given(st.integers(0, 2 ** 31 - 1))
    def check(seed):
        rng = np.random.default_rng(seed)
        nw, nn = int(rng.integers(1, 4)), int(rng.integers(20, 80))
        a = np.concatenate([rng.uniform(-30, 30, (nw, 3)), rng.uniform(-20, 20, (nn, 3))])
        d = rng.normal(size=(nw + nn, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        length = np.concatenate([rng.uniform(20, 60, nw), rng.uniform(0.5, 3, nn)])
        b = a + length[:, None] * d
        r0 = np.concatenate([rng.uniform(8, 15, nw), rng.uniform(0.3, 2, nn)])
        r1 = r0 * rng.uniform(0.7, 1.3, nw + nn)
        x = rng.uniform(-45, 45, (400, 3))
        exact = union_sdf(x, a, b, r0, r1, reach=500.0)[0]
        np.testing.assert_allclose(union_sdf_knn(x, a, b, r0, r1), exact, atol=1e-9)

    check()
