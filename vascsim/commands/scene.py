"""``vascsim scene INPUT --out DIR``: MuJoCo and USD scenes with capsule collision proxies."""

from __future__ import annotations

import json
import sys
from pathlib import Path

NAME = "scene"
HELP = ("build MuJoCo (MJCF) and USD simulation scenes, with per-segment capsule collision proxies "
        "and a guidewire, from a mesh/reconstruct output folder or a graph file")


def add_arguments(p):
    p.add_argument("input", help="folder written by 'vascsim mesh'/'reconstruct' (graph.json, base.obj, "
                                 "surface_L*.obj) or a graph file (.json, .swc, .vtp; meshed first)")
    p.add_argument("--out", required=True, help="output folder (refused if not empty, unless --force)")
    p.add_argument("--formats", default="mjcf,usd,png",
                   help="comma list of mjcf, usd (.usda), usdc, usdz, png (default mjcf,usd,png)")
    p.add_argument("--wire", default="0.035",
                   help='guidewire preset: 0.014, 0.018 or 0.035 (inch), or "none" (default 0.035)')
    p.add_argument("--inlet", type=int, default=None, help="graph end node where the wire enters "
                                                            "(default: the widest root end)")
    p.add_argument("--merge-tol-mm", type=float, default=None,
                   help="merge nearly straight, constant-radius proxy runs within this tolerance (mm)")
    p.add_argument("--levels", type=int, default=2, help="Catmull-Clark levels when INPUT is a graph (default 2)")
    p.add_argument("--units", default="mm", choices=["um", "mm", "cm", "m"],
                   help="length unit of a unit-less graph file (.swc, .vtp); default mm")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out folder")


# wider than any blood vessel (an aortic aneurysm is under ~50 mm in radius): a graph with such a
# radius is in another unit (micrometres read as mm made a metres-wide vessel without a word)
MAX_RADIUS_MM = 100.0


def _check_scale(graph, source, *, folder=False):
    from recon.errors import InputError

    bid, r = max(((b.id, float(b.radii.max())) for b in graph.branches.values()), key=lambda x: x[1])
    if r > MAX_RADIUS_MM:
        fix = ("its graph.json's 'units' is wrong (e.g. \"um\")" if folder else
               "a graph file takes --units, e.g. --units um")
        raise InputError(f"INPUT {source}: branch {bid} has a radius of {r:.4g} mm, wider than any blood vessel "
                         f"(> {MAX_RADIUS_MM:g} mm): the lengths are not millimetres ({fix})")


def load_vessel(path, *, levels=2, units="mm"):
    """(graph, VesselSurface, note) from a mesh/reconstruct folder or a graph file."""
    from recon.errors import InputError
    from recon.graph_io import read_graph
    from recon.mesh import MeshParams, mesh_graph

    p = Path(path)
    if p.is_dir():
        gpath = p / "graph.json"
        if not gpath.is_file():
            raise InputError(f"INPUT {p}: folder has no graph.json (expected the output of 'vascsim mesh')")
        graph = read_graph(gpath)
        _check_scale(graph, p, folder=True)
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
    _check_scale(graph, p)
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


def run(args) -> int:
    from recon.errors import InputError
    from scenes.build import FORMATS, SceneParams, build_scene
    from scenes.proxies import ProxyParams

    from .._outdir import staged_output_dir

    formats = [f.strip().lower() for f in args.formats.split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise InputError(f"--formats {args.formats!r}: expected a comma list of {', '.join(FORMATS)}")
    wire = None if str(args.wire).lower() in ("none", "off", "") else args.wire
    if wire is not None:
        from scenes.guidewire import wire_preset

        wire_preset(wire)       # an unknown preset is refused before the input is meshed
    if args.merge_tol_mm is not None and not args.merge_tol_mm > 0:
        raise InputError(f"--merge-tol-mm {args.merge_tol_mm}: expected a positive length in mm")
    params = SceneParams(proxies=ProxyParams(merge_tol_mm=args.merge_tol_mm), inlet_node=args.inlet)
    if not Path(args.input).exists():     # before --out's folders are made
        raise InputError(f"INPUT {args.input}: no such file or folder")
    # --out is refused (not empty, a file) before the input is read and meshed
    with staged_output_dir(args.out, force=args.force) as tmp:
        graph, surface, note = load_vessel(args.input, levels=args.levels, units=args.units)
        rep = build_scene(graph, surface, tmp, formats=formats, wire=wire, params=params)
        rep["input"] = {"path": str(args.input), "note": note}
        (Path(tmp) / "scene_report.json").write_text(json.dumps(rep, indent=1, default=str), encoding="utf-8")
    w = rep["walls"]
    summary = {"out": args.out, "files": rep["files"], "lumen_proxies": rep["lumen"]["count"],
               "wall_proxies": w["count"], "gap_max_mm": w.get("gap_max_mm"),
               "deviation_max_mm": round(rep["lumen"]["deviation"]["max_mm"], 4),
               "deviation_rms_mm": round(rep["lumen"]["deviation"]["rms_mm"], 4)}
    if "mjcf" in rep:
        summary["compile_seconds"] = rep["mjcf"]["compile_seconds"]
    if "push" in rep:
        summary["steps_per_second"] = rep["push"]["steps_per_second"]
        summary["push_inside"] = rep["push"]["inside"]
        if "tip_path_mm" in rep["push"]:
            summary["push_tip_path_mm"] = rep["push"]["tip_path_mm"]
            summary["push_mm"] = rep["push"]["pushed_mm"]
    if "usd" in rep:
        summary["usd_validation_errors"] = rep["usd"]["validation_error_count"]
    print(json.dumps(summary), file=sys.stdout)
    return 0
