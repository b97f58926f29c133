"""Homotopic thinning (recon.skeleton) and the skeleton graph (recon.centerline)."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import ndimage as ndi
from skimage.measure import euler_number, label

from recon.centerline import (collapse_bubbles, connect_gaps, merge_degree_two, prune_leaves, skeleton_to_graph,
                              smooth_branches)
from recon.graph import VascularGraph
from recon.skeleton import SkeletonParams, is_simple_reference, simple_point_tables, skeletonize
from recon.volume import Volume




def _topology(m):
    """(26-components of the object, 6-components of the background, Euler number (26, 6))."""
    padded = np.pad(m, 1)
    return (int(label(m, connectivity=3).max()), int(label(~padded, connectivity=1).max()),
            int(euler_number(m, connectivity=3)))


# ----------------------------------------------------------------------------- simple points
def test_simple_point_kernel_matches_reference(device):
    import warp as wp

    from recon import _skeleton_kernels as K
    from recon._warp import launch

    rng = np.random.default_rng(1)
    n = 4000
    cubes = rng.random((n, 3, 3, 3)) < rng.random((n, 1, 1, 1))
    cubes[:, 1, 1, 1] = True
    codes = (cubes.reshape(n, 27) * (1 << np.arange(27))).sum(1).astype(np.int32)
    adj26, adj6, n18, face6 = simple_point_tables()
    with wp.ScopedDevice(device):
        out = wp.zeros(n, dtype=wp.int32)
        launch(K.simple_codes, n, [wp.array(codes, dtype=wp.int32), wp.array(adj26), wp.array(adj6), n18, face6, out],
               device)
        got = out.numpy().astype(bool)
    ref = np.array([is_simple_reference(c) for c in cubes])
    assert 0.2 < ref.mean() < 0.8  # both kinds are well represented
    np.testing.assert_array_equal(got, ref)


def test_reference_simple_point_classics():
    c = np.zeros((3, 3, 3), bool)
    c[1, 1, 1] = True
    assert not is_simple_reference(c)  # isolated point
    c[1, 1, 0] = True
    assert is_simple_reference(c)  # end of a line
    c[1, 1, 2] = True
    assert not is_simple_reference(c)  # middle of a line
    full = np.ones((3, 3, 3), bool)
    assert not is_simple_reference(full)  # interior point
    full[0] = False
    assert is_simple_reference(full)  # on a flat face


# ----------------------------------------------------------------------------- topology
def _random_object(seed, n_balls, n_rods, size=26):
    rng = np.random.default_rng(seed)
    idx = np.indices((size, size, size)).reshape(3, -1).T.astype(float)
    m = np.zeros(len(idx), bool)
    for _ in range(n_balls):
        c = rng.uniform(3, size - 3, 3)
        r = rng.uniform(1.5, 4.5)
        m |= np.linalg.norm(idx - c, axis=1) < r
    for _ in range(n_rods):
        a, b = rng.uniform(2, size - 2, (2, 3))
        r = rng.uniform(1.0, 2.5)
        ab = b - a
        t = np.clip((idx - a) @ ab / (ab @ ab), 0, 1)
        m |= np.linalg.norm(idx - (a + t[:, None] * ab), axis=1) < r
    m = m.reshape(size, size, size)
    # carve a few holes and tunnels
    for _ in range(rng.integers(0, 3)):
        c = rng.uniform(3, size - 3, 3)
        m &= np.linalg.norm(np.indices(m.shape).reshape(3, -1).T - c, axis=1).reshape(m.shape) >= rng.uniform(1, 2.5)
    return m


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), n_balls=st.integers(0, 4), n_rods=st.integers(1, 5),
       spacing=st.sampled_from([(1.0, 1.0, 1.0), (2.0, 0.7, 0.7), (0.6, 1.25, 0.8)]))
def test_thinning_preserves_topology_and_is_thin(seed, n_balls, n_rods, spacing):
    m = _random_object(seed, n_balls, n_rods)
    skel, dist, rep = skeletonize(m, spacing_zyx=spacing, params=SkeletonParams(device="cpu", open_border=False))
    assert np.all(skel <= m)
    assert _topology(skel) == _topology(m)
    # thin: every remaining voxel is an end point, an isolated point or not simple
    p = np.pad(skel, 1)
    for z, y, x in np.argwhere(skel):
        cube = p[z:z + 3, y:y + 3, x:x + 3]
        nb = cube.sum() - 1
        assert nb <= 1 or not is_simple_reference(cube)
    assert rep["skeleton_voxels"] == int(skel.sum())


def test_torus_thins_to_a_centred_ring_with_anisotropic_voxels():
    h = np.array([0.9, 0.45, 0.6])  # z, y, x
    shape = (24, 70, 54)
    idx = np.indices(shape).astype(float)
    pz, py, px = (idx[a] * h[a] for a in range(3))
    R, r = 11.0, 3.2
    cy, cx, cz = 15.7, 16.1, 10.6
    d = np.hypot(np.hypot(py - cy, px - cx) - R, pz - cz)
    m = d < r
    skel, _dist, _ = skeletonize(m, spacing_zyx=h, params=SkeletonParams(device="cpu"))
    assert _topology(skel) == _topology(m) == (1, 1, 0)  # one piece, no cavity, one tunnel
    pts = np.argwhere(skel) * h
    dd = np.hypot(np.hypot(pts[:, 1] - cy, pts[:, 2] - cx) - R, pts[:, 0] - cz)
    # voxel skeleton: within the largest half voxel diagonal of the true circle
    assert dd.max() <= 0.5 * np.linalg.norm(h) + 1e-9
    assert dd.mean() < 0.5 * h.max()
    # and it is a closed curve: every voxel has exactly two 26-neighbours
    nbr = ndi.convolve(skel.astype(int), np.ones((3, 3, 3), int), mode="constant") - 1
    assert np.all(nbr[skel] == 2)


def test_open_border_runs_straight_to_the_border():
    shape = (16, 16, 40)
    idx = np.indices(shape).astype(float)
    m = np.hypot(idx[0] - 7.6, idx[1] - 8.2) < 3.5
    s_open, _, _ = skeletonize(m, spacing_zyx=(1, 1, 1), params=SkeletonParams(device="cpu"))
    s_cap, _, _ = skeletonize(m, spacing_zyx=(1, 1, 1), params=SkeletonParams(device="cpu", open_border=False))
    xs = np.argwhere(s_open)[:, 2]
    assert xs.min() == 0 and xs.max() == shape[2] - 1  # reaches both cut planes
    zy = np.argwhere(s_open)[:, :2]
    assert np.all(np.abs(zy - [7.6, 8.2]) <= 1.0)  # and stays on the axis
    assert np.argwhere(s_cap)[:, 2].min() > 0  # a capped tube ends inside


def test_empty_and_single_voxel():
    sk, d, rep = skeletonize(np.zeros((4, 4, 4), bool), spacing_zyx=(1, 1, 1))
    assert not sk.any() and rep["skeleton_voxels"] == 0
    m = np.zeros((5, 5, 5), bool)
    m[2, 2, 2] = True
    sk, d, rep = skeletonize(m, spacing_zyx=(1, 1, 1))
    assert sk[2, 2, 2] and sk.sum() == 1


# ----------------------------------------------------------------------------- skeleton graph
def _skeleton_graph(m, h=(1.0, 1.0, 1.0)):
    skel, dist, _ = skeletonize(m, spacing_zyx=h, params=SkeletonParams(device="cpu"))
    vol = Volume(m.astype(np.float32), spacing=np.asarray(h)[::-1])
    return skeleton_to_graph(skel, dist, vol), vol


def test_graph_of_a_cross_and_a_ring():
    shape = (15, 45, 45)
    idx = np.indices(shape).astype(float)
    m = (np.hypot(idx[0] - 7, idx[1] - 22) < 2.5) | (np.hypot(idx[0] - 7, idx[2] - 22) < 2.5)
    g, _ = _skeleton_graph(m)
    s = g.summary()
    assert s["joints"] == 1 and s["ends"] == 4 and s["cycles"] == 0 and s["components"] == 1
    ring = np.hypot(np.hypot(idx[1] - 22, idx[2] - 22) - 12, idx[0] - 7) < 2.5
    g2, _ = _skeleton_graph(ring)
    s2 = g2.summary()
    assert s2["cycles"] == 1 and s2["ends"] == 0 and s2["components"] == 1
    assert all(b.source != b.target for b in g2.branches.values())  # the ring is two branches, no self-loop
    g2.validate()


def test_pruning_removes_short_leaves_but_keeps_long_ones():
    shape = (15, 60, 60)
    idx = np.indices(shape).astype(float)
    main = np.hypot(idx[0] - 7, idx[1] - 30) < 3.0
    spur = (np.hypot(idx[0] - 7, idx[2] - 30) < 1.2) & (idx[1] > 30) & (idx[1] < 37)  # 4 mm beyond the wall
    side = (np.hypot(idx[0] - 7, idx[2] - 15) < 1.5) & (idx[1] < 30)  # 27 mm long
    m = main | spur | side
    g, _ = _skeleton_graph(m)
    assert g.summary()["ends"] == 4 and g.summary()["joints"] == 2
    removed = prune_leaves(g, min_leaf_mm=5.0)
    s = g.summary()
    assert removed >= 1
    assert s["ends"] == 3 and s["joints"] == 1
    g.validate()


def test_collapse_bubbles_removes_short_parallel_pairs_keeps_rings():
    def arc(p0, p1, bulge, n=20):
        t = np.linspace(0, 1, n)[:, None]
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        return p0 + t * (p1 - p0) + np.sin(np.pi * t) * np.asarray(bulge, float)

    g = VascularGraph()
    a, b, c, d = (g.add_node(p) for p in ([0, 0, 0], [10, 0, 0], [11, 0, 0], [20, 0, 0]))
    g.add_branch(a, b, arc([0, 0, 0], [10, 0, 0], [0, 0, 0]), 1.0)
    # a 1 mm bubble (two branches between b and c: a tunnel through the segmentation)
    g.add_branch(b, c, arc([10, 0, 0], [11, 0, 0], [0, 0.2, 0]), 0.5)
    g.add_branch(b, c, arc([10, 0, 0], [11, 0, 0], [0, -0.3, 0]), 0.5)
    g.add_branch(c, d, arc([11, 0, 0], [20, 0, 0], [0, 0, 0]), 1.0)
    # a ring of two 15 mm branches (a vessel loop)
    e, f = g.add_node([0, 30, 0]), g.add_node([10, 30, 0])
    g.add_branch(e, f, arc([0, 30, 0], [10, 30, 0], [0, 5, 0]), 1.0)
    g.add_branch(e, f, arc([0, 30, 0], [10, 30, 0], [0, -5, 0]), 1.0)
    assert g.summary()["cycles"] == 2
    assert collapse_bubbles(g, max_mm=5.0) == 1
    s = g.summary()
    assert s["cycles"] == 1 and s["components"] == 2 and s["joints"] == 0
    # the bubble's shorter side is kept and merged into one straight branch from a to d
    line = [br for br in g.branches.values() if {br.source, br.target} == {a, d}]
    assert len(line) == 1 and np.abs(line[0].points[:, 1]).max() <= 0.2 + 1e-9
    g.validate()


def test_gap_connection_joins_aligned_ends_only():
    def line(p0, p1, n=30):
        t = np.linspace(0, 1, n)[:, None]
        return p0 + t * (np.asarray(p1) - p0)

    g = VascularGraph()
    a, b = g.add_node([0, 0, 0]), g.add_node([10, 0, 0])
    g.add_branch(a, b, line(np.array([0, 0, 0.0]), [10, 0, 0]), 1.0)
    c, d = g.add_node([11.5, 0.1, 0]), g.add_node([25, 0.5, 0])
    g.add_branch(c, d, line(np.array([11.5, 0.1, 0.0]), [25, 0.5, 0]), 1.0)
    e, f = g.add_node([10.5, 1.5, 0]), g.add_node([10.5, 15, 0])  # close but perpendicular
    g.add_branch(e, f, line(np.array([10.5, 1.5, 0.0]), [10.5, 15, 0]), 1.0)
    joins = connect_gaps(g, max_gap_mm=2.0, max_angle_deg=30.0, tangent_mm=3.0)
    assert joins == 1
    s = g.summary()
    assert s["components"] == 2 and s["branches"] == 2  # the aligned pair became one branch
    long = max(g.branches.values(), key=lambda b: b.length)
    assert long.length > 24


def test_merge_and_smooth_keep_nodes_and_straight_lines():
    g = VascularGraph()
    n0, n1, n2 = g.add_node([0, 0, 0]), g.add_node([5, 0, 0]), g.add_node([10, 0, 0])
    zig = np.array([[0, 0, 0], [1, 0.5, 0], [2, 0, 0], [3, 0.5, 0], [4, 0, 0], [5, 0, 0]], float)
    g.add_branch(n0, n1, zig, 1.0)
    g.add_branch(n1, n2, zig + [5, 0, 0], 1.0)
    assert merge_degree_two(g) == 1
    assert len(g.branches) == 1 and set(g.nodes) == {n0, n2}
    smooth_branches(g, sd_mm=1.0, sample_mm=0.25)
    b = next(iter(g.branches.values()))
    np.testing.assert_allclose(b.points[0], [0, 0, 0])
    np.testing.assert_allclose(b.points[-1], [10, 0, 0])
    assert np.abs(b.points[8:-8, 1] - 0.25).max() < 0.15  # the zigzag is smoothed to its mean
    assert np.abs(np.diff(b.points[:, 1], 2)).max() < 0.02  # no zigzag left (its kinks are 0.25 mm)
