"""``vascsim scene``: the scene-directory contract, mesh-folder and graph-file inputs, errors, real data."""

import json

import mujoco
import numpy as np
import pytest

from recon.graph_io import read_graph, write_graph
from vascsim.cli import main

from _scene_graphs import y_bifurcation

CONTRACT = {"lumen_p0": (2, "f"), "lumen_p1": (2, "f"), "lumen_r0": (1, "f"), "lumen_r1": (1, "f"),
            "lumen_branch": (1, "i"), "lumen_segment": (1, "i"), "lumen_s0": (1, "f"), "lumen_s1": (1, "f"),
            "surface_vertices": (2, "f"), "surface_faces": (2, "i"), "surface_face_branch": (1, "i")}


def _check_scene_dir(out, graph):
    for f in ("scene.xml", "scene.usda", "scene_report.json", "graph.json", "vessel.npz", "assets/vessel_surface.obj"):
        assert (out / f).is_file(), f
    npz = np.load(out / "vessel.npz")
    assert set(npz.files) == set(CONTRACT)
    n = len(npz["lumen_p0"])
    for k, (ndim, kind) in CONTRACT.items():
        assert npz[k].ndim == ndim and npz[k].dtype.kind == kind, k
        if k.startswith("lumen"):
            assert len(npz[k]) == n
    assert npz["lumen_p0"].shape[1] == 3 and npz["surface_faces"].shape[1] == 3
    assert len(npz["surface_face_branch"]) == len(npz["surface_faces"])
    assert npz["surface_faces"].max() < len(npz["surface_vertices"])
    assert set(np.unique(npz["lumen_branch"])) == set(graph.branches)
    # triangulated final level, outward: positive enclosed volume
    V, F = npz["surface_vertices"], npz["surface_faces"]
    vol = np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6
    assert vol > 0
    rep = json.loads((out / "scene_report.json").read_text())
    for key in ("lumen", "walls", "mjcf", "push", "usd", "seconds", "wire", "options"):
        assert key in rep, key
    assert rep["lumen"]["count"] == n
    assert rep["usd"]["validation_error_count"] == 0
    assert rep["walls"]["gap_below_instrument"]
    m = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    assert m.nu == 2 and m.opt.timestep == pytest.approx(1e-3)
    assert read_graph(out / "graph.json").summary() == graph.summary()
    return rep


def test_scene_from_a_graph_file(tmp_path, capsys):
    g = y_bifurcation()
    write_graph(g, tmp_path / "y.json")
    out = tmp_path / "scene"
    assert main(["scene", str(tmp_path / "y.json"), "--out", str(out), "--formats", "mjcf,usd,png", "--wire", "0.018"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["push_inside"] and summary["usd_validation_errors"] == 0
    rep = _check_scene_dir(out, g)
    assert rep["wire"]["name"] == "0.018"
    assert (out / "scene.png").stat().st_size > 10_000
    # an existing folder is refused without --force, replaced with it
    assert main(["scene", str(tmp_path / "y.json"), "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err


def test_scene_from_a_mesh_folder(tmp_path, capsys):
    g = y_bifurcation()
    write_graph(g, tmp_path / "y.json")
    assert main(["mesh", str(tmp_path / "y.json"), "--out", str(tmp_path / "mesh"), "--no-picture"]) == 0
    out = tmp_path / "scene"
    assert main(["scene", str(tmp_path / "mesh"), "--out", str(out), "--formats", "mjcf,usd,usdz",
                 "--wire", "0.014"]) == 0
    rep = _check_scene_dir(out, read_graph(tmp_path / "mesh" / "graph.json"))
    assert "matches" in rep["input"]["note"]
    assert (out / "scene.usdz").is_file()


@pytest.mark.parametrize("argv,msg", [
    (["--formats", "mjcf,obj"], "--formats"),
    (["--wire", "0.021"], "wire preset"),
    (["--inlet", "99"], "inlet_node"),
])
def test_bad_arguments_give_one_line_errors(tmp_path, capsys, argv, msg):
    g = y_bifurcation()
    write_graph(g, tmp_path / "y.json")
    rc = main(["scene", str(tmp_path / "y.json"), "--out", str(tmp_path / "o"), "--formats", "mjcf"] + argv
              if "--formats" not in argv else ["scene", str(tmp_path / "y.json"), "--out", str(tmp_path / "o")] + argv)
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and msg in err[0]
    assert not (tmp_path / "o").exists()


def test_a_wire_wider_than_the_inlet_is_a_units_error(tmp_path, capsys):
    """The Y's SWC read as micrometres: the 0.035" wire cannot enter a 2 um inlet, which is what
    a graph in the wrong unit looks like. One line naming the wire, the inlet and units."""
    g = y_bifurcation()
    write_graph(g, tmp_path / "y.swc")
    rc = main(["scene", str(tmp_path / "y.swc"), "--out", str(tmp_path / "o"), "--formats", "mjcf", "--units", "um"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "wire 0.035" in err[0] and "inlet" in err[0] and "millimetres" in err[0]
    assert not (tmp_path / "o").exists()
    # without a wire the same vessel builds
    assert main(["scene", str(tmp_path / "y.swc"), "--out", str(tmp_path / "o"), "--formats", "mjcf",
                 "--units", "um", "--wire", "none"]) == 0
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "o" / "scene.xml"))
    assert m.ngeom > 100
    # named after the folder, not after the staging folder it was written in
    assert '<mujoco model="vascsim_o">' in (tmp_path / "o" / "scene.xml").read_text()[:200]


def test_vascusynth_reconstruction_at_voxel_scale_builds_a_scene(shared_data, tmp_path, capsys):
    """VascuSynth's noisy tree (0.04 voxels, not millimetres) reconstructed at voxel scale:
    vessels of 0.01-0.1 'mm', wall pieces down to 1e-8 m, which MuJoCo refuses as capsules
    ("fromto points too close"); the scene builds, and a wire wider than its inlet is refused."""
    vol = shared_data / "vascusynth-p1" / "noise_image_0.nii.gz"
    rec = tmp_path / "rec"
    assert main(["reconstruct", str(vol), "--out", str(rec), "--length-scale", "voxel", "--levels", "1",
                 "--no-picture"]) == 0
    assert main(["scene", str(rec), "--out", str(tmp_path / "s"), "--formats", "mjcf", "--wire", "none"]) == 0
    rep = json.loads((tmp_path / "s" / "scene_report.json").read_text())
    assert rep["walls"]["count"] > 1000 and rep["walls"]["gap_below_instrument"]
    capsys.readouterr()
    assert main(["scene", str(rec), "--out", str(tmp_path / "w"), "--formats", "mjcf", "--wire", "0.014"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "does not fit the inlet" in err[0]


def test_vmtk_aorta_scene_loads(shared_data, tmp_path):
    out = tmp_path / "aorta"
    assert main(["scene", str(shared_data / "vmtk-aorta" / "aorta-centerline.vtp"), "--out", str(out),
                 "--formats", "mjcf,usd"]) == 0
    rep = _check_scene_dir(out, read_graph(out / "graph.json"))
    assert rep["push"]["inside"]
    assert rep["ends"] and len(rep["ends"]) == 3


@pytest.mark.slow
def test_brava_whole_brain_scene_loads(shared_data, tmp_path):
    out = tmp_path / "brava"
    assert main(["scene", str(shared_data / "brava" / "P1_whole_brain_BraVa.swc"), "--out", str(out),
                 "--formats", "mjcf,usd", "--wire", "0.014"]) == 0
    rep = _check_scene_dir(out, read_graph(out / "graph.json"))
    assert rep["walls"]["count"] > 50_000
    assert rep["push"]["stable"]
