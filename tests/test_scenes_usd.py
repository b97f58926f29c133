"""USD scenes: stage metadata, surface variants, curves, capsule proxies, physics, round trips, validation."""

import numpy as np
import pytest

from recon.mesh import mesh_graph
from scenes.build import SceneParams, build_scene
from scenes.usd import stage_digest, validate_stage

from _scene_graphs import loop


@pytest.fixture(scope="module")
def loop_scene(tmp_path_factory):
    g = loop()
    surface = mesh_graph(g, levels=2)
    out = tmp_path_factory.mktemp("loop_usd")
    rep = build_scene(g, surface, out, formats=("usd", "usdc", "usdz"), wire="0.014",
                      params=SceneParams(push_steps=10))
    return g, surface, out, rep


def test_stage_metadata_and_surface_variants(loop_scene):
    from pxr import Usd, UsdGeom, UsdPhysics

    g, surface, out, rep = loop_scene
    st = Usd.Stage.Open(str(out / "scene.usda"))
    assert UsdGeom.GetStageUpAxis(st) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(st) == 1.0
    assert UsdPhysics.GetStageKilogramsPerUnit(st) == 1.0
    assert st.GetDefaultPrim().GetPath() == "/World"
    mesh = UsdGeom.Mesh(st.GetPrimAtPath("/World/Vessel/Surface"))
    vs = mesh.GetPrim().GetVariantSets().GetVariantSet("refinement")
    assert vs.GetVariantNames() == ["L1", "L2", "limit"] or sorted(vs.GetVariantNames()) == ["L1", "L2", "limit"]
    assert vs.GetVariantSelection() == "limit"
    L0 = surface.levels[0]
    assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.catmullClark
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexCountsAttr().Get()), L0.counts)
    np.testing.assert_array_equal(np.asarray(mesh.GetFaceVertexIndicesAttr().Get()), L0.indices)
    np.testing.assert_allclose(np.asarray(mesh.GetPointsAttr().Get()), L0.vertices * 1e-3, rtol=1e-6, atol=1e-9)
    for k in (1, 2):
        vs.SetVariantSelection(f"L{k}")
        assert mesh.GetSubdivisionSchemeAttr().Get() == UsdGeom.Tokens.none
        assert len(mesh.GetFaceVertexCountsAttr().Get()) == surface.levels[k].n_faces
        fb = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("vascsim:faceBranch").Get()
        np.testing.assert_array_equal(np.asarray(fb), surface.levels[k].face_branch)


def test_curves_and_proxies_carry_the_graph(loop_scene):
    from pxr import Usd, UsdGeom, UsdPhysics

    g, surface, out, rep = loop_scene
    st = Usd.Stage.Open(str(out / "scene.usdc"))
    for bid, b in g.branches.items():
        c = UsdGeom.BasisCurves(st.GetPrimAtPath(f"/World/Vessel/Centerlines/branch_{bid}"))
        np.testing.assert_allclose(np.asarray(c.GetWidthsAttr().Get()), 2 * b.radii * 1e-3, rtol=1e-6)
        np.testing.assert_allclose(np.asarray(c.GetPointsAttr().Get()), b.points * 1e-3, rtol=1e-6, atol=1e-9)
        assert c.GetPrim().GetAttribute("vascsim:source").Get() == b.source
    npz = np.load(out / "vessel.npz")
    lumen = [p for p in st.GetPrimAtPath("/World/Vessel/Lumen").GetChildren()]
    walls = [p for p in st.GetPrimAtPath("/World/Vessel/Walls").GetChildren()]
    assert len(lumen) == len(npz["lumen_p0"]) and len(walls) == rep["walls"]["count"]
    for p in lumen[:20]:
        cap = UsdGeom.Capsule(p)
        assert cap.GetPurposeAttr().Get() == UsdGeom.Tokens.guide
        assert not p.HasAPI(UsdPhysics.CollisionAPI)
        b, s = p.GetAttribute("vascsim:branch").Get(), p.GetAttribute("vascsim:segment").Get()
        j = np.nonzero((npz["lumen_branch"] == b) & (npz["lumen_segment"] == s))[0][0]
        mid = UsdGeom.Xformable(p).ComputeLocalToWorldTransform(Usd.TimeCode.Default()).ExtractTranslation()
        np.testing.assert_allclose(np.array(mid), 0.5 * (npz["lumen_p0"][j] + npz["lumen_p1"][j]) * 1e-3, atol=1e-9)
        assert cap.GetHeightAttr().Get() == pytest.approx(np.linalg.norm(npz["lumen_p1"][j] - npz["lumen_p0"][j]) * 1e-3)
    assert all(p.HasAPI(UsdPhysics.CollisionAPI) for p in walls)
    # the guidewire: one rigid body per segment plus the carriage, joints between them
    w = rep["wire"]
    bodies = [p for p in st.GetPrimAtPath("/World/Guidewire").GetChildren() if p.HasAPI(UsdPhysics.RigidBodyAPI)]
    assert len(bodies) == w["segments"] + 1
    joints = list(st.GetPrimAtPath("/World/Guidewire/joints").GetChildren())
    assert len(joints) == w["segments"] + 1          # push, spin and one bend per segment boundary
    bend = UsdPhysics.DriveAPI(st.GetPrimAtPath("/World/Guidewire/joints/bend_1"), "rotX")
    assert bend.GetStiffnessAttr().Get() == pytest.approx(w["joint_stiffness_shaft_nm_per_rad"] * np.pi / 180)
    # physics materials: the shaft's friction on the shaft, the hydrophilic tip's (0) on the tip
    from pxr import UsdShade

    n, nt = w["segments"], w["tip_segments"]
    for i, mu in ((0, w["friction"]), (n - nt - 1, w["friction"]), (n - nt, 0.0), (n - 1, 0.0)):
        geom = st.GetPrimAtPath(f"/World/Guidewire/seg_{i}/geom")
        mat, _ = UsdShade.MaterialBindingAPI(geom).ComputeBoundMaterial("physics")
        assert UsdPhysics.MaterialAPI(mat.GetPrim()).GetDynamicFrictionAttr().Get() == pytest.approx(mu)


def test_formats_reopen_with_the_same_content_and_validate(loop_scene):
    from pxr import Usd

    _, _, out, rep = loop_scene
    assert rep["usd"]["validation_error_count"] == 0
    stages = {ext: Usd.Stage.Open(str(out / f"scene.{ext}")) for ext in ("usda", "usdc", "usdz")}
    ref = stage_digest(stages["usda"])
    assert len(ref) > 100
    for ext in ("usdc", "usdz"):
        assert stage_digest(stages[ext]) == ref
    for st in stages.values():
        assert validate_stage(st) == []


def test_validation_is_not_vacuous():
    """A stage that breaks a UsdPhysics rule is reported."""
    from pxr import Usd, UsdGeom, UsdPhysics

    st = Usd.Stage.CreateInMemory()
    UsdGeom.Xform.Define(st, "/World")
    st.SetDefaultPrim(st.GetPrimAtPath("/World"))
    j = UsdPhysics.RevoluteJoint.Define(st, "/World/j")
    j.CreateBody0Rel().SetTargets(["/World/missing_a"])
    j.CreateBody1Rel().SetTargets(["/World/missing_b"])
    assert validate_stage(st) != []
