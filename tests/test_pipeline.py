"""The pipeline in memory (vascsim.scene_from_graph / scene_from_scan / navigate): a real MuJoCo
model compiled from its MjSpec, a real Warp query, nothing written until save."""

import os
import subprocess
import sys

import numpy as np
import pytest
from _scene_graphs import y_bifurcation

import vascsim
from recon.errors import InputError


@pytest.fixture(scope="module")
def yscene():
    return vascsim.scene_from_graph(y_bifurcation(), wire="0.035", name="y")


def test_import_is_light():
    code = ("import sys, vascsim; heavy = [m for m in ('warp', 'mujoco', 'pxr', 'vtk') if m in sys.modules]; "
            "assert not heavy, heavy; print(vascsim.scene_from_graph.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "vascsim.pipeline"
    with pytest.raises(AttributeError):
        vascsim.no_such_name  # noqa: B018


def test_scene_from_graph_is_in_memory(yscene, tmp_path, monkeypatch):
    import mujoco

    s = yscene
    assert s.path is None and s.built.name == "y" and s.spec.modelname == "vascsim_y"
    assert isinstance(s.model, mujoco.MjModel) and s.model.ngeom > 50
    # the surface mesh travels in the spec's assets: the model has it without a file
    mid = mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_MESH, "vessel_surface")
    assert mid >= 0 and s.model.mesh_vertnum[mid] == len(s.built.vertices)
    assert s.report["push"]["inside"] and s.report["push"]["stable"]
    # the query answers -radius on the trunk's axis (the Y's trunk: radius 2 mm along +z)
    r = s.query.query(np.array([[0.0, 0.0, 15.0]]))
    assert r.distance[0] == pytest.approx(-2.0, abs=0.05)
    assert len(s.mesh.levels) == 3 and s.mesh.levels[-1].to_trimesh().is_watertight
    # building writes nothing, anywhere
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    vascsim.scene_from_graph(y_bifurcation(), wire="0.035")
    assert list(tmp_path.iterdir()) == []


def test_save_writes_the_scene_folder_and_loads_back_equal(yscene, tmp_path):
    import mujoco

    from scenes.mjcf import compare_models

    rep = yscene.save(tmp_path / "scene", formats=("mjcf", "usd"))
    names = {p.name for p in (tmp_path / "scene").iterdir()}
    assert {"scene.xml", "scene.mjb", "scene.usda", "vessel.npz", "graph.json", "scene_report.json"} <= names
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    assert rep["mjcf"]["roundtrip_differences"] == [] and rep["usd"]["validation_error_count"] == 0
    loaded = vascsim.load_scene(tmp_path / "scene")
    assert compare_models(yscene.model, loaded.model, rtol=1e-5, atol=2e-6) == []
    assert loaded.inlet_node == yscene.inlet_node
    with pytest.raises(InputError, match="not empty"):
        yscene.save(tmp_path / "scene")
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "scene" / "scene.xml"))
    assert m.ngeom == yscene.model.ngeom


def test_navigate_in_memory_and_from_the_folder(yscene, tmp_path):
    run = vascsim.navigate(yscene, steps=400)
    assert run.summary["steps"] >= 1 and not run.summary["escaped"]
    yscene.save(tmp_path / "scene", formats=("mjcf",))
    run2 = vascsim.navigate(vascsim.load_scene(tmp_path / "scene"), steps=400)
    # the same wire, pushed the same way: the folder's model differs only by the XML's rounding
    a, b = np.asarray(run.summary["tip_final_mm"]), np.asarray(run2.summary["tip_final_mm"])
    assert np.linalg.norm(a - b) < 0.5, (a, b)
    out = vascsim.save_run(run, tmp_path / "run")
    assert {"summary.json", "contacts.npz"} <= {p.name for p in out.iterdir()}


def test_scene_from_scan_with_a_seed(tmp_path):
    from _vessel_volumes import y_shape

    vol, tubes = y_shape(noise_sd=8.0)
    trunk = tubes[0][0]
    seed = 0.5 * (trunk[0] + trunk[1])       # on the trunk's axis (physical mm)
    seed[0] = 10.0
    s = vascsim.scene_from_scan(vol, wire="0.035", levels=2, seeds=[seed])
    assert s.reconstruction is not None and len(s.graph.branches) >= 3
    assert s.report["push"]["stable"]
    assert s.model.ngeom > 50 and s.query is not None


def test_bad_inputs_are_one_line():
    with pytest.raises(InputError, match="expected a VascularGraph or a path"):
        vascsim.scene_from_graph(42)
    with pytest.raises(InputError, match="length_scale"):
        from recon.volume import Volume

        vol = Volume(np.zeros((4, 4, 4), np.float32), spacing=(1, 1, 1))
        from vascsim.pipeline import reconstruct_params_for

        reconstruct_params_for(vol, length_scale="wide")
    assert os.environ.get("MUJOCO_GL") == "egl" or os.environ.get("MUJOCO_GL")


def test_a_runs_last_frame_is_a_lit_picture(yscene, tmp_path):
    """The benchmark's failure pictures: VTK offscreen, the vessel around the wire, the wire and
    the route as tubes (this machine renders with EGL)."""
    from PIL import Image

    from vascsim._pictures import render_frame_png, tube_mesh

    run = vascsim.navigate(yscene, steps=300)
    out = render_frame_png(run, tmp_path / "frame.png", title="Y")
    im = np.asarray(Image.open(out).convert("RGB"), float)
    assert im.shape == (600, 1200, 3) and (im.std(axis=(0, 1)) > 10).all()
    V, F = tube_mesh(np.linspace([0, 0, 0], [10, 0, 0], 5), 1.0, sides=8)
    assert len(V) == 5 * 8 + 2 and F.max() < len(V)
    assert np.allclose(np.linalg.norm(V[:40, 1:], axis=1), 1.0)       # on the tube's radius
