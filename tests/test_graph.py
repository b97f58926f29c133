"""The vascular graph model and its file formats."""

import json

import numpy as np
import pytest

from recon.errors import GraphError, InputError
from recon.examples import demo_graph, torus, willis_ring
from recon.graph import VascularGraph
from recon.graph_io import (graph_from_dict, graph_to_dict, merge_polylines, read_graph, read_swc,
                            write_graph, write_swc)


def _two_node(points, radii=1.0):
    g = VascularGraph()
    a = g.add_node(points[0])
    b = g.add_node(points[-1])
    g.add_branch(a, b, points, radii)
    return g


def test_counts_of_the_demo_network():
    g = demo_graph()
    s = g.summary()
    assert s["cycles"] == 1 and s["components"] == 1
    deg = g.degrees()
    assert max(deg.values()) == 4  # the trifurcation
    assert any(len(g.in_branches(n)) == 2 for n in g.nodes)  # a joint with two parents
    assert any(d == 2 for d in deg.values())  # a monofurcation


@pytest.mark.parametrize("bad, msg", [
    (np.array([[0, 0, 0], [np.nan, 0, 0], [2, 0, 0]]), "NaN"),
    (np.array([[0, 0, 0], [1, np.inf, 0], [2, 0, 0]]), "NaN or Inf"),
])
def test_non_finite_points_are_refused(bad, msg):
    g = _two_node(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]))
    g.branches[0].points = bad
    with pytest.raises(GraphError, match=msg):
        g.validate()


def test_bad_radii_missing_nodes_and_degenerate_branches():
    p = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])
    with pytest.raises(GraphError, match="not positive"):
        _two_node(p, [1, 0, 1]).validate()
    with pytest.raises(GraphError, match="NaN or Inf"):
        _two_node(p, [1, np.nan, 1]).validate()
    g = _two_node(p)
    g.branches[0].target = 99
    with pytest.raises(GraphError, match="target node 99 does not exist"):
        g.validate()
    with pytest.raises(GraphError, match="fewer than 2 distinct points"):
        _two_node(np.zeros((3, 3))).validate()
    with pytest.raises(GraphError, match="no branches"):
        VascularGraph().validate()


def test_duplicate_consecutive_points_are_merged():
    p = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0], [2, 0, 0.0]])
    g = _two_node(p, np.arange(1, 7)).validate()
    b = g.branches[0]
    assert len(b.points) == 3
    assert np.all(np.linalg.norm(np.diff(b.points, axis=0), axis=1) > 0)
    assert b.points[-1].tolist() == [2, 0, 0]


def test_cycle_counts_and_components():
    assert torus().cycle_count() == 1
    assert willis_ring(n_out=5).cycle_count() == 1
    g = demo_graph()
    g2 = g.transformed(offset=[500, 0, 0])
    # two disconnected copies in one graph
    merged = VascularGraph()
    for src, off in ((g, 0), (g2, 1000)):
        for n, p in src.nodes.items():
            merged.add_node(p, n + off)
        for b in src.branches.values():
            merged.add_branch(b.source + off, b.target + off, b.points, b.radii)
    merged.validate()
    assert merged.cycle_count() == 2 and len(merged.components()) == 2


def test_json_round_trip(tmp_path):
    g = demo_graph()
    path = tmp_path / "graph.json"
    write_graph(g, path)
    d = json.loads(path.read_text())
    assert d["units"] == "mm" and {"id", "position"} <= set(d["nodes"][0])
    assert {"id", "source", "target", "points", "radii"} <= set(d["branches"][0])
    h = read_graph(path)
    assert h.summary() == g.summary()
    for bid, b in g.branches.items():
        np.testing.assert_allclose(h.branches[bid].points, b.points, atol=1e-6)
        np.testing.assert_allclose(h.branches[bid].radii, b.radii, atol=1e-6)


def test_json_units_are_converted():
    g = demo_graph()
    d = graph_to_dict(g)
    d["units"] = "m"
    for b in d["branches"]:
        b["points"] = (np.asarray(b["points"]) / 1000).tolist()
        b["radii"] = (np.asarray(b["radii"]) / 1000).tolist()
    for n in d["nodes"]:
        n["position"] = (np.asarray(n["position"]) / 1000).tolist()
    h = graph_from_dict(d)
    np.testing.assert_allclose(h.total_length(), g.total_length(), rtol=1e-6)


def test_swc_round_trip_and_units(tmp_path):
    # SWC is a tree format: write a tree (the demo network without its ring's closing branches)
    tree = demo_graph()
    tree.branches = {k: v for k, v in tree.branches.items() if k not in (9, 10)}
    tree.reverse_branch(1)  # one parent per node: the right vertebral leaves the basilar's root
    tree.validate()
    path = tmp_path / "t.swc"
    write_swc(tree, path, units="um")
    back = read_swc(path, units="um")
    # degree-2 nodes are not SWC nodes: they come back merged into one branch
    for key in ("joints", "ends", "cycles", "components"):
        assert back.summary()[key] == tree.summary()[key], key
    np.testing.assert_allclose(back.total_length(), tree.total_length(), rtol=1e-5)
    assert back.cycle_count() == 0
    with pytest.raises(InputError, match="units"):
        read_swc(path, units="furlong")


def test_swc_errors(tmp_path):
    p = tmp_path / "bad.swc"
    p.write_text("1 1 0 0 0 1 -1\n2 1 1 0 0 1 7\n")
    with pytest.raises(GraphError, match="parent 7"):
        read_swc(p)
    p.write_text("1 1 0 0 zero 1 -1\n")
    with pytest.raises(GraphError, match="non-numeric"):
        read_swc(p)
    with pytest.raises(InputError, match="no such file"):
        read_graph(tmp_path / "none.swc")
    q = tmp_path / "x.obj"
    q.write_text("v 0 0 0")
    with pytest.raises(InputError, match="unknown graph format"):
        read_graph(q)


def test_merge_of_overlapping_paths_makes_a_joint():
    t = np.linspace(0, 30, 31)
    trunk = np.stack([t, 0 * t, 0 * t], 1)
    up = np.stack([30 + t, t, 0 * t], 1)
    down = np.stack([30 + t, -t, 0 * t], 1)
    p1 = np.vstack([trunk, up[1:]])
    p2 = np.vstack([trunk + [0, 0.05, 0], down[1:]])  # the second path's trunk is slightly off
    g = merge_polylines([(p1, np.full(len(p1), 2.0)), (p2, np.full(len(p2), 2.0))])
    s = g.summary()
    assert s["branches"] == 3 and s["joints"] == 1 and s["ends"] == 3
    joint = g.joints()[0]
    assert np.linalg.norm(g.nodes[joint] - [30, 0, 0]) < 2.5


def test_real_swc_files(shared_data):
    g = read_graph(shared_data / "brava" / "P1_whole_brain_BraVa.swc")
    s = g.summary()
    assert s["nodes"] + sum(len(b.points) - 2 for b in g.branches.values()) <= 2541
    assert s["joints"] == 78 and s["components"] == 1 and s["cycles"] == 0
    r = np.concatenate([b.radii for b in g.branches.values()])
    assert 0.49 < r.min() and r.max() < 2.64
    ica = read_graph(shared_data / "brava" / "example_centerline_ICA.swc")
    assert ica.summary()["joints"] == 2


def test_vmtk_centerlines_merge_into_a_y(shared_data):
    g = read_graph(shared_data / "vmtk-aorta" / "aorta-centerline.vtp")
    s = g.summary()
    assert s["branches"] == 3 and s["joints"] == 1 and s["ends"] == 3 and s["cycles"] == 0
    r = np.concatenate([b.radii for b in g.branches.values()])
    assert 2.7 < r.min() and r.max() < 7.6
    # the inlet (largest radius end) is the root of the flow
    root = g.roots()[0]
    assert len(g.out_branches(root)) == 1


def test_shortest_paths_either_way_along_branches():
    """A ring of four 10 mm branches with a 5 mm tail: distances go both ways round, against the
    flow too; custom lengths and skipped branches change the answer as they should."""
    import numpy as np

    from recon.graph import VascularGraph

    g = VascularGraph()
    p = [np.array(v, float) for v in ([0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [-5, 0, 0])]
    n = [g.add_node(x) for x in p]
    for a, b in ((0, 1), (1, 2), (2, 3), (3, 0), (4, 0)):
        g.add_branch(n[a], n[b], np.linspace(p[a], p[b], 6), 1.0)
    g.validate()
    dist, prev = g.shortest_paths(n[4])
    assert dist[n[0]] == pytest.approx(5.0) and dist[n[1]] == pytest.approx(15.0)
    assert dist[n[3]] == pytest.approx(15.0)            # against the flow of branch 3 -> 0
    assert dist[n[2]] == pytest.approx(25.0)
    node, bid = prev[n[2]]
    assert node in (n[1], n[3])
    ring = {b.id: b for b in g.branches.values()}
    first = min(ring)
    d2, _ = g.shortest_paths({n[0]: 1.0}, lengths={b: 1.0 for b in ring}, skip_branches=[first])
    assert d2[n[1]] == pytest.approx(4.0)              # the long way round: 0 -> 3 -> 2 -> 1
