"""``vascsim harness SCENE_DIR --out RUN_DIR``: drive the scene's guidewire to a target and record
every wall contact (see :mod:`vascsim.scenario`)."""

from __future__ import annotations

import sys

NAME = "harness"
HELP = ("Drive the scene's guidewire from the inlet to a target (a vessel end or a point in mm) in "
        "MuJoCo, query every wire point against the vessel each step, and write contacts.npz, "
        "summary.json, run.usda and frames.png.")


def add_arguments(parser) -> None:
    parser.add_argument("scene_dir", help="scene directory written by `vascsim scene` (scene.xml, vessel.npz, graph.json)")
    parser.add_argument("--out", required=True, help="run directory to write")
    parser.add_argument("--target", default=None,
                        help="vessel end (node id, end_<id> or the graph's end name) or a point x,y,z in the graph's "
                             "mm (default: the farthest reachable end)")
    parser.add_argument("--mode", choices=("native", "query"), default="query",
                        help="wall response: MuJoCo's contacts with the wall proxies (native) or penalty forces from "
                             "the Warp queries (query, default)")
    parser.add_argument("--steps", type=int, default=6000, help="step budget (default 6000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial tip roll and recovery turns (default 0)")
    parser.add_argument("--geometry", choices=("capsules", "mesh"), default="capsules",
                        help="vessel geometry of the queries: lumen proxy union (default) or the smooth surface")
    parser.add_argument("--push-speed-m-s", type=float, default=None, help="insertion speed (default 0.03 m/s)")
    parser.add_argument("--wire", default=None,
                        help="run this wire preset (0.014, 0.018, 0.035) instead of the scene's; another diameter or "
                             "length runs in query mode only")
    parser.add_argument("--tip", default="auto",
                        help="tip shape: auto (chosen for the route's sharpest turn, default), angled45, angled60, "
                             "angled90, angled<deg>, J, straight, or scene (the scene's wire as built)")
    parser.add_argument("--device", default="cpu", help="warp device of the queries (default cpu)")
    parser.add_argument("--no-png", action="store_true", help="skip the frame strip")
    parser.add_argument("--no-usd", action="store_true", help="skip run.usda")
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out folder")


def run(args) -> int:
    import os
    from dataclasses import replace

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen frames (set before mujoco loads)

    from recon.errors import InputError

    from .._outdir import staged_output_dir
    from ..navigation import DriveParams
    from ..scenario import load_scene, run_scenario, write_run

    if args.steps < 1:
        raise InputError(f"--steps {args.steps}: expected a positive number of steps")
    drive = DriveParams()
    if args.push_speed_m_s is not None:
        drive = replace(drive, push_speed_m_s=args.push_speed_m_s)
    scene = load_scene(args.scene_dir, device=args.device)
    with staged_output_dir(args.out, force=args.force) as tmp:
        tip = None if str(args.tip).lower() == "scene" else args.tip
        res = run_scenario(scene, target=args.target, mode=args.mode, steps=args.steps, seed=args.seed,
                           geometry=args.geometry, drive=drive, wire=args.wire, tip=tip)
        s = write_run(res, tmp, png=not args.no_png, usd=not args.no_usd)
    ok = "reached" if s["reached_target"] else "NOT reached"
    print(f"vascsim harness: target {s['target']} {ok} ({s['stop_reason']}, tip {s['target_gap_mm']:.1f} mm from it); "
          f"path ratio {s['path_ratio']:.2f}; tip force max {s['tip_force_max_n']:.3f} N, mean {s['tip_force_mean_n']:.3f} N "
          f"(wire {s['wire_name']}, tip {s['tip_shape'] or 'as built'}; {s['retries']} retries, "
          f"{s['route_switches']} route switches)", file=sys.stderr)
    print(f"vascsim harness: {s['mode']} mode, target {s['target']}: {s['stop_reason']} after {s['steps']} steps "
          f"({s['simulated_seconds']:.3f} s simulated in {s['wall_seconds']:.2f} s, {s['steps_per_second']:.0f} steps/s); "
          f"progress {s['progress_mm']:.1f}/{s['path_length_mm']:.1f} mm; wall penetration max "
          f"{s['max_penetration_mm']:.3f} mm, p95 {s['p95_penetration_mm']:.3f} mm; {s['contacts']} contact records"
          f"{_refined(s.get('refine'))} -> {args.out}", file=sys.stderr)
    return 0


def _refined(r) -> str:
    """``; N steps in sub-steps (...)`` when the monitor took steps again in sub-steps, else ''."""
    if not r or not r.get("refined_steps"):
        return ""
    return (f"; {r['refined_steps']} steps in sub-steps after {r['rejected_steps']} rejections (deepest inner "
            f"penetration {r['substep_max_penetration_mm']:.3f} mm)")
