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


def run(args) -> int:
    from recon.errors import InputError
    from scenes.build import FORMATS, SceneParams, assemble_scene
    from scenes.proxies import ProxyParams

    from .._outdir import staged_output_dir
    from ..pipeline import load_vessel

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
        scene = assemble_scene(graph, surface, wire=wire, params=params, name=Path(args.out).name or "scene",
                               push_check="mjcf" in formats or "png" in formats)
        scene.report["input"] = {"path": str(args.input), "note": note}
        rep = scene.write(tmp, formats=formats)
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
