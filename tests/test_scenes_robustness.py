"""``vascsim scene`` on inputs it has not seen: each builds a good scene or stops with one line.

Small inputs built here (mm); real MuJoCo; a failing input leaves no output folder.
"""

import json

import mujoco
import numpy as np
import pytest

from recon.graph import VascularGraph
from recon.graph_io import read_graph, write_graph
from vascsim.cli import main


def _swc(path, pts, radii, *, ids=None, typ=3):
    ids = list(range(1, len(pts) + 1)) if ids is None else list(ids)
    lines = [f"{ids[i]} {typ} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {r:.6f} {ids[i - 1] if i else -1}"
             for i, (p, r) in enumerate(zip(pts, radii))]
    path.write_text("\n".join(lines) + "\n")
    return path


def _scene(tmp_path, inp, *extra, out="scene"):
    o = tmp_path / out
    rc = main(["scene", str(inp), "--out", str(o), "--formats", "mjcf", *extra])
    return rc, o


def _one_line_error(capsys, tmp_path, out="scene"):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0] and "internal error" not in err[0]
    assert not (tmp_path / out).exists()
    assert not list(tmp_path.glob(f".{out}.*"))
    return err[0]


def _good_scene(o):
    mujoco.MjModel.from_xml_path(str(o / "scene.xml"))
    rep = json.loads((o / "scene_report.json").read_text())
    assert rep["walls"]["gap_below_instrument"]
    return rep


def test_a_thin_wire_stalled_in_a_narrow_vessel_is_inside(tmp_path):
    """A 0.014" wire (0.36 mm) stalls in a 0.4 mm wide S-curve; the wire not yet pushed in sags
    under gravity and bows several inlet radii off the axis, in free space behind the short
    sheath. The push check took those points for the wire out of the vessel (inside false)."""
    from scenes.build import build_scene
    from scenes.guidewire import wire_preset

    s = np.linspace(0.0, 25.0, 60)
    pts = np.c_[s, 2.0 * np.sin(s / 3.0) * (s > 3), np.zeros_like(s)]
    # the solid-core 0.014" that stalls at the S-curve's first bend (the tapered navigation preset
    # goes into it, where its 2 mm segments cannot lie inside a 0.4 mm wide S: docs/navigation.md)
    wire = wire_preset("0.014", distal_length_mm=0.0, push_force_max_n=0.2)
    g = read_graph(_swc(tmp_path / "narrow.swc", pts, np.full(len(s), 0.2)))
    o = tmp_path / "scene"
    o.mkdir()
    build_scene(g, None, o, formats=("mjcf",), wire=wire)
    push = _good_scene(o)["push"]
    assert push["stable"] and push["inside"], push
    assert push["max_excursion_mm"] <= push["tolerance_mm"]


def test_a_wire_that_does_not_fit_is_refused_before_the_proxies_are_built(tmp_path, capsys, monkeypatch):
    """The wire-fits-the-inlet check needs only the cross-sections: it ran after the wall
    proxies and the lumen deviation (minutes on VascuSynth's 400-node tree) before it."""
    import scenes.build

    def boom(*a, **k):
        raise AssertionError("wall proxies built before the wire check")

    monkeypatch.setattr(scenes.build, "wall_proxies", boom)
    pts = np.linspace([0, 0, 0], [20, 0, 0], 11)
    rc, _ = _scene(tmp_path, _swc(tmp_path / "thin.swc", pts, np.full(11, 0.3)))
    assert rc == 2
    msg = _one_line_error(capsys, tmp_path)
    assert "wire 0.035" in msg and "inlet" in msg and "--units" in msg


def test_a_graph_with_no_end_names_the_cli_flag(tmp_path, capsys):
    g = VascularGraph()
    phi = np.linspace(0, 2 * np.pi, 40)
    ring = np.c_[10 * np.sin(phi), 10 - 10 * np.cos(phi), np.zeros_like(phi)]
    n = g.add_node(ring[0])
    g.add_branch(n, n, ring, 1.5)
    write_graph(g.validate(), tmp_path / "ring.json")
    rc, _ = _scene(tmp_path, tmp_path / "ring.json")
    assert rc == 2
    assert "--wire none" in _one_line_error(capsys, tmp_path)
    rc, o = _scene(tmp_path, tmp_path / "ring.json", "--wire", "none")
    assert rc == 0
    _good_scene(o)


@pytest.mark.parametrize("content", [b"", b"<VTKFile>garbage", b"1 3 0 0 0 1 -1\n"])
def test_an_unreadable_vtp_is_one_line_without_vtk_noise(tmp_path, capfd, content):
    """VTK's XML reader printed a dozen lines of parser errors on stderr before ours."""
    (tmp_path / "c.vtp").write_bytes(content)
    rc, _ = _scene(tmp_path, tmp_path / "c.vtp")
    assert rc == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "c.vtp" in err[0] and "ERR|" not in err[0], err
    assert not (tmp_path / "scene").exists()


@pytest.mark.parametrize("ids", [[10**12 + i for i in range(16)], [-5 - i for i in range(16)]],
                         ids=["beyond-32-bit", "negative"])
def test_swc_sample_ids_beyond_32_bits_or_negative_make_usd(tmp_path, ids):
    """SWC ids become node ids: USD refused a 64-bit one as an ``int`` attribute and a negative
    one in a prim name (``end_-24``), an internal error after the MuJoCo scene was built."""
    from pxr import Usd

    pts = np.linspace([0, 0, 0], [30, 0, 0], 16)
    _swc(tmp_path / "ids.swc", pts, np.full(16, 2.0), ids=ids)
    o = tmp_path / "scene"
    assert main(["scene", str(tmp_path / "ids.swc"), "--out", str(o), "--formats", "mjcf,usd,usdc"]) == 0
    rep = _good_scene(o)
    assert rep["push"]["inside"] and rep["usd"]["validation_error_count"] == 0
    for f in ("scene.usda", "scene.usdc"):
        st = Usd.Stage.Open(str(o / f))
        sites = {p.GetAttribute("vascsim:node").Get() for p in st.GetPrimAtPath("/World/Vessel/Sites").GetChildren()
                 if p.GetName().startswith("end_")}
        assert sites == {ids[0], ids[-1]}


def _polyline_graph(polylines):
    from recon.graph_io import merge_polylines

    return merge_polylines([(p, np.full(len(p), 2.0)) for p in polylines])


def test_outlet_to_inlet_centerlines_merge_into_one_tree():
    """Polylines written outlet first share their *last* points: each became a separate tree
    (two overlapping copies of the trunk)."""
    trunk = np.linspace([0, 0, 0], [0, 0, 40], 41)
    arms = [np.linspace([0, 0, 40], [s * 15, 0, 65], 30)[1:] for s in (1, -1)]
    fwd = _polyline_graph([np.vstack([trunk, a]) for a in arms])
    rev = _polyline_graph([np.vstack([trunk, a])[::-1] for a in arms])
    paths = [np.vstack([trunk, a]) for a in arms]
    one_reversed = _polyline_graph([paths[0][::-1], paths[1]])
    other_reversed = _polyline_graph([paths[0], paths[1][::-1]])
    for g in (fwd, rev, one_reversed, other_reversed):
        s = g.summary()
        assert (s["components"], s["joints"], s["ends"], s["cycles"]) == (1, 1, 3, 0), s
        assert g.total_length() == pytest.approx(fwd.total_length(), rel=1e-9)
        # the inlet (the paths' common source) is the only root: the wire goes in there
        assert [tuple(g.nodes[n]) for n in g.roots()] == [(0.0, 0.0, 0.0)]


def test_branch_pieces_keep_their_direction():
    """Pieces that only touch at their ends (vmtkbranchextractor's output) are not paths from a
    common source: a trunk and two daughters meeting at the bifurcation keep the trunk's inlet as
    the root, not the bifurcation they all share."""
    trunk = np.linspace([0, 0, 0], [0, 0, 40], 41)
    arms = [np.linspace([0, 0, 40], [s * 15, 0, 65], 30) for s in (1, -1)]
    g = _polyline_graph([trunk, *arms])
    assert [tuple(g.nodes[n]) for n in g.roots()] == [(0.0, 0.0, 0.0)]


def test_a_path_with_two_detours_makes_two_loops_without_copying_the_trunk():
    z = np.linspace(0, 100, 201)
    straight = np.c_[np.zeros_like(z), np.zeros_like(z), z]
    bump = lambda a, b: np.where((z > a) & (z < b), 5 * np.sin((z - a) / (b - a) * np.pi), 0)  # noqa: E731
    other = np.c_[bump(20, 40) + bump(60, 80), np.zeros_like(z), z]
    for second in (other, other[::-1]):
        g = _polyline_graph([straight, second])
        s = g.summary()
        assert (s["components"], s["joints"], s["cycles"]) == (1, 4, 2), s
        detours = sum(np.linalg.norm(np.diff(other[(z >= a) & (z <= b)], axis=0), axis=1).sum()
                      for a, b in ((20, 40), (60, 80)))
        assert 100 + 0.9 * detours < g.total_length() < 100 + detours + 2.0


def test_a_centerline_that_leaves_and_rejoins_makes_a_loop():
    """A second path that leaves the first and comes back (a fenestration) duplicated the rest
    of the first path as a new branch; it is a cycle between two joints."""
    straight = np.linspace([0, 0, 0], [0, 0, 60], 61)
    th = np.linspace(0, np.pi, 40)[1:-1]
    detour = np.c_[8 * np.sin(th), np.zeros_like(th), 30 - 10 * np.cos(th)]
    other = np.vstack([straight[:20], detour, straight[41:]])
    g = _polyline_graph([straight, other])
    s = g.summary()
    assert (s["components"], s["joints"], s["ends"], s["cycles"]) == (1, 2, 2, 1), s
    # the straight path once, and the detour beside it (not the straight's second half again)
    detour_len = np.linalg.norm(np.diff(np.vstack([straight[19], detour, straight[41]]), axis=0), axis=1).sum()
    assert 60 + 0.9 * detour_len < g.total_length() < 60 + detour_len + 1e-6


def test_micrometres_read_as_millimetres_are_refused(tmp_path, capsys):
    """A 2 mm artery written in micrometres and read as mm is a 4 m wide vessel: it built a scene
    without a word (the 0.035" wire fits it). Refused, naming --units; with it the scene builds."""
    pts = np.linspace([0, 0, 0], [30_000, 0, 0], 16)
    _swc(tmp_path / "um.swc", pts, np.full(16, 2000.0))
    rc, _ = _scene(tmp_path, tmp_path / "um.swc")
    assert rc == 2
    assert "--units" in _one_line_error(capsys, tmp_path)
    rc, o = _scene(tmp_path, tmp_path / "um.swc", "--units", "um")
    assert rc == 0
    assert _good_scene(o)["push"]["inside"]


def test_push_check_with_a_coarse_merge_tolerance_measures_the_vessel(tmp_path):
    """--merge-tol-mm 5 merges a bend's lumen proxies into chords up to 5 mm off the centreline,
    while the walls (``wall_merge_tol_frac``) follow the bend: the push check measured the wire,
    held by the walls, against the chords and reported it outside."""
    th = np.linspace(0, np.pi / 2, 40)
    pts = np.c_[20 * np.sin(th), 20 - 20 * np.cos(th), np.zeros_like(th)]
    _swc(tmp_path / "bend.swc", pts, np.full(len(th), 2.0))
    rc, o = _scene(tmp_path, tmp_path / "bend.swc", "--merge-tol-mm", "5")
    assert rc == 0
    rep = _good_scene(o)
    assert rep["lumen"]["deviation"]["max_mm"] > 1.0        # the coarse lumen, as asked
    assert rep["push"]["inside"], rep["push"]


@pytest.mark.parametrize("row,msg", [
    ("6 3 10 nan 0 2 5", "sample 6 has a NaN"),
    ("6 3 10 0 0 inf 5", "sample 6 has a NaN"),
    ("6 3 10 0 0 0 5", "sample 6 has radius 0"),
    ("6 3 10 0 0 -1 5", "sample 6 has radius -1"),
    ("1e30 3 10 0 0 2 5", "64-bit"),
])
def test_a_bad_swc_sample_is_named_by_file_line_and_id(tmp_path, capsys, row, msg):
    """A NaN or a radius <= 0 was reported as 'branch 0: ... at point 5' (internal indices, no file);
    an id beyond 64 bits was an internal OverflowError."""
    rows = [f"{i} 3 {2.0 * (i - 1)} 0 0 2 {i - 1 if i > 1 else -1}" for i in range(1, 12)]
    rows[5] = row
    rows[6] = rows[6].rsplit(" ", 1)[0] + " " + row.split()[0]
    (tmp_path / "s.swc").write_text("\n".join(rows) + "\n")
    rc, _ = _scene(tmp_path, tmp_path / "s.swc")
    assert rc == 2
    err = _one_line_error(capsys, tmp_path)
    assert "s.swc:6:" in err and msg in err, err


def test_a_graph_error_names_the_file(tmp_path, capsys):
    (tmp_path / "g.json").write_text('{"units": "mm", "branches": [{"id": 0, "source": 0, "target": 1, '
                                     '"points": [[0,0,0],[5,0,0],[5,0,0]], "radii": [1, 1]}]}')
    rc, _ = _scene(tmp_path, tmp_path / "g.json")
    assert rc == 2
    assert "g.json: branch 0" in _one_line_error(capsys, tmp_path)


def test_a_thin_side_branch_off_an_aorta_keeps_its_wall_ring_closed(tmp_path):
    """An SWC side branch starts at its parent's sample, with the parent's radius: its first
    segment runs from 12 mm to 1 mm. Its capsules were 0.5 mm (half the narrow end) and 48 of
    them left a 0.64 mm slot at the wide end, wider than a 0.014" wire (gap_below_instrument
    false with exit 0)."""
    trunk = np.linspace([0, 0, 0], [0, 0, 60], 31)
    side = np.linspace(trunk[10], trunk[10] + [30, 0, 0], 31)[1:]
    rows = [f"{i + 1} 3 {p[0]} {p[1]} {p[2]} 12 {i if i else -1}" for i, p in enumerate(trunk)]
    rows += [f"{100 + i} 3 {p[0]} {p[1]} {p[2]} 1 {99 + i if i else 11}" for i, p in enumerate(side)]
    (tmp_path / "side.swc").write_text("\n".join(rows) + "\n")
    rc, o = _scene(tmp_path, tmp_path / "side.swc", "--wire", "0.014")
    assert rc == 0
    rep = _good_scene(o)
    assert rep["walls"]["ring_gap_max_mm"] <= 1e-9
    assert rep["walls"]["gap_max_mm"] < 0.5 * 0.3556
    assert rep["push"]["inside"]


def test_nearly_coincident_nodes_name_the_branch(tmp_path, capsys):
    """Two nodes 1e-8 mm apart pass the graph's check (1e-9 mm) but give no two distinct
    cross-sections: the error said 'a branch', not which."""
    g = VascularGraph()
    a, j, k = g.add_node([0.0, 0, 0]), g.add_node([20.0, 0, 0]), g.add_node([20.0 + 1e-8, 0, 0])
    g.add_branch(a, j, np.linspace([0, 0, 0], [20, 0, 0], 21), 2.0)
    tiny = g.add_branch(j, k, [[20.0, 0, 0], [20.0 + 1e-8, 0, 0]], 2.0)
    for sgn in (1, -1):
        e = g.add_node([35.0, 10.0 * sgn, 0])
        g.add_branch(k, e, np.linspace([20.0 + 1e-8, 0, 0], [35.0, 10.0 * sgn, 0], 16), 1.5)
    write_graph(g.validate(), tmp_path / "g.json")
    rc, _ = _scene(tmp_path, tmp_path / "g.json")
    assert rc == 2
    assert f"branch {tiny} has no two distinct" in _one_line_error(capsys, tmp_path)


@pytest.mark.parametrize("encoding", ["utf-8-sig", "utf-16"])
def test_swc_and_json_saved_with_a_byte_order_mark_are_read(tmp_path, encoding):
    """Windows editors start UTF-8 text with a byte-order mark (or save UTF-16): the first SWC
    line was 'non-numeric', the JSON 'not valid JSON'."""
    pts = np.linspace([0, 0, 0], [30, 0, 0], 16)
    swc = _swc(tmp_path / "a.swc", pts, np.full(16, 2.0))
    swc.write_text(swc.read_text(), encoding=encoding)
    g = VascularGraph()
    a, b = g.add_node(pts[0]), g.add_node(pts[-1])
    g.add_branch(a, b, pts, 2.0)
    write_graph(g.validate(), tmp_path / "a.json")
    (tmp_path / "a.json").write_text((tmp_path / "a.json").read_text(), encoding=encoding)
    for f in ("a.swc", "a.json"):
        assert read_graph(tmp_path / f).summary() == g.summary()
    rc, o = _scene(tmp_path, swc)
    assert rc == 0 and _good_scene(o)["push"]["inside"]


@pytest.mark.parametrize("doc", [{"branches": {"a": 1}}, {"branches": ["abc"]},
                                 {"nodes": {"0": [0, 0, 0]}, "branches": []}, {"units": None, "branches": []}])
def test_malformed_graph_json_is_one_line_naming_the_file(tmp_path, capsys, doc):
    """'branches' as an object was an internal AttributeError; a bad unit did not name the file."""
    (tmp_path / "g.json").write_text(json.dumps(doc))
    rc, _ = _scene(tmp_path, tmp_path / "g.json")
    assert rc == 2
    assert "g.json" in _one_line_error(capsys, tmp_path)


@pytest.mark.parametrize("extra,msg", [([], "not empty"), (["--wire", "0.021"], "wire preset")])
def test_out_folder_and_wire_are_refused_before_the_input_is_meshed(tmp_path, capsys, monkeypatch, extra, msg):
    """A non-empty --out or an unknown wire preset was refused only after the input had been read
    and meshed (seconds to minutes on a whole-brain tree)."""
    import recon.mesh

    def boom(*a, **k):
        raise AssertionError("meshed before the arguments were checked")

    monkeypatch.setattr(recon.mesh, "mesh_graph", boom)
    pts = np.linspace([0, 0, 0], [30, 0, 0], 16)
    _swc(tmp_path / "a.swc", pts, np.full(16, 2.0))
    out = tmp_path / ("full" if not extra else "new")
    if not extra:
        out.mkdir()
        (out / "keep.txt").write_text("x")
    assert main(["scene", str(tmp_path / "a.swc"), "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0], err
    assert (out / "keep.txt").is_file() if not extra else not out.exists()


@pytest.mark.parametrize("bad", [0.2, True, 1e30, "7"])
def test_graph_json_ids_that_are_not_integers_are_refused(tmp_path, capsys, bad):
    """Ids were cast with int(): 0.2 and 0.7 both became node 0, True became 1."""
    doc = {"units": "mm", "nodes": [{"id": bad, "position": [0, 0, 0]}, {"id": 1, "position": [20, 0, 0]}],
           "branches": [{"id": 0, "source": bad, "target": 1, "points": [[0, 0, 0], [20, 0, 0]], "radii": [1, 1]}]}
    (tmp_path / "g.json").write_text(json.dumps(doc))
    rc, _ = _scene(tmp_path, tmp_path / "g.json")
    assert rc == 2
    assert "g.json: malformed graph.json (node id" in _one_line_error(capsys, tmp_path)


def test_graph_json_integral_ids_of_other_types_are_read():
    from recon.graph_io import graph_from_dict

    doc = {"nodes": [{"id": np.int64(3), "position": [0, 0, 0]}, {"id": 4.0, "position": [20, 0, 0]}],
           "branches": [{"source": 3, "target": np.int32(4), "points": [[0, 0, 0], [20, 0, 0]], "radii": [1, 1]}]}
    g = graph_from_dict(doc)
    assert sorted(g.nodes) == [3, 4] and all(type(n) is int for n in g.nodes)


def test_out_below_a_file_is_one_line(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    pts = np.linspace([0, 0, 0], [20, 0, 0], 11)
    swc = _swc(tmp_path / "tube.swc", pts, np.full(11, 1.5))
    rc = main(["scene", str(swc), "--out", str(tmp_path / "afile" / "scene"), "--formats", "mjcf"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "afile is a file, not a folder" in err[0], err


def test_the_sheath_ring_closes_where_the_walls_are_fattened(tmp_path):
    """The inlet segment runs from 12 mm to 1 mm: its wall ring is fattened until it closes, and
    the sheath, which continues that ring backwards, is too (its 48 capsules of 0.5 mm left a
    0.64 mm slot, wider than the 0.014" wire, while the report said the walls were closed)."""
    from scenes.mjcf import GEOM_USER, KIND_SHEATH

    rows = ["1 3 0 0 0 12 -1"] + [f"{i + 2} 3 0 0 {2.0 * (i + 1)} 1 {i + 1}" for i in range(20)]
    (tmp_path / "taper.swc").write_text("\n".join(rows) + "\n")
    rc, o = _scene(tmp_path, tmp_path / "taper.swc", "--wire", "0.014")
    assert rc == 0
    m = mujoco.MjModel.from_xml_path(str(o / "scene.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    sh = np.nonzero(m.geom_user[:, GEOM_USER.index("kind")] == KIND_SHEATH)[0]
    assert len(sh) >= 8
    c = d.geom_xpos[sh]
    axis = d.geom_xmat[sh[0]].reshape(3, 3)[:, 2]
    rel = c - c.mean(axis=0)
    ring_r = np.linalg.norm(rel - np.outer(rel @ axis, axis), axis=1).mean()
    w = m.geom_size[sh, 0].min()
    # neighbouring capsules of the ring overlap or touch: no slot between them
    assert 2.0 * ring_r * np.sin(np.pi / len(sh)) <= 2.0 * w + 1e-9


def test_closing_a_ring_of_three_capsules_is_not_tried():
    from scenes.proxies import closed_ring_radius

    assert closed_ring_radius(0.5, 1.0, 3) == 0.5
    assert closed_ring_radius(0.5, 1.0, 48) == 0.5
    assert closed_ring_radius(0.5, 12.0, 48) > 0.5


def test_a_missing_input_makes_no_output_folders(tmp_path, capsys):
    out = tmp_path / "deep" / "a" / "scene"
    assert main(["scene", str(tmp_path / "missing.swc"), "--out", str(out), "--formats", "mjcf"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not (tmp_path / "deep").exists()


def test_long_swc_ids_stay_distinct(tmp_path):
    pts = np.linspace([0, 0, 0], [30, 0, 0], 16)
    g = read_graph(_swc(tmp_path / "long.swc", pts, np.full(16, 2.0), ids=[10**17 + i for i in range(16)]))
    assert sorted(g.nodes) == [10**17, 10**17 + 15]


def test_usd_id_attributes_have_one_type_per_stage(tmp_path):
    from pxr import Usd

    pts = np.linspace([0, 0, 0], [30, 0, 0], 16)
    _swc(tmp_path / "mixed.swc", pts, np.full(16, 2.0), ids=[1] + [10**12 + i for i in range(15)])
    o = tmp_path / "scene"
    assert main(["scene", str(tmp_path / "mixed.swc"), "--out", str(o), "--formats", "mjcf,usd"]) == 0
    st = Usd.Stage.Open(str(o / "scene.usda"))
    types = {str(p.GetAttribute("vascsim:node").GetTypeName()) for p in st.Traverse()
             if p.GetAttribute("vascsim:node")}
    assert types == {"int64"}
