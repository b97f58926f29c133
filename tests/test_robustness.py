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


# ---------------------------------------------------------------- bend limit of the centerline
# A branch of a reconstructed skeleton (aorta crop, intensities negated): 18 mm long, its ends
# 1.3 mm apart, radius 1.4-2.5 mm (mm, relative to its first point)
_NEAR_LOOP_POINTS = np.array([
    (0, 0, 0), (0.33, -0.05, -0.27), (0.65, -0.11, -0.53), (0.97, -0.15, -0.8), (1.28, -0.19, -1.06),
    (1.58, -0.22, -1.3), (1.88, -0.25, -1.51), (2.18, -0.27, -1.69), (2.47, -0.28, -1.8),
    (2.76, -0.28, -1.86), (3.06, -0.29, -1.85), (3.36, -0.29, -1.78), (3.67, -0.28, -1.67),
    (3.98, -0.27, -1.52), (4.29, -0.25, -1.36), (4.61, -0.23, -1.19), (4.92, -0.18, -1.01),
    (5.21, -0.12, -0.83), (5.49, -0.03, -0.63), (5.73, 0.08, -0.41), (5.92, 0.21, -0.17),
    (6.06, 0.36, 0.1), (6.14, 0.52, 0.38), (6.17, 0.7, 0.69), (6.14, 0.88, 1.01), (6.07, 1.08, 1.34),
    (5.97, 1.27, 1.67), (5.86, 1.46, 2), (5.65, 1.78, 2.05), (5.44, 2.09, 2.11), (5.24, 2.39, 2.19),
    (5.05, 2.67, 2.28), (4.85, 2.93, 2.41), (4.65, 3.16, 2.55), (4.44, 3.35, 2.7), (4.22, 3.5, 2.86),
    (3.97, 3.59, 3.01), (3.71, 3.63, 3.14), (3.43, 3.6, 3.24), (3.15, 3.52, 3.31), (2.85, 3.39, 3.35),
    (2.56, 3.22, 3.34), (2.28, 3.02, 3.3), (2.01, 2.8, 3.22), (1.75, 2.57, 3.1), (1.51, 2.34, 2.94),
    (1.29, 2.1, 2.74), (1.09, 1.87, 2.5), (0.9, 1.64, 2.23), (0.74, 1.41, 1.94), (0.59, 1.18, 1.64),
    (0.46, 0.95, 1.32), (0.33, 0.72, 0.99), (0.22, 0.48, 0.66), (0.11, 0.24, 0.33), (0, 0, 0),
])
_NEAR_LOOP_RADII = np.array([
    1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43, 1.43,
    1.48, 1.72, 2.28, 2.35, 2.3, 2.26, 2.36, 2.41, 2.41, 2.23, 2.11, 2.03, 1.82, 1.78, 1.72, 1.83,
    1.92, 2.17, 2.31, 2.41, 2.45, 2.31, 2.29, 2.24, 2.12, 1.96, 1.88, 1.73, 1.73, 1.73, 1.73, 1.73,
    1.73, 1.73, 1.73, 1.73, 1.73, 1.73, 1.73, 1.73,
])


def _near_loop(R=3.0, gap=1.3, n=56):
    a = gap / (2 * R)
    th = np.linspace(a, 2 * np.pi - a, n)
    return np.stack([R * np.cos(th), R * np.sin(th), 0.3 * np.sin(3 * th)], 1)


@pytest.mark.parametrize("which", ["reconstructed", "synthetic"])
def test_bend_limit_of_a_branch_whose_ends_nearly_meet_does_not_run_away(which):
    """A curve that bends tighter than 1.5 radii all along (ends nearly meeting) can never meet
    the bend limit: each smoothing pass pulled it toward its chord, its samples bunched and the
    kernel (radius / sample step) grew without bound: ZeroDivisionError (or a 14.6 PiB
    allocation) on the reconstructed branch, a 17.9 mm curve collapsed to 1.35 mm on the
    synthetic one. The limit now stops before the curve loses 15 % of its length."""
    from recon.sections import Curve

    if which == "reconstructed":
        P, r = _NEAR_LOOP_POINTS, _NEAR_LOOP_RADII
    else:
        P = _near_loop()
        r = np.interp(np.linspace(0, 1, len(P)), [0, 0.3, 0.5, 0.7, 1], [1.43, 2.3, 2.4, 1.8, 1.73])
    smooth = Curve(P, r, smooth_sigma_radii=1.0)
    c = Curve(P, r, smooth_sigma_radii=1.0, min_bend_radii=1.5)
    assert np.all(np.isfinite(c.p)) and np.all(np.isfinite(c.k))
    assert c.length >= 0.85 * smooth.length
    np.testing.assert_allclose(c.p[[0, -1]], P[[0, -1]], atol=1e-9)  # ends kept


def test_graph_with_a_near_loop_branch_meshes():
    P = _NEAR_LOOP_POINTS
    g = VascularGraph()
    a, b = g.add_node(P[0]), g.add_node(P[-1])
    g.add_branch(a, b, P, _NEAR_LOOP_RADII)
    u = P[0] - P[len(P) // 2]
    u /= np.linalg.norm(u)
    a2, b2 = g.add_node(P[0] + 12 * u), g.add_node(P[-1] + 12 * u)
    g.add_branch(a2, a, np.linspace(g.nodes[a2], P[0], 8), 1.43)
    g.add_branch(b, b2, np.linspace(P[-1], g.nodes[b2], 8), 1.73)
    s = mesh_graph(g.validate(), levels=1)
    _assert_valid(s, s.graph)


# ---------------------------------------------------------------- reconstruction on another scale
def test_nothing_segmented_on_a_fine_grid_says_to_scale_the_lengths():
    """VascuSynth's 0.04-unit noise image without --length-scale: every centerline is shorter
    than the paper's 5 mm pruning length and the run stopped with "nothing was segmented" and no
    clue why; the error now names the voxel and --length-scale voxel, which then works."""
    import sys
    from pathlib import Path

    from recon.errors import VolumeError
    from recon.reconstruct import ReconstructParams, reconstruct
    from recon.volume import Volume

    sys.path.insert(0, str(Path(__file__).parent))
    from _vessel_volumes import render

    h = 0.04
    line = np.array([[-0.2, 0.5, 0.5], [2.6, 0.5, 0.5]])
    vol = render((26, 26, 60), (h, h, h), [(line, 0.16)], noise_sd=0.0, seed=0)
    assert isinstance(vol, Volume)
    params = ReconstructParams(mesh_levels=None, device="cpu")
    with pytest.raises(VolumeError, match=r"voxel is 0\.04 mm.*--length-scale voxel"):
        reconstruct(vol, params)
    res = reconstruct(vol, params.scaled_lengths(h / 0.6))
    assert res.graph.total_length() > 0.8 * 2.4


# ---------------------------------------------------------------- malformed skeletons
def test_points_and_radii_in_different_units_stop_with_a_clear_error_not_out_of_memory():
    """A 1e9 mm branch of radius 1 mm (positions in a unit a million times the radii's) made
    eq. (4) ask for 5e8 cross-sections and the mesher was killed for memory; now a MeshError
    names the branch and the count."""
    from recon.errors import MeshError

    g = VascularGraph()
    a, b = g.add_node([0, 0, 0]), g.add_node([1e9, 0, 0])
    g.add_branch(a, b, np.linspace([0, 0, 0], [1e9, 0, 0], 4), 1.0)
    with pytest.raises(MeshError, match=r"branch 0: .*5e\+08 cross-sections"):
        mesh_graph(g.validate(), levels=0)


def test_swc_parent_cycle_is_refused_not_dropped(tmp_path):
    """Samples whose parent links form a cycle never reach a root; the reader dropped them (and
    the vessel they trace) without a word."""
    from recon.errors import GraphError
    from recon.graph_io import read_swc

    f = tmp_path / "cycle.swc"
    f.write_text("1 1 0 0 0 1 -1\n2 3 5 0 0 1 1\n3 3 10 0 0 1 2\n"
                 "10 3 0 5 0 1 12\n11 3 0 6 0 1 10\n12 3 0 7 0 1 11\n")
    with pytest.raises(GraphError, match=r"cycle.*ids \[10, 11, 12\]"):
        read_swc(f)


def test_self_loop_along_a_line_is_refused():
    """A self-loop out and back along a line (0 -> 1 -> 0 mm) passed validation and the mesher
    divided by zero (NaN tangents), failing its own checks with warnings on stderr."""
    from recon.errors import GraphError

    g = VascularGraph()
    a = g.add_node([0, 0, 0])
    g.add_branch(a, a, [[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0]], 1.0)
    with pytest.raises(GraphError, match="self-loop at node 0 whose points lie on one line"):
        g.validate()
    h = VascularGraph()  # a small triangle loop still goes around something
    a = h.add_node([0, 0, 0])
    h.add_branch(a, a, [[0, 0, 0], [6, 0, 0], [0, 6, 0], [0, 0, 0]], 0.5)
    h.validate()


def test_template_joint_that_falls_back_to_the_funnel_has_no_zero_area_faces():
    """Random graph 559 (hypothesis found it): a three-branch joint took the bifurcation
    template's offsets (trunk square on the node, offset 0); a clamped neighbour chain then sent
    it to the funnel, whose sphere around the node had radius 0: 14 joint faces of 1e-9 mm^2."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from _graphgen import random_graph

    g = random_graph(559, loops=False, trees=2, short=False)
    s = mesh_graph(g, levels=1)
    _assert_valid(s, s.graph)
    for m in s.levels:
        assert check_mesh(m)["degenerate_faces"] == 0


# ---------------------------------------------------------------- known limits (strict xfail)
@pytest.mark.xfail(strict=True, reason="a joint corner of >120 degrees between two branches is cut by the "
                   "hull of their end squares: node 4.2 mm (4 r) outside the surface")
def test_sharp_two_branch_corner_keeps_its_node_inside():
    g = VascularGraph()
    r0, a, b = g.add_node([-10, 0, 0]), g.add_node([0, 0, 0]), g.add_node([10, 0, 0])
    g.add_branch(r0, a, np.linspace([-10, 0, 0], [0, 0, 0], 6), 1.0)
    g.add_branch(a, b, np.linspace([0, 0, 0], [10, 0, 0], 6), 1.0)
    g.add_branch(a, b, [[0, 0, 0], [5, 4, 0], [10, 0, 0]], 1.0)
    s = mesh_graph(g.validate(), levels=2)
    _assert_valid(s, s.graph)
    assert _centerline_outside(s, s.graph) == []


@pytest.mark.xfail(strict=True, reason="funnel joints (branch ends that never separate) keep the separation "
                   "solve's long offsets and pinch to a point at the joint: centerlines up to 1.9 mm outside")
def test_funnel_joints_keep_the_centerlines_inside():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from _graphgen import random_graph

    g = random_graph(100, trees=2)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, s.graph)
    assert s.report["tiling"]["funnel_joints"] > 0
    assert _centerline_outside(s, s.graph) == []


# ----------------------------------------------------------------------------- CLI error lines
def test_an_internal_error_is_one_line_and_exit_1(tmp_path, capsys, monkeypatch):
    """A bug of ours (any exception that is not the user's) prints one line, exit code 1; the
    traceback comes with VASCSIM_DEBUG=1. A file-system error is the user's: exit code 2."""
    from vascsim.cli import main
    from vascsim.commands import phantom

    def boom(args):
        raise ZeroDivisionError("float division by zero")

    monkeypatch.setattr(phantom, "run", boom)
    monkeypatch.delenv("VASCSIM_DEBUG", raising=False)
    assert main(["phantom", "--out", str(tmp_path / "p")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "internal error: ZeroDivisionError" in err[0] and "VASCSIM_DEBUG" in err[0]
    monkeypatch.setenv("VASCSIM_DEBUG", "1")
    with pytest.raises(ZeroDivisionError):
        main(["phantom", "--out", str(tmp_path / "p")])
    monkeypatch.delenv("VASCSIM_DEBUG")

    def denied(args):
        raise PermissionError(13, "Permission denied", str(tmp_path / "p"))

    monkeypatch.setattr(phantom, "run", denied)
    assert main(["phantom", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Permission denied" in err[0]


def test_a_point_target_far_from_every_vessel_is_refused():
    from recon.errors import InputError
    from recon.examples import y_junction
    from vascsim.navigation import resolve_target

    g = y_junction()
    inlet = next(iter(g.ends()))
    with pytest.raises(InputError, match="nearest vessel centerline"):
        resolve_target(g, "1e9,0,0", inlet_node=inlet)
    p = g.branches[next(iter(g.branches))].points[-1]
    kind, q, _ = resolve_target(g, ",".join(f"{x:.6f}" for x in p + 1.0), inlet_node=inlet)
    assert kind == "point" and np.allclose(q, p + 1.0, atol=1e-5)
