"""``vascsim demo --out DIR``: the main job, end to end, on built-in data.

1. ``network/``   : the built-in circle-of-Willis-like graph (a loop, a two-parent joint,
   a trifurcation, a monofurcation) meshed into a smooth watertight surface;
2. ``phantom/``   : a simulated CTA scan of the paper's 17-tube phantom (pose M7) with its truth;
3. ``reconstruct/``: the scan reconstructed (diffusion, level set, skeleton, radii, graph, surface);
4. ``evaluation.json``: that surface against the phantom's exact surface;
5. ``scene/``     : MuJoCo and USD scenes of the reconstruction with capsule proxies and a guidewire;
6. ``harness/``   : a guidewire pushed to the farthest end, with its collision record.
Every stage is the same code as its own subcommand; pictures are PNG files in each folder.
"""

from __future__ import annotations

import json
import sys
import time

NAME = "demo"
HELP = "run the whole chain on built-in data (network mesh, phantom scan, reconstruction, scenes, guidewire)"


def add_arguments(p):
    p.add_argument("--out", default="demo_out", help="output folder (default ./demo_out)")
    p.add_argument("--levels", type=int, default=2, help="Catmull-Clark levels (default 2)")
    p.add_argument("--orientation", type=int, default=6, help="phantom pose 0..11 (default 6 = M7)")
    p.add_argument("--steps", type=int, default=10000, help="guidewire step budget (default 10000 = 10 s)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out folder")


def _say(msg):
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _stage(name, argv, cwd):
    """``vascsim ARGV`` in the folder ``cwd`` (the staged demo folder: the paths the stages print
    and record are relative to it, so they hold after it is moved into place)."""
    import os

    from ..cli import main

    t = time.perf_counter()
    here = os.getcwd()
    os.chdir(cwd)
    try:
        rc = main(argv)
    finally:
        os.chdir(here)
    if rc != 0:
        from recon.errors import VascsimError

        raise VascsimError(f"stage {name!r} failed (exit {rc}): vascsim {' '.join(argv)}")
    _say(f"{name}: done in {time.perf_counter() - t:.1f} s")


def run(args) -> int:
    import importlib.util

    from recon.examples import demo_graph
    from recon.graph_io import write_graph
    from recon.mesh import mesh_graph, write_mesh_outputs
    from recon.phantom import simulate_scan, strip_walls, write_volume
    from recon.volume import write_volume as write_any_volume

    from .._outdir import staged_output_dir

    t0 = time.perf_counter()
    summary = {}
    with staged_output_dir(args.out, force=args.force) as tmp:
        # 1. the built-in network
        net = tmp / "network"
        net.mkdir()
        _say("1/6 meshing the built-in network (loop, two-parent joint, trifurcation, monofurcation)")
        surface = mesh_graph(demo_graph(), levels=args.levels)
        write_mesh_outputs(surface, net)
        fin = surface.report["per_level"][f"L{args.levels}"]
        summary["network"] = {k: fin[k] for k in ("faces", "watertight", "manifold", "genus")}
        summary["network"]["graph_cycles"] = surface.report["graph"]["cycles"]
        _say(f"   L{args.levels}: {fin['faces']} quads, watertight={fin['watertight']}, genus={fin['genus']}")
        # 2. the phantom scan
        ph = tmp / "phantom"
        ph.mkdir()
        _say(f"2/6 simulating a CTA scan of the 17-tube phantom, pose {args.orientation}")
        scan = simulate_scan(args.orientation, seed=0)
        write_volume(scan, ph / "scan.nii.gz")
        write_graph(scan.graph, ph / "truth_graph.json")
        roi = strip_walls(scan)  # the paper's morphological removal of the box walls
        write_any_volume(roi, ph / "scan_no_walls.nii.gz")
        # 3. reconstruction
        _say("3/6 reconstructing: diffusion, level set, skeleton, radii, graph, smooth surface")
        _stage("reconstruct", ["reconstruct", "phantom/scan_no_walls.nii.gz", "--out", "reconstruct",
                               "--levels", str(args.levels)], tmp)
        rep = json.loads((tmp / "reconstruct" / "report.json").read_text())
        summary["reconstruct"] = {"graph": rep.get("graph"), "truth": scan.graph.summary()}
        # 4. evaluation against the exact phantom surface
        _say("4/6 evaluating the surface against the phantom's exact surface")
        from recon.phantom import truth_mesh
        from recon.polymesh import PolyMesh, write_stl

        tv, tf = truth_mesh(args.orientation)
        write_stl(PolyMesh.from_faces(tv, tf), ph / "truth_surface.stl")
        _stage("evaluate", ["evaluate", "reconstruct/surface.stl", "--reference", "phantom/truth_surface.stl",
                            "--json", "evaluation.json"], tmp)
        summary["evaluation"] = json.loads((tmp / "evaluation.json").read_text())
        # 5. scenes
        _say("5/6 building MuJoCo and USD scenes with capsule proxies and a 0.035 inch guidewire")
        _stage("scene", ["scene", "reconstruct", "--out", "scene", "--wire", "0.035"], tmp)
        summary["scene"] = json.loads((tmp / "scene" / "scene_report.json").read_text())
        # 6. guidewire harness
        if importlib.util.find_spec("vascsim.commands.harness") is not None:
            # the reconstructed tubes are 1-2.5 mm in radius: a 0.014 inch navigation wire (query mode
            # mounts it in the scene built with the 0.035), its tip shape chosen for the route
            _say("6/6 driving a 0.014 inch guidewire to the farthest end (query mode)")
            _stage("harness", ["harness", "scene", "--out", "harness", "--mode", "query", "--steps", str(args.steps),
                               "--wire", "0.014", "--tip", "auto"], tmp)
            summary["harness"] = json.loads((tmp / "harness" / "summary.json").read_text())
        else:
            _say("6/6 guidewire harness: not built yet, skipped")
        (tmp / "demo_summary.json").write_text(json.dumps(summary, indent=1, default=str))
    _say(f"done in {time.perf_counter() - t0:.1f} s -> {args.out}/ (pictures: */*.png, summary: demo_summary.json)")
    return 0
