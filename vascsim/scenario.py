"""A harness run: load a scene directory, drive the wire to a target, write what touched what.

:func:`run_scenario` ties :class:`vascsim.harness.CollisionMonitor` (collision output and, in
``query`` mode, the wall response) to :class:`vascsim.navigation.Driver` (path and drive) over a
scene written by ``vascsim scene``; :func:`write_run` writes the run folder:

* ``contacts.npz``: every contact record of every step (:class:`vascsim.harness.ContactLog`),
  the per-step series (tip, progress, controls, contacts, penetration), wire frames
  (``frame_time_s (f,)``, ``frame_points_mm (f, p, 3)``) and the planned path
  (``path_points_mm``, ``path_s_mm``);
* ``summary.json``: ``steps``, ``simulated_seconds``, ``wall_seconds`` (of the stepping loop),
  ``reached_target``, ``path_length_mm`` (the planned route), ``max_penetration_mm`` and
  ``p95_penetration_mm`` (over the vessel-wall contact records; the sheath's are reported apart),
  ``contacts`` (contact records, all regions), ``escaped`` and more (stop reason, rates, target,
  wire, the servo fix of :func:`vascsim.navigation.stabilise_servos`);
* ``run.usda``: the vessel surface and the wire animated with time samples (metres), the path
  and the touching points;
* ``frames.png``: a strip of a few frames (MuJoCo offscreen rendering with EGL; matplotlib of the
  wire over the surface where no GL context can be made).
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from recon.errors import InputError

__all__ = ["Scene", "load_scene", "run_scenario", "reshape_wire", "tip_and_wall_forces", "RunResult", "write_run", "write_run_usd", "write_frames_png"]

MM = 1e-3


@dataclass
class Scene:
    """A loaded scene directory: ``model`` (mujoco.MjModel), ``query`` (VesselQuery), ``graph``,
    ``lumen`` and ``surface`` arrays of ``vessel.npz`` (mm), ``report`` (scene_report.json or {}),
    ``inlet_node``."""

    path: Path
    model: object
    query: object
    graph: object
    lumen: dict
    surface: dict
    report: dict
    inlet_node: int
    lean: object = None     # lean_model(), built on first use (False: not possible)


def load_scene(scene_dir, *, device: str = "cpu") -> Scene:
    """Read ``scene.xml``, ``vessel.npz``, ``graph.json`` (and ``scene_report.json``) of a scene directory."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco's first import: headless frames later
    import mujoco

    from recon.graph_io import read_graph

    from .query import VesselQuery

    p = Path(scene_dir)
    for f in ("scene.xml", "vessel.npz", "graph.json"):
        if not (p / f).is_file():
            raise InputError(f"SCENE_DIR {p}: no {f} (expected the output of `vascsim scene`)")
    model = _load_model(p)
    with np.load(p / "vessel.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    lumen = {k: v for k, v in arrays.items() if k.startswith("lumen_")}
    surface = {k: v for k, v in arrays.items() if k.startswith("surface_")}
    graph = read_graph(p / "graph.json")
    report = {}
    if (p / "scene_report.json").is_file():
        report = json.loads((p / "scene_report.json").read_text(encoding="utf-8"))
    query = VesselQuery.from_scene(p, device=device)
    inlet = (report.get("inlet") or {}).get("node")
    if inlet is None:
        inlet = _inlet_from_site(model, graph)
    return Scene(path=p, model=model, query=query, graph=graph, lumen=lumen, surface=surface, report=report,
                 inlet_node=int(inlet))


def _load_model(p: Path):
    """The scene's compiled model: ``scene.mjb`` when it is there and not older than ``scene.xml``
    (large scenes compile for minutes from XML), else ``scene.xml``."""
    import mujoco

    xml, mjb = p / "scene.xml", p / "scene.mjb"
    if mjb.is_file() and mjb.stat().st_mtime >= xml.stat().st_mtime:
        try:
            return mujoco.MjModel.from_binary_path(str(mjb))
        except Exception:  # noqa: BLE001 (a binary from another MuJoCo version: compile the XML)
            pass
    try:
        return mujoco.MjModel.from_xml_path(str(xml))
    except Exception as e:  # mujoco raises ValueError with the compiler message
        raise InputError(f"{xml}: MuJoCo cannot load it ({e})") from None


def _inlet_from_site(model, graph) -> int:
    import mujoco

    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "inlet")
    ends = graph.ends()
    if sid < 0 or not ends:
        raise InputError("scene: no inlet (no scene_report.json inlet node and no 'inlet' site)")
    d = mujoco.MjData(model)
    mujoco.mj_kinematics(model, d)
    p = d.site_xpos[sid] / MM
    return int(min(ends, key=lambda n: np.linalg.norm(graph.nodes[n] - p)))


_OPT_FIELDS = ("timestep", "integrator", "solver", "iterations", "ls_iterations", "tolerance", "ls_tolerance",
               "cone", "gravity", "jacobian", "impratio", "density", "viscosity", "wind", "magnetic",
               "disableflags", "enableflags", "noslip_iterations", "noslip_tolerance")


def lean_model(scene: Scene, *, check_steps: int = 60, wire=None):
    """A model with only the scene's wire, its options and its sites (no vessel geoms), for the
    ``query`` mode, where MuJoCo needs no wall geometry; or None when it cannot be made the same.

    MuJoCo computes the pose of every geom each step; a whole-brain scene has ~80 000 static
    vessel geoms, which cost more than the wire's dynamics. The wire is rebuilt with
    :func:`scenes.guidewire.guidewire_spec` from the scene report's wire parameters at the pose of
    the scene's wire base; its mass, joint, actuator and geom parameters are then copied from the
    scene's model (they agree to rounding), and it is accepted only if ``check_steps`` steps of a
    push and a turn give the same joint positions (1e-9) as the scene with its contacts switched
    off. ``wire`` (a :class:`scenes.guidewire.WireParams`): that wire instead of the scene's, at the
    same mount (another diameter or length too; then nothing is copied or compared).
    """
    import dataclasses

    import mujoco

    from scenes.guidewire import WireParams, guidewire_spec

    full = scene.model
    own = wire is None
    if own:
        w = (scene.report or {}).get("wire")
        if not w:
            return None
        try:
            names = {f.name for f in dataclasses.fields(WireParams)}
            wire = WireParams(**{k: v for k, v in w.items() if k in names})
        except (TypeError, InputError):
            return None
    base = mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_BODY, "wire/wire_base")
    if base < 0 or full.body_parentid[base] != 0:
        return None
    spec = mujoco.MjSpec()
    spec.modelname = "vascsim_lean_wire"
    spec.compiler.degree = False
    for f in _OPT_FIELDS:
        try:
            v = getattr(full.opt, f)
            setattr(spec.option, f, v.tolist() if isinstance(v, np.ndarray) else v)
        except (AttributeError, TypeError, ValueError):
            pass
    d = mujoco.MjData(full)
    mujoco.mj_kinematics(full, d)
    for sid in range(full.nsite):
        name = mujoco.mj_id2name(full, mujoco.mjtObj.mjOBJ_SITE, sid) or ""
        if full.site_bodyid[sid] != 0 or not name:
            continue
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, d.site_xmat[sid])
        spec.worldbody.add_site(name=name, pos=d.site_xpos[sid].tolist(), quat=q.tolist(),
                                size=full.site_size[sid].tolist())
    pos = np.array(full.body_pos[base], float)
    if not own:
        # the tip where the scene's wire has its tip (the mount slides back along the wire's axis
        # by the difference of the lengths and insertions)
        L0 = float(((scene.report or {}).get("wire") or {}).get("length_mm", wire.length_mm))
        i0 = float(((scene.report or {}).get("wire") or {}).get("insert_mm", wire.insert_mm))
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, np.asarray(full.body_quat[base], float))
        pos += ((L0 - i0) - (wire.length_mm - wire.insert_mm)) * 1e-3 * R.reshape(3, 3)[:, 2]
    frame = spec.worldbody.add_frame(name="wire_mount", pos=pos.tolist(),
                                     quat=full.body_quat[base].tolist())
    spec.attach(guidewire_spec(wire, tip_contact=wire_tip_contact(full)), frame=frame, prefix="wire/")
    try:
        lean = spec.compile()
    except Exception:  # noqa: BLE001 (the wire module changed: use the full scene)
        return None
    if not own:
        return lean
    if not _copy_wire_parameters(full, lean):
        return None
    # the same dynamics: push both (the scene without contacts) and compare
    ref = copy.deepcopy(full)
    ref.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    da, db = mujoco.MjData(ref), mujoco.MjData(lean)
    for dd, mm in ((da, ref), (db, lean)):
        dd.ctrl[mm.actuator("wire/wire_push").id] = 0.02
        dd.ctrl[mm.actuator("wire/wire_spin").id] = 1.0
    for _ in range(check_steps):
        mujoco.mj_step(ref, da)
        mujoco.mj_step(lean, db)
    if da.qpos.shape != db.qpos.shape or not np.allclose(da.qpos, db.qpos, rtol=0, atol=1e-9):
        return None
    return lean


def wire_tip_contact(model) -> dict | None:
    """The ``tip_contact`` of :func:`scenes.guidewire.guidewire_spec` that built ``model``'s wire
    (read from the geom of the tip site's segment; None where the tip does not outrank the walls)."""
    import mujoco

    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "wire/wire_tip")
    if site < 0 or model.body_geomnum[model.site_bodyid[site]] == 0:
        return None
    tip = model.body_geomadr[model.site_bodyid[site]]     # the last segment's capsule
    if model.geom_priority[tip] <= 0:
        return None
    return {"priority": int(model.geom_priority[tip]), "solref": model.geom_solref[tip].tolist(),
            "solimp": model.geom_solimp[tip].tolist()}


_COPY = {
    "body": ("nbody", ("body_mass", "body_inertia", "body_ipos", "body_iquat", "body_pos", "body_quat", "body_gravcomp")),
    "jnt": ("njnt", ("jnt_stiffness", "jnt_range", "jnt_axis", "jnt_pos", "jnt_margin", "jnt_solref", "jnt_solimp")),
    "geom": ("ngeom", ("geom_size", "geom_friction", "geom_solref", "geom_solimp", "geom_margin", "geom_gap",
                       "geom_pos", "geom_quat", "geom_rgba", "geom_contype", "geom_conaffinity", "geom_condim",
                       "geom_priority", "geom_solmix")),   # geom_solmix: MuJoCo <= 4.1 only
    "actuator": ("nu", ("actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange", "actuator_forcerange",
                        "actuator_gear", "actuator_dynprm", "actuator_ctrllimited", "actuator_forcelimited")),
}


def _copy_wire_parameters(full, lean) -> bool:
    """Give the lean model's wire exactly the scene's parameters (the XML round trip of the scene
    rounds them), element by element by name; False when the wires do not correspond."""
    import mujoco

    if full.nq != lean.nq or full.nv != lean.nv or full.nu != lean.nu:
        return False
    objs = {"body": mujoco.mjtObj.mjOBJ_BODY, "jnt": mujoco.mjtObj.mjOBJ_JOINT, "geom": mujoco.mjtObj.mjOBJ_GEOM,
            "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR}
    for key, (n_attr, fields) in _COPY.items():
        obj = objs[key]

        def ids(m):
            return {nm: i for i in range(getattr(m, n_attr))
                    if (nm := mujoco.mj_id2name(m, obj, i) or "").startswith("wire/")}

        a, b = ids(full), ids(lean)
        if set(a) != set(b) or not a:
            return False
        ia = np.array([a[k] for k in sorted(a)])
        ib = np.array([b[k] for k in sorted(a)])
        for f in fields:
            if not hasattr(full, f):      # a field this MuJoCo does not have (solmix: gone in 4.2)
                continue
            src, dst = getattr(full, f), getattr(lean, f)
            if not np.allclose(src[ia], dst[ib], rtol=1e-3, atol=1e-9):
                return False              # not the same wire, not rounding
            dst[ib] = src[ia]
    for f in ("qpos0", "qpos_spring", "dof_damping", "dof_armature", "dof_frictionloss"):
        src, dst = getattr(full, f), getattr(lean, f)
        if not np.allclose(src, dst, rtol=1e-3, atol=1e-9):
            return False
        dst[:] = src
    return True


def reshape_wire(model, wire, *, prefix: str = "wire/") -> None:
    """Give the wire of ``model`` (hinge joints, built by :func:`scenes.guidewire.guidewire_spec`)
    the bending stiffness, damping, shaped tip, tip friction and push servo of ``wire`` (a
    :class:`scenes.guidewire.WireParams` with the same diameter, length and segment count): a
    scene built with one preset runs another tip shape or stiffness without being rebuilt (the
    capsule geometry and masses are the same). Changes ``model`` in place."""
    import mujoco

    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(model.ngeom)]
    geoms = {int(n.removeprefix(prefix + "wire_geom")): g for g, n in enumerate(names)
             if n.startswith(prefix + "wire_geom") and n.removeprefix(prefix + "wire_geom").isdigit()}
    if len(geoms) != wire.segments:
        raise InputError(f"wire {wire.name!r}: {wire.segments} segments, the scene's wire has {len(geoms)}")
    g0 = geoms[0]
    if (abs(2e3 * model.geom_size[g0, 0] - wire.outer_diameter_mm) > 1e-3 * wire.outer_diameter_mm
            or abs(2e3 * model.geom_size[g0, 1] * wire.segments - wire.length_mm) > 1e-3 * wire.length_mm):
        raise InputError(f"wire {wire.name!r}: diameter or length differ from the scene's wire "
                         f"({2e3 * model.geom_size[g0, 0]:.4g} mm, {2e3 * model.geom_size[g0, 1] * wire.segments:.4g} mm)")
    k, rest, nt = wire.joint_stiffness(), wire.rest_angles(), wire.tip_segments
    for i in range(1, wire.segments):
        for ax, ref in (("x", float(rest[i - 1])), ("y", 0.0)):
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{prefix}wire_bend{i}{ax}")
            if j < 0:
                raise InputError(f"wire {wire.name!r}: the scene's wire has no hinge {prefix}wire_bend{i}{ax} "
                                 f"(only hinge wires can be reshaped)")
            model.jnt_stiffness[j] = k[i - 1]
            model.dof_damping[model.jnt_dofadr[j]] = k[i - 1] * wire.damping_time_s
            model.qpos_spring[model.jnt_qposadr[j]] = ref
    for i, g in geoms.items():
        tip = i >= wire.segments - nt
        mu = wire.tip_friction_value if tip else wire.friction
        model.geom_friction[g, 0] = mu
        model.geom_condim[g] = 3 if mu > 0 else 1
    a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + "wire_push")
    if a >= 0:
        kv = wire.push_force_max_n / wire.push_speed_max_m_s
        model.actuator_gainprm[a, 0] = kv
        model.actuator_biasprm[a, 2] = -kv
        model.actuator_forcerange[a] = [-wire.push_force_max_n, wire.push_force_max_n]
        model.actuator_ctrlrange[a] = [-wire.push_speed_max_m_s, wire.push_speed_max_m_s]


def tip_and_wall_forces(arrays, n_points: int, tip_points: int, mode: str):
    """Per step: the norm of the summed force on the tip's points, and the summed force norms on
    all vessel-wall contacts (N)."""
    from .harness import REGION_VESSEL

    off = np.asarray(arrays["step_record_offset"], np.int64)
    F = np.asarray(arrays["applied_force_n" if mode == "query" else "native_force_n"], float)
    pt = np.asarray(arrays["point"], np.int64)
    reg = np.asarray(arrays["region"])
    nsteps = len(off) - 1
    step_of = np.repeat(np.arange(nsteps), np.diff(off))
    tip = pt >= n_points - tip_points
    tipF = np.zeros((nsteps, 3))
    np.add.at(tipF, step_of[tip], F[tip])
    wall = np.zeros(nsteps)
    v = reg == REGION_VESSEL
    np.add.at(wall, step_of[v], np.linalg.norm(F[v], axis=1))
    return np.linalg.norm(tipF, axis=1), wall


@dataclass
class RunResult:
    summary: dict
    arrays: dict
    frames_qpos: np.ndarray
    path: object
    scene: Scene
    model: object = None


def run_scenario(scene, *, target=None, mode: str = "query", steps: int = 4000, seed: int = 0,
                 geometry: str = "capsules", drive=None, penalty=None, samples_per_segment: int = 2,
                 frame_every: int = 10, stabilise: bool = True, device: str = "cpu",
                 lean: bool = True, wire=None, tip: str | None = None) -> RunResult:
    """Drive the scene's wire from the inlet to ``target`` (None: the farthest reachable end).

    ``scene`` is a :class:`Scene` or a scene directory. Each run steps its own copy of the scene's
    model, so runs are independent and deterministic for a ``seed`` (which sets the initial roll
    of the tip and the turning direction of recoveries). ``steps`` is the budget; ``frame_every`` the stride of the
    recorded frames. ``wire``: a :class:`scenes.guidewire.WireParams` (or a preset name) to run
    instead of the scene's wire, of the same diameter, length and segments (another tip shape,
    stiffness or push force; see :func:`reshape_wire`). ``tip``: a tip shape of
    :data:`scenes.guidewire.TIP_SHAPES` (``angled45``, ``angled60``, ``angled90``, ``J``, ...) for that
    wire, or ``"auto"``: the one :func:`vascsim.navigation.choose_tip` picks for the route.
    """
    import mujoco

    import dataclasses

    from .harness import REGION_SHEATH, REGION_VESSEL, CollisionMonitor, ContactLog, PenaltyParams, WireChain
    from .navigation import (DriveParams, Driver, branch_polylines, choose_tip, plan_path, reachable_ends,
                             stabilise_servos)

    if not isinstance(scene, Scene):
        scene = load_scene(scene, device=device)
    if not (isinstance(steps, int) and steps >= 1):
        raise InputError(f"steps={steps!r}: expected a positive integer")
    drive = drive or DriveParams()
    penalty = penalty or PenaltyParams()
    model = None
    if wire is not None:
        from scenes.guidewire import wire_preset

        wire = wire_preset(wire)
        sw = (scene.report or {}).get("wire") or {}
        same = (abs(float(sw.get("outer_diameter_mm", -1)) - wire.outer_diameter_mm) < 1e-6
                and abs(float(sw.get("length_mm", -1)) - wire.length_mm) < 1e-6 and int(sw.get("segments", -1)) == wire.segments)
        if not same:
            if mode != "query":
                raise InputError(f"wire {wire.name}: the scene was built with the {sw.get('name', 'other')} wire; another "
                                 f"diameter or length runs in query mode only (or build the scene with --wire {wire.name})")
            model = lean_model(scene, wire=wire)
            if model is None:
                raise InputError(f"wire {wire.name}: cannot mount it in scene {scene.path}")
    if model is None and lean and mode == "query":   # the wall geoms are switched off anyway: step the wire alone
        if scene.lean is None:
            scene.lean = lean_model(scene) or False
        if scene.lean is not False:
            model = copy.deepcopy(scene.lean)
    used = "lean" if model is not None else "full"
    if model is None:
        model = copy.deepcopy(scene.model)   # every run starts from the scene as loaded
    chain = WireChain(model, samples_per_segment=samples_per_segment)
    wire_r, wire_len = chain.radius_mm, chain.length_mm
    reach = reachable_ends(scene.graph, scene.lumen, inlet_node=scene.inlet_node, wire_radius_mm=wire_r,
                           wire_length_mm=wire_len)
    if target is None:
        if not reach:
            raise InputError(f"scene {scene.path}: no vessel end is reachable from inlet node {scene.inlet_node} "
                             f"by a wire of radius {wire_r:.3g} mm and length {wire_len:.4g} mm")
        target = reach[0][0]
    polys = branch_polylines(scene.lumen)
    plan_cache = {}
    path = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=target, polylines=polys,
                     cache=plan_cache)
    tip_used = None
    w_rep = (scene.report or {}).get("wire") or {}
    if wire is not None or (tip is not None and (w_rep or tip != "auto")):
        from scenes.guidewire import WireParams, tip_shape, wire_preset  # noqa: F811

        if wire is None:
            w = w_rep
            names = {f.name for f in dataclasses.fields(WireParams)}
            try:
                wire = WireParams(**{k: v for k, v in w.items() if k in names})
            except TypeError:
                raise InputError(f"scene {scene.path}: no wire parameters in scene_report.json to reshape the tip of") from None
        wire = wire_preset(wire)
        if tip is not None:
            tip_used = choose_tip(path) if tip == "auto" else str(tip)
            wire = tip_shape(wire, tip_used)
        reshape_wire(model, wire)
    data = mujoco.MjData(model)
    servo_fix = stabilise_servos(model) if stabilise else {}
    mon = CollisionMonitor(model, data, scene.query, mode=mode, geometry=geometry,
                           samples_per_segment=samples_per_segment, penalty=penalty)
    replans = {}

    def replan(branch):
        if branch not in replans:
            try:
                replans[branch] = plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=target,
                                            via_branch=branch, polylines=polys, cache=plan_cache)
            except InputError:
                replans[branch] = None
        return replans[branch]

    def reroute(avoid):
        try:
            return plan_path(scene.graph, scene.lumen, inlet_node=scene.inlet_node, target=target, polylines=polys,
                             avoid=avoid)
        except InputError:
            return None

    drv = Driver(mon, path, drive, seed=seed, replan=replan, graph=scene.graph, polylines=polys, reroute=reroute)
    log = ContactLog()
    frames_t, frames_p, frames_q = [], [], []
    t0, c0 = time.perf_counter(), time.process_time()
    wc = None
    try:
        for k in range(steps):
            drv.control()
            wc = mon.step()
            log.add(wc)
            drv.observe(wc)
            if k % frame_every == 0 or drv.done:
                frames_t.append(wc.time_s)
                frames_p.append(wc.position_mm.astype(np.float32))
                frames_q.append(data.qpos.copy())
            if drv.done:
                break
    finally:
        drv.finish()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    reason = drv.reason or "budget"
    n = mon.steps
    arrays = log.arrays()
    for k, v in drv.series.items():
        arrays[f"step_{k}"] = np.asarray(v[:n])
    path = drv.path  # the route driven (a loop's other arm when the tip took it)
    arrays.update(frame_time_s=np.asarray(frames_t), frame_points_mm=np.asarray(frames_p, np.float32).reshape(
        len(frames_p), mon.n_points, 3), path_points_mm=path.points, path_s_mm=path.s,
        path_radius_mm=path.radius)
    pmax, p95 = log.penetration_stats(REGION_VESSEL)
    smax, s95 = log.penetration_stats(REGION_SHEATH)
    rec_region = arrays["region"]
    ex = arrays["step_max_excursion_mm"]
    tip = arrays["step_tip_mm"]
    reachable = [{"node": nd, "path_length_mm": round(L, 3)} for nd, L in reach]
    tipF, wallF = tip_and_wall_forces(arrays, mon.n_points, 2 * drv.n_tip + 1, mode)
    travel = float(np.linalg.norm(np.diff(tip, axis=0), axis=1).sum()) if len(tip) > 1 else 0.0
    summary = {
        "steps": int(n),
        "simulated_seconds": round(n * float(model.opt.timestep), 6),
        "wall_seconds": round(wall, 4),
        "cpu_seconds": round(cpu, 4),
        "reached_target": reason == "reached",
        "stop_reason": reason,
        "path_length_mm": round(path.length_mm, 4),
        "progress_mm": round(float(drv.state.s_tip), 4),
        "max_penetration_mm": round(pmax, 6),
        "p95_penetration_mm": round(p95, 6),
        "contacts": int(log.records),
        "vessel_contacts": int(np.count_nonzero(rec_region == REGION_VESSEL)),
        "sheath_contacts": int(np.count_nonzero(rec_region == REGION_SHEATH)),
        "sheath_max_penetration_mm": round(smax, 6),
        "sheath_p95_penetration_mm": round(s95, 6),
        "native_contacts": int(arrays["step_native_contacts"].sum()),
        "escaped": reason == "escaped",
        "max_excursion_mm": round(float(np.nanmax(ex)) if len(ex) else float("nan"), 6),
        "mode": mode,
        "geometry": geometry,
        "seed": int(seed),
        "target": str(path.target_label),
        "target_point_mm": np.round(path.target, 4).tolist(),
        "path_branches": path.branches,
        "inlet_node": scene.inlet_node,
        "reachable_ends": reachable,
        "tip_final_mm": np.round(tip[-1], 4).tolist() if len(tip) else None,
        "tip_travel_mm": round(travel, 4),
        # the tip's path over the route's length (1: straight in), and the wall forces (N): on the
        # shaped tip (the norm of their sum per step; mean over the steps it touches) and on the
        # whole wire (the sum of the norms per step; mean over the steps with contact)
        "path_ratio": round(travel / max(path.length_mm, 1e-9), 4),
        "target_gap_mm": round(float(np.linalg.norm(tip[-1] - path.target)) if len(tip) else float("nan"), 4),
        "tip_force_max_n": round(float(tipF.max()) if len(tipF) else 0.0, 5),
        "tip_force_mean_n": round(float(tipF[tipF > 0].mean()) if (tipF > 0).any() else 0.0, 5),
        "wall_force_max_n": round(float(wallF.max()) if len(wallF) else 0.0, 5),
        "wall_force_mean_n": round(float(wallF[wallF > 0].mean()) if (wallF > 0).any() else 0.0, 5),
        "retries": int(drv.state.retries),
        "route_switches": int(drv.switches),
        "recoveries": list(drv.events),
        "steps_per_second": round(n / max(wall, 1e-9), 1),
        "time_per_step_us": {k.removesuffix("_s"): round(v / max(n, 1) * 1e6, 1) for k, v in mon.timing.items()}
        | {"drive_and_log": round((wall - sum(mon.timing.values())) / max(n, 1) * 1e6, 1)},
        "cpu_time_per_step_us": {k.removesuffix("_s"): round(v / max(n, 1) * 1e6, 1) for k, v in mon.timing_cpu.items()}
        | {"drive_and_log": round((cpu - sum(mon.timing_cpu.values())) / max(n, 1) * 1e6, 1)},
        "cpu_steps_per_second": round(n / max(cpu, 1e-9), 1),
        "real_time_factor": round(n * float(model.opt.timestep) / max(wall, 1e-9), 4),
        "queries": int(mon.queries),
        "points_per_query": int(mon.n_points),
        "point_queries_per_second": round(mon.queries * mon.n_points / max(wall, 1e-9), 1),
        "tip_shape": tip_used,
        "wire_name": wire.name if wire is not None else ((scene.report or {}).get("wire") or {}).get("name"),
        "wire": {"radius_mm": wire_r, "length_mm": round(wire_len, 4), "segments": int(mon.chain.n),
                 "points": int(mon.n_points), "tip_segments": int(drv.n_tip)},
        "timestep_s": float(model.opt.timestep),
        "model": used,
        "nbody": int(model.nbody), "ngeom": int(model.ngeom),
        "servo_fix": {k: {"kv": list(v["kv"]), "forcerange": v["forcerange"], "why": v["why"]} for k, v in servo_fix.items()},
        "penalty": asdict(penalty) if mode == "query" else None,
        # steps taken again in sub-steps (PenaltyParams.max_halvings) and what their inner
        # configurations reached (not in the records: those are the steps' start configurations)
        "refine": dict(mon.refine) if mode == "query" else None,
        "drive": asdict(drive),
        "scene": str(scene.path),
    }
    mon.detach()
    return RunResult(summary=summary, arrays=arrays, frames_qpos=np.asarray(frames_q), path=path, scene=scene,
                     model=scene.model if scene.model.nq == model.nq else model)


# ----------------------------------------------------------------------------- outputs
def write_run(result: RunResult, out_dir, *, png: bool = True, usd: bool = True) -> dict:
    """Write ``contacts.npz``, ``summary.json``, ``run.usda`` and ``frames.png`` into ``out_dir``
    (an existing folder; the CLI passes a staged one). Returns the summary (with ``files``)."""
    out = Path(out_dir)
    files = {}
    np.savez_compressed(out / "contacts.npz", **result.arrays)
    files["contacts"] = "contacts.npz"
    s = dict(result.summary)
    if usd:
        t0 = time.perf_counter()
        write_run_usd(result, out / "run.usda")
        files["usd"] = "run.usda"
        s["usd_seconds"] = round(time.perf_counter() - t0, 3)
    if png:
        how = write_frames_png(result, out / "frames.png")
        files["png"] = "frames.png"
        s["png_renderer"] = how
    s["files"] = files
    from recon._files import atomic_write_text
    from recon._json import dumps

    atomic_write_text(out / "summary.json", dumps(s))
    return s


def write_run_usd(result: RunResult, path) -> Path:
    """``run.usda``: vessel surface, planned path, the wire (``BasisCurves``, points time-sampled
    at the recorded frames) and the touching points (``Points``), metres, Z up."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    path = Path(path)
    a = result.arrays
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Run")
    stage.SetDefaultPrim(root.GetPrim())
    ft = np.asarray(a["frame_time_s"], float)
    h = float(result.summary["timestep_s"])
    fps = 1.0 / max(h * max(1, int(round((ft[1] - ft[0]) / h)) if len(ft) > 1 else h), 1e-9)
    codes = np.round(ft * fps).astype(int)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    if len(codes):
        stage.SetStartTimeCode(int(codes[0]))
        stage.SetEndTimeCode(int(codes[-1]))
    summ = {k: v for k, v in result.summary.items() if isinstance(v, (bool, int, float, str))}
    root.GetPrim().SetCustomData({"vascsim_run": summ})

    surf = result.scene.surface
    if "surface_vertices" in surf and "surface_faces" in surf:
        mesh = UsdGeom.Mesh.Define(stage, "/Run/Vessel")
        V = np.asarray(surf["surface_vertices"], float) * MM
        F = np.asarray(surf["surface_faces"], np.int64)
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(V.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(F), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(F.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateDisplayColorAttr([Gf.Vec3f(0.8, 0.22, 0.2)])
        mesh.CreateDisplayOpacityAttr([0.3])
        lo, hi = V.min(axis=0), V.max(axis=0)
        mesh.CreateExtentAttr([Gf.Vec3f(*lo), Gf.Vec3f(*hi)])

    pth = UsdGeom.BasisCurves.Define(stage, "/Run/Path")
    P = np.asarray(a["path_points_mm"], float) * MM
    pth.CreateTypeAttr(UsdGeom.Tokens.linear)
    pth.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(P.astype(np.float32)))
    pth.CreateCurveVertexCountsAttr([len(P)])
    pth.CreateWidthsAttr(Vt.FloatArray([float(2 * result.summary["wire"]["radius_mm"] * MM * 0.5)]))
    pth.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    pth.CreatePurposeAttr(UsdGeom.Tokens.guide)
    pth.CreateDisplayColorAttr([Gf.Vec3f(0.2, 0.8, 0.3)])

    wire = UsdGeom.BasisCurves.Define(stage, "/Run/Wire")
    wire.CreateTypeAttr(UsdGeom.Tokens.linear)
    fp = np.asarray(a["frame_points_mm"], np.float32) * np.float32(MM)
    npts = fp.shape[1] if fp.ndim == 3 else 0
    wire.CreateCurveVertexCountsAttr([npts])
    wire.CreateWidthsAttr(Vt.FloatArray([float(2 * result.summary["wire"]["radius_mm"] * MM)]))
    wire.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    wire.CreateDisplayColorAttr([Gf.Vec3f(0.15, 0.15, 0.17)])
    pts_attr = wire.CreatePointsAttr()
    ext_attr = wire.CreateExtentAttr()
    for c, f in zip(codes, fp):
        pts_attr.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(f)), Usd.TimeCode(int(c)))
        lo, hi = f.min(axis=0), f.max(axis=0)
        ext_attr.Set([Gf.Vec3f(*map(float, lo)), Gf.Vec3f(*map(float, hi))], Usd.TimeCode(int(c)))
    wire.GetPrim().CreateAttribute("vascsim:wireRadiusMm", Sdf.ValueTypeNames.Float).Set(
        float(result.summary["wire"]["radius_mm"]))

    # touching points at the frames
    cp = UsdGeom.Points.Define(stage, "/Run/Contacts")
    cp.CreateDisplayColorAttr([Gf.Vec3f(1.0, 0.85, 0.1)])
    cpa = cp.CreatePointsAttr()
    cw = cp.CreateWidthsAttr()
    st = np.asarray(a["step_time_s"], float)
    off = np.asarray(a["step_record_offset"], np.int64)
    pos = np.asarray(a["position_mm"], float) * MM
    idx = np.searchsorted(st, ft)
    wr = float(2.5 * result.summary["wire"]["radius_mm"] * MM)
    for c, i in zip(codes, idx):
        i = int(min(i, len(st) - 1)) if len(st) else 0
        q = pos[off[i]:off[i + 1]] if len(st) else np.zeros((0, 3))
        cpa.Set(Vt.Vec3fArray.FromNumpy(q.astype(np.float32)), Usd.TimeCode(int(c)))
        cw.Set(Vt.FloatArray.FromNumpy(np.full(len(q), wr, np.float32)), Usd.TimeCode(int(c)))
    tmp = path.with_name(f".{path.stem}.tmp.usda")
    stage.GetRootLayer().Export(str(tmp))
    tmp.replace(path)
    return path


def write_frames_png(result: RunResult, path, *, n_frames: int = 5, size=(480, 360)) -> str:
    """A strip of ``n_frames`` frames evenly spread over the run. Tries MuJoCo's offscreen renderer
    (``MUJOCO_GL=egl`` unless set); falls back to matplotlib. Returns which one drew it."""
    path = Path(path)
    q = result.frames_qpos
    if len(q) == 0:
        raise InputError("run: no frames were recorded")
    pick = np.unique(np.linspace(0, len(q) - 1, min(n_frames, len(q))).round().astype(int))
    try:
        img = _render_mujoco(result, pick, size)
        how = "mujoco-" + os.environ.get("MUJOCO_GL", "egl")
    except Exception as e:  # noqa: BLE001 (no GL context here: draw with matplotlib)
        img = _render_matplotlib(result, pick, size)
        how = f"matplotlib ({type(e).__name__}: {str(e)[:120]})"
    from PIL import Image

    tmp = path.with_name(f".{path.stem}.tmp.png")
    Image.fromarray(img).save(tmp)
    tmp.replace(path)
    return how


def frame_points(result, pick=None) -> np.ndarray:
    """What the frames show, ``(k, 3)`` float64 mm: the planned route's centreline and the inserted part
    of the wire (points past the inlet plane, less one inlet radius) in the frames ``pick`` (all when
    None). The wire's part still in the sheath, often most of its length, is left out."""
    path = result.path
    P = np.asarray(path.points, float)
    r0 = float(path.radius[0]) if len(path.radius) else 0.0
    t0 = path.at(min(max(2.0 * r0, 1.0), path.length_mm)) - P[0]
    t0 = t0 / max(float(np.linalg.norm(t0)), 1e-12)
    fp = np.asarray(result.arrays["frame_points_mm"], float)
    if pick is not None:
        fp = fp[np.asarray(pick, int)]
    X = fp.reshape(-1, 3)
    X = X[np.isfinite(X).all(axis=1)]
    inserted = X[(X - P[0]) @ t0 >= -r0]
    return np.vstack([P, inserted])


def _frame_view(X, pad_mm):
    """Centre, half extent (mm) and viewing direction (unit, along the points' thinnest principal
    axis, pointing down when it can) of the box around ``X``."""
    lo, hi = X.min(axis=0) - pad_mm, X.max(axis=0) + pad_mm
    c = 0.5 * (lo + hi)
    half = 0.5 * float(np.linalg.norm(hi - lo))
    sub = X[:: max(1, len(X) // 5000)] - X.mean(axis=0)
    if len(sub) >= 3:
        _, _, vt = np.linalg.svd(sub, full_matrices=False)
        fwd = vt[-1]
    else:
        fwd = np.array([0.0, 0.0, -1.0])
    if fwd[2] > 0:
        fwd = -fwd
    return c, max(half, 1.0), fwd / max(float(np.linalg.norm(fwd)), 1e-12), vt if len(sub) >= 3 else np.eye(3)


def _render_mujoco(result, pick, size):
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco

    model = result.model
    data = mujoco.MjData(model)
    w = min(int(size[0]), model.vis.global_.offwidth)
    hgt = min(int(size[1]), model.vis.global_.offheight)
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.geomgroup[0] = 1
    opt.geomgroup[1] = 1
    # a free camera on the route and the wire's inserted part (the same for every tile)
    X = frame_points(result, pick)
    pad = 2.0 * float(np.max(result.path.radius)) if len(result.path.radius) else 2.0
    c, half, fwd, _ = _frame_view(X, pad)
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = c * MM
    fovy = math.radians(float(model.vis.global_.fovy))
    cam.distance = 1.1 * half * MM / math.sin(0.5 * fovy)
    cam.azimuth = math.degrees(math.atan2(fwd[1], fwd[0]))
    cam.elevation = math.degrees(math.asin(float(np.clip(fwd[2], -1.0, 1.0))))
    tiles = []
    with mujoco.Renderer(model, height=hgt, width=w) as r:
        for i in pick:
            data.qpos[:] = result.frames_qpos[i]
            mujoco.mj_forward(model, data)
            r.update_scene(data, camera=cam, scene_option=opt)
            tiles.append(np.asarray(r.render()).copy())
    return _label_strip(tiles, [float(result.arrays["frame_time_s"][i]) for i in pick])


def _label_strip(tiles, times):
    from PIL import Image, ImageDraw

    out = []
    for t, tile in zip(times, tiles):
        im = Image.fromarray(tile)
        ImageDraw.Draw(im).text((6, 4), f"t = {t:.3f} s", fill=(255, 255, 255))
        out.append(np.asarray(im))
    return np.concatenate(out, axis=1)


def _render_matplotlib(result, pick, size):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    V = np.asarray(result.scene.surface.get("surface_vertices", np.zeros((0, 3))), float)
    fp = np.asarray(result.arrays["frame_points_mm"], float)
    # frame the route and the wire's inserted part (not the length of wire still in the sheath)
    X = frame_points(result, pick)
    pad = 2.0 * float(np.max(result.path.radius)) if len(result.path.radius) else 2.0
    c, half, _, vt = _frame_view(X, pad)
    e1, e2 = vt[0], vt[1]
    lo, hi = X.min(axis=0) - pad, X.max(axis=0) + pad
    if len(V):
        V = V[np.all((V >= lo) & (V <= hi), axis=1)]
    aspect = size[0] / max(size[1], 1)
    hx = float(np.abs((X - c) @ e1).max()) + pad
    hy = float(np.abs((X - c) @ e2).max()) + pad
    hx, hy = max(hx, hy * aspect), max(hy, hx / aspect)
    dpi = 100
    fig, axes = plt.subplots(1, len(pick), figsize=(size[0] * len(pick) / dpi, size[1] / dpi), dpi=dpi)
    axes = np.atleast_1d(axes)
    for ax, i in zip(axes, pick):
        if len(V):
            sv = V[:: max(1, len(V) // 4000)] - c
            ax.scatter(sv @ e1, sv @ e2, s=0.5, c="#d06060", alpha=0.25, linewidths=0)
        w = fp[i] - c
        ax.plot(w @ e1, w @ e2, "-", color="#202020", lw=1.5)
        ax.plot([(w @ e1)[-1]], [(w @ e2)[-1]], "o", color="#e08020", ms=3)
        ax.set_xlim(-hx, hx)
        ax.set_ylim(-hy, hy)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"t = {float(result.arrays['frame_time_s'][i]):.3f} s", fontsize=8)
    fig.tight_layout()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img
