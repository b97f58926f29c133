"""Issue 19: every real skeleton meshes, and the surface's accuracy against the true lumen.

The true lumen of a traced tree is the union of round cones between each sample and its parent
(``recon.lumen``). Its measure is checked against analytic truth first; then hand-traced
defects (coincident samples at roots and junctions, zero-length branches, kinks, siblings whose
lumens almost touch) must mesh with every guarantee (watertight, edge- and vertex-manifold,
outward, genus = cycles), on random trees (hypothesis) and on the BraVa population.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _graphgen import random_swc_text
from recon.errors import GraphError
from recon.graph import VascularGraph
from recon.graph_io import read_graph, read_swc
from recon.lumen import (RoundCones, lumen_accuracy, lumen_from_graph, lumen_from_swc, lumen_parts,
                         lumen_sdf, round_cone_sdf, sample_lumen_boundary)
from recon.mesh import mesh_graph, mesh_report_level

NONE = np.zeros((0, 3))


def _cones(p0, p1, r0, r1):
    p0, p1 = np.atleast_2d(np.asarray(p0, float)), np.atleast_2d(np.asarray(p1, float))
    return RoundCones(p0, p1, np.atleast_1d(np.asarray(r0, float)), np.atleast_1d(np.asarray(r1, float)),
                      NONE, NONE)


def _one(x, c: RoundCones, i=0):
    n = len(x)
    return round_cone_sdf(x, np.repeat(c.p0[i:i + 1], n, 0), np.repeat(c.p1[i:i + 1], n, 0),
                          np.full(n, c.r0[i]), np.full(n, c.r1[i]))


# ----------------------------------------------------------------------------- the measure
def test_round_cone_sdf_is_the_capsule_and_sphere_formula():
    rng = np.random.default_rng(0)
    x = rng.uniform(-4, 7, (5000, 3))
    a, b = np.array([0.0, 0, 0]), np.array([3.0, 0, 0])
    # capsule: distance to the segment minus the radius
    t = np.clip(x[:, 0] / 3.0, 0, 1)
    seg = np.linalg.norm(x - t[:, None] * (b - a), axis=1)
    assert np.allclose(_one(x, _cones(a, b, 1.2, 1.2)), seg - 1.2, atol=1e-12)
    # coincident samples: a sphere of the larger radius
    assert np.allclose(_one(x, _cones(a, a, 0.7, 1.5)), np.linalg.norm(x, axis=1) - 1.5, atol=1e-12)
    # one sphere holds the other (|r0 - r1| >= L): the larger sphere
    assert np.allclose(_one(x, _cones(a, b, 4.0, 0.5)), np.linalg.norm(x, axis=1) - 4.0, atol=1e-12)


def test_round_cone_sdf_is_the_distance_to_its_boundary():
    """A tapered cone: boundary samples have zero distance, and outside points are as far from
    the nearest dense boundary sample as the formula says (within the sampling's spacing)."""
    from scipy.spatial import cKDTree

    c = _cones([0, 0, 0], [3, 1, 0], 1.5, 0.5)
    bd = sample_lumen_boundary(c, 200_000, seed=1)
    assert np.abs(_one(bd, c)).max() < 1e-12
    x = np.random.default_rng(2).uniform(-3, 6, (3000, 3))
    d = _one(x, c)
    near, _ = cKDTree(bd).query(x)
    spacing = np.sqrt(4 * np.pi * 1.5 ** 2 / len(bd)) * 3
    assert np.abs(near - np.abs(d)).max() < spacing


def test_boundary_samples_lie_on_the_union_and_are_area_uniform():
    # a capsule: the share of samples on its cylinder is the cylinder's share of the area
    r, L = 1.0, 6.0
    c = _cones([0, 0, 0], [L, 0, 0], r, r)
    p = sample_lumen_boundary(c, 100_000, seed=3)
    share = np.mean((p[:, 0] > 0) & (p[:, 0] < L))
    expect = 2 * np.pi * r * L / (2 * np.pi * r * L + 4 * np.pi * r * r)
    assert abs(share - expect) < 4 * np.sqrt(expect * (1 - expect) / len(p))
    # two crossing capsules: no sample inside the union, all on its boundary
    two = RoundCones(np.array([[0, 0, 0], [3, -3, 0.0]]), np.array([[6, 0, 0], [3, 3, 0.0]]),
                     np.array([1.0, 0.8]), np.array([1.0, 0.8]), NONE, NONE)
    q = sample_lumen_boundary(two, 50_000, seed=4)
    assert len(q) >= 50_000
    assert np.abs(lumen_sdf(q, two)).max() < 1e-6


def test_lumen_sdf_is_the_minimum_over_every_cone():
    rng = np.random.default_rng(5)
    n = 400
    p0 = np.cumsum(rng.normal(0, 1.5, (n, 3)), axis=0)
    p1 = p0 + rng.normal(0, 1.0, (n, 3))
    r0, r1 = rng.uniform(0.2, 2.5, n), rng.uniform(0.2, 2.5, n)
    c = RoundCones(p0, p1, r0, r1, NONE, NONE)
    x = rng.uniform(p0.min(0) - 3, p0.max(0) + 3, (3000, 3))
    brute = np.array([round_cone_sdf(np.repeat(xi[None], n, 0), p0, p1, r0, r1).min() for xi in x])
    assert np.allclose(lumen_sdf(x, c, k=4), brute, atol=1e-12)


def test_an_exact_sphere_measures_its_discretisation_error():
    import trimesh

    R = 2.0
    ico = trimesh.creation.icosphere(subdivisions=5, radius=R)
    c = _cones([0, 0, 0], [0, 0, 0], R, R)
    a = lumen_accuracy((ico.vertices, ico.faces), c, n_samples=40_000)
    # flat triangles of a radius-2 icosphere with 3.8 degree edges: sagitta R (1 - cos) < 2e-3
    for side in ("to_lumen", "from_lumen"):
        assert a[side]["all"]["n"] >= 40_000
        assert a[side]["all"]["max"] < 2.5e-3, a
        assert a[side]["tubes"]["n"] == a[side]["all"]["n"]     # no joints or ends given


def test_a_straight_tube_is_within_a_few_hundredths_of_its_lumen():
    g = VascularGraph()
    u, v = g.add_node([0, 0, 0]), g.add_node([20.0, 0, 0])
    g.add_branch(u, v, np.linspace([0, 0, 0], [20.0, 0, 0], 11), 1.0)
    s = mesh_graph(g, levels=2)
    lum = lumen_from_graph(g)
    assert len(lum.ends) == 2 and len(lum.joints) == 0
    a = lumen_accuracy(s.final, lum, n_samples=40_000)
    for side in ("to_lumen", "from_lumen"):
        assert a[side]["tubes"]["rms"] < 0.03 and a[side]["all"]["max"] < 0.1, a[side]
        assert a[side]["ends"]["n"] > 0
    parts = lumen_parts(np.array([[10.0, 1, 0], [0.5, 1, 0]]), lum)
    assert parts.tolist() == [0, 2]


# ----------------------------------------------------------------------------- hand-traced input
def _assert_guarantees(s):
    fin = mesh_report_level(s.final)
    cyc = sorted(len(b) - len(n) + 1 for n, b in s.graph.components() if b)
    got = sorted(fin["genus"]) if isinstance(fin["genus"], list) else [fin["genus"]]
    assert fin["watertight"] and fin["manifold"] and fin["oriented"] and fin["outward"], fin
    assert got == cyc, (got, cyc)


def _write(tmp_path, rows, name="t.swc"):
    p = tmp_path / name
    p.write_text("\n".join(" ".join(str(v) for v in r) for r in rows) + "\n")
    return p


def test_coincident_samples_at_the_root_and_at_junctions_mesh(tmp_path):
    """BraVa's defects: a zero-length leaf and the trunk both on the root's position, a junction
    on a duplicate sample, a child traced on its parent at a junction, a duplicate mid-branch."""
    rows = [(1, 0, 0, 0, 0, 2.0, -1), (2, 0, 0, 0, 0, 2.0, 1), (3, 0, 0, 0, 0, 1.9, 1)]
    x = 0.0
    parent = 3
    for i in range(4, 12):
        x += 2.0
        rows.append((i, 0, x, 0, 0, 1.9, parent))
        parent = i
    rows.append((12, 0, x, 0, 0, 1.9, 11))              # duplicate: the junction sits on it
    rows.append((13, 0, x, 0, 0, 1.2, 12))              # a child on its parent at the junction
    rows.append((14, 0, x, 0, 0, 1.2, 12))              # a zero-length leaf at the junction
    for k, (sid, d) in enumerate(((13, (1, 1, 0)), (12, (1, -1, 0)))):
        d = np.array(d, float) / np.sqrt(2)
        parent = sid
        for j in range(1, 9):
            nid = 100 + 20 * k + j
            p = np.array([x, 0, 0]) + 2.0 * j * d
            rows.append((nid, 0, *p, 1.2, parent))
            if j == 4:
                rows.append((nid + 10, 0, *p, 1.2, nid))  # a duplicate mid-branch
                nid += 10
            parent = nid
    g = read_swc(_write(tmp_path, rows))
    assert g.summary()["joints"] == 1 and g.summary()["ends"] == 3, g.summary()
    s = mesh_graph(g, levels=2)
    _assert_guarantees(s)


def test_a_zero_length_branch_of_a_graph_is_contracted():
    g = VascularGraph()
    a, b = g.add_node([0, 0, 0]), g.add_node([0, 0, 0.0])
    c, d = g.add_node([10, 5, 0.0]), g.add_node([10, -5, 0.0])
    e = g.add_node([-10, 0, 0.0])
    g.add_branch(e, a, np.linspace([-10, 0, 0], [0, 0, 0], 6), 1.0)
    g.add_branch(a, b, [[0, 0, 0], [0, 0, 0]], 1.0)          # zero length: a junction split in two
    g.add_branch(b, c, np.linspace([0, 0, 0], [10, 5, 0], 6), 0.8)
    g.add_branch(b, d, np.linspace([0, 0, 0], [10, -5, 0], 6), 0.8)
    g.validate()
    assert len(g.branches) == 3 and g.joints() == [a]
    _assert_guarantees(mesh_graph(g, levels=1))


@pytest.mark.parametrize("rows, msg", [
    ([(1, 0, 0, 0, 0, 1.0, -1), (2, 0, "nan", 0, 0, 1.0, 1)], "NaN"),
    ([(1, 0, 0, 0, 0, 1.0, -1), (2, 0, 1, 0, 0, 1.0, 7)], "parent 7, which does not exist"),
    ([(1, 0, 0, 0, 0, 1.0, -1), (2, 0, 1, 0, 0, 0.0, 1)], "not positive"),
    ([(1, 0, 0, 0, 0, 1.0, -1), (2, 0, 0, 0, 0, 1.0, 1), (3, 0, 0, 0, 0, 1.0, 2)], "no branch of positive length"),
])
def test_bad_swc_is_still_refused_in_one_line(tmp_path, rows, msg):
    with pytest.raises(GraphError, match=msg) as e:
        read_graph(_write(tmp_path, rows))
    assert "\n" not in str(e.value)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10 ** 6), coincident=st.booleans(), kinks=st.booleans(), close=st.booleans())
def test_hand_traced_trees_mesh_with_every_guarantee(tmp_path, seed, coincident, kinks, close):
    """Random SWC trees with coincident samples at junctions, 90-150 degree kinks and siblings
    whose lumens are 0.02-0.1 mm apart (tests/_graphgen.py)."""
    p = tmp_path / f"h{seed}.swc"
    p.write_text(random_swc_text(seed, depth=2, coincident=coincident, kinks=kinks, close_siblings=close))
    s = mesh_graph(read_graph(p), levels=2)
    _assert_guarantees(s)
    # the surface stays near the traced lumen everywhere (kinks of up to 150 degrees at r <= 2 mm
    # are cut by at most a few radii: a loose bound that catches a lost branch or a flare)
    a = lumen_accuracy(s.final, lumen_from_swc(p), n_samples=10_000)
    assert a["to_lumen"]["all"]["max"] < 8.0 and a["from_lumen"]["all"]["max"] < 8.0, a


# ----------------------------------------------------------------------------- the BraVa population
# the three quickest trees (about 2-3 s to L2 each); BH0006 has the coincident root that was refused
FAST = ["BH0003.swc", "BH0005.swc", "BH0006.swc"]
ALL = ["BG0002.swc", "BG0020.swc", "BG05.swc", "BG06.swc", "BG08.swc", "BG09.swc", "BG10.swc", "BG11.swc",
       "BG13.swc", "BG15.swc", "BH0002.swc", "BH0003.swc", "BH0004.swc", "BH0005.swc", "BH0006.swc",
       "BH0008.swc", "BH0009.swc", "BH0011.swc", "BH0014.swc", "BH0015.swc"]
# bounds reached by every tree of brava-trees/ in docs/results/mesh/population.json (worst tree:
# to the lumen RMS 0.192 / P99 0.897 mm, from it 1.123 / 6.71 mm), with room for the sampling;
# they are not the targets (RMS 0.1, P99 0.5), which the siphons miss: docs/benchmarks.md
BOUNDS = {"to_rms": 0.22, "to_p99": 1.0, "from_rms": 1.25, "from_p99": 7.5, "ends_rms": 0.16}


def _tree_case(path, n_samples):
    s = mesh_graph(read_graph(path), levels=2)
    _assert_guarantees(s)
    a = lumen_accuracy(s.final, lumen_from_swc(path), n_samples=n_samples)
    assert a["to_lumen"]["all"]["rms"] <= BOUNDS["to_rms"], a["to_lumen"]
    assert a["to_lumen"]["all"]["p99"] <= BOUNDS["to_p99"], a["to_lumen"]
    assert a["from_lumen"]["all"]["rms"] <= BOUNDS["from_rms"], a["from_lumen"]
    assert a["from_lumen"]["all"]["p99"] <= BOUNDS["from_p99"], a["from_lumen"]
    # the ends are round caps of the end radius
    assert a["to_lumen"]["ends"]["rms"] < BOUNDS["ends_rms"] and a["from_lumen"]["ends"]["rms"] < BOUNDS["ends_rms"]


@pytest.mark.parametrize("name", FAST)
def test_brava_trees_mesh_with_every_guarantee(shared_data, name):
    _tree_case(shared_data / "brava-trees" / name, 40_000)


def test_the_population_list_is_the_folder(shared_data):
    assert sorted(p.name for p in (shared_data / "brava-trees").glob("*.swc")) == sorted(ALL)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL)
def test_every_brava_tree_meshes_with_every_guarantee(shared_data, name):
    _tree_case(shared_data / "brava-trees" / name, 60_000)
