"""Graph to smooth surface (paper §2.2): invariants, analytic shapes, real skeletons."""

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _graphgen import random_graph
from recon import examples
from recon.errors import InputError
from recon.graph_io import read_graph
from recon.mesh import mesh_graph
from recon.polymesh import check_mesh, self_intersections
from recon.sections import Curve, SectionParams, broyden_solve, distribute
from recon.tiling import square_scale, select_trunk
from vascsim.cli import main


def _capsule_sdf(P, g):
    """Signed distance of points to the union of the graph's tapered segments (mm)."""
    best = np.full(len(P), np.inf)
    for b in g.branches.values():
        for a, c, ra, rc in zip(b.points[:-1], b.points[1:], b.radii[:-1], b.radii[1:]):
            ab = c - a
            t = np.clip(((P - a) @ ab) / (ab @ ab), 0, 1)
            d = np.linalg.norm(P - (a + t[:, None] * ab), axis=1) - (ra + t * (rc - ra))
            best = np.minimum(best, d)
    return best


def _assert_valid(surface, graph, *, open_ends=False):
    for k, m in enumerate(surface.levels):
        c = check_mesh(m)
        assert c["edge_manifold"] and c["vertex_manifold"], f"L{k} not manifold"
        assert c["oriented"], f"L{k} not consistently oriented"
        assert c["degenerate_faces"] == 0, f"L{k} has degenerate faces"
        if not open_ends:
            assert c["watertight"] and c["outward"], f"L{k} not watertight/outward"
        cycles = sorted(len(br) - len(nd) + 1 for nd, br in graph.components() if br)
        assert sorted(c["genus"]) == cycles, f"L{k} genus {c['genus']} vs graph cycles {cycles}"


# ---------------------------------------------------------------- invariants, property-based
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), loops=st.booleans(), trees=st.integers(1, 2), short=st.booleans())
def test_random_graphs_give_watertight_manifold_surfaces_of_the_right_genus(seed, loops, trees, short):
    g = random_graph(seed, loops=loops, trees=trees, short=short)
    s = mesh_graph(g, levels=1)
    _assert_valid(s, g)
    assert s.final.is_quad


@settings(max_examples=10, deadline=None)
@given(angle=st.floats(15, 165), ratio=st.floats(1.0, 5.0))
def test_symmetric_y_at_any_angle_and_radius_ratio(angle, ratio):
    g = examples.y_junction(angle, r_parent=2.0, r_child=2.0 / ratio, length=30.0)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    assert self_intersections(s.final) == 0


@pytest.mark.parametrize("reverse", [False, True])
def test_backward_branches_and_two_parents(reverse):
    g = examples.y_junction(60)
    if reverse:  # a daughter pointing into the joint: two parents, one child
        g.reverse_branch(1)
        assert len(g.in_branches(g.joints()[0])) == 2
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)


def test_open_ends_leave_one_ring_per_end():
    g = examples.y_junction(60)
    s = mesh_graph(g, levels=2, open_ends=True)
    _assert_valid(s, g, open_ends=True)
    c = check_mesh(s.final)
    assert not c["watertight"] and c["boundary_loops"] == len(g.ends())


# ---------------------------------------------------------------- analytic shapes
def test_straight_tube_radius_within_two_percent_at_L2():
    r, length = 2.0, 60.0
    g = examples.straight_tube(length, r)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    tm = s.final.to_trimesh()
    pts, _ = __import__("trimesh").sample.sample_surface_even(tm, 20000, seed=1)
    mid = (pts[:, 0] > 0.2 * length) & (pts[:, 0] < 0.8 * length)
    dist = np.linalg.norm(pts[mid][:, 1:], axis=1)
    assert abs(dist.mean() / r - 1) < 0.02
    assert dist.min() > 0.9 * r and dist.max() < 1.1 * r
    # the tube's length is kept within a radius
    assert tm.bounds[1][0] - tm.bounds[0][0] > length - r


def test_square_scale_matches_refined_square():
    # limit of repeated refinement converges; L2 factor between L1 and limit
    assert square_scale(1) < square_scale(2) < square_scale(10)
    assert 1.0 < square_scale(2) < 1.1


def test_torus_has_genus_one_and_the_minor_radius():
    g = examples.torus(major=20.0, minor=2.0)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    V = s.final.vertices
    rho = np.hypot(np.hypot(V[:, 0], V[:, 1]) - 20.0, V[:, 2])
    assert abs(rho.mean() / 2.0 - 1) < 0.03
    assert self_intersections(s.final) == 0


@pytest.mark.parametrize("name", ["y_junction", "t_junction", "trifurcation", "willis_ring", "demo_graph"])
def test_analytic_networks_stay_close_to_the_union_of_tubes(name):
    g = getattr(examples, name)()
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    assert self_intersections(s.final) == 0
    d = _capsule_sdf(s.final.vertices, g)
    rmax = max(b.radii.max() for b in g.branches.values())
    # away from joints the surface is on the tube; joint webs stay within one radius
    assert np.median(np.abs(d)) < 0.05 * rmax
    assert d.max() < 1.0 * rmax


# ---------------------------------------------------------------- method pieces
def test_broyden_solves_a_nonlinear_system():
    def f(x):
        return np.array([x[0] ** 2 + x[1] ** 2 - 4.0, x[0] - x[1]])
    x, ok, _ = broyden_solve(f, np.array([1.0, 1.5]), max_iter=100, tol=1e-12)
    assert ok and np.allclose(x, [np.sqrt(2), np.sqrt(2)], atol=1e-8)


def test_section_spacing_follows_eq4():
    t = np.linspace(0, 100, 200)
    pts = np.stack([t, 0 * t, 0 * t], 1)
    radii = np.linspace(1.0, 4.0, 200)  # spacing must grow with the radius
    c = Curve(pts, radii)
    p = SectionParams(alpha=1.0, beta_mm=0.0)
    x, info = distribute(c, 0.0, 100.0, p)
    assert info["converged"]
    gx = c.radius(x)
    np.testing.assert_allclose(np.diff(x), info["alpha_eff"] * (gx[1:] + gx[:-1]), rtol=1e-5)
    assert np.diff(x)[-1] > 2.5 * np.diff(x)[0]
    # curvature tightens the spacing
    th = np.linspace(0, np.pi, 300)
    arc = np.stack([10 * np.cos(th), 10 * np.sin(th), 0 * th], 1)
    c2 = Curve(arc, np.full(300, 1.0))
    x0, _ = distribute(c2, 0, c2.length, SectionParams(alpha=1.0, beta_mm=0.0))
    x1, _ = distribute(c2, 0, c2.length, SectionParams(alpha=1.0, beta_mm=10.0))
    assert len(x1) > 1.5 * len(x0)


def test_trunk_selection_prefers_similar_radius_over_smaller_angle():
    # figure 1 of the paper: theta_j < theta_i, but the radius of i matches
    in_dir = np.array([1.0, 0, 0])
    a = np.radians(30)
    cands = [(np.array([np.cos(a), np.sin(a), 0]), 2.0),   # close in radius
             (np.array([np.cos(0.1), -np.sin(0.1), 0]), 0.4)]  # closer in angle, much thinner
    assert select_trunk(in_dir, 2.0, cands, lam=0.5) == 0
    assert select_trunk(in_dir, 2.0, cands, lam=1.0) == 1


def test_subdivision_operators_reproduce_the_levels():
    s = mesh_graph(examples.demo_graph(), levels=2)
    for k, S in enumerate(s.operators, start=1):
        np.testing.assert_allclose(S @ s.levels[k - 1].vertices, s.levels[k].vertices)


def test_bad_levels():
    with pytest.raises(InputError, match="levels"):
        mesh_graph(examples.torus(), levels=-1)


# ---------------------------------------------------------------- real skeletons
@pytest.mark.parametrize("rel", ["brava/example_centerline_ICA.swc", "vmtk-aorta/aorta-centerline.vtp"])
def test_real_skeletons_mesh_and_pass_every_check(shared_data, rel):
    g = read_graph(shared_data / rel)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    assert self_intersections(s.final) == 0


def test_whole_brain_brava_tree(shared_data):
    g = read_graph(shared_data / "brava" / "P1_whole_brain_BraVa.swc")
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    assert s.report["per_level"]["L2"]["genus"] == [0]


@pytest.mark.slow
def test_whole_brain_brava_does_not_intersect_itself(shared_data):
    """2541 hand-traced nodes with kinks of up to 96 degrees between points 1.3 mm apart on
    0.5 mm vessels, and sibling tubes within 0.41 mm of touching: no triangle of L1 or L2
    crosses another (the bend limit and the bounded section-centre interpolation)."""
    from recon.polymesh import self_intersecting_pairs

    g = read_graph(shared_data / "brava" / "P1_whole_brain_BraVa.swc")
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    for k in (1, 2):
        assert len(self_intersecting_pairs(s.levels[k])) == 0, f"L{k} intersects itself"


# ---------------------------------------------------------------- CLI
def test_cli_mesh_writes_every_output(tmp_path, shared_data):
    out = tmp_path / "m"
    assert main(["mesh", str(shared_data / "brava" / "example_centerline_ICA.swc"), "--out", str(out),
                 "--levels", "2"]) == 0
    for f in ("base.obj", "surface_L1.obj", "surface_L2.obj", "surface.stl", "mesh_report.json",
              "graph.json", "surface.png"):
        assert (out / f).is_file(), f
    rep = json.loads((out / "mesh_report.json").read_text())
    for k in ("L0", "L1", "L2"):
        lv = rep["per_level"][k]
        assert lv["watertight"] and lv["manifold"] and lv["euler"] == 2 and lv["genus"] == [0]
    assert "base_mesh" in rep["seconds"]
    # the picture: lit by VTK offscreen (this machine has EGL), the finest level that fits the budget
    from PIL import Image

    assert rep["picture"]["renderer"] == "vtk", rep["picture"]
    assert rep["picture"]["level"] == 2          # the ICA tree's L2 is small
    im = np.asarray(Image.open(out / "surface.png").convert("RGB"), float)
    assert im.shape[1] > im.shape[0] and (im.std(axis=(0, 1)) > 10).all()   # not a blank page
    # refuses to overwrite without --force, leaves the folder as it was
    before = sorted(p.name for p in out.iterdir())
    assert main(["mesh", str(shared_data / "brava" / "example_centerline_ICA.swc"), "--out", str(out)]) == 2
    assert sorted(p.name for p in out.iterdir()) == before


def test_cli_mesh_bad_input_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text('{"units": "mm", "branches": [{"id": 0, "source": 0, "target": 1, '
                   '"points": [[0,0,0],[1,0,0]], "radii": [1, -1]}]}')
    out = tmp_path / "o"
    assert main(["mesh", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not positive" in err[0]
    assert not out.exists()
    assert not list(tmp_path.glob(".o.*"))  # no staging folder left behind


# ---------------------------------------------------------------- hard joints
def test_near_parallel_branches_use_the_funnel_joint():
    """Daughters 2 degrees apart never separate: the funnel patch keeps the surface valid."""
    g = examples.y_junction(2.0, r_parent=2.0, r_child=1.5, length=12.0)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    assert s.report["tiling"]["funnel_joints"] + len(s.report["tiling"]["swallowed_branches"]) >= 1


def test_short_loop_through_one_joint():
    """A loop much shorter than its joint needs (a self-loop of 3 radii) still meshes with genus 1."""
    g = examples.straight_tube(30, 2.0)
    j = g.add_node([15.0, 0, 0])
    th = np.linspace(0, 2 * np.pi, 24)
    loop = np.stack([15 + 3 * np.sin(th), 3 * (1 - np.cos(th)), 0 * th], 1)
    g.add_branch(j, j, loop, 1.0)
    # split the tube at the joint
    b = g.branches[0]
    g.add_branch(j, b.target, np.linspace([15, 0, 0], [30, 0, 0], 10), 2.0)
    b.points, b.radii, b.target = np.linspace([0, 0, 0], [15, 0, 0], 10), np.full(10, 2.0), j
    g.validate()
    s = mesh_graph(g, levels=1)
    _assert_valid(s, g)


def test_a_messy_reconstructed_skeleton_meshes():
    """An early reconstruction of the phantom: 111 branches, near-parallel duplicates, short loops."""
    from pathlib import Path

    g = read_graph(Path(__file__).parent / "data" / "recon_phantom_graph.json")
    s = mesh_graph(g, levels=1)
    _assert_valid(s, g)


# ---------------------------------------------------------------- side windows, bifurcation template
def _aorta_like(angles_deg, spacing=15.0, R=10.0, r=3.0):
    """A straight wide trunk along x with a small side branch every ``spacing`` mm."""
    from recon.graph import VascularGraph

    g = VascularGraph()
    n_side = len(angles_deg)
    xs = [0.0] + [spacing * (i + 1) for i in range(n_side)] + [spacing * (n_side + 1)]
    nodes = [g.add_node((x, 0.0, 0.0)) for x in xs]
    for a, b in zip(nodes[:-1], nodes[1:]):
        p = np.linspace(g.nodes[a], g.nodes[b], 8)
        g.add_branch(a, b, p, R)
    for i, ang in enumerate(angles_deg):
        spin = np.radians(90.0 * i)
        d = np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang)) * np.cos(spin), np.sin(np.radians(ang)) * np.sin(spin)])
        start = g.nodes[nodes[i + 1]]
        end = g.add_node(start + 40.0 * d)
        g.add_branch(nodes[i + 1], end, np.linspace(start, g.nodes[end], 12), r)
    return g


@pytest.mark.parametrize("angles", [(90, 90, 90), (60, 120, 75, 90)])
def test_small_side_branches_grow_out_of_the_trunk_without_merging_joints(angles):
    g = _aorta_like(angles)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    t = s.report["tiling"]
    assert t["side_windows"] == len(angles) and t["clusters_merged"] == 0, t
    assert t["swallowed_branches"] == []
    assert self_intersections(s.final) == 0
    # the trunk keeps its radius between the side branches (L2 within 5 % of R)
    V = s.final.vertices
    rad = np.linalg.norm(V[np.abs(V[:, 0] - 7.5) < 1.0, 1:], axis=1)
    assert abs(np.median(rad[rad < 15.0]) - 10.0) < 0.5


def test_side_by_side_daughters_get_the_bifurcation_template():
    from recon.graph import VascularGraph

    g = VascularGraph()
    a, j = g.add_node((0.0, -60.0, 0.0)), g.add_node((0.0, 0.0, 0.0))
    g.add_branch(a, j, np.linspace(g.nodes[a], g.nodes[j], 10), 8.0)
    for sgn in (1.0, -1.0):  # leave at +-40 degrees, then run parallel 14 mm apart
        t = np.linspace(0.0, 1.0, 30)[:, None]
        y = 60.0 * t[:, 0]
        x = sgn * 7.0 * (1 - np.exp(-y / 8.0))
        p = np.column_stack([x, y, np.zeros_like(y)])
        e = g.add_node(p[-1])
        g.add_branch(j, e, p, 5.3)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    t = s.report["tiling"]
    assert t["bifurcation_templates"] == 1 and t["clusters_merged"] == 0 and t["funnel_joints"] == 0, t
    assert self_intersections(s.final) == 0


@pytest.mark.parametrize("kink_deg", [60, 100, 140])
def test_a_kinked_thin_tube_does_not_fold(kink_deg):
    """A hand-traced centreline turning sharply between two points 1.3 mm apart (r 0.5 mm)."""
    from recon.graph import VascularGraph

    a = np.radians(kink_deg)
    pts = [np.array([0.0, 0.0, 0.0])]
    for i in range(8):
        pts.append(pts[-1] + [1.3, 0.0, 0.0])
    d = np.array([np.cos(a), np.sin(a), 0.0])
    for i in range(8):
        pts.append(pts[-1] + 1.3 * d)
    P = np.array(pts)
    g = VascularGraph()
    u, v = g.add_node(P[0]), g.add_node(P[-1])
    g.add_branch(u, v, P, 0.5)
    s = mesh_graph(g, levels=2)
    _assert_valid(s, g)
    assert self_intersections(s.final) == 0


@pytest.mark.parametrize("angle", [30, 90, 150])
def test_bifurcation_template_follows_the_union_of_tubes_closer_than_the_hull(angle):
    from recon.mesh import MeshParams
    from recon.tiling import TilingParams

    g = examples.y_junction(float(angle), r_parent=2.0, r_child=1.0, length=30.0)
    err = {}
    for tmpl in (True, False):
        s = mesh_graph(g, levels=2, params=MeshParams(tiling=TilingParams(bifurcation_template=tmpl)))
        _assert_valid(s, g)
        assert s.report["tiling"]["bifurcation_templates"] == int(tmpl)
        d = _capsule_sdf(s.final.vertices, g)
        err[tmpl] = (float(np.sqrt(np.mean(d ** 2))), float(d.max()))
    assert err[True][0] < err[False][0] and err[True][1] <= err[False][1] + 1e-9, err
    assert err[True][0] < 0.08 and err[True][1] < 0.6, err
