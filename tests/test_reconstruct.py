"""The scan-to-graph pipeline end to end (recon.reconstruct, recon.orientation, vascsim reconstruct)."""

import json
import sys

import numpy as np
import pytest
from _vessel_volumes import distance_to_truth, straight_tube, t_shape, torus, y_shape

from recon.errors import InputError, VolumeError
from recon.graph import VascularGraph
from recon.graph_io import read_graph
from recon.orientation import orient_graph, reverse_branches
from recon.reconstruct import ReconstructParams, reconstruct
from recon.volume import Volume, write_volume
from vascsim.cli import main

FAST = ReconstructParams(mesh_levels=None, device="cpu")


def _points(graph):
    return np.vstack([b.points for b in graph.branches.values()]), np.concatenate(
        [b.radii for b in graph.branches.values()])


def _away_from(points, centres, radii):
    """Points farther than the given radius from every centre (joints, where "the" centerline is undefined)."""
    keep = np.ones(len(points), bool)
    for c, r in zip(centres, radii):
        keep &= np.linalg.norm(points - c, axis=1) > r
    return keep


# ----------------------------------------------------------------------------- synthetic truth
_Y_JOINT = lambda truth: [truth[0][0][-1]]  # the trunk's end  # noqa: E731
_T_JOINT = lambda truth: [truth[1][0][0]]  # the side branch's start  # noqa: E731
_NO_JOINT = lambda truth: []  # noqa: E731
CASES = {
    # name: (builder, joints, ends, cycles, where the joints are)
    "tube": (lambda: straight_tube(radius=2.0, noise_sd=10.0), 0, 2, 0, _NO_JOINT),
    "tube_aniso": (lambda: straight_tube(radius=2.0, spacing=(0.4, 0.5, 1.25), noise_sd=10.0, length_mm=32), 0, 2, 0,
                   _NO_JOINT),
    "tube_noisy": (lambda: straight_tube(radius=2.5, noise_sd=30.0, seed=3), 0, 2, 0, _NO_JOINT),
    "Y": (lambda: y_shape(noise_sd=10.0), 1, 3, 0, _Y_JOINT),
    "Y_aniso": (lambda: y_shape(spacing=(0.5, 0.45, 1.0), noise_sd=10.0), 1, 3, 0, _Y_JOINT),
    "T": (lambda: t_shape(noise_sd=10.0), 1, 3, 0, _T_JOINT),
    "torus": (lambda: torus(noise_sd=10.0), 0, 0, 1, _NO_JOINT),
    "torus_noisy": (lambda: torus(noise_sd=25.0, seed=5), 0, 0, 1, _NO_JOINT),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_synthetic_centerline_radius_topology(name):
    build, joints, ends, cycles, joint_at = CASES[name]
    vol, truth = build()
    res = reconstruct(vol, FAST)
    g = res.graph
    s = g.summary()
    assert (s["joints"], s["ends"], s["cycles"], s["components"]) == (joints, ends, cycles, 1), s
    pts, rad = _points(g)
    d, r_true = distance_to_truth(pts, truth)
    h = vol.spacing
    # the true centerline is undefined inside a joint: leave out the trunk's radius around it
    joint_pts = joint_at(truth)
    keep = _away_from(pts, joint_pts, [max(r for _p, r in truth) * 1.5] * len(joint_pts))
    # nor is it where an oblique vessel is cut by the scan border, within a radius of a free end
    ends_at = [g.nodes[n] for n in g.ends()]
    keep &= _away_from(pts, ends_at, [max(r for _p, r in truth)] * len(ends_at))
    # centerline within half a voxel of the truth: on average (all points; the mean voxel
    # size for anisotropic voxels) and everywhere away from joints and cut ends (h.max():
    # the coarsest axis)
    assert d.mean() < 0.5 * h.mean(), (name, d.mean())
    assert d[keep].max() < 0.5 * h.max(), (name, d[keep].max())
    # radii within 10% (median and 90th percentile of the error, away from the joint)
    err = np.abs(rad / r_true - 1)
    assert np.median(err[keep]) < 0.10 and np.percentile(err[keep], 90) < 0.10, (name, np.percentile(err[keep], [50, 90]))
    # the report has what the brief asks for
    st = res.report["stages"]
    for stage in ("enhance", "levelset", "isosurface", "skeleton", "centerline", "radius", "orient"):
        assert st[stage]["seconds"] >= 0 and st[stage]["peak_rss_mb"] > 0
    assert res.report["counts"]["inside_voxels"] > 0 and res.report["graph"] == s
    assert len(res.isosurface_faces) > 0


def test_length_of_a_straight_tube_through_the_volume():
    vol, truth = straight_tube(radius=2.0, noise_sd=10.0, length_mm=30.0)
    g = reconstruct(vol, FAST).graph
    span = (vol.shape[2] - 1) * vol.spacing[0]  # the tube crosses the whole volume
    assert abs(g.total_length() - span) < vol.spacing[0]


# ----------------------------------------------------------------------------- orientation
def _loop_with_inlet():
    """An inlet, a loop of two paths (a joint with two parents), an outlet beyond it."""
    g = VascularGraph()
    a = g.add_node([0, 0, 0])
    j1 = g.add_node([10, 0, 0])
    j2 = g.add_node([30, 0, 0])
    e = g.add_node([40, 0, 0])
    line = lambda p, q, n=20: np.linspace(p, q, n)
    g.add_branch(j1, a, line([10, 0, 0], [0, 0, 0]), 3.0)  # stored against the flow
    g.add_branch(j1, j2, np.vstack([line([10, 0, 0], [20, 8, 0], 10), line([20, 8, 0], [30, 0, 0], 10)[1:]]), 2.0)
    g.add_branch(j2, j1, np.vstack([line([30, 0, 0], [20, -8, 0], 10), line([20, -8, 0], [10, 0, 0], 10)[1:]]), 2.0)
    g.add_branch(e, j2, line([40, 0, 0], [30, 0, 0]), 1.5)
    return g.validate(), a, j1, j2, e


def _is_dag_from(g, root):
    out = {n: [] for n in g.nodes}
    indeg = {n: 0 for n in g.nodes}
    for b in g.branches.values():
        out[b.source].append(b.target)
        indeg[b.target] += 1
    order, stack = [], [n for n, k in indeg.items() if k == 0]
    sources = list(stack)
    while stack:
        n = stack.pop()
        order.append(n)
        for m in out[n]:
            indeg[m] -= 1
            if indeg[m] == 0:
                stack.append(m)
    seen, todo = {root}, [root]
    while todo:
        n = todo.pop()
        for m in out[n]:
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return len(order) == len(g.nodes), sources, seen == set(g.nodes)


def test_orientation_through_a_loop():
    g, a, j1, j2, e = _loop_with_inlet()
    og, rep = orient_graph(g)
    acyclic, sources, reach = _is_dag_from(og, a)
    assert acyclic and sources == [a] and reach
    assert rep["roots"][0]["node"] == a  # the widest free end
    assert rep["multi_parent_joints"] == [j2]
    # each branch's points still run from its source to its target
    for b in og.branches.values():
        np.testing.assert_allclose(b.points[0], og.nodes[b.source])
        np.testing.assert_allclose(b.points[-1], og.nodes[b.target])
    # rooting at the other end turns everything around
    og2, rep2 = orient_graph(g, root_point=[41, 0.5, 0])
    acyclic2, sources2, reach2 = _is_dag_from(og2, e)
    assert acyclic2 and sources2 == [e] and reach2 and rep2["multi_parent_joints"] == [j1]
    # named reversals
    bid = next(b.id for b in og.branches.values() if b.target == e)
    rg = reverse_branches(og, [bid])
    assert rg.branches[bid].source == e
    with pytest.raises(InputError, match="do not exist"):
        reverse_branches(og, [999])


def test_orientation_of_a_reconstructed_y():
    vol, truth = y_shape(noise_sd=5.0)
    g = reconstruct(vol, FAST).graph
    roots = g.roots()
    assert len(roots) == 1
    root_pos = g.nodes[roots[0]]
    assert root_pos[0] < 2.0  # the trunk's inlet (x ~ 0), the widest free end
    joint = g.joints()[0]
    assert len(g.in_branches(joint)) == 1 and len(g.out_branches(joint)) == 2


# ----------------------------------------------------------------------------- parameters
def test_params_from_toml_and_errors(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text("mesh_levels = 1\n[enhance]\nsteps = 2\nsd_mm = 0.5\n[levelset]\niterations = 50\n"
                 "vessel_mean = 2300.0\nvessel_sd = 750.0\n[centerline]\nmin_leaf_mm = 3.0\n")
    params = ReconstructParams.from_toml(p)
    assert params.enhance.steps == 2 and params.levelset.vessel_sd == 750.0 and params.mesh_levels == 1
    assert params.centerline.min_leaf_mm == 3.0 and params.radius.gradient_sd_mm == 0.4
    d = params.to_dict()
    assert d["levelset"]["iterations"] == 50 and json.dumps(d)
    bad = tmp_path / "bad.toml"
    bad.write_text("[levelset]\niteratons = 5\n")
    with pytest.raises(InputError, match="iteratons"):
        ReconstructParams.from_toml(bad)
    bad.write_text("[levelsett]\n")
    with pytest.raises(InputError, match="levelsett"):
        ReconstructParams.from_toml(bad)
    bad.write_text("[levelset\n")
    with pytest.raises(InputError, match="cannot read"):
        ReconstructParams.from_toml(bad)
    s = ReconstructParams().scaled_lengths(0.1)
    assert abs(s.centerline.min_leaf_mm - 0.5) < 1e-12 and abs(s.enhance.sd_mm - 0.08) < 1e-12
    assert abs(s.radius.max_mm - 1.5) < 1e-12
    # defaults of paper section 3.1
    d = ReconstructParams()
    assert (d.enhance.steps, d.enhance.sd_mm, d.enhance.attachment) == (4, 0.8, 0.05)
    assert (d.levelset.iterations, d.levelset.balloon_tau, d.levelset.band_voxels) == (1000, 0.2, 4.0)
    assert (d.centerline.min_leaf_mm, d.centerline.max_gap_mm) == (5.0, 2.0)
    assert (d.radius.gradient_sd_mm, d.radius.min_mm, d.radius.max_mm, d.radius.iterations) == (0.4, 0.01, 15.0, 10)
    assert not d.clean.enabled and (d.clean.dilation_steps, d.clean.erosion_steps, d.clean.sample_size) == (19, 26, 0.25)


# ----------------------------------------------------------------------------- CLI
def test_cli_writes_every_output(tmp_path, capsys):
    vol, _ = y_shape(noise_sd=8.0)
    src = tmp_path / "y.nii.gz"
    write_volume(vol, src)
    out = tmp_path / "out"
    code = main(["reconstruct", str(src), "--out", str(out), "--levels", "1", "--device", "cpu", "--no-picture"])
    assert code == 0
    for f in ("graph.json", "isosurface.stl", "report.json", "base.obj", "surface_L1.obj", "surface.stl",
              "mesh_report.json"):
        assert (out / f).is_file(), f
    g = read_graph(out / "graph.json")
    assert g.summary()["joints"] == 1 and len(g.roots()) == 1
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["stages"]) >= {"enhance", "levelset", "isosurface", "skeleton", "centerline", "radius", "orient",
                                  "mesh"}
    assert rep["params"]["levelset"]["balloon_tau"] == 0.2
    assert json.loads(capsys.readouterr().out)["graph"]["joints"] == 1
    import trimesh

    s0 = trimesh.load(out / "isosurface.stl")
    assert s0.is_watertight and s0.volume > 0
    # --root at a branch end and --reverse
    out2 = tmp_path / "out2"
    end = max(g.ends(), key=lambda n: g.nodes[n][0])
    x, y, z = g.nodes[end]
    assert main(["reconstruct", str(src), "--out", str(out2), "--no-mesh", "--device", "cpu",
                 "--root", f"{x},{y},{z}", "--reverse", "0"]) == 0
    g2 = read_graph(out2 / "graph.json")
    rep2 = json.loads((out2 / "report.json").read_text())
    assert rep2["stages"]["orient"]["roots"][0]["node"] in g2.nodes
    np.testing.assert_allclose(g2.nodes[rep2["stages"]["orient"]["roots"][0]["node"]], g.nodes[end], atol=1e-6)
    assert rep2["stages"]["orient"]["reversed_by_request"] == [0]
    # an existing, non-empty folder is refused without --force
    assert main(["reconstruct", str(src), "--out", str(out2), "--no-mesh"]) == 2


def _bad_inputs(tmp_path):
    vol, _ = straight_tube(radius=2.0)
    good = tmp_path / "good.nii.gz"
    write_volume(vol, good)
    data = good.read_bytes()
    cases = {}
    p = tmp_path / "truncated.nii.gz"
    p.write_bytes(data[: len(data) // 2])
    cases["truncated"] = p
    p = tmp_path / "flat.npz"
    np.savez(p, array=np.random.rand(20, 30), spacing=np.ones(3))
    cases["2d"] = p
    a = vol.array.copy()
    a[3, 4, 5] = np.nan
    p = tmp_path / "nan.npz"
    np.savez(p, array=a, spacing=vol.spacing)
    cases["nan"] = p
    p = tmp_path / "const.npz"
    np.savez(p, array=np.full((10, 10, 10), 5.0), spacing=np.ones(3))
    cases["constant"] = p
    # nothing to segment: one bright voxel in noise-free background (the level set removes it)
    a = np.zeros((16, 16, 16), np.float32)
    a[8, 8, 8] = 100.0
    p = tmp_path / "speck.npz"
    np.savez(p, array=a, spacing=np.ones(3))
    cases["nothing"] = p
    p = tmp_path / "short.npz"  # a vessel shorter than the 5 mm pruning length
    a = np.zeros((16, 16, 16), np.float32)
    a[6:10, 6:10, 6:9] = 100.0
    np.savez(p, array=a, spacing=np.ones(3))
    cases["too_short"] = p
    cases["missing"] = tmp_path / "nope.nii.gz"
    p = tmp_path / "garbage.mha"
    p.write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 10 10 10\nElementType = MET_FLOAT\nElementDataFile = LOCAL\n"
                  + b"\0" * 100)
    cases["garbage"] = p
    a = vol.array.copy()
    a[2, 2, 2] = np.inf
    p = tmp_path / "inf.npz"
    np.savez(p, array=a, spacing=vol.spacing)
    cases["inf"] = p
    p = tmp_path / "4d.npz"
    np.savez(p, array=np.random.rand(4, 5, 6, 7), spacing=np.ones(3))
    cases["4d"] = p
    p = tmp_path / "text.nii"
    p.write_text("not a volume\n")
    cases["not_a_volume"] = p
    p = tmp_path / "empty_dicom_dir"
    p.mkdir()
    cases["empty_dir"] = p
    return cases


def test_cli_length_scale_for_data_in_other_units(tmp_path, capfd):
    """The same Y in units ten times smaller: the paper's lengths prune it all, scaled per voxel they find it."""
    vol, _ = y_shape(noise_sd=8.0)
    small = Volume(vol.array, spacing=vol.spacing * 0.1, origin=vol.origin * 0.1, direction=vol.direction)
    src = tmp_path / "y_small.npz"
    write_volume(small, src)
    assert main(["reconstruct", str(src), "--out", str(tmp_path / "plain"), "--no-mesh", "--device", "cpu"]) == 2
    assert "nothing was segmented" in capfd.readouterr().err and not (tmp_path / "plain").exists()
    for scale in ("voxel", str(0.05 / 0.6)):
        out = tmp_path / f"scaled_{scale}"
        assert main(["reconstruct", str(src), "--out", str(out), "--no-mesh", "--device", "cpu",
                     "--length-scale", scale]) == 0
        g = read_graph(out / "graph.json")
        s = g.summary()
        assert (s["joints"], s["ends"], s["cycles"]) == (1, 3, 0), s
        rep = json.loads((out / "report.json").read_text())
        assert rep["params"]["centerline"]["min_leaf_mm"] == pytest.approx(5.0 * 0.05 / 0.6)
    capfd.readouterr()
    assert main(["reconstruct", str(src), "--out", str(tmp_path / "bad"), "--length-scale", "-1"]) == 2
    assert len(capfd.readouterr().err.strip().splitlines()) == 1


@pytest.mark.parametrize("case", ["truncated", "2d", "nan", "constant", "nothing", "too_short", "missing", "garbage",
                                  "inf", "4d", "not_a_volume", "empty_dir"])
def test_cli_bad_input_is_one_line_no_traceback_no_output(tmp_path, capfd, case):
    src = _bad_inputs(tmp_path)[case]
    out = tmp_path / f"out_{case}"
    code = main(["reconstruct", str(src), "--out", str(out), "--device", "cpu"])
    err = capfd.readouterr().err
    assert code != 0
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("vascsim reconstruct: error:") and "Traceback" not in err
    assert not out.exists()
    assert not any(p.name.startswith(".out_") for p in tmp_path.iterdir())


def test_cli_bad_options(tmp_path, capfd):
    vol, _ = straight_tube(radius=2.0)
    src = tmp_path / "v.npz"
    write_volume(vol, src)
    bad_value = tmp_path / "bad_value.toml"
    bad_value.write_text("[levelset]\ncfl = 2.0\n")
    bad_key = tmp_path / "bad_key.toml"
    bad_key.write_text("[levelset]\nthin_vessel = 3\n")
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[levelset\n")
    for extra in (["--root", "1,2"], ["--root", "a,b,c"], ["--reverse", "x"], ["--levels", "9"],
                  ["--config", str(tmp_path / "none.toml")], ["--device", "tpu"], ["--config", str(bad_value)],
                  ["--config", str(bad_key)], ["--config", str(bad_toml)]):
        code = main(["reconstruct", str(src), "--out", str(tmp_path / "o"), *extra])
        err = capfd.readouterr().err
        assert code == 2 and len(err.strip().splitlines()) == 1, (extra, err)
        assert not (tmp_path / "o").exists()
    code = main(["reconstruct", str(src), "--out", str(tmp_path / "o"), "--no-mesh", "--reverse", "77"])
    assert code == 2 and "77" in capfd.readouterr().err and not (tmp_path / "o").exists()


def test_nothing_segmented_raises_volume_error():
    a = np.zeros((16, 16, 16), np.float32)
    a[8, 8, 8] = 100.0
    with pytest.raises(VolumeError, match="nothing was segmented"):
        reconstruct(Volume(a), FAST)


# ----------------------------------------------------------------------------- real data
def _vtp_surface(path):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(path))
    r.Update()
    poly = r.GetOutput()
    v = vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    f = vtk_to_numpy(poly.GetPolys().GetConnectivityArray()).reshape(-1, 3).astype(np.int64)
    return v, f


def _point_to_surface(points, v, f):
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(np.ascontiguousarray(points, dtype=np.float64),
                                               np.ascontiguousarray(v, dtype=np.float64),
                                               np.ascontiguousarray(f, dtype=np.int64))
    return np.sqrt(d2)


def _sample_nearest(volume, points):
    """Voxel values of ``volume`` at physical ``points`` (nearest voxel; outside = +inf)."""
    zyx = np.rint(volume.physical_to_zyx(points)).astype(int)
    ok = np.all((zyx >= 0) & (zyx < np.array(volume.shape)), axis=1)
    out = np.full(len(points), np.inf)
    out[ok] = volume.array[zyx[ok, 0], zyx[ok, 1], zyx[ok, 2]]
    return out


@pytest.fixture(scope="module")
def aorta(shared_data):
    """Our reconstruction of vmtk's aorta, and vmtk's surface and centerlines in LPS."""
    from recon.graph_io import read_vtp_centerlines
    from recon.volume import read_volume

    d = shared_data / "vmtk-aorta"
    vol = read_volume(d / "aorta.mha")
    res = reconstruct(vol, ReconstructParams(mesh_levels=2, device="cpu"))
    ras_to_lps = np.array([-1.0, -1.0, 1.0])  # data README: xyz_surface = (-x, -y, z) of ITK/LPS
    rv, rf = _vtp_surface(d / "aorta-surface.vtp")
    cl = read_vtp_centerlines(d / "aorta-centerline.vtp")
    ref_cl = np.vstack([b.points for b in cl.branches.values()]) * ras_to_lps
    return vol, res, rv * ras_to_lps, rf, ref_cl


def _surface_figures(verts, faces, rv, rf):
    """Distances between our surface and vmtk's where both exist.

    vmtk segmented the bifurcation region only, cut by two planes across the aorta
    (LPS y); ours goes on above and below and takes side branches vmtk left out. Compare
    3 mm inside vmtk's cut planes; of our surface, the part within 5 mm of vmtk's
    (farther is a vessel vmtk did not segment; its share is reported).
    """
    lo, hi = rv.min(axis=0), rv.max(axis=0)
    ref_in = (rv[:, 1] > lo[1] + 3) & (rv[:, 1] < hi[1] - 3)
    ours_in = (verts[:, 1] > lo[1] + 3) & (verts[:, 1] < hi[1] - 3) & np.all(verts > lo - 5, axis=1) & np.all(
        verts < hi + 5, axis=1)
    d_ref = _point_to_surface(rv[ref_in], verts, faces)
    d_ours = _point_to_surface(verts[ours_in], rv, rf)
    near = d_ours < 5.0
    return {"vmtk_to_ours_mean_mm": float(d_ref.mean()), "vmtk_to_ours_p90_mm": float(np.percentile(d_ref, 90)),
            "ours_to_vmtk_mean_mm": float(d_ours[near].mean()), "ours_beyond_5mm_share": float(1 - near.mean())}


@pytest.mark.slow
def test_vmtk_aorta_isosurface_and_centerlines(aorta):
    from scipy.spatial import cKDTree

    from recon.volume import read_volume

    vol, res, rv, rf, ref_cl = aorta
    vmtk_ls = read_volume(vol.source.replace("aorta.mha", "aorta-final-levelset.mha"))
    voxel = float(vol.spacing[:2].mean())  # in-plane voxel, 0.88 mm (slices are 1.5 mm)
    s0 = _surface_figures(res.isosurface_vertices, res.isosurface_faces, rv, rf)
    ours_cl = np.vstack([b.points for b in res.graph.branches.values()])
    d_ref, _ = cKDTree(ours_cl).query(ref_cl)
    # ours -> vmtk on the paths vmtk extracted: our branches that run mostly inside vmtk's
    # vessel (its level set < 0; side branches vmtk did not segment only start inside it),
    # over vmtk's centerline extent
    main, side_share = [], []
    for b in res.graph.branches.values():
        ins = _sample_nearest(vmtk_ls, b.points) < 0
        if ins.mean() >= 0.5:
            main.append(b.points[ins & (b.points[:, 1] >= ref_cl[:, 1].min()) & (b.points[:, 1] <= ref_cl[:, 1].max())])
        elif ins.any():
            side_share.append(b.id)
    main = np.vstack(main)
    d_ours, _ = cKDTree(ref_cl).query(main)
    cl = {"vmtk_to_ours_mean_mm": float(d_ref.mean()), "vmtk_to_ours_max_mm": float(d_ref.max()),
          "ours_to_vmtk_mean_mm": float(d_ours.mean()), "ours_points_compared": int(len(main)),
          "side_branches_starting_inside_vmtk": side_share}
    print("vmtk aorta S0:", json.dumps(s0), "centerlines:", json.dumps(cl), "graph:", json.dumps(res.graph.summary()))
    assert s0["vmtk_to_ours_mean_mm"] < voxel and s0["ours_to_vmtk_mean_mm"] < voxel
    assert cl["vmtk_to_ours_mean_mm"] < voxel and cl["ours_to_vmtk_mean_mm"] < voxel
    assert cl["vmtk_to_ours_max_mm"] < 3 * voxel  # every vmtk centerline point has ours nearby


def _area_samples(verts, faces, n, seed=0):
    """Points spread uniformly by area over a triangle mesh (the MESH tool's convention)."""
    import trimesh

    return trimesh.sample.sample_surface(trimesh.Trimesh(verts, faces, process=False), n, seed=seed)


@pytest.mark.slow
def test_vmtk_aorta_smooth_surface(aorta):
    """Our smooth L2 against vmtk's surface, both ways, within one voxel.

    Distances are means over points spread by area (a mean over vertices would weigh every
    small branch as much as the aorta: each tube has the same vertices per ring). vmtk
    segmented the aorta and the iliac arteries only; from our side the comparison takes the
    branches that lie on vmtk's centerlines and the joints between them, not the side branches
    vmtk left out (their stumps lie within a few mm of vmtk's wall)."""
    from scipy.spatial import cKDTree

    vol, res, rv, rf, ref_cl = aorta
    voxel = float(vol.spacing[:2].mean())
    surf = res.surface.levels[-1]
    assert res.surface.report["ok"]
    t = res.surface.report["tiling"]
    assert t["clusters_merged"] == 0 and t["swallowed_branches"] == [], t
    tf, fidx = surf.triangulate()
    tree = cKDTree(ref_cl)
    on_vmtk = {b.id for b in res.graph.branches.values()
               if np.median(tree.query(b.points)[0]) < max(float(np.median(b.radii)), 2.0)}
    assert len(on_vmtk) >= 4, on_vmtk  # aorta, both iliacs and beyond
    fb = surf.face_branch[fidx]
    keep = np.array([b < 0 or int(b) in on_vmtk for b in fb])
    lo, hi = rv.min(axis=0), rv.max(axis=0)
    P, _ = _area_samples(surf.vertices, tf[keep], 100_000)
    P = P[(P[:, 1] > lo[1] + 3) & (P[:, 1] < hi[1] - 3)]
    Q, _ = _area_samples(rv, rf, 100_000, seed=1)
    Q = Q[(Q[:, 1] > lo[1] + 3) & (Q[:, 1] < hi[1] - 3)]
    ours_to_vmtk = _point_to_surface(P, rv, rf)
    vmtk_to_ours = _point_to_surface(Q, surf.vertices, tf)
    fig = {"ours_to_vmtk_mean_mm": float(ours_to_vmtk.mean()), "vmtk_to_ours_mean_mm": float(vmtk_to_ours.mean()),
           "ours_to_vmtk_p90_mm": float(np.percentile(ours_to_vmtk, 90)),
           "vmtk_to_ours_p90_mm": float(np.percentile(vmtk_to_ours, 90)), "voxel_mm": voxel}
    print("vmtk aorta L2:", json.dumps(fig))
    assert fig["vmtk_to_ours_mean_mm"] < voxel and fig["ours_to_vmtk_mean_mm"] < voxel, fig


@pytest.mark.slow
def test_vascusynth_found_and_false_positive_length(shared_data):
    from scipy.spatial import cKDTree

    from recon.volume import read_volume

    d = shared_data / "vascusynth-p1"
    vol = read_volume(d / "noise_image_0.nii.gz")
    truth = read_graph(d / "tree.swc")
    h = float(vol.spacing[0])
    # the paper's settings per voxel: its CTA voxels are 0.6 mm, these are 0.04 units
    params = ReconstructParams(mesh_levels=None, device="cpu").scaled_lengths(h / 0.6)
    g = reconstruct(vol, params).graph

    def dense(graph, step):
        pts, rad = [], []
        for b in graph.branches.values():
            for k in range(len(b.points) - 1):
                a, c = b.points[k], b.points[k + 1]
                n = max(1, int(np.ceil(np.linalg.norm(c - a) / step)))
                t = np.arange(n)[:, None] / n
                pts.append(a + (c - a) * t)
                rad.append(b.radii[k] + (b.radii[k + 1] - b.radii[k]) * t[:, 0])
        return np.vstack(pts), np.concatenate(rad)

    (tp, tr), (op, _) = dense(truth, h / 10), dense(g, h / 10)
    d_t, _ = cKDTree(op).query(tp)
    d_o, _ = cKDTree(tp).query(op)
    found = float(np.mean(d_t <= h))  # fraction of true centerline length within one voxel of ours
    false_pos = float(np.mean(d_o > h)) * g.total_length()  # our length farther than one voxel from the truth
    thick = tr >= h  # vessels of radius >= 1 voxel (the thinnest are 0.2 voxel)
    print(f"vascusynth: truth {truth.total_length():.2f}, found {found:.3f} of its length within one voxel "
          f"({np.mean(d_t[thick] <= h):.3f} of vessels with r >= 1 voxel); ours {g.total_length():.2f}, "
          f"false positive {false_pos:.2f} ({false_pos / g.total_length():.3f} of ours)")
    # measured: 0.669 of the length (0.813 for r >= 1 voxel), false positives 0.019 of ours;
    # before the thin-vessel completion of the level set: 0.145 (0.587), 0.013
    assert found > 0.6
    assert np.mean(d_t[thick] <= h) > 0.75
    assert false_pos / g.total_length() < 0.05


def test_phantom_thin_tubes_are_found():
    """The built-in phantom (pose 0, walls stripped): its four 0.78 mm tubes (1.3 voxels) are found.

    Measured: 0.86 / 0.72 / 0.89 / 0.89 of their length within 0.6 mm (0.99 / 0.48 / 1.00 / 0.89 before the
    level set kept its initial topology; the level set alone:
    0.00 / 0.00 / 0.06 / 0.00); false-positive length 0.005 of ours.
    """
    from scipy.spatial import cKDTree

    from recon.phantom import simulate_scan, strip_walls

    scan = simulate_scan(0, seed=0)
    g = reconstruct(strip_walls(scan), FAST).graph

    def dense(branches, step=0.1):
        out = []
        for b in branches:
            for a, c in zip(b.points[:-1], b.points[1:]):
                n = max(1, int(np.ceil(np.linalg.norm(c - a) / step)))
                out.append(a + (c - a) * (np.arange(n)[:, None] / n))
        return np.vstack(out)

    ours = dense(g.branches.values())
    tree = cKDTree(ours)
    thin = [b for b in scan.graph.branches.values() if b.radii.mean() < 0.8]
    assert len(thin) == 4
    found = [float(np.mean(tree.query(dense([b]))[0] <= 0.6)) for b in thin]
    assert np.mean(found) > 0.7 and min(found) > 0.3, found
    d_o, _ = cKDTree(dense(scan.graph.branches.values())).query(ours)
    assert np.mean(d_o > 1.25) < 0.03
