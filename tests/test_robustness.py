"""Robustness sweep: inputs unlike the few real files (crowded joints, odd volumes), each a
regression test of a failure found by feeding the pipeline such inputs.

Invariants checked: watertight 2-manifold outward surfaces whose genus is the graph's cycle
count, and every centerline point of the graph inside the surface (a branch the mesher drops
shows up as its centerline lying outside).
"""

from __future__ import annotations

import numpy as np
import pytest

from recon import examples
from recon.graph import VascularGraph
from recon.mesh import mesh_graph
from recon.polymesh import check_mesh


def _assert_valid(surface, graph):
    for k, m in enumerate(surface.levels):
        c = check_mesh(m)
        assert c["edge_manifold"] and c["vertex_manifold"], f"L{k} not manifold"
        assert c["oriented"] and c["watertight"] and c["outward"], f"L{k} not closed and outward"
        cycles = sorted(len(br) - len(nd) + 1 for nd, br in graph.components() if br)
        assert sorted(c["genus"]) == cycles, f"L{k} genus {c['genus']} vs graph cycles {cycles}"
        assert np.all(np.isfinite(m.vertices)), f"L{k} has non-finite vertices"


def _centerline_outside(surface, graph, *, tol_radii: float = 0.2):
    """(branch, point index, distance outside mm, radius mm) of every centerline point that lies
    outside the final surface by more than ``tol_radii`` of its radius (winding number < 1/2)."""
    import igl
    import trimesh

    tm = surface.final.to_trimesh()
    V, F = np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64)
    bad = []
    for b in graph.branches.values():
        out = igl.winding_number(V, F, b.points) < 0.5
        if out.any():
            _, d, _ = trimesh.proximity.closest_point(tm, b.points[out])
            for i, di in zip(np.nonzero(out)[0], d):
                if di > tol_radii * b.radii[i]:
                    bad.append((b.id, int(i), round(float(di), 3), round(float(b.radii[i]), 3)))
    return bad


# ---------------------------------------------------------------- crowded joints
def _fold_back(angle_deg=175.0):
    """A trunk along +x, a straight daughter and a thin daughter turning back along the trunk."""
    g = VascularGraph()
    a, b, c = g.add_node([0, 0, 0]), g.add_node([10, 0, 0]), g.add_node([20, 0, 0])
    g.add_branch(a, b, np.linspace([0, 0, 0], [10, 0, 0], 8), 1.0)
    g.add_branch(b, c, np.linspace([10, 0, 0], [20, 0, 0], 8), 0.8)
    t = np.radians(angle_deg)
    end = np.array([10.0, 0, 0]) + 10.0 * np.array([np.cos(t), np.sin(t), 0.0])
    d = g.add_node(end)
    g.add_branch(b, d, np.linspace([10, 0, 0], end, 8), 0.5)
    return g.validate()


def _wide_daughters():
    """A 1 mm trunk splitting into two 5 mm daughters, 60 degrees apart, 10 mm long."""
    g = examples.y_junction(60.0, r_parent=1.0, r_child=5.0, length=10.0)
    return g.validate()


@pytest.mark.parametrize("make", [
    lambda: examples.y_junction(10.0, r_parent=1.0, r_child=0.8, length=10.0),
    lambda: examples.y_junction(5.0, r_parent=1.0, r_child=0.8, length=10.0),
    _fold_back,
    _wide_daughters,
], ids=["daughters-10deg", "daughters-5deg", "fold-back", "wide-daughters"])
def test_leaf_branches_that_crowd_a_joint_are_not_dropped(make):
    """Two daughters 10 degrees apart never separate within their length; the mesher used to
    declare both "swallowed" and leave them out (the surface stopped at the joint, 10 mm short),
    and beside a thin fold-back daughter it dropped the trunk. A leaf is now left out only when
    its centerline lies inside the other vessels at the joint; the rest are kept."""
    g = make()
    s = mesh_graph(g, levels=2)
    _assert_valid(s, s.graph)
    assert _centerline_outside(s, s.graph) == []


def test_only_the_thinner_of_two_leaves_inside_each_other_is_dropped():
    """Daughters 2 degrees apart lie inside each other: one (the thinner) is left out, never both."""
    g = examples.y_junction(2.0, r_parent=2.0, r_child=1.5, length=12.0)
    b1 = max(g.branches)
    g.branches[b1].radii = g.branches[b1].radii * 0.8
    s = mesh_graph(g, levels=2)
    _assert_valid(s, s.graph)
    assert s.report["tiling"]["swallowed_branches"] in ([], [b1])
    assert _centerline_outside(s, s.graph) == []


# ---------------------------------------------------------------- S0 iso-surface
def _stl_edge_counts(vertices, faces):
    """Edge face counts once the vertices are rounded to float32 and merged (as an STL reader does)."""
    v32 = np.asarray(vertices, np.float32)
    _, inv = np.unique(v32, axis=0, return_inverse=True)
    f = inv.reshape(-1)[np.asarray(faces)]
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


def test_isosurface_stays_manifold_when_phi_nearly_touches_zero_at_grid_nodes():
    """A 0.5 mm resampled aorta crop had level-set values of 1.5e-6 mm at grid nodes: marching
    cubes put three vertices within 1e-5 mm of the node, which collapse in the float32 STL, and
    isosurface.stl had edges with 4 and 6 faces. Values within 1e-3 voxel of the level are now
    moved off it (keeping their side)."""
    from recon.levelset import zero_level_surface
    from recon.volume import Volume

    h = 0.5
    z, y, x = np.mgrid[0:24, 0:24, 0:24] * h
    origin = np.array([-286.0, -238.0, 35.0])  # far from 0: float32 spacing ~3e-5 mm there
    c = 5.75
    phi = (np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2) - 3.9).astype(np.float32)
    rng = np.random.default_rng(0)
    near = np.argwhere(np.abs(phi) < 0.2)
    pick = near[rng.choice(len(near), 40, replace=False)]
    phi[tuple(pick.T)] = rng.choice([-1.0, 1.0], 40) * rng.uniform(1e-7, 2e-6, 40)
    vol = Volume(np.zeros_like(phi), spacing=(h, h, h), origin=origin)
    v, f = zero_level_surface(phi, vol)
    counts = _stl_edge_counts(v, f)
    assert np.all(counts == 2), np.unique(counts, return_counts=True)
