"""Robustness of ``vascsim reconstruct``: mesh failures keep the work, length scaling reaches the
mesher, config types are checked up front, implausible results warn, a bad --out is refused early."""

import importlib
import json
import time
from dataclasses import replace

import numpy as np
import pytest
from _vessel_volumes import y_shape

from recon.errors import InputError, MeshError
from recon.graph import VascularGraph
from recon.graph_io import read_graph
from recon.mesh import MeshParams, mesh_graph
from recon.reconstruct import ReconstructParams
from recon.volume import Volume, write_volume
from vascsim.cli import main

rr = importlib.import_module("recon.reconstruct")  # the module (recon.reconstruct is also the function)


@pytest.fixture(scope="module")
def y_npz(tmp_path_factory):
    vol, _ = y_shape(noise_sd=8.0)
    src = tmp_path_factory.mktemp("vol") / "y.npz"
    write_volume(vol, src)
    return src


# ----------------------------------------------------------------------------- D3: mesh lengths, order
def test_length_scale_scales_the_mesh_lengths():
    p = ReconstructParams.from_dict({"mesh": {"sections": {"beta_mm": 2.0}, "tiling": {"max_bend_deg": 40.0}}})
    s = p.scaled_lengths(0.1)
    mp = MeshParams.from_dict(s.mesh)
    assert mp.tiling.sections.beta_mm == pytest.approx(0.2)          # the file's value, scaled
    assert mp.tiling.sections.min_spacing_mm == pytest.approx(0.005)  # the default, scaled
    assert mp.tiling.sections.alpha == 1.0 and mp.tiling.max_bend_deg == 40.0  # not lengths
    d = MeshParams.from_dict(ReconstructParams().scaled_lengths(0.5).mesh).tiling.sections
    assert (d.beta_mm, d.min_spacing_mm) == pytest.approx((2.0, 0.025))


def _y_graph(order):
    g = VascularGraph()
    for n, p in enumerate([(0, 0, 0), (0, 0, 10), (4, 0, 18), (-4, 0, 18)]):
        g.add_node(p, node_id=n)
    spec = {0: (0, 1, 1.5), 1: (1, 2, 1.0), 2: (1, 3, 1.0)}
    for b in order:
        s, t, r = spec[b]
        pts = np.linspace(g.nodes[s], g.nodes[t], 12)
        g.add_branch(s, t, pts, np.full(12, r), branch_id=b)
    return g


def test_mesh_does_not_depend_on_branch_insertion_order():
    """A reconstructed graph's branches are in orientation order, graph.json's by id: the same surface."""
    a = mesh_graph(_y_graph([0, 1, 2]), levels=0).levels[0]
    b = mesh_graph(_y_graph([2, 0, 1]), levels=0).levels[0]
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.indices, b.indices)


def test_tiny_unit_volume_meshes_with_length_scale_voxel(tmp_path):
    """The Y in a unit 25 times smaller (VascuSynth-like 0.02 voxels): graph and surface."""
    vol, _ = y_shape(noise_sd=8.0)
    f = 0.04
    small = Volume(vol.array, spacing=vol.spacing * f, origin=vol.origin * f, direction=vol.direction)
    src = tmp_path / "small.npz"
    write_volume(small, src)
    out = tmp_path / "out"
    assert main(["reconstruct", str(src), "--out", str(out), "--length-scale", "voxel", "--levels", "1",
                 "--device", "cpu", "--no-picture"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["stages"]["mesh"]["ok"] is True
    sec = rep["params"]["mesh"]["sections"]
    k = float(min(small.spacing)) / 0.6
    assert sec["beta_mm"] == pytest.approx(4.0 * k) and sec["min_spacing_mm"] == pytest.approx(0.05 * k)
    assert (out / "surface_L1.obj").is_file()


def test_mesh_failure_keeps_the_graph_and_exits_1(tmp_path, y_npz, monkeypatch, capfd):
    def failing_mesh(graph, **kw):
        raise MeshError("the surface failed its checks: genus " + str([0] * 500))

    monkeypatch.setattr("recon.mesh.mesh_graph", failing_mesh)
    out = tmp_path / "out"
    assert main(["reconstruct", str(y_npz), "--out", str(out), "--device", "cpu", "--no-picture"]) == 1
    err = capfd.readouterr().err.strip().splitlines()
    err = [e for e in err if e.startswith("vascsim reconstruct:")]
    assert len(err) == 1 and "internal error" in err[0] and "mesh stage failed" in err[0], err
    assert len(err[0]) < 700
    assert sorted(p.name for p in out.iterdir()) == ["graph.json", "isosurface.stl", "report.json"]
    rep = json.loads((out / "report.json").read_text())
    assert rep["stages"]["mesh"]["ok"] is False and "genus" in rep["mesh_error"]
    assert read_graph(out / "graph.json").branches
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


def test_mesh_error_message_truncates_long_lists():
    from recon.mesh import _short_list

    assert _short_list(list(range(3))) == "[0, 1, 2]"
    s = _short_list([0] * 200)
    assert s.endswith("... (200 in all)]") and len(s) < 60


@pytest.mark.slow
def test_vascusynth_reconstructs_with_a_surface(shared_data, tmp_path):
    src = shared_data / "vascusynth-p1" / "original_image.nii.gz"
    out = tmp_path / "vs"
    assert main(["reconstruct", str(src), "--out", str(out), "--length-scale", "voxel", "--levels", "1",
                 "--no-picture"]) == 0
    rep = json.loads((out / "mesh_report.json").read_text())
    assert rep["ok"] and rep["genus_matches_graph"]


# ----------------------------------------------------------------------------- D5: config types
@pytest.mark.parametrize("d, words", [
    ({"levelset": {"iterations": "many"}}, ["iterations", "integer"]),
    ({"levelset": {"iterations": True}}, ["iterations", "integer"]),
    ({"levelset": {"vessel_mean": float("nan")}}, ["vessel_mean", "finite number"]),
    ({"levelset": {"vessel_mean": "high"}}, ["vessel_mean", "finite number"]),
    ({"enhance": {"sd_mm": float("inf")}}, ["sd_mm", "finite number"]),
    ({"enhance": {"sd_mm": False}}, ["sd_mm", "finite number"]),
    ({"clean": {"enabled": 1}}, ["enabled", "true or false"]),
    ({"mesh_levels": True}, ["mesh_levels", "integer"]),
    ({"root_mm": ["a", 0, 0]}, ["root_mm", "three finite"]),
    ({"reverse": ["x"]}, ["reverse", "integers"]),
    ({"device": 3}, ["device", "string"]),
    ({"mesh": {"tiling": {"bogus": 1}}}, ["bogus"]),
    ({"mesh": {"sections": {"beta_mm": "big"}}}, ["beta_mm", "finite number"]),
    ({"mesh": {"tiling": {"round_caps": "yes"}}}, ["round_caps", "true or false"]),
    ({"mesh": 3}, ["mesh"]),
])
def test_config_types_are_refused_with_the_key(d, words):
    with pytest.raises(InputError) as e:
        ReconstructParams.from_dict(d)
    msg = str(e.value)
    assert "\n" not in msg and all(w in msg for w in words), msg


def test_config_accepts_integers_for_floats_and_integral_floats_for_integers():
    p = ReconstructParams.from_dict({"levelset": {"vessel_mean": 300, "iterations": 50.0}, "mesh_levels": 1})
    assert p.levelset.vessel_mean == 300.0 and p.levelset.iterations == 50 and isinstance(p.levelset.iterations, int)


def test_cli_bad_config_fails_before_reading_the_volume(tmp_path, capfd, monkeypatch):
    monkeypatch.setattr("recon.volume.read_volume", lambda *a, **k: pytest.fail("volume read"))
    for text, key in (("mesh_levels = true\n", "mesh_levels"), ("[mesh.tiling]\nbogus = 1\n", "bogus"),
                      ('[levelset]\niterations = "many"\n', "iterations")):
        cfg = tmp_path / "c.toml"
        cfg.write_text(text)
        t0 = time.perf_counter()
        assert main(["reconstruct", str(tmp_path / "missing.nii"), "--out", str(tmp_path / "o"),
                     "--config", str(cfg)]) == 2
        err = capfd.readouterr().err.strip()
        assert "\n" not in err and key in err and "internal" not in err, err
        assert time.perf_counter() - t0 < 5.0 and not (tmp_path / "o").exists()


# ----------------------------------------------------------------------------- D8: warnings
def _report(converged=True, inside=10, voxels=1000, cycles=0, branches=10):
    return {"stages": {"levelset": {"converged": converged, "iterations": 1000}},
            "counts": {"inside_voxels": inside, "voxels": voxels},
            "graph": {"cycles": cycles, "branches": branches}}


def test_plausibility_warnings():
    assert rr._plausibility_warnings(_report()) == []
    w = rr._plausibility_warnings(_report(converged=False))
    assert len(w) == 1 and "did not converge" in w[0] and "1000" in w[0]
    w = rr._plausibility_warnings(_report(inside=980, voxels=1000))
    assert len(w) == 1 and "98.0 %" in w[0] and "crop" in w[0]
    assert rr._plausibility_warnings(_report(cycles=10, branches=20)) == []
    w = rr._plausibility_warnings(_report(cycles=120, branches=500))
    assert len(w) == 1 and "120" in w[0] and "500" in w[0]


def test_cli_prints_the_warnings_and_keeps_the_exit_code(tmp_path, y_npz, monkeypatch, capfd):
    monkeypatch.setattr(rr, "_plausibility_warnings", lambda rep: ["first thing", "second thing"])
    out = tmp_path / "out"
    assert main(["reconstruct", str(y_npz), "--out", str(out), "--no-mesh", "--device", "cpu"]) == 0
    err = capfd.readouterr().err.splitlines()
    assert "vascsim reconstruct: warning: first thing" in err
    assert "vascsim reconstruct: warning: second thing" in err
    assert json.loads((out / "report.json").read_text())["warnings"] == ["first thing", "second thing"]


def test_report_has_a_warnings_list(y_npz):
    from recon.volume import read_volume

    p = ReconstructParams.from_dict({"levelset": {"iterations": 1}, "mesh_levels": 1, "device": "cpu"})
    res = rr.reconstruct(read_volume(y_npz), replace(p, mesh_levels=None))
    assert any("did not converge" in w for w in res.report["warnings"]), res.report["warnings"]


# ----------------------------------------------------------------------------- D10: --out checked first
def test_out_under_a_file_is_refused_before_the_volume_is_read(tmp_path, y_npz, monkeypatch, capfd):
    monkeypatch.setattr("recon.volume.read_volume", lambda *a, **k: pytest.fail("volume read"))
    monkeypatch.setattr(rr, "reconstruct", lambda *a, **k: pytest.fail("reconstructed"))
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["reconstruct", str(y_npz), "--out", str(f / "sub")]) == 2
    err = capfd.readouterr().err.strip()
    assert "\n" not in err and "--out" in err and "is a file" in err, err


def test_root_outside_the_scan_is_refused_before_any_work():
    """A --root far outside the scanned box stops at once (not after the level set), and a
    point in RAS (x, y negated, as 3D Slicer shows it) gets the LPS point to type instead."""
    from recon.reconstruct import ReconstructParams, reconstruct
    from recon.volume import Volume

    rng = np.random.default_rng(0)
    # LPS box x -100..-70, y -50..-20, z 0..29 (direction flips x and y, as the vmtk aorta's)
    vol = Volume(rng.normal(100, 10, (30, 31, 31)).astype(np.float32), spacing=(1, 1, 1),
                 origin=(-70.0, -20.0, 0.0), direction=np.diag([-1.0, -1.0, 1.0]))
    t0 = time.perf_counter()
    with pytest.raises(InputError) as e:
        reconstruct(vol, replace(ReconstructParams(), root_mm=(85.0, 35.0, 10.0)))
    msg = str(e.value)
    assert "outside the scanned volume" in msg and "--root=-85,-35,10" in msg and "\n" not in msg
    with pytest.raises(InputError, match="outside the scanned volume") as e:
        reconstruct(vol, replace(ReconstructParams(), root_mm=(1000.0, 0.0, 0.0)))
    assert "RAS" not in str(e.value)
    assert time.perf_counter() - t0 < 5.0
    # within the margin of the box (an inlet at its border) is not refused here
    from recon.reconstruct import _check_root_in_volume

    _check_root_in_volume(vol, (-85.0, -35.0, -15.0))
