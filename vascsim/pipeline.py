"""The whole chain from Python, in memory: a scan or a skeleton to a simulation scene, then a
guidewire run. Nothing is written to disk unless asked (``scene.save(...)``, ``save_run(...)``).

>>> import vascsim
>>> scene = vascsim.scene_from_graph("P1_whole_brain_BraVa.swc", wire="0.014")  # doctest: +SKIP
>>> scene = vascsim.scene_from_scan("scan.nii.gz", seeds=[(x, y, z)], wire="0.014")  # doctest: +SKIP
>>> scene.model, scene.spec, scene.graph, scene.mesh, scene.query  # doctest: +SKIP
>>> scene.save("out/scene", formats=("mjcf", "usd"))  # doctest: +SKIP
>>> run = vascsim.navigate(scene, target="end_12", steps=4000)  # doctest: +SKIP
>>> run.summary["reached_target"], vascsim.save_run(run, "out/run")  # doctest: +SKIP

Stages: :func:`recon.reconstruct` (scan -> graph and smooth surface), :func:`recon.mesh.mesh_graph`
(graph -> smooth surface), :func:`scenes.assemble_scene` (-> MuJoCo model, proxies, push check),
:class:`vascsim.query.VesselQuery` (Warp distance queries) and :func:`vascsim.scenario.run_scenario`
(the harness).
"""

from __future__ import annotations

import os
import json
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from recon.errors import InputError

from .scenario import RunResult, Scene, run_scenario, write_run

__all__ = ["SimScene", "load_vessel", "check_vessel_scale", "scene_from_graph", "scene_from_scan", "scene_from_built", "navigate", "save_run",
           "PAPER_VOXEL_MM"]

# headless by default, before MuJoCo's first import fixes its GL backend (MUJOCO_GL=glfw: a window)
os.environ.setdefault("MUJOCO_GL", "egl")

from recon.reconstruct import PAPER_VOXEL_MM  # noqa: E402  (the scale of the paper's lengths)


@dataclass
class SimScene(Scene):
    """A runtime scene built in memory (a :class:`vascsim.scenario.Scene`, so every runtime
    function takes it) that also holds what built it.

    Attributes (besides :class:`~vascsim.scenario.Scene`'s ``model``, ``query``, ``graph``,
    ``lumen`` and ``surface`` arrays, ``report``, ``inlet_node``)
    ----------
    built : scenes.Scene (proxies, ``MjSpec``, the smooth surface, the build report)
    reconstruction : recon.reconstruct.ReconstructResult or None (scans only)
    """

    built: object = None
    reconstruction: object = None

    @property
    def spec(self):
        """The scene's ``mujoco.MjSpec``."""
        return self.built.spec

    @property
    def mesh(self):
        """The smooth surface, :class:`recon.mesh.VesselSurface` (``levels[-1]`` the final level)."""
        return self.built.surface

    def save(self, out_dir, *, formats=("mjcf", "usd"), force: bool = False) -> dict:
        """Write the scene folder (what ``vascsim scene`` writes), whole or not at all; returns
        the scene report. ``formats``: some of ``mjcf``, ``usd``, ``usdc``, ``usdz``, ``png``."""
        return self.built.save(out_dir, formats=formats, force=force)


def scene_from_built(built, *, device: str = "cpu", reconstruction=None) -> SimScene:
    """The runtime scene of a :class:`scenes.Scene` (its model compiled in memory, the distance
    query on ``device``)."""
    from .query import VesselQuery

    if built.wire is None or built.inlet is None:
        raise InputError("scene: built without a wire (or without an inlet): the runtime needs both")
    arrays = built.arrays()
    lumen = {k: v for k, v in arrays.items() if k.startswith("lumen_")}
    surface = {k: v for k, v in arrays.items() if k.startswith("surface_")}
    query = VesselQuery.from_arrays(**arrays, device=device)
    query.report["source"] = f"scene {built.name} (in memory)"
    return SimScene(path=None, model=built.model, query=query, graph=built.graph, lumen=lumen, surface=surface,
                    report=built.report, inlet_node=int(built.inlet.node), built=built,
                    reconstruction=reconstruction)


def _graph_of(graph, units: str):
    from recon.graph import VascularGraph
    from recon.graph_io import read_graph

    if isinstance(graph, VascularGraph):
        if units not in ("mm", None):
            from recon.units import to_mm_factor

            f = to_mm_factor(units)
            g = graph.copy()
            for n in g.nodes:
                g.nodes[n] = np.asarray(g.nodes[n], float) * f
            for b in g.branches.values():
                b.points = np.asarray(b.points, float) * f
                b.radii = np.asarray(b.radii, float) * f
            return g.validate()
        return graph
    if isinstance(graph, (str, Path)):
        return read_graph(graph, units=units or "mm")
    raise InputError(f"graph={type(graph).__name__}: expected a VascularGraph or a path (.json, .swc, .vtp)")


# wider than any blood vessel (an aortic aneurysm is under ~50 mm in radius): a graph with such a
# radius is in another unit (micrometres read as mm made a metres-wide vessel without a word)
MAX_RADIUS_MM = 100.0


def check_vessel_scale(graph, source, *, folder=False) -> None:
    """Refuse a graph whose radii are wider than any blood vessel: its lengths are not mm."""
    from recon.errors import InputError

    bid, r = max(((b.id, float(b.radii.max())) for b in graph.branches.values()), key=lambda x: x[1])
    if r > MAX_RADIUS_MM:
        fix = ("its graph.json's 'units' is wrong (e.g. \"um\")" if folder else
               "a graph file takes --units, e.g. --units um")
        raise InputError(f"INPUT {source}: branch {bid} has a radius of {r:.4g} mm, wider than any blood vessel "
                         f"(> {MAX_RADIUS_MM:g} mm): the lengths are not millimetres ({fix})")


def load_vessel(path, *, levels=2, units="mm"):
    """``(graph, VesselSurface, note)`` from a folder written by ``vascsim mesh`` or
    ``reconstruct`` (its graph.json re-meshed with its parameters for the cross-sections, or its
    OBJ levels where they differ) or a graph file (``.json``, ``.swc``, ``.vtp`` in ``units``)."""
    from recon.errors import InputError
    from recon.graph_io import read_graph
    from recon.mesh import MeshParams, mesh_graph

    p = Path(path)
    if p.is_dir():
        gpath = p / "graph.json"
        if not gpath.is_file():
            raise InputError(f"INPUT {p}: folder has no graph.json (expected the output of 'vascsim mesh')")
        graph = read_graph(gpath)
        check_vessel_scale(graph, p, folder=True)
        objs = sorted(p.glob("surface_L*.obj"), key=lambda q: int(q.stem.split("_L")[-1]))
        lv = int(objs[-1].stem.split("_L")[-1]) if objs else levels
        params = MeshParams()
        rep = p / "mesh_report.json"
        if rep.is_file():
            try:
                params = MeshParams.from_dict(_mesh_params(json.loads(rep.read_text())))
            except (ValueError, KeyError):
                params = MeshParams()
        surface = mesh_graph(graph, levels=lv, params=params)
        note = f"re-meshed {gpath} (levels={lv}) for its cross-sections"
        base = p / "base.obj"
        if base.is_file():
            from recon.polymesh import read_obj

            ref = read_obj(base)
            same = (ref.n_vertices == surface.levels[0].n_vertices and ref.n_faces == surface.levels[0].n_faces
                    and bool((abs(ref.vertices - surface.levels[0].vertices) <= 1e-4).all()))
            if not same:
                surface = _surface_from_objs(graph, base, objs)
                note = (f"{base} differs from a re-mesh of graph.json: using the folder's meshes, with "
                        "cross-sections from the graph centrelines")
            else:
                note += f"; matches {base}"
        return graph, surface, note
    if not p.is_file():
        raise InputError(f"INPUT {p}: no such file or folder")
    graph = read_graph(p, units=units)
    check_vessel_scale(graph, p)
    return graph, mesh_graph(graph, levels=levels), f"meshed {p} (levels={levels})"


def _mesh_params(report: dict) -> dict:
    d = report.get("params", {})
    til = dict(d.get("tiling", {}))
    sec = til.pop("sections", {})
    return {"sections": sec, "tiling": til}


def _surface_from_objs(graph, base, objs):
    from recon.mesh import VesselSurface
    from recon.polymesh import read_obj

    levels = [read_obj(base)] + [read_obj(o) for o in objs]
    return VesselSurface(graph, levels, [], {}, {"source": "obj files"})


def scene_from_graph(graph, *, surface=None, units: str = "mm", levels: int = 2, open_ends: bool = False,
                     mesh_params=None, wire="0.035", scene_params=None, device: str = "cpu",
                     name: str = "scene") -> SimScene:
    """A skeleton (a :class:`recon.graph.VascularGraph`, a ``.json``/``.swc``/``.vtp`` file in
    ``units`` or a folder of ``vascsim mesh``) to a runtime scene in memory: the smooth surface
    (unless ``surface`` is given), the proxies and MuJoCo model (:func:`scenes.assemble_scene`),
    the distance query."""
    from recon.mesh import MeshParams, mesh_graph
    from scenes import SceneParams, assemble_scene

    if isinstance(graph, (str, Path)) and Path(graph).is_dir() and surface is None:
        graph, surface, _ = load_vessel(graph, levels=levels, units=units)
    g = _graph_of(graph, units).copy().validate()
    check_vessel_scale(g, getattr(graph, "source", None) or "graph")
    if surface is None:
        surface = mesh_graph(g, levels=levels, open_ends=open_ends, params=mesh_params or MeshParams())
    built = assemble_scene(g, surface, wire=wire, params=scene_params or SceneParams(), name=name)
    return scene_from_built(built, device=device)


def reconstruct_params_for(volume, params=None, *, seeds=None, units=None, length_scale=None):
    """:class:`recon.reconstruct.ReconstructParams` for ``volume``: ``params`` (default: the
    paper's) with ``seeds`` (points, mm, LPS), the header's ``units`` and ``length_scale`` (a
    factor, or ``"voxel"``: the smallest voxel in mm / 0.6, the paper's settings per voxel)."""
    from recon.reconstruct import ReconstructParams

    p = params if params is not None else ReconstructParams()
    if seeds is not None and len(seeds):
        p = replace(p, seeds_mm=tuple(tuple(float(v) for v in np.asarray(s, float).reshape(3)) for s in
                                      np.asarray(seeds, float).reshape(-1, 3)))
    if units is not None:
        p = replace(p, units=units)
    if length_scale is not None:
        if isinstance(length_scale, str) and length_scale.strip().lower() == "voxel":
            f = float(min(volume.in_mm(p.units).spacing)) / PAPER_VOXEL_MM
        else:
            try:
                f = float(length_scale)
            except (TypeError, ValueError):
                raise InputError(f"length_scale={length_scale!r}: expected a positive number or 'voxel'") from None
        p = p.scaled_lengths(f)
    return p


def scene_from_scan(scan, *, params=None, seeds=None, units=None, length_scale=None, levels=None,
                    wire="0.035", scene_params=None, device: str = "cpu", name: str = "scene",
                    progress=None) -> SimScene:
    """A CTA/MRA scan (a :class:`recon.volume.Volume` or a file / DICOM folder) to a runtime
    scene in memory: :func:`recon.reconstruct` (with ``seeds``, ``units`` and ``length_scale``,
    see :func:`reconstruct_params_for`), then :func:`scenes.assemble_scene` on its graph and
    smooth surface. ``scene.reconstruction`` keeps the reconstruction (graph, S0, report)."""
    from recon.reconstruct import reconstruct
    from recon.volume import Volume, read_volume
    from scenes import SceneParams, assemble_scene

    vol = scan if isinstance(scan, Volume) else read_volume(scan)
    p = reconstruct_params_for(vol, params, seeds=seeds, units=units, length_scale=length_scale)
    if levels is not None:
        p = replace(p, mesh_levels=int(levels))
    res = reconstruct(vol, p, progress=progress)
    if res.surface is None:
        raise InputError("scan: the reconstruction made no smooth surface (mesh_levels = 0?)")
    built = assemble_scene(res.graph, res.surface, wire=wire, params=scene_params or SceneParams(), name=name)
    return scene_from_built(built, device=device, reconstruction=res)


def navigate(scene, *, target=None, steps: int = 4000, mode: str = "query", **kwargs) -> RunResult:
    """Drive the scene's guidewire from the inlet to ``target`` (an end id, ``end_<id>``, an end
    name or a point (3,) mm; None: the farthest reachable end) within ``steps`` steps, recording
    every contact: :func:`vascsim.scenario.run_scenario` (its keywords pass through). ``scene``
    is a :class:`SimScene`, a loaded :class:`~vascsim.scenario.Scene` or a scene folder.
    :func:`save_run` writes the run folder."""
    return run_scenario(scene, target=target, mode=mode, steps=steps, **kwargs)


def save_run(run: RunResult, out_dir, *, force: bool = False) -> Path:
    """Write a run folder (``summary.json``, ``contacts.npz``, ``run.usda``, ``frames.png``),
    whole or not at all."""
    from recon._files import staged_output_dir

    with staged_output_dir(out_dir, force=force) as tmp:
        write_run(run, tmp)
    return Path(out_dir)
