"""One call from a vessel (graph + smooth surface) to a scene directory.

``build_scene(graph, surface, out_dir)`` writes, into an existing (empty) ``out_dir``:

* ``scene.xml`` + ``assets/vessel_surface.obj`` (MuJoCo, metres; see :mod:`scenes.mjcf`) and
  ``scene.mjb``, the same model compiled (``mujoco.MjModel.from_binary_path`` loads it at once);
* ``scene.usda`` (and ``scene.usdc`` / ``scene.usdz`` when asked; see :mod:`scenes.usd`);
* ``vessel.npz``: the runtime contract of docs/architecture.md, all mm: ``lumen_p0, lumen_p1,
  lumen_r0, lumen_r1, lumen_branch, lumen_segment, lumen_s0, lumen_s1, surface_vertices,
  surface_faces, surface_face_branch``;
* ``graph.json`` (the validated graph, mm);
* ``scene_report.json``: proxy counts, lumen deviation, wall gaps and envelope errors, compile
  seconds, steps per second of a short push, the push check, wire and options;
* ``scene.png`` (optional): an offscreen render of the MuJoCo scene.
"""

from __future__ import annotations

import copy
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from recon.errors import InputError
from recon.units import M_PER_MM, MM_PER_M

from .guidewire import WireParams, wire_preset
from ._geometry import segment_parameter
from .mjcf import PART_ELEMENTS, Inlet, SceneOptions, build_mjcf_spec, obj_bytes, write_mjcf
from .proxies import (ProxyParams, centerline_sections, densify_sections, junction_sections, lumen_deviation,
                      lumen_proxies, refine_sections, ring_points, wall_proxies, wall_radius)

__all__ = ["Scene", "SceneParams", "assemble_scene", "build_scene", "scene_ends", "choose_inlet", "push_check",
           "FORMATS"]

FORMATS = ("mjcf", "usd", "usdc", "usdz", "png")
MESH_FILE = "vessel_surface.obj"     # the surface asset (metres), in ``assets/``


@dataclass(frozen=True)
class SceneParams:
    """Everything :func:`build_scene` needs besides the vessel.

    proxies : ProxyParams
    options : SceneOptions (MuJoCo)
    inlet_node : int or None   graph end where the wire enters (None: the widest root end)
    instruments_mm : tuple     outer diameters the scene declares besides the wire (mm); the wall
                               gaps are checked against the thinnest of these and the wire
    push_steps : int           steps of the short push used for steps/s and the inside check
    push_speed_m_s : float
    render_size : (w, h)
    sheath_length_mm : float or None  introducer sheath length (None: ``scenes.mjcf`` default)
    mjcf_part_elements : int or None  vessel elements per attached MJCF part (``scenes.mjcf``:
                               large vessels are written as ``parts/*.xml``; None: one piece)
    """

    proxies: ProxyParams = field(default_factory=ProxyParams)
    options: SceneOptions = field(default_factory=SceneOptions)
    inlet_node: int | None = None
    instruments_mm: tuple = ()
    push_steps: int = 1000
    push_speed_m_s: float = 0.02
    render_size: tuple = (1280, 960)
    mjcf_part_elements: int | None = PART_ELEMENTS
    sheath_length_mm: float | None = None

    @classmethod
    def from_dict(cls, d: dict) -> "SceneParams":
        """From a ``[scene]`` table, with ``[scene.proxies]`` and ``[scene.options]`` nested;
        unknown keys and wrong types raise :class:`InputError` naming them."""
        from recon._params import params_from_dict

        return params_from_dict(cls, d, "scene")


def scene_ends(graph, sections) -> dict:
    """Vessel ends (nodes of degree 1): node -> dict(point, tangent (outward), radius, branch, side)."""
    deg = graph.degrees()
    ends = {}
    for b in graph.branches.values():
        sec = sections[b.id]
        for node, i, sign, side in ((b.source, 0, -1.0, "source"), (b.target, -1, 1.0, "target")):
            if deg.get(node) == 1:
                t = np.asarray(sec.tangents[i], float)
                ends[node] = {"point": np.asarray(sec.centers[i], float), "tangent": sign * t / np.linalg.norm(t),
                              "radius": float(sec.radii[i]), "branch": int(b.id), "side": side}
    return ends


def choose_inlet(graph, ends, node=None):
    """The inlet end: ``node`` if given, else the widest end with no incoming branch (a root),
    else the widest end. None when the graph has no end."""
    if node is not None:
        if node not in ends:
            raise InputError(f"inlet_node={node!r}: not a vessel end (ends: {sorted(ends)})")
        return node
    if not ends:
        return None
    roots = set(graph.roots())
    cand = [n for n in ends if n in roots] or list(ends)
    return max(cand, key=lambda n: (ends[n]["radius"], -n))


def _triangulated(mesh):
    tri, tf = mesh.triangulate()
    return np.asarray(mesh.vertices, float), np.asarray(tri, np.int64), np.asarray(mesh.face_branch)[tf].astype(np.int64)


def _sections_of(graph, surface, params: ProxyParams):
    if surface is not None and getattr(surface, "sections", None):
        sec = surface.sections
        src = "recon mesher cross-sections"
    else:
        sec = centerline_sections(graph)
        src = "graph centreline points (no surface given)"
    if params.densify_radii is not None:
        n0 = sum(len(x.s) for x in sec.values())
        sec = densify_sections(sec, graph, max_spacing_radii=params.densify_radii)
        n1 = sum(len(x.s) for x in sec.values())
        if n1 > n0:
            src += f", {n1 - n0} graph centreline points added where sections were > {params.densify_radii:g} radii apart"
    if params.refine > 1 and surface is not None:
        sec = refine_sections(sec, surface.levels[-1].vertices, factor=params.refine)
        src += f", refined x{params.refine} on the final surface"
    return sec, src


@dataclass
class Scene:
    """A simulation scene in memory: the vessel, its collision proxies, the MuJoCo model and the
    build report. Nothing is written until :meth:`save` (or :meth:`write`).

    Attributes
    ----------
    graph : recon.graph.VascularGraph, mm (validated copy)
    surface : recon.mesh.VesselSurface (the smooth surface; levels[-1] is the final level)
    vertices, faces, face_branch : (v, 3) float64 mm, (t, 3) int64, (t,) int64
        The final level triangulated (outward), as ``vessel.npz`` stores it.
    sections : dict branch id -> cross-sections the proxies were built on
    lumen : scenes.proxies.LumenProxies (round cones, mm)
    walls : scenes.proxies.WallProxies (capsule rings, mm)
    ends : dict node id -> dict(point, tangent, radius, branch, side, role)
    inlet : scenes.mjcf.Inlet or None
    wire : scenes.guidewire.WireParams or None
    spec : mujoco.MjSpec (its surface mesh held in ``spec.assets``, in metres)
    model : mujoco.MjModel, compiled from ``spec`` in memory
    report : dict (what ``scene_report.json`` holds; :meth:`write` adds the files' part)
    params : SceneParams
    name : str (the MuJoCo model is ``vascsim_<name>``)
    """

    graph: object
    surface: object
    vertices: np.ndarray
    faces: np.ndarray
    face_branch: np.ndarray
    sections: dict
    lumen: object
    walls: object
    ends: dict
    inlet: object
    wire: object
    spec: object
    model: object
    report: dict
    params: SceneParams
    name: str = "scene"

    @property
    def inlet_node(self) -> int | None:
        return None if self.inlet is None else int(self.inlet.node)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of ``vessel.npz`` (docs/architecture.md), mm."""
        a = self.lumen.arrays()
        a.update(surface_vertices=self.vertices, surface_faces=self.faces, surface_face_branch=self.face_branch)
        return a

    def save(self, out_dir, *, formats=("mjcf", "usd"), force: bool = False) -> dict:
        """Write the scene folder ``out_dir`` whole or not at all (a staged folder moved into place;
        a non-empty ``out_dir`` is refused unless ``force``). Returns the report."""
        from recon._files import staged_output_dir

        with staged_output_dir(out_dir, force=force) as tmp:
            return self.write(tmp, formats=formats)

    def write(self, out_dir, *, formats=("mjcf", "usd")) -> dict:
        """Write the scene's files into the existing folder ``out_dir`` (see the module docs);
        returns the report, also written as ``scene_report.json``."""
        return _write_scene(self, Path(out_dir), _formats(formats))


def _formats(formats) -> tuple:
    formats = tuple(dict.fromkeys(str(f).strip().lower() for f in formats))
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise InputError(f"formats={list(formats)!r}: unknown {bad}; expected some of {list(FORMATS)}")
    return formats


def assemble_scene(graph, surface=None, *, wire="0.035", params: SceneParams = SceneParams(),
                   name: str = "scene", push_check: bool = True) -> Scene:
    """Build a :class:`Scene` in memory from a graph and its smooth surface.

    Parameters
    ----------
    graph : recon.graph.VascularGraph, mm
    surface : recon.mesh.VesselSurface or None
        None meshes the graph first (``recon.mesh.mesh_graph(graph, levels=2)``).
    wire : preset name, :class:`WireParams`, or None (no guidewire)
    params : SceneParams
    name : str
        The scene's name (MuJoCo model ``vascsim_<name>``).
    push_check : bool
        Push the wire ``params.push_steps`` steps and check it stays in the lumen (the report's
        ``push``); only with a wire.
    """
    import mujoco

    t_all = time.perf_counter()
    wp = wire_preset(wire) if wire is not None else None
    g = graph.copy().validate()
    secs = {}
    if surface is None:
        from recon.mesh import mesh_graph

        t0 = time.perf_counter()
        surface = mesh_graph(g, levels=2)
        secs["mesh"] = time.perf_counter() - t0
    report: dict = {"graph": g.summary(), "files": {}}

    # ---------------------------------------------------------------- proxies
    t0 = time.perf_counter()
    pp = params.proxies
    sections, src = _sections_of(g, surface, pp)
    # the inlet, and whether the wire fits it, before the proxies (minutes on a large tree)
    ends = scene_ends(g, sections)
    inlet_node = choose_inlet(g, ends, params.inlet_node)
    if wp is not None and inlet_node is None:
        raise InputError("wire: the graph has no vessel end to insert it from (a closed loop: build it without a "
                         "wire, --wire none)")
    if wp is not None and wp.outer_diameter_mm >= 2.0 * ends[inlet_node]["radius"]:
        raise InputError(f"wire {wp.name}: its {wp.outer_diameter_mm:.3g} mm diameter does not fit the inlet (node "
                         f"{inlet_node}, radius {ends[inlet_node]['radius']:.3g} mm): choose a thinner wire or another "
                         f"inlet; or the lengths are not millimetres (a graph file takes --units; a volume's spacing "
                         f"is read as mm)")
    lumen = lumen_proxies(sections, merge_tol_mm=pp.merge_tol_mm, merge_tol_frac=pp.merge_tol_frac)
    declared = [d for d in params.instruments_mm] + ([wp.outer_diameter_mm] if wp else [])
    thinnest = float(min(declared)) if declared else 0.014 * 25.4
    wall_base = lumen if pp.wall_merge_tol_frac is None else lumen_proxies(
        sections, merge_tol_mm=pp.merge_tol_mm, merge_tol_frac=min(pp.wall_merge_tol_frac, pp.merge_tol_frac or np.inf),
        protect=junction_sections(sections, g))
    walls = wall_proxies(sections, g, wall_base, thinnest_instrument_mm=thinnest, params=pp)
    secs["proxies"] = time.perf_counter() - t0
    V, F, FB = _triangulated(surface.levels[-1])
    t0 = time.perf_counter()
    dev = lumen_deviation(lumen, V, F, open_ends=[(e["point"], e["tangent"], e["radius"]) for e in ends.values()])
    secs["deviation"] = time.perf_counter() - t0
    report["sections_source"] = src
    report["lumen"] = {"count": len(lumen), "merge_tol_mm": pp.merge_tol_mm, "merge_tol_frac": pp.merge_tol_frac,
                       "deviation": dev}
    report["walls"] = dict(walls.report)
    report["walls"]["segments"] = len(wall_base)
    report["walls"]["merge_tol_frac"] = pp.wall_merge_tol_frac
    report["walls"]["instruments_declared_mm"] = [round(float(d), 4) for d in declared]
    report["proxy_params"] = asdict(pp)

    # ---------------------------------------------------------------- inlet
    inlet = None
    if inlet_node is not None:
        e = ends[inlet_node]
        b = e["branch"]
        sec = sections[b]
        i = 0 if e["side"] == "source" else len(sec.s) - 1
        sel = np.nonzero(wall_base.branch == b)[0]
        j = sel[0] if i == 0 else sel[-1]
        K = walls.ring_count[b]
        w = float(wall_radius(wall_base.r0[j], wall_base.r1[j], K, pp))      # (the walls' own rule)
        inlet = Inlet(node=inlet_node, branch=b, point=e["point"], tangent=-e["tangent"], radius=e["radius"],
                      ring_points=ring_points(sec, i, w, K), wall_radius=float(w))
        report["inlet"] = {"node": int(inlet_node), "branch": int(b), "point_mm": e["point"].round(4).tolist(),
                           "tangent": (-e["tangent"]).round(6).tolist(), "radius_mm": e["radius"]}
    report["ends"] = {int(n): {"branch": e["branch"], "radius_mm": e["radius"], "point_mm": e["point"].round(4).tolist(),
                               "role": "inlet" if n == inlet_node else "outlet"} for n, e in sorted(ends.items())}
    for n, e in ends.items():
        e["role"] = "inlet" if n == inlet_node else "outlet"

    # ---------------------------------------------------------------- MuJoCo, in memory
    t0 = time.perf_counter()
    spec = build_mjcf_spec(lumen=lumen, walls=walls, surface_vertices=V, mesh_file=MESH_FILE,
                           ends=ends, inlet=inlet, wire=wp, options=params.options,
                           model_name=f"vascsim_{name}",
                           part_elements=params.mjcf_part_elements, sheath_length_mm=params.sheath_length_mm)
    secs["mjcf_spec"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    spec.assets = {MESH_FILE: obj_bytes(V * M_PER_MM, F)}
    model = spec.compile()
    secs["compile"] = time.perf_counter() - t0
    report["model"] = {"ngeom": int(model.ngeom), "nbody": int(model.nbody), "nv": int(model.nv), "nu": int(model.nu),
                       "timestep_s": float(model.opt.timestep)}
    if wp is not None and push_check:
        outlets = [(e["point"], e["tangent"], e["radius"]) for n, e in ends.items() if n != inlet.node]
        # against the vessel's own cross-sections: the walls follow them, a lumen merged with a
        # coarse --merge-tol-mm cuts its bends by up to that tolerance
        vessel = lumen if pp.merge_tol_mm is None and pp.merge_tol_frac is None else lumen_proxies(sections)
        t0 = time.perf_counter()
        report["push"] = push_check_run(model, vessel, inlet, wp, steps=params.push_steps,
                                        speed_m_s=params.push_speed_m_s, outlets=outlets,
                                        sheath_length_mm=params.sheath_length_mm, graph=g)
        secs["push_check"] = time.perf_counter() - t0
        del mujoco
    if wp is not None:
        report["wire"] = wp.summary()
    report["options"] = asdict(params.options)
    report["seconds"] = {k: round(v, 4) for k, v in secs.items()}
    report["seconds"]["assemble"] = round(time.perf_counter() - t_all, 4)
    return Scene(graph=g, surface=surface, vertices=V, faces=F, face_branch=FB, sections=sections, lumen=lumen,
                 walls=walls, ends=ends, inlet=inlet, wire=wp, spec=spec, model=model, report=report, params=params,
                 name=name)


def build_scene(graph, surface, out_dir, *, formats=("mjcf", "usd"), wire="0.035",
                params: SceneParams = SceneParams()) -> dict:
    """Build a scene directory from a graph and its smooth surface: :func:`assemble_scene`, then
    :meth:`Scene.write` into the existing folder ``out_dir`` (the CLI passes a staged one).

    Parameters
    ----------
    graph : recon.graph.VascularGraph, mm
    surface : recon.mesh.VesselSurface or None
        None meshes the graph first (``recon.mesh.mesh_graph(graph, levels=2)``).
    out_dir : path of an existing folder
    formats : iterable of ``mjcf``, ``usd`` (.usda), ``usdc``, ``usdz``, ``png``
    wire : preset name, :class:`WireParams`, or None (no guidewire)
    params : SceneParams

    Returns
    -------
    dict : the scene report (also written as ``scene_report.json``).
    """
    formats = _formats(formats)
    out = Path(out_dir)
    if not out.is_dir():
        raise InputError(f"out_dir={str(out)!r}: not an existing folder")
    # the push check runs on the MuJoCo model, which a USD-only scene does not build
    scene = assemble_scene(graph, surface, wire=wire, params=params, name=_final_name(out),
                           push_check="mjcf" in formats or "png" in formats)
    return scene.write(out, formats=formats)


def _write_scene(scene: Scene, out: Path, formats: tuple) -> dict:
    t_all = time.perf_counter()
    if not out.is_dir():
        raise InputError(f"out_dir={str(out)!r}: not an existing folder")
    report = copy.deepcopy(scene.report)
    report["formats"] = list(formats)
    files = report.setdefault("files", {})
    secs = report.setdefault("seconds", {})
    g, V, F = scene.graph, scene.vertices, scene.faces

    # ---------------------------------------------------------------- vessel.npz + graph.json
    from recon._files import atomic_path, atomic_write_text
    from recon._json import dumps
    from recon.graph_io import write_graph

    with atomic_path(out / "vessel.npz") as tmp:
        np.savez_compressed(tmp, **scene.arrays())
    write_graph(g, out / "graph.json")
    files.update({"vessel": "vessel.npz", "graph": "graph.json"})

    # ---------------------------------------------------------------- MJCF
    if "mjcf" in formats or "png" in formats:
        import mujoco

        from .mjcf import compare_models

        t0 = time.perf_counter()
        xml_path, _ = write_mjcf(scene.spec, out, surface_vertices=V * 1.0, surface_faces=F, mesh_name=MESH_FILE)
        secs["mjcf_build_write"] = round(time.perf_counter() - t0, 4)
        t0 = time.perf_counter()
        model = mujoco.MjModel.from_xml_path(str(xml_path))
        report["mjcf"] = {"compile_seconds": round(time.perf_counter() - t0, 4), "ngeom": int(model.ngeom),
                          "roundtrip_rtol": 1e-5, "roundtrip_atol": 2e-6,
                          "roundtrip_differences": compare_models(scene.model, model, rtol=1e-5, atol=2e-6),
                          "nbody": int(model.nbody), "nv": int(model.nv), "nu": int(model.nu),
                          "timestep_s": float(model.opt.timestep)}
        files["mjcf"] = "scene.xml"
        n_parts = len(list((out / "parts").glob("vessel_part*.xml"))) if (out / "parts").is_dir() else 0
        report["mjcf"]["parts"] = n_parts
        if n_parts:
            files["mjcf_parts"] = "parts"
        # the compiled model as MuJoCo binary: loads in milliseconds where parsing a scene.xml
        # with tens of thousands of geoms takes a while (mujoco #3397)
        mujoco.mj_saveModel(model, str(out / "scene.mjb"), None)
        files["mjb"] = "scene.mjb"
        if "png" in formats:
            from .render import render_png

            t0 = time.perf_counter()
            try:
                render_png(xml_path, out / "scene.png", size=scene.params.render_size)
                files["png"] = "scene.png"
            except Exception as exc:  # noqa: BLE001 (no GL here: report it, keep the scene)
                report["render_error"] = f"{type(exc).__name__}: {exc}"
            secs["render"] = round(time.perf_counter() - t0, 4)

    # ---------------------------------------------------------------- USD
    usd_fmts = [f for f in formats if f in ("usd", "usdc", "usdz")]
    if usd_fmts:
        from .usd import build_stage, validate_stage, write_stage

        t0 = time.perf_counter()
        stage = build_stage(surface=scene.surface, graph=g, lumen=scene.lumen, walls=scene.walls, inlet=scene.inlet,
                            wire=scene.wire, ends=scene.ends, options=scene.params.options)
        paths = write_stage(stage, out, formats=usd_fmts)
        secs["usd"] = round(time.perf_counter() - t0, 4)
        t0 = time.perf_counter()
        errs = validate_stage(stage)
        secs["usd_validate"] = round(time.perf_counter() - t0, 4)
        report["usd"] = {"prims": sum(1 for _ in stage.Traverse()), "validation_errors": errs[:20],
                         "validation_error_count": len(errs), "metersPerUnit": 1.0}
        files.update(paths)
    secs["write"] = round(time.perf_counter() - t_all, 4)
    secs["total"] = round(secs.get("assemble", 0.0) + secs["write"], 4)
    atomic_write_text(out / "scene_report.json", dumps(report))
    return report


def wire_points_mm(model, data, prefix="wire/"):
    """Wire axis points (segment starts and the tip), (n+1, 3) mm."""
    import mujoco

    ids = [i for i in range(model.nbody) if mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) and
           mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i).startswith(prefix)]
    pts = data.xpos[ids]
    tip = data.site_xpos[model.site(f"{prefix}wire_tip").id]
    return np.vstack([pts, tip[None]]) * MM_PER_M


def _final_name(out: Path) -> str:
    """The scene folder's name, also while it is staged (``vascsim._outdir``: ``.NAME.XXXX.partial``)."""
    import re

    m = re.fullmatch(r"\.(.+)\.[^.]+\.partial", out.name)
    return (m.group(1) if m else out.name.strip(".")) or "scene"


def path_distances(graph, lumen, inlet_node) -> np.ndarray:
    """Length of the shortest path along the centrelines from ``inlet_node`` to each end of every
    lumen proxy, ``(n, 2)`` mm (``inf`` where the proxy's vessel is not connected to the inlet).

    Branch lengths are the proxies' arc lengths; the path may run against the flow (a wire
    pushed up a loop's far side)."""
    length = {}
    for b, s1 in zip(lumen.branch.tolist(), lumen.s1.tolist()):
        length[b] = max(length.get(b, 0.0), s1)
    dist, _ = graph.shortest_paths(inlet_node, lengths={b: length.get(b, np.inf) for b in graph.branches},
                                   skip_branches=[b for b in graph.branches if b not in length])
    src = np.array([dist.get(graph.branches[b].source, np.inf) for b in lumen.branch.tolist()])
    tgt = np.array([dist.get(graph.branches[b].target, np.inf) for b in lumen.branch.tolist()])
    L = np.array([length[b] for b in lumen.branch.tolist()])
    s = np.stack([lumen.s0, lumen.s1], axis=1)
    return np.minimum(src[:, None] + s, tgt[:, None] + (L[:, None] - s))


def tip_progress(point, lumen, dist) -> float:
    """Centreline distance from the inlet of the point of the lumen nearest ``point`` (mm):
    the proxy whose surface is nearest, its axis parameter interpolated between ``dist`` (from
    :func:`path_distances`) of its two ends."""
    x = np.asarray(point, float)
    u = segment_parameter(x, lumen.p0, lumen.p1)
    axis = lumen.p0 + u[:, None] * (lumen.p1 - lumen.p0)
    gap = np.linalg.norm(x - axis, axis=1) - (lumen.r0 + u * (lumen.r1 - lumen.r0))
    j = int(np.argmin(gap))
    return float(dist[j, 0] + u[j] * (dist[j, 1] - dist[j, 0]))


def push_check(model, lumen, inlet: Inlet, wire: WireParams, *, steps=1000, speed_m_s=0.02,
               check_every=20, outlets=(), sheath_length_mm=None, graph=None) -> dict:
    """Push the wire from the inlet and check that it stays in the lumen (plain MuJoCo).

    Every ``check_every`` steps the wire's axis points past the inlet plane are tested against
    the lumen proxy union (signed distance, mm), those before it against the sheath cylinder.
    Axis points that have not yet been pushed as far as the inlet along the wire (arc length from
    the base below the base's distance to the inlet plane) cannot be in the vessel: those within
    the sheath's length (``sheath_length_mm``, default :func:`scenes.mjcf._sheath_length`) are
    tested against the sheath, the rest lie outside the patient, in free space, and are not
    tested (a thin wire stalled in a narrow vessel bows there, several inlet radii off the axis).
    ``outlets``: (centre, outward tangent, radius) of the open vessel ends the wire may leave by
    (mm): points past such an end's plane within two radii of its axis have left through it and
    are not tested (``outside_through_outlet`` says whether any did).
    Returns steps/s (wall clock of the stepping alone), tip advance, the largest excursion of an
    axis point beyond the lumen (mm; in the sheath: beyond the inlet radius) and whether, in the
    vessel, it stayed within one wire radius of the lumen. How far the wire got: ``pushed_mm``
    (the push joint's travel) and, with ``graph`` (whose branches the lumen proxies are of),
    ``tip_path_mm``, the tip's progress along the centrelines from the inlet (:func:`tip_progress`)
    since the start, and ``tip_path_per_push``, their ratio (about 1 where the wire follows its
    push, near 0 where it stalls or buckles; ``tip_advance_mm`` along the inlet's tangent means
    little once the vessel bends).
    """
    import mujoco

    data = mujoco.MjData(model)
    push = model.actuator("wire/wire_push").id
    data.ctrl[push] = speed_m_s
    t = np.asarray(inlet.tangent, float)
    t = t / np.linalg.norm(t)
    p_in = np.asarray(inlet.point, float)
    rmax = float(np.maximum(lumen.r0, lumen.r1).max())
    if sheath_length_mm is None:
        from .mjcf import _sheath_length

        sheath_length_mm = _sheath_length(wire, inlet)
    # arc length of each axis point (segment starts, then the tip) from the inlet plane at the
    # start, and the push joint that moves them along the wire
    arc0 = np.arange(wire.segments + 1) * wire.segment_length_mm - (wire.length_mm - wire.insert_mm)
    push_q = model.jnt_qposadr[model.joint("wire/wire_push").id]
    worst, worst_sheath = -np.inf, -np.inf
    mujoco.mj_forward(model, data)
    tip0 = data.site_xpos[model.site("wire/wire_tip").id].copy()
    dist = path_distances(graph, lumen, inlet.node) if graph is not None else None
    path0 = tip_progress(tip0 * MM_PER_M, lumen, dist) if dist is not None else None
    q0 = float(data.qpos[push_q])
    elapsed = 0.0
    stable = True
    left = False
    done = 0
    error = None
    for k in range(0, steps, check_every):
        n = min(check_every, steps - k)
        t0 = time.perf_counter()
        try:
            for _ in range(n):
                mujoco.mj_step(model, data)
        except mujoco.FatalError as exc:    # (MuJoCo's arena: hundreds of contacts at once)
            error = str(exc).strip().splitlines()[0]
            stable = False
            break
        elapsed += time.perf_counter() - t0
        done += n
        if not np.all(np.isfinite(data.qpos)):
            stable = False
            break
        pts = wire_points_mm(model, data)
        ax = (pts - p_in) @ t
        radial = np.linalg.norm((pts - p_in) - ax[:, None] * t, axis=1)
        # not yet pushed in: in the sheath or outside the patient
        proximal = arc0 + MM_PER_M * float(data.qpos[push_q]) < 0
        # the sheath: before the inlet plane and near its axis (a vessel may curve back behind it)
        sheath = proximal | ((ax <= 0) & (radial <= 3.0 * inlet.radius))
        inside = ~sheath
        # not yet pushed in and past the sheath's far end: outside the patient, not tested
        sheath &= ~(proximal & (ax < -sheath_length_mm))
        for c_o, t_o, r_o in outlets:        # out through an open end: not in the vessel any more
            d_o = pts - np.asarray(c_o, float)
            a_o = d_o @ np.asarray(t_o, float)
            past = (a_o > 0) & (np.linalg.norm(d_o - a_o[:, None] * np.asarray(t_o, float), axis=1) <= 2.0 * r_o)
            left |= bool(np.any(past & inside))
            inside &= ~past
        if np.any(inside):
            sd = lumen.sdf(pts[inside], reach=4 * rmax)
            sd[~np.isfinite(sd)] = 4 * rmax
            worst = max(worst, float(sd.max()))
        if np.any(sheath):
            worst_sheath = max(worst_sheath, float((radial[sheath] - inlet.radius).max()))
    tip1 = data.site_xpos[model.site("wire/wire_tip").id]
    rad = 0.5 * wire.outer_diameter_mm
    pushed = (float(data.qpos[push_q]) - q0) * MM_PER_M
    progress = {}
    if dist is not None and np.all(np.isfinite(tip1)):
        path = tip_progress(tip1 * MM_PER_M, lumen, dist) - path0
        progress = {"tip_path_mm": round(path, 3),
                    "tip_path_per_push": round(path / pushed, 3) if pushed > 1e-6 else None}
    return {"steps": done, "steps_per_second": round(done / max(elapsed, 1e-9), 1),
            "simulated_seconds": round(done * model.opt.timestep, 4),
            "push_speed_m_s": speed_m_s, "pushed_mm": round(pushed, 3), **progress,
            "tip_advance_mm": round(float((tip1 - tip0) @ t) * MM_PER_M, 3),
            "tip_travel_mm": round(float(np.linalg.norm(tip1 - tip0)) * MM_PER_M, 3),
            "max_excursion_mm": round(worst, 4), "max_excursion_sheath_mm": round(worst_sheath, 4),
            "stable": stable, "inside": bool(stable and worst <= rad), "tolerance_mm": rad,
            "outside_through_outlet": left} | ({"error": error} if error else {})


push_check_run = push_check      # (assemble_scene's keyword ``push_check`` hides the function there)
