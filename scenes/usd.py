"""USD scene (one stage, metres, Z up, kg) written with usd-core's ``pxr`` API.

Stage layout (``defaultPrim`` = ``/World``)::

    /World                         Xform
      PhysicsScene                 UsdPhysics.Scene (gravity)
      Looks/WallPhysics            physics material of the walls (friction)
      Looks/WirePhysics,           physics materials of the guidewire's shaft and soft tip (the
            WireTipPhysics         presets' hydrophilic tips: friction 0), bound to its capsules
      Vessel                       Xform, vascsim:* graph summary
        Surface                    Mesh; variant set "refinement": "limit" = the quad base mesh
                                   with subdivisionScheme catmullClark (viewers draw the limit
                                   surface), "L1".."Lk" = the polygonal refined levels
                                   (subdivisionScheme none); primvars:vascsim:faceBranch
        Centerlines/branch_<id>    BasisCurves (linear), widths = 2 r, vascsim:branch/source/target
        Lumen/lumen_b<b>_s<s>      Capsule (purpose guide), vascsim:branch/segment/s0/s1/r0/r1
        Walls/wall_...             Capsule + UsdPhysics.CollisionAPI (static colliders)
        Sheath/sheath_r<k>         Capsule + CollisionAPI (introducer sheath before the inlet)
        Sites/inlet, end_<node>    Xform, vascsim:node/branch/role
      Guidewire                    Xform + UsdPhysics.ArticulationRootAPI
        carriage                   rigid body moved by a prismatic joint (linear drive: push)
        seg_<i>                    rigid bodies (MassAPI) with a Capsule collider (geom)
        joints/push                PrismaticJoint world -> carriage (axis Z of the inlet frame)
        joints/spin                RevoluteJoint carriage -> seg_0 (angular drive: rotation)
        joints/bend_<i>            D6 joints seg_<i-1> -> seg_<i>: translations and twist locked,
                                   rotX/rotY angular drives = the bending springs (stiffness and
                                   damping per degree, the shaped tip in targetPosition)

Lumen proxies are capsules of the mean radius of their round cone (USD has no round cone); both
radii are in ``vascsim:r0``/``vascsim:r1``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from recon.units import M_PER_MM

from ._geometry import quat_z_to
from .proxies import DOME_SOURCE, DOME_TARGET, PATCH, RING

__all__ = ["build_stage", "write_stage", "validate_stage", "stage_digest"]


def _vec3f_array(a):
    from pxr import Vt

    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(np.asarray(a, np.float32).reshape(-1, 3)))


def _int_array(a):
    from pxr import Vt

    return Vt.IntArray.FromNumpy(np.ascontiguousarray(np.asarray(a, np.int32).reshape(-1)))


def _fits_int32(a) -> bool:
    a = np.asarray(a, np.int64).reshape(-1)
    return a.size == 0 or bool(a.min() >= -2**31 and a.max() < 2**31)


def _id_type(wide: bool):
    """The type of id attributes (node, branch): ``Int``, or ``Int64`` for a stage whose ids do not
    all fit 32 bits (SWC sample ids may not); one type per stage, so readers see one schema."""
    from pxr import Sdf

    return Sdf.ValueTypeNames.Int64 if wide else Sdf.ValueTypeNames.Int


def _id_array(a, wide: bool):
    """Ids as ``(Vt array, its type name)``, int64 on a stage of wide ids, else int32."""
    from pxr import Sdf, Vt

    a = np.ascontiguousarray(np.asarray(a, np.int64).reshape(-1))
    if wide:
        return Vt.Int64Array.FromNumpy(a), Sdf.ValueTypeNames.Int64Array
    return Vt.IntArray.FromNumpy(a.astype(np.int32)), Sdf.ValueTypeNames.IntArray


def _tok(n) -> str:
    """An id in a prim name: ``-3`` is not a valid path character, so negative ids read ``m3``."""
    n = int(n)
    return str(n) if n >= 0 else f"m{-n}"


def _set_attr(prim, name, value, type_name):
    attr = prim.CreateAttribute(name, type_name, custom=True)
    attr.Set(value)
    return attr


def _capsules(stage, parent, names, a, b, radius, attrs, *, purpose=None, collider=False, color=None,
              material=None):
    """Author capsule prims (axis Z) from segment end points ``a``, ``b`` (m).

    Written straight into the root layer with the Sdf API in one change block (tens of thousands
    of proxies take seconds this way instead of minutes through the Usd API)."""
    from pxr import Gf, Sdf, UsdGeom

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    mid = 0.5 * (a + b)
    d = b - a
    L = np.linalg.norm(d, axis=1)
    q = quat_z_to(np.where(L[:, None] > 1e-15, d, [0.0, 0.0, 1.0]))
    UsdGeom.Xform.Define(stage, parent)
    layer = stage.GetRootLayer()
    T = Sdf.ValueTypeNames
    schemas = Sdf.TokenListOp.Create(prependedItems=["PhysicsCollisionAPI", "MaterialBindingAPI"]) if collider else None
    col = [Gf.Vec3f(*color)] if color is not None else None
    with Sdf.ChangeBlock():
        for i, name in enumerate(names):
            ps = Sdf.CreatePrimInLayer(layer, f"{parent}/{name}")
            ps.specifier = Sdf.SpecifierDef
            ps.typeName = "Capsule"
            r = float(radius[i])
            h = float(L[i])

            def attr(n, tname, value, variability=Sdf.VariabilityVarying, custom=False):
                sp = Sdf.AttributeSpec(ps, n, tname, variability, custom)
                sp.default = value
                return sp

            attr("axis", T.Token, UsdGeom.Tokens.z, Sdf.VariabilityUniform)
            attr("radius", T.Double, r)
            attr("height", T.Double, h)
            attr("extent", T.Float3Array, [Gf.Vec3f(-r, -r, -0.5 * h - r), Gf.Vec3f(r, r, 0.5 * h + r)])
            attr("xformOp:translate", T.Double3, Gf.Vec3d(*mid[i]))
            attr("xformOp:orient", T.Quatf, Gf.Quatf(float(q[i, 0]), float(q[i, 1]), float(q[i, 2]), float(q[i, 3])))
            attr("xformOpOrder", T.TokenArray, ["xformOp:translate", "xformOp:orient"], Sdf.VariabilityUniform)
            if purpose:
                attr("purpose", T.Token, purpose, Sdf.VariabilityUniform)
            if col is not None:
                attr("primvars:displayColor", T.Color3fArray, col)
            for key, (vals, tname) in attrs.items():
                v = vals[i]
                attr(f"vascsim:{key}", tname, int(v) if tname in (T.Int, T.Int64) else float(v), custom=True)
            if collider:
                ps.SetInfo("apiSchemas", schemas)
                if material is not None:
                    rel = Sdf.RelationshipSpec(ps, "material:binding:physics", False)
                    rel.targetPathList.explicitItems = [material.GetPath()]
                    rel.SetInfo("bindMaterialAs", "weakerThanDescendants")


def build_stage(*, surface, graph, lumen, walls, inlet=None, wire=None, ends=None, options=None,
                path=None):
    """Build the scene stage in memory (or as a new layer at ``path``); returns the ``Usd.Stage``.

    Parameters are those of :func:`scenes.build.build_scene`'s internals: ``surface`` a
    ``VesselSurface`` (levels of PolyMesh, mm), ``graph`` the VascularGraph, ``lumen`` and
    ``walls`` the proxies (mm), ``inlet`` an :class:`scenes.mjcf.Inlet`, ``wire`` a
    :class:`scenes.guidewire.WireParams`, ``ends`` the vessel ends, ``options`` SceneOptions.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, UsdShade

    # node and branch ids beyond 32 bits (SWC sample ids) make every id attribute 64-bit
    wide = not _fits_int32(np.r_[np.fromiter(graph.nodes, np.int64, len(graph.nodes)),
                                 np.fromiter(graph.branches, np.int64, len(graph.branches))])
    stage = Usd.Stage.CreateInMemory() if path is None else Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    stage.SetMetadata("comment", "vascsim scene: vessel surface, centerlines, lumen/wall proxies, guidewire (metres)")
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    scene = UsdPhysics.Scene.Define(stage, "/World/PhysicsScene")
    g = np.asarray(options.gravity_m_s2 if options is not None else (0, 0, -9.81), float)
    gn = float(np.linalg.norm(g))
    scene.CreateGravityDirectionAttr(Gf.Vec3f(*(g / gn if gn > 0 else np.array([0, 0, -1.0]))))
    scene.CreateGravityMagnitudeAttr(gn)
    # physics material of the walls
    UsdGeom.Scope.Define(stage, "/World/Looks")
    mat = UsdShade.Material.Define(stage, "/World/Looks/WallPhysics")
    pm = UsdPhysics.MaterialAPI.Apply(mat.GetPrim())
    # as in the MJCF (scenes.mjcf): the larger of the walls' and the wire's coefficients
    fr = max(float(options.wall_friction if options is not None else 0.05),
             float(wire.friction) if wire is not None else 0.0)
    pm.CreateStaticFrictionAttr(fr)
    pm.CreateDynamicFrictionAttr(fr)
    pm.CreateRestitutionAttr(0.0)

    vessel = UsdGeom.Xform.Define(stage, "/World/Vessel").GetPrim()
    summ = graph.summary()
    for k in ("nodes", "branches", "ends", "joints", "cycles", "components"):
        _set_attr(vessel, f"vascsim:{k}", int(summ[k]), Sdf.ValueTypeNames.Int)
    _set_attr(vessel, "vascsim:sourceUnits", "mm (scaled by 0.001 to metres here)", Sdf.ValueTypeNames.String)

    # ---------------------------------------------------------------- surface
    if surface is not None:
        levels = surface.levels
        mesh = UsdGeom.Mesh.Define(stage, "/World/Vessel/Surface")
        mesh.CreateDisplayColorAttr([Gf.Vec3f(0.8, 0.25, 0.22)])
        mesh.CreateDisplayOpacityAttr([0.5])
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateDoubleSidedAttr(False)
        vs = mesh.GetPrim().GetVariantSets().AddVariantSet("refinement")
        names = ["limit"] + [f"L{k}" for k in range(1, len(levels))]
        for nm in names:
            vs.AddVariant(nm)
        pv = UsdGeom.PrimvarsAPI(mesh)
        for nm in names:
            lvl = levels[0] if nm == "limit" else levels[int(nm[1:])]
            vs.SetVariantSelection(nm)
            with vs.GetVariantEditContext():
                pts = np.asarray(lvl.vertices, float) * M_PER_MM
                mesh.CreatePointsAttr(_vec3f_array(pts))
                mesh.CreateFaceVertexCountsAttr(_int_array(lvl.counts))
                mesh.CreateFaceVertexIndicesAttr(_int_array(lvl.indices))
                mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.catmullClark if nm == "limit" else UsdGeom.Tokens.none)
                lo, hi = pts.min(axis=0), pts.max(axis=0)
                mesh.CreateExtentAttr([Gf.Vec3f(*lo), Gf.Vec3f(*hi)])
                ids, tname = _id_array(lvl.face_branch, wide)
                fb = pv.CreatePrimvar("vascsim:faceBranch", tname, UsdGeom.Tokens.uniform)
                fb.Set(ids)
                ids, tname = _id_array(lvl.face_node, wide)
                fn = pv.CreatePrimvar("vascsim:faceNode", tname, UsdGeom.Tokens.uniform)
                fn.Set(ids)
        vs.SetVariantSelection("limit")

    # ---------------------------------------------------------------- centerlines
    UsdGeom.Xform.Define(stage, "/World/Vessel/Centerlines")
    for bid, b in sorted(graph.branches.items()):
        c = UsdGeom.BasisCurves.Define(stage, f"/World/Vessel/Centerlines/branch_{_tok(bid)}")
        c.CreateTypeAttr(UsdGeom.Tokens.linear)
        c.CreateCurveVertexCountsAttr([len(b.points)])
        pts = np.asarray(b.points, float) * M_PER_MM
        c.CreatePointsAttr(_vec3f_array(pts))
        c.CreateWidthsAttr(np.asarray(2.0 * b.radii * M_PER_MM, np.float32).tolist())
        c.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        lo = pts.min(axis=0) - b.radii.max() * M_PER_MM
        hi = pts.max(axis=0) + b.radii.max() * M_PER_MM
        c.CreateExtentAttr([Gf.Vec3f(*lo), Gf.Vec3f(*hi)])
        c.CreatePurposeAttr(UsdGeom.Tokens.guide)
        p = c.GetPrim()
        _set_attr(p, "vascsim:branch", int(bid), _id_type(wide))
        _set_attr(p, "vascsim:source", int(b.source), _id_type(wide))
        _set_attr(p, "vascsim:target", int(b.target), _id_type(wide))

    I, F = Sdf.ValueTypeNames.Int, Sdf.ValueTypeNames.Double
    # ---------------------------------------------------------------- lumen proxies
    _capsules(stage, "/World/Vessel/Lumen", [f"lumen_b{_tok(b)}_s{int(s)}" for b, s in zip(lumen.branch, lumen.segment)],
              lumen.p0 * M_PER_MM, lumen.p1 * M_PER_MM, 0.5 * (lumen.r0 + lumen.r1) * M_PER_MM,
              {"branch": (lumen.branch, _id_type(wide)), "segment": (lumen.segment, I),
               "s0": (lumen.s0, F), "s1": (lumen.s1, F), "r0": (lumen.r0, F), "r1": (lumen.r1, F)},
              purpose=UsdGeom.Tokens.guide, color=(0.25, 0.55, 0.95))
    # ---------------------------------------------------------------- wall proxies
    tag = {RING: "r", DOME_TARGET: "dt", DOME_SOURCE: "ds", PATCH: "pt"}
    wnames = [f"wall_b{_tok(b)}_s{int(s)}_{tag[int(k)]}{int(r)}" + (f"_l{int(lv)}" if int(k) != RING else "") + f"_p{int(pc)}"
              for b, s, k, r, lv, pc in zip(walls.branch, walls.segment, walls.kind, walls.ring, walls.level, walls.piece)]
    _capsules(stage, "/World/Vessel/Walls", wnames, walls.p0 * M_PER_MM, walls.p1 * M_PER_MM, walls.radius * M_PER_MM,
              {"branch": (walls.branch, _id_type(wide)), "segment": (walls.segment, I), "ring": (walls.ring, I),
               "piece": (walls.piece, I), "kind": (walls.kind, I), "level": (walls.level, I)},
              collider=True, color=(0.95, 0.75, 0.55), material=mat)
    # ---------------------------------------------------------------- sheath + sites
    UsdGeom.Xform.Define(stage, "/World/Vessel/Sites")
    if inlet is not None:
        t = np.asarray(inlet.tangent, float)
        t /= np.linalg.norm(t)
        from .mjcf import _sheath_length

        L = _sheath_length(wire, inlet)
        rp = np.asarray(inlet.ring_points, float)
        k = len(rp)
        _capsules(stage, "/World/Vessel/Sheath", [f"sheath_r{i}" for i in range(k)], (rp - L * t) * M_PER_MM, rp * M_PER_MM,
                  np.full(k, inlet.wall_radius * M_PER_MM), {"ring": (np.arange(k), I)}, collider=True,
                  color=(0.6, 0.6, 0.65), material=mat)
        _site(stage, "/World/Vessel/Sites/inlet", inlet.point * M_PER_MM, t, {"node": int(inlet.node), "branch": int(inlet.branch)},
              "inlet", _id_type(wide))
    for node, e in sorted((ends or {}).items()):
        _site(stage, f"/World/Vessel/Sites/end_{_tok(node)}", np.asarray(e["point"]) * M_PER_MM, e["tangent"],
              {"node": int(node), "branch": int(e["branch"])}, e.get("role", "end"), _id_type(wide))

    if wire is not None and inlet is not None:
        _guidewire(stage, wire, inlet)
    return stage


def _site(stage, path, point, z_axis, ints, role, id_type):
    from pxr import Gf, Sdf, UsdGeom

    x = UsdGeom.Xform.Define(stage, path)
    q = quat_z_to(np.asarray(z_axis, float)[None])[0]
    x.AddTranslateOp().Set(Gf.Vec3d(*np.asarray(point, float)))
    x.AddOrientOp().Set(Gf.Quatf(*map(float, q)))
    p = x.GetPrim()
    for k, v in ints.items():
        _set_attr(p, f"vascsim:{k}", int(v), id_type)
    _set_attr(p, "vascsim:role", str(role), Sdf.ValueTypeNames.String)


def _guidewire(stage, wire, inlet):
    """Rigid-body chain with physics joints; the same model as :func:`scenes.guidewire.guidewire_spec`."""
    from pxr import Gf, Sdf, UsdGeom, UsdPhysics, UsdShade

    t = np.asarray(inlet.tangent, float)
    t /= np.linalg.norm(t)
    q = quat_z_to(t[None])[0]
    rot = Gf.Quatf(*map(float, q))
    l = wire.segment_length_mm * M_PER_MM
    rad = 0.5 * wire.outer_diameter_mm * M_PER_MM
    base = (np.asarray(inlet.point, float) - (wire.length_mm - wire.insert_mm) * t) * M_PER_MM
    root = UsdGeom.Xform.Define(stage, "/World/Guidewire").GetPrim()
    UsdPhysics.ArticulationRootAPI.Apply(root)
    for k, v in (("outerDiameterMm", wire.outer_diameter_mm), ("lengthMm", wire.length_mm),
                 ("youngsModulusGpa", wire.youngs_modulus_gpa), ("bendingStiffnessNm2", wire.bending_stiffness_nm2),
                 ("tipAngleDeg", wire.tip_angle_deg), ("tipLengthMm", wire.tip_length_mm),
                 ("densityKgM3", wire.density_kg_m3)):
        _set_attr(root, f"vascsim:{k}", float(v), Sdf.ValueTypeNames.Double)
    _set_attr(root, "vascsim:preset", wire.name, Sdf.ValueTypeNames.String)
    _set_attr(root, "vascsim:segments", int(wire.segments), Sdf.ValueTypeNames.Int)
    UsdGeom.Scope.Define(stage, "/World/Guidewire/joints")
    m_seg = wire.mass_kg() / wire.segments
    k = wire.joint_stiffness()
    rest = wire.rest_angles()
    deg = math.pi / 180.0

    def body(path, pos, mass, shape=True):
        x = UsdGeom.Xform.Define(stage, path)
        x.AddTranslateOp().Set(Gf.Vec3d(*pos))
        x.AddOrientOp().Set(rot)
        p = x.GetPrim()
        UsdPhysics.RigidBodyAPI.Apply(p)
        UsdPhysics.MassAPI.Apply(p).CreateMassAttr(float(mass))
        if shape:
            cap = UsdGeom.Capsule.Define(stage, f"{path}/geom")
            cap.CreateAxisAttr(UsdGeom.Tokens.z)
            cap.CreateRadiusAttr(rad)
            cap.CreateHeightAttr(l)
            cap.CreateExtentAttr([Gf.Vec3f(-rad, -rad, -0.5 * l - rad), Gf.Vec3f(rad, rad, 0.5 * l + rad)])
            cap.AddTranslateOp().Set(Gf.Vec3d(0, 0, 0.5 * l))
            cap.CreateDisplayColorAttr([Gf.Vec3f(0.15, 0.15, 0.17)])
            UsdPhysics.CollisionAPI.Apply(cap.GetPrim())
        return p

    def joint_frames(j, b0, b1, pos0):
        if b0 is not None:
            j.CreateBody0Rel().SetTargets([b0.GetPath()])
        j.CreateBody1Rel().SetTargets([b1.GetPath()])
        j.CreateLocalPos0Attr(Gf.Vec3f(*pos0))
        j.CreateLocalRot0Attr(Gf.Quatf(1, 0, 0, 0) if b0 is not None else rot)
        j.CreateLocalPos1Attr(Gf.Vec3f(0, 0, 0))
        j.CreateLocalRot1Attr(Gf.Quatf(1, 0, 0, 0))

    carriage = body("/World/Guidewire/carriage", base, m_seg, shape=False)
    segs = [body(f"/World/Guidewire/seg_{i}", base + i * l * t, m_seg) for i in range(wire.segments)]
    # physics materials of the wire: the shaft's friction, and the soft tip's where it has its
    # own (the presets' hydrophilic tips: 0; in the MJCF the tip then outranks the walls, so its
    # coefficient is the contact's; UsdPhysics states no combine rule, and an engine that averages
    # the two materials, as PhysX does by default, gives a tip contact half the walls' friction)
    fr_tip = wire.tip_friction_value
    for name, mu, sel in (("WirePhysics", wire.friction, range(wire.segments - wire.tip_segments)),
                          ("WireTipPhysics", fr_tip, range(wire.segments - wire.tip_segments, wire.segments))):
        if not len(sel):
            continue
        wm = UsdShade.Material.Define(stage, f"/World/Looks/{name}")
        wpm = UsdPhysics.MaterialAPI.Apply(wm.GetPrim())
        wpm.CreateStaticFrictionAttr(float(mu))
        wpm.CreateDynamicFrictionAttr(float(mu))
        wpm.CreateRestitutionAttr(0.0)
        for i in sel:
            g = stage.GetPrimAtPath(f"/World/Guidewire/seg_{i}/geom")
            UsdShade.MaterialBindingAPI.Apply(g).Bind(wm, UsdShade.Tokens.weakerThanDescendants, "physics")
    push = UsdPhysics.PrismaticJoint.Define(stage, "/World/Guidewire/joints/push")
    joint_frames(push, None, carriage, base)
    push.CreateAxisAttr(UsdGeom.Tokens.z)
    push.CreateLowerLimitAttr(float(-wire.length_mm * M_PER_MM))
    push.CreateUpperLimitAttr(float(wire.length_mm * M_PER_MM))
    d = UsdPhysics.DriveAPI.Apply(push.GetPrim(), "linear")
    d.CreateTypeAttr("force")
    d.CreateTargetVelocityAttr(0.0)
    d.CreateDampingAttr(float(wire.push_force_max_n / wire.push_speed_max_m_s))
    d.CreateStiffnessAttr(0.0)
    d.CreateMaxForceAttr(float(wire.push_force_max_n))
    spin = UsdPhysics.RevoluteJoint.Define(stage, "/World/Guidewire/joints/spin")
    joint_frames(spin, carriage, segs[0], (0, 0, 0))
    spin.CreateAxisAttr(UsdGeom.Tokens.z)
    d = UsdPhysics.DriveAPI.Apply(spin.GetPrim(), "angular")
    d.CreateTypeAttr("force")
    d.CreateTargetVelocityAttr(0.0)
    d.CreateDampingAttr(float(wire.spin_torque_max_nm / wire.spin_speed_max_rad_s * deg))
    d.CreateStiffnessAttr(0.0)
    d.CreateMaxForceAttr(float(wire.spin_torque_max_nm))
    for i in range(1, wire.segments):
        j = UsdPhysics.Joint.Define(stage, f"/World/Guidewire/joints/bend_{i}")
        joint_frames(j, segs[i - 1], segs[i], (0, 0, l))
        jp = j.GetPrim()
        for dof in ("transX", "transY", "transZ", "rotZ"):
            lim = UsdPhysics.LimitAPI.Apply(jp, dof)
            lim.CreateLowAttr(1.0)
            lim.CreateHighAttr(-1.0)   # low > high: locked
        ki = float(k[i - 1]) * deg      # N m / rad -> N m / degree
        for dof, target in (("rotX", rest[i - 1] / deg), ("rotY", 0.0)):
            dr = UsdPhysics.DriveAPI.Apply(jp, dof)
            dr.CreateTypeAttr("force")
            dr.CreateStiffnessAttr(ki)
            dr.CreateDampingAttr(ki * wire.damping_time_s)
            dr.CreateTargetPositionAttr(float(target))
        _set_attr(jp, "vascsim:segment", int(i), Sdf.ValueTypeNames.Int)


def write_stage(stage, out_dir, *, formats=("usd",), stem="scene") -> dict:
    """Export ``stage`` as ``scene.usda`` (``usd``), ``scene.usdc`` and/or ``scene.usdz`` into
    ``out_dir``; returns {format: file name}."""
    from pxr import Sdf, UsdUtils

    out = Path(out_dir)
    files = {}
    layer = stage.GetRootLayer()
    if "usd" in formats:
        layer.Export(str(out / f"{stem}.usda"))
        files["usd"] = f"{stem}.usda"
    if "usdc" in formats or "usdz" in formats:
        layer.Export(str(out / f"{stem}.usdc"))
        if "usdc" in formats:
            files["usdc"] = f"{stem}.usdc"
    if "usdz" in formats:
        ok = UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(out / f"{stem}.usdc")), str(out / f"{stem}.usdz"))
        if not ok:
            from recon.errors import VascsimError

            raise VascsimError(f"could not package {out / (stem + '.usdz')}")
        files["usdz"] = f"{stem}.usdz"
        if "usdc" not in formats:
            (out / f"{stem}.usdc").unlink()
    return files


def validate_stage(stage) -> list[str]:
    """Run every registered ``pxr.UsdValidation`` validator; returns the messages of errors."""
    from pxr import UsdValidation

    reg = UsdValidation.ValidationRegistry()
    ctx = UsdValidation.ValidationContext(reg.GetOrLoadAllValidators())
    out = []
    for e in ctx.Validate(stage):
        if e.GetType() == UsdValidation.ValidationErrorType.Error:
            out.append(f"{e.GetName()}: {e.GetMessage()}")
    return out


def stage_digest(stage) -> dict:
    """Prim path -> (type, sorted {attribute: value as text}) over all variants' current selection;
    used to check that a stage reopens with the same content."""
    out = {}
    for prim in stage.Traverse():
        attrs = {}
        for a in prim.GetAttributes():
            v = a.Get()
            if v is None:
                continue
            attrs[a.GetName()] = _canon(v)
        out[str(prim.GetPath())] = (str(prim.GetTypeName()), tuple(sorted(prim.GetAppliedSchemas())),
                                    tuple(sorted(attrs.items())))
    return out


def _canon(v):
    try:
        arr = np.asarray(v)
        if arr.dtype.kind in "fiub" and arr.size:
            return ("array", arr.shape, np.round(arr.astype(float), 9).tobytes())
    except Exception:  # noqa: BLE001 (tokens, paths: compare their text)
        pass
    return str(v)
